"""The options of the controllers, defined once: ControllerOptions is to the controllers what TrainConfig is
to training. The controller node's parameters, evaluate's flags and run_system's flags are generated from
its fields, and the policies take their defaults from it.

Light on purpose (no torch import): the launcher's option parsing imports it.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, field
from typing import Any


def option(default: Any, help: str, value_range: tuple[float, float], aliases: tuple[str, ...] = ()) -> Any:
    """A ControllerOptions field with its meaning, its allowed range (inclusive) and older flag spellings."""
    return field(default=default, metadata={"help": help, "range": value_range, "aliases": aliases})


@dataclass(frozen=True)
class ControllerOptions:
    """Every tunable option of the classical and model-predictive controllers, and the learned ones' calibration."""

    constant_sigma: float = option(0.18, "constant: the coolant speed (0.18 is the best constant on the default "
                                   "plant)", (0.0, 1.0), aliases=("--sigma",))
    bang_bang_set_point: float = option(0.0, "bang-bang: mean pack temperature it holds", (-1e6, 1e6))
    bang_bang_band: float = option(0.0, "bang-bang: hysteresis half-width (full cooling above set point + band, "
                                   "none below set point - band, held in between)", (0.0, 1e6))
    kp: float = option(1.0, "pi: proportional gain on the mean pack temperature", (-1e6, 1e6))
    ki: float = option(10.0, "pi: integral gain (conditional integration against wind-up)", (-1e6, 1e6))
    mpc_horizon: float = option(2.0, "mpc: time planned ahead [s of plant time; horizon / dt steps]",
                                (1e-6, 1e3), aliases=("--horizon",))
    mpc_replan_interval: float = option(0.1, "mpc: time between re-plans [s of plant time]", (1e-6, 1e3),
                                        aliases=("--replan-interval",))
    mpc_iterations: int = option(30, "mpc: L-BFGS-B iterations per re-plan", (1, 100000))
    mpc_segment: float = option(0.1, "mpc: time sigma is held constant within a plan [s of plant time]", (1e-6, 1e3))
    probe_amplitude: float = option(0.3, "probe: the PRBS excitation added to PI's sigma", (0.0, 1.0))
    probe_hold: float = option(0.5, "probe: PRBS clock [s]; at each tick the sign flips with probability 1/2",
                               (1e-6, 1e6))
    probe_limit: float = option(1.5, "probe: no excitation while |mean pack temperature| exceeds this (PI alone "
                                "brings it back)", (0.0, 1e6))
    probe_seed: int = option(0, "probe: seed of the PRBS", (0, 2**31 - 1))
    calibration_ics: int = option(24, "plant-aware hjbppo and hjb-greedy: tuning ICs of the plant's model on which "
                                  "each chooses its trigger for the plant at start (24: 1-8 s on an idle 2-core "
                                  "machine, more with more); 0: the checkpoint's own", (0, 500))

    def __post_init__(self) -> None:
        for item in dataclasses.fields(self):
            value, (low, high) = getattr(self, item.name), item.metadata["range"]
            number_types = (int,) if item.type == "int" else (int, float)
            if isinstance(value, bool) or not isinstance(value, number_types) or not low <= value <= high:
                kind = "an integer" if item.type == "int" else "a number"
                raise ValueError(f"controller option {item.name} must be {kind} in [{low:g}, {high:g}], "
                                 f"got {value!r}")
        if self.mpc_replan_interval > self.mpc_horizon:
            raise ValueError(f"controller option mpc_replan_interval ({self.mpc_replan_interval:g} s) must not exceed "
                             f"mpc_horizon ({self.mpc_horizon:g} s)")

    @classmethod
    def fields(cls) -> tuple[dataclasses.Field, ...]:
        return dataclasses.fields(cls)

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser, defaults: bool = True) -> None:
        """One flag per option (--constant-sigma, --kp, ...; older spellings as aliases). ``defaults=False``:
        a flag not given stays None (the launcher then leaves the node's parameter file in charge)."""
        group = parser.add_argument_group("controller options")
        for item in cls.fields():
            flag = "--" + item.name.replace("_", "-")
            kind = int if item.type == "int" else float
            low, high = item.metadata["range"]
            group.add_argument(flag, *item.metadata["aliases"], dest=item.name, type=kind,
                               default=item.default if defaults else None,
                               help=f"{item.metadata['help']} [{low:g}, {high:g}] (default {item.default})")

    @classmethod
    def from_arguments(cls, args: argparse.Namespace) -> "ControllerOptions":
        """The options given on a command line built by add_arguments (defaults where a flag was not given)."""
        given = {item.name: getattr(args, item.name) for item in cls.fields() if getattr(args, item.name) is not None}
        return cls(**given)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


DEFAULT_OPTIONS = ControllerOptions()

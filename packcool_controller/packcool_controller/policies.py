"""The learned controllers, the factory of every controller and the controlled plant as its states describe it.

One interface for every controller (classical.Policy): ``policy.reset(batch_size)`` at the start of
episodes, then ``policy(u, w) -> sigma`` once per step (u, w of shape (B, nx) on the controlled
plant's nodes). ``make_policy(name, plant, ...)`` builds one for the plant it controls; learned
policies map that plant's states onto their checkpoint's grid themselves. The classical ones live
in classical.py, MPC in mpc.py, the greedy law in greedy.py. No ROS import.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from packcool_controller.calibration import ACTOR_TRIGGERS, GREEDY_TRIGGERS, Calibration, calibrate
from packcool_controller.checkpoint import (
    POLICY_ALGORITHMS,
    Checkpoint,
    CheckpointError,
    check_algorithm,
    check_trigger,
    load_for_policy,
)
from packcool_controller.classical import BangBangPolicy, ConstantPolicy, PIPolicy, Policy, ProbePolicy, hysteresis
from packcool_controller.greedy import greedy_sigma, switching_function
from packcool_controller.grids import GridMap
from packcool_controller.mlp_math import FlatMLP
from packcool_controller.names import POLICY_NAMES
from packcool_controller.networks import plant_features
from packcool_controller.options import DEFAULT_OPTIONS, ControllerOptions
from packcool_sim.plant import (
    POSITIONAL_PARAMETERS,
    PlantConfigError,
    PlantParameters,
    decode_parameter,
    encode_parameter,
)


def _grid_note(grid_map: GridMap | None, source_nodes: int, checkpoint: Checkpoint) -> str:
    """How states reach the checkpoint's grid, for the mismatch warning."""
    if grid_map is None:
        return f"states on the checkpoint's own {checkpoint.plant.nx} nodes"
    return grid_map.note(source_nodes, checkpoint.plant.nx)


def _input_note(checkpoint: Checkpoint, network: str) -> str:
    """What the network knows of the plant, for the adaptation line."""
    if checkpoint.plant_inputs:
        return f"{network} reads the plant's {', '.join(checkpoint.plant_inputs)} (plant-aware)"
    return f"{network} runs as trained (it reads no plant parameters)"


class ActorPolicy:
    """Deterministic mean of a trained actor (PPO or HJBPPO): sigma = (mu + 1)/2; with the checkpoint's
    ``trigger`` (on, off) a Schmitt trigger on mu instead: sigma = 1 from when mu rises above ``on`` until it falls
    below ``off``, else 0 (one bit of memory per row, cleared by ``reset``): the actor's mean hesitates near its
    switching boundary (fractional sigma, pulses a step early or late) and the trigger makes the pulse train
    clean (its thresholds are chosen on distill's validation plants).

    ``grid``: node positions of the states it will get (default: the plant's nodes, the checkpoint's
    plant's without ``plant``); states on other nodes are mapped onto the checkpoint's grid first
    (grids.GridMap).
    """

    def __init__(self, checkpoint: Checkpoint, name: str, grid: np.ndarray | None = None,
                 plant: PlantParameters | None = None) -> None:
        if checkpoint.actor is None:
            raise CheckpointError(f"{checkpoint.path}: {checkpoint.algorithm} checkpoint has no actor")
        self.name, self.checkpoint, self.actor = name, checkpoint, checkpoint.actor
        self.plant = checkpoint.plant if plant is None else plant
        grid = self.plant.x if grid is None else np.asarray(grid, dtype=np.float64)
        if len(grid) != self.plant.nx:
            raise ValueError(f"grid has {len(grid)} nodes, the plant {self.plant.nx}")
        self.grid_map = GridMap.between(grid, checkpoint.plant.x)
        self.features = plant_features(self.plant, checkpoint.plant_inputs)
        self.trigger, self.cooling = checkpoint.trigger, np.zeros(1, dtype=bool)      # starts not cooling
        if self.trigger is not None:
            check_trigger(self.trigger, True, checkpoint.path or Path("<checkpoint>"))
        self.input_note = f"{_grid_note(self.grid_map, len(grid), checkpoint)}; {_input_note(checkpoint, 'the actor')}"
        trigger = "" if self.trigger is None else (f"; its mean through a trigger (cools above {self.trigger[0]:g}, "
                                                   f"stops below {self.trigger[1]:g})")
        self.adaptation = f"{self.input_note}{trigger}"

    def reset(self, batch_size: int) -> None:
        self.cooling = np.zeros(batch_size, dtype=bool)

    @torch.no_grad()
    def __call__(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        mean = self.mean(u, w)
        if self.trigger is None:
            return np.clip((mean + 1.0) / 2.0, 0.0, 1.0)
        one_state = np.ndim(mean) == 0                    # (nx,) states: one decision, as the mean gives
        mean = np.atleast_1d(mean)
        if self.cooling.shape != mean.shape:
            self.reset(len(mean))
        on, off = self.trigger
        self.cooling = hysteresis(mean, on, off, self.cooling)
        sigma = np.where(np.isnan(on), np.clip((mean + 1.0) / 2.0, 0.0, 1.0), self.cooling)   # NaN: a row untriggered
        sigma = np.where(np.isnan(mean), np.nan, sigma)
        return sigma[0] if one_state else sigma

    @torch.no_grad()
    def mean(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """The actor's mean mu per row of (B, nx) states on the plant's nodes."""
        u, w = torch.from_numpy(np.asarray(u, dtype=np.float64)), torch.from_numpy(np.asarray(w, dtype=np.float64))
        if self.grid_map is not None:
            u, w = self.grid_map.states(u, w, self.plant.inlet_temperature)
        features = self.features.expand(*u.shape[:-1], len(self.features))
        return self.actor(torch.cat([u, w, features], dim=-1)).squeeze(-1).numpy()


class HJBGreedyPolicy:
    """The greedy law (packcool_controller.greedy) on a trained critic V.

    ``plant`` is the controlled plant (default: the checkpoint's) and ``grid`` its node positions
    (default plant.x): B W is that plant's v w_x (upwind, with its inlet U), V the critic on the
    checkpoint's grid at the resampled state (see ``greedy.switching_function``). ``trigger`` (on, off),
    set by calibration: a Schmitt trigger on the critic's normalised gain from cooling -grad_W V . B W / |V|
    (cool once it rises above ``on``, stop once it falls below ``off``) instead of its sign.
    """

    def __init__(self, checkpoint: Checkpoint, name: str = "hjb-greedy", plant: PlantParameters | None = None,
                 grid: np.ndarray | None = None) -> None:
        self.name, self.checkpoint, self.critic = name, checkpoint, FlatMLP(checkpoint.critic)
        self.plant = checkpoint.plant if plant is None else plant
        grid = self.plant.x if grid is None else np.asarray(grid, dtype=np.float64)
        if len(grid) != self.plant.nx:
            raise ValueError(f"grid has {len(grid)} nodes, the plant {self.plant.nx}")
        self.grid_map = GridMap.between(grid, checkpoint.plant.x)
        self.features = plant_features(self.plant, checkpoint.plant_inputs) if checkpoint.plant_inputs else None
        self.trigger, self.cooling = None, np.zeros(1, dtype=bool)
        self.input_note = (f"{_grid_note(self.grid_map, len(grid), checkpoint)} for V; B W is the plant's v w_x on "
                           f"its {self.plant.nx} nodes (v = {self.plant.coolant_speed:g}, inlet U = "
                           f"{self.plant.inlet_temperature:g}); {_input_note(checkpoint, 'V')}")
        self.adaptation = self.input_note

    def reset(self, batch_size: int) -> None:
        self.cooling = np.zeros(batch_size, dtype=bool)

    @torch.no_grad()
    def __call__(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        observation = torch.from_numpy(np.concatenate([np.asarray(u, dtype=np.float64),
                                                       np.asarray(w, dtype=np.float64)], axis=-1))
        if self.trigger is None:
            return greedy_sigma(self.critic, observation, self.plant, self.grid_map, self.features).numpy()
        value, switch = switching_function(self.critic, observation, self.plant, self.grid_map, features=self.features)
        gain = np.atleast_1d((-switch / value.squeeze(-1).abs().clamp_min(1e-12)).numpy())   # V = 0: the sign
        if self.cooling.shape != gain.shape:
            self.reset(len(gain))
        on, off = self.trigger
        self.cooling = hysteresis(gain, on, off, self.cooling)
        sigma = np.where(np.isnan(on), (gain > 0.0).astype(np.float64), self.cooling)        # NaN: the sign law
        sigma = np.where(np.isnan(gain), np.nan, sigma)
        return sigma[0] if observation.ndim == 1 else sigma


def make_policy(name: str, plant: PlantParameters, checkpoint: str | Path | Checkpoint | None = None, *,
                grid: np.ndarray | None = None, options: ControllerOptions = DEFAULT_OPTIONS,
                asynchronous: bool = False) -> Policy:
    """Build the controller ``name`` for the plant it controls.

    ``plant``: the controlled plant (its nx, dt and physical parameters); ``grid``: its states' node
    positions (default plant.x). Learned policies take ``checkpoint`` (a path, a loaded Checkpoint, or
    None for the shipped one), refused when of another algorithm (checkpoint.POLICY_ALGORITHMS), and
    map the plant's states onto the checkpoint's grid themselves; constant, pi and mpc take their
    options from ``options``; mpc models ``plant`` and, ``asynchronous``, re-plans in a background
    thread (for a realtime plant: see mpc.py; the other policies ignore it).
    """
    if checkpoint is not None and name not in POLICY_ALGORITHMS:
        raise ValueError(f"policy {name} takes no checkpoint (the learned policies do: "
                         f"{', '.join(POLICY_ALGORITHMS)})")
    if name == "constant":
        return ConstantPolicy(options.constant_sigma)
    if name == "pi":
        return PIPolicy(plant.dt, kp=options.kp, ki=options.ki)
    if name == "bang-bang":
        return BangBangPolicy(options.bang_bang_set_point, options.bang_bang_band)
    if name == "probe":
        return ProbePolicy(plant.dt, amplitude=options.probe_amplitude, hold=options.probe_hold,
                           limit=options.probe_limit, seed=options.probe_seed, kp=options.kp, ki=options.ki)
    if name == "mpc":
        from packcool_controller.mpc import MPCPolicy  # the optimiser's compiled kernels load only when needed

        return MPCPolicy(plant, horizon=options.mpc_horizon, replan_interval=options.mpc_replan_interval,
                         segment=options.mpc_segment, iterations=options.mpc_iterations,
                         initial_sigma=options.constant_sigma, kp=options.kp, ki=options.ki,
                         asynchronous=asynchronous)
    if name in POLICY_ALGORITHMS:
        if isinstance(checkpoint, Checkpoint):
            loaded = check_algorithm(checkpoint, name)
        else:
            loaded = load_for_policy(checkpoint, name)
        if name == "hjb-greedy" or (name == "hjb-vi" and loaded.actor is None):
            policy = HJBGreedyPolicy(loaded, name, plant, grid)
        else:
            policy = ActorPolicy(loaded, name, plant.x if grid is None else grid, plant)
        return calibrate_for_plant(policy, name, plant, options.calibration_ics)
    raise ValueError(f"unknown policy {name!r}; choose from {', '.join(POLICY_NAMES)}")


CALIBRATED = ("hjbppo", "hjb-greedy")     # plant-aware, they choose their trigger on the plant's model (calibration.py)
_CALIBRATIONS: dict[tuple, tuple[Checkpoint, Calibration]] = {}


def calibrate_for_plant(policy: Policy, name: str, plant: PlantParameters, ics: int, cache: bool = True) -> Policy:
    """``policy`` (hjbppo or hjb-greedy on a plant-aware checkpoint, built for ``plant``) with the trigger that
    calibration.calibrate chooses for ``plant`` on ``ics`` tuning ICs; any other policy, or ics 0, as it is.
    ``cache``: computed once per checkpoint object and plant in a process (the controller node rebuilds its
    policy when a plant reports itself); a caller whose networks change in place (fine_tune) passes False."""
    checkpoint = getattr(policy, "checkpoint", None)
    if name not in CALIBRATED or not ics or checkpoint is None or not checkpoint.plant_inputs:
        return policy
    key = (id(checkpoint), name, plant, ics)
    if not cache or key not in _CALIBRATIONS:
        if name == "hjb-greedy":
            fresh, candidates = HJBGreedyPolicy(checkpoint, name, plant), GREEDY_TRIGGERS
        else:
            fresh, candidates = ActorPolicy(checkpoint, name, plant.x, plant), ACTOR_TRIGGERS
        calibration = calibrate(fresh, plant, candidates, ics)
        if not cache:
            return _calibrated(policy, calibration)
        if len(_CALIBRATIONS) >= 64:
            _CALIBRATIONS.clear()
        _CALIBRATIONS[key] = (checkpoint, calibration)      # the checkpoint kept alive: its id stays its own
    return _calibrated(policy, _CALIBRATIONS[key][1])


def _calibrated(policy: Policy, calibration: Calibration) -> Policy:
    policy.trigger, policy.calibration = calibration.trigger, calibration
    policy.adaptation = f"{policy.input_note}; {calibration.note()}"
    return policy


# ------------------------------------------------------------------------------------------------
# The controlled plant as its states describe it
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ReportedPlant:
    """What a PackState says about its plant: node count, grid, control period, name and its parameters by
    name (PlantParameters field names; an old positional [D, R, U, k] report is read as those four). The
    controller builds its policy from this, not from plant.yaml."""

    nx: int
    x0: float
    dx: float
    dt: float
    name: str
    parameter_names: tuple[str, ...] = ()
    parameter_values: tuple[float, ...] = ()
    positional: tuple[float, ...] = ()       # PackState.plant_parameters, read where no names are given

    @classmethod
    def of_state(cls, message) -> ReportedPlant:
        """What a state says of its plant: a PackState (rclpy, rosbags) or packcool_ros.wire.State."""
        return cls(nx=len(message.u), x0=message.x0, dx=message.dx, dt=message.dt, name=message.plant,
                   parameter_names=tuple(message.parameter_names),
                   parameter_values=tuple(message.parameter_values.tolist()),
                   positional=tuple(message.plant_parameters.tolist()))

    @property
    def grid(self) -> np.ndarray:
        return self.x0 + self.dx * np.arange(self.nx)

    @property
    def named(self) -> tuple[tuple[str, ...], tuple[float, ...]]:
        """(names, values) reported, the positional form translated."""
        if self.parameter_names or self.parameter_values:
            return self.parameter_names, self.parameter_values
        return (POSITIONAL_PARAMETERS, self.positional) if len(self.positional) == len(POSITIONAL_PARAMETERS) else ((), ())

    @property
    def unknown_parameters(self) -> tuple[str, ...]:
        """Reported names that are no PlantParameters field: ignored, with one warning."""
        known = set(PlantParameters.reported_names())
        return tuple(name for name in self.named[0] if name not in known)

    def problem(self) -> str | None:
        """Why these values cannot describe a plant (one line), or None."""
        if self.nx < 3:
            return f"u and w have {self.nx} nodes: need at least 3"
        if not (np.isfinite(self.x0) and np.isfinite(self.dx) and self.dx > 0):
            return f"grid x0 = {self.x0}, dx = {self.dx}: need finite values and dx > 0"
        if not (np.isfinite(self.dt) and self.dt > 0):
            return f"dt = {self.dt}: need a finite control period > 0"
        if len(self.parameter_names) != len(self.parameter_values):
            return (f"{len(self.parameter_names)} parameter_names but {len(self.parameter_values)} parameter_values: "
                    "need one value per name")
        if len(set(self.parameter_names)) != len(self.parameter_names):
            return f"parameter_names {list(self.parameter_names)} name a parameter twice"
        if not self.parameter_names and len(self.positional) not in (0, len(POSITIONAL_PARAMETERS)):
            return f"plant_parameters {list(self.positional)}: need [D, R, U, k] or nothing (or report them by name)"
        values = self.named[1]
        if not np.all(np.isfinite(values)):
            return f"plant parameters {dict(zip(*self.named))}: need finite values"
        return None

    def parameters_for(self, configured: PlantParameters) -> PlantParameters:
        """``configured`` (the controller's plant.* parameters) with nx, dt and the reported parameters; what
        states do not carry stays configured. No stepper limit applies: the controller integrates nothing.
        Raises PlantConfigError for values no plant can have."""
        base = configured.from_dict(configured.to_dict() | {"nx": self.nx, "dt": self.dt, "fourier_modes":
                                                             min(configured.fourier_modes, self.nx)},
                                    stepper_limit=False)
        names, values = self.named
        return base.with_report(names, values)[0]

    def source_note(self) -> str:
        """One line on where the controller's plant parameters come from."""
        names = [name for name in self.named[0] if name not in self.unknown_parameters]
        if not names:
            known = "no parameters" if not self.named[0] else "no parameters this controller knows"
            return f"the plant reports {known}: using the plant.* parameters (plant.yaml or the defaults)"
        kind = "by name" if self.parameter_names else "positionally as [D, R, U, k]"
        return (f"plant parameters as the plant reports them ({kind}: {', '.join(names)}); the rest from the "
                "plant.* parameters")


def plant_differences(reported: ReportedPlant, other: PlantParameters) -> list[str]:
    """What in ``reported`` differs from ``other`` (grid [0, 1] with other.nx nodes), each 'what reported vs other'."""
    differences = []
    if reported.nx != other.nx or abs(reported.x0) > 1e-12 or abs(reported.dx - other.dx) > 1e-12:
        differences.append(f"grid {reported.nx} nodes from x0 {reported.x0:g} dx {reported.dx:g} vs {other.nx} "
                           f"nodes from 0 dx {other.dx:g}")
    if abs(reported.dt - other.dt) > 1e-12:
        differences.append(f"dt {reported.dt:g} vs {other.dt:g}")
    known = set(PlantParameters.reported_names())
    for name, seen in zip(*reported.named):
        if name not in known:
            continue
        try:
            value = encode_parameter(name, getattr(other, name))
        except ValueError:
            continue
        if not np.isclose(seen, value, rtol=1e-9, atol=1e-12):
            differences.append(f"{name} {decode_or_value(name, seen)} vs {getattr(other, name)}")
    return differences


def decode_or_value(name: str, value: float) -> object:
    """A reported value as the plant means it (a kind's name), for messages."""
    try:
        return decode_parameter(name, value)
    except PlantConfigError:
        return value


def unreported_inputs(policy: Policy, reported: ReportedPlant) -> tuple[str, ...]:
    """The plant inputs of a plant-aware policy's checkpoint that the plant does not report (dt always comes
    with its states): the policy reads the plant.* values for them."""
    checkpoint = getattr(policy, "checkpoint", None)
    inputs = checkpoint.plant_inputs if checkpoint is not None else ()
    return tuple(name for name in inputs if name != "dt" and name not in reported.named[0])


def mismatch_warning(policy: Policy, reported: ReportedPlant, configured: PlantParameters) -> str | None:
    """One line naming how the plant differs from the policy's checkpoint and from the plant.* parameters,
    and what the policy does about it; None when nothing differs."""
    parts = []
    checkpoint = getattr(policy, "checkpoint", None)
    from_checkpoint = plant_differences(reported, checkpoint.plant) if checkpoint is not None else []
    if from_checkpoint:
        parts.append(f"differs from the {checkpoint.algorithm} checkpoint's plant: " + ", ".join(from_checkpoint))
    if differences := plant_differences(reported, configured):
        listed = " in the same way" if differences == from_checkpoint else ": " + ", ".join(differences)
        parts.append(f"differs from the plant.* parameters (plant.yaml or the defaults){listed}; "
                     "the plant's own values are used")
    if not parts:
        return None
    adaptation = getattr(policy, "adaptation", "built for the plant's reported values")
    return f"plant '{reported.name}' " + "; ".join(parts) + f". {policy.name}: {adaptation}"

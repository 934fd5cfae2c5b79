"""packcool-design: controllers for one plant file, designed and scored on its model; a parameter file for the best.

    packcool-design --plant plant.yaml --out DIR [--minutes M] [--ics N] [--optimum-ics K]
                    [--mpc-horizon-seconds S] [--controllers pi-tuned thermostat mpc hjb-greedy hjbppo]

Candidates: packcool's PI as shipped (the bar), PI with gains tuned on the model, a thermostat (bang-bang with
a set point and a hysteresis band tuned on the model), MPC on the model with a horizon in seconds, the shipped
HJB-greedy and HJBPPO controllers with the plant's parameters, and those two fine-tuned on the model for M
minutes of wall time (packcool_trainer.fine_tune; checkpoints DIR/hjb-greedy.pt and DIR/hjbppo.pt). Tuning and
fine-tuning use one set of initial conditions, scoring another (held out). Each is scored on the model against
PI and against the model's open-loop optimum; the table goes to stdout and DIR/design.json, and
DIR/controller.yaml is a parameter file for ``packcool-controller --ros-args --params-file
DIR/controller.yaml`` that runs the best candidate on the model, with the plant's parameters as ``plant.*``
(what a plant that reports nothing needs).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import yaml
from scipy.optimize import minimize

from packcool_controller.checkpoint import CheckpointError, load_checkpoint
from packcool_controller.classical import BangBangPolicy, PIPolicy, Policy, tune_thermostat
from packcool_controller.initial_conditions import tuning_coefficients
from packcool_controller.options import DEFAULT_OPTIONS, ControllerOptions
from packcool_sim.cli import quiet_broken_pipe
from packcool_sim.plant import PlantParameters, Stepper, sample_coefficients

SCORING_SEED = 2000     # never initial_conditions.TUNING_SEED's ICs: a controller is not scored where it was tuned
PI_GRID = (np.geomspace(0.25, 64.0, 9), np.geomspace(0.5, 128.0, 9))      # kp, ki before Nelder-Mead
DEFAULT_MINUTES = 5.0      # fine-tuning: the whole design then fits in 15 min on a 2-core machine


@dataclass
class Candidate:
    """One designed controller: its policy name, the options that make it, and its score on the model."""

    label: str
    policy: str
    options: dict[str, float]
    rewards: np.ndarray                  # per scoring IC, on the model
    seconds: float                       # design + scoring time
    checkpoint: Path | None = None       # a learned controller's own checkpoint (None: the shipped one)

    @property
    def mean(self) -> float:
        return float(np.mean(self.rewards))


def score(policy: Policy, params: PlantParameters, coefficients: np.ndarray) -> np.ndarray:
    """Cumulative reward of each IC on the model (sub-stepped where v dt / dx > 1)."""
    from packcool_controller.evaluate import evaluate_policy

    return evaluate_policy(policy, coefficients, params, plant=Stepper(params, substep=True)).per_ic


def tune(make: Callable[[np.ndarray], Policy], grid: list[np.ndarray], params: PlantParameters,
         coefficients: np.ndarray, default: tuple[float, ...],
         refine: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:
    """The best of the default and the grid's points by mean reward on the tuning ICs, then Nelder-Mead from it
    in the variables ``refine`` maps back (None: that point as is). Never worse than the default there."""
    def cost(point: np.ndarray) -> float:
        return -float(np.mean(score(make(point), params, coefficients)))

    points = [np.array(default, dtype=float)] + [np.array(point) for point in itertools.product(*grid)]
    best_cost, best = min(((cost(point), point) for point in points), key=lambda entry: entry[0])
    if refine is None:
        return best
    result = minimize(lambda z: cost(refine(z)), np.log(best), method="Nelder-Mead",
                      options={"maxfev": 60, "xatol": 1e-2, "fatol": 1e-3 * abs(best_cost)})
    return refine(result.x) if result.fun < best_cost else best


CONTROLLERS = ("pi", "pi-tuned", "thermostat", "mpc", "hjb-greedy", "hjbppo")


def design(params: PlantParameters, ics: int = 8, mpc_horizon_seconds: float = 2.0,
           controllers: tuple[str, ...] = CONTROLLERS, progress: Callable[[str], None] = print,
           minutes: float = 0.0, out: Path | None = None) -> list[Candidate]:
    """The candidates named in ``controllers`` (PI as shipped always: the bar), tuned on ``ics`` tuning ICs and
    scored on ``ics`` others, best first; the learned ones also fine-tuned for ``minutes`` (checkpoints in ``out``)."""
    from packcool_controller.mpc import MPCPolicy
    from packcool_controller.policies import make_policy

    tuning = tuning_coefficients(params, ics)
    scoring = sample_coefficients(np.random.default_rng(SCORING_SEED), params, ics)
    candidates = []

    def add(label: str, policy_name: str, options: dict[str, float], build: Callable[[], Policy],
            checkpoint: Path | None = None) -> None:
        started = time.monotonic()
        policy = build()
        rewards = score(policy, params, scoring)
        candidates.append(Candidate(label, policy_name, options, rewards, time.monotonic() - started, checkpoint))
        progress(f"  {label:26s} {np.mean(rewards):12.2f}  ({time.monotonic() - started:.1f} s)")

    add("pi (packcool's gains)", "pi", {"kp": DEFAULT_OPTIONS.kp, "ki": DEFAULT_OPTIONS.ki}, lambda: PIPolicy(params.dt))
    gains: dict[str, float] = {}

    def tuned_pi() -> Policy:
        kp, ki = tune(lambda point: PIPolicy(params.dt, kp=point[0], ki=point[1]), list(PI_GRID), params, tuning,
                      (DEFAULT_OPTIONS.kp, DEFAULT_OPTIONS.ki), refine=np.exp)
        gains.update(kp=float(kp), ki=float(ki))
        return PIPolicy(params.dt, kp=kp, ki=ki)

    if "pi-tuned" in controllers:
        add("pi (tuned on the model)", "pi", gains, tuned_pi)
    thermostat: dict[str, float] = {}

    def tuned_thermostat() -> Policy:
        set_point, band = tune_thermostat(Stepper(params, substep=True), tuning, params.episode_steps)
        thermostat.update(bang_bang_set_point=float(set_point), bang_bang_band=float(band))
        return BangBangPolicy(set_point, band)

    if "thermostat" in controllers:
        add("thermostat (tuned)", "bang-bang", thermostat, tuned_thermostat)
    replan = max(DEFAULT_OPTIONS.mpc_replan_interval, params.dt)        # seconds of plant time, >= one step
    horizon = max(mpc_horizon_seconds, replan)
    mpc_options = {"mpc_horizon": horizon, "mpc_replan_interval": replan, "mpc_segment": replan}
    if "mpc" in controllers:
        add(f"mpc ({mpc_horizon_seconds:g} s horizon)", "mpc", mpc_options,
            lambda: MPCPolicy(params, horizon=horizon, replan_interval=replan, segment=replan))
    for name in ("hjb-greedy", "hjbppo"):
        if name in controllers:
            add(f"{name} (shipped)", name, {}, lambda name=name: make_policy(name, params))
    if minutes > 0 and {"hjb-greedy", "hjbppo"} & set(controllers):
        for stage in fine_tuned(params, tuning, minutes, out, progress):
            if stage.name in controllers and stage.improved:       # else the same network as the shipped row
                add(f"{stage.name} (fine-tuned)", stage.name, {},
                    lambda stage=stage: make_policy(stage.name, params, load_checkpoint(stage.path)), stage.path)
    return sorted(candidates, key=lambda candidate: -candidate.mean)


def fine_tuned(params: PlantParameters, tuning: np.ndarray, minutes: float, out: Path | None,
               progress: Callable[[str], None]) -> list:
    """The shipped learned controllers fine-tuned on the model for ``minutes`` (fine_tune's stages; none, with a
    note, for a plant whose model needs sub-steps)."""
    from packcool_trainer.fine_tune import fine_tune

    if out is None:
        raise ValueError("fine-tuning needs a folder for its checkpoints")
    if params.substeps > 1:
        progress(f"  note: no fine-tuning: v dt / dx = {params.courant_number:.3g} > 1 needs sub-steps, which "
                 f"the training rollouts do not take")
        return []
    progress(f"  fine-tuning hjb-greedy, then hjbppo, on the model for {minutes:g} min (tuning ICs):")
    stages = fine_tune(params, lambda policy: float(np.mean(score(policy, params, tuning))), 60.0 * minutes, out,
                       progress)
    for stage in stages:
        rounds = f"{stage.rounds} round" + ("s" if stage.rounds != 1 else "")
        progress(f"  {stage.name}: {rounds} in {stage.seconds:.0f} s, tuning ICs {stage.shipped:.2f} shipped -> "
                 f"{stage.tuned:.2f}" + ("" if stage.improved else " (the shipped one kept)"))
    return stages


def optimum(params: PlantParameters, ics: int, count: int) -> np.ndarray | None:
    """The model's open-loop optimum on the first ``count`` scoring ICs (cached), None where the plant needs
    sub-steps (the optimiser runs the stepper at the plant's own dt)."""
    if count <= 0 or params.substeps > 1:
        return None
    from packcool_controller.optimal import optimal_control

    scoring = sample_coefficients(np.random.default_rng(SCORING_SEED), params, ics)[:count]
    return optimal_control(scoring, params).per_ic


def controller_file(best: Candidate, params: PlantParameters) -> str:
    """A packcool-controller parameter file that runs ``best`` with the plant's parameters as plant.*."""
    options = ControllerOptions(**{name: value for name, value in best.options.items()})
    given = {name: value for name, value in dataclasses.asdict(options).items() if name in best.options}
    if best.checkpoint is not None:
        given["checkpoint"] = str(best.checkpoint.resolve())
    document = {"/**": {"ros__parameters": {"policy": best.policy, **given, "plant": params.to_dict()}}}
    return (f"# Written by packcool-design: {best.label}, mean reward {best.mean:.2f} on the model.\n"
            + yaml.safe_dump(document, sort_keys=False))


def report(candidates: list[Candidate], optimal: np.ndarray | None) -> list[dict[str, object]]:
    """One row per candidate: mean reward on the model, against PI's and the optimum's (on the same ICs)."""
    pi = next(candidate for candidate in candidates if candidate.label.startswith("pi (packcool"))
    rows = []
    for candidate in candidates:
        row = {"controller": candidate.label, "policy": candidate.policy, "options": candidate.options,
               "mean_reward": candidate.mean, "vs_pi_percent": 100.0 * (candidate.mean - pi.mean) / abs(pi.mean),
               "seconds": candidate.seconds}
        if candidate.checkpoint is not None:
            row["checkpoint"] = str(candidate.checkpoint)
        if optimal is not None:
            own = candidate.rewards[: len(optimal)]
            row["gap_to_optimum_percent"] = float(100.0 * np.mean((optimal - own) / np.abs(optimal)))
        rows.append(row)
    return rows


@quiet_broken_pipe
def main(argv: list[str] | None = None) -> int:
    from packcool_sim.config import ConfigError, defaulted_physics, load_plant

    parser = argparse.ArgumentParser(prog="packcool-design", description=__doc__.splitlines()[0])
    parser.add_argument("--plant", type=Path, required=True, help="the plant file (packcool-identify's --out)")
    parser.add_argument("--out", type=Path, required=True, help="folder for controller.yaml and design.json")
    parser.add_argument("--minutes", type=float, default=DEFAULT_MINUTES,
                        help=f"wall time for fine-tuning hjb-greedy and hjbppo on the model (0: none; default "
                             f"{DEFAULT_MINUTES:g})")
    parser.add_argument("--ics", type=int, default=8, help="initial conditions for tuning, and as many others for "
                                                          "scoring (default 8)")
    parser.add_argument("--optimum-ics", type=int, default=3,
                        help="scoring ICs on which the model's open-loop optimum is computed (0: none; ~20 s each "
                             "at 1000 steps, cached)")
    parser.add_argument("--mpc-horizon-seconds", type=float, default=2.0, help="MPC's horizon in plant seconds")
    parser.add_argument("--controllers", nargs="+", choices=CONTROLLERS, default=list(CONTROLLERS),
                        help="the candidates (default: all; pi as shipped is always scored, the bar)")
    args = parser.parse_args(argv)
    if args.ics < 1:
        parser.error(f"--ics must be >= 1, got {args.ics}")
    if not 0 <= args.optimum_ics <= args.ics:
        parser.error(f"--optimum-ics must lie in [0, --ics = {args.ics}], got {args.optimum_ics}")
    if not (np.isfinite(args.minutes) and 0 <= args.minutes <= 24 * 60):
        parser.error(f"--minutes must be a number of minutes in [0, 1440], got {args.minutes}")
    if not (np.isfinite(args.mpc_horizon_seconds) and args.mpc_horizon_seconds > 0):
        parser.error(f"--mpc-horizon-seconds must be a positive number, got {args.mpc_horizon_seconds}")
    try:
        params = load_plant(args.plant, stepper_limit=False)
        try:
            args.out.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise ValueError(f"cannot create the output folder {args.out}: {error.strerror or error}") from None
        if defaulted := defaulted_physics(args.plant):
            print(f"note: {args.plant} does not give {', '.join(defaulted)}; packcool's defaults are used: "
                  + ", ".join(f"{name} {getattr(params, name)}" for name in defaulted), file=sys.stderr)
        print(f"designing for {args.plant}: {params.nx} nodes, dt {params.dt:g} s, {params.episode_steps} steps; "
              f"tuning on {args.ics} ICs, scoring on {args.ics} others (mean reward on the model)", flush=True)
        candidates = design(params, args.ics, args.mpc_horizon_seconds, tuple(args.controllers),
                            progress=lambda line: print(line, flush=True), minutes=args.minutes, out=args.out)
        optimal = optimum(params, args.ics, args.optimum_ics)
        if optimal is None and args.optimum_ics:
            print(f"note: no optimum: v dt / dx = {params.courant_number:.3g} > 1 needs sub-steps, which the "
                  f"optimiser does not take", file=sys.stderr)
        rows = report(candidates, optimal)
        print(f"\n{'controller':26s} {'mean reward':>12s} {'vs PI':>8s} {'gap to optimum':>15s}   (+ vs PI: better)")
        for row in rows:
            gap = f"{row['gap_to_optimum_percent']:14.1f}%" if "gap_to_optimum_percent" in row else f"{'-':>15s}"
            print(f"{row['controller']:26s} {row['mean_reward']:12.2f} {row['vs_pi_percent']:+7.1f}% {gap}")
        if optimal is not None:
            print(f"{'open-loop optimum':26s} {float(np.mean(optimal)):12.2f}  (first {len(optimal)} scoring ICs)")
        (args.out / "design.json").write_text(json.dumps({"plant": str(args.plant), "rows": rows,
                                                          "optimum": None if optimal is None else optimal.tolist()},
                                                         indent=1))
        (args.out / "controller.yaml").write_text(controller_file(candidates[0], params))
        print(f"\nbest on the model: {candidates[0].label}\nparameter file: "
              f"{args.out / 'controller.yaml'}\nrun it: packcool-controller --ros-args -r __ns:=/your_plant "
              f"--params-file {args.out / 'controller.yaml'}")
    except BrokenPipeError:
        raise                              # stdout's reader went away: quiet_broken_pipe's
    except (ConfigError, CheckpointError, ValueError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted: nothing written for the candidates not yet scored", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Score a controller on a file of initial conditions: 1000-step episodes, batched over the ICs.

    python -m packcool_controller.evaluate --policy pi --ics tests/data/ics_public.npz [--json]

Prints mean, std and per-IC cumulative reward (reward -dx sum u^2 per step); with --json the last
line is {"policy", "mean", "std", "per_ic"}. Given the open-loop optimum (``--optimal`` computes it
or reads it from the cache of packcool_controller.optimal, ``--optimal-file`` reads that module's
--json output) it also reports the optimality gap, cost / optimal cost - 1 (0 is optimal), of the
mean and per IC; the JSON then has "optimal_mean", "gap" and "per_ic_gap".
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass

import numpy as np

from packcool_controller.checkpoint import CheckpointError
from packcool_controller.classical import Policy
from packcool_controller.initial_conditions import load_initial_conditions
from packcool_controller.names import POLICY_NAMES
from packcool_controller.options import ControllerOptions
from packcool_controller.policies import make_policy
from packcool_sim.cli import quiet_broken_pipe
from packcool_sim.config import ConfigError, load_plant
from packcool_sim.plant import Plant, PlantParameters
from packcool_sim.vector_env import PackCoolingVectorEnv


@dataclass
class Evaluation:
    """Cumulative reward per IC and, if kept, the trajectories."""

    per_ic: np.ndarray                   # (N,)
    max_abs_temperature: np.ndarray      # (N,) max over x and t of |u| (until a blow-up)
    bounded: np.ndarray                  # (N,) never terminated by blow-up
    sigma: np.ndarray | None = None      # (N, T)
    u: np.ndarray | None = None          # (N, T+1, nx)
    w: np.ndarray | None = None          # (N, T+1, nx)

    @property
    def mean(self) -> float:
        return float(np.mean(self.per_ic))

    @property
    def std(self) -> float:
        return float(np.std(self.per_ic))


def evaluate_policy(policy: Policy, coefficients: np.ndarray, params: PlantParameters,
                    keep_trajectories: bool = False, plant: Plant | None = None, keep_sigma: bool = False) -> Evaluation:
    """Run one full episode from each IC, all ICs as one batch, on ``plant`` (default: the PDE for params);
    ``keep_sigma``: keep the actions alone (a schedule per IC, without the states' memory)."""
    batch = coefficients.shape[0]
    env = PackCoolingVectorEnv(batch, params, plant=plant)
    observation, _ = env.reset(options={"coefficients": coefficients})
    policy.reset(batch)
    nx, steps = env.params.nx, env.params.episode_steps
    total = np.zeros(batch)
    alive = np.ones(batch, dtype=bool)
    max_u = np.abs(observation[:, :nx]).max(axis=1)
    keep_sigma = keep_sigma or keep_trajectories
    if keep_sigma:
        sigmas = np.zeros((batch, steps))
    if keep_trajectories:
        us = np.zeros((batch, steps + 1, nx))
        ws = np.zeros((batch, steps + 1, nx))
        us[:, 0], ws[:, 0] = observation[:, :nx], observation[:, nx:]
    for step in range(steps):
        sigma = np.clip(np.asarray(policy(observation[:, :nx], observation[:, nx:]), dtype=np.float64), 0.0, 1.0)
        observation, reward, terminated, truncated, info = env.step_sigma(sigma)
        final = info["final_obs"] if "final_obs" in info else observation
        total += np.where(alive, reward, 0.0)
        max_u = np.where(alive, np.maximum(max_u, np.abs(final[:, :nx]).max(axis=1)), max_u)
        if keep_sigma:
            sigmas[:, step] = sigma
        if keep_trajectories:
            us[:, step + 1], ws[:, step + 1] = final[:, :nx], final[:, nx:]
        alive &= ~terminated
        if np.all(terminated | truncated):
            break
    result = Evaluation(per_ic=total, max_abs_temperature=max_u, bounded=alive)
    if keep_sigma:
        result.sigma = sigmas
    if keep_trajectories:
        result.u, result.w = us, ws
    return result


@quiet_broken_pipe
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m packcool_controller.evaluate", description=__doc__.splitlines()[0])
    parser.add_argument("--policy", required=True, choices=POLICY_NAMES)
    parser.add_argument("--checkpoint", help="checkpoint file (default: the shipped one for learned policies)")
    parser.add_argument("--ics", required=True, help=".npz with key C of shape (N, modes)")
    parser.add_argument("--config", help="plant file or config folder (default config/plant.yaml)")
    ControllerOptions.add_arguments(parser)
    optimum = parser.add_mutually_exclusive_group()
    optimum.add_argument("--optimal", action="store_true", help="compute (or read cached) the optimum: adds the gap")
    optimum.add_argument("--optimal-file", help="the --json output of packcool_controller.optimal: adds the gap")
    parser.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    args = parser.parse_args(argv)
    try:
        params = load_plant(args.config)
        coefficients = load_initial_conditions(args.ics)
        optimal = optimal_rewards(args, coefficients, params)
        policy = make_policy(args.policy, params, args.checkpoint, options=ControllerOptions.from_arguments(args))
        start = time.perf_counter()
        result = evaluate_policy(policy, coefficients, params)
        seconds = time.perf_counter() - start
    except (ConfigError, CheckpointError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if getattr(policy, "calibration", None) is not None:
        print(f"{args.policy}, plant-aware, on this plant's model: {policy.calibration.note()}")
    gaps = None if optimal is None else result.per_ic / optimal - 1.0
    gap = None if optimal is None else float(result.mean / np.mean(optimal) - 1.0)
    print(f"policy {args.policy}: {result.mean:.2f} +- {result.std:.2f} over {len(result.per_ic)} ICs"
          + ("" if gap is None else f", optimality gap {100 * gap:+.2f}% (optimum {np.mean(optimal):.2f})"))
    for index, value in enumerate(result.per_ic):
        print(f"  ic {index:3d}: {value:10.2f}" + ("" if gaps is None else f"   gap {100 * gaps[index]:+7.2f}%"))
    if args.policy == "mpc":
        per_step = seconds / (params.episode_steps * len(coefficients))
        print(f"mpc compute: {1e3 * per_step:.2f} ms per control step per plant on average "
              f"(a re-plan of one plant: {1e3 * np.mean(policy.planning_seconds) / len(coefficients):.1f} ms)")
    if args.json:
        report = {"policy": args.policy, "mean": result.mean, "std": result.std,
                  "per_ic": [float(v) for v in result.per_ic]}
        if getattr(policy, "calibration", None) is not None:
            report["trigger"] = policy.calibration.trigger
        if optimal is not None:
            report.update(optimal_mean=float(np.mean(optimal)), gap=gap, per_ic_gap=[float(g) for g in gaps])
        print(json.dumps(report))
    return 0


def optimal_rewards(args: argparse.Namespace, coefficients: np.ndarray, params: PlantParameters) -> np.ndarray | None:
    """Per-IC optimal cumulative reward from --optimal-file, or computed/cached with --optimal, else None."""
    from packcool_controller.optimal import load_optimum, optimal_control

    if args.optimal_file:
        return load_optimum(args.optimal_file, len(coefficients), params.inlet)
    if args.optimal:
        return optimal_control(coefficients, params).per_ic
    return None


if __name__ == "__main__":
    sys.exit(main())

"""Open-loop optimal coolant schedules per initial condition: the optimality reference of packcool.

    python -m packcool_controller.optimal --ics tests/data/ics_public.npz [--json] [--inlet exact|reference]

For each IC, sigma(t) over the whole episode minimises the cost dx sum_t |u(t+1)|^2 (minus the
cumulative reward evaluate reports), bounds [0, 1]. The gradient is exact for the plant's own
stepper: packcool_sim.plant.rollout runs the Crank-Nicolson + characteristics + Newton step forward,
then its adjoint backward (each step differentiated at its converged Newton solution by the
implicit function theorem, one transposed tridiagonal solve per step). L-BFGS-B runs over
piecewise-constant segments from several starts (constant, P and PI trajectories), then polishes
the best per step. Results are cached per IC under the checkout's runs/cache/optimal (keyed by a hash of the IC,
the plant and the options), so a second call is instant and an interrupted one resumes.

The adjoint also returns the costate, d cost / d (u0, w0): the gradient of the value along the
optimal trajectory (``Rollout.costates``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.optimize import minimize

from packcool_controller.classical import PIPolicy, closed_loop
from packcool_controller.options import DEFAULT_OPTIONS
from packcool_sim.cli import quiet_broken_pipe
from packcool_sim.plant import INLET_KINDS, PlantParameters, Stepper, initial_state, rollout

CACHE_VERSION = 1
DEFAULT_CACHE_DIR = Path(__file__).resolve().parents[2] / "runs" / "cache" / "optimal"   # the checkout's runs/


# --------------------------------------------------------------------------------------------
# Trajectory optimisation
# --------------------------------------------------------------------------------------------

def expand(segments: np.ndarray, segment_steps: int, steps: int) -> np.ndarray:
    """Piecewise-constant schedule: each segment value held for segment_steps steps, cut to ``steps``."""
    return np.repeat(segments, segment_steps, axis=-1)[..., :steps]


def segment_means(sigma: np.ndarray, segment_steps: int) -> np.ndarray:
    """Average of a per-step schedule over each segment (the last one may be shorter)."""
    steps = sigma.shape[-1]
    count = -(-steps // segment_steps)
    padded = np.concatenate([sigma, np.repeat(sigma[..., -1:], count * segment_steps - steps, axis=-1)], axis=-1)
    return padded.reshape(*sigma.shape[:-1], count, segment_steps).mean(axis=-1)


def differentiable_model(params: PlantParameters) -> PlantParameters:
    """The plant whose cost the optimiser differentiates: the reference inlet row in place of the exact one.

    The exact inlet sets w(0) = U as soon as sigma > 0, so the cost jumps at sigma = 0, exactly the
    bound where most of an optimal schedule sits; L-BFGS-B then stops there (on ics_public: -735.7
    instead of -724.6). The reference row is continuous in sigma and otherwise the same plant, so
    schedules are optimised on it and always scored on the plant itself.
    """
    return params.replace(inlet="reference") if params.inlet == "exact" else params


def optimise_schedule(u0: np.ndarray, w0: np.ndarray, initial_sigma: np.ndarray, params: PlantParameters,
                      segment_steps: int = 10, max_iterations: int = 500, discount: float = 1.0,
                      tolerance: float = 1e-10) -> tuple[np.ndarray, float]:
    """L-BFGS-B over piecewise-constant sigma for one plant state; returns (per-step schedule, cost on params)."""
    steps = initial_sigma.shape[-1]
    model = differentiable_model(params)
    u0, w0 = np.asarray(u0, dtype=np.float64)[None], np.asarray(w0, dtype=np.float64)[None]

    def cost_and_gradient(segments: np.ndarray) -> tuple[float, np.ndarray]:
        result = rollout(u0, w0, expand(np.clip(segments, 0.0, 1.0), segment_steps, steps)[None], model, discount)
        padded = np.zeros(len(segments) * segment_steps)
        padded[:steps] = result.grad_sigma[0]
        return float(result.cost[0]), padded.reshape(len(segments), segment_steps).sum(axis=1)

    start = np.clip(segment_means(np.asarray(initial_sigma, dtype=np.float64), segment_steps), 0.0, 1.0)
    if not np.isfinite(cost_and_gradient(start)[0]):   # the model blows up from here: no gradient to follow
        sigma = expand(start, segment_steps, steps)
        return sigma, schedule_cost(u0[0], w0[0], sigma, params, discount)
    solution = minimize(cost_and_gradient, start, jac=True, method="L-BFGS-B", bounds=[(0.0, 1.0)] * len(start),
                        options={"maxiter": max_iterations, "ftol": tolerance, "gtol": 1e-9, "maxcor": 20})
    sigma = expand(np.clip(solution.x, 0.0, 1.0), segment_steps, steps)
    return sigma, schedule_cost(u0[0], w0[0], sigma, params, discount)


def schedule_cost(u0: np.ndarray, w0: np.ndarray, sigma: np.ndarray, params: PlantParameters,
                  discount: float = 1.0) -> float:
    """Cost of one schedule from one state on the plant itself (forward pass only); inf where it blows up (a NaN
    would lose every comparison and hide the finite schedules)."""
    cost = float(rollout(u0[None], w0[None], sigma[None], params, discount, gradient=False).cost[0])
    return cost if np.isfinite(cost) else np.inf


def closed_loop_schedules(coefficients: np.ndarray, params: PlantParameters,
                          gains: tuple[tuple[float, float], ...]) -> list[np.ndarray]:
    """sigma(t) of PI controllers with the given (kp, ki) from each IC: the starts of the optimiser."""
    stepper = Stepper(params)
    schedules = []
    for kp, ki in gains:
        policy = PIPolicy(params.dt, kp=kp, ki=ki)
        u, w = initial_state(coefficients, params)
        policy.reset(len(u))
        schedules.append(closed_loop(policy, stepper, u, w, params.episode_steps)[0])
    return schedules


@dataclass(frozen=True)
class OptimalOptions:
    """What defines an optimum (part of the cache key)."""

    segment_steps: int = 10          # sigma held constant over this many steps
    max_iterations: int = 500        # L-BFGS-B iterations per start
    constant_start: float = DEFAULT_OPTIONS.constant_sigma   # the constant start
    polish: bool = True              # refine the best segment solution per step
    polish_iterations: int = 300

    def validate(self) -> None:
        if self.segment_steps < 1 or self.max_iterations < 1 or self.polish_iterations < 1:
            raise ValueError("segment steps and iteration counts must be >= 1")
        if not 0.0 <= self.constant_start <= 1.0:
            raise ValueError(f"constant start must lie in [0, 1], got {self.constant_start}")


@dataclass
class OptimalResult:
    """Per-IC optimum: cumulative reward (higher is better, as evaluate reports) and schedule."""

    per_ic: np.ndarray      # (N,)
    sigma: np.ndarray       # (N, T)

    @property
    def mean(self) -> float:
        return float(np.mean(self.per_ic))


START_GAINS = ((1.0, 0.0), (1.0, 10.0))   # P and PI trajectories


def optimise_initial_condition(coefficients: np.ndarray, params: PlantParameters,
                               options: OptimalOptions) -> tuple[np.ndarray, float]:
    """Best of the starts, then the per-step polish; returns (schedule, cumulative reward)."""
    u0, w0 = initial_state(coefficients, params)
    starts = [np.full(params.episode_steps, options.constant_start)]
    starts += [schedule[0] for schedule in closed_loop_schedules(coefficients[None], params, START_GAINS)]
    best_sigma, best_cost = starts[0], schedule_cost(u0, w0, starts[0], params)
    for start in starts:
        sigma, cost = optimise_schedule(u0, w0, start, params, options.segment_steps, options.max_iterations)
        if cost < best_cost:
            best_sigma, best_cost = sigma, cost
    if options.polish and options.segment_steps > 1:
        sigma, cost = optimise_schedule(u0, w0, best_sigma, params, 1, options.polish_iterations)
        if cost < best_cost:
            best_sigma, best_cost = sigma, cost
    if not np.isfinite(best_cost):
        print("warning: the plant blows up from this IC under every start of the optimiser: its optimum is -inf",
              file=sys.stderr)
    return best_sigma, -best_cost


def cache_key(coefficients: np.ndarray, params: PlantParameters, options: OptimalOptions) -> str:
    """Hash of one IC, the plant and the options: the cache file name."""
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(coefficients, dtype=np.float64).tobytes())
    digest.update(json.dumps({"plant": params.to_dict(), "options": asdict(options), "version": CACHE_VERSION},
                             sort_keys=True).encode())
    return digest.hexdigest()[:24]


def refine_from(coefficients: np.ndarray, params: PlantParameters, start: np.ndarray,
                options: OptimalOptions) -> tuple[np.ndarray, float]:
    """The better of a given schedule and L-BFGS-B per step from it; returns (schedule, cumulative reward).

    The optimiser from its usual starts finds a local optimum: a learned policy's closed-loop schedule can beat it
    (its bang-bang switches lie in another basin). Replayed open loop, that schedule costs what the policy scored,
    so it is itself a candidate, never worse than the policy."""
    u0, w0 = initial_state(coefficients, params)
    start = np.clip(np.asarray(start, dtype=np.float64), 0.0, 1.0)
    best_sigma, best_cost = start, schedule_cost(u0, w0, start, params)
    sigma, cost = optimise_schedule(u0, w0, start, params, 1, options.max_iterations)
    if cost < best_cost:
        best_sigma, best_cost = sigma, cost
    return best_sigma, -best_cost


def _cached(path: Path | None, steps: int, compute: Callable[[], tuple[np.ndarray, float]]
            ) -> tuple[np.ndarray, float]:
    """compute() once per cache file (written atomically under a name of this process's own: an interrupted run
    resumes, two runs may fill one cache); an unreadable file is computed again, with a warning naming it."""
    if path is not None and path.is_file():
        try:
            with np.load(path) as cached:
                sigma, reward = np.asarray(cached["sigma"], dtype=np.float64), float(cached["reward"])
            if sigma.shape != (steps,):
                raise ValueError(f"a schedule of shape {sigma.shape}, not ({steps},)")
            return sigma, reward
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as error:
            print(f"warning: {path}: unreadable cached optimum ({type(error).__name__}); computing it again",
                  file=sys.stderr)
    sigma, reward = compute()
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        temporary = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
        np.savez(temporary, sigma=sigma, reward=reward)
        temporary.replace(path)
    return sigma, reward


def optimal_control(coefficients: np.ndarray, params: PlantParameters, options: OptimalOptions = OptimalOptions(),
                    cache_dir: Path | None = DEFAULT_CACHE_DIR, progress: bool = True,
                    starts: np.ndarray | None = None) -> OptimalResult:
    """Open-loop optimum of every IC (cached per IC when cache_dir is given). ``starts`` (N, steps): one more
    schedule per IC, such as the best controller's closed-loop sigma, clipped to [0, 1] (``refine_from``); the
    optimum is then the best of both, so no controller that gave its schedule scores above it."""
    from tqdm import tqdm

    options.validate()
    coefficients = np.atleast_2d(np.asarray(coefficients, dtype=np.float64))
    if starts is not None:
        starts = np.asarray(starts, dtype=np.float64)
        if starts.shape != (len(coefficients), params.episode_steps):
            raise ValueError(f"starts must have shape ({len(coefficients)}, {params.episode_steps}) (one schedule "
                             f"per IC and step), got {starts.shape}")
        if not np.isfinite(starts).all():
            raise ValueError("starts must be finite (sigma in [0, 1]; values outside are clipped)")
    steps = params.episode_steps
    per_ic = np.empty(len(coefficients))
    sigma = np.empty((len(coefficients), steps))
    for index in tqdm(range(len(coefficients)), desc="optimal", unit="IC", disable=not progress, file=sys.stderr):
        key = cache_key(coefficients[index], params, options)
        path = None if cache_dir is None else Path(cache_dir) / f"{key}.npz"
        sigma[index], per_ic[index] = _cached(path, steps, lambda: optimise_initial_condition(coefficients[index],
                                                                                               params, options))
        if starts is None:
            continue
        start_key = hashlib.sha256(np.ascontiguousarray(np.clip(starts[index], 0.0, 1.0)).tobytes()).hexdigest()[:16]
        path = None if cache_dir is None else Path(cache_dir) / f"{key}-from-{start_key}.npz"
        refined, reward = _cached(path, steps, lambda: refine_from(coefficients[index], params, starts[index], options))
        if reward > per_ic[index]:
            sigma[index], per_ic[index] = refined, reward
    return OptimalResult(per_ic, sigma)


def load_optimum(path: str | Path, count: int | None = None, inlet: str | None = None) -> np.ndarray:
    """Per-IC optimal cumulative rewards from the --json output of this module (its last line)."""
    path = Path(path)
    try:
        text = path.read_text().strip()
    except FileNotFoundError:
        raise ValueError(f"{path}: optimum file not found") from None
    except OSError as error:
        raise ValueError(f"{path}: optimum file not readable: {error}") from None
    try:
        document = json.loads(text.splitlines()[-1]) if text else None
    except json.JSONDecodeError:
        raise ValueError(f"{path}: not a JSON optimum (expected the --json line of packcool_controller.optimal)") from None
    values = document.get("per_ic") if isinstance(document, dict) else None
    if not isinstance(values, list) or not values or not all(isinstance(v, (int, float)) for v in values):
        raise ValueError(f"{path}: no numeric 'per_ic' list in the optimum file")
    if inlet is not None and document.get("inlet", inlet) != inlet:
        raise ValueError(f"{path}: optimum computed with the {document['inlet']} inlet, the plant has the {inlet} inlet")
    per_ic = np.asarray(values, dtype=np.float64)
    if count is not None and len(per_ic) != count:
        raise ValueError(f"{path}: optimum has {len(per_ic)} ICs, the IC file has {count}")
    return per_ic


@quiet_broken_pipe
def main(argv: list[str] | None = None) -> int:
    from packcool_controller.initial_conditions import load_initial_conditions
    from packcool_sim.config import ConfigError, load_plant

    parser = argparse.ArgumentParser(prog="python -m packcool_controller.optimal", description=__doc__.splitlines()[0])
    parser.add_argument("--ics", required=True, help=".npz with key C of shape (N, modes)")
    parser.add_argument("--config", help="plant file or config folder (default config/plant.yaml)")
    parser.add_argument("--inlet", choices=INLET_KINDS, help="inlet row (default: the plant file's)")
    parser.add_argument("--segment-steps", type=int, default=OptimalOptions.segment_steps)
    parser.add_argument("--max-iterations", type=int, default=OptimalOptions.max_iterations)
    parser.add_argument("--no-polish", action="store_true", help="skip the per-step refinement")
    parser.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE_DIR)
    parser.add_argument("--no-cache", action="store_true", help="neither read nor write the cache")
    parser.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    args = parser.parse_args(argv)
    try:
        params = load_plant(args.config)
        if args.inlet:
            params = params.replace(inlet=args.inlet)
        coefficients = load_initial_conditions(args.ics)
        options = OptimalOptions(segment_steps=args.segment_steps, max_iterations=args.max_iterations,
                                 polish=not args.no_polish)
        result = optimal_control(coefficients, params, options, None if args.no_cache else args.cache_dir)
    except (ConfigError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"open-loop optimum (inlet {params.inlet}): {result.mean:.2f} +- {np.std(result.per_ic):.2f} "
          f"over {len(result.per_ic)} ICs")
    for index, value in enumerate(result.per_ic):
        print(f"  ic {index:3d}: {value:10.2f}")
    if args.json:
        print(json.dumps({"inlet": params.inlet, "mean": result.mean, "per_ic": [float(v) for v in result.per_ic]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

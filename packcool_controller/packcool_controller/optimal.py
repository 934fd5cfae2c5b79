"""Open-loop optimal coolant schedules per initial condition: the optimality reference of packcool.

    python -m packcool_controller.optimal --ics tests/data/ics_public.npz [--json] [--inlet exact|reference]

For each IC, sigma(t) over the whole episode minimises the cost dx sum_t |u(t+1)|^2 (minus the
cumulative reward evaluate reports), bounds [0, 1]. The gradient is exact for the plant's own
stepper: a forward pass with packcool_sim.plant's Crank-Nicolson + characteristics + Newton step,
then a reverse (adjoint) pass that differentiates each step at its converged Newton solution by
the implicit function theorem (one transposed tridiagonal solve per step). L-BFGS-B runs over
piecewise-constant segments from several starts (constant, P and PI trajectories), then polishes
the best per step. Results are cached per IC under runs/cache/optimal (keyed by a hash of the IC,
the plant and the options), so a second call is instant and an interrupted one resumes.

The adjoint also returns the costate, d cost / d (u0, w0): the gradient of the value along the
optimal trajectory, which packcool_trainer.costate uses as critic training data.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numba
import numpy as np
from scipy.optimize import minimize

from packcool_sim.plant import PlantParameters, Stepper, _step_one, initial_state

CACHE_VERSION = 1
DEFAULT_CACHE_DIR = Path("runs") / "cache" / "optimal"


# --------------------------------------------------------------------------------------------
# Forward and adjoint passes (compiled, batched over plants)
# --------------------------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def _adjoint_step(u, w, z, sigma, gu_next, gw_next, gu, gw, D, R, U, k, linear, dt, dx, exact_inlet):
    """Pull the cost gradient (gu_next, gw_next) at the step's output back to its input (gu, gw); returns d/dsigma.

    Mirrors plant._step_one: w' = a (rw + z/(2R)) per non-Dirichlet row, z solves M z - h(z)/2 = b(u, w, l)
    (implicit function theorem: dz = J^-1 db with the tridiagonal Newton Jacobian J at the solution).
    """
    n = u.shape[0]
    l = sigma * dt / dx
    c = D / (2.0 * dx * dx)
    c2 = 2.0 * c
    inv_dt = 1.0 / dt
    half_r = 1.0 / (2.0 * R)
    a = 1.0 / (inv_dt + half_r)
    dirichlet = exact_inlet and l > 0.0
    work = np.empty((4, n))
    gz, grw, pivot, mu = work[0], work[1], work[2], work[3]
    for i in range(n):
        if i == 0 and dirichlet:
            gz[i] = gu_next[i]
            grw[i] = 0.0
        else:
            gz[i] = gu_next[i] + a * half_r * gw_next[i]
            grw[i] = a * gw_next[i]
    # J^T mu = gz; J has sub-diagonal -c (-2c in the last row) and super-diagonal -c (-2c in row 0)
    for i in range(n):
        if i == 0 and dirichlet:
            diagonal = inv_dt + half_r + c2
        else:
            diagonal = inv_dt + half_r - a * half_r * half_r + c2
        hp = k if linear else k * np.exp(k * z[i])
        pivot[i] = diagonal - 0.5 * hp
    mu[0] = gz[0]
    for i in range(1, n):
        lower = c2 if i == 1 else c                 # -J^T[i, i-1] = -J[i-1, i]
        upper_previous = c2 if i == n - 1 else c    # -J^T[i-1, i] = -J[i, i-1]
        factor = -lower / pivot[i - 1]
        pivot[i] = pivot[i] + factor * upper_previous
        mu[i] = gz[i] - factor * mu[i - 1]
    mu[n - 1] = mu[n - 1] / pivot[n - 1]
    for i in range(n - 2, -1, -1):
        upper = c2 if i + 1 == n - 1 else c
        mu[i] = (mu[i] + upper * mu[i + 1]) / pivot[i]
    for i in range(n):
        gu[i] = 0.0
        gw[i] = 0.0
    explicit = inv_dt - half_r
    for i in range(n):
        m = mu[i]
        if not (i == 0 and dirichlet):
            grw[i] += a * half_r * m
        hpu = k if linear else k * np.exp(k * u[i])
        gu[i] += m * (explicit + 0.5 * hpu)
        gw[i] += m * half_r
        cm = c * m
        if i == 0:
            gu[1] += 2.0 * cm
            gu[0] -= 2.0 * cm
        elif i == n - 1:
            gu[n - 2] += 2.0 * cm
            gu[n - 1] -= 2.0 * cm
        else:
            gu[i - 1] += cm
            gu[i] -= 2.0 * cm
            gu[i + 1] += cm
    g_l = 0.0
    for i in range(n):
        g = grw[i]
        if i == 0:
            gw[0] += g * (1.0 - l) * explicit
            gu[0] += g * (1.0 - l) * half_r
            gu[1] += g * l * half_r
            if exact_inlet:
                g_l += g * ((U - w[0]) * explicit + (u[1] - u[0]) * half_r)
            else:
                g_l += g * ((U - w[0]) * inv_dt + (u[1] - u[0] + w[0] + U) * half_r)
        else:
            gw[i] += g * (1.0 - l) * explicit
            gw[i - 1] += g * l * explicit
            gu[i] += g * (1.0 - l) * half_r
            gu[i - 1] += g * l * half_r
            g_l += g * ((w[i - 1] - w[i]) * explicit + (u[i - 1] - u[i]) * half_r)
    return g_l * dt / dx


@numba.njit(cache=True, nogil=True)
def _forward_one(sigma, us, ws, weights, D, R, U, k, linear, dt, dx, exact, tol, max_iter):
    """Roll one plant from us[0], ws[0] under sigma, filling us, ws; returns (weighted cost, converged)."""
    cost = 0.0
    converged = True
    for t in range(sigma.shape[0]):
        iterations = _step_one(us[t], ws[t], sigma[t], us[t + 1], ws[t + 1], D, R, U, k, linear, dt, dx, exact, tol,
                               max_iter)
        converged = converged and iterations > 0
        total = 0.0
        for i in range(us.shape[1]):
            total += us[t + 1, i] * us[t + 1, i]
        cost += weights[t] * dx * total
    return cost, converged


@numba.njit(cache=True, nogil=True)
def _backward_one(sigma, us, ws, weights, grad_sigma, costates, D, R, U, k, linear, dt, dx, exact):
    """Adjoint pass of one plant: d cost / d sigma[t] into grad_sigma, d cost / d (u_t, w_t) into costates[t].

    costates has T+1 rows (the whole costate path) or one row (only t = 0 is kept).
    """
    n = us.shape[1]
    whole_path = costates.shape[0] > 1
    buffers = np.zeros((4, n))
    gu, gw, gu_previous, gw_previous = buffers[0], buffers[1], buffers[2], buffers[3]
    for t in range(sigma.shape[0] - 1, -1, -1):
        if whole_path:                      # the cost from state t+1 on excludes step t's own cost
            for i in range(n):
                costates[t + 1, i] = gu[i]
                costates[t + 1, n + i] = gw[i]
        for i in range(n):
            gu[i] += 2.0 * weights[t] * dx * us[t + 1, i]
        grad_sigma[t] = _adjoint_step(us[t], ws[t], us[t + 1], sigma[t], gu, gw, gu_previous, gw_previous,
                                      D, R, U, k, linear, dt, dx, exact)
        gu, gu_previous = gu_previous, gu
        gw, gw_previous = gw_previous, gw
    for i in range(n):
        costates[0, i] = gu[i]
        costates[0, n + i] = gw[i]


@numba.njit(cache=True, nogil=True, parallel=True)
def _cost_gradient_batch(sigma, us, ws, weights, costs, converged, grad_sigma, costates,
                         D, R, U, k, linear, dt, dx, exact, tol, max_iter, with_gradient):
    for p in numba.prange(sigma.shape[0]):
        costs[p], converged[p] = _forward_one(sigma[p], us[p], ws[p], weights, D, R, U, k, linear, dt, dx, exact,
                                              tol, max_iter)
        if with_gradient:
            _backward_one(sigma[p], us[p], ws[p], weights, grad_sigma[p], costates[p], D, R, U, k, linear, dt, dx,
                          exact)


@dataclass
class Rollout:
    """Cost, gradients and trajectory of a batch of plants under given sigma schedules."""

    cost: np.ndarray          # (B,) sum_t weight_t dx |u(t+1)|^2 (minus the weighted cumulative reward)
    grad_sigma: np.ndarray    # (B, T) d cost / d sigma[t]
    costates: np.ndarray      # (B, T+1 or 1, 2 nx) d cost / d concat(u_t, w_t) (row 0: the initial state)
    u: np.ndarray             # (B, T+1, nx)
    w: np.ndarray             # (B, T+1, nx)
    converged: np.ndarray     # (B,) every Newton solve converged

    @property
    def costate(self) -> np.ndarray:
        """(B, 2 nx) d cost / d concat(u0, w0): minus the value gradient at the initial state."""
        return self.costates[:, 0]


def plant_scalars(params: PlantParameters) -> tuple:
    """The scalar arguments of the compiled kernels, in plant._step_one's order."""
    return Stepper(params)._scalars


def rollout(u0: np.ndarray, w0: np.ndarray, sigma: np.ndarray, params: PlantParameters,
            discount: float = 1.0, gradient: bool = True, costate_path: bool = False) -> Rollout:
    """Forward pass (and adjoint pass) of (B, nx) states under (B, T) schedules with cost weights discount^t;
    ``costate_path`` keeps the costate at every step, not only at t = 0."""
    u0, w0 = np.atleast_2d(np.asarray(u0, dtype=np.float64)), np.atleast_2d(np.asarray(w0, dtype=np.float64))
    sigma = np.ascontiguousarray(np.atleast_2d(np.asarray(sigma, dtype=np.float64)))
    batch, steps = sigma.shape
    if u0.shape != (batch, params.nx) or w0.shape != u0.shape:
        raise ValueError(f"expected states of shape ({batch}, {params.nx}), got {u0.shape} and {w0.shape}")
    if not np.all((sigma >= 0.0) & (sigma <= 1.0)):
        raise ValueError("sigma must lie in [0, 1]")
    us = np.empty((batch, steps + 1, params.nx))
    ws = np.empty_like(us)
    us[:, 0], ws[:, 0] = u0, w0
    weights = discount ** np.arange(steps, dtype=np.float64)
    costs, converged = np.empty(batch), np.empty(batch, dtype=np.bool_)
    grad_sigma = np.zeros((batch, steps))
    costates = np.zeros((batch, steps + 1 if costate_path else 1, 2 * params.nx))
    D, R, U, k, linear, dt, dx, exact, tol, max_iter = plant_scalars(params)
    _cost_gradient_batch(sigma, us, ws, weights, costs, converged, grad_sigma, costates,
                         D, R, U, k, linear, dt, dx, exact, tol, max_iter, gradient)
    return Rollout(costs, grad_sigma, costates, us, ws, converged)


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
    solution = minimize(cost_and_gradient, start, jac=True, method="L-BFGS-B", bounds=[(0.0, 1.0)] * len(start),
                        options={"maxiter": max_iterations, "ftol": tolerance, "gtol": 1e-9, "maxcor": 20})
    sigma = expand(np.clip(solution.x, 0.0, 1.0), segment_steps, steps)
    return sigma, schedule_cost(u0[0], w0[0], sigma, params, discount)


def schedule_cost(u0: np.ndarray, w0: np.ndarray, sigma: np.ndarray, params: PlantParameters,
                  discount: float = 1.0) -> float:
    """Cost of one schedule from one state on the plant itself (forward pass only)."""
    return float(rollout(u0[None], w0[None], sigma[None], params, discount, gradient=False).cost[0])


def closed_loop_schedules(coefficients: np.ndarray, params: PlantParameters,
                          gains: tuple[tuple[float, float], ...]) -> list[np.ndarray]:
    """sigma(t) of PI controllers with the given (kp, ki) from each IC: the starts of the optimiser."""
    from packcool_controller.policies import PIPolicy

    stepper = Stepper(params)
    schedules = []
    for kp, ki in gains:
        policy = PIPolicy(params.dt, kp=kp, ki=ki)
        u, w = initial_state(coefficients, params)
        policy.reset(len(u))
        sigma = np.empty((len(u), params.episode_steps))
        for t in range(params.episode_steps):
            sigma[:, t] = np.clip(policy(u, w), 0.0, 1.0)
            u, w, _ = stepper.step(u, w, sigma[:, t])
        schedules.append(sigma)
    return schedules


@dataclass(frozen=True)
class OptimalOptions:
    """What defines an optimum (part of the cache key)."""

    segment_steps: int = 10          # sigma held constant over this many steps
    max_iterations: int = 500        # L-BFGS-B iterations per start
    constant_start: float = 0.18     # the constant start (best constant sigma on the default plant)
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
    return best_sigma, -best_cost


def cache_key(coefficients: np.ndarray, params: PlantParameters, options: OptimalOptions) -> str:
    """Hash of one IC, the plant and the options: the cache file name."""
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(coefficients, dtype=np.float64).tobytes())
    digest.update(json.dumps({"plant": params.to_dict(), "options": asdict(options), "version": CACHE_VERSION},
                             sort_keys=True).encode())
    return digest.hexdigest()[:24]


def optimal_control(coefficients: np.ndarray, params: PlantParameters, options: OptimalOptions = OptimalOptions(),
                    cache_dir: Path | None = DEFAULT_CACHE_DIR, progress: bool = True) -> OptimalResult:
    """Open-loop optimum of every IC (cached per IC when cache_dir is given)."""
    from tqdm import tqdm

    options.validate()
    coefficients = np.atleast_2d(np.asarray(coefficients, dtype=np.float64))
    per_ic = np.empty(len(coefficients))
    sigma = np.empty((len(coefficients), params.episode_steps))
    for index in tqdm(range(len(coefficients)), desc="optimal", unit="IC", disable=not progress, file=sys.stderr):
        path = None if cache_dir is None else Path(cache_dir) / f"{cache_key(coefficients[index], params, options)}.npz"
        if path is not None and path.is_file():
            with np.load(path) as cached:
                sigma[index], per_ic[index] = cached["sigma"], float(cached["reward"])
            continue
        sigma[index], per_ic[index] = optimise_initial_condition(coefficients[index], params, options)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            temporary = path.with_suffix(".tmp.npz")
            np.savez(temporary, sigma=sigma[index], reward=per_ic[index])
            temporary.replace(path)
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


def main(argv: list[str] | None = None) -> int:
    from packcool_controller.evaluate import load_initial_conditions
    from packcool_sim.config import ConfigError, load_plant

    parser = argparse.ArgumentParser(prog="python -m packcool_controller.optimal", description=__doc__.splitlines()[0])
    parser.add_argument("--ics", required=True, help=".npz with key C of shape (N, modes)")
    parser.add_argument("--config", help="plant file or config folder (default config/plant.yaml)")
    parser.add_argument("--inlet", choices=("exact", "reference"), help="inlet row (default: the plant file's)")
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

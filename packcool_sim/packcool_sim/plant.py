"""The fluid-cooled battery-pack plant: parameters, semi-discrete dynamics and the stepper.

    u_t = D u_xx + h(u) + (w - u)/R      u_x(0,t) = u_x(1,t) = 0      (pack temperature)
    w_t = -sigma w_x + (u - w)/R         w(0,t) = U                   (coolant temperature)

The paper (eq. PDE1) prints -D u_xx, which is anti-diffusion and ill-posed; the authors' code and
the physics use +D u_xx, and so does everything here (stepper and HJB residual alike).

Scheme (paper appendix A, after Kato et al. 2021): Crank-Nicolson in time for diffusion, reaction
and heat generation; advection by the method of characteristics with linear interpolation of the
foot (l = sigma dt / dx <= 1). The nonlinear system A+ z' - h(z')/2 = A z + h(z)/2 is solved by
Newton-Raphson. The w rows are diagonal in w', so w' is eliminated and each Newton iteration is a
single tridiagonal (Thomas) solve in u': O(nx) per step instead of a dense (2 nx)^2 solve.

Inlet: ``inlet="exact"`` (default) imposes w(0,t) = U whenever sigma > 0. ``inlet="reference"``
reproduces the authors' inlet row (sign +l U/(2R) in the coupling term and no Dirichlet value),
which matches their published trajectories to round-off.

No ROS and no torch import here: this module is the single source of the physics.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import InitVar, dataclass
from typing import Any, Protocol

import numba
import numpy as np

HEAT_GENERATION_KINDS = ("exp", "linear")
INLET_KINDS = ("exact", "reference")


class PlantConfigError(ValueError):
    """A plant parameter is invalid; the message names the parameter and the allowed range."""


@dataclass(frozen=True)
class PlantParameters:
    """Every parameter of the plant, with the paper's defaults (appendix A)."""

    nx: int = 101                      # grid nodes on [0, 1]
    dt: float = 0.01                   # time step [s]
    diffusion: float = 0.01            # D, thermal diffusion in the pack
    resistance: float = 2.0            # R, thermal resistance pack <-> coolant
    inlet_temperature: float = -5.0    # U, coolant temperature at the inlet x = 0
    heat_generation: str = "exp"       # "exp": h(u) = exp(k u); "linear": h(u) = k u
    heat_rate: float = 0.1             # k
    episode_steps: int = 1000          # steps per episode (t in [0, 10])
    fourier_modes: int = 10            # number of cosine modes C_0..C_{N-1} in the initial condition
    ic_amplitude: float = 2.0          # C_n ~ U(-ic_amplitude, ic_amplitude)
    inlet: str = "exact"               # "exact" or "reference" (the authors' inlet row)
    newton_tolerance: float = 1e-12    # stop when max |update| <= tol * (1 + max |u|)
    newton_max_iterations: int = 25
    blowup_limit: float = 1.0e3        # |u| above this ends the episode as terminated
    # False: a plant description that no Stepper integrates (the controller's view of a plant)
    stepper_limit: InitVar[bool] = True

    def __post_init__(self, stepper_limit: bool) -> None:
        def require(condition: bool, message: str) -> None:
            if not condition:
                raise PlantConfigError(message)

        for name in ("dt", "diffusion", "resistance", "inlet_temperature", "heat_rate",
                     "ic_amplitude", "newton_tolerance", "blowup_limit"):
            value = getattr(self, name)
            require(isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value),
                    f"plant parameter {name} must be a finite number, got {value!r}")
        for name in ("nx", "episode_steps", "fourier_modes", "newton_max_iterations"):
            value = getattr(self, name)
            require(isinstance(value, (int, np.integer)) and not isinstance(value, bool),
                    f"plant parameter {name} must be an integer, got {value!r}")
        require(self.nx >= 3, f"plant parameter nx must be >= 3, got {self.nx}")
        require(self.dt > 0, f"plant parameter dt must be > 0, got {self.dt}")
        require(self.diffusion >= 0, f"plant parameter diffusion (D) must be >= 0, got {self.diffusion}")
        require(self.resistance > 0, f"plant parameter resistance (R) must be > 0, got {self.resistance}")
        require(self.heat_rate >= 0, f"plant parameter heat_rate (k) must be >= 0, got {self.heat_rate}")
        require(self.episode_steps >= 1, f"plant parameter episode_steps must be >= 1, got {self.episode_steps}")
        require(1 <= self.fourier_modes <= self.nx,
                f"plant parameter fourier_modes must be in [1, nx={self.nx}], got {self.fourier_modes}")
        require(self.ic_amplitude >= 0, f"plant parameter ic_amplitude must be >= 0, got {self.ic_amplitude}")
        require(self.heat_generation in HEAT_GENERATION_KINDS,
                f"plant parameter heat_generation must be one of {HEAT_GENERATION_KINDS}, got {self.heat_generation!r}")
        require(self.inlet in INLET_KINDS, f"plant parameter inlet must be one of {INLET_KINDS}, got {self.inlet!r}")
        require(self.newton_tolerance > 0, f"plant parameter newton_tolerance must be > 0, got {self.newton_tolerance}")
        require(self.newton_max_iterations >= 1,
                f"plant parameter newton_max_iterations must be >= 1, got {self.newton_max_iterations}")
        require(self.blowup_limit > 0, f"plant parameter blowup_limit must be > 0, got {self.blowup_limit}")
        if stepper_limit:
            self.check_stepper_limit()

    def check_stepper_limit(self) -> None:
        """The characteristic stepper's limit sigma dt / dx <= 1 at sigma = 1, a limit of the scheme, not the plant."""
        courant = 1.0 * self.dt / self.dx
        if courant > 1.0 + 1e-12:
            raise PlantConfigError(f"sigma dt / dx = {courant:.4g} > 1 at sigma = 1: the characteristic foot leaves "
                                   f"its cell; use dt <= dx = {self.dx:.4g}")

    @property
    def dx(self) -> float:
        return 1.0 / (self.nx - 1)

    @property
    def x(self) -> np.ndarray:
        return np.linspace(0.0, 1.0, self.nx)

    @property
    def equilibrium_coolant_temperature(self) -> float:
        """w at the paper's anchor state u = 0 (the paper writes w = -R)."""
        return -self.resistance

    def replace(self, **changes: Any) -> "PlantParameters":
        """A copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any], stepper_limit: bool = True) -> "PlantParameters":
        """Build from a mapping; unknown keys are an error (a typo must not pass silently)."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise PlantConfigError(f"unknown plant parameter(s) {unknown}; known: {sorted(known)}")
        coerced = {}
        for field in dataclasses.fields(cls):
            if field.name in values:
                value = values[field.name]
                if field.type == "float" and isinstance(value, int) and not isinstance(value, bool):
                    value = float(value)
                coerced[field.name] = value
        return cls(**coerced, stepper_limit=stepper_limit)


# --------------------------------------------------------------------------------------------
# Initial conditions and reward
# --------------------------------------------------------------------------------------------

def cosine_basis(params: PlantParameters) -> np.ndarray:
    """cos(n pi x) for n < fourier_modes on the grid, shape (fourier_modes, nx)."""
    n = np.arange(params.fourier_modes)[:, None]
    return np.cos(np.pi * n * params.x[None, :])


def sample_coefficients(rng: np.random.Generator, params: PlantParameters, size: int | None = None) -> np.ndarray:
    """Draw Fourier coefficients C_n ~ U(-a, a), shape (fourier_modes,) or (size, fourier_modes)."""
    shape = (params.fourier_modes,) if size is None else (size, params.fourier_modes)
    return rng.uniform(-params.ic_amplitude, params.ic_amplitude, size=shape)


def initial_state(coefficients: np.ndarray, params: PlantParameters) -> tuple[np.ndarray, np.ndarray]:
    """u(x,0) = sum_n C_n cos(n pi x), w(x,0) = U, batched over leading axes of coefficients.

    Fewer coefficients than fourier_modes are zero-padded; more are an error.
    """
    coefficients = np.asarray(coefficients, dtype=np.float64)
    if coefficients.ndim == 0 or coefficients.shape[-1] > params.fourier_modes:
        raise ValueError(f"coefficients must have shape (..., <= {params.fourier_modes}), got {coefficients.shape}")
    if not np.all(np.isfinite(coefficients)):
        raise ValueError("coefficients must be finite")
    basis = cosine_basis(params)[: coefficients.shape[-1]]
    u = coefficients @ basis
    w = np.full_like(u, params.inlet_temperature)
    return u, w


def reward(u_next: np.ndarray, params: PlantParameters) -> np.ndarray:
    """r_t = -dx * sum_i u_i(t + dt)^2 (the dx factor the authors' code omits)."""
    return -params.dx * np.sum(np.square(u_next), axis=-1)


# --------------------------------------------------------------------------------------------
# Semi-discrete dynamics (differentiable: works on numpy arrays and torch tensors alike)
# --------------------------------------------------------------------------------------------

def _namespace(array: Any) -> tuple[Any, Any]:
    """(exp, concatenate) for numpy arrays or torch tensors, without importing torch here."""
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(array, torch.Tensor):
        return torch.exp, lambda parts: torch.cat(parts, dim=-1)
    return np.exp, lambda parts: np.concatenate(parts, axis=-1)


def heat_generation(u: Any, params: PlantParameters) -> Any:
    """h(u): exp(k u) (paper default) or k u."""
    exp, _ = _namespace(u)
    if params.heat_generation == "exp":
        return exp(params.heat_rate * u)
    return params.heat_rate * u


def laplacian(u: Any, params: PlantParameters) -> Any:
    """Second difference of u with the Neumann ghost nodes u_{-1} = u_1, u_{n} = u_{n-2}, / dx^2."""
    _, cat = _namespace(u)
    left = cat([u[..., 1:2], u[..., :-1]])
    right = cat([u[..., 1:], u[..., -2:-1]])
    return (left - 2.0 * u + right) / params.dx**2


def coolant_gradient(w: Any, params: PlantParameters) -> Any:
    """B W: first-order upwind w_x with the inlet value U upstream of node 0.

    The paper's B is a central difference; upwind is what the characteristic scheme reduces to at
    l = 1, it respects the direction of flow and it uses the inlet value, so the greedy controller
    sees the cold coolant that sigma > 0 brings in.
    """
    _, cat = _namespace(w)
    upstream = cat([w[..., :1] * 0.0 + params.inlet_temperature, w[..., :-1]])
    return (w - upstream) / params.dx


def dynamics(u: Any, w: Any, sigma: Any, params: PlantParameters) -> tuple[Any, Any]:
    """f(u, w, sigma) of paper eqs. ODE1-ODE2 with +D u_xx: returns (du/dt, dw/dt).

    u, w: (..., nx); sigma: scalar or (...,). Differentiable by torch autograd in u and w.
    """
    if not isinstance(sigma, (int, float)):
        sigma = sigma[..., None]
    exchange = (w - u) / params.resistance
    u_dot = params.diffusion * laplacian(u, params) + heat_generation(u, params) + exchange
    w_dot = -sigma * coolant_gradient(w, params) - exchange
    return u_dot, w_dot


# --------------------------------------------------------------------------------------------
# Stepper: Crank-Nicolson + characteristics + Newton, w eliminated, batched, compiled
# --------------------------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def _step_one(u, w, sigma, u_out, w_out, D, R, U, k, linear, dt, dx, exact_inlet, tol, max_iter):
    """One step of one plant; returns the Newton iterations used (negative if not converged).

    Reduced system in u' (w' eliminated): M u' - h(u')/2 = b, M tridiagonal with diagonal
    ``diag``, sub-diagonal -sub[i] and super-diagonal -sup[i] (Neumann rows carry 2c).
    """
    n = u.shape[0]
    l = sigma * dt / dx
    c = D / (2.0 * dx * dx)
    inv_dt = 1.0 / dt
    half_r = 1.0 / (2.0 * R)
    a = 1.0 / (inv_dt + half_r)             # w' = a (rw + u'/(2R)) from the w rows
    dirichlet = exact_inlet and l > 0.0
    work = np.empty((5, n))
    b, rw, diag, g, jd = work[0], work[1], work[2], work[3], work[4]
    # ---- right-hand sides: A z + h(z)/2 ----
    for i in range(n):
        if i == 0:
            lap = 2.0 * (u[1] - u[0])
        elif i == n - 1:
            lap = 2.0 * (u[n - 2] - u[n - 1])
        else:
            lap = u[i - 1] - 2.0 * u[i] + u[i + 1]
        h = k * u[i] if linear else np.exp(k * u[i])
        ru = u[i] * inv_dt + c * lap + (w[i] - u[i]) * half_r + 0.5 * h
        if i == 0:
            if exact_inlet:
                w_foot = (1.0 - l) * w[0] + l * U
                u_foot = (1.0 - l) * u[0] + l * u[1]
                rw[0] = w_foot * inv_dt + (u_foot - w_foot) * half_r
            else:
                # the authors' inlet row: +l U in the coupling term, foot of u reflected at x = 0
                rw[0] = ((1.0 - l) * w[0] + l * U) * inv_dt \
                    + ((1.0 - l) * u[0] + l * u[1] - (1.0 - l) * w[0] + l * U) * half_r
        else:
            w_foot = (1.0 - l) * w[i] + l * w[i - 1]
            u_foot = (1.0 - l) * u[i] + l * u[i - 1]
            rw[i] = w_foot * inv_dt + (u_foot - w_foot) * half_r
        if i == 0 and dirichlet:
            b[i] = ru + U * half_r             # w'_0 = U is known
            diag[i] = inv_dt + half_r + 2.0 * c
        else:
            b[i] = ru + a * rw[i] * half_r
            diag[i] = inv_dt + half_r - a * half_r * half_r + 2.0 * c
    # ---- Newton-Raphson, one Thomas solve per iteration ----
    z = u_out
    for i in range(n):
        z[i] = u[i]
    c2 = 2.0 * c
    iterations = -max_iter
    previous_step = np.inf
    for it in range(1, max_iter + 1):
        scale = 0.0
        for i in range(n):
            if linear:
                h = k * z[i]
                hp = k
            else:
                h = np.exp(k * z[i])
                hp = k * h
            mz = diag[i] * z[i]
            if i == 0:
                mz -= c2 * z[1]
            elif i == n - 1:
                mz -= c2 * z[n - 2]
            else:
                mz -= c * (z[i - 1] + z[i + 1])
            g[i] = mz - 0.5 * h - b[i]
            jd[i] = diag[i] - 0.5 * hp
            scale = max(scale, abs(z[i]))
        # Thomas: forward sweep keeps 1/d'_i in jd, back substitution overwrites g with the update
        jd[0] = 1.0 / jd[0]
        for i in range(1, n):
            sub = c2 if i == n - 1 else c
            sup_prev = c2 if i == 1 else c
            jd[i] = 1.0 / (jd[i] - sub * sup_prev * jd[i - 1])
            g[i] = g[i] + sub * g[i - 1] * jd[i - 1]
        g[n - 1] = g[n - 1] * jd[n - 1]
        step = abs(g[n - 1])
        for i in range(n - 2, -1, -1):
            sup = c2 if i == 0 else c
            g[i] = (g[i] + sup * g[i + 1]) * jd[i]
            step = max(step, abs(g[i]))
        for i in range(n):
            z[i] -= g[i]
        if not (step == step):               # NaN: give up at once
            break
        threshold = tol * (1.0 + scale)
        # converged when this update, or the next one predicted from the quadratic rate, is below tol
        if linear or step <= threshold or (it > 1 and step < previous_step and step * step / previous_step <= threshold):
            iterations = it
            break
        previous_step = step
    for i in range(n):
        w_out[i] = a * (rw[i] + z[i] * half_r)
    if dirichlet:
        w_out[0] = U
    return iterations


@numba.njit(cache=True, nogil=True)
def _finish_one(u_out, w_out, iterations, dx, limit):
    """Reward -dx sum u^2 and the terminated flag of one plant; a blown-up state is made finite."""
    total = 0.0
    blown = iterations < 0
    for i in range(u_out.shape[0]):
        if not (abs(u_out[i]) <= limit and abs(w_out[i]) <= limit):     # also catches NaN
            blown = True
    if blown:
        for i in range(u_out.shape[0]):
            u_out[i] = min(max(u_out[i], -limit), limit) if u_out[i] == u_out[i] else limit
            w_out[i] = min(max(w_out[i], -limit), limit) if w_out[i] == w_out[i] else limit
    for i in range(u_out.shape[0]):
        total += u_out[i] * u_out[i]
    return -dx * total, blown


@numba.njit(cache=True, nogil=True)
def _step_batch_serial(u, w, sigma, u_out, w_out, iterations, rewards, terminated, limit,
                       D, R, U, k, linear, dt, dx, exact, tol, max_iter):
    for p in range(u.shape[0]):
        iterations[p] = _step_one(u[p], w[p], sigma[p], u_out[p], w_out[p],
                                  D, R, U, k, linear, dt, dx, exact, tol, max_iter)
        rewards[p], terminated[p] = _finish_one(u_out[p], w_out[p], iterations[p], dx, limit)


@numba.njit(cache=True, nogil=True, parallel=True)
def _step_batch_parallel(u, w, sigma, u_out, w_out, iterations, rewards, terminated, limit,
                         D, R, U, k, linear, dt, dx, exact, tol, max_iter):
    for p in numba.prange(u.shape[0]):
        iterations[p] = _step_one(u[p], w[p], sigma[p], u_out[p], w_out[p],
                                  D, R, U, k, linear, dt, dx, exact, tol, max_iter)
        rewards[p], terminated[p] = _finish_one(u_out[p], w_out[p], iterations[p], dx, limit)


PARALLEL_BATCH_THRESHOLD = 64   # below this, thread start-up costs more than it saves


class Stepper:
    """Advances a batch of plants by one dt; one sigma per plant.

    ``step(u, w, sigma)`` takes (B, nx) arrays and a (B,) sigma and returns new (B, nx) arrays and
    the Newton iterations used per plant (negative: not converged within newton_max_iterations).
    """

    def __init__(self, params: PlantParameters) -> None:
        params.check_stepper_limit()
        self.params = params
        self._scalars = (float(params.diffusion), float(params.resistance), float(params.inlet_temperature),
                         float(params.heat_rate), params.heat_generation == "linear", float(params.dt),
                         float(params.dx), params.inlet == "exact", float(params.newton_tolerance),
                         int(params.newton_max_iterations))

    @property
    def x(self) -> np.ndarray:
        return self.params.x

    @property
    def dx(self) -> float:
        return self.params.dx

    def initial_state(self, coefficients: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return initial_state(coefficients, self.params)

    def step(self, u: np.ndarray, w: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        result = self.advance(u, w, sigma)
        if np.ndim(u) == 1:
            return result.u[0], result.w[0], result.newton_iterations
        return result.u, result.w, result.newton_iterations

    def advance(self, u: np.ndarray, w: np.ndarray, sigma: np.ndarray) -> "Transition":
        """One step of a (B, nx) or (nx,) batch with reward and blow-up checks fused into the kernel."""
        u = np.ascontiguousarray(u, dtype=np.float64)
        w = np.ascontiguousarray(w, dtype=np.float64)
        single = u.ndim == 1
        if single:
            u, w = u[None], w[None]
        sigma = np.ascontiguousarray(np.broadcast_to(np.asarray(sigma, dtype=np.float64), (u.shape[0],)))
        if u.shape[-1] != self.params.nx or w.shape != u.shape:
            raise ValueError(f"expected u and w of shape (B, {self.params.nx}), got {u.shape} and {w.shape}")
        if not np.all((sigma >= 0.0) & (sigma <= 1.0)):
            raise ValueError(f"sigma must lie in [0, 1], got {sigma[~((sigma >= 0) & (sigma <= 1))][:4]}")
        u_out, w_out = np.empty_like(u), np.empty_like(w)
        batch = u.shape[0]
        iterations = np.empty(batch, dtype=np.int64)
        rewards = np.empty(batch)
        terminated = np.empty(batch, dtype=np.bool_)
        kernel = _step_batch_parallel if batch >= PARALLEL_BATCH_THRESHOLD else _step_batch_serial
        kernel(u, w, sigma, u_out, w_out, iterations, rewards, terminated, float(self.params.blowup_limit),
               *self._scalars)
        return Transition(u_out, w_out, rewards, terminated, iterations)


@dataclass
class Transition:
    """Result of advancing a batch of plants one step (what envs and the sim node publish)."""

    u: np.ndarray                  # (B, nx) pack temperature after the step (finite)
    w: np.ndarray                  # (B, nx) coolant temperature after the step (finite)
    reward: np.ndarray             # (B,) -dx sum u^2 (finite)
    terminated: np.ndarray         # (B,) blow-up or Newton failure
    newton_iterations: np.ndarray  # (B,) iterations used (negative: not converged)


class Plant(Protocol):
    """What every plant offers (the PDE Stepper, the lumped pack, a user's model), in the manner of
    Gymnasium's FuncEnv: evaluation, robustness and the vector env take any Plant."""

    params: PlantParameters      # dt, episode length and the physical parameters; nx = len(x)

    @property
    def x(self) -> np.ndarray: ...            # node (or cell-centre) positions, what the plant publishes

    @property
    def dx(self) -> float: ...                # the weight of the reward -dx sum u^2

    def initial_state(self, coefficients: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def advance(self, u: np.ndarray, w: np.ndarray, sigma: np.ndarray) -> Transition: ...


def finish_transition(u_next: np.ndarray, w_next: np.ndarray, converged: np.ndarray, dx: float,
                      limit: float) -> Transition:
    """Reward -dx sum u^2 and the blow-up check for a (B, nx) batch a plant has advanced, with the
    compiled kernel's own ``_finish_one`` (the one definition of both): a blown-up or unconverged
    plant ends as terminated, with a finite state and reward."""
    u_next, w_next = np.ascontiguousarray(u_next, dtype=np.float64), np.ascontiguousarray(w_next, dtype=np.float64)
    iterations = np.where(converged, 1, -1).astype(np.int64)
    rewards, terminated = np.empty(len(u_next)), np.empty(len(u_next), dtype=np.bool_)
    for index in range(len(u_next)):
        rewards[index], terminated[index] = _finish_one(u_next[index], w_next[index], iterations[index], dx, limit)
    return Transition(u_next, w_next, rewards, terminated, iterations)


def transition(stepper: Plant, u: np.ndarray, w: np.ndarray, sigma: np.ndarray) -> Transition:
    """Step, then end blown-up or unconverged plants as terminated with a finite state and reward."""
    return stepper.advance(u, w, sigma)

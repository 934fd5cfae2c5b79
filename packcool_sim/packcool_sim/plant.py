"""The fluid-cooled battery-pack plant: parameters, semi-discrete dynamics, the stepper and its adjoint.

    C u_t = D u_xx + h(u) + (w - u)/R      u_x(0,t) = u_x(1,t) = 0      (pack temperature)
    w_t = -v sigma w_x + (u - w)/R         w(0,t) = U                   (coolant temperature)
    h(u) = a + exp(k u)  or  a + k u

C is the pack's heat capacity (its thermal time constant relative to the coolant's), a a heat
offset (a constant load), v the coolant's speed at sigma = 1. The paper's plant is C = 1, a = 0,
v = 1. The paper (eq. PDE1) prints -D u_xx, which is anti-diffusion and ill-posed; the authors'
code and the physics use +D u_xx, and so does everything here (stepper and HJB residual alike).

Scheme (paper appendix A, after Kato et al. 2021): Crank-Nicolson in time for diffusion, reaction
and heat generation; advection by the method of characteristics with linear interpolation of the
foot (l = v sigma dt / dx <= 1). The nonlinear system A+ z' - h(z')/2 = A z + h(z)/2 is solved by
Newton-Raphson. The w rows are diagonal in w', so w' is eliminated and each Newton iteration is a
single tridiagonal (Thomas) solve in u': O(nx) per step instead of a dense (2 nx)^2 solve. The
adjoint of that step (``rollout``: exact cost gradients for the optimiser and MPC) sits beside it.

Inlet: ``inlet="exact"`` (default) imposes w(0,t) = U whenever sigma > 0. ``inlet="upwind"`` makes
node 0 a cell the coolant enters: w_0 follows its characteristic from the inlet value U upstream
and is not pinned (what a plant of lumped cells does; ``dynamics`` is its limit at every node).
``inlet="reference"`` reproduces the authors' inlet row (sign +l U/(2R) in the coupling term and no
Dirichlet value), which matches their published trajectories to round-off.

Adding a plant parameter: a field of PlantParameters (with its metadata), its slot in
KERNEL_FIELDS, and its terms in ``dynamics``, ``_step_one`` and ``_adjoint_step`` (the tests
check the three against each other at non-default values of every parameter).

No ROS and no torch import here: this module is the single source of the physics.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import InitVar, dataclass, field
from typing import Any, Protocol

import numba
import numpy as np

HEAT_GENERATION_KINDS = ("exp", "linear")
INLET_KINDS = ("exact", "reference", "upwind")


class PlantConfigError(ValueError):
    """A plant parameter is invalid; the message names the parameter and the allowed range."""


def parameter(default: Any, help: str, value_range: tuple[float, float] | None = None, *,
              reported: bool = False, choices: tuple[str, ...] | None = None) -> Any:
    """A PlantParameters field with its meaning, its allowed range (inclusive) or choices, and whether a plant
    reports it in its states (the physical parameters a controller needs; not grid, dt or solver settings)."""
    return field(default=default, metadata={"help": help, "range": value_range, "reported": reported,
                                            "choices": choices})


@dataclass(frozen=True)
class PlantParameters:
    """Every parameter of the plant, with the paper's defaults (appendix A); the one definition that the
    stepper, the lumped plant, the optimum, MPC, the controllers, checkpoints and PackState share."""

    nx: int = parameter(101, "grid nodes on [0, 1]", (3, 100001))
    dt: float = parameter(0.01, "time step [s]; v sigma dt / dx <= 1 for the stepper", (1e-9, 1e6))
    diffusion: float = parameter(0.01, "D, thermal diffusion in the pack", (0.0, 1e6), reported=True)
    resistance: float = parameter(2.0, "R, thermal resistance pack <-> coolant", (1e-9, 1e9), reported=True)
    inlet_temperature: float = parameter(-5.0, "U, coolant temperature at the inlet x = 0", (-1e6, 1e6),
                                         reported=True)
    heat_generation: str = parameter("exp", "h(u) = a + exp(k u) (exp) or a + k u (linear)", reported=True,
                                     choices=HEAT_GENERATION_KINDS)
    heat_rate: float = parameter(0.1, "k in h(u)", (0.0, 1e3), reported=True)
    heat_offset: float = parameter(0.0, "a in h(u): heat generated at u = 0 beyond exp(0) (a constant load)",
                                   (-1e6, 1e6), reported=True)
    heat_capacity: float = parameter(1.0, "C, the pack's heat capacity: C u_t = D u_xx + h(u) + (w - u)/R",
                                     (1e-6, 1e6), reported=True)
    coolant_speed: float = parameter(1.0, "v, the coolant's speed at sigma = 1: w_t = -v sigma w_x + ...",
                                     (1e-6, 1e6), reported=True)
    episode_steps: int = parameter(1000, "steps per episode (t in [0, 10])", (1, 10**9))
    fourier_modes: int = parameter(10, "cosine modes C_0..C_{N-1} of the initial condition", (1, 100001))
    ic_amplitude: float = parameter(2.0, "C_n ~ U(-a, a) in the initial condition", (0.0, 1e6))
    inlet: str = parameter("exact", "exact (w(0) = U), reference (the authors' inlet row) or upwind (node 0 a cell "
                           "fed with U)", reported=True, choices=INLET_KINDS)
    newton_tolerance: float = parameter(1e-12, "Newton: stop when max |update| <= tol (1 + max |u|)", (1e-16, 1.0))
    newton_max_iterations: int = parameter(25, "Newton iteration cap", (1, 1000))
    blowup_limit: float = parameter(1.0e3, "|u| above this ends the episode as terminated", (1e-6, 1e12))
    # False: a plant description that no Stepper integrates (the controller's view of a plant)
    stepper_limit: InitVar[bool] = True

    def __post_init__(self, stepper_limit: bool) -> None:
        for item in dataclasses.fields(self):
            value, meta = getattr(self, item.name), item.metadata
            if meta["choices"] is not None:
                if value not in meta["choices"]:
                    raise PlantConfigError(f"plant parameter {item.name} must be one of {meta['choices']}, "
                                           f"got {value!r}")
                continue
            if item.type == "int":
                if not isinstance(value, (int, np.integer)) or isinstance(value, bool):
                    raise PlantConfigError(f"plant parameter {item.name} must be an integer, got {value!r}")
            elif not (isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value)):
                raise PlantConfigError(f"plant parameter {item.name} must be a finite number, got {value!r}")
            low, high = meta["range"]
            if not low <= value <= high:
                raise PlantConfigError(f"plant parameter {item.name} must lie in [{low:g}, {high:g}], got {value!r}")
        if self.fourier_modes > self.nx:
            raise PlantConfigError(f"plant parameter fourier_modes must be in [1, nx={self.nx}], "
                                   f"got {self.fourier_modes}")
        if stepper_limit:
            self.check_stepper_limit()

    @property
    def courant_number(self) -> float:
        """l = v sigma dt / dx at sigma = 1: the cells the coolant moves in one step."""
        return self.coolant_speed * self.dt / self.dx

    def check_stepper_limit(self) -> None:
        """The characteristic stepper's limit v sigma dt / dx <= 1 at sigma = 1, a limit of the scheme, not the
        plant (``substeps`` says how many steps of dt / n a model of such a plant takes)."""
        if self.courant_number > 1.0 + 1e-12:
            raise PlantConfigError(f"v sigma dt / dx = {self.courant_number:.4g} > 1 at sigma = 1: the "
                                   f"characteristic foot leaves its cell; use dt <= dx / v = "
                                   f"{self.dx / self.coolant_speed:.4g}")

    @property
    def substeps(self) -> int:
        """Steps of dt / substeps that keep the stepper within its limit (1 for every plant it takes as is)."""
        return max(1, math.ceil(self.courant_number - 1e-9))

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

    @property
    def kernel(self) -> np.ndarray:
        """The record the compiled step and adjoint kernels take: shape (1,), dtype KERNEL_DTYPE."""
        record = np.zeros(1, dtype=KERNEL_DTYPE)
        values = {"linear": self.heat_generation == "linear", "dx": self.dx,
                  "exact_inlet": self.inlet != "reference", "pinned_inlet": self.inlet == "exact"}
        for name, _ in KERNEL_FIELDS:
            record[name] = values[name] if name in values else getattr(self, name)
        return record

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
        for item in dataclasses.fields(cls):
            if item.name in values:
                value = values[item.name]
                if item.type == "float" and isinstance(value, int) and not isinstance(value, bool):
                    value = float(value)
                coerced[item.name] = value
        return cls(**coerced, stepper_limit=stepper_limit)

    # ---- what a plant reports in its states, by name (PackState.parameter_names / parameter_values) ----

    @classmethod
    def reported_names(cls) -> tuple[str, ...]:
        """The parameters a plant reports, in the order packcool's plants send them."""
        return tuple(item.name for item in dataclasses.fields(cls) if item.metadata["reported"])

    def report(self) -> tuple[tuple[str, ...], tuple[float, ...]]:
        """(names, values) of the reported parameters; a kind (heat_generation, inlet) is its index in the choices."""
        names = self.reported_names()
        return names, tuple(float(encode_parameter(name, getattr(self, name))) for name in names)

    def with_report(self, names: list[str] | tuple[str, ...], values: list[float] | tuple[float, ...]
                    ) -> tuple["PlantParameters", tuple[str, ...]]:
        """A copy with the reported values (by name) applied, and the names it does not know (ignored).

        Raises PlantConfigError for values no plant can have (a kind's index out of range, a non-finite value)."""
        if len(names) != len(values):
            raise PlantConfigError(f"{len(names)} parameter names but {len(values)} values")
        known = set(self.reported_names())
        changes, unknown = {}, []
        for name, value in zip(names, values):
            if name in known:
                changes[name] = decode_parameter(name, float(value))
            else:
                unknown.append(name)
        return self.from_dict(self.to_dict() | changes, stepper_limit=False), tuple(unknown)


# The positional report of earlier plants, PackState.plant_parameters = [D, R, U, k]: still read.
POSITIONAL_PARAMETERS = ("diffusion", "resistance", "inlet_temperature", "heat_rate")


def _choices(name: str) -> tuple[str, ...] | None:
    return {item.name: item.metadata["choices"] for item in dataclasses.fields(PlantParameters)}[name]


def encode_parameter(name: str, value: Any) -> float:
    """A parameter's value as a number on the wire: a kind is its index in the field's choices."""
    choices = _choices(name)
    return float(choices.index(value)) if choices is not None else float(value)


def decode_parameter(name: str, value: float) -> Any:
    """The inverse of encode_parameter; PlantConfigError for a kind's index that names no choice."""
    choices = _choices(name)
    if choices is None:
        return value
    if not (np.isfinite(value) and value == int(value) and 0 <= int(value) < len(choices)):
        raise PlantConfigError(f"plant parameter {name}: {value!r} is not one of the indices of {choices}")
    return choices[int(value)]


# The plant as the compiled kernels see it: one numpy record with named fields (numba reads them by name,
# p.diffusion; a record crosses into a kernel in 0.4 us, a NamedTuple of the same fields in 2.2 us).
KERNEL_FIELDS = (("diffusion", np.float64), ("resistance", np.float64), ("inlet_temperature", np.float64),
                 ("heat_rate", np.float64), ("heat_offset", np.float64), ("heat_capacity", np.float64),
                 ("coolant_speed", np.float64), ("linear", np.bool_), ("dt", np.float64), ("dx", np.float64),
                 ("exact_inlet", np.bool_), ("pinned_inlet", np.bool_), ("newton_tolerance", np.float64),
                 ("newton_max_iterations", np.int64), ("blowup_limit", np.float64))
KERNEL_DTYPE = np.dtype(list(KERNEL_FIELDS))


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
    """h(u): a + exp(k u) (paper default, a = 0) or a + k u."""
    exp, _ = _namespace(u)
    if params.heat_generation == "exp":
        return params.heat_offset + exp(params.heat_rate * u)
    return params.heat_offset + params.heat_rate * u


def laplacian(u: Any, params: PlantParameters) -> Any:
    """Second difference of u with the Neumann ghost nodes u_{-1} = u_1, u_{n} = u_{n-2}, / dx^2."""
    _, cat = _namespace(u)
    left = cat([u[..., 1:2], u[..., :-1]])
    right = cat([u[..., 1:], u[..., -2:-1]])
    return (left - 2.0 * u + right) / params.dx**2


def coolant_gradient(w: Any, params: PlantParameters) -> Any:
    """B W, what sigma multiplies in -w_t: v times the first-order upwind w_x with the inlet value U upstream
    of node 0.

    The paper's B is a central difference; upwind is what the characteristic scheme reduces to at
    l = 1, it respects the direction of flow and it uses the inlet value, so the greedy controller
    sees the cold coolant that sigma > 0 brings in.
    """
    _, cat = _namespace(w)
    upstream = cat([w[..., :1] * 0.0 + params.inlet_temperature, w[..., :-1]])
    return params.coolant_speed * (w - upstream) / params.dx


def coolant_direction(w: Any, params: PlantParameters) -> Any:
    """(0, B W): d(u, w)/dt per unit of -sigma, the direction along which the critic's derivative is the greedy
    law's switching function grad_W V . B W."""
    _, cat = _namespace(w)
    slope = coolant_gradient(w, params)
    return cat([slope * 0.0, slope])


def dynamics(u: Any, w: Any, sigma: Any, params: PlantParameters) -> tuple[Any, Any]:
    """f(u, w, sigma) of paper eqs. ODE1-ODE2 with +D u_xx (and C, a, v): returns (du/dt, dw/dt).

    u, w: (..., nx); sigma: scalar or (...,). Differentiable by torch autograd in u and w.
    """
    if not isinstance(sigma, (int, float)):
        sigma = sigma[..., None]
    exchange = (w - u) / params.resistance
    u_dot = (params.diffusion * laplacian(u, params) + heat_generation(u, params) + exchange) / params.heat_capacity
    w_dot = -sigma * coolant_gradient(w, params) - exchange
    return u_dot, w_dot


# --------------------------------------------------------------------------------------------
# The step: Crank-Nicolson + characteristics + Newton, w eliminated, batched, compiled
# --------------------------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def _step_one(u, w, sigma, u_out, w_out, p):
    """One step of one plant (p: a KERNEL_DTYPE record); returns the Newton iterations used (negative if not converged).

    Reduced system in u' (w' eliminated): M u' - h(u')/2 = b, M tridiagonal with diagonal
    ``diag``, sub-diagonal -sub[i] and super-diagonal -sup[i] (Neumann rows carry 2c). The u rows
    carry C / dt, the w rows 1 / dt.
    """
    n = u.shape[0]
    k, offset, linear, U = p.heat_rate, p.heat_offset, p.linear, p.inlet_temperature
    l = p.coolant_speed * sigma * p.dt / p.dx
    c = p.diffusion / (2.0 * p.dx * p.dx)
    inv_dt = 1.0 / p.dt
    capacity_dt = p.heat_capacity * inv_dt
    half_r = 1.0 / (2.0 * p.resistance)
    a = 1.0 / (inv_dt + half_r)             # w' = a (rw + u'/(2R)) from the w rows
    dirichlet = p.pinned_inlet and l > 0.0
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
        h = offset + (k * u[i] if linear else np.exp(k * u[i]))
        ru = u[i] * capacity_dt + c * lap + (w[i] - u[i]) * half_r + 0.5 * h
        if i == 0:
            if p.exact_inlet:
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
            diag[i] = capacity_dt + half_r + 2.0 * c
        else:
            b[i] = ru + a * rw[i] * half_r
            diag[i] = capacity_dt + half_r - a * half_r * half_r + 2.0 * c
    # ---- Newton-Raphson, one Thomas solve per iteration ----
    z = u_out
    for i in range(n):
        z[i] = u[i]
    c2 = 2.0 * c
    max_iter = p.newton_max_iterations
    iterations = -max_iter
    previous_step = np.inf
    for it in range(1, max_iter + 1):
        scale = 0.0
        for i in range(n):
            if linear:
                h = offset + k * z[i]
                hp = k
            else:
                e = np.exp(k * z[i])
                h = offset + e
                hp = k * e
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
        threshold = p.newton_tolerance * (1.0 + scale)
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
def step_batch_serial(u, w, sigma, u_out, w_out, iterations, rewards, terminated, record):
    """One step of a (B, nx) batch into the outputs (the Stepper's ``advance`` below the parallel threshold); public
    so that other compiled code can step the plants in the same call (the trainer's collection, after the act)."""
    p = record[0]
    for b in range(u.shape[0]):
        iterations[b] = _step_one(u[b], w[b], sigma[b], u_out[b], w_out[b], p)
        rewards[b], terminated[b] = _finish_one(u_out[b], w_out[b], iterations[b], p.dx, p.blowup_limit)


@numba.njit(cache=True, nogil=True, parallel=True)
def _step_batch_parallel(u, w, sigma, u_out, w_out, iterations, rewards, terminated, record):
    for b in numba.prange(u.shape[0]):       # the record is read inside the loop: numba cannot share it across threads
        p = record[0]
        iterations[b] = _step_one(u[b], w[b], sigma[b], u_out[b], w_out[b], p)
        rewards[b], terminated[b] = _finish_one(u_out[b], w_out[b], iterations[b], p.dx, p.blowup_limit)


# --------------------------------------------------------------------------------------------
# The adjoint of the step, beside it: exact cost gradients (optimal control, MPC)
# --------------------------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def _adjoint_step(u, w, z, sigma, gu_next, gw_next, gu, gw, p):
    """Pull the cost gradient (gu_next, gw_next) at the step's output back to its input (gu, gw); returns d/dsigma.

    Mirrors _step_one: w' = a (rw + z/(2R)) per non-Dirichlet row, z solves M z - h(z)/2 = b(u, w, l)
    (implicit function theorem: dz = J^-1 db with the tridiagonal Newton Jacobian J at the solution).
    """
    n = u.shape[0]
    k, linear, U = p.heat_rate, p.linear, p.inlet_temperature
    l = p.coolant_speed * sigma * p.dt / p.dx
    c = p.diffusion / (2.0 * p.dx * p.dx)
    c2 = 2.0 * c
    inv_dt = 1.0 / p.dt
    capacity_dt = p.heat_capacity * inv_dt
    half_r = 1.0 / (2.0 * p.resistance)
    a = 1.0 / (inv_dt + half_r)
    dirichlet = p.pinned_inlet and l > 0.0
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
            diagonal = capacity_dt + half_r + c2
        else:
            diagonal = capacity_dt + half_r - a * half_r * half_r + c2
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
    explicit_u = capacity_dt - half_r          # d ru_i / d u_i without diffusion and h
    explicit_w = inv_dt - half_r               # d rw_i / d w_foot
    for i in range(n):
        m = mu[i]
        if not (i == 0 and dirichlet):
            grw[i] += a * half_r * m
        hpu = k if linear else k * np.exp(k * u[i])
        gu[i] += m * (explicit_u + 0.5 * hpu)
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
            gw[0] += g * (1.0 - l) * explicit_w
            gu[0] += g * (1.0 - l) * half_r
            gu[1] += g * l * half_r
            if p.exact_inlet:
                g_l += g * ((U - w[0]) * explicit_w + (u[1] - u[0]) * half_r)
            else:
                g_l += g * ((U - w[0]) * inv_dt + (u[1] - u[0] + w[0] + U) * half_r)
        else:
            gw[i] += g * (1.0 - l) * explicit_w
            gw[i - 1] += g * l * explicit_w
            gu[i] += g * (1.0 - l) * half_r
            gu[i - 1] += g * l * half_r
            g_l += g * ((w[i - 1] - w[i]) * explicit_w + (u[i - 1] - u[i]) * half_r)
    return g_l * p.coolant_speed * p.dt / p.dx


@numba.njit(cache=True, nogil=True)
def _forward_one(sigma, us, ws, weights, p):
    """Roll one plant from us[0], ws[0] under sigma, filling us, ws; returns (weighted cost, converged)."""
    cost = 0.0
    converged = True
    for t in range(sigma.shape[0]):
        iterations = _step_one(us[t], ws[t], sigma[t], us[t + 1], ws[t + 1], p)
        converged = converged and iterations > 0
        total = 0.0
        for i in range(us.shape[1]):
            total += us[t + 1, i] * us[t + 1, i]
        cost += weights[t] * p.dx * total
    return cost, converged


@numba.njit(cache=True, nogil=True)
def _backward_one(sigma, us, ws, weights, grad_sigma, costates, p):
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
            gu[i] += 2.0 * weights[t] * p.dx * us[t + 1, i]
        grad_sigma[t] = _adjoint_step(us[t], ws[t], us[t + 1], sigma[t], gu, gw, gu_previous, gw_previous, p)
        gu, gu_previous = gu_previous, gu
        gw, gw_previous = gw_previous, gw
    for i in range(n):
        costates[0, i] = gu[i]
        costates[0, n + i] = gw[i]


@numba.njit(cache=True, nogil=True, parallel=True)
def _cost_gradient_batch(sigma, us, ws, weights, costs, converged, grad_sigma, costates, record, with_gradient):
    for b in numba.prange(sigma.shape[0]):   # the record is read inside the loop: numba cannot share it across threads
        p = record[0]
        costs[b], converged[b] = _forward_one(sigma[b], us[b], ws[b], weights, p)
        if with_gradient:
            _backward_one(sigma[b], us[b], ws[b], weights, grad_sigma[b], costates[b], p)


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


def rollout(u0: np.ndarray, w0: np.ndarray, sigma: np.ndarray, params: PlantParameters,
            discount: float = 1.0, gradient: bool = True, costate_path: bool = False) -> Rollout:
    """Forward pass (and adjoint pass) of (B, nx) states under (B, T) schedules with cost weights discount^t;
    ``costate_path`` keeps the costate at every step, not only at t = 0."""
    params.check_stepper_limit()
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
    _cost_gradient_batch(sigma, us, ws, weights, costs, converged, grad_sigma, costates, params.kernel, gradient)
    return Rollout(costs, grad_sigma, costates, us, ws, converged)


# --------------------------------------------------------------------------------------------
# Stepper and the Plant protocol
# --------------------------------------------------------------------------------------------

PARALLEL_BATCH_THRESHOLD = 64   # below this, thread start-up costs more than it saves


class Stepper:
    """Advances a batch of plants by one dt; one sigma per plant.

    ``step(u, w, sigma)`` takes (B, nx) arrays and a (B,) sigma and returns new (B, nx) arrays and
    the Newton iterations used per plant (negative: not converged within newton_max_iterations).
    """

    def __init__(self, params: PlantParameters, substep: bool = False) -> None:
        """``substep``: a plant beyond the scheme's limit v dt / dx <= 1 (an identified one, say) is advanced in
        ``params.substeps`` steps of dt / n with sigma held, instead of being refused."""
        if not substep:
            params.check_stepper_limit()
        self.params = params
        self.substeps = params.substeps if substep else 1
        inner = params.replace(dt=params.dt / self.substeps) if self.substeps > 1 else params
        self.kernel = inner.kernel

    @property
    def x(self) -> np.ndarray:
        return self.params.x

    @property
    def dx(self) -> float:
        return self.params.dx

    def initial_state(self, coefficients: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return initial_state(coefficients, self.params)

    def compiled_record(self, batch: int) -> np.ndarray | None:
        """The record with which one ``step_batch_serial`` call is this stepper's whole ``advance`` of ``batch`` plants
        (one step per dt, a serial batch), for compiled callers; None where it is not (substeps, a parallel batch,
        a subclass's own ``advance``)."""
        plain = type(self).advance is Stepper.advance and self.substeps == 1
        return self.kernel if plain and batch < PARALLEL_BATCH_THRESHOLD else None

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
        sigma = np.asarray(sigma, dtype=np.float64)
        if sigma.shape != (u.shape[0],) or not sigma.flags.c_contiguous:
            sigma = np.ascontiguousarray(np.broadcast_to(sigma, (u.shape[0],)))
        if u.shape[-1] != self.params.nx or w.shape != u.shape:
            raise ValueError(f"expected u and w of shape (B, {self.params.nx}), got {u.shape} and {w.shape}")
        if sigma.size and not (0.0 <= sigma.min() and sigma.max() <= 1.0):     # false for NaN too
            raise ValueError(f"sigma must lie in [0, 1], got {sigma[~((sigma >= 0) & (sigma <= 1))][:4]}")
        u_out, w_out = np.empty_like(u), np.empty_like(w)
        batch = u.shape[0]
        iterations = np.empty(batch, dtype=np.int64)
        rewards = np.empty(batch)
        terminated = np.empty(batch, dtype=np.bool_)
        kernel = _step_batch_parallel if batch >= PARALLEL_BATCH_THRESHOLD else step_batch_serial
        kernel(u, w, sigma, u_out, w_out, iterations, rewards, terminated, self.kernel)
        for _ in range(self.substeps - 1):
            failed = terminated | (iterations < 0)
            kernel(u_out.copy(), w_out.copy(), sigma, u_out, w_out, iterations, rewards, terminated, self.kernel)
            terminated |= failed
            iterations = np.where(failed, -np.abs(iterations) - 1, iterations)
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


# --------------------------------------------------------------------------------------------
# The plant family the plant-aware controllers are trained over and scored on
# --------------------------------------------------------------------------------------------

# Each physical parameter's factor on the base plant, uniform in the range (the issue's +-50%).
FAMILY_FACTORS = {"diffusion": (0.5, 1.5), "resistance": (0.5, 1.5), "inlet_temperature": (0.5, 1.5),
                  "heat_rate": (0.5, 1.5), "heat_capacity": (0.5, 1.5), "coolant_speed": (0.5, 1.5)}
FAMILY_HEAT_OFFSET = (-0.5, 0.5)       # a around the base's (0): a constant load or sink of up to half of exp(0)
# The linear kind a + k u carries no load at u = 0 where the exp kind carries exp(0) = 1: its offset is drawn
# around base + 1, the same base load (a + k u is then exp's first-order expansion). Drawn around base, a
# linear member has a pack that the coolant holds far below the set point: costs 10-100 times the others'.
LINEAR_BASE_LOAD = 1.0
FAMILY_NODES = (21, 201)               # nx, log-uniform
FAMILY_DT = (0.005, 0.05)              # dt [s], log-uniform, within the stepper limit v dt / dx <= 1
FAMILY_EPISODE_SECONDS = 10.0          # every member's episode lasts 10 s of plant time (t in [0, 10])


def at_stepper_limit(plant: PlantParameters) -> PlantParameters:
    """``plant`` with dt at the stepper's limit, v dt / dx = 1 (its episode still 10 s): the upwind coolant then
    moves one node a step with no numerical diffusion, and its fronts stay sharp, as at the paper's plant and its
    variants; the family's log-uniform dt seldom comes close."""
    dt = plant.dx / plant.coolant_speed
    return plant.replace(dt=dt, episode_steps=int(round(FAMILY_EPISODE_SECONDS / dt)))


def axis_member(rng: np.random.Generator, base: PlantParameters | None = None, at_end: bool = False) -> PlantParameters:
    """``base`` (default: the paper's plant) with one physical parameter of FAMILY_FACTORS (drawn at even odds)
    scaled within its range (a parameter that is 0 stays 0), on base's grid at the stepper limit (dt = dx / v,
    whatever base's dt): the one-at-a-time variants a robustness table scores (D x0.5 at nx 101, dt 0.01), which
    the family's all-at-once draws, on their own grids, seldom come near. ``at_end``: the factor at one end of its
    range (either, at even odds), the family's edge, where a uniform draw seldom lands."""
    base = PlantParameters() if base is None else base
    name = list(FAMILY_FACTORS)[int(rng.integers(len(FAMILY_FACTORS)))]
    factor = FAMILY_FACTORS[name][int(rng.integers(2))] if at_end else rng.uniform(*FAMILY_FACTORS[name])
    changes = {name: getattr(base, name) * factor}
    dt = base.dx / changes.get("coolant_speed", base.coolant_speed)     # in one replace: a faster v is valid only so
    return base.replace(**changes, dt=dt, episode_steps=int(round(FAMILY_EPISODE_SECONDS / dt)))


def corner_member(rng: np.random.Generator, base: PlantParameters | None = None) -> PlantParameters:
    """A family member (family_member's draw) with two or three of its FAMILY_FACTORS (even odds; which ones
    drawn) at an end of their range, each end at even odds: the family's corners, where several parameters are
    extreme at once (session 30: hjb-greedy 10.2 % from the optimum on a member with C x0.51 and k x0.59),
    which neither the uniform draws nor the one-at-a-time edge variants reach. Where v's upper end passes the
    stepper limit on the member's grid, dt is cut to the limit, and below FAMILY_DT's least the grid coarsened
    (below FAMILY_NODES' least only for a base more than ~6.7 times the default's speed)."""
    member = family_member(rng, base)
    base = PlantParameters() if base is None else base
    names = list(FAMILY_FACTORS)
    chosen = rng.choice(len(names), size=int(rng.integers(2, 4)), replace=False)
    changes = {names[i]: getattr(base, names[i]) * FAMILY_FACTORS[names[i]][int(rng.integers(2))] for i in chosen}
    speed = changes.get("coolant_speed", member.coolant_speed)
    dt = max(FAMILY_DT[0], min(member.dt, member.dx / speed))
    nx = min(member.nx, int(math.floor(1.0 / (speed * dt) + 1e-9)) + 1)
    return member.replace(**changes, nx=nx, dt=dt, episode_steps=int(round(FAMILY_EPISODE_SECONDS / dt)),
                          fourier_modes=min(member.fourier_modes, nx))


def family_member(rng: np.random.Generator, base: PlantParameters | None = None) -> PlantParameters:
    """One plant of the family around ``base`` (default: the paper's plant): D, R, U, k, C, v at 0.5-1.5 times
    base, a within FAMILY_HEAT_OFFSET of base's (plus the base load LINEAR_BASE_LOAD for the other kind: a
    linear member of an exp base), h exp or linear (even odds), nx and dt log-uniform in their ranges, drawn
    again until v dt / dx <= 1 (the stepper's limit: at nx = 201 and v = 1.5, dt <= 0.0033 is out of range,
    so fine grids come with the smaller dt and v); v is drawn again where 1000 grids did not fit (a fast base)."""
    base = PlantParameters() if base is None else base
    changes: dict[str, Any] = {name: getattr(base, name) * rng.uniform(*factors)
                               for name, factors in FAMILY_FACTORS.items()}
    changes["heat_offset"] = base.heat_offset + rng.uniform(*FAMILY_HEAT_OFFSET)
    changes["heat_generation"] = HEAT_GENERATION_KINDS[int(rng.integers(2))]
    if changes["heat_generation"] != base.heat_generation:
        changes["heat_offset"] += LINEAR_BASE_LOAD if changes["heat_generation"] == "linear" else -LINEAR_BASE_LOAD
    for _ in range(100):
        for _ in range(1000):
            nx = int(round(math.exp(rng.uniform(math.log(FAMILY_NODES[0]), math.log(FAMILY_NODES[1])))))
            dt = math.exp(rng.uniform(math.log(FAMILY_DT[0]), math.log(FAMILY_DT[1])))
            if changes["coolant_speed"] * dt * (nx - 1) <= 1.0:
                break
        else:       # a fast base's v drawn where hardly any grid fits: v again (draws that fit are unchanged)
            changes["coolant_speed"] = base.coolant_speed * rng.uniform(*FAMILY_FACTORS["coolant_speed"])
            continue
        break
    else:
        raise PlantConfigError(f"no (nx, dt) of the family within the stepper limit v dt (nx - 1) <= 1 for coolant "
                               f"speeds around {base.coolant_speed:g} (nx >= {FAMILY_NODES[0]}, dt >= {FAMILY_DT[0]}: "
                               f"v <= {1.0 / (FAMILY_DT[0] * (FAMILY_NODES[0] - 1)):g})")
    return base.replace(**changes, nx=nx, dt=dt, episode_steps=int(round(FAMILY_EPISODE_SECONDS / dt)),
                        fourier_modes=min(base.fourier_modes, nx))

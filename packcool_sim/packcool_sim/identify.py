"""System identification: the plant family's parameters fitted to recorded states and coolant speeds.

Any plant that follows the contract publishes (u, w) on its grid and the sigma it applied. This
module fits PlantParameters (D, R, U, k, a, C, v and h's kind; nx and dt are the recording's) to
such a record in two stages:

1. Equation error, linear least squares: at each step's midpoint (what Crank-Nicolson uses) the
   model is linear in (v, v U, 1/R) for the coolant rows and, with R known, in (C, D, a) for the
   pack rows (and k for h = a + k u; for h = a + exp(k u), k by a scan). This start needs no guess.
2. Output error, nonlinear least squares (scipy's trust-region reflective): the one-step
   prediction of the model's own stepper (sub-stepped when v dt / dx > 1) against every recorded
   next state. The uncertainty is the usual (J^T J)^-1 s^2 at the optimum; residuals of a real
   plant are correlated, so it is a lower bound.

The whole-episode (open-loop) error runs the model from each episode's first state under the
recorded sigma, which is what a controller designed on the model relies on.

No ROS here: packcool_bag.identify reads the bag and writes the plant file.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from packcool_sim.plant import HEAT_GENERATION_KINDS, PlantParameters, Stepper, laplacian

FITTED = ("diffusion", "resistance", "inlet_temperature", "heat_rate", "heat_offset", "heat_capacity",
          "coolant_speed")
LOWER = {"diffusion": 0.0, "resistance": 1e-3, "inlet_temperature": -1e3, "heat_rate": 0.0, "heat_offset": -1e3,
         "heat_capacity": 1e-3, "coolant_speed": 1e-3}
MIN_TRANSITIONS = 100            # fewer recorded steps identify nothing reliably
MIN_SIGMA_SPREAD = 0.02          # std of sigma below which v (and U) cannot be told apart: a constant sigma
MAX_FIT_TRANSITIONS = 1500       # the output-error fit uses at most this many (spread over the record)
EXP_RATES = np.geomspace(1e-3, 2.0, 60)   # the k scan of the exp kind's equation-error start
INLETS = ("exact", "upwind")     # node 0 pinned to U (packcool's PDE) or a cell fed with U (lumped cells)


class IdentificationError(ValueError):
    """The record cannot identify the plant (too short, constant sigma, non-finite values)."""


@dataclass
class Recording:
    """Recorded episodes of one plant: states (T + 1, nx) and the sigma applied in each of the T steps."""

    u: list[np.ndarray]
    w: list[np.ndarray]
    sigma: list[np.ndarray]
    dt: float
    episode_steps: int | None = None     # the plant's episode length, where known (default: the longest run)

    def __post_init__(self) -> None:
        if not self.u:
            raise IdentificationError("no episode with at least two consecutive states")
        nx = {episode.shape[1] for episode in self.u}
        if len(nx) != 1:
            raise IdentificationError(f"the episodes have different grids ({sorted(nx)} nodes)")
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise IdentificationError(f"the record's time step must be a positive number, got {self.dt!r}")
        for u, w, sigma in zip(self.u, self.w, self.sigma):
            if not (np.all(np.isfinite(u)) and np.all(np.isfinite(w)) and np.all(np.isfinite(sigma))):
                raise IdentificationError("the record holds non-finite temperatures or sigma")
        if self.transitions < MIN_TRANSITIONS:
            raise IdentificationError(f"only {self.transitions} recorded steps; at least {MIN_TRANSITIONS} "
                                      f"are needed (record a longer probe run)")
        spread = float(np.std(np.concatenate(self.sigma)))
        if spread < MIN_SIGMA_SPREAD:
            raise IdentificationError(f"sigma hardly varies (std {spread:.3g} < {MIN_SIGMA_SPREAD}): the coolant's "
                                      f"effect cannot be identified; record a probe run (policy:=probe)")

    @property
    def nx(self) -> int:
        return int(self.u[0].shape[1])

    @property
    def transitions(self) -> int:
        return int(sum(len(sigma) for sigma in self.sigma))

    def pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(u, w, sigma, u_next, w_next) of every recorded step, stacked."""
        return (np.concatenate([u[:-1] for u in self.u]), np.concatenate([w[:-1] for w in self.w]),
                np.concatenate(self.sigma), np.concatenate([u[1:] for u in self.u]),
                np.concatenate([w[1:] for w in self.w]))


@dataclass
class Identification:
    """The fitted plant, each fitted parameter's standard error, and the model's prediction errors."""

    plant: PlantParameters
    standard_error: dict[str, float]
    one_step_rms: float          # RMS error of the predicted next (u, w) [temperature unit]
    one_step_relative: float     # ... over the RMS of the recorded one-step change of (u, w)
    open_loop_rms: float         # RMS error of u over whole episodes run open loop under the recorded sigma
    open_loop_relative: float    # ... over the RMS of the recorded u about its mean
    structures: dict[str, float]  # one-step RMS of each structure tried, "heat kind / inlet kind"
    predicted_u: list[np.ndarray]  # the open-loop prediction of u, one (T + 1, nx) array per episode

    def lines(self) -> list[str]:
        """The report: one line per parameter with its uncertainty, then the errors."""
        rows = [f"{name:18s} {getattr(self.plant, name):12.6g} +- {self.standard_error[name]:.2g}"
                for name in FITTED]
        return (rows + [f"{'heat_generation':18s} {self.plant.heat_generation:>12s}",
                        f"{'inlet':18s} {self.plant.inlet:>12s}",
                        "one-step RMS of each structure: " + ", ".join(f"{name} {rms:.3g}"
                                                                       for name, rms in self.structures.items()),
                        f"one-step prediction error: RMS {self.one_step_rms:.4g} ({100 * self.one_step_relative:.2f}% "
                        f"of the RMS one-step change)",
                        f"open-loop prediction error: RMS {self.open_loop_rms:.4g} ({100 * self.open_loop_relative:.2f}% "
                        f"of the RMS of u about its mean)"])


def _midpoints(recording: Recording) -> tuple[np.ndarray, ...]:
    u, w, sigma, u_next, w_next = recording.pairs()
    return (u + u_next) / 2.0, (w + w_next) / 2.0, sigma, (u_next - u) / recording.dt, (w_next - w) / recording.dt


def equation_error_start(recording: Recording, kind: str, base: PlantParameters) -> PlantParameters:
    """A first fit from the semi-discrete equations at the step midpoints (linear least squares, no guess)."""
    um, wm, sigma, du, dw = _midpoints(recording)
    dx = base.dx
    # coolant rows i >= 1 (node 0 is the inlet, Dirichlet in packcool's scheme): dw = -v s (w_i - w_{i-1})/dx + (u-w)/R
    slope = sigma[:, None] * (wm[:, 1:] - wm[:, :-1]) / dx
    design = np.stack([-slope.ravel(), (um[:, 1:] - wm[:, 1:]).ravel()], axis=1)
    (speed, conductance), *_ = np.linalg.lstsq(design, dw[:, 1:].ravel(), rcond=None)
    speed, resistance = max(float(speed), LOWER["coolant_speed"]), 1.0 / max(float(conductance), 1e-3)
    # node 0: dw_0 = -v s (w_0 - U)/dx + (u_0 - w_0)/R  ->  v s U / dx = dw_0 + v s w_0 / dx - (u_0 - w_0)/R
    moving = sigma > 0.05
    if np.any(moving):
        inlet = np.median((dw[moving, 0] + speed * sigma[moving] * wm[moving, 0] / dx
                           - (um[moving, 0] - wm[moving, 0]) / resistance) * dx / (speed * sigma[moving]))
    else:
        inlet = float(np.min(wm))
    curvature = laplacian(um, base)
    exchange = ((wm - um) / resistance).ravel()
    columns = [du.ravel(), -curvature.ravel(), -np.ones(um.size)]
    if kind == "linear":
        design = np.stack(columns + [-um.ravel()], axis=1)
        (capacity, diffusion, offset, rate), *_ = np.linalg.lstsq(design, exchange, rcond=None)
    else:
        design = np.stack(columns, axis=1)
        best = None
        for rate in EXP_RATES:
            target = exchange + np.exp(rate * um.ravel())
            solution = np.linalg.lstsq(design, target, rcond=None)[0]
            error = float(np.sum(np.square(design @ solution - target)))
            if best is None or error < best[0]:
                best = (error, rate, solution)
        _, rate, (capacity, diffusion, offset) = best
    values = {"diffusion": diffusion, "resistance": resistance, "inlet_temperature": inlet, "heat_rate": rate,
              "heat_offset": offset, "heat_capacity": capacity, "coolant_speed": speed}
    values = {name: float(np.clip(value, LOWER[name], 1e6)) for name, value in values.items()}
    return described(base, heat_generation=kind, **values)


def described(plant: PlantParameters, **changes: object) -> PlantParameters:
    """A copy with changes, as a description (a model of it may need sub-steps: not refused)."""
    return PlantParameters.from_dict(plant.to_dict() | changes, stepper_limit=False)


def _model(plant: PlantParameters, vector: np.ndarray) -> PlantParameters:
    return described(plant, **dict(zip(FITTED, map(float, vector))))


def _one_step_residuals(plant: PlantParameters, data: tuple[np.ndarray, ...]) -> np.ndarray:
    u, w, sigma, u_next, w_next = data
    result = Stepper(plant, substep=True).advance(u, w, sigma)
    return np.concatenate([(result.u - u_next).ravel(), (result.w - w_next).ravel()])


def open_loop(plant: PlantParameters, recording: Recording) -> list[np.ndarray]:
    """u of each episode run on the model from its first recorded state under its recorded sigma."""
    stepper, predicted = Stepper(plant, substep=True), []
    for u, w, sigma in zip(recording.u, recording.w, recording.sigma):
        path, state = [u[0]], (u[:1], w[:1])
        for value in sigma:
            result = stepper.advance(state[0], state[1], np.array([value]))
            state = (result.u, result.w)
            path.append(result.u[0])
        predicted.append(np.array(path))
    return predicted


def identify(recording: Recording, base: PlantParameters | None = None,
             kinds: tuple[str, ...] = HEAT_GENERATION_KINDS, inlets: tuple[str, ...] = INLETS) -> Identification:
    """Fit the family to ``recording`` for each heat-generation kind and inlet kind; the structure with the
    smallest one-step error wins.

    ``base`` supplies what is not fitted (IC settings, solver tolerances); nx, dt and the episode length are the
    recording's."""
    base = base or PlantParameters()
    base = described(base, nx=recording.nx, dt=recording.dt, fourier_modes=min(base.fourier_modes, recording.nx),
                     episode_steps=recording.episode_steps or max(len(sigma) for sigma in recording.sigma))
    data = recording.pairs()
    count = len(data[2])
    if count > MAX_FIT_TRANSITIONS:
        chosen = np.linspace(0, count - 1, MAX_FIT_TRANSITIONS).round().astype(int)
        data = tuple(array[chosen] for array in data)
    change = np.sqrt(np.mean(np.square(np.concatenate([(data[3] - data[0]).ravel(), (data[4] - data[1]).ravel()]))))
    lower = np.array([LOWER[name] for name in FITTED])
    fits = {}
    for kind in kinds:
        start = equation_error_start(recording, kind, base)
        for inlet in inlets:
            model = described(start, inlet=inlet)
            vector = np.maximum(np.array([getattr(model, name) for name in FITTED]), lower)
            fit = least_squares(lambda v, s=model: _one_step_residuals(_model(s, v), data), vector,
                                bounds=(lower, np.full(len(FITTED), 1e6)), x_scale=np.maximum(np.abs(vector), 1e-2),
                                method="trf", max_nfev=200)
            fits[f"{kind}/{inlet}"] = (float(np.sqrt(np.mean(np.square(fit.fun)))), _model(model, fit.x), fit)
    rms, plant, fit = min(fits.values(), key=lambda entry: entry[0])
    dof = max(1, fit.fun.size - len(FITTED))
    variance = float(np.sum(np.square(fit.fun))) / dof
    try:
        covariance = np.linalg.pinv(fit.jac.T @ fit.jac) * variance
        errors = np.sqrt(np.maximum(np.diag(covariance), 0.0))
    except np.linalg.LinAlgError:
        errors = np.full(len(FITTED), np.inf)
    predicted = open_loop(plant, recording)
    measured = np.concatenate(recording.u)
    open_rms = float(np.sqrt(np.mean(np.square(np.concatenate(predicted) - measured))))
    spread = float(np.sqrt(np.mean(np.square(measured - measured.mean()))))
    return Identification(plant=plant, standard_error=dict(zip(FITTED, map(float, errors))), one_step_rms=rms,
                          one_step_relative=rms / max(change, 1e-300), open_loop_rms=open_rms,
                          open_loop_relative=open_rms / max(spread, 1e-300),
                          structures={name: value[0] for name, value in fits.items()}, predicted_u=predicted)

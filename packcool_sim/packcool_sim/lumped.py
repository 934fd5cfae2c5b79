"""A second plant, independent of the PDE stepper: a lumped pack of N cells in a coolant loop.

Each cell i (centre x_i = (i + 1/2)/N) has one temperature u_i; the coolant has one temperature
w_i per cell and flows through the cells in series from the inlet (temperature U) with speed sigma:

    C du_i/dt = G (u_{i-1} - 2 u_i + u_{i+1}) + h(u_i) + (w_i - u_i)/R      (insulated ends)
    dw_i/dt = v sigma N (w_{i-1} - w_i) + (u_i - w_i)/R                     (w_{-1} = U)

with G the cell-to-cell conductance and C, h, v, R, U those of the PlantParameters it is given (the
one definition of the plant family; h is packcool_sim.plant.heat_generation). The ODEs are
integrated over each dt by scipy's solve_ivp (LSODA, rtol 1e-8) for all plants of a batch at once.
It offers the Stepper's ``advance``, so the sim node serves it unchanged, and publishes the cell
centres as its grid.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from packcool_sim.plant import PlantConfigError, PlantParameters, Transition, finish_transition, heat_generation


@dataclass(frozen=True)
class LumpedParameters:
    cells: int = 8
    conductance: float = 0.5       # G: cell-to-cell heat conductance [1/s]

    def validate(self) -> None:
        if not 2 <= self.cells <= 1000:
            raise PlantConfigError(f"lumped plant: cells must be in [2, 1000], got {self.cells}")
        if not (np.isfinite(self.conductance) and self.conductance >= 0):
            raise PlantConfigError(f"lumped plant: conductance must be >= 0, got {self.conductance}")


class LumpedPack:
    """Batched lumped plant; a ``Plant`` like the PDE Stepper (``advance``, ``initial_state``, grid)."""

    def __init__(self, plant: PlantParameters, lumped: LumpedParameters | None = None) -> None:
        self.lumped = lumped or LumpedParameters()
        self.lumped.validate()
        cells = self.lumped.cells
        # the grid this plant publishes: cell centres, spacing 1/N (reward -dx sum u^2 with dx = 1/N)
        self.plant = plant
        self.params = dataclasses.replace(plant, nx=cells, fourier_modes=min(plant.fourier_modes, cells))
        self.x = (np.arange(cells) + 0.5) / cells
        self.dx = 1.0 / cells

    def initial_state(self, coefficients: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """u at the cell centres from the Fourier coefficients; coolant at the inlet temperature."""
        coefficients = np.asarray(coefficients, dtype=np.float64)
        if coefficients.ndim == 0 or coefficients.shape[-1] > self.plant.fourier_modes or not np.all(np.isfinite(coefficients)):
            raise ValueError(f"coefficients must be finite with shape (..., <= {self.plant.fourier_modes})")
        basis = np.cos(np.pi * np.arange(coefficients.shape[-1])[:, None] * self.x[None, :])
        u = coefficients @ basis
        return u, np.full_like(u, self.params.inlet_temperature)

    def _rates(self, state: np.ndarray, sigma: np.ndarray, batch: int) -> np.ndarray:
        p, cells = self.params, self.lumped.cells
        u, w = state.reshape(batch, 2, cells)[:, 0], state.reshape(batch, 2, cells)[:, 1]
        padded = np.concatenate([u[:, :1], u, u[:, -1:]], axis=1)
        conduction = self.lumped.conductance * (padded[:, :-2] - 2.0 * u + padded[:, 2:])
        upstream = np.concatenate([np.full((batch, 1), p.inlet_temperature), w[:, :-1]], axis=1)
        u_dot = (conduction + heat_generation(u, p) + (w - u) / p.resistance) / p.heat_capacity
        w_dot = p.coolant_speed * sigma[:, None] * cells * (upstream - w) + (u - w) / p.resistance
        return np.stack([u_dot, w_dot], axis=1).reshape(-1)

    def advance(self, u: np.ndarray, w: np.ndarray, sigma: np.ndarray) -> Transition:
        u, w = np.atleast_2d(np.asarray(u, dtype=np.float64)), np.atleast_2d(np.asarray(w, dtype=np.float64))
        batch = u.shape[0]
        sigma = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (batch,)).copy()
        if not np.all((sigma >= 0.0) & (sigma <= 1.0)):
            raise ValueError(f"sigma must lie in [0, 1], got {sigma}")
        state = np.stack([u, w], axis=1).reshape(-1)
        with np.errstate(over="ignore", invalid="ignore"):
            solution = solve_ivp(lambda _, y: self._rates(y, sigma, batch), (0.0, self.params.dt), state,
                                 method="LSODA", rtol=1e-8, atol=1e-10)
        end = solution.y[:, -1].reshape(batch, 2, self.lumped.cells)
        return finish_transition(end[:, 0], end[:, 1], np.full(batch, bool(solution.success)), self.dx,
                                 self.params.blowup_limit)

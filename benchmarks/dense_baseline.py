"""The paper's method of solution, for comparison only: dense (2 nx)^2 Newton solves, 10 fixed iterations.

Same Crank-Nicolson + characteristics scheme as packcool_sim.plant with the authors' inlet row, on the
same parameter record (C, a, v included), assembled as full matrices A+ and A and solved with numpy's
dense LU (np.linalg.solve; the authors use np.linalg.lstsq, which is slower still) with the exponential
heat generation. Not used by packcool itself.
"""

from __future__ import annotations

import numpy as np

from packcool_sim.plant import PlantParameters, heat_generation


class DenseStepper:
    """One plant, dense matrices, fixed Newton iterations."""

    def __init__(self, params: PlantParameters, newton_iterations: int = 10) -> None:
        if params.heat_generation != "exp":
            raise ValueError("the dense baseline models h(u) = a + exp(k u) only")
        self.params, self.newton_iterations = params, newton_iterations
        n, dt, dx, D, R = params.nx, params.dt, params.dx, params.diffusion, params.resistance
        capacity = params.heat_capacity
        laplace = np.diag(np.full(n, -2.0)) + np.diag(np.ones(n - 1), 1) + np.diag(np.ones(n - 1), -1)
        laplace[0, 1] = laplace[-1, -2] = 2.0
        c = D / (2 * dx * dx)
        eye = np.eye(n)
        self.lhs = np.zeros((2 * n, 2 * n))
        self.lhs[:n, :n] = capacity * eye / dt - c * laplace + eye / (2 * R)
        self.lhs[:n, n:] = -eye / (2 * R)
        self.lhs[n:, n:] = eye / dt + eye / (2 * R)
        self.lhs[n:, :n] = -eye / (2 * R)
        self.rhs_u = np.zeros((n, 2 * n))
        self.rhs_u[:, :n] = capacity * eye / dt + c * laplace - eye / (2 * R)
        self.rhs_u[:, n:] = eye / (2 * R)

    def _rhs_w(self, sigma: float) -> tuple[np.ndarray, np.ndarray]:
        n, dt, dx, R, U = self.params.nx, self.params.dt, self.params.dx, self.params.resistance, self.params.inlet_temperature
        l = self.params.coolant_speed * sigma * dt / dx
        shift = np.diag(np.full(n, 1 - l)) + np.diag(np.full(n - 1, l), -1)   # foot interpolation
        u_shift = shift.copy()
        u_shift[0, 1] += l                                                   # reflected foot of u at x = 0
        matrix = np.zeros((n, 2 * n))
        matrix[:, n:] = shift / dt - shift / (2 * R)
        matrix[:, :n] = u_shift / (2 * R)
        constant = np.zeros(n)
        constant[0] = l * U / dt + l * U / (2 * R)                           # the authors' inlet row
        return matrix, constant

    def step(self, u: np.ndarray, w: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
        n, k = self.params.nx, self.params.heat_rate
        z = np.concatenate([u, w])
        matrix, constant = self._rhs_w(sigma)
        rhs = np.concatenate([self.rhs_u @ z + 0.5 * heat_generation(u, self.params), matrix @ z + constant])
        for _ in range(self.newton_iterations):
            h = np.zeros(2 * n)
            h[:n] = heat_generation(z[:n], self.params)
            jacobian = self.lhs.copy()
            jacobian[np.arange(n), np.arange(n)] -= 0.5 * k * np.exp(k * z[:n])
            z = z - np.linalg.solve(jacobian, self.lhs @ z - 0.5 * h - rhs)
        return z[:n], z[n:]

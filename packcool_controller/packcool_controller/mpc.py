"""Receding-horizon model-predictive control with the optimiser of packcool_controller.optimal.

Every ``replan_interval`` steps each plant's schedule over the next ``horizon`` steps is re-optimised
from the measured state (L-BFGS-B over piecewise-constant segments, exact adjoint gradient of the
plant's own stepper), started from the better (on the model) of two schedules: the previous plan
shifted by the steps already applied, and the PI controller's response over the horizon (the
model rolled forward under PI from the measured state and PI's running integral). The problem is
non-convex (a flush of the pipe is a basin of its own); the feedback start keeps every plan at least
as good as PI over the horizon, the warm start keeps consecutive plans consistent. In between
re-plans the plan is played open loop. The model is the plant the policy is built for, so on
another plant (robustness runs, the controller node's plant.* parameters) it plans with that one.
"""

from __future__ import annotations

import time

import numpy as np

from packcool_controller.classical import PIPolicy, closed_loop
from packcool_controller.optimal import optimise_schedule
from packcool_controller.options import DEFAULT_OPTIONS
from packcool_sim.plant import PlantParameters, Stepper, initial_state, rollout


class MPCPolicy:
    """Batched receding-horizon controller: reset(batch_size), then __call__(u, w) -> sigma once per step."""

    name = "mpc"

    def __init__(self, params: PlantParameters, horizon: int = DEFAULT_OPTIONS.mpc_horizon,
                 replan_interval: int = DEFAULT_OPTIONS.mpc_replan_interval,
                 segment_steps: int = DEFAULT_OPTIONS.mpc_segment_steps, iterations: int = DEFAULT_OPTIONS.mpc_iterations,
                 initial_sigma: float = DEFAULT_OPTIONS.constant_sigma, kp: float = DEFAULT_OPTIONS.kp,
                 ki: float = DEFAULT_OPTIONS.ki) -> None:
        for label, value in (("horizon", horizon), ("replan_interval", replan_interval),
                             ("segment_steps", segment_steps), ("iterations", iterations)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"MPC {label} must be an integer >= 1, got {value!r}")
        if replan_interval > horizon:
            raise ValueError(f"MPC replan_interval ({replan_interval}) must not exceed the horizon ({horizon})")
        if not 0.0 <= initial_sigma <= 1.0:
            raise ValueError(f"MPC initial_sigma must lie in [0, 1], got {initial_sigma}")
        # the model: the characteristic stepper, sub-stepped where the plant's v sigma dt / dx > 1 at sigma = 1
        self.substeps = params.substeps
        self.params = params.replace(dt=params.dt / self.substeps) if self.substeps > 1 else params
        self.stepper = Stepper(self.params)
        self.feedback = PIPolicy(params.dt, kp, ki)
        self.horizon, self.replan_interval = int(horizon) * self.substeps, int(replan_interval) * self.substeps
        self.segment_steps = int(segment_steps) * self.substeps
        self.iterations, self.initial_sigma = int(iterations), float(initial_sigma)
        self.plans = np.zeros((0, self.horizon))
        self.since_plan, self.first_plan = 0, True
        self.planning_seconds: list[float] = []
        self._warm_up()

    def _warm_up(self) -> None:
        """Plan once from a flat state, so that the compiled kernels are ready before the first real state
        (a controller node must answer its first state within the plant's watchdog too)."""
        u, w = initial_state(np.zeros(1), self.params)
        self.reset(1)
        self._replan(u[None], w[None], np.zeros(1))
        self.planning_seconds.clear()

    def reset(self, batch_size: int) -> None:
        self.plans = np.full((batch_size, self.horizon), self.initial_sigma)
        self.since_plan = self.replan_interval
        self.first_plan = True
        self.feedback.reset(batch_size)

    def _feedback_plan(self, u: np.ndarray, w: np.ndarray, integral: np.ndarray) -> np.ndarray:
        """sigma(t) of PI over the horizon on the model, from (u, w) and PI's current integral."""
        controller = PIPolicy(self.params.dt, self.feedback.kp, self.feedback.ki)
        controller.integral = integral.copy()
        return closed_loop(controller, self.stepper, u, w, self.horizon)[0]

    def _replan(self, u: np.ndarray, w: np.ndarray, integral: np.ndarray) -> None:
        """Re-optimise each plan from (u, w), started from the better of the shifted plan and PI's response."""
        start = time.perf_counter()
        shift = 0 if self.first_plan else self.since_plan
        shifted = np.concatenate([self.plans[:, shift:], np.repeat(self.plans[:, -1:], shift, axis=1)], axis=1)
        feedback = self._feedback_plan(u, w, integral)
        for index in range(len(u)):
            starts = np.stack([shifted[index], feedback[index]])
            costs = rollout(np.repeat(u[index][None], 2, axis=0), np.repeat(w[index][None], 2, axis=0), starts,
                            self.params, gradient=False).cost
            self.plans[index], _ = optimise_schedule(u[index], w[index], starts[int(np.argmin(costs))], self.params,
                                                     self.segment_steps, self.iterations)
        self.since_plan, self.first_plan = 0, False
        self.planning_seconds.append(time.perf_counter() - start)

    def __call__(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        u, w = np.atleast_2d(np.asarray(u, dtype=np.float64)), np.atleast_2d(np.asarray(w, dtype=np.float64))
        if self.plans.shape[0] != u.shape[0]:
            self.reset(u.shape[0])
        integral = self.feedback.integral.copy()
        self.feedback(u, w)                      # PI's integral follows the plant, for the feedback start
        if self.since_plan >= self.replan_interval:
            self._replan(u, w, integral)
        sigma = self.plans[:, self.since_plan].copy()
        self.since_plan += self.substeps
        return sigma


class LookaheadPolicy:
    """The cheapest model-predictive law: each step, hold sigma = 0 and sigma = 1 for ``hold`` steps on the
    model and apply the one with the better discounted return (plus gamma^hold V at the end, V a critic).

    No optimiser and no plan; what it costs is 2 x hold model steps per plant and control step.
    """

    name = "lookahead"

    def __init__(self, params: PlantParameters, hold: int = 30, gamma: float = 0.99, critic=None,
                 reward_scale: float = 0.01) -> None:
        """gamma and reward_scale: the discount per step and the critic's units of the trainer that made ``critic``."""
        if isinstance(hold, bool) or not isinstance(hold, (int, np.integer)) or hold < 1:
            raise ValueError(f"lookahead hold must be an integer >= 1, got {hold!r}")
        self.params, self.hold, self.gamma = params, int(hold), float(gamma)
        self.critic, self.reward_scale = critic, float(reward_scale)

    def reset(self, batch_size: int) -> None:
        pass

    def __call__(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        u, w = np.atleast_2d(np.asarray(u, dtype=np.float64)), np.atleast_2d(np.asarray(w, dtype=np.float64))
        batch = len(u)
        sigma = np.repeat(np.array([0.0, 1.0]), batch)[:, None] * np.ones((1, self.hold))
        branch = rollout(np.tile(u, (2, 1)), np.tile(w, (2, 1)), sigma, self.params, self.gamma, gradient=False)
        value = -branch.cost
        if self.critic is not None:
            import torch

            with torch.no_grad():
                end = torch.from_numpy(np.concatenate([branch.u[:, -1], branch.w[:, -1]], axis=1))
                value = value + self.gamma ** self.hold * self.critic(end).numpy() / self.reward_scale
        return (value[batch:] > value[:batch]).astype(np.float64)

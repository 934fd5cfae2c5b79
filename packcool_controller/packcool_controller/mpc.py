"""Receding-horizon model-predictive control with the optimiser of packcool_controller.optimal.

Every ``replan_interval`` seconds of plant time each plant's schedule over the next ``horizon``
seconds is re-optimised from the measured state (L-BFGS-B over piecewise-constant segments of
``segment`` seconds, exact adjoint gradient of the plant's own stepper), started from the better (on
the model) of two schedules: the previous plan shifted by the steps already applied, and the PI
controller's response over the horizon (the model rolled forward under PI from the measured state
and PI's running integral). The problem is non-convex (a flush of the pipe is a basin of its own);
the feedback start keeps every plan at least as good as PI over the horizon, the warm start keeps
consecutive plans consistent. In between re-plans the plan is played open loop. The durations are
seconds, converted with the plant's dt (``steps_of``), so that a plant with another control period
plans as far ahead. The model is the plant the policy is built for, so on another plant (robustness
runs, the controller node's plant.* parameters) it plans with that one.

Two ways to plan. Synchronous (the default: evaluate, tests, the controller node in lockstep): the
call that falls due re-plans before it answers, so a run is deterministic. Asynchronous (the
controller node on a realtime plant): re-plans run in one background thread and every call
answers at once from the current plan, at the state's step relative to the step the plan was made
from; a finished plan is swapped in at the next call. PI answers before an episode's first plan is
ready and past a plan's end. The stepper's numba kernels release the GIL (``nogil=True``); the
Python in between (PI's roll-out over the horizon, L-BFGS-B's own steps: about half a re-plan)
yields it to the control path within the interpreter's switch interval.
"""

from __future__ import annotations

import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from packcool_controller.classical import PIPolicy, closed_loop
from packcool_controller.optimal import optimise_schedule
from packcool_controller.options import DEFAULT_OPTIONS
from packcool_sim.plant import PlantParameters, Stepper, initial_state, rollout

TIMING_WINDOW = 1000       # re-plan durations kept for statistics() (a node runs for hours)


def steps_of(seconds: float, dt: float, option: str) -> int:
    """``seconds`` of plant time as a whole number of control steps of ``dt`` (the nearest); a duration
    shorter than one step is a ValueError naming ``option``: no plan can be shorter than one step."""
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float, np.integer, np.floating)) \
            or not np.isfinite(seconds):
        raise ValueError(f"MPC {option} must be a finite number of seconds, got {seconds!r}")
    if seconds < dt * (1.0 - 1e-9):
        raise ValueError(f"MPC {option} = {seconds:g} s is shorter than the plant's control period dt = {dt:g} s")
    return max(1, round(seconds / dt))


def shifted_plan(plans: np.ndarray, shift: int) -> np.ndarray:
    """(B, H) plans advanced by ``shift`` steps, the last value held at the end (the warm start of a re-plan)."""
    shift = min(shift, plans.shape[1])
    return np.concatenate([plans[:, shift:], np.repeat(plans[:, -1:], shift, axis=1)], axis=1)


@dataclass(frozen=True)
class PendingPlan:
    """A re-plan running in the background, from the state of control step ``step``, started after the policy's
    ``resets``-th reset (a plan for an earlier episode is dropped)."""

    resets: int
    step: int
    result: Future


class MPCPolicy:
    """Batched receding-horizon controller: reset(batch_size), then __call__(u, w[, step]) -> sigma once per step.

    ``horizon``, ``replan_interval`` and ``segment`` are seconds of plant time. ``step`` is the control
    step of the state within its episode (the controller node passes the state's); without it the calls
    since reset are counted. ``asynchronous``: re-plan in a background thread (see the module); call
    close() to stop it.
    """

    name = "mpc"
    takes_step = True       # the controller node passes each state's step

    def __init__(self, params: PlantParameters, horizon: float = DEFAULT_OPTIONS.mpc_horizon,
                 replan_interval: float = DEFAULT_OPTIONS.mpc_replan_interval,
                 segment: float = DEFAULT_OPTIONS.mpc_segment, iterations: int = DEFAULT_OPTIONS.mpc_iterations,
                 initial_sigma: float = DEFAULT_OPTIONS.constant_sigma, kp: float = DEFAULT_OPTIONS.kp,
                 ki: float = DEFAULT_OPTIONS.ki, asynchronous: bool = False) -> None:
        self.horizon_steps = steps_of(horizon, params.dt, "mpc_horizon")
        self.replan_steps = steps_of(replan_interval, params.dt, "mpc_replan_interval")
        self.segment_steps = steps_of(segment, params.dt, "mpc_segment")
        if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 1:
            raise ValueError(f"MPC mpc_iterations must be an integer >= 1, got {iterations!r}")
        if self.replan_steps > self.horizon_steps:
            raise ValueError(f"MPC mpc_replan_interval ({replan_interval:g} s, {self.replan_steps} steps) must not "
                             f"exceed mpc_horizon ({horizon:g} s, {self.horizon_steps} steps of dt {params.dt:g} s)")
        if not 0.0 <= initial_sigma <= 1.0:
            raise ValueError(f"MPC initial_sigma must lie in [0, 1], got {initial_sigma}")
        # the model: the characteristic stepper, sub-stepped where the plant's v sigma dt / dx > 1 at sigma = 1
        self.substeps = params.substeps
        self.params = params.replace(dt=params.dt / self.substeps) if self.substeps > 1 else params
        self.stepper = Stepper(self.params)
        self.feedback = PIPolicy(params.dt, kp, ki)
        # plans and their indices count model steps: substeps per control step
        self.model_horizon = self.horizon_steps * self.substeps
        self.model_replan = self.replan_steps * self.substeps
        self.model_segment = self.segment_steps * self.substeps
        self.iterations, self.initial_sigma = int(iterations), float(initial_sigma)
        self.asynchronous = bool(asynchronous)
        self.plans = np.zeros((0, self.model_horizon))
        self.plan_step: int | None = None       # the control step the current plan starts at; None: none yet
        self.next_step = 0                      # the step of a call that gives none
        self.resets = 0                         # a plan in flight from before the latest reset is dropped
        self.pending: PendingPlan | None = None
        self.planner: ThreadPoolExecutor | None = None
        self.planning_seconds: deque[float] = deque(maxlen=TIMING_WINDOW)
        self.plan_delays: deque[int] = deque(maxlen=TIMING_WINDOW)   # steps between a plan's state and its use
        self.replans = 0
        self.feedback_answers = 0               # asynchronous: steps answered by PI (no plan covered them)
        self._warm_up()

    def _warm_up(self) -> None:
        """Plan once from a flat state, so that the compiled kernels are ready before the first real state
        (a controller node must answer its first state within the plant's watchdog too)."""
        u, w = initial_state(np.zeros(1), self.params)
        self.reset(1)
        self._optimised_plans(u[None], w[None], np.zeros(1), self.plans)
        self.planning_seconds.clear()
        self.replans = 0

    def reset(self, batch_size: int) -> None:
        self.plans = np.full((batch_size, self.model_horizon), self.initial_sigma)
        self.plan_step, self.next_step = None, 0
        self.resets += 1
        self.feedback.reset(batch_size)

    def close(self) -> None:
        """Stop the background planner: waits for a re-plan in flight (one re-plan's time at most), drops it."""
        if self.planner is not None:
            self.planner.shutdown(wait=True, cancel_futures=True)
            self.planner = None
        self.pending = None

    def statistics(self) -> dict[str, object]:
        """Re-plans so far, their duration (median and maximum, ms) and, asynchronously, how old a plan's state was
        when it was swapped in (median and maximum, steps) and the steps PI answered: for /diagnostics."""
        seconds = np.asarray(self.planning_seconds) * 1e3
        delays = np.asarray(self.plan_delays)
        result: dict[str, object] = {
            "replans": self.replans,
            "replan_p50_ms": f"{np.percentile(seconds, 50):.1f}" if seconds.size else "nan",
            "replan_max_ms": f"{seconds.max():.1f}" if seconds.size else "nan"}
        if self.asynchronous:
            result |= {"plan_delay_p50_steps": f"{np.percentile(delays, 50):.0f}" if delays.size else "nan",
                       "plan_delay_max_steps": int(delays.max()) if delays.size else "nan",
                       "feedback_answers": self.feedback_answers}
        return result

    def _feedback_plan(self, u: np.ndarray, w: np.ndarray, integral: np.ndarray) -> np.ndarray:
        """sigma(t) of PI over the horizon on the model, from (u, w) and PI's current integral."""
        controller = PIPolicy(self.params.dt, self.feedback.kp, self.feedback.ki)
        controller.integral = integral.copy()
        return closed_loop(controller, self.stepper, u, w, self.model_horizon)[0]

    def _optimised_plans(self, u: np.ndarray, w: np.ndarray, integral: np.ndarray, shifted: np.ndarray) -> np.ndarray:
        """Each plant's plan re-optimised from (u, w), started from the better of ``shifted`` (the previous plan
        advanced to now) and PI's response. Reads only the policy's fixed settings: safe in the planner thread."""
        start = time.perf_counter()
        plans = np.empty_like(shifted)
        feedback = self._feedback_plan(u, w, integral)
        for index in range(len(u)):
            starts = np.stack([shifted[index], feedback[index]])
            costs = rollout(np.repeat(u[index][None], 2, axis=0), np.repeat(w[index][None], 2, axis=0), starts,
                            self.params, gradient=False).cost
            plans[index], _ = optimise_schedule(u[index], w[index], starts[int(np.argmin(costs))], self.params,
                                                self.model_segment, self.iterations)
        self.planning_seconds.append(time.perf_counter() - start)
        self.replans += 1
        return plans

    def _warm_start(self, step: int) -> np.ndarray:
        """The current plan advanced to ``step`` (the initial schedule before the episode's first plan)."""
        return self.plans if self.plan_step is None else shifted_plan(self.plans, (step - self.plan_step) * self.substeps)

    def _replan_due(self, step: int) -> bool:
        return self.plan_step is None or (step - self.plan_step) * self.substeps >= self.model_replan

    def __call__(self, u: np.ndarray, w: np.ndarray, step: int | None = None) -> np.ndarray:
        u, w = np.atleast_2d(np.asarray(u, dtype=np.float64)), np.atleast_2d(np.asarray(w, dtype=np.float64))
        if self.plans.shape[0] != u.shape[0]:
            self.reset(u.shape[0])
        step = self.next_step if step is None else int(step)
        self.next_step = step + 1
        integral = self.feedback.integral.copy()
        feedback_sigma = self.feedback(u, w)     # PI's integral follows the plant, for the feedback start
        if self.asynchronous:
            return self._answer_from_plan(u, w, integral, step, feedback_sigma)
        if self._replan_due(step):
            self.plans = self._optimised_plans(u, w, integral, self._warm_start(step))
            self.plan_step = step
        return self.plans[:, (step - self.plan_step) * self.substeps].copy()

    def _answer_from_plan(self, u: np.ndarray, w: np.ndarray, integral: np.ndarray, step: int,
                          feedback_sigma: np.ndarray) -> np.ndarray:
        """Asynchronous: swap in a finished plan, start the next re-plan when one is due and the planner is free,
        and answer at once from the current plan (PI where no plan covers ``step``)."""
        self._take_finished_plan(step)
        if self.pending is None and self._replan_due(step):
            if self.planner is None:
                self.planner = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mpc-planner")
            result = self.planner.submit(self._optimised_plans, u.copy(), w.copy(), integral,
                                         self._warm_start(step).copy())
            self.pending = PendingPlan(self.resets, step, result)
        offset = None if self.plan_step is None else (step - self.plan_step) * self.substeps
        if offset is None or not 0 <= offset < self.model_horizon:
            self.feedback_answers += 1
            return feedback_sigma
        return self.plans[:, offset].copy()

    def _take_finished_plan(self, step: int) -> None:
        """The background re-plan, once finished: the current plan from now on, unless it was made for an earlier
        episode (or batch). A failed re-plan raises here, on the control path, as a synchronous one would."""
        if self.pending is None or not self.pending.result.done():
            return
        pending, self.pending = self.pending, None
        plans = pending.result.result()
        if pending.resets == self.resets and plans.shape == self.plans.shape:
            self.plans, self.plan_step = plans, pending.step
            self.plan_delays.append(step - pending.step)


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

"""The classical controllers (constant, bang-bang, PI, the PI probe) and the closed loop of any controller on a model.

No torch import: the optimiser, MPC and the launcher use these without the learned policies.
"""

from __future__ import annotations

import itertools
from typing import Callable, Protocol

import numba
import numpy as np

from packcool_controller.initial_conditions import THERMOSTAT_TUNING_ICS, tuning_coefficients
from packcool_controller.options import DEFAULT_OPTIONS
from packcool_sim.plant import Plant


class Policy(Protocol):
    """A controller: ``reset(batch_size)`` at the start of episodes, then ``policy(u, w) -> sigma`` per step.

    It may carry ``adaptation``, one line on how it handles a plant other than its checkpoint's (the
    controller node's mismatch warning quotes it)."""

    name: str

    def reset(self, batch_size: int) -> None: ...

    def __call__(self, u: np.ndarray, w: np.ndarray) -> np.ndarray: ...


class ConstantPolicy:
    """sigma = constant."""

    def __init__(self, sigma: float = DEFAULT_OPTIONS.constant_sigma) -> None:
        if not (0.0 <= sigma <= 1.0):
            raise ValueError(f"constant sigma must lie in [0, 1], got {sigma}")
        self.name, self.sigma = "constant", float(sigma)
        self.adaptation = "needs nothing of the plant"

    def reset(self, batch_size: int) -> None:
        pass

    def __call__(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        return np.full(np.shape(u)[0], self.sigma)


def hysteresis(value: np.ndarray, on: float | np.ndarray, off: float | np.ndarray, state: np.ndarray) -> np.ndarray:
    """A Schmitt trigger per row: True where ``value`` is above ``on``, False below ``off``, ``state`` in between
    (the thermostat's band and the learned actor's trigger, policies.ActorPolicy)."""
    return np.where(value > on, True, np.where(value < off, False, state))


class BangBangPolicy:
    """A thermostat on the mean pack temperature m: sigma = 1 above set_point + band, 0 below set_point - band,
    the previous sigma in between (band 0, the default: 1 when m > set_point, else 0). Set point and band may
    be arrays of one per row (a batch of thermostats, as design's tuner scores them)."""

    name = "bang-bang"
    adaptation = "needs nothing of the plant"

    def __init__(self, set_point: float | np.ndarray = DEFAULT_OPTIONS.bang_bang_set_point,
                 band: float | np.ndarray = DEFAULT_OPTIONS.bang_bang_band) -> None:
        if not np.all(np.asarray(band) >= 0.0):
            raise ValueError(f"bang-bang band must be >= 0, got {band}")
        if np.ndim(set_point) > 1 or np.ndim(band) > 1:
            raise ValueError(f"bang-bang set point and band must be numbers or one per row, got shapes "
                             f"{np.shape(set_point)} and {np.shape(band)}")
        self.set_point = float(set_point) if np.ndim(set_point) == 0 else np.asarray(set_point, dtype=float)
        self.band = float(band) if np.ndim(band) == 0 else np.asarray(band, dtype=float)
        self.rows = max(np.size(set_point), np.size(band))
        self.cooling = np.zeros(1, dtype=bool)

    def reset(self, batch_size: int) -> None:
        self.cooling = np.zeros(batch_size, dtype=bool)

    def __call__(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        m = np.mean(u, axis=-1)
        if self.rows > 1 and m.shape != (self.rows,):
            raise ValueError(f"a batch of {self.rows} thermostats got states of shape {np.shape(u)}")
        if self.cooling.shape != m.shape:
            self.reset(m.shape[0])
        self.cooling = hysteresis(m, self.set_point + self.band, self.set_point - self.band, self.cooling)
        self.cooling = np.where(self.band == 0.0, m > self.set_point, self.cooling)
        return self.cooling.astype(np.float64)


class PIPolicy:
    """sigma = clip(0.5 + kp m + ki I, 0, 1), m = mean(u), I = integral of m dt.

    Anti-windup by conditional integration: each step tentatively adds m dt to I and keeps the
    addition only if the unclipped output is not saturated in the direction of m.
    """

    name = "pi"

    def __init__(self, dt: float, kp: float = DEFAULT_OPTIONS.kp, ki: float = DEFAULT_OPTIONS.ki) -> None:
        self.dt, self.kp, self.ki = float(dt), float(kp), float(ki)
        self.integral = np.zeros(1)
        self.adaptation = f"integrates with the plant's dt = {self.dt:g} s"
        # the compiled step loaded here, not at a node's first state (about 1 s the first time in a process)
        _pi_step(np.zeros(1), np.zeros(1), self.dt, self.kp, self.ki, np.empty(1))

    def reset(self, batch_size: int) -> None:
        self.integral = np.zeros(batch_size)

    def __call__(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        if np.ndim(u) != 2:
            raise ValueError(f"PI takes u of shape (batch, nodes), got {np.shape(u)}")
        m = np.asarray(u.sum(axis=-1) / u.shape[-1], dtype=np.float64)   # np.mean's arithmetic, without its overhead
        if self.integral.shape != m.shape:
            self.reset(m.shape[0])
        sigma = np.empty_like(m)
        _pi_step(m, self.integral, self.dt, self.kp, self.ki, sigma)
        return sigma


@numba.njit(cache=True, nogil=True)
def _pi_step(m: np.ndarray, integral: np.ndarray, dt: float, kp: float, ki: float, sigma: np.ndarray) -> None:
    """PIPolicy's step per row, ``integral`` updated in place: the numpy expressions' arithmetic, element by
    element (the same numbers in float64; a float32 u's mean is taken to float64 first, where the array form
    multiplied in float32; a ROS controller's batch of one took ~20 us in a dozen array operations)."""
    for b in range(m.shape[0]):
        tentative = integral[b] + m[b] * dt
        raw = 0.5 + kp * m[b] + ki * tentative
        if not ((raw > 1.0 and m[b] > 0.0) or (raw < 0.0 and m[b] < 0.0)):
            integral[b] = tentative
        value = 0.5 + kp * m[b] + ki * integral[b]
        sigma[b] = value if value != value else min(max(value, 0.0), 1.0)      # NaN stays NaN, as np.minimum's


class ProbePolicy:
    """PI plus a pseudo-random binary excitation, for identification (packcool-identify): sigma =
    clip(PI, A, 1 - A) + A s with s = +-1 drawn anew every ``hold`` seconds (kept or flipped with equal odds,
    so holds of 1, 2, 3, ... ticks: a broad band of frequencies); the clip keeps the full +-A when PI
    saturates. While |mean u| > ``limit`` the excitation pauses and PI alone acts, which keeps the pack's
    temperature bounded."""

    name = "probe"

    def __init__(self, dt: float, amplitude: float = DEFAULT_OPTIONS.probe_amplitude,
                 hold: float = DEFAULT_OPTIONS.probe_hold, limit: float = DEFAULT_OPTIONS.probe_limit,
                 seed: int = DEFAULT_OPTIONS.probe_seed, kp: float = DEFAULT_OPTIONS.kp,
                 ki: float = DEFAULT_OPTIONS.ki) -> None:
        self.pi = PIPolicy(dt, kp=kp, ki=ki)
        self.amplitude, self.limit = float(amplitude), float(limit)
        self.tick_steps = max(1, int(round(hold / dt)))
        self.rng = np.random.default_rng(seed)
        self.sign, self.steps = np.ones(1), 0
        self.adaptation = f"PI with the plant's dt = {dt:g} s, a PRBS clock of {self.tick_steps} steps"

    def reset(self, batch_size: int) -> None:
        self.pi.reset(batch_size)
        self.sign, self.steps = self.rng.choice([-1.0, 1.0], size=batch_size), 0

    def __call__(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        if self.sign.shape != (np.shape(u)[0],):
            self.reset(np.shape(u)[0])
        if self.steps and self.steps % self.tick_steps == 0:
            self.sign = np.where(self.rng.random(self.sign.shape) < 0.5, -self.sign, self.sign)
        self.steps += 1
        feedback = self.pi(u, w)
        centre = np.clip(feedback, self.amplitude, 1.0 - self.amplitude) if self.amplitude <= 0.5 else 0.5
        excited = np.clip(centre + self.amplitude * self.sign, 0.0, 1.0)
        return np.where(np.abs(np.mean(u, axis=-1)) <= self.limit, excited, feedback)


THERMOSTAT_GRID = (np.linspace(-1.0, 1.0, 9), np.array([0.0, 0.1, 0.25, 0.5, 0.75]))   # set point, band


def tune_thermostat(plant: Plant, coefficients: np.ndarray, steps: int) -> tuple[float, float]:
    """(set point, band) of the best thermostat over ``steps`` steps of ``plant`` from the tuning ICs: of the
    default and THERMOSTAT_GRID's points, all run as one batch (a row per point and IC), the one under which the
    fewest ICs blew up, then the one of most mean reward counted as evaluate_policy counts it (nothing after a
    blow-up); the first of equal ones (packcool-design's tuner)."""
    if len(coefficients) == 0 or steps < 1:
        raise ValueError(f"tune_thermostat needs one IC or more and steps >= 1, got {len(coefficients)} and {steps}")
    points = np.array([(DEFAULT_OPTIONS.bang_bang_set_point, DEFAULT_OPTIONS.bang_bang_band),
                       *itertools.product(*THERMOSTAT_GRID)])
    rows = np.repeat(points, len(coefficients), axis=0)
    policy = BangBangPolicy(rows[:, 0], rows[:, 1])
    policy.reset(len(rows))
    u, w = plant.initial_state(np.tile(coefficients, (len(points), 1)))
    reward, blown = np.zeros(len(rows)), np.zeros(len(rows), dtype=bool)
    for _ in range(steps):
        result = plant.advance(u, w, policy(u, w))
        u, w = result.u, result.w
        reward += np.where(blown, 0.0, result.reward)
        blown |= result.terminated
    mean = reward.reshape(len(points), -1).mean(axis=1)
    blow_ups = blown.reshape(len(points), -1).sum(axis=1)
    best = points[int(np.lexsort((-mean, blow_ups))[0])]
    return float(best[0]), float(best[1])


def tuned_thermostat(plant: Plant) -> BangBangPolicy:
    """The thermostat tuned for ``plant`` over one episode of its THERMOSTAT_TUNING_ICS tuning ICs (what the
    robustness table scores and distill's rollout teacher runs; never the ICs a table scores)."""
    tuning = tuning_coefficients(plant.params, THERMOSTAT_TUNING_ICS)
    return BangBangPolicy(*tune_thermostat(plant, tuning, plant.params.episode_steps))


def closed_loop(policy: Callable[[np.ndarray, np.ndarray], np.ndarray], plant: Plant, u: np.ndarray, w: np.ndarray,
                steps: int, discount: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Run ``policy`` (already reset) for ``steps`` steps of ``plant`` from (B, nx) states.

    Returns (sigma (B, steps), the final u, the final w, the discounted cost sum_t discount^t dx |u(t+1)|^2)."""
    sigma = np.empty((len(u), steps))
    cost, weight = np.zeros(len(u)), 1.0
    for step in range(steps):
        sigma[:, step] = np.clip(policy(u, w), 0.0, 1.0)
        result = plant.advance(u, w, sigma[:, step])
        u, w = result.u, result.w
        cost -= weight * result.reward
        weight *= discount
    return sigma, u, w, cost

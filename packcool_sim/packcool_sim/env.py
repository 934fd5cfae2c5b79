"""Gymnasium environment ``PackCooling-v0``: one plant, exact gymnasium API.

observation = concat(u, w) (float64, shape (2 nx,)); action a in [-1, 1] (float32, shape (1,)),
sigma = (a + 1)/2 clipped to [0, 1]; reward r_t = -dx sum_i u_i(t + dt)^2; truncated after
episode_steps; terminated on blow-up (the state is then clipped, so nothing returned is NaN).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from packcool_sim.plant import PlantParameters, Stepper, initial_state, sample_coefficients

ENV_ID = "PackCooling-v0"


def action_to_sigma(action: Any) -> np.ndarray:
    """sigma = (a + 1)/2 clipped to [0, 1]; a non-finite action is an error, not a silent zero."""
    action = np.asarray(action, dtype=np.float64)
    if not np.all(np.isfinite(action)):
        raise ValueError(f"action must be finite, got {action}")
    return np.clip((action + 1.0) / 2.0, 0.0, 1.0)


def sigma_to_action(sigma: Any) -> np.ndarray:
    """Inverse of action_to_sigma on [0, 1]."""
    return 2.0 * np.asarray(sigma, dtype=np.float64) - 1.0


class PackCoolingEnv(gym.Env):
    """The fluid-cooled battery pack as a gymnasium environment."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, params: PlantParameters | None = None, render_mode: str | None = None,
                 **overrides: Any) -> None:
        base = params or PlantParameters()
        self.params = base.replace(**overrides) if overrides else base
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.render_mode = render_mode
        self.stepper = Stepper(self.params)
        nx = self.params.nx
        self.observation_space = spaces.Box(-self.params.blowup_limit, self.params.blowup_limit,
                                                   shape=(2 * nx,), dtype=np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self._u = np.zeros(nx)
        self._w = np.full(nx, self.params.inlet_temperature)
        self._step = 0
        self.coefficients = np.zeros(self.params.fourier_modes)
        self._history_u: list[np.ndarray] = []
        self._history_w: list[np.ndarray] = []
        self._history_sigma: list[float] = []
        self._cumulative_reward = 0.0

    def _observation(self) -> np.ndarray:
        return np.concatenate([self._u, self._w])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        options = options or {}
        if options.get("coefficients") is not None:
            coefficients = np.asarray(options["coefficients"], dtype=np.float64).reshape(-1)
        else:
            coefficients = sample_coefficients(self.np_random, self.params)
        self._u, self._w = initial_state(coefficients, self.params)
        self.coefficients = coefficients
        self._step = 0
        self._cumulative_reward = 0.0
        self._history_u = [self._u.copy()]
        self._history_w = [self._w.copy()]
        self._history_sigma = []
        return self._observation(), {"sigma": 0.0, "t": 0.0, "step": 0, "coefficients": coefficients.copy()}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        sigma = float(action_to_sigma(action).reshape(-1)[0])
        result = self.stepper.advance(self._u, self._w, np.array([sigma]))
        self._u, self._w = result.u[0], result.w[0]
        self._step += 1
        reward = float(result.reward[0])
        self._cumulative_reward += reward
        terminated = bool(result.terminated[0])
        truncated = self._step >= self.params.episode_steps and not terminated
        self._history_u.append(self._u.copy())
        self._history_w.append(self._w.copy())
        self._history_sigma.append(sigma)
        info = {"sigma": sigma, "t": self._step * self.params.dt, "step": self._step,
                "newton_iterations": int(result.newton_iterations[0])}
        return self._observation(), reward, terminated, truncated, info

    def trajectory(self) -> dict[str, np.ndarray]:
        """The episode so far: t (T+1,), sigma (T,), u and w (T+1, nx)."""
        steps = len(self._history_u)
        return {"t": np.arange(steps) * self.params.dt, "sigma": np.asarray(self._history_sigma),
                "u": np.asarray(self._history_u), "w": np.asarray(self._history_w)}

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        from packcool_sim.plotting import figure_to_rgb, trajectory_figure

        traj = self.trajectory()
        figure = trajectory_figure(traj["t"], self.params.x, traj["sigma"], traj["u"], traj["w"],
                                   title=f"cumulative reward {self._cumulative_reward:.2f}")
        return figure_to_rgb(figure)


def register_environment() -> None:
    """Register PackCooling-v0 once (import of packcool_sim calls this)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="packcool_sim.env:PackCoolingEnv",
                     vector_entry_point="packcool_sim.vector_env:PackCoolingVectorEnv",
                     max_episode_steps=None, disable_env_checker=False)

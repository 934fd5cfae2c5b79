"""Batched vector environment: B plants stepped by one call of the compiled batched stepper (or any Plant).

gymnasium VectorEnv API with same-step autoreset: when a plant's episode ends, the returned
observation is already the first one of its next episode, and the final observation sits in
``info["final_obs"]`` (masked by ``info["_final_obs"]``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from packcool_sim.env import action_to_sigma
from packcool_sim.plant import Plant, PlantParameters, Stepper, Transition, sample_coefficients


def _check_finite(plant: Plant, method: str, index: np.ndarray, **arrays: np.ndarray) -> None:
    """A ValueError naming the plants (env rows ``index``) and the quantities for which a Plant's ``method`` returned
    NaN or inf: the protocol's plants stay finite, and a non-finite state or reward would otherwise reach a
    learner's buffer or a score silently."""
    if all(np.isfinite(array).all() for array in arrays.values()):
        return
    bad = np.zeros(len(index), dtype=bool)
    names = []
    for name, array in arrays.items():
        rows = ~np.isfinite(np.asarray(array, dtype=np.float64).reshape(len(index), -1)).all(axis=1)
        bad |= rows
        names += [name] if rows.any() else []
    hint = ("end a blown-up episode as terminated with a finite state: packcool_sim.plant.finish_transition"
            if method == "advance" else "an initial state must be finite")
    raise ValueError(f"{type(plant).__name__}.{method} returned NaN or inf in {', '.join(names)} for plant(s) "
                     f"{[int(i) for i in np.asarray(index)[bad]]}: a Plant's states and rewards must stay finite ({hint})")


def _own_method(plant: Plant, method: str) -> bool:
    """Whether ``plant`` runs packcool's Stepper's own ``method`` (whose kernel ends a blow-up with a finite state)."""
    return isinstance(plant, Stepper) and getattr(type(plant), method) is getattr(Stepper, method)


class PackCoolingVectorEnv(VectorEnv):
    """``num_envs`` independent PackCooling plants in one batched state."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, num_envs: int, params: PlantParameters | None = None, plant: Plant | None = None,
                 **overrides: Any) -> None:
        """``plant``: any Plant (default: the PDE Stepper for ``params`` with ``overrides``)."""
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if plant is None:
            base = params or PlantParameters()
            plant = Stepper(base.replace(**overrides) if overrides else base)
        self.stepper = plant
        self.params = plant.params
        self.num_envs = int(num_envs)
        nx = self.params.nx
        self.single_observation_space = spaces.Box(-self.params.blowup_limit, self.params.blowup_limit,
                                                   shape=(2 * nx,), dtype=np.float64)
        self.single_action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.u = np.zeros((self.num_envs, nx))
        self.w = np.full((self.num_envs, nx), self.params.inlet_temperature)
        self.steps = np.zeros(self.num_envs, dtype=np.int64)
        self.coefficients = np.zeros((self.num_envs, self.params.fourier_modes))
        self._rngs = [seeding.np_random(None)[0] for _ in range(self.num_envs)]
        self.closed = False

    def _observation(self) -> np.ndarray:
        return np.concatenate([self.u, self.w], axis=1)

    def _start(self, index: np.ndarray, coefficients: np.ndarray | None = None) -> None:
        if coefficients is None:
            coefficients = np.stack([sample_coefficients(self._rngs[i], self.params) for i in index])
        u, w = self.stepper.initial_state(coefficients)
        if not _own_method(self.stepper, "initial_state"):
            _check_finite(self.stepper, "initial_state", index, u=u, w=w)
        self.u[index], self.w[index] = u, w
        if coefficients.shape[1] != self.coefficients.shape[1]:     # a plant may take more modes than its grid
            self.coefficients = np.zeros((self.num_envs, coefficients.shape[1]))
        self.coefficients[index] = coefficients
        self.steps[index] = 0

    def reset(self, *, seed: int | list[int] | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Seed plant i with seed + i (as gymnasium's SyncVectorEnv); options["coefficients"]: (B, N)."""
        if seed is not None:
            seeds = list(seed) if isinstance(seed, (list, tuple, np.ndarray)) else [int(seed) + i for i in range(self.num_envs)]
            if len(seeds) != self.num_envs:
                raise ValueError(f"expected {self.num_envs} seeds, got {len(seeds)}")
            self._rngs = [seeding.np_random(int(s))[0] for s in seeds]
        coefficients = (options or {}).get("coefficients")
        if coefficients is not None:
            coefficients = np.asarray(coefficients, dtype=np.float64)
            if coefficients.ndim != 2 or coefficients.shape[0] != self.num_envs:
                raise ValueError(f"options['coefficients'] must have shape ({self.num_envs}, N), got {coefficients.shape}")
        self._start(np.arange(self.num_envs), coefficients)
        return self._observation(), {"coefficients": self.coefficients.copy()}

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        actions = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, -1)[:, 0]
        sigma = action_to_sigma(actions)
        return self.step_sigma(sigma)

    def step_sigma(self, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step with coolant speeds sigma in [0, 1] directly (what controllers produce)."""
        result = self.stepper.advance(self.u, self.w, sigma)
        if not _own_method(self.stepper, "advance"):
            _check_finite(self.stepper, "advance", np.arange(self.num_envs), u=result.u, w=result.w, reward=result.reward)
        return self.step_transition(sigma, result)

    def compiled_record(self) -> np.ndarray | None:
        """The record with which compiled code may advance these plants itself (``plant.step_batch_serial`` on
        ``u`` and ``w``, then ``step_transition``): packcool's PDE stepper, one call a step; None for another
        plant, or where a subclass steps its own way (its ``step_sigma`` or its stepper's ``advance``)."""
        own = type(self).step_sigma is PackCoolingVectorEnv.step_sigma and isinstance(self.stepper, Stepper)
        return self.stepper.compiled_record(self.num_envs) if own else None

    def step_transition(self, sigma: np.ndarray, result: Transition
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """``step_sigma``'s bookkeeping (counters, time limit, autoreset, info) for ``result``, the transition of
        the plants from ``u``, ``w`` at ``sigma`` (the stepper's ``advance``, or compiled code's equivalent)."""
        self.u, self.w = result.u, result.w
        self.steps += 1
        terminated = result.terminated
        truncated = (self.steps >= self.params.episode_steps) & ~terminated
        info: dict[str, Any] = {"sigma": sigma, "step": self.steps.copy(), "t": self.steps * self.params.dt,
                                "newton_iterations": result.newton_iterations}
        done = terminated | truncated
        if np.any(done):
            info["final_obs"] = self._observation()
            info["_final_obs"] = done.copy()
            self._start(np.flatnonzero(done))
        return self._observation(), result.reward, terminated, truncated, info

    def get_state(self) -> dict[str, Any]:
        """Everything needed to continue these plants exactly: states, step counters, ICs, RNG states."""
        return {"u": self.u.copy(), "w": self.w.copy(), "steps": self.steps.copy(),
                "coefficients": self.coefficients.copy(), "rngs": [rng.bit_generator.state for rng in self._rngs]}

    def set_state(self, state: dict[str, Any]) -> bool:
        """Restore a ``get_state()``; False (nothing changed) for an empty or foreign state."""
        if not state or np.shape(state.get("u")) != self.u.shape or len(state.get("rngs", ())) != self.num_envs:
            return False
        self.u, self.w = np.array(state["u"], dtype=np.float64), np.array(state["w"], dtype=np.float64)
        self.steps = np.array(state["steps"], dtype=np.int64)
        self.coefficients = np.array(state["coefficients"], dtype=np.float64)
        for rng, rng_state in zip(self._rngs, state["rngs"]):
            rng.bit_generator.state = rng_state
        return True

    def close_extras(self, **kwargs: Any) -> None:
        self.closed = True

"""The Plant protocol: the vector env and evaluation take any plant, with the reward and the
blow-up check in one place (plant.finish_transition)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from packcool_controller.evaluate import evaluate_policy
from packcool_controller.initial_conditions import load_initial_conditions
from packcool_controller.options import ControllerOptions
from packcool_controller.policies import make_policy
from packcool_sim.lumped import LumpedPack
from packcool_sim.plant import PlantParameters, Stepper, Transition, finish_transition
from packcool_sim.vector_env import PackCoolingVectorEnv

OFF = ControllerOptions(constant_sigma=0.0)


class ExplicitPack:
    """A user's plant: the pack PDE by forward Euler on 11 nodes (sigma dt / dx << 1)."""

    def __init__(self, params: PlantParameters, heat_gain: float = 1.0) -> None:
        self.params = params
        self.heat_gain = heat_gain

    @property
    def x(self) -> np.ndarray:
        return self.params.x

    @property
    def dx(self) -> float:
        return self.params.dx

    def initial_state(self, coefficients: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        basis = np.cos(np.pi * np.arange(coefficients.shape[-1])[:, None] * self.x[None])
        u = coefficients @ basis
        return u, np.full_like(u, self.params.inlet_temperature)

    def advance(self, u: np.ndarray, w: np.ndarray, sigma: np.ndarray) -> Transition:
        p, dx = self.params, self.dx
        padded = np.concatenate([u[:, 1:2], u, u[:, -2:-1]], axis=1)
        laplacian = (padded[:, :-2] - 2 * u + padded[:, 2:]) / dx**2
        upstream = np.concatenate([np.full((len(w), 1), p.inlet_temperature), w[:, :-1]], axis=1)
        with np.errstate(over="ignore", invalid="ignore"):
            u_next = u + p.dt * (p.diffusion * laplacian + self.heat_gain * np.exp(p.heat_rate * u) + (w - u) / p.resistance)
        w_next = w + p.dt * (-sigma[:, None] * (w - upstream) / dx + (u - w) / p.resistance)
        return finish_transition(u_next, w_next, np.ones(len(u), dtype=bool), dx, p.blowup_limit)


PARAMS = PlantParameters(nx=11, fourier_modes=4, episode_steps=300)


def test_a_user_plant_runs_in_the_vector_env_and_evaluation(data_dir):
    plant = ExplicitPack(PARAMS)
    env = PackCoolingVectorEnv(3, plant=plant)
    observation, _ = env.reset(seed=0)
    assert observation.shape == (3, 22) and env.params is PARAMS
    _, reward, terminated, _, _ = env.step_sigma(np.full(3, 0.5))
    assert np.allclose(reward, -PARAMS.dx * np.sum(env.u ** 2, axis=1)) and not terminated.any()
    coefficients = load_initial_conditions(data_dir / "ics_public.npz")[:5, :4]
    pi = evaluate_policy(make_policy("pi", PARAMS), coefficients, PARAMS, plant=plant)
    off = evaluate_policy(make_policy("constant", PARAMS, options=OFF), coefficients, PARAMS, plant=plant)
    assert pi.bounded.all() and pi.mean > off.mean


def test_blow_up_ends_the_episode_with_a_finite_state_and_max_abs_temperature(data_dir):
    runaway = ExplicitPack(dataclasses.replace(PARAMS, heat_rate=1.0), heat_gain=50.0)
    coefficients = load_initial_conditions(data_dir / "ics_public.npz")[:3, :4]
    result = evaluate_policy(make_policy("constant", PARAMS, options=OFF), coefficients, PARAMS, plant=runaway)
    assert not result.bounded.any() and np.all(np.isfinite(result.per_ic))
    assert np.all(result.max_abs_temperature > 10.0)
    transition = finish_transition(np.array([[np.nan, 1.0]]), np.array([[0.0, 2e3]]), np.array([True]), 0.5, 1000.0)
    assert transition.terminated[0] and np.all(np.abs(transition.u) <= 1000.0)
    assert transition.reward[0] == pytest.approx(-0.5 * (1000.0**2 + 1.0))


def test_pde_and_lumped_plants_meet_the_protocol(data_dir):
    coefficients = load_initial_conditions(data_dir / "ics_public.npz")[:2]
    for plant in (Stepper(PlantParameters()), LumpedPack(PlantParameters())):
        u, w = plant.initial_state(coefficients)
        assert u.shape == (2, len(plant.x)) and w.shape == u.shape
        step = plant.advance(u, w, np.array([0.0, 1.0]))
        assert np.allclose(step.reward, -plant.dx * np.sum(step.u ** 2, axis=1))
        result = evaluate_policy(make_policy("pi", plant.params), coefficients, plant.params, plant=plant)
        assert result.bounded.all() and np.all(result.max_abs_temperature >= np.abs(u).max(axis=1))



class LeakyPack(ExplicitPack):
    """A user's plant that breaks the protocol (no finish_transition): from its ``bad_step``-th step on, plant 1's
    u (or its reward) is NaN; with ``bad_restart`` plant 2 ends its episode at step 2 and restarts at an inf state."""

    def __init__(self, params: PlantParameters, bad_step: int = 3, reward: bool = False,
                 bad_restart: bool = False) -> None:
        super().__init__(params)
        self.calls, self.bad_step, self.reward, self.bad_restart = 0, bad_step, reward, bad_restart
        self.starts = 0

    def initial_state(self, coefficients: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u, w = super().initial_state(coefficients)
        self.starts += 1
        if self.bad_restart and self.starts > 1:
            w[:, 0] = np.inf
        return u, w

    def advance(self, u: np.ndarray, w: np.ndarray, sigma: np.ndarray) -> Transition:
        self.calls += 1
        result = super().advance(u, w, sigma)
        terminated = result.terminated.copy()
        if self.calls >= self.bad_step:
            (result.reward if self.reward else result.u[1])[..., 1 if self.reward else 4] = np.nan
        if self.bad_restart and self.calls == 2:
            terminated[2] = True
        return Transition(result.u, result.w, result.reward, terminated, result.newton_iterations)


class SubclassedStepper(Stepper):
    """packcool's stepper with a step of the user's own that goes NaN: checked like any foreign plant."""

    def advance(self, u: np.ndarray, w: np.ndarray, sigma: np.ndarray) -> Transition:
        result = super().advance(u, w, sigma)
        result.w[0, 0] = np.nan
        return result


def test_a_plant_that_returns_nan_or_inf_is_one_error_naming_the_plant_and_its_rows():
    """The vector env (training, evaluation) refuses a foreign plant's non-finite state or reward instead of passing
    it on, naming the quantity and the env rows (also for a plant restarted alone by the autoreset)."""
    params = PlantParameters(nx=11, dt=0.001, episode_steps=50)
    env = PackCoolingVectorEnv(3, plant=LeakyPack(params))
    observation, _ = env.reset(seed=0)
    for _ in range(2):
        observation, reward, *_ = env.step_sigma(np.full(3, 0.5))
    assert np.isfinite(observation).all() and np.isfinite(reward).all()
    with pytest.raises(ValueError, match=r"LeakyPack\.advance returned NaN or inf in u for plant\(s\) \[1\]"):
        env.step_sigma(np.full(3, 0.5))
    env = PackCoolingVectorEnv(3, plant=LeakyPack(params, bad_step=1, reward=True))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"advance returned NaN or inf in reward for plant\(s\) \[1\]"):
        env.step_sigma(np.full(3, 0.5))
    env = PackCoolingVectorEnv(3, plant=LeakyPack(params, bad_step=10**6, bad_restart=True))
    env.reset(seed=0)
    env.step_sigma(np.full(3, 0.5))
    with pytest.raises(ValueError, match=r"initial_state returned NaN or inf in w for plant\(s\) \[2\]: .* initial state"):
        env.step_sigma(np.full(3, 0.5))                     # plant 2's episode ends: its restart alone is bad
    stepped = PackCoolingVectorEnv(2, plant=SubclassedStepper(params))
    stepped.reset(seed=0)
    with pytest.raises(ValueError, match=r"SubclassedStepper\.advance returned NaN or inf in w for plant\(s\) \[0\]"):
        stepped.step_sigma(np.full(2, 0.5))
    with pytest.raises(ValueError, match="must stay finite"):
        evaluate_policy(make_policy("constant", params, options=OFF), np.zeros((2, params.fourier_modes)), params,
                        plant=LeakyPack(params))

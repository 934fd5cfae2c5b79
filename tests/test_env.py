"""Gymnasium API of PackCooling-v0 and the batched vector env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import packcool_sim  # noqa: F401  (registers PackCooling-v0)
from packcool_sim.env import PackCoolingEnv
from packcool_sim.plant import PlantParameters, initial_state
from packcool_sim.vector_env import PackCoolingVectorEnv


def test_registered_and_checker_passes():
    env = gym.make("PackCooling-v0")
    check_env(env.unwrapped, skip_render_check=True)
    assert env.observation_space.shape == (202,) and env.observation_space.dtype == np.float64
    assert env.action_space.shape == (1,) and env.action_space.dtype == np.float32
    assert env.action_space.low[0] == -1.0 and env.action_space.high[0] == 1.0


def test_same_seed_same_trajectory_and_different_seed_differs():
    def rollout(seed):
        env = PackCoolingEnv()
        observation, _ = env.reset(seed=seed)
        observations = [observation]
        for k in range(30):
            observation, *_ = env.step(np.array([np.sin(k)], dtype=np.float32))
            observations.append(observation)
        return np.array(observations)

    assert np.array_equal(rollout(5), rollout(5))
    assert not np.allclose(rollout(5), rollout(6))


def test_reset_with_coefficients_reward_info_and_truncation():
    params = PlantParameters(episode_steps=5)
    env = PackCoolingEnv(params)
    coefficients = np.array([0.5, -1.0, 0.25])
    observation, info = env.reset(seed=0, options={"coefficients": coefficients})
    u0, w0 = initial_state(coefficients, params)
    assert np.array_equal(observation, np.concatenate([u0, w0]))
    for step in range(1, 6):
        observation, reward, terminated, truncated, info = env.step(np.array([0.5], dtype=np.float32))
        u = observation[:101]
        assert reward == pytest.approx(-0.01 * np.sum(u**2), rel=1e-14)
        assert info["sigma"] == pytest.approx(0.75) and info["step"] == step and info["t"] == pytest.approx(step * 0.01)
        assert not terminated and truncated == (step == 5)


def test_action_mapping_clips_and_rejects_nan():
    env = PackCoolingEnv()
    env.reset(seed=1)
    assert env.step(np.array([3.0], dtype=np.float32))[4]["sigma"] == 1.0
    assert env.step(np.array([-7.0], dtype=np.float32))[4]["sigma"] == 0.0
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan], dtype=np.float32))


def test_render_draws_trajectory_figure():
    env = PackCoolingEnv(render_mode="rgb_array")
    env.reset(seed=2)
    for _ in range(20):
        env.step(env.action_space.sample())
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    assert frame.std() > 10            # a real picture, not a blank canvas


def test_vector_env_matches_single_envs_and_autoresets():
    params = PlantParameters(episode_steps=7)
    batch = 3
    vector = PackCoolingVectorEnv(batch, params)
    observations, _ = vector.reset(seed=10)
    singles = [PackCoolingEnv(params) for _ in range(batch)]
    single_obs = np.stack([env.reset(seed=10 + i)[0] for i, env in enumerate(singles)])
    assert np.allclose(observations, single_obs, rtol=1e-14, atol=1e-14)
    rng = np.random.default_rng(0)
    for step in range(1, 8):
        actions = rng.uniform(-1, 1, (batch, 1)).astype(np.float32)
        observations, rewards, terminated, truncated, info = vector.step(actions)
        results = [env.step(actions[i]) for i, env in enumerate(singles)]
        expected = np.stack([r[0] for r in results])
        assert np.allclose(np.array([r[1] for r in results]), rewards, rtol=1e-13)
        if step < 7:
            assert np.allclose(observations, expected, rtol=1e-13, atol=1e-13)
        else:
            assert np.all(truncated) and info["_final_obs"].all()
            assert np.allclose(info["final_obs"], expected, rtol=1e-13, atol=1e-13)
            assert np.all(vector.steps == 0)            # same-step autoreset: new episode started
            assert not np.allclose(observations, expected)
    assert vector.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP


def test_vector_env_spaces_and_coefficients_option():
    vector = PackCoolingVectorEnv(4)
    assert vector.observation_space.shape == (4, 202) and vector.action_space.shape == (4, 1)
    coefficients = np.random.default_rng(1).uniform(-2, 2, (4, 10))
    observations, _ = vector.reset(options={"coefficients": coefficients})
    assert np.allclose(observations[:, :101], initial_state(coefficients, vector.params)[0])
    with pytest.raises(ValueError, match="shape"):
        vector.reset(options={"coefficients": coefficients[:2]})


def test_make_vec_returns_the_batched_vector_env():
    """The gymnasium way to the batched env: its vector entry point, not N wrapped single envs."""
    env = gym.make_vec("PackCooling-v0", num_envs=3, vectorization_mode="vector_entry_point")
    assert isinstance(env, PackCoolingVectorEnv) and env.num_envs == 3
    observation, _ = env.reset(seed=0)
    assert observation.shape == (3, 2 * env.params.nx)
    again = gym.make_vec("PackCooling-v0", num_envs=3, vectorization_mode="vector_entry_point")
    assert np.array_equal(again.reset(seed=0)[0], observation)

"""Rollout storage and generalised advantage estimation (GAE), in the manner of Stable-Baselines3.

The buffer holds one horizon of n_steps x n_envs transitions. ``next_values[t]`` is the value of
the state that followed step t: V(s_{t+1}) inside an episode, V(final observation) where the
episode was truncated (time limit, bootstrapped), 0 where it terminated.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np
import torch


def generalized_advantage_estimate(rewards: np.ndarray, values: np.ndarray, next_values: np.ndarray,
                                   episode_ends: np.ndarray, gamma: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """GAE(lambda) (Schulman et al. 2016) over a (T, B) horizon; returns (advantages, returns).

    delta_t = r_t + gamma next_values[t] - values[t];  A_t = delta_t + gamma lam (1 - end_t) A_{t+1}.
    """
    advantages = np.zeros_like(rewards)
    running = np.zeros(rewards.shape[1:], dtype=rewards.dtype)
    for t in range(rewards.shape[0] - 1, -1, -1):
        delta = rewards[t] + gamma * next_values[t] - values[t]
        running = delta + gamma * lam * (1.0 - episode_ends[t]) * running
        advantages[t] = running
    return advantages, advantages + values


class RolloutSamples(NamedTuple):
    """A horizon of flattened transitions (torch tensors), as SB3's RolloutBufferSamples; the compiled epochs
    (ppo.actor_epochs, ppo.value_epochs, hjb.hjb_epochs) gather each minibatch's rows from it."""

    observations: torch.Tensor      # (M, 2 nx)
    actions: torch.Tensor           # (M,) raw actions
    log_probs: torch.Tensor         # (M,) log-probabilities at collection time
    rewards: torch.Tensor           # (M,) scaled rewards
    advantages: torch.Tensor        # (M,)
    returns: torch.Tensor           # (M,) advantages + values
    greedy: torch.Tensor | None = None   # (M,) 1.0 where the action came from the HJB-greedy law
    # HJB losses only: the horizon's (3, N + 1, 2 nx) observations, plant drift f(s, sigma = 0) and
    # (0, B W), the anchor state in column N (its tangents set by the loss); the HJB kernel gathers each
    # minibatch's columns
    critic_inputs: torch.Tensor | None = None


class RolloutBuffer:
    """Fixed-size storage for one horizon; arrays are (n_steps, n_envs, ...)."""

    def __init__(self, n_steps: int, n_envs: int, obs_dim: int) -> None:
        self.n_steps, self.n_envs, self.obs_dim = n_steps, n_envs, obs_dim
        self.observations = np.zeros((n_steps, n_envs, obs_dim))
        self.actions = np.zeros((n_steps, n_envs))
        self.log_probs = np.zeros((n_steps, n_envs))
        self.rewards = np.zeros((n_steps, n_envs))          # scaled rewards (what the critic sees)
        self.values = np.zeros((n_steps, n_envs))
        self.next_values = np.zeros((n_steps, n_envs))
        self.episode_ends = np.zeros((n_steps, n_envs))
        self.greedy = np.zeros((n_steps, n_envs), dtype=bool)  # action came from the HJB-greedy law
        self.tangents: np.ndarray | None = None                # (2, n_steps, n_envs, obs_dim), HJB only
        self.advantages = np.zeros((n_steps, n_envs))
        self.returns = np.zeros((n_steps, n_envs))
        self.position = 0

    def add(self, observation: np.ndarray, action: np.ndarray, log_prob: np.ndarray, reward: np.ndarray,
            value: np.ndarray, greedy: np.ndarray) -> None:
        t = self.position
        self.observations[t], self.actions[t], self.log_probs[t] = observation, action, log_prob
        self.rewards[t], self.values[t], self.greedy[t] = reward, value, greedy
        self.position += 1

    def set_next(self, step: int, next_value: np.ndarray, episode_end: np.ndarray) -> None:
        self.next_values[step], self.episode_ends[step] = next_value, episode_end

    @property
    def full(self) -> bool:
        return self.position >= self.n_steps

    def compute_physics(self, terms) -> None:
        """Fill the HJB tangents from a function obs -> (drift, (0, B W)); they do not depend on the networks."""
        drift, coolant_direction = terms(self.observations)
        self.tangents = np.stack([drift, coolant_direction])

    def compute_advantages(self, gamma: float, lam: float) -> None:
        self.advantages, self.returns = generalized_advantage_estimate(
            self.rewards, self.values, self.next_values, self.episode_ends, gamma, lam)

    def samples(self, dtype: torch.dtype = torch.float64, normalise: Callable | None = None,
                anchor: torch.Tensor | None = None) -> RolloutSamples:
        """The whole horizon flattened to torch tensors of ``dtype``; ``normalise(obs, tangents)`` maps
        observations and tangents to network input units once, so that minibatches need not.
        With HJB tangents, ``critic_inputs`` is (3, N + 1, D): observations, drift and (0, B W), and
        a last column holding the ``anchor`` observation (input units) with zero tangents."""
        total = self.n_steps * self.n_envs

        def tensor(array: np.ndarray, *shape: int) -> torch.Tensor:
            return torch.from_numpy(array.reshape(*shape)).to(dtype)

        observations = tensor(self.observations, total, self.obs_dim)
        tangents = tensor(self.tangents, 2, total, self.obs_dim) if self.tangents is not None else None
        if normalise is not None:
            observations, tangents = normalise(observations, tangents)
        critic_inputs = None
        if tangents is not None:
            if anchor is None:
                raise ValueError("HJB samples need the anchor observation")
            critic_inputs = torch.zeros(3, total + 1, self.obs_dim, dtype=dtype)
            critic_inputs[0, :total], critic_inputs[1:, :total], critic_inputs[0, total] = observations, tangents, anchor
            observations = critic_inputs[0, :total]
        return RolloutSamples(observations=observations, actions=tensor(self.actions, total),
                              log_probs=tensor(self.log_probs, total), rewards=tensor(self.rewards, total),
                              advantages=tensor(self.advantages, total), returns=tensor(self.returns, total),
                              greedy=tensor(self.greedy, total), critic_inputs=critic_inputs)

    def reset(self) -> None:
        self.position = 0

"""Rollout storage and generalised advantage estimation (GAE), in the manner of Stable-Baselines3.

The buffer holds one horizon of n_steps x n_envs transitions. ``next_values[t]`` is the value of
the state that followed step t: V(s_{t+1}) inside an episode, V(final observation) where the
episode was truncated (time limit, bootstrapped), 0 where it terminated.
"""

from __future__ import annotations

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
        self.drift = np.zeros((n_steps, n_envs, obs_dim))      # plant drift f(s, sigma = 0), for the HJB loss
        self.coolant_slope = np.zeros((n_steps, n_envs, obs_dim // 2))  # B W, for the HJB loss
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
        """Fill drift and B W from a function obs -> (drift, B W) (they do not depend on the networks)."""
        self.drift, self.coolant_slope = terms(self.observations)

    def compute_advantages(self, gamma: float, lam: float) -> None:
        self.advantages, self.returns = generalized_advantage_estimate(
            self.rewards, self.values, self.next_values, self.episode_ends, gamma, lam)

    def minibatches(self, batch_size: int, generator: torch.Generator):
        """Shuffled minibatches of flattened tensors (one epoch)."""
        total = self.n_steps * self.n_envs
        flat = {
            "observations": torch.from_numpy(self.observations.reshape(total, self.obs_dim)),
            "actions": torch.from_numpy(self.actions.reshape(total)),
            "log_probs": torch.from_numpy(self.log_probs.reshape(total)),
            "rewards": torch.from_numpy(self.rewards.reshape(total)),
            "advantages": torch.from_numpy(self.advantages.reshape(total)),
            "returns": torch.from_numpy(self.returns.reshape(total)),
            "drift": torch.from_numpy(self.drift.reshape(total, self.obs_dim)),
            "coolant_slope": torch.from_numpy(self.coolant_slope.reshape(total, self.obs_dim // 2)),
        }
        order = torch.randperm(total, generator=generator)
        for start in range(0, total, batch_size):
            index = order[start:start + batch_size]
            yield {key: value[index] for key, value in flat.items()}

    def reset(self) -> None:
        self.position = 0

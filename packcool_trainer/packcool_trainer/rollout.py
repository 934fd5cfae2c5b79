"""Rollout storage and generalised advantage estimation (GAE), in the manner of Stable-Baselines3.

The buffer holds one horizon of n_steps x n_envs transitions. ``next_values[t]`` is the value of
the state that followed step t: V(s_{t+1}) inside an episode, V(final observation) where the
episode was truncated (time limit, bootstrapped), 0 where it terminated.
"""

from __future__ import annotations

from typing import Callable, Iterator, NamedTuple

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
    """One minibatch of flattened transitions (torch tensors), as SB3's RolloutBufferSamples."""

    observations: torch.Tensor      # (M, 2 nx)
    actions: torch.Tensor           # (M,) raw actions
    log_probs: torch.Tensor         # (M,) log-probabilities at collection time
    rewards: torch.Tensor           # (M,) scaled rewards
    advantages: torch.Tensor        # (M,)
    returns: torch.Tensor           # (M,) advantages + values
    tangents: torch.Tensor | None   # (M, 2, 2 nx): plant drift f(s, sigma = 0) and (0, B W); HJB losses only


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
        self.tangents: np.ndarray | None = None                # (n_steps, n_envs, 2, obs_dim), HJB only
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
        self.tangents = np.stack([drift, coolant_direction], axis=-2)

    def compute_advantages(self, gamma: float, lam: float) -> None:
        self.advantages, self.returns = generalized_advantage_estimate(
            self.rewards, self.values, self.next_values, self.episode_ends, gamma, lam)

    def samples(self, dtype: torch.dtype = torch.float64, normalise: Callable | None = None) -> RolloutSamples:
        """The whole horizon flattened to torch tensors of ``dtype``; ``normalise(obs, tangents)`` maps
        observations and tangents to network input units once, so that minibatches need not."""
        total = self.n_steps * self.n_envs

        def tensor(array: np.ndarray, *shape: int) -> torch.Tensor:
            return torch.from_numpy(array.reshape(total, *shape)).to(dtype)

        observations = tensor(self.observations, self.obs_dim)
        tangents = tensor(self.tangents, 2, self.obs_dim) if self.tangents is not None else None
        if normalise is not None:
            observations, tangents = normalise(observations, tangents)
        return RolloutSamples(observations=observations, actions=tensor(self.actions), log_probs=tensor(self.log_probs),
                              rewards=tensor(self.rewards), advantages=tensor(self.advantages),
                              returns=tensor(self.returns), tangents=tangents)

    def reset(self) -> None:
        self.position = 0


def minibatches(samples: RolloutSamples, batch_size: int, generator: torch.Generator) -> Iterator[RolloutSamples]:
    """One epoch of shuffled minibatches: one permutation gather per field, then slices (views)."""
    order = torch.randperm(samples.observations.shape[0], generator=generator)
    shuffled = RolloutSamples(*(field[order] if field is not None else None for field in samples))
    for start in range(0, order.numel(), batch_size):
        yield RolloutSamples(*(field[start:start + batch_size] if field is not None else None for field in shuffled))

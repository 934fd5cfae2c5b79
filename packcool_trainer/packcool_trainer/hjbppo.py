"""HJBPPO (paper Algorithm 2 with the action selection of Algorithm 3).

Action selection, per plant and step: with probability 0.5 the HJB-greedy action
(a = -sign(grad_W V . B W), eq. OptimalControlExperiment), else a ~ N(mu(s), s), clipped to [-1, 1]
by the environment. Both kinds are stored and train the actor (Algorithm 3's text).
Choice (paper silent): the stored log-probability of a greedy action is that of a = +-1 under the
Gaussian N(mu, s) at collection time, so PPO's ratio treats it like any other sample.

Options, off by default: ``greedy_decay_fraction`` lets P(greedy) fall to 0 early in
the run, ``critic_return_weight`` adds return regression to the critic's J, and
``mean_bound_penalty`` bounds the actor mean; the shipped HJBPPO uses all three (README).

The update, top to bottom: advantages by GAE from the HJB-trained critic; then for each epoch and
minibatch, (1) the clipped surrogate step on the actor (Algorithm 2 steps 4-6), (2) one step on
J = MSE_f + MSE_u + MSE_n for the critic (steps 7-8).
"""

from __future__ import annotations

import numpy as np
import torch

from packcool_controller.policies import greedy_sigma
from packcool_sim.env import sigma_to_action
from packcool_trainer.hjb_vi import critic_hjb_step
from packcool_trainer.ppo import PPO, actor_step, gaussian_log_prob
from packcool_trainer.rollout import RolloutBuffer


class HJBPPO(PPO):
    """PPO actor + HJB critic, mixed greedy / Gaussian exploration (networks and optimisers as PPO's)."""

    name = "hjbppo"

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.greedy_probability = self.config.greedy_probability

    def set_progress(self, progress: float) -> None:
        super().set_progress(progress)
        self.greedy_probability = self.config.greedy_probability_at(progress)

    def act(self, observation: torch.Tensor, std: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Algorithm 3: i ~ {0, 1}; i = 0 -> greedy action, else a sample of the policy."""
        greedy_action = sigma_to_action(greedy_sigma(self.critic, observation, self.params).numpy())
        with torch.no_grad():
            mean = self.actor(observation).squeeze(-1)
            sample = mean + std * torch.randn(mean.shape, generator=self.generator, dtype=mean.dtype)
            use_greedy = torch.rand(mean.shape, generator=self.generator, dtype=mean.dtype) < self.greedy_probability
            action = torch.where(use_greedy, torch.from_numpy(greedy_action), sample)
            log_prob = gaussian_log_prob(action, mean, std)
        return action.numpy(), log_prob.numpy(), use_greedy.numpy()

    def update(self, buffer: RolloutBuffer, std: float) -> dict[str, float]:
        stats: dict[str, list[float]] = {}
        for _ in range(self.config.epochs):
            for batch in buffer.minibatches(self.config.minibatch_size, self.generator):
                for key, value in actor_step(self.actor, self.actor_optimizer, batch, std, self.config).items():
                    stats.setdefault(key, []).append(value)
                for key, value in critic_hjb_step(self.critic, self.critic_optimizer, batch, self.params,
                                                  self.config).items():
                    stats.setdefault(key, []).append(value)
        return {key: float(np.mean(values)) for key, values in stats.items()}

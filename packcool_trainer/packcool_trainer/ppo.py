"""PPO (Schulman et al. 2017) with a Gaussian actor of scheduled std, as in the authors' PPO.

The update, top to bottom: for each epoch, for each shuffled minibatch of the horizon,
(1) the clipped surrogate step on the actor, (2) the value-regression step on the critic.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from packcool_controller.networks import Actor, Critic
from packcool_sim.plant import PlantParameters
from packcool_trainer.config import TrainConfig
from packcool_trainer.rollout import RolloutBuffer


def clipped_surrogate_loss(log_prob: torch.Tensor, old_log_prob: torch.Tensor, advantages: torch.Tensor,
                           clip: float) -> torch.Tensor:
    """-E[min(r A, clip(r, 1 - eps, 1 + eps) A)], r = pi/pi_old (Algorithm 2, step 5)."""
    ratio = torch.exp(log_prob - old_log_prob)
    return -torch.min(ratio * advantages, torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * advantages).mean()


def actor_step(actor: Actor, optimizer: torch.optim.Optimizer, batch: dict[str, torch.Tensor], std: float,
               config: TrainConfig) -> dict[str, float]:
    """One clipped-surrogate gradient step; advantages normalised per minibatch."""
    advantages = batch["advantages"]
    if advantages.numel() > 1:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    mean = actor(batch["observations"]).squeeze(-1)
    log_prob = gaussian_log_prob(batch["actions"], mean, std)
    loss = clipped_surrogate_loss(log_prob, batch["log_probs"], advantages, config.clip)
    if config.mean_bound_penalty > 0.0:
        loss = loss + config.mean_bound_penalty * torch.relu(mean.abs() - 1.0 - std).square().mean()
    optimizer.zero_grad()
    loss.backward()
    nn.utils.clip_grad_norm_(actor.parameters(), config.max_grad_norm)
    optimizer.step()
    with torch.no_grad():
        clip_fraction = ((log_prob - batch["log_probs"]).exp().sub(1.0).abs() > config.clip).double().mean()
    return {"policy_loss": float(loss.detach()), "entropy": gaussian_entropy(std), "clip_fraction": float(clip_fraction)}


def gaussian_log_prob(action: torch.Tensor, mean: torch.Tensor, std: float) -> torch.Tensor:
    """log N(action; mean, std^2), written out (cheaper than building a Normal per minibatch)."""
    return -0.5 * ((action - mean) / std).square() - math.log(std) - 0.5 * math.log(2.0 * math.pi)


def gaussian_entropy(std: float) -> float:
    return 0.5 + 0.5 * math.log(2.0 * math.pi) + math.log(std)


def gaussian_actions(actor: Actor, observation: torch.Tensor, std: float,
                     generator: torch.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Sample a ~ N(mu(s), std); returns the raw samples (stored for PPO) and their log-probabilities."""
    with torch.no_grad():
        mean = actor(observation).squeeze(-1)
        action = mean + std * torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        log_prob = gaussian_log_prob(action, mean, std)
    return action.numpy(), log_prob.numpy()


class PPO:
    """Plain PPO: Gaussian exploration, critic regressed on GAE returns."""

    name = "ppo"

    def __init__(self, params: PlantParameters, config: TrainConfig, actor: Actor, critic: Critic,
                 generator: torch.Generator) -> None:
        self.params, self.config, self.actor, self.critic, self.generator = params, config, actor, critic, generator
        self.actor_optimizer = torch.optim.Adam(actor.parameters(), lr=config.actor_lr, fused=True)
        self.critic_optimizer = torch.optim.Adam(critic.parameters(), lr=config.critic_lr, fused=True)

    def act(self, observation: torch.Tensor, std: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(raw actions, log-probabilities, greedy mask) for a batch of observations."""
        action, log_prob = gaussian_actions(self.actor, observation, std, self.generator)
        return action, log_prob, np.zeros(action.shape, dtype=bool)

    def update(self, buffer: RolloutBuffer, std: float) -> dict[str, float]:
        stats: dict[str, list[float]] = {}
        for _ in range(self.config.epochs):
            for batch in buffer.minibatches(self.config.minibatch_size, self.generator):
                for key, value in actor_step(self.actor, self.actor_optimizer, batch, std, self.config).items():
                    stats.setdefault(key, []).append(value)
                value_loss = 0.5 * (self.critic(batch["observations"]) - batch["returns"]).square().mean()
                self.critic_optimizer.zero_grad()
                value_loss.backward()
                nn.utils.clip_grad_norm_(self.critic.parameters(), self.config.max_grad_norm)
                self.critic_optimizer.step()
                stats.setdefault("value_loss", []).append(float(value_loss.detach()))
        return {key: float(np.mean(values)) for key, values in stats.items()}

    def set_progress(self, progress: float) -> None:
        """Schedules after ``progress`` (0..1) of the run: lr = (1 - progress) x the configured rate if annealed."""
        fraction = self.config.learning_rate_fraction(progress)
        for optimizer, rate in ((self.actor_optimizer, self.config.actor_lr), (self.critic_optimizer, self.config.critic_lr)):
            for group in optimizer.param_groups:
                group["lr"] = fraction * rate

    def optimizer_state(self) -> dict:
        return {"actor": self.actor_optimizer.state_dict(), "critic": self.critic_optimizer.state_dict()}

    def load_optimizer_state(self, state: dict) -> None:
        self.actor_optimizer.load_state_dict(state["actor"])
        self.critic_optimizer.load_state_dict(state["critic"])

"""PPO (Schulman et al. 2017) with a Gaussian actor of scheduled std, as in the authors' PPO.

The update, top to bottom (``Algorithm.update`` loops over epochs and shuffled minibatches): on
each minibatch, (1) the clipped surrogate step on the actor (paper Algorithm 2, steps 4-6),
(2) the value-regression step on the critic. Gradients are written out in closed form (the chain
rule through the loss here, through the network in ``mlp_math``); ``tests/test_ppo.py`` checks
them against autograd.
"""

from __future__ import annotations

import math

import torch

from packcool_trainer.algorithm import Actions, Algorithm
from packcool_trainer.rollout import RolloutSamples


def gaussian_log_prob(action: torch.Tensor, mean: torch.Tensor, std: float) -> torch.Tensor:
    """log N(action; mean, std^2), written out (cheaper than building a Normal per minibatch)."""
    return -0.5 * ((action - mean) / std).square() - math.log(std) - 0.5 * math.log(2.0 * math.pi)


def gaussian_entropy(std: float) -> float:
    return 0.5 + 0.5 * math.log(2.0 * math.pi) + math.log(std)


def clipped_surrogate(ratio: torch.Tensor, advantages: torch.Tensor, clip: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(loss, d loss / d ratio) of L = -E[min(r A, clip(r, 1 - eps, 1 + eps) A)] (Algorithm 2, step 5).

    The gradient flows through the unclipped term where it is the smaller one (or both are equal,
    inside the clip range), and is zero where the clipped term is selected.
    """
    unclipped = ratio * advantages
    clipped = torch.clamp(ratio, 1.0 - clip, 1.0 + clip).mul_(advantages)
    loss = -torch.minimum(unclipped, clipped).mean()
    d_ratio = torch.where(unclipped <= clipped, advantages, 0.0).mul_(-1.0 / ratio.numel())
    return loss, d_ratio


def actor_loss_and_mean_gradient(mean: torch.Tensor, batch: RolloutSamples, std: float, clip: float,
                                 mean_bound_penalty: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(loss, d loss / d mu, clip fraction) of the clipped surrogate (+ the optional mean-bound penalty).

    ``batch.advantages`` arrive normalised per minibatch (``rollout.minibatches``, as SB3's
    normalize_advantage). The penalty mean_bound_penalty x mean(relu(|mu| - 1 - s)^2) pulls back a
    mean past which every sample of N(mu, s) clips to the same sigma.
    """
    advantages = batch.advantages
    z = torch.sub(batch.actions, mean).mul_(1.0 / std)                   # (a - mu) / s
    # log N(a; mu, s) - log_prob_old = -z^2 / 2 - log s - log(2 pi) / 2 - log_prob_old
    log_ratio = torch.addcmul(torch.rsub(batch.log_probs, -math.log(std) - 0.5 * math.log(2.0 * math.pi)), z, z,
                              value=-0.5)
    ratio = torch.exp(log_ratio)
    loss, d_ratio = clipped_surrogate(ratio, advantages, clip)
    d_mean = d_ratio.mul_(ratio).mul_(z).mul_(1.0 / std)                 # d ratio / d mu = ratio (a - mu) / s^2
    if mean_bound_penalty > 0.0:
        excess = torch.relu(mean.abs() - 1.0 - std)
        loss = loss + mean_bound_penalty * excess.square().mean()
        d_mean = d_mean + mean_bound_penalty * 2.0 * excess * torch.sign(mean) / mean.numel()
    clip_fraction = (ratio - 1.0).abs_().gt_(clip).mean()                # gt_ in place: 1.0 where clipped
    return loss, d_mean, clip_fraction


class PPO(Algorithm):
    """Plain PPO: Gaussian exploration, critic regressed on GAE returns."""

    name = "ppo"

    def act(self, observation: torch.Tensor, std: float) -> Actions:
        """a ~ N(mu(s), std) per plant, its log-probability, and V(s)."""
        inputs = self.critic_net.normalise(observation)[0]          # one normalisation for both networks
        mean, _, _ = self.actor_net.forward(inputs, normalised=True)
        action = torch.add(mean, torch.randn(mean.shape, generator=self.generator, dtype=mean.dtype), alpha=std)
        value, _, _ = self.critic_net.forward(inputs, normalised=True)
        return Actions(action.numpy(), gaussian_log_prob(action, mean, std).numpy(),
                       torch.zeros(mean.shape, dtype=torch.bool).numpy(), value.numpy())

    def actor_step(self, batch: RolloutSamples, std: float) -> dict[str, torch.Tensor]:
        """One clipped-surrogate gradient step on the actor (Algorithm 2, steps 4-6)."""
        mean, _, cache = self.actor_net.forward(batch.observations, normalised=True)
        loss, d_mean, clip_fraction = self.actor_loss(mean, batch, std)
        self.optimise("actor", self.actor_net.backward(cache, d_mean))
        return {"policy_loss": loss, "clip_fraction": clip_fraction}

    def actor_loss(self, mean: torch.Tensor, batch: RolloutSamples, std: float
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(loss, d loss / d mu, clip fraction) on a minibatch: the clipped surrogate (+ options)."""
        return actor_loss_and_mean_gradient(mean, batch, std, self.config.clip, self.config.mean_bound_penalty)

    def critic_step(self, batch: RolloutSamples) -> dict[str, torch.Tensor]:
        """One step on 0.5 E[(V(s) - R)^2], R the GAE returns."""
        value, _, cache = self.critic_net.forward(batch.observations, normalised=True)
        error = value - batch.returns
        self.optimise("critic", self.critic_net.backward(cache, error / error.numel()))
        return {"value_loss": 0.5 * error.square().mean()}

    def update(self, buffer, std: float) -> dict[str, float]:
        stats = super().update(buffer, std)
        stats["entropy"] = gaussian_entropy(std)
        return stats

"""PPO (Schulman et al. 2017) with a Gaussian actor of scheduled std, as in the authors' PPO.

The update, top to bottom (``Algorithm.update`` draws one shuffled order per epoch): on each
minibatch, (1) the clipped surrogate step on the actor (paper Algorithm 2, steps 4-6: ``actor_epochs``),
(2) the value-regression step on the critic (``value_epochs``), each network's steps of a whole update
in one compiled call. Gradients are written out in closed form (the chain rule through the loss here,
through the network in ``mlp_kernels``); ``tests/test_mlp_math.py`` checks them against autograd and
the compiled epochs against a minibatch loop of the torch passes.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from packcool_trainer.algorithm import Algorithm, adam_step
from packcool_trainer.mlp_kernels import backward, forward, layer_views
from packcool_trainer.rollout import RolloutSamples


def gaussian_log_prob(action: torch.Tensor, mean: torch.Tensor, std: float) -> torch.Tensor:
    """log N(action; mean, std^2), written out (cheaper than building a Normal per minibatch)."""
    return -0.5 * ((action - mean) / std).square() - math.log(std) - 0.5 * math.log(2.0 * math.pi)


def gaussian_entropy(std: float) -> float:
    return 0.5 + 0.5 * math.log(2.0 * math.pi) + math.log(std)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def surrogate_loss(mean, actions, log_probs, advantages, greedy, std, clip, mean_bound_penalty, imitation_weight,
                   d_mean):
    """(loss, clip fraction) of the actor on a minibatch, and d loss / d mu into ``d_mean``.

    The clipped surrogate L = -E[min(r A, clip(r, 1 - eps, 1 + eps) A)] (Algorithm 2, step 5) with
    r = N(a; mu, s) / exp(log_prob_old): the gradient flows through the unclipped term where it is
    the smaller one (or both are equal, inside the clip range), and is zero where the clipped term
    is selected; d r / d mu = r (a - mu) / s^2. ``advantages`` arrive normalised per minibatch
    (``normalised_advantages``, as SB3's normalize_advantage). Options, 0 for off:
    mean_bound_penalty x mean(relu(|mu| - 1 - s)^2) pulls back a mean past which every sample of
    N(mu, s) clips to the same sigma; imitation_weight x mean(greedy (mu - a)^2) regresses the mean
    on the HJB-greedy actions taken (HJBPPO's greedy_imitation_weight).
    """
    count = mean.shape[0]
    log_normaliser = -np.log(std) - 0.5 * np.log(2.0 * np.pi)
    surrogate, penalty, imitation, clipped_count = 0.0, 0.0, 0.0, 0
    for c in range(count):
        z = (actions[c] - mean[c]) / std
        ratio = np.exp(log_normaliser - log_probs[c] - 0.5 * z * z)
        unclipped = ratio * advantages[c]
        clipped = min(max(ratio, 1.0 - clip), 1.0 + clip) * advantages[c]
        surrogate += min(unclipped, clipped)
        gradient = -advantages[c] / count * ratio * z / std if unclipped <= clipped else 0.0
        if abs(ratio - 1.0) > clip:
            clipped_count += 1
        if mean_bound_penalty > 0.0:
            excess = max(abs(mean[c]) - 1.0 - std, 0.0)
            penalty += excess * excess
            gradient += mean_bound_penalty * 2.0 * excess * np.sign(mean[c]) / count
        if imitation_weight > 0.0:
            error = (mean[c] - actions[c]) * greedy[c]
            imitation += error * error
            gradient += 2.0 * imitation_weight * error / count
        d_mean[c] = gradient
    loss = (-surrogate + mean_bound_penalty * penalty + imitation_weight * imitation) / count
    return loss, clipped_count / count


@numba.njit(cache=True, nogil=True, error_model="numpy")
def actor_gradient(flat, grad, sizes, observations, actions, log_probs, advantages, greedy, std, clip,
                   mean_bound_penalty, imitation_weight):
    """One minibatch of the actor: (loss, clip fraction), d loss / d parameters into ``grad``; the compiled
    forward pass, ``surrogate_loss`` and the backward pass in one call."""
    weights, biases = layer_views(flat, sizes)
    mean, layer_inputs, pre_activations, slopes = forward(weights, biases, observations, 1)
    d_mean = np.empty_like(mean)
    loss, clip_fraction = surrogate_loss(mean, actions, log_probs, advantages, greedy, std, clip, mean_bound_penalty,
                                         imitation_weight, d_mean)
    grad_weights, grad_biases = layer_views(grad, sizes)
    backward(weights, layer_inputs, pre_activations, slopes, d_mean, 1, grad_weights, grad_biases)
    return loss, clip_fraction


def actor_loss_and_mean_gradient(mean: torch.Tensor, batch: RolloutSamples, std: float, clip: float,
                                 mean_bound_penalty: float = 0.0, imitation_weight: float = 0.0
                                 ) -> tuple[float, torch.Tensor, float]:
    """(loss, d loss / d mu, clip fraction) of ``surrogate_loss`` at actor means ``mean`` (tensors in, for tests
    and callers that hold the means already)."""
    d_mean = torch.empty_like(mean)
    greedy = batch.greedy if batch.greedy is not None else torch.zeros_like(mean)
    loss, clip_fraction = surrogate_loss(mean.detach().numpy(), batch.actions.numpy(), batch.log_probs.numpy(),
                                         batch.advantages.numpy(), greedy.numpy(), std, clip, mean_bound_penalty,
                                         imitation_weight, d_mean.numpy())
    return loss, d_mean, clip_fraction


@numba.njit(cache=True, nogil=True, error_model="numpy")
def normalised_advantages(advantages: np.ndarray) -> np.ndarray:
    """(A - mean) / (std + 1e-8) over one minibatch (std with Bessel's correction, as torch.std_mean; SB3's
    normalize_advantage); a minibatch of one is left as it is."""
    count = advantages.shape[0]
    result = advantages.copy()
    if count < 2:
        return result
    mean = np.mean(advantages)
    spread = np.sqrt(np.sum((advantages - mean) ** 2) / (count - 1))
    for c in range(count):
        result[c] = (advantages[c] - mean) / (spread + 1e-8)
    return result


@numba.njit(cache=True, nogil=True, error_model="numpy")
def actor_epochs(flat, grad, exp_avg, exp_avg_sq, step, sizes, observations, actions, log_probs, advantages, greedy,
                 orders, batch_size, std, clip, mean_bound_penalty, imitation_weight, lr, beta1, beta2, eps,
                 max_grad_norm, train):
    """The actor's epochs (Algorithm 2, steps 4-6): for each order (a permutation of the horizon) its minibatches
    of ``batch_size`` rows, each with its advantages normalised (``normalised_advantages``), one ``actor_gradient``
    and (if ``train``) one ``adam_step``; the means of (loss, clip fraction) over the steps."""
    loss_sum, clip_sum, steps = 0.0, 0.0, 0
    count = orders.shape[1]
    for epoch in range(orders.shape[0]):
        for start in range(0, count, batch_size):
            rows = orders[epoch, start:min(start + batch_size, count)]
            loss, clip_fraction = actor_gradient(flat, grad, sizes, observations[rows], actions[rows], log_probs[rows],
                                                 normalised_advantages(advantages[rows]), greedy[rows], std, clip,
                                                 mean_bound_penalty, imitation_weight)
            loss_sum += loss
            clip_sum += clip_fraction
            steps += 1
            if train:
                adam_step(flat, grad, exp_avg, exp_avg_sq, step, lr, beta1, beta2, eps, max_grad_norm)
    return loss_sum / steps, clip_sum / steps


@numba.njit(cache=True, nogil=True, error_model="numpy")
def value_epochs(flat, grad, exp_avg, exp_avg_sq, step, sizes, observations, returns, orders, batch_size, lr, beta1,
                 beta2, eps, max_grad_norm, train):
    """The PPO critic's epochs: per minibatch (as ``actor_epochs``) one step on 0.5 E[(V(s) - R)^2], R the GAE
    returns (the gradient of the forward pass by ``backward``), then ``adam_step``; the mean value loss."""
    loss_sum, steps = 0.0, 0
    count = orders.shape[1]
    weights, biases = layer_views(flat, sizes)             # views: Adam steps ``flat`` in place under them
    grad_weights, grad_biases = layer_views(grad, sizes)
    for epoch in range(orders.shape[0]):
        for start in range(0, count, batch_size):
            rows = orders[epoch, start:min(start + batch_size, count)]
            value, layer_inputs, pre_activations, slopes = forward(weights, biases, observations[rows], 1)
            error = value - returns[rows]
            loss_sum += 0.5 * np.mean(error * error)
            steps += 1
            backward(weights, layer_inputs, pre_activations, slopes, error / error.shape[0], 1, grad_weights,
                     grad_biases)
            if train:
                adam_step(flat, grad, exp_avg, exp_avg_sq, step, lr, beta1, beta2, eps, max_grad_norm)
    return loss_sum / steps


class PPO(Algorithm):
    """Plain PPO: Gaussian exploration, critic regressed on GAE returns."""

    name = "ppo"

    imitation_weight = 0.0      # HJBPPO's greedy_imitation_weight; plain PPO has no greedy actions

    def actor_epochs(self, samples: RolloutSamples, orders: torch.Tensor, std: float) -> dict[str, float]:
        """The clipped-surrogate steps of every epoch on the actor (Algorithm 2, steps 4-6), one compiled call."""
        net, config, optimizer = self.actor_net, self.config, self.optimizers["actor"]
        parameters, exp_avg, exp_avg_sq, step = optimizer.arrays
        loss, clip_fraction = actor_epochs(
            parameters, net.grad.numpy(), exp_avg, exp_avg_sq, step, net.layer_sizes, samples.observations.numpy(),
            samples.actions.numpy(), samples.log_probs.numpy(), samples.advantages.numpy(), samples.greedy.numpy(),
            orders.numpy(), config.minibatch_size, std, config.clip, config.mean_bound_penalty, self.imitation_weight,
            optimizer.lr, optimizer.betas[0], optimizer.betas[1], optimizer.eps, config.max_grad_norm,
            self.base_rates["actor"] > 0.0)
        return {"policy_loss": loss, "clip_fraction": clip_fraction, "entropy": gaussian_entropy(std)}

    def actor_loss(self, mean: torch.Tensor, batch: RolloutSamples, std: float) -> tuple[float, torch.Tensor, float]:
        """(loss, d loss / d mu, clip fraction) at actor means ``mean``, with this run's options."""
        return actor_loss_and_mean_gradient(mean, batch, std, self.config.clip, self.config.mean_bound_penalty,
                                            self.imitation_weight)

    def critic_epochs(self, samples: RolloutSamples, orders: torch.Tensor) -> dict[str, float]:
        """The value-regression steps of every epoch on the critic, one compiled call (``value_epochs``)."""
        net, config, optimizer = self.critic_net, self.config, self.optimizers["critic"]
        parameters, exp_avg, exp_avg_sq, step = optimizer.arrays
        loss = value_epochs(parameters, net.grad.numpy(), exp_avg, exp_avg_sq, step, net.layer_sizes,
                            samples.observations.numpy(), samples.returns.numpy(), orders.numpy(), config.minibatch_size,
                            optimizer.lr, optimizer.betas[0], optimizer.betas[1], optimizer.eps, config.max_grad_norm,
                            self.base_rates["critic"] > 0.0)
        return {"value_loss": loss}

"""HJB losses for a critic treated as a PINN (paper section 5, eqs. HJBLoss2, HJBInitLoss, HJBNeumannLoss).

Choices where the paper is inconsistent (the findings in docs/findings.md):
- Residual (eq. HJBLoss2): we use the form of Theorem 1 (eq. HJB1), with gamma dt on every
  gradient term: (gamma - 1) V + L + gamma dt [grad_u V . u_dot + grad_w V . (u - w)/R
  + max(0, -grad_w V . B W)]. The paper's eq. HJBLoss2 drops gamma, puts dt on two of the three
  gradient terms only and multiplies the square by dt; that mixes units, so we do not follow it.
- Residual scale: the residual of one step is O((1 - gamma) V), about 1e-2 of the anchor terms,
  so at weight 1 MSE_u and MSE_n dominate J and the critic stays nearly flat. We multiply the
  residual by ``residual_scale`` = 1/dt before squaring (the continuous-time HJB in units of V
  per second); on 300k-step runs this took the HJBPPO actor from worse than sigma = 0 to about
  -2300 on held-out ICs. ``--residual-scale 1`` restores the paper's weighting.
- Physics: u_dot and B W come from packcool_sim.plant.dynamics (+D u_xx, upwind w_x with the
  inlet value), the single source of the plant model.
- Computation: grad V . f and grad_W V . B W are directional derivatives of the critic, computed
  with the critic in one forward pass with tangents, and the loss gradient in closed form (the
  passes of packcool_controller.mlp_math): no double backward through autograd. A training step
  is one call of the compiled kernel ``hjb_step`` (numba: the gather of the minibatch's columns
  of the horizon's stacked observations and tangents, the forward pass, the loss, the backward
  pass; BLAS products, loops for the rest; ``hjb_epochs`` runs an update's steps with Adam in
  one call), in less than half the time of the ~80 small torch operations a step that did the
  same before. In float32 its tanh is a rational function (float32 accuracy, vectorised);
  tests/test_mlp_math.py pins the kernel to autograd in float64 and float32.
- Reward scale: L is the observed step reward times ``reward_scale``, the same scale the critic
  sees in GAE for PPO advantages (one network, one scale).
- Anchor (eqs. HJBInitLoss, HJBNeumannLoss): the paper's state u = 0, w = -R, where u_t = 0
  (h(0) = 1 balances (w - u)/R = -1). It is not an equilibrium of w (w warms at rate 1/R) and its
  true value is slightly below 0, so both terms are soft priors; we keep them at weight 1 as in
  Algorithm 1.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

from packcool_controller.mlp_math import FlatMLP
from packcool_sim.plant import PlantParameters, coolant_direction, dynamics
from packcool_trainer.algorithm import Algorithm, adam_step
from packcool_trainer.mlp_kernels import backward, forward, layer_views
from packcool_trainer.rollout import RolloutSamples


def physics_terms(observation: np.ndarray, params: PlantParameters) -> tuple[np.ndarray, np.ndarray]:
    """(drift, (0, B W)) at observations concat(u, w), no network involved.

    drift = concat(u_dot, w_dot at sigma = 0) and B W the upwind w_x, from plant.dynamics. They do
    not depend on the critic, so the trainer computes them once per horizon, not per minibatch.
    """
    nx = params.nx
    u, w = observation[..., :nx], observation[..., nx:]
    u_dot, w_dot_without_advection = dynamics(u, w, 0.0, params)
    drift = np.concatenate([u_dot, w_dot_without_advection], axis=-1)
    return drift, coolant_direction(w, params)


def anchor_state(params: PlantParameters, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """The paper's anchor state u = 0, w = -R as one observation row."""
    return torch.cat([torch.zeros(params.nx, dtype=dtype),
                      torch.full((params.nx,), params.equilibrium_coolant_temperature, dtype=dtype)])[None]


class HJBLoss:
    """J = MSE_f + MSE_u + MSE_n (eqs. HJBLoss2, HJBInitLoss, HJBNeumannLoss) and its gradient.

    The residual per sample is Theorem 1 with the sup over sigma solved in closed form:
    (gamma - 1) V + L + gamma dt [grad V . drift + max(0, -grad_W V . B W)], where grad V . drift
    and grad_W V . B W are the critic's directional derivatives along the two tangents.
    The anchor row rides in the same pass: MSE_n = |grad V(anchor)|^2 has the parameter gradient
    of grad V . c with c = 2 grad V(anchor) held fixed, a directional derivative along c.
    One minibatch is one call of the compiled kernel ``hjb_step`` (see the module's notes).
    """

    def __init__(self, params: PlantParameters, gamma: float, residual_scale: float,
                 return_weight: float = 0.0, dtype: torch.dtype = torch.float64) -> None:
        self.params, self.gamma, self.residual_scale, self.return_weight = params, gamma, residual_scale, return_weight
        self.anchor = anchor_state(params, dtype)

    def anchor_input(self, critic: FlatMLP) -> torch.Tensor:
        """The anchor observation (D,) in the critic's input units (the last column of the stacked inputs)."""
        return critic.normalise(self.anchor)[0][0]

    def stack(self, critic: FlatMLP, observations: torch.Tensor, tangents: torch.Tensor, normalised: bool = False
              ) -> torch.Tensor:
        """``stacked``'s inputs (3, M + 1, D) for observations (M, D) and tangents (M, 2, D) = (drift, (0, B W))."""
        observations, tangents = (observations, tangents) if normalised else critic.normalise(observations, tangents)
        inputs = torch.cat([observations[None], tangents.transpose(0, 1)])
        block = torch.cat([inputs, torch.zeros(3, 1, inputs.shape[-1], dtype=inputs.dtype)], dim=1)
        block[0, -1] = self.anchor_input(critic)
        return block

    def __call__(self, critic: FlatMLP, observations: torch.Tensor, scaled_rewards: torch.Tensor,
                 tangents: torch.Tensor, returns: torch.Tensor | None = None, normalised: bool = False
                 ) -> tuple[dict[str, float], torch.Tensor]:
        """(losses, d J / d parameters) on a minibatch; tangents (M, 2, 2 nx) are (drift, (0, B W)).

        With ``normalised`` the observations and tangents are in the critic's input units already.
        """
        inputs = self.stack(critic, observations, tangents, normalised)
        columns = torch.arange(inputs.shape[1] - 1)
        return self.stacked(critic, inputs, columns, scaled_rewards, returns)

    def stacked(self, critic: FlatMLP, inputs: torch.Tensor, columns: torch.Tensor, scaled_rewards: torch.Tensor,
                returns: torch.Tensor | None = None, gradient: bool = True) -> tuple[dict[str, float], torch.Tensor | None]:
        """(losses, d J / d parameters into ``critic.grad``) for the samples ``columns`` of stacked inputs
        (3, N + 1, D) in input units with the anchor in the last column (``stack``, or a horizon's
        ``critic_inputs``); rewards and returns are the minibatch's. Without ``gradient`` (a frozen
        critic) only the losses, for the logs."""
        returns = scaled_rewards if returns is None or self.return_weight == 0.0 else returns
        total, mse_f, mse_u, mse_n, residual = hjb_step(
            critic.flat.numpy(), critic.grad.numpy(), critic.layer_sizes, inputs.numpy(), columns.numpy(),
            scaled_rewards.numpy(), returns.numpy(), critic.scale_squared.numpy(), self.gamma, self.params.dt,
            self.residual_scale, self.return_weight, gradient)
        losses = {"total": total, "mse_f": mse_f, "mse_u": mse_u, "mse_n": mse_n, "hjb_residual_mean_abs": residual}
        return losses, (critic.grad if gradient else None)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def hjb_step(flat, grad, sizes, inputs, columns, rewards, returns, scale_squared, gamma, dt, residual_scale,
             return_weight, with_gradient):
    """One minibatch of the HJB loss: (J, MSE_f, MSE_u, MSE_n, mean |residual|), d J / d parameters into grad.

    inputs (3, N + 1, D): observations, drift and (0, B W) in input units, the anchor in column N;
    the minibatch is ``columns`` plus the anchor. ``HJBLoss``'s chain rule between the compiled
    passes of mlp_kernels (tests/test_mlp_math.py pins it to autograd), one call a step.
    """
    depth, width = inputs.shape[0], inputs.shape[2]
    batch, anchor_column = columns.shape[0], inputs.shape[1] - 1
    cols = batch + 1
    weights, biases = layer_views(flat, sizes)
    # the minibatch block (depth x (batch + 1), D): rows k cols + c, the anchor last in each depth (element loops:
    # 2.4x faster than row assignments, which make a view per row)
    hidden = np.empty((depth * cols, width), flat.dtype)
    for k in range(depth):
        for c in range(cols):
            column = columns[c] if c < batch else anchor_column
            for d in range(width):
                hidden[k * cols + c, d] = inputs[k, column, d]
    # c = 2 grad_x V(anchor) in input units (grad_x = grad_z / scale, a tangent is m / scale): the
    # anchor's first tangent, from a values-only pass at the anchor and its reverse pass to the input
    _, _, _, anchor_slopes = forward(weights, biases, hidden[batch:batch + 1], 1)
    anchor_gradient = weights[-1][0].copy()
    for layer in range(len(weights) - 2, -1, -1):
        anchor_gradient = (anchor_gradient * anchor_slopes[layer][0]) @ weights[layer]
    for d in range(width):
        hidden[cols + batch, d] = 2.0 * anchor_gradient[d] / scale_squared[d]
    out, layer_inputs, pre_activations, slopes = forward(weights, biases, hidden, depth)
    # the loss and its derivative with respect to (V, grad V . drift, switch) of each column
    d_out = np.zeros(depth * cols, flat.dtype)
    scale2 = residual_scale * residual_scale
    squares, magnitudes = 0.0, 0.0
    for c in range(batch):
        value, drift_term, switch = out[c], out[cols + c], out[2 * cols + c]
        cooling = max(-switch, 0.0)                                   # sup over sigma in [0, 1]
        residual = rewards[c] + (gamma - 1.0) * value + gamma * dt * (drift_term + cooling)
        squares += residual * residual
        magnitudes += abs(residual)
        d_residual = residual * (2.0 * scale2 / batch)
        d_value = d_residual * (gamma - 1.0)
        if return_weight > 0.0:                                       # optional regression on the GAE returns
            d_value += (value - returns[c]) * (return_weight / batch)
        d_out[c] = d_value
        d_out[cols + c] = d_residual * gamma * dt
        d_out[2 * cols + c] = -d_residual * gamma * dt if cooling > 0.0 else 0.0
    # anchor: MSE_u = V^2 -> 2 V; MSE_n = (grad V . c) / 2 with c = 2 grad V -> 1 on the first tangent
    anchor_value, anchor_slope = out[batch], out[cols + batch]
    d_out[batch] = 2.0 * anchor_value
    d_out[cols + batch] = 1.0
    if with_gradient:
        grad_weights, grad_biases = layer_views(grad, sizes)
        backward(weights, layer_inputs, pre_activations, slopes, d_out, depth, grad_weights, grad_biases)
    mse_f, mse_u, mse_n = scale2 * squares / batch, anchor_value * anchor_value, 0.5 * anchor_slope
    return float(mse_f + mse_u + mse_n), float(mse_f), float(mse_u), float(mse_n), float(magnitudes / batch)


class HJBCriticMixin:
    """The critic step shared by HJB value iteration and HJBPPO (Algorithm 1 steps 3-4, Algorithm 2 steps 7-8)."""

    def minibatch_anchor(self: Algorithm) -> torch.Tensor:
        return self.hjb_loss.anchor_input(self.critic_net)

    def critic_epochs(self: Algorithm, samples: RolloutSamples, orders: torch.Tensor) -> dict[str, float]:
        """Algorithm 1 steps 3-4 / Algorithm 2 steps 7-8 for every epoch's order: per minibatch, J and its
        gradient (``hjb_step``), then the clipped Adam step (``adam_step``), all in one compiled call;
        a frozen critic (learning rate 0) only computes J for the logs. Mean diagnostics."""
        optimizer = self.optimizers["critic"]
        parameters, exp_avg, exp_avg_sq, step = optimizer.arrays
        net, loss = self.critic_net, self.hjb_loss
        returns = samples.returns if samples.returns is not None else samples.rewards
        means = hjb_epochs(parameters, net.grad.numpy(), exp_avg, exp_avg_sq, step, net.layer_sizes,
                           samples.critic_inputs.numpy(), orders.numpy(), samples.rewards.numpy(), returns.numpy(),
                           net.scale_squared.numpy(), loss.gamma, loss.params.dt, loss.residual_scale,
                           loss.return_weight, self.config.minibatch_size, optimizer.lr, optimizer.betas[0],
                           optimizer.betas[1], optimizer.eps, self.config.max_grad_norm,
                           self.base_rates["critic"] > 0.0)
        return dict(zip(("value_loss", "mse_f", "mse_u", "mse_n", "hjb_residual_mean_abs"), map(float, means)))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def hjb_epochs(flat, grad, exp_avg, exp_avg_sq, step, sizes, inputs, orders, rewards, returns, scale_squared, gamma,
               dt, residual_scale, return_weight, batch_size, lr, beta1, beta2, eps, max_grad_norm, train):
    """The HJB critic's epochs: for each order (a permutation of the horizon) its minibatches of
    ``batch_size`` columns, each one ``hjb_step`` and (if ``train``) one ``adam_step``; the means of
    (J, MSE_f, MSE_u, MSE_n, mean |residual|) over the steps."""
    total = np.zeros(5)
    steps = 0
    count = orders.shape[1]
    for epoch in range(orders.shape[0]):
        for start in range(0, count, batch_size):
            columns = orders[epoch, start:min(start + batch_size, count)]
            j, mse_f, mse_u, mse_n, residual = hjb_step(flat, grad, sizes, inputs, columns, rewards[columns],
                                                         returns[columns], scale_squared, gamma, dt, residual_scale,
                                                         return_weight, train)
            total += np.array((j, mse_f, mse_u, mse_n, residual))
            steps += 1
            if train:
                adam_step(flat, grad, exp_avg, exp_avg_sq, step, lr, beta1, beta2, eps, max_grad_norm)
    return total / steps

"""HJB losses for a critic treated as a PINN (paper section 5, eqs. HJBLoss2, HJBInitLoss, HJBNeumannLoss).

Choices where the paper is inconsistent (also listed in the README):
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
  with the critic in one forward pass with tangents, and the loss gradient in closed form
  (packcool_controller.mlp_math): no double backward through autograd. Minibatches arrive with
  observations, tangents and the anchor row stacked (rollout.minibatches), one block per pass.
- Reward scale: L is the observed step reward times ``reward_scale``, the same scale the critic
  sees in GAE for PPO advantages (one network, one scale).
- Anchor (eqs. HJBInitLoss, HJBNeumannLoss): the paper's state u = 0, w = -R, where u_t = 0
  (h(0) = 1 balances (w - u)/R = -1). It is not an equilibrium of w (w warms at rate 1/R) and its
  true value is slightly below 0, so both terms are soft priors; we keep them at weight 1 as in
  Algorithm 1.
"""

from __future__ import annotations

import numpy as np
import torch

from packcool_controller.mlp_math import FlatMLP
from packcool_sim.plant import PlantParameters, coolant_gradient, dynamics
from packcool_trainer.algorithm import Algorithm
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


def coolant_direction(w, params: PlantParameters):
    """(0, B W): the direction in (u, w) along which grad V gives the switching function grad_W V . B W."""
    slope = coolant_gradient(w, params)
    if isinstance(slope, torch.Tensor):
        return torch.cat([torch.zeros_like(slope), slope], dim=-1)
    return np.concatenate([np.zeros_like(slope), slope], axis=-1)


def anchor_state(params: PlantParameters, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """The paper's anchor state u = 0, w = -R as one observation row."""
    return torch.cat([torch.zeros(params.nx, dtype=dtype),
                      torch.full((params.nx,), params.equilibrium_coolant_temperature, dtype=dtype)])[None]


def greedy_actions(critic: FlatMLP, observation: torch.Tensor, params: PlantParameters,
                   inputs: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(V, a) with the greedy action a = +1 where grad_W V . B W < 0, else -1 (eq. OptimalControlExperiment).

    ``inputs``: the observations already in the critic's input units (collection shares them with the actor).
    """
    nx = params.nx
    direction = coolant_direction(observation[..., nx:], params) / critic.scale
    if inputs is None:
        inputs = critic.normalise(observation)[0]
    value, switch, _ = critic.forward(inputs, direction[None], normalised=True)
    return value, torch.where(switch[0] < 0.0, 1.0, -1.0).to(observation.dtype)


class HJBLoss:
    """J = MSE_f + MSE_u + MSE_n (eqs. HJBLoss2, HJBInitLoss, HJBNeumannLoss) and its gradient.

    The residual per sample is Theorem 1 with the sup over sigma solved in closed form:
    (gamma - 1) V + L + gamma dt [grad V . drift + max(0, -grad_W V . B W)], where grad V . drift
    and grad_W V . B W are the critic's directional derivatives along the two tangents.
    The anchor row rides in the same pass: MSE_n = |grad V(anchor)|^2 has the parameter gradient
    of grad V . c with c = 2 grad V(anchor) held fixed, a directional derivative along c.
    """

    def __init__(self, params: PlantParameters, gamma: float, residual_scale: float,
                 return_weight: float = 0.0, dtype: torch.dtype = torch.float64) -> None:
        self.params, self.gamma, self.residual_scale, self.return_weight = params, gamma, residual_scale, return_weight
        self.anchor = anchor_state(params, dtype)
        # d J / d (V, grad V . c, switch) at the anchor row = (2 V, 1, 0) = offset + scale * outputs
        self._anchor_offset = torch.tensor([0.0, 1.0, 0.0], dtype=dtype)
        self._anchor_scale = torch.tensor([2.0, 0.0, 0.0], dtype=dtype)

    def anchor_input(self, critic: FlatMLP) -> torch.Tensor:
        """The anchor observation (D,) in the critic's input units (the last row of every minibatch)."""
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
                 ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """(losses, d J / d parameters) on a minibatch; tangents (M, 2, 2 nx) are (drift, (0, B W)).

        With ``normalised`` the observations and tangents are in the critic's input units already.
        """
        return self.stacked(critic, self.stack(critic, observations, tangents, normalised), scaled_rewards, returns)

    def stacked(self, critic: FlatMLP, inputs: torch.Tensor, scaled_rewards: torch.Tensor,
                returns: torch.Tensor | None = None, gradient: bool = True
                ) -> tuple[dict[str, torch.Tensor], torch.Tensor | None]:
        """(losses, d J / d parameters) for stacked inputs (3, M + 1, D) in input units, the anchor last
        (``stack``, or the trainer's minibatches); the anchor's first tangent is set here. Without
        ``gradient`` (a frozen critic) only the losses, for the logs."""
        batch = inputs.shape[1] - 1
        _, anchor_gradient = critic.input_gradient(inputs[0, batch:], normalised=True)
        # c = 2 grad_x V(anchor) in input units: grad_x = grad_z / scale and tangents are m / scale
        torch.div(anchor_gradient, critic.scale_squared, out=inputs[1, batch:]).mul_(2.0)
        outputs, cache = critic.forward_stacked(inputs)          # V, grad V . drift, grad_W V . B W
        (value, drift_term, switch), anchor = outputs[:, :batch].unbind(), outputs[:, batch]
        cooling = torch.relu(-switch)                                         # sup over sigma in [0, 1]
        hamiltonian = drift_term + cooling
        residual = torch.add(scaled_rewards, value, alpha=self.gamma - 1.0).add_(hamiltonian,
                                                                                 alpha=self.gamma * self.params.dt)
        scale2 = self.residual_scale ** 2
        d_residual = residual * (2.0 * scale2 / batch)                        # chain rule to V and the derivatives
        d_outputs = torch.empty_like(outputs)
        (d_value, d_drift_term, d_switch), d_anchor = d_outputs[:, :batch].unbind(), d_outputs[:, batch]
        torch.mul(d_residual, self.gamma - 1.0, out=d_value)
        if self.return_weight > 0.0 and returns is not None:   # optional regression on the GAE returns
            d_value.add_(value - returns, alpha=self.return_weight / batch)
        torch.mul(d_residual, self.gamma * self.params.dt, out=d_drift_term)
        torch.mul(d_drift_term, torch.sign(cooling), out=d_switch).neg_()
        # anchor: MSE_u = V^2 -> 2 V; MSE_n = (grad V . c) / 2 with c = 2 grad V -> 1 on the first tangent
        torch.addcmul(self._anchor_offset, anchor, self._anchor_scale, out=d_anchor)
        mse_f = scale2 * residual.square().mean()
        mse_u, mse_n = anchor[0].square(), 0.5 * anchor[1]
        losses = {"total": mse_f + mse_u + mse_n, "mse_f": mse_f, "mse_u": mse_u, "mse_n": mse_n,
                  "hjb_residual": residual.abs().mean()}
        return losses, (critic.backward_stacked(cache, d_outputs) if gradient else None)


class HJBCriticMixin:
    """The critic step shared by HJB value iteration and HJBPPO (Algorithm 1 steps 3-4, Algorithm 2 steps 7-8)."""

    def minibatch_anchor(self: Algorithm) -> torch.Tensor:
        return self.hjb_loss.anchor_input(self.critic_net)

    def critic_step(self: Algorithm, batch: RolloutSamples) -> dict[str, torch.Tensor]:
        frozen = self.base_rates["critic"] == 0.0
        losses, grad = self.hjb_loss.stacked(self.critic_net, batch.critic_inputs, batch.rewards, batch.returns,
                                             gradient=not frozen)
        if not frozen:
            self.optimise("critic", grad)
        return {"value_loss": losses["total"], "mse_f": losses["mse_f"], "mse_u": losses["mse_u"],
                "mse_n": losses["mse_n"], "hjb_residual": losses["hjb_residual"]}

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
  (packcool_controller.mlp_math): no double backward through autograd.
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


def greedy_actions(critic: FlatMLP, observation: torch.Tensor, params: PlantParameters
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """(V, a) with the greedy action a = +1 where grad_W V . B W < 0, else -1 (eq. OptimalControlExperiment)."""
    nx = params.nx
    direction = coolant_direction(observation[..., nx:], params)
    value, switch, _ = critic.forward(observation, direction[None])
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

    def __call__(self, critic: FlatMLP, observations: torch.Tensor, scaled_rewards: torch.Tensor,
                 tangents: torch.Tensor, returns: torch.Tensor | None = None, normalised: bool = False
                 ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """(losses, d J / d parameters) on a minibatch; tangents (M, 2, 2 nx) are (drift, (0, B W)).

        With ``normalised`` the observations and tangents are in the critic's input units already.
        """
        batch = observations.shape[0]
        _, anchor_gradient = critic.input_gradient(self.anchor)
        anchor, anchor_tangents = critic.normalise(self.anchor, torch.stack([2.0 * anchor_gradient,
                                                                             torch.zeros_like(anchor_gradient)]))
        if not normalised:
            observations, tangents = critic.normalise(observations, tangents)
        inputs = torch.cat([observations, anchor])
        directions = torch.cat([tangents.transpose(0, 1), anchor_tangents], dim=1)
        value, derivatives, cache = critic.forward(inputs, directions, normalised=True)
        value_batch, drift_term, switch = value[:batch], derivatives[0, :batch], derivatives[1, :batch]
        hamiltonian = drift_term + torch.relu(-switch)                        # sup over sigma in [0, 1]
        residual = (self.gamma - 1.0) * value_batch + scaled_rewards + self.gamma * self.params.dt * hamiltonian
        scale2 = self.residual_scale ** 2
        mse_f = scale2 * residual.square().mean()
        mse_u = value[batch].square()
        mse_n = 0.5 * derivatives[0, batch]                                  # grad V . 2 grad V / 2
        d_residual = 2.0 * scale2 * residual / batch                          # chain rule to V and the derivatives
        d_hamiltonian = self.gamma * self.params.dt * d_residual
        d_batch = (self.gamma - 1.0) * d_residual
        if self.return_weight > 0.0 and returns is not None:   # optional regression on the GAE returns
            d_batch = d_batch + self.return_weight * (value_batch - returns) / batch
        d_value = torch.cat([d_batch, (2.0 * value[batch])[None]])
        one = torch.ones(1, dtype=value.dtype)
        d_derivatives = torch.stack([torch.cat([d_hamiltonian, one]),
                                     torch.cat([-d_hamiltonian * (switch < 0.0), 0.0 * one])])
        losses = {"total": mse_f + mse_u + mse_n, "mse_f": mse_f, "mse_u": mse_u, "mse_n": mse_n,
                  "hjb_residual": residual.abs().mean()}
        return losses, critic.backward(cache, d_value, d_derivatives)


class HJBCriticMixin:
    """The critic step shared by HJB value iteration and HJBPPO (Algorithm 1 steps 3-4, Algorithm 2 steps 7-8)."""

    def hjb_critic_step(self: Algorithm, batch: RolloutSamples) -> dict[str, torch.Tensor]:
        losses, grad = self.hjb_loss(self.critic_net, batch.observations, batch.rewards, batch.tangents,
                                     batch.returns, normalised=True)
        self.optimise("critic", grad)
        return {"value_loss": losses["total"], "mse_f": losses["mse_f"], "mse_u": losses["mse_u"],
                "mse_n": losses["mse_n"], "hjb_residual": losses["hjb_residual"]}

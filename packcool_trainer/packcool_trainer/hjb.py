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
- Reward scale: L is the observed step reward times ``reward_scale``, the same scale the critic
  sees in GAE for PPO advantages (one network, one scale).
- Anchor (eqs. HJBInitLoss, HJBNeumannLoss): the paper's state u = 0, w = -R, where u_t = 0
  (h(0) = 1 balances (w - u)/R = -1). It is not an equilibrium of w (w warms at rate 1/R) and its
  true value is slightly below 0, so both terms are soft priors; we keep them at weight 1 as in
  Algorithm 1.
"""

from __future__ import annotations

import torch

from packcool_controller.networks import Critic
from packcool_sim.plant import PlantParameters, coolant_gradient, dynamics


def physics_terms(observation, params: PlantParameters):
    """(drift, B W) of the plant at observations concat(u, w): numpy or torch, no network involved.

    drift = concat(u_dot, w_dot at sigma = 0) and B W the upwind w_x, from plant.dynamics. They do
    not depend on the critic, so the trainer computes them once per horizon, not per minibatch.
    """
    nx = params.nx
    u, w = observation[..., :nx], observation[..., nx:]
    u_dot, w_dot_without_advection = dynamics(u, w, 0.0, params)
    _, cat = _concatenate(observation)
    return cat([u_dot, w_dot_without_advection]), coolant_gradient(w, params)


def _concatenate(array):
    import numpy as np

    if isinstance(array, torch.Tensor):
        return torch, lambda parts: torch.cat(parts, dim=-1)
    return np, lambda parts: np.concatenate(parts, axis=-1)


def anchor_state(params: PlantParameters, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """The paper's anchor state u = 0, w = -R as one observation row."""
    return torch.cat([torch.zeros(params.nx, dtype=dtype),
                      torch.full((params.nx,), params.equilibrium_coolant_temperature, dtype=dtype)])[None]


def hjb_losses(critic: Critic, observation: torch.Tensor, scaled_reward: torch.Tensor,
               params: PlantParameters, gamma: float, drift: torch.Tensor | None = None,
               coolant_slope: torch.Tensor | None = None, residual_scale: float = 1.0) -> dict[str, torch.Tensor]:
    """MSE_f (eq. HJBLoss2), MSE_u (eq. HJBInitLoss), MSE_n (eq. HJBNeumannLoss) and their sum.

    The residual per sample is Theorem 1 with the sup over sigma solved in closed form:
    (gamma - 1) V + L + gamma dt [grad V . drift + max(0, -grad_W V . B W)].
    The anchor row is appended to the batch so that one forward and one gradient pass serve both.
    """
    nx = params.nx
    if drift is None or coolant_slope is None:
        drift, coolant_slope = physics_terms(observation.detach(), params)
    batch = observation.shape[0]
    inputs = torch.cat([observation.detach(), anchor_state(params, observation.dtype)]).requires_grad_(True)
    value = critic(inputs)
    (gradient,) = torch.autograd.grad(value.sum(), inputs, create_graph=True)
    value_batch, gradient_batch = value[:batch], gradient[:batch]
    switch = (gradient_batch[:, nx:] * coolant_slope).sum(dim=-1)          # grad_W V . B W
    hamiltonian = (gradient_batch * drift).sum(dim=-1) + torch.relu(-switch)   # sup over sigma in [0, 1]
    residual = (gamma - 1.0) * value_batch + scaled_reward + gamma * params.dt * hamiltonian
    mse_f = (residual_scale * residual).square().mean()
    mse_u = value[batch:].square().mean()
    mse_n = gradient[batch:].square().sum()
    return {"total": mse_f + mse_u + mse_n, "mse_f": mse_f, "mse_u": mse_u, "mse_n": mse_n,
            "residual": residual.detach()}

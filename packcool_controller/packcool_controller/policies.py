"""Controllers: a batch of plant states (u, w) -> coolant speed sigma in [0, 1].

One interface for every controller: ``policy.reset(batch_size)`` at the start of episodes, then
``policy(u, w) -> sigma`` once per step (u, w of shape (B, nx)). No ROS import.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from packcool_controller.checkpoint import Checkpoint, CheckpointError, load_checkpoint, pretrained_path
from packcool_controller.networks import Critic
from packcool_sim.plant import PlantParameters, coolant_gradient

POLICY_NAMES = ("hjbppo", "hjb-greedy", "ppo", "hjb-vi", "constant", "pi", "bang-bang", "mpc")


class Policy(Protocol):
    name: str

    def reset(self, batch_size: int) -> None: ...

    def __call__(self, u: np.ndarray, w: np.ndarray) -> np.ndarray: ...


class ConstantPolicy:
    """sigma = constant."""

    def __init__(self, sigma: float = 0.18) -> None:
        if not (0.0 <= sigma <= 1.0):
            raise ValueError(f"constant sigma must lie in [0, 1], got {sigma}")
        self.name, self.sigma = "constant", float(sigma)

    def reset(self, batch_size: int) -> None:
        pass

    def __call__(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        return np.full(np.shape(u)[0], self.sigma)


class BangBangPolicy:
    """sigma = 1 when the mean pack temperature is above zero, else 0."""

    name = "bang-bang"

    def reset(self, batch_size: int) -> None:
        pass

    def __call__(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        return (np.mean(u, axis=-1) > 0.0).astype(np.float64)


class PIPolicy:
    """sigma = clip(0.5 + kp m + ki I, 0, 1), m = mean(u), I = integral of m dt.

    Anti-windup by conditional integration: each step tentatively adds m dt to I and keeps the
    addition only if the unclipped output is not saturated in the direction of m.
    """

    name = "pi"

    def __init__(self, dt: float, kp: float = 1.0, ki: float = 10.0) -> None:
        self.dt, self.kp, self.ki = float(dt), float(kp), float(ki)
        self.integral = np.zeros(1)

    def reset(self, batch_size: int) -> None:
        self.integral = np.zeros(batch_size)

    def __call__(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        m = np.mean(u, axis=-1)
        if self.integral.shape != m.shape:
            self.reset(m.shape[0])
        tentative = self.integral + m * self.dt
        raw = 0.5 + self.kp * m + self.ki * tentative
        saturated = ((raw > 1.0) & (m > 0.0)) | ((raw < 0.0) & (m < 0.0))
        self.integral = np.where(saturated, self.integral, tentative)
        return np.clip(0.5 + self.kp * m + self.ki * self.integral, 0.0, 1.0)


def resampling_matrix(source_x: np.ndarray, target_x: np.ndarray) -> np.ndarray:
    """M with M @ f(source_x) = linear interpolation of f at target_x (np.interp: held constant
    beyond the source's ends). A state on another grid is mapped to the policy's grid by u @ M.T;
    every policy, hjb-greedy included, then works on its own grid only (grad_W V and w_x alike)."""
    return np.stack([np.interp(target_x, source_x, column) for column in np.eye(len(source_x))], axis=1)


def switching_function(critic: Critic, observation: torch.Tensor, params: PlantParameters,
                       create_graph: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """(V, grad_W V . B W) at a batch of observations concat(u, w); the greedy law's sign.

    grad is taken with respect to the raw w entries (the critic normalises inside), and B W is
    the same upwind w_x the plant's semi-discrete dynamics use, on the same grid.
    """
    nx = params.nx
    if not observation.requires_grad:
        observation = observation.detach().requires_grad_(True)
    value = critic(observation)
    (gradient,) = torch.autograd.grad(value.sum(), observation, create_graph=create_graph)
    w = observation[..., nx:]
    return value, (gradient[..., nx:] * coolant_gradient(w, params)).sum(dim=-1)


def greedy_sigma(critic: Critic, observation: torch.Tensor, params: PlantParameters) -> torch.Tensor:
    """The paper's optimal controller (corollary OptimalController): sigma = 1 where grad_W V . B W < 0."""
    _, switch = switching_function(critic, observation, params)
    return (switch < 0.0).to(observation.dtype)


class ActorPolicy:
    """Deterministic mean of a trained actor (PPO or HJBPPO): sigma = (mu + 1)/2."""

    def __init__(self, checkpoint: Checkpoint, name: str) -> None:
        if checkpoint.actor is None:
            raise CheckpointError(f"{checkpoint.path}: {checkpoint.algorithm} checkpoint has no actor")
        self.name, self.checkpoint, self.actor = name, checkpoint, checkpoint.actor

    def reset(self, batch_size: int) -> None:
        pass

    @torch.no_grad()
    def __call__(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        observation = torch.from_numpy(np.concatenate([u, w], axis=-1))
        mean = self.actor(observation).squeeze(-1).numpy()
        return np.clip((mean + 1.0) / 2.0, 0.0, 1.0)


class HJBGreedyPolicy:
    """sigma = 1 where grad_W V . B W < 0 else 0, V a trained critic (paper eq. OptimalControlExperiment)."""

    def __init__(self, checkpoint: Checkpoint, name: str = "hjb-greedy") -> None:
        self.name, self.checkpoint, self.critic = name, checkpoint, checkpoint.critic

    def reset(self, batch_size: int) -> None:
        pass

    def __call__(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        observation = torch.from_numpy(np.concatenate([u, w], axis=-1))
        return greedy_sigma(self.critic, observation, self.checkpoint.plant).detach().numpy()


class ResampledPolicy:
    """A policy for one grid applied to states on another (see ``resampling_matrix``)."""

    def __init__(self, policy: Policy, source_x: np.ndarray, target_x: np.ndarray) -> None:
        self.policy, self.name = policy, getattr(policy, "name", "policy")
        self.matrix = resampling_matrix(np.asarray(source_x, dtype=np.float64), np.asarray(target_x, dtype=np.float64))

    def reset(self, batch_size: int) -> None:
        self.policy.reset(batch_size)

    def __call__(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        return self.policy(u @ self.matrix.T, w @ self.matrix.T)


def make_policy(name: str, params: PlantParameters, checkpoint: str | Path | None = None,
                constant_sigma: float = 0.18, kp: float = 1.0, ki: float = 10.0,
                mpc_options: dict | None = None) -> Policy:
    """Build a controller by name; learned ones load ``checkpoint`` or the shipped one; mpc takes
    MPCPolicy's keyword arguments (horizon, replan_interval, ...) from ``mpc_options``."""
    if name == "constant":
        return ConstantPolicy(constant_sigma)
    if name == "pi":
        return PIPolicy(params.dt, kp=kp, ki=ki)
    if name == "bang-bang":
        return BangBangPolicy()
    if name == "mpc":
        from packcool_controller.mpc import MPCPolicy

        return MPCPolicy(params, **(mpc_options or {}))
    if name in ("hjbppo", "ppo", "hjb-vi", "hjb-greedy"):
        loaded = load_checkpoint(checkpoint if checkpoint is not None else pretrained_path(name))
        if name == "hjb-greedy" or (name == "hjb-vi" and loaded.actor is None):
            return HJBGreedyPolicy(loaded, name)
        return ActorPolicy(loaded, name)
    raise ValueError(f"unknown policy {name!r}; choose from {', '.join(POLICY_NAMES)}")

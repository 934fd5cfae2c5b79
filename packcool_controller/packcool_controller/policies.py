"""Controllers: a batch of plant states (u, w) -> coolant speed sigma in [0, 1].

One interface for every controller: ``policy.reset(batch_size)`` at the start of episodes, then
``policy(u, w) -> sigma`` once per step (u, w of shape (B, nx) on the controlled plant's nodes).
``make_policy(name, plant, ...)`` builds one for the plant it controls; learned policies map that
plant's states onto their checkpoint's grid themselves. No ROS import.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from packcool_controller.checkpoint import (
    POLICY_ALGORITHMS,
    Checkpoint,
    CheckpointError,
    check_algorithm,
    load_for_policy,
)
from packcool_controller.names import POLICY_NAMES
from packcool_controller.networks import Critic
from packcool_sim.plant import PlantParameters, coolant_gradient


class Policy(Protocol):
    """A controller; may carry ``adaptation``, one line on how it handles a plant other than its
    checkpoint's (the controller node's mismatch warning quotes it)."""

    name: str

    def reset(self, batch_size: int) -> None: ...

    def __call__(self, u: np.ndarray, w: np.ndarray) -> np.ndarray: ...


class ConstantPolicy:
    """sigma = constant."""

    def __init__(self, sigma: float = 0.18) -> None:
        if not (0.0 <= sigma <= 1.0):
            raise ValueError(f"constant sigma must lie in [0, 1], got {sigma}")
        self.name, self.sigma = "constant", float(sigma)
        self.adaptation = "needs nothing of the plant"

    def reset(self, batch_size: int) -> None:
        pass

    def __call__(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        return np.full(np.shape(u)[0], self.sigma)


class BangBangPolicy:
    """sigma = 1 when the mean pack temperature is above zero, else 0."""

    name = "bang-bang"
    adaptation = "needs nothing of the plant"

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
        self.adaptation = f"integrates with the plant's dt = {self.dt:g} s"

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
    beyond the source's ends). A state on the plant's nodes maps to a checkpoint's grid by u @ M.T."""
    return np.stack([np.interp(target_x, source_x, column) for column in np.eye(len(source_x))], axis=1)


def grid_map(source_x: np.ndarray, target_x: np.ndarray) -> torch.Tensor | None:
    """The resampling matrix from source_x to target_x as a tensor, or None where the grids are the same."""
    source_x, target_x = np.asarray(source_x, dtype=np.float64), np.asarray(target_x, dtype=np.float64)
    if source_x.shape == target_x.shape and np.allclose(source_x, target_x, rtol=0.0, atol=1e-12):
        return None
    return torch.from_numpy(resampling_matrix(source_x, target_x))


def switching_function(critic: Critic, observation: torch.Tensor, params: PlantParameters,
                       create_graph: bool = False, resampling: torch.Tensor | None = None
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """(V, grad_W V . B W) at a batch of observations concat(u, w) on params' grid; the greedy law's sign.

    grad is taken with respect to the raw w entries (the critic normalises inside), and B W is the
    upwind w_x with params' inlet U that the plant's semi-discrete dynamics use. With ``resampling``
    (M, params' nodes -> the critic's grid) V is evaluated at (M u, M w) and its gradient pulled back
    to params' nodes by the chain rule: the sign is that of d/dsigma dV/dt on the plant's own dynamics.
    """
    nx = params.nx
    if not observation.requires_grad:
        observation = observation.detach().requires_grad_(True)
    inputs = observation if resampling is None else torch.cat(
        [observation[..., :nx] @ resampling.T, observation[..., nx:] @ resampling.T], dim=-1)
    value = critic(inputs)
    (gradient,) = torch.autograd.grad(value.sum(), observation, create_graph=create_graph)
    w = observation[..., nx:]
    return value, (gradient[..., nx:] * coolant_gradient(w, params)).sum(dim=-1)


def greedy_sigma(critic: Critic, observation: torch.Tensor, params: PlantParameters,
                 resampling: torch.Tensor | None = None) -> torch.Tensor:
    """The paper's optimal controller (corollary OptimalController): sigma = 1 where grad_W V . B W < 0."""
    _, switch = switching_function(critic, observation, params, resampling=resampling)
    return (switch < 0.0).to(observation.dtype)


def _grid_note(matrix: torch.Tensor | None, source_nodes: int, checkpoint: Checkpoint) -> str:
    """How states reach the checkpoint's grid, for the mismatch warning."""
    if matrix is None:
        return f"states on the checkpoint's own {checkpoint.plant.nx} nodes"
    return (f"states resampled from the plant's {source_nodes} nodes to the checkpoint's {checkpoint.plant.nx} "
            f"by linear interpolation")


class ActorPolicy:
    """Deterministic mean of a trained actor (PPO or HJBPPO): sigma = (mu + 1)/2.

    ``grid``: node positions of the states it will get (default: the checkpoint's grid); states on
    other nodes are resampled onto the checkpoint's grid first.
    """

    def __init__(self, checkpoint: Checkpoint, name: str, grid: np.ndarray | None = None) -> None:
        if checkpoint.actor is None:
            raise CheckpointError(f"{checkpoint.path}: {checkpoint.algorithm} checkpoint has no actor")
        self.name, self.checkpoint, self.actor = name, checkpoint, checkpoint.actor
        grid = checkpoint.plant.x if grid is None else np.asarray(grid, dtype=np.float64)
        self.matrix = grid_map(grid, checkpoint.plant.x)
        self.adaptation = f"{_grid_note(self.matrix, len(grid), checkpoint)}; the actor runs as trained"

    def reset(self, batch_size: int) -> None:
        pass

    @torch.no_grad()
    def __call__(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        u, w = torch.from_numpy(np.asarray(u, dtype=np.float64)), torch.from_numpy(np.asarray(w, dtype=np.float64))
        if self.matrix is not None:
            u, w = u @ self.matrix.T, w @ self.matrix.T
        mean = self.actor(torch.cat([u, w], dim=-1)).squeeze(-1).numpy()
        return np.clip((mean + 1.0) / 2.0, 0.0, 1.0)


class HJBGreedyPolicy:
    """sigma = 1 where grad_W V . B W < 0 else 0, V a trained critic (paper eq. OptimalControlExperiment).

    ``plant`` is the controlled plant (default: the checkpoint's) and ``grid`` its node positions
    (default plant.x): B W is that plant's upwind w_x with its inlet U, V the critic on the
    checkpoint's grid at the resampled state (see ``switching_function``).
    """

    def __init__(self, checkpoint: Checkpoint, name: str = "hjb-greedy", plant: PlantParameters | None = None,
                 grid: np.ndarray | None = None) -> None:
        self.name, self.checkpoint, self.critic = name, checkpoint, checkpoint.critic
        self.plant = checkpoint.plant if plant is None else plant
        grid = self.plant.x if grid is None else np.asarray(grid, dtype=np.float64)
        if len(grid) != self.plant.nx:
            raise ValueError(f"grid has {len(grid)} nodes, the plant {self.plant.nx}")
        self.matrix = grid_map(grid, checkpoint.plant.x)
        self.adaptation = (f"{_grid_note(self.matrix, len(grid), checkpoint)} for V; B W is the upwind w_x on the "
                           f"plant's {self.plant.nx} nodes with the plant's inlet U = {self.plant.inlet_temperature:g}")

    def reset(self, batch_size: int) -> None:
        pass

    def __call__(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        observation = torch.from_numpy(np.concatenate([u, w], axis=-1))
        return greedy_sigma(self.critic, observation, self.plant, self.matrix).detach().numpy()


def make_policy(name: str, plant: PlantParameters, checkpoint: str | Path | Checkpoint | None = None, *,
                grid: np.ndarray | None = None, constant_sigma: float = 0.18, kp: float = 1.0,
                ki: float = 10.0, mpc_options: dict | None = None) -> Policy:
    """Build the controller ``name`` for the plant it controls.

    ``plant``: the controlled plant (its nx, dt, D, R, U, k); ``grid``: its states' node positions
    (default plant.x). Learned policies take ``checkpoint`` (a path, a loaded Checkpoint, or None for
    the shipped one), refused when of another algorithm (checkpoint.POLICY_ALGORITHMS), and map the
    plant's states onto the checkpoint's grid themselves; mpc models ``plant`` and takes MPCPolicy's
    keyword arguments (horizon, replan_interval, ...) from ``mpc_options``.
    """
    if checkpoint is not None and name not in POLICY_ALGORITHMS:
        raise ValueError(f"policy {name} takes no checkpoint (the learned policies do: "
                         f"{', '.join(POLICY_ALGORITHMS)})")
    if name == "constant":
        return ConstantPolicy(constant_sigma)
    if name == "pi":
        return PIPolicy(plant.dt, kp=kp, ki=ki)
    if name == "bang-bang":
        return BangBangPolicy()
    if name == "mpc":
        from packcool_controller.mpc import MPCPolicy

        return MPCPolicy(plant, **(mpc_options or {}))
    if name in POLICY_ALGORITHMS:
        if isinstance(checkpoint, Checkpoint):
            loaded = check_algorithm(checkpoint, name)
        else:
            loaded = load_for_policy(checkpoint, name)
        if name == "hjb-greedy" or (name == "hjb-vi" and loaded.actor is None):
            return HJBGreedyPolicy(loaded, name, plant, grid)
        return ActorPolicy(loaded, name, plant.x if grid is None else grid)
    raise ValueError(f"unknown policy {name!r}; choose from {', '.join(POLICY_NAMES)}")


# ------------------------------------------------------------------------------------------------
# The controlled plant as its states describe it
# ------------------------------------------------------------------------------------------------

PARAMETER_LABELS = ("D", "R", "U", "k")


@dataclass(frozen=True)
class ReportedPlant:
    """What a PackState says about its plant: node count, grid, control period, name and [D, R, U, k]
    (empty where they do not apply). The controller builds its policy from this, not from plant.yaml."""

    nx: int
    x0: float
    dx: float
    dt: float
    name: str
    parameters: tuple[float, ...]

    @property
    def grid(self) -> np.ndarray:
        return self.x0 + self.dx * np.arange(self.nx)

    def problem(self) -> str | None:
        """Why these values cannot describe a plant (one line), or None."""
        if self.nx < 3:
            return f"u and w have {self.nx} nodes: need at least 3"
        if not (np.isfinite(self.x0) and np.isfinite(self.dx) and self.dx > 0):
            return f"grid x0 = {self.x0}, dx = {self.dx}: need finite values and dx > 0"
        if not (np.isfinite(self.dt) and self.dt > 0):
            return f"dt = {self.dt}: need a finite control period > 0"
        if len(self.parameters) not in (0, 4) or not np.all(np.isfinite(self.parameters)):
            return f"plant_parameters {list(self.parameters)}: need [D, R, U, k] (finite) or nothing"
        return None

    def parameters_for(self, configured: PlantParameters) -> PlantParameters:
        """``configured`` (the controller's plant.* parameters) with nx, dt and D, R, U, k as reported;
        what states do not carry (heat_generation, inlet) stays configured. No stepper limit applies:
        the controller integrates nothing. Raises PlantConfigError for values no plant can have."""
        values = configured.to_dict() | {"nx": self.nx, "dt": self.dt,
                                         "fourier_modes": min(configured.fourier_modes, self.nx)}
        if self.parameters:
            names = ("diffusion", "resistance", "inlet_temperature", "heat_rate")
            values.update(zip(names, map(float, self.parameters)))
        return PlantParameters.from_dict(values, stepper_limit=False)


def plant_differences(reported: ReportedPlant, other: PlantParameters) -> list[str]:
    """What in ``reported`` differs from ``other`` (grid [0, 1] with other.nx nodes), each 'what reported vs other'."""
    differences = []
    if reported.nx != other.nx or abs(reported.x0) > 1e-12 or abs(reported.dx - other.dx) > 1e-12:
        differences.append(f"grid {reported.nx} nodes from x0 {reported.x0:g} dx {reported.dx:g} vs {other.nx} "
                           f"nodes from 0 dx {other.dx:g}")
    if abs(reported.dt - other.dt) > 1e-12:
        differences.append(f"dt {reported.dt:g} vs {other.dt:g}")
    expected = (other.diffusion, other.resistance, other.inlet_temperature, other.heat_rate)
    for label, seen, value in zip(PARAMETER_LABELS, reported.parameters, expected):
        if not np.isclose(seen, value, rtol=1e-9, atol=1e-12):
            differences.append(f"{label} {seen:g} vs {value:g}")
    return differences


def mismatch_warning(policy: Policy, reported: ReportedPlant, configured: PlantParameters) -> str | None:
    """One line naming how the plant differs from the policy's checkpoint and from the plant.* parameters,
    and what the policy does about it; None when nothing differs."""
    parts = []
    checkpoint = getattr(policy, "checkpoint", None)
    from_checkpoint = plant_differences(reported, checkpoint.plant) if checkpoint is not None else []
    if from_checkpoint:
        parts.append(f"differs from the {checkpoint.algorithm} checkpoint's plant: " + ", ".join(from_checkpoint))
    if differences := plant_differences(reported, configured):
        listed = " in the same way" if differences == from_checkpoint else ": " + ", ".join(differences)
        parts.append(f"differs from the plant.* parameters (plant.yaml or the defaults){listed}; "
                     "the plant's own values are used")
    if not parts:
        return None
    adaptation = getattr(policy, "adaptation", "built for the plant's reported values")
    return f"plant '{reported.name}' " + "; ".join(parts) + f". {policy.name}: {adaptation}"

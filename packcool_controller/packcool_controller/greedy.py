"""The HJB-greedy law, defined once: sigma = 1 where grad_W V . B W < 0, else 0 (paper corollary
OptimalController, eq. OptimalControlExperiment).

The switching function grad_W V . B W is the critic's directional derivative along (0, B W), one
forward pass with a tangent (packcool_controller.mlp_math), B W the plant's own v w_x (upwind, with
its inlet U: packcool_sim.plant.coolant_gradient). The HJB-greedy controller, the trainer's greedy
actions (HJBPPO, HJB-VI) and the DAgger critic's behaviour all call ``switching_function``.
"""

from __future__ import annotations

import torch

from packcool_controller.grids import GridMap
from packcool_controller.mlp_math import FlatMLP
from packcool_controller.networks import NormalisedMLP
from packcool_sim.plant import PlantParameters, coolant_direction


def switching_function(critic: FlatMLP | NormalisedMLP, observation: torch.Tensor, params: PlantParameters,
                       grid_map: GridMap | None = None, inputs: torch.Tensor | None = None,
                       features: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(V, grad_W V . B W) at observations concat(u, w) (B, 2 nx) on params' nodes.

    ``grid_map`` (params' nodes -> the critic's grid, grids.GridMap): V is evaluated at the mapped state and
    the direction mapped by its linear part too, which is the chain rule: the sign is that of d/dsigma dV/dt
    on the plant's own dynamics. ``features``: a plant-aware critic's plant inputs (networks.plant_features),
    appended to every observation; the direction has no component along them. ``inputs``: the
    observations already in the critic's input units (the trainer's collection shares them with the
    actor; no resampling then).
    """
    flat = critic if isinstance(critic, FlatMLP) else FlatMLP(critic)
    nx = params.nx
    direction = coolant_direction(observation[..., nx:], params)
    if grid_map is not None:
        observation = torch.cat(grid_map.states(observation[..., :nx], observation[..., nx:], params.inlet_temperature),
                                dim=-1)
        direction = torch.cat(grid_map.directions(direction[..., :nx], direction[..., nx:]), dim=-1)
    if features is not None:
        observation = torch.cat([observation, features.expand(*observation.shape[:-1], len(features))], dim=-1)
        direction = torch.cat([direction, torch.zeros_like(observation[..., direction.shape[-1]:])], dim=-1)
    if inputs is None:
        value, switch, _ = flat.forward(observation, direction[None])
    else:
        value, switch, _ = flat.forward(inputs, (direction / flat.scale)[None], normalised=True)
    return value, switch[0]


def greedy_sigma(critic: FlatMLP | NormalisedMLP, observation: torch.Tensor, params: PlantParameters,
                 grid_map: GridMap | None = None, features: torch.Tensor | None = None) -> torch.Tensor:
    """sigma in {0, 1} per observation: full cooling where grad_W V . B W < 0."""
    _, switch = switching_function(critic, observation, params, grid_map, features=features)
    return (switch < 0.0).to(observation.dtype)

"""Actor and critic MLPs (2 x 64 tanh, as the authors') with a fixed observation normalisation.

The normalisation is part of each network, so V(u, w) is a function of the raw plant state and
autograd gives dV/du and dV/dw directly (the HJB loss and the greedy controller need them). A
plant-aware network reads the plant's parameters (``plant_inputs``) after the state: its input is
concat(u, w, features) on its own grid, one network for a family of plants.
"""

from __future__ import annotations

import torch
from torch import nn

from packcool_sim.plant import FAMILY_DT, FAMILY_HEAT_OFFSET, PlantParameters, encode_parameter

# What a plant-aware network reads of its plant, after the state (checkpoint "plant_inputs"). The grid is
# not among them: states reach the network resampled onto its own grid.
PLANT_INPUTS = ("diffusion", "resistance", "inlet_temperature", "heat_rate", "heat_offset", "heat_capacity",
                "coolant_speed", "heat_generation", "dt")


def default_normalisation(params: PlantParameters, plant_inputs: tuple[str, ...] = ()
                          ) -> tuple[torch.Tensor, torch.Tensor]:
    """Centre and scale per observation entry: u around 0 with the IC amplitude, w around U/2, and each plant
    input so that the family (packcool_sim.plant.family_member around ``params``) spans about [-1, 1]."""
    nx = params.nx
    centre = torch.cat([torch.zeros(nx), torch.full((nx,), params.inlet_temperature / 2.0)])
    u_scale = max(params.ic_amplitude, 1.0)
    w_scale = max(abs(params.inlet_temperature) / 2.0, 1.0)
    scale = torch.cat([torch.full((nx,), u_scale), torch.full((nx,), w_scale)])
    input_centre, input_scale = [], []
    for name in plant_inputs:
        if name == "heat_offset":
            low, high = params.heat_offset + FAMILY_HEAT_OFFSET[0], params.heat_offset + FAMILY_HEAT_OFFSET[1]
        elif name == "dt":
            low, high = FAMILY_DT
        elif name == "heat_generation":
            low, high = 0.0, 1.0
        else:                                       # a factor 0.5-1.5 on the plant's value
            low, high = sorted((0.5 * getattr(params, name), 1.5 * getattr(params, name)))
        input_centre.append((low + high) / 2.0)
        input_scale.append(max((high - low) / 2.0, 1e-6))
    centre = torch.cat([centre, torch.tensor(input_centre, dtype=torch.float64)])
    scale = torch.cat([scale, torch.tensor(input_scale, dtype=torch.float64)])
    return centre.double(), scale.double()


def plant_features(params: PlantParameters, plant_inputs: tuple[str, ...]) -> torch.Tensor:
    """The plant inputs of a network, raw (the network normalises them): shape (len(plant_inputs),)."""
    return torch.tensor([encode_parameter(name, getattr(params, name)) for name in plant_inputs],
                        dtype=torch.float64)


def mlp(in_features: int, hidden: list[int], out_features: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    width = in_features
    for size in hidden:
        layers += [nn.Linear(width, size), nn.Tanh()]
        width = size
    layers.append(nn.Linear(width, out_features))
    return nn.Sequential(*layers)


class NormalisedMLP(nn.Module):
    """MLP on (obs - centre) / scale; buffers travel with the state dict."""

    def __init__(self, obs_dim: int, hidden: list[int], out_features: int,
                 centre: torch.Tensor, scale: torch.Tensor, output_gain: float = 1.0) -> None:
        super().__init__()
        self.obs_dim = obs_dim
        self.hidden = list(hidden)
        self.register_buffer("centre", centre.clone().double())
        self.register_buffer("scale", scale.clone().double())
        self.body = mlp(obs_dim, hidden, out_features).double()
        for layer in self.body:
            if isinstance(layer, nn.Linear):
                nn.init.orthogonal_(layer.weight, gain=2 ** 0.5)
                nn.init.zeros_(layer.bias)
        nn.init.orthogonal_(self.body[-1].weight, gain=output_gain)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.body((observation - self.centre) / self.scale)


class Actor(NormalisedMLP):
    """Mean action mu(s), unsquashed (as in SB3 / CleanRL); the plant clips sigma = (a + 1)/2 to [0, 1].

    A tanh-squashed mean saturated in our runs: Gaussian samples beyond +-1 all act as +-1, their
    gradients push the pre-activation without bound, tanh' -> 0 and PPO stalls at sigma = 1.
    """

    def __init__(self, obs_dim: int, hidden: list[int], centre: torch.Tensor, scale: torch.Tensor) -> None:
        super().__init__(obs_dim, hidden, 1, centre, scale, output_gain=0.01)


class Critic(NormalisedMLP):
    """Value V(u, w) in units of the scaled reward."""

    def __init__(self, obs_dim: int, hidden: list[int], centre: torch.Tensor, scale: torch.Tensor) -> None:
        super().__init__(obs_dim, hidden, 1, centre, scale, output_gain=1.0)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return super().forward(observation).squeeze(-1)

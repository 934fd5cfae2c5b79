"""A plant's states onto a network's grid: linear interpolation, with the ends a grid lacks completed by the physics.

Every packcool plant of the family has nodes from x = 0 to x = 1, and its coolant at x = 0 is the inlet
temperature U. A plant on cell centres (the lumped plant, most plants users write: x_i = (i + 1/2) / N)
has no node at either end. There u is held constant beyond the end nodes (insulated ends, u_x = 0),
w is held beyond the outlet's last node, and w at x = 0 is U: holding w's first cell value there instead
showed the networks an inlet no training state has (the plant-aware hjbppo on the 8-cell lumped plant,
20 ICs: 2.6 % behind PI with w held, 5.9 % ahead with w(0) = U). No ROS import.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

END_TOLERANCE = 1e-9          # a first node above this lies past the inlet (the grid lacks x = 0)


def resampling_matrix(source_x: np.ndarray, target_x: np.ndarray) -> np.ndarray:
    """M with M @ f(source_x) = linear interpolation of f at target_x (np.interp: held constant
    beyond the source's ends)."""
    return np.stack([np.interp(target_x, source_x, column) for column in np.eye(len(source_x))], axis=1)


@dataclass(frozen=True)
class GridMap:
    """(u, w) on a plant's nodes -> (M_u u, M_w w + c U) on a network's grid (c = 0 where the plant's grid starts
    at the inlet). Tensors, float64; ``states`` takes torch tensors or numpy arrays alike."""

    u_matrix: torch.Tensor        # (target nodes, source nodes)
    w_matrix: torch.Tensor        # the same, with the x = 0 anchor's weight moved to ``inlet``
    inlet: torch.Tensor           # (target nodes,): the weight of the inlet temperature in each mapped w

    @classmethod
    def between(cls, source_x: np.ndarray, target_x: np.ndarray) -> "GridMap | None":
        """The map from the plant's nodes ``source_x`` to ``target_x``; None where the grids are the same.
        ValueError for a grid that is not finite and strictly increasing (np.interp would answer nonsense)."""
        source_x, target_x = np.asarray(source_x, dtype=np.float64), np.asarray(target_x, dtype=np.float64)
        for name, grid in (("the plant's grid", source_x), ("the checkpoint's grid", target_x)):
            if grid.ndim != 1 or len(grid) < 2 or not np.all(np.isfinite(grid)) or np.any(np.diff(grid) <= 0.0):
                raise ValueError(f"{name} must be at least 2 finite, strictly increasing node positions, got "
                                 f"{np.array2string(grid, threshold=8, precision=4)}")
        if source_x.shape == target_x.shape and np.allclose(source_x, target_x, rtol=0.0, atol=1e-12):
            return None
        u_matrix = resampling_matrix(source_x, target_x)
        if source_x[0] > END_TOLERANCE:
            anchored = resampling_matrix(np.concatenate([[0.0], source_x]), target_x)
            w_matrix, inlet = anchored[:, 1:], anchored[:, 0]
        else:
            w_matrix, inlet = u_matrix, np.zeros(len(target_x))
        return cls(torch.from_numpy(u_matrix), torch.from_numpy(np.ascontiguousarray(w_matrix)),
                   torch.from_numpy(np.ascontiguousarray(inlet)))

    @property
    def anchors_inlet(self) -> bool:
        """Whether the plant's grid lacks x = 0 (its mapped w takes U there)."""
        return bool(torch.any(self.inlet != 0.0))

    def states(self, u, w, inlet_temperature: float):
        """The mapped (u, w) of states (..., source nodes): torch in, torch out; numpy in, numpy out."""
        if isinstance(u, torch.Tensor):
            return u @ self.u_matrix.T, w @ self.w_matrix.T + inlet_temperature * self.inlet
        return (u @ self.u_matrix.numpy().T,
                w @ self.w_matrix.numpy().T + inlet_temperature * self.inlet.numpy())

    def directions(self, u_direction, w_direction):
        """A change of (u, w) mapped (the linear part: U is a constant of the plant)."""
        if isinstance(u_direction, torch.Tensor):
            return u_direction @ self.u_matrix.T, self.w_direction(w_direction)
        return u_direction @ self.u_matrix.numpy().T, self.w_direction(w_direction)

    def w_direction(self, w_direction):
        """A change of w alone mapped (what the switching function's direction B W has)."""
        if isinstance(w_direction, torch.Tensor):
            return w_direction @ self.w_matrix.T
        return w_direction @ self.w_matrix.numpy().T

    def note(self, source_nodes: int, target_nodes: int) -> str:
        """How states reach the network's grid, for the adaptation line."""
        return (f"states resampled from the plant's {source_nodes} nodes to the checkpoint's {target_nodes} by linear "
                f"interpolation" + (" (w at x = 0: the inlet temperature)" if self.anchors_inlet else ""))

"""Closed-form passes of the tanh MLPs in networks.py: value, directional derivatives, gradients.

Training spends its time in many small minibatch steps, where autograd's bookkeeping costs more
than the arithmetic. Here a network's parameters live in one flat tensor, and each pass is written
out layer by layer:

- ``forward(x, tangents)``: y = net(x) and, for each direction m, the directional derivative
  dy/dx . m (a forward-mode JVP). With m = (0, B W) this is the greedy law's switching function
  grad_W V . B W, with m = the plant drift it is grad V . f, the terms of the HJB residual.
- ``backward(cache, dy, dtangents)``: the gradient of sum(dy * y) + sum(dtangents * ydot) with
  respect to the flat parameters (reverse mode through the forward and tangent passes), so the
  HJB loss, which depends on input gradients, needs no double backward.

``tests/test_mlp_math.py`` checks every pass against autograd to 1e-12.
"""

from __future__ import annotations

import torch
from torch.nn import functional

from packcool_controller.networks import NormalisedMLP


class FlatMLP:
    """The parameters of a NormalisedMLP copied into one flat tensor (float32 for training speed).

    ``flat`` and ``grad`` let an optimiser and gradient clipping act on all parameters with a few
    vector ops. The module (float64, what checkpoints and controllers use) is updated from the flat
    copy by ``write_back()`` and read into it by ``read_from_module()``.
    """

    def __init__(self, module: NormalisedMLP, dtype: torch.dtype = torch.float64) -> None:
        self.module, self.dtype = module, dtype
        self.linears = [layer for layer in module.body if isinstance(layer, torch.nn.Linear)]
        total = sum(layer.weight.numel() + layer.bias.numel() for layer in self.linears)
        self.flat = torch.zeros(total, dtype=dtype)
        self.grad = torch.zeros(total, dtype=dtype)
        self.weights: list[torch.Tensor] = []
        self.biases: list[torch.Tensor] = []
        self._grad_weights: list[torch.Tensor] = []
        self._grad_biases: list[torch.Tensor] = []
        offset = 0
        for layer in self.linears:
            for parameter, store, grad_store in ((layer.weight, self.weights, self._grad_weights),
                                                 (layer.bias, self.biases, self._grad_biases)):
                size = parameter.numel()
                store.append(self.flat[offset:offset + size].view(parameter.shape))
                grad_store.append(self.grad[offset:offset + size].view(parameter.shape))
                offset += size
        self.centre, self.scale = module.centre.to(dtype), module.scale.to(dtype)
        self.read_from_module()

    def read_from_module(self) -> None:
        """flat <- the module's parameters (after building or loading a state dict)."""
        with torch.no_grad():
            for layer, weight, bias in zip(self.linears, self.weights, self.biases):
                weight.copy_(layer.weight)
                bias.copy_(layer.bias)

    def write_back(self) -> None:
        """The module's parameters <- flat (before saving a checkpoint or using the module)."""
        with torch.no_grad():
            for layer, weight, bias in zip(self.linears, self.weights, self.biases):
                layer.weight.copy_(weight)
                layer.bias.copy_(bias)

    def normalise(self, observation: torch.Tensor, tangents: torch.Tensor | None = None
                  ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Observations and tangents in the network's input units, (x - centre) / scale and m / scale.

        The trainer normalises a horizon once and passes ``normalised=True`` for every minibatch.
        """
        return (observation - self.centre) / self.scale, (tangents / self.scale if tangents is not None else None)

    def forward(self, observation: torch.Tensor, tangents: torch.Tensor | None = None, normalised: bool = False
                ) -> tuple[torch.Tensor, torch.Tensor | None, tuple]:
        """(y (B,), directional derivatives (K, T) or None, cache) at observations (B, D).

        ``tangents`` (K, T, D) are directions in raw observation units, T = B (one per row), or
        B = 1 and any T (all directions at the one observation, e.g. unit vectors for grad y).
        """
        h, t = (observation, tangents) if normalised else self.normalise(observation, tangents)
        cache: list[tuple] = []
        last = len(self.weights) - 1
        for index, (weight, bias) in enumerate(zip(self.weights, self.biases)):
            pre = functional.linear(h, weight, bias)
            pre_tangent = functional.linear(t, weight) if t is not None else None
            if index == last:
                cache.append((h, t, None, None))
                y = pre.squeeze(-1)
                return y, (pre_tangent.squeeze(-1) if t is not None else None), tuple(cache)
            h_next = torch.tanh(pre)
            t_next = (1.0 - h_next * h_next) * pre_tangent if t is not None else None
            cache.append((h, t, h_next, pre_tangent))
            h, t = h_next, t_next
        raise RuntimeError("network has no layers")

    def input_gradient(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(y (B,), dy/dx (B, D)) in raw observation units: one forward and one reverse pass."""
        y, _, cache = self.forward(observation)
        gradient = self.weights[-1].expand(observation.shape[0], -1)
        for index in range(len(self.weights) - 2, -1, -1):
            h_out = cache[index][2]
            gradient = (gradient * (1.0 - h_out * h_out)) @ self.weights[index]
        return y, gradient / self.scale

    def backward(self, cache: tuple, dy: torch.Tensor, dtangents: torch.Tensor | None = None,
                 accumulate: bool = False) -> torch.Tensor:
        """d/dparameters [sum(dy y) + sum(dtangents ydot)] into ``self.grad`` (added if ``accumulate``).

        dy is (B,), dtangents (K, T) matching the forward call's tangents.
        """
        gy = dy.unsqueeze(-1)
        gt = dtangents.unsqueeze(-1) if dtangents is not None else None
        for index in range(len(self.weights) - 1, -1, -1):
            h_in, t_in, h_out, pre_tangent = cache[index]
            weight = self.weights[index]
            if h_out is not None:                       # hidden layer: through tanh and its tangent
                slope = 1.0 - h_out * h_out
                if gt is not None:
                    curvature = (pre_tangent * gt).sum(dim=0)
                    if curvature.shape[0] != gy.shape[0]:   # many tangents at one observation
                        curvature = curvature.sum(dim=0, keepdim=True)
                    gy = slope * (gy - 2.0 * h_out * curvature)
                    gt = gt * slope
                else:
                    gy = slope * gy
            grad_weight, grad_bias = self._grad_weights[index], self._grad_biases[index]
            if accumulate:
                grad_weight.addmm_(gy.T, h_in)
                grad_bias.add_(gy.sum(dim=0))
            else:
                torch.mm(gy.T, h_in, out=grad_weight)
                torch.sum(gy, dim=0, out=grad_bias)
            if gt is not None:
                grad_weight.addmm_(gt.reshape(-1, gt.shape[-1]).T, t_in.reshape(-1, t_in.shape[-1]))
            if index > 0:
                gy = gy @ weight
                if gt is not None:
                    gt = gt @ weight
        return self.grad

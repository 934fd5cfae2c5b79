"""Closed-form passes of the tanh MLPs in networks.py: value, directional derivatives, gradients.

Training spends its time in many small minibatch steps, where autograd's bookkeeping costs more
than the arithmetic. Here a network's parameters live in one flat tensor, and each pass is written
out layer by layer:

- ``forward(x, tangents)``: y = net(x) and, for each direction m, the directional derivative
  dy/dx . m (a forward-mode JVP). With m = (0, B W) this is the greedy law's switching function
  grad_W V . B W, with m = the plant drift it is grad V . f, the terms of the HJB residual.
  Values and tangents travel stacked, (K + 1, B, D), one matrix product per layer.
- ``backward(cache, dy, dtangents)``: the gradient of sum(dy * y) + sum(dtangents * ydot) with
  respect to the flat parameters (reverse mode through the forward and tangent passes), so the
  HJB loss, which depends on input gradients, needs no double backward.

``tests/test_mlp_math.py`` checks every pass against autograd to 1e-12.
"""

from __future__ import annotations

import numpy as np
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
        self.layer_sizes = np.array([self.linears[0].in_features] + [layer.out_features for layer in self.linears])
        self.grad = torch.zeros(total, dtype=dtype)
        self._grad_weights, self._grad_biases = self._views(self.grad)
        self.attach(torch.zeros(total, dtype=dtype))
        self.centre, self.scale = module.centre.to(dtype), module.scale.to(dtype)
        self.scale_squared = self.scale.square()       # raw units of a gradient from input units: / scale^2
        self._one = torch.ones((), dtype=dtype)
        self.read_from_module()

    def _views(self, flat: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """(weights, biases): views of ``flat`` shaped as the module's layers."""
        weights, biases, offset = [], [], 0
        for layer in self.linears:
            for parameter, store in ((layer.weight, weights), (layer.bias, biases)):
                store.append(flat[offset:offset + parameter.numel()].view(parameter.shape))
                offset += parameter.numel()
        return weights, biases

    def attach(self, flat: torch.Tensor) -> None:
        """Use ``flat`` as the parameter storage (as it is, not copied): the trainer's critic process
        steps the parameters in a shared-memory tensor that the collecting process reads."""
        if flat.shape != self.grad.shape or flat.dtype != self.dtype:
            raise ValueError(f"parameters of shape {tuple(flat.shape)} {flat.dtype}; the network has "
                             f"{tuple(self.grad.shape)} {self.dtype}")
        self.flat = flat
        self.weights, self.biases = self._views(flat)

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

    def stack(self, observation: torch.Tensor, tangents: torch.Tensor | None = None, normalised: bool = False
              ) -> torch.Tensor:
        """(K + 1, B, D) in input units: row 0 the observations (B, D), rows 1..K the tangents (K, B, D)."""
        if not normalised:
            observation, tangents = self.normalise(observation, tangents)
        return observation[None] if tangents is None else torch.cat([observation[None], tangents])

    def forward(self, observation: torch.Tensor, tangents: torch.Tensor | None = None, normalised: bool = False
                ) -> tuple[torch.Tensor, torch.Tensor | None, tuple]:
        """(y (B,), directional derivatives (K, B) or None, cache) at observations (B, D).

        ``tangents`` (K, B, D) are directions in raw observation units (input units if ``normalised``),
        one per row and direction; K unit vectors at B = 1 observation give the input gradient.
        """
        if tangents is None:
            value, cache = self._values(observation if normalised else self.normalise(observation)[0])
            return value, None, cache
        outputs, cache = self.forward_stacked(self.stack(observation, tangents, normalised))
        return outputs[0], outputs[1:], cache

    def _values(self, hidden: torch.Tensor) -> tuple[torch.Tensor, tuple]:
        """(y (B,), cache) at inputs (B, D) in input units: the plain forward pass."""
        cache = []
        for weight, bias in zip(self.weights[:-1], self.biases[:-1]):
            following = torch.tanh(functional.linear(hidden, weight, bias))
            cache.append((hidden, None, None, following))     # (the slope is computed in backward, if at all)
            hidden = following
        cache.append((hidden, None, None, None))
        return functional.linear(hidden, self.weights[-1], self.biases[-1]).squeeze(-1), tuple(cache)

    def forward_stacked(self, stacked: torch.Tensor) -> tuple[torch.Tensor, tuple]:
        """(outputs (K + 1, B), cache) for stacked inputs (K + 1, B, D) in input units (see ``stack``).

        Values and tangents go through each layer in one matrix product: row 0 gets the bias and the
        tanh, rows 1..K the tanh's slope (the chain rule of a JVP). Training's compiled passes
        (packcool_trainer.mlp_kernels) are this arithmetic in numba.
        """
        if stacked.shape[0] == 1:
            value, cache = self._values(stacked[0])
            return value[None], cache
        hidden, cache = stacked, []
        last = len(self.weights) - 1
        for index, (weight, bias) in enumerate(zip(self.weights, self.biases)):
            pre = functional.linear(hidden, weight)
            pre[0].add_(bias)                              # the bias on the value row only
            if index == last:
                cache.append((hidden, None, None, None))
                return pre.squeeze(-1), tuple(cache)
            value = torch.tanh(pre[0])
            slope = torch.addcmul(self._one, value, value, value=-1.0)
            following = pre * slope
            following[0] = value
            cache.append((hidden, pre, slope, value))
            hidden = following
        raise RuntimeError("network has no layers")

    def backward(self, cache: tuple, dy: torch.Tensor, dtangents: torch.Tensor | None = None,
                 accumulate: bool = False) -> torch.Tensor:
        """d/dparameters [sum(dy y) + sum(dtangents ydot)] into ``self.grad`` (added if ``accumulate``).

        dy is (B,), dtangents (K, B) matching the forward call's tangents.
        """
        return self.backward_stacked(cache, dy[None] if dtangents is None else torch.cat([dy[None], dtangents]),
                                     accumulate)

    def backward_stacked(self, cache: tuple, doutputs: torch.Tensor, accumulate: bool = False) -> torch.Tensor:
        """d/dparameters sum(doutputs * outputs) into ``self.grad`` for ``forward_stacked``'s outputs (K + 1, B).

        Through a hidden layer, with h = tanh(p0) and slope s = 1 - h^2: the value row gets
        s (g0 - 2 h sum_k p_k g_k) (the slope's own dependence on p0), each tangent row s g_k.
        """
        tangents = cache[0][0].dim() == 3
        upstream = doutputs.unsqueeze(-1) if tangents else doutputs[0].unsqueeze(-1)
        for index in range(len(self.weights) - 1, -1, -1):
            hidden, pre, slope, value = cache[index]
            if pre is not None:                          # hidden layer with tangents
                curvature = (pre[1:] * upstream[1:]).sum(dim=0)
                upstream[0].addcmul_(value, curvature, value=-2.0)
                upstream.mul_(slope)
            elif value is not None:                      # hidden layer, values only
                upstream.mul_(torch.addcmul(self._one, value, value, value=-1.0))
            grad_weight, grad_bias = self._grad_weights[index], self._grad_biases[index]
            rows, inputs = upstream.reshape(-1, upstream.shape[-1]), hidden.reshape(-1, hidden.shape[-1])
            value_rows = upstream[0] if tangents else upstream
            if accumulate:
                grad_weight.addmm_(rows.T, inputs)
                grad_bias.add_(value_rows.sum(dim=0))
            else:
                torch.mm(rows.T, inputs, out=grad_weight)
                torch.sum(value_rows, dim=0, out=grad_bias)
            if index > 0:
                upstream = torch.matmul(upstream, self.weights[index])
        return self.grad

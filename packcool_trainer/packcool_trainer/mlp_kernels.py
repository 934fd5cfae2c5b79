"""Compiled (numba) training passes of the tanh MLPs: forward with tangents, and the parameter gradient.

The arithmetic of ``packcool_controller.mlp_math.FlatMLP.forward_stacked`` / ``backward_stacked``
(which inference and the tests use), written as BLAS products and loops so that a whole training
step (loss and Adam included, packcool_trainer.hjb and .ppo) is one compiled call instead of 40-80
small torch operations. Layout: rows k * n + c of a (depth * n, D) block hold depth k (0: the
values, 1..: tangents) of sample c; parameters are FlatMLP's flat vector (each layer's weight, then
its bias). tests/test_mlp_math.py pins the steps built on these to autograd in float64 and float32.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, error_model="numpy")
def layer_views(flat: np.ndarray, sizes: np.ndarray) -> tuple[list, list]:
    """(weights, biases) of each layer as views of a flat parameter (or gradient) vector; ``sizes`` are
    the layer widths (inputs, hidden..., outputs), FlatMLP.layer_sizes."""
    weights, biases, offset = [], [], 0
    for layer in range(sizes.shape[0] - 1):
        rows, columns = sizes[layer + 1], sizes[layer]
        weights.append(flat[offset:offset + rows * columns].reshape(rows, columns))
        offset += rows * columns
        biases.append(flat[offset:offset + rows])
        offset += rows
    return weights, biases


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _tanh(x: float) -> float:
    """tanh as expm1(2x) / (expm1(2x) + 2) (accurate near 0; |x| capped at 20, where tanh is 1 in float64)."""
    e = np.expm1(2.0 * min(max(x, -20.0), 20.0))
    return e / (e + 2.0)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _tanh_single(x: float) -> float:
    """tanh to float32 accuracy (a few ulp) as a 13/6 odd/even rational function, with no exp or branch, so
    that a loop of them vectorises (5x faster than libm's tanh here); the coefficients are those of
    Eigen's float tanh."""
    x = min(max(x, -7.90531110763549805), 7.90531110763549805)
    x2 = x * x
    p = -2.76076847742355e-16 * x2 + 2.00018790482477e-13
    p = p * x2 - 8.60467152213735e-11
    p = p * x2 + 5.12229709037114e-08
    p = p * x2 + 1.48572235717979e-05
    p = p * x2 + 6.37261928875436e-04
    p = (p * x2 + 4.89352455891786e-03) * x
    q = 1.19825839466702e-06 * x2 + 1.18534705686654e-04
    q = q * x2 + 2.26843463243900e-03
    q = q * x2 + 4.89352518554385e-03
    return p / q


@numba.njit(cache=True, nogil=True, error_model="numpy")
def activate(pre: np.ndarray, bias: np.ndarray, rows: int, value: np.ndarray, slope: np.ndarray) -> None:
    """value = tanh(pre[:rows] + bias), slope = 1 - value^2; the rational tanh for float32 networks."""
    single = pre.itemsize == 4
    for c in range(rows):
        if single:
            for j in range(pre.shape[1]):
                value[c, j] = _tanh_single(pre[c, j] + bias[j])
        else:
            for j in range(pre.shape[1]):
                value[c, j] = _tanh(pre[c, j] + bias[j])
        for j in range(pre.shape[1]):
            slope[c, j] = 1.0 - value[c, j] * value[c, j]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def forward(weights: list, biases: list, hidden: np.ndarray, depth: int) -> tuple[np.ndarray, list, list, list]:
    """(outputs (depth * n,), layer inputs, pre-activations, slopes) for a block ``hidden`` (depth * n, D).

    Values get the bias and the tanh, tangents the tanh's slope (a JVP), one product a layer. The
    last three are the cache ``backward`` reads (a layer's output rows 0..n are its tanh values).
    """
    rows = hidden.shape[0] // depth
    layers = len(weights)
    layer_inputs, pre_activations, slopes = [hidden], [hidden], [hidden]
    pre_activations.pop()
    slopes.pop()
    for layer in range(layers - 1):
        pre = hidden @ weights[layer].T
        outputs = pre.shape[1]
        slope = np.empty((rows, outputs), hidden.dtype)
        following = np.empty_like(pre)
        activate(pre, biases[layer], rows, following, slope)
        for c in range(rows):
            for k in range(1, depth):
                for j in range(outputs):
                    following[k * rows + c, j] = pre[k * rows + c, j] * slope[c, j]
        pre_activations.append(pre)
        slopes.append(slope)
        layer_inputs.append(following)
        hidden = following
    out = (hidden @ weights[layers - 1].T)[:, 0]
    for c in range(rows):
        out[c] += biases[layers - 1][0]
    return out, layer_inputs, pre_activations, slopes


@numba.njit(cache=True, nogil=True, error_model="numpy")
def backward(weights: list, layer_inputs: list, pre_activations: list, slopes: list, d_out: np.ndarray, depth: int,
             grad_weights: list, grad_biases: list) -> None:
    """d/dparameters sum(d_out * outputs) into the gradient views, for ``forward``'s cache.

    Through a hidden layer, with h = tanh(p0) and slope s = 1 - h^2: the value row gets
    s (g0 - 2 h sum_k p_k g_k) (the slope's own dependence on p0), each tangent row s g_k.
    """
    rows = d_out.shape[0] // depth
    layers = len(weights)
    upstream = d_out.reshape(-1, 1).copy()
    for layer in range(layers - 1, -1, -1):
        if layer < layers - 1:
            pre, slope, values = pre_activations[layer], slopes[layer], layer_inputs[layer + 1]
            outputs = pre.shape[1]
            curvature = np.zeros((rows, outputs), upstream.dtype)      # sum_k p_k g_k, a depth block at a time
            for k in range(1, depth):
                tangent_pre, tangent_upstream = pre[k * rows:(k + 1) * rows], upstream[k * rows:(k + 1) * rows]
                for c in range(rows):
                    for j in range(outputs):
                        curvature[c, j] += tangent_pre[c, j] * tangent_upstream[c, j]
                        tangent_upstream[c, j] *= slope[c, j]
            for c in range(rows):
                for j in range(outputs):
                    upstream[c, j] = (upstream[c, j] - 2.0 * values[c, j] * curvature[c, j]) * slope[c, j]
        np.dot(upstream.T, layer_inputs[layer], grad_weights[layer])      # into the gradient's view
        grad_bias = grad_biases[layer]
        grad_bias[:] = 0.0
        for c in range(rows):
            for j in range(grad_bias.shape[0]):
                grad_bias[j] += upstream[c, j]
        if layer > 0:
            upstream = upstream @ weights[layer]

"""A trained network as plain numpy data: scaling, layers (weights, biases, activation), input layout.

This is what algebraic formulations (explicit constraints in an NLP, ONNX graphs) are written
from, without torch. `evaluate` is the reference forward pass in numpy, so every formulation can
be checked against it, and `dense_equivalent` rewrites Conv1d layers as dense ones (a no-padding
convolution is a banded matrix), for tools that only know dense layers.

Conventions (`to_unit`, `from_unit` and `conv1d` below write them once, for numpy and torch):
- scaling: z = 2 (v - lo) / (hi - lo) - 1 on states (per field and node) and inputs, and the inverse
  on the network output;
- layout "flat": r0 = [scaled states flattened field by field, scaled inputs]   (FNN);
  layout "channels": r0 has one channel per field, then one per input repeated over the nodes (CNN);
- each layer computes act(W r + b) (dense, W shaped (out, in)) or act(conv(r) + b) (conv1d, W shaped
  (out_channels, in_channels, kernel), stride 1, no padding), a dense layer of the flat layout plus
  W_in r0 where it also takes the network input (`input_weight`); a conv output is flattened channel by
  channel before the next dense layer; the last layer has no activation and its output is reshaped
  to (n_fields, n_nodes) and unscaled.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from .activations import Activation

#: the most parameters a network may have (800 MB of float64 weights): trained here or read from a file
MAX_PARAMETERS = 100_000_000


# The conventions as array code that runs on numpy arrays and torch tensors alike, so that every
# form of the network (numpy reference, torch module, derivatives) computes them the same way.
def to_unit(v, lo, hi):
    """The box [lo, hi] mapped to [-1, 1]."""
    return 2 * (v - lo) / (hi - lo) - 1


def from_unit(z, lo, hi):
    """[-1, 1] mapped back to the box [lo, hi] (the inverse of `to_unit`)."""
    return lo + (z + 1) * (hi - lo) / 2


def conv1d(r, weight, bias=None):
    """Stride-1, no-padding Conv1d of r (batch, in channels, length) as one matrix product over sliding
    windows: the same values as `torch.nn.functional.conv1d` (to rounding), and about three times
    faster in float64 on the CPU, where torch has no optimized double-precision convolution."""
    out_channels, in_channels, kernel = weight.shape
    if isinstance(r, np.ndarray):
        windows = np.lib.stride_tricks.sliding_window_view(r, kernel, axis=2)
    else:
        windows = r.unfold(2, kernel, 1)
    z = (
        windows.swapaxes(1, 2).reshape(r.shape[0], -1, in_channels * kernel)
        @ weight.reshape(out_channels, -1).T
    )
    return (z if bias is None else z + bias).swapaxes(1, 2)


def interval_affine(weight: np.ndarray, bias: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Tight bounds of W v + b over the box lo <= v <= hi (W shaped (out, in); infinite bounds allowed)."""
    with np.errstate(invalid="ignore"):
        low = np.where(weight > 0, weight * lo, np.where(weight < 0, weight * hi, 0.0)).sum(axis=1)
        high = np.where(weight > 0, weight * hi, np.where(weight < 0, weight * lo, 0.0)).sum(axis=1)
    return low + bias, high + bias


@dataclass(frozen=True)
class Scaling:
    """The box the network was trained on; maps it to [-1, 1]."""

    x_lo: np.ndarray  # (n_fields, n_nodes)
    x_hi: np.ndarray
    u_lo: np.ndarray  # (n_inputs,)
    u_hi: np.ndarray

    @classmethod
    def from_plant(cls, plant) -> Scaling:
        x_lo, x_hi = plant.state_bounds()
        u_lo, u_hi = plant.input_bounds()
        return cls(*(np.asarray(a, dtype=float) for a in (x_lo, x_hi, u_lo, u_hi)))

    @classmethod
    def from_json(cls, data: dict) -> Scaling:
        return cls(*(np.asarray(data[k], dtype=float) for k in ("x_lo", "x_hi", "u_lo", "u_hi")))

    def to_json(self) -> dict:
        return {
            "x_lo": self.x_lo.tolist(),
            "x_hi": self.x_hi.tolist(),
            "u_lo": self.u_lo.tolist(),
            "u_hi": self.u_hi.tolist(),
        }

    def scale_x(self, x):
        return to_unit(x, self.x_lo, self.x_hi)

    def scale_u(self, u):
        return to_unit(u, self.u_lo, self.u_hi)

    def unscale_x(self, z):
        return from_unit(z, self.x_lo, self.x_hi)


@dataclass(frozen=True)
class LayerNorm:
    """Layer normalization of a dense layer's pre-activations ẑ (n values) before its activation:
    gamma (ẑ - mean(ẑ)) / sqrt(var(ẑ) + eps) + beta, the mean and variance over the layer's n values
    (torch's `LayerNorm` over the last axis, ONNX's `LayerNormalization`)."""

    gamma: np.ndarray
    beta: np.ndarray
    eps: float

    def apply(self, z):
        """On a batch (B, n) of numpy arrays or torch tensors (gamma and beta of the same kind)."""
        n = z.shape[-1]
        centred = z - z.sum(-1)[:, None] / n
        return centred / ((centred * centred).sum(-1)[:, None] / n + self.eps) ** 0.5 * self.gamma + self.beta

    def casadi(self, ca, z):
        """On a CasADi matrix (n x P): each column one step's layer."""
        n = z.shape[0]
        centred = z - ca.repmat(ca.sum1(z) / n, n, 1)
        scale = 1 / ca.sqrt(ca.sum1(centred * centred) / n + self.eps)
        gamma = ca.repmat(ca.DM(self.gamma), 1, z.shape[1])
        return centred * ca.repmat(scale, n, 1) * gamma + ca.repmat(ca.DM(self.beta), 1, z.shape[1])

    def pyomo(self, zhat: list, sqrt) -> list:
        """On a list of one step's Pyomo expressions, one per neuron."""
        n = len(zhat)
        mean = sum(zhat) / n
        scale = 1 / sqrt(sum((z - mean) ** 2 for z in zhat) / n + self.eps)
        return [float(g) * (z - mean) * scale + float(b) for z, g, b in zip(zhat, self.gamma, self.beta)]

    def interval(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of the normalized values whatever ẑ: |normalized| <= sqrt(n - 1) for n values."""
        reach = np.abs(self.gamma) * np.sqrt(max(len(self.gamma) - 1, 1))
        return self.beta - reach, self.beta + reach


@dataclass(frozen=True)
class Layer:
    kind: Literal["dense", "conv1d"]
    weight: np.ndarray
    bias: np.ndarray
    activation: Activation | None  # None: linear (the output layer, or a normalized layer without one)
    #: (out, n_states + n_inputs), flat layout only: the layer also takes the scaled network input r0,
    #: W r + W_in r0 + b (a skip connection from the input, e.g. the inputs joined after the convolutions)
    input_weight: np.ndarray | None = None
    #: a dense layer's pre-activations normalized before its activation (`LayerNorm`), or None
    norm: LayerNorm | None = None

    def output(self, pre):
        """act(norm(pre)) on a batch of numpy arrays or torch tensors (torch: `Activation.torch`)."""
        z = pre if self.norm is None else self.norm.apply(pre)
        if self.activation is None:
            return z
        return self.activation.numpy(z) if isinstance(z, np.ndarray) else self.activation.torch(z)

    def output_interval(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of the layer's outputs for pre-activations within [lo, hi] (a normalization's whatever ẑ)."""
        if self.norm is not None:
            lo, hi = self.norm.interval()
        return (lo, hi) if self.activation is None else self.activation.interval(lo, hi)


@dataclass(frozen=True)
class NetworkDescription:
    layout: Literal["flat", "channels"]
    state_shape: tuple[int, int]
    n_inputs: int
    layers: tuple[Layer, ...]
    scaling: Scaling

    def network_input(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """r0 for states (B, n_fields, n_nodes) and inputs (B, n_inputs), scaled."""
        xs, us = self.scaling.scale_x(x), self.scaling.scale_u(u)
        if self.layout == "flat":
            return np.concatenate([xs.reshape(len(xs), -1), us], axis=1)
        n_nodes = self.state_shape[1]
        return np.concatenate([xs, np.repeat(us[:, :, None], n_nodes, axis=2)], axis=1)

    def layer_values(self, x: np.ndarray, u: np.ndarray):
        """r0 and every layer's (pre-activation, output) for batches x (B, n_fields, n_nodes), u (B, n_inputs):
        the forward pass every formulation's values and checks are taken from."""
        r = r0 = self.network_input(np.asarray(x, dtype=float), np.asarray(u, dtype=float))
        layers = []
        for layer in self.layers:
            if layer.kind == "conv1d":
                pre = conv1d(r, layer.weight, layer.bias)
            else:
                pre = r.reshape(len(r), -1) @ layer.weight.T + layer.bias
            if layer.input_weight is not None:
                pre = pre + r0 @ layer.input_weight.T
            r = layer.output(pre)
            layers.append((pre, r))
        return r0, layers

    def evaluate(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """x_{k+1} in physical units for batches x (B, n_fields, n_nodes), u (B, n_inputs)."""
        out = self.layer_values(x, u)[1][-1][1]
        return self.scaling.unscale_x(out.reshape(len(out), *self.state_shape))

    def dense_equivalent(self) -> NetworkDescription:
        """The same function with only dense layers and the flat input layout of an FNN."""
        if self.layout == "flat":
            return self
        n_fields, n_nodes = self.state_shape
        layers, length = [], n_nodes
        for i, layer in enumerate(self.layers):
            if layer.kind == "dense":
                layers.append(layer)
                continue
            n_out, n_in, kernel = layer.weight.shape
            out_length = length - kernel + 1
            weight = np.zeros((n_out, out_length, n_in, length))
            for v in range(out_length):
                weight[:, v, :, v : v + kernel] = layer.weight
            weight = weight.reshape(n_out * out_length, n_in, length)
            if i == 0:  # the input channels are repeated over the nodes: add up their columns
                weight = np.concatenate(
                    [weight[:, :n_fields].reshape(len(weight), -1), weight[:, n_fields:].sum(axis=2)], axis=1
                )
            layers.append(
                Layer(
                    "dense",
                    weight.reshape(len(weight), -1),
                    np.repeat(layer.bias, out_length),
                    layer.activation,
                )
            )
            length = out_length
        return replace(self, layout="flat", layers=tuple(layers))

"""A trained network as plain numpy data: scaling, layers (weights, biases, activation), input layout.

This is what algebraic formulations (explicit constraints in an NLP, ONNX graphs) are written
from, without torch. `evaluate` is the reference forward pass in numpy, so every formulation can
be checked against it, and `dense_equivalent` rewrites Conv1d layers as dense ones (a no-padding
convolution is a banded matrix), for tools that only know dense layers.

Conventions (the torch module in `network.py` follows them exactly):
- scaling: z = 2 (v - lo) / (hi - lo) - 1 on states (per field and node) and inputs, and the inverse
  on the network output;
- layout "flat": r0 = [scaled states flattened field by field, scaled inputs]   (FNN);
  layout "channels": r0 has one channel per field, then one per input repeated over the nodes (CNN);
- each layer computes act(W r + b) (dense, W shaped (out, in)) or act(conv(r) + b) (conv1d, W shaped
  (out_channels, in_channels, kernel), stride 1, no padding); a conv output is flattened channel by
  channel before the next dense layer; the last layer has no activation and its output is reshaped
  to (n_fields, n_nodes).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from scipy.special import expit

#: the smooth activations, in numpy; softplus is log(1 + e^x) written without overflow
NUMPY_ACTIVATIONS = {"tanh": np.tanh, "sigmoid": expit, "softplus": lambda z: np.logaddexp(0.0, z)}


@dataclass(frozen=True)
class Scaling:
    """The box the network was trained on; maps it to [-1, 1]."""

    x_lo: np.ndarray  # (n_fields, n_nodes)
    x_hi: np.ndarray
    u_lo: np.ndarray  # (n_inputs,)
    u_hi: np.ndarray

    @classmethod
    def from_plant(cls, plant) -> "Scaling":
        x_lo, x_hi = plant.state_bounds()
        u_lo, u_hi = plant.input_bounds()
        return cls(*(np.asarray(a, dtype=float) for a in (x_lo, x_hi, u_lo, u_hi)))

    @classmethod
    def from_json(cls, data: dict) -> "Scaling":
        return cls(*(np.asarray(data[k], dtype=float) for k in ("x_lo", "x_hi", "u_lo", "u_hi")))

    def to_json(self) -> dict:
        return {"x_lo": self.x_lo.tolist(), "x_hi": self.x_hi.tolist(), "u_lo": self.u_lo.tolist(), "u_hi": self.u_hi.tolist()}

    def scale_x(self, x):
        return 2 * (x - self.x_lo) / (self.x_hi - self.x_lo) - 1

    def scale_u(self, u):
        return 2 * (u - self.u_lo) / (self.u_hi - self.u_lo) - 1

    def unscale_x(self, z):
        return self.x_lo + (z + 1) * (self.x_hi - self.x_lo) / 2


@dataclass(frozen=True)
class Layer:
    kind: Literal["dense", "conv1d"]
    weight: np.ndarray
    bias: np.ndarray
    activation: str | None  # None: linear (the output layer)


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

    def evaluate(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """x_{k+1} in physical units for batches x (B, n_fields, n_nodes), u (B, n_inputs)."""
        r = self.network_input(np.asarray(x, dtype=float), np.asarray(u, dtype=float))
        for layer in self.layers:
            if layer.kind == "conv1d":
                windows = np.lib.stride_tricks.sliding_window_view(r, layer.weight.shape[2], axis=2)
                r = np.einsum("bcvk,ock->bov", windows, layer.weight) + layer.bias[:, None]
            else:
                r = r.reshape(len(r), -1) @ layer.weight.T + layer.bias
            if layer.activation is not None:
                r = NUMPY_ACTIVATIONS[layer.activation](r)
        return self.scaling.unscale_x(r.reshape(len(r), *self.state_shape))

    def dense_equivalent(self) -> "NetworkDescription":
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
                weight[:, v, :, v:v + kernel] = layer.weight
            weight = weight.reshape(n_out * out_length, n_in, length)
            if i == 0:  # the input channels are repeated over the nodes: add up their columns
                weight = np.concatenate([weight[:, :n_fields].reshape(len(weight), -1), weight[:, n_fields:].sum(axis=2)], axis=1)
            layers.append(Layer("dense", weight.reshape(len(weight), -1), np.repeat(layer.bias, out_length), layer.activation))
            length = out_length
        return replace(self, layout="flat", layers=tuple(layers))

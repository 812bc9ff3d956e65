"""The surrogate as a torch module: physical (x_k, u_k) in, physical x_{k+1} out, scaling inside; or,
for the horizon surrogate, physical (x_0, moves) in and the whole horizon's states out.

Imports torch at module level, so import this module only inside functions (plugin listing must
stay torch-free). The module is what training optimizes and what external-function embeddings
differentiate; `describe()` gives the same network as plain numpy data (see `description.py`).
"""

from __future__ import annotations

import numpy as np
import torch

from ..networks.activations import Activation
from ..networks.description import Layer, NetworkDescription, Scaling, conv1d, from_unit, to_unit
from .architecture import CNNArchitecture, FNNArchitecture, HorizonArchitecture, checked_parameter_shapes


class ScaledNetwork(torch.nn.Module):
    """What both network forms share: the architecture, the plant's shapes, the scaling (as buffers,
    data of the model file rather than trained parameters) and the parameters as numpy arrays."""

    def __init__(self, architecture, state_shape, n_inputs: int, scaling: Scaling, dtype=torch.float64):
        super().__init__()
        self.architecture = architecture
        self.state_shape = tuple(state_shape)
        self.n_inputs = n_inputs
        self.scaling = scaling
        self.activation = Activation(architecture.activation)
        self.shapes = checked_parameter_shapes(architecture, *self.state_shape, n_inputs)
        for name, value in (
            ("x_lo", scaling.x_lo),
            ("x_hi", scaling.x_hi),
            ("u_lo", scaling.u_lo),
            ("u_hi", scaling.u_hi),
        ):
            self.register_buffer(name, torch.as_tensor(value, dtype=dtype), persistent=False)

    def tensors(self) -> dict[str, np.ndarray]:
        """The trained parameters as float64 numpy arrays, named as in the model file."""
        return {name: p.detach().cpu().double().numpy() for name, p in self.state_dict().items()}


class SurrogateNetwork(ScaledNetwork):
    """One sampling step: states (B, n_fields, n_nodes) and inputs (B, n_inputs) -> states (B, n_fields, n_nodes)."""

    def __init__(
        self,
        architecture: FNNArchitecture | CNNArchitecture,
        state_shape,
        n_inputs: int,
        scaling: Scaling,
        dtype=torch.float64,
    ):
        super().__init__(architecture, state_shape, n_inputs, scaling, dtype)
        self.layout = "flat" if architecture.kind == "fnn" else "channels"
        self.layers = torch.nn.ModuleList()
        for _name, weight_shape, _bias in self.shapes:
            if len(weight_shape) == 3:
                out_channels, in_channels, kernel = weight_shape
                self.layers.append(torch.nn.Conv1d(in_channels, out_channels, kernel, dtype=dtype))
            else:
                self.layers.append(torch.nn.Linear(weight_shape[1], weight_shape[0], dtype=dtype))

    def forward(self, x, u):
        xs, us = to_unit(x, self.x_lo, self.x_hi), to_unit(u, self.u_lo, self.u_hi)
        if self.layout == "flat":
            r = torch.cat([xs.flatten(1), us], dim=1)
        else:
            r = torch.cat([xs, us[:, :, None].expand(-1, -1, self.state_shape[1])], dim=1)
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            if isinstance(layer, torch.nn.Conv1d):
                r = conv1d(r, layer.weight, layer.bias)
            else:
                r = layer(r.flatten(1))
            if i < last:
                r = self.activation.torch(r)
        return from_unit(r.reshape(-1, *self.state_shape), self.x_lo, self.x_hi)

    def describe(self) -> NetworkDescription:
        last = len(self.layers) - 1
        tensors = self.tensors()
        layers = tuple(
            Layer(
                "conv1d" if isinstance(layer, torch.nn.Conv1d) else "dense",
                tensors[f"layers.{i}.weight"],
                tensors[f"layers.{i}.bias"],
                None if i == last else self.activation,
            )
            for i, layer in enumerate(self.layers)
        )
        return NetworkDescription(self.layout, self.state_shape, self.n_inputs, layers, self.scaling)


class HorizonNetwork(ScaledNetwork):
    """The whole horizon: x_0 (B, n_fields, n_nodes) and the moves (B, M, n_inputs) -> x_1 .. x_P
    (B, P, n_fields, n_nodes). Each predicted state is x_0 plus the network's output in units of the
    state box, so that the untrained network already predicts "nothing changes" rather than noise.
    It has no one-step network to describe as layers: it enters the NLP through its rollout."""

    def __init__(
        self,
        architecture: HorizonArchitecture,
        state_shape,
        n_inputs: int,
        scaling: Scaling,
        dtype=torch.float64,
    ):
        super().__init__(architecture, state_shape, n_inputs, scaling, dtype)
        self.prediction_horizon = architecture.prediction_horizon
        self.control_horizon = architecture.control_horizon
        self.layers = torch.nn.ModuleList(
            torch.nn.Linear(weight[1], weight[0], dtype=dtype) for _name, weight, _bias in self.shapes
        )

    def forward(self, x0, moves):
        xs = to_unit(x0, self.x_lo, self.x_hi)
        r = torch.cat([xs.flatten(1), to_unit(moves, self.u_lo, self.u_hi).flatten(1)], dim=1)
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            r = layer(r)
            if i < last:
                r = self.activation.torch(r)
        change = r.reshape(-1, self.prediction_horizon, *self.state_shape)
        return from_unit(xs[:, None] + change, self.x_lo, self.x_hi)

    def move_jacobian(self, x0, moves):
        """x_1 .. x_P (P, n_fields, n_nodes) from one x_0 and moves (M, n_inputs), and their derivatives
        by the moves (P, n_fields, n_nodes, M, n_inputs): one forward pass that carries the M n_inputs
        tangents through the layers as matrix products (torch.func's vmap of jvp cost 27 ms a call on
        Benchmark 1, this well under one)."""
        with torch.no_grad():
            xs = to_unit(x0, self.x_lo, self.x_hi).reshape(-1)
            us = to_unit(moves, self.u_lo, self.u_hi).reshape(-1)
            r = torch.cat([xs, us])
            tangents = torch.zeros((us.numel(), r.numel()), dtype=r.dtype)
            tangents[:, xs.numel() :] = torch.diag((2 / (self.u_hi - self.u_lo)).repeat(self.control_horizon))
            last = len(self.layers) - 1
            for i, layer in enumerate(self.layers):
                r, tangents = layer(r), tangents @ layer.weight.T
                if i < last:
                    r, slope, _ = self.activation.with_derivatives(r)
                    tangents = tangents * slope
            half_box = (self.x_hi - self.x_lo) / 2
            states = from_unit(
                xs.reshape(self.state_shape) + r.reshape(-1, *self.state_shape), self.x_lo, self.x_hi
            )
            jac = tangents.T.reshape(-1, *self.state_shape, *moves.shape) * half_box[..., None, None]
        return states, jac


def new_network(architecture, state_shape, n_inputs: int, scaling: Scaling, dtype=torch.float64):
    """The torch module of an architecture: one sampling step (`SurrogateNetwork`) or the whole
    horizon (`HorizonNetwork`)."""
    if architecture.kind == "horizon-fnn":
        return HorizonNetwork(architecture, state_shape, n_inputs, scaling, dtype=dtype)
    return SurrogateNetwork(architecture, state_shape, n_inputs, scaling, dtype=dtype)

"""The surrogate as a torch module: physical (x_k, u_k) in, physical x_{k+1} out, scaling inside.

Imports torch at module level, so import this module only inside functions (plugin listing must
stay torch-free). The module is what training optimizes and what external-function embeddings
differentiate; `describe()` gives the same network as plain numpy data (see `description.py`).
"""

from __future__ import annotations

import numpy as np
import torch

from ..networks.activations import Activation
from ..networks.description import Layer, NetworkDescription, Scaling, conv1d, from_unit, to_unit
from .architecture import CNNArchitecture, FNNArchitecture, checked_parameter_shapes


class SurrogateNetwork(torch.nn.Module):
    """One sampling step: states (B, n_fields, n_nodes) and inputs (B, n_inputs) -> states (B, n_fields, n_nodes)."""

    def __init__(
        self,
        architecture: FNNArchitecture | CNNArchitecture,
        state_shape,
        n_inputs: int,
        scaling: Scaling,
        dtype=torch.float64,
    ):
        super().__init__()
        self.architecture = architecture
        self.state_shape = tuple(state_shape)
        self.n_inputs = n_inputs
        self.scaling = scaling
        self.layout = "flat" if architecture.kind == "fnn" else "channels"
        self.layers = torch.nn.ModuleList()
        for _name, weight_shape, _bias in checked_parameter_shapes(architecture, *self.state_shape, n_inputs):
            if len(weight_shape) == 3:
                out_channels, in_channels, kernel = weight_shape
                self.layers.append(torch.nn.Conv1d(in_channels, out_channels, kernel, dtype=dtype))
            else:
                self.layers.append(torch.nn.Linear(weight_shape[1], weight_shape[0], dtype=dtype))
        self.activation = Activation(architecture.activation)
        # the scaling is data of the model file (JSON), not a trained parameter: kept out of state_dict
        for name, value in (
            ("x_lo", scaling.x_lo),
            ("x_hi", scaling.x_hi),
            ("u_lo", scaling.u_lo),
            ("u_hi", scaling.u_hi),
        ):
            self.register_buffer(name, torch.as_tensor(value, dtype=dtype), persistent=False)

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

    def tensors(self) -> dict[str, np.ndarray]:
        """The trained parameters as float64 numpy arrays, named as in the model file."""
        return {name: p.detach().cpu().double().numpy() for name, p in self.state_dict().items()}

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

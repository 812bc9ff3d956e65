"""Hyperparameters of the two network families, and the parameter shapes they imply for a plant.

Plain pydantic data, no torch: the model-file reader checks stored tensors against these shapes
before anything is built, and the torch module is built from the same list.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from ..errors import ConfigError

#: the names of `activations.NAMES` (a Literal, so that pydantic lists them in its error)
Activation = Literal["tanh", "sigmoid", "softplus", "relu", "leaky_relu", "elu", "silu"]

#: per affine layer: (name, weight shape, bias shape)
ParameterShapes = list[tuple[str, tuple[int, ...], tuple[int, ...]]]


class FNNArchitecture(BaseModel):
    """Flattened states and inputs -> `hidden_layers` dense layers of `width` -> linear output."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["fnn"] = "fnn"
    hidden_layers: int = Field(6, ge=1)
    width: int = Field(24, ge=1)
    activation: Activation = "tanh"

    def parameter_shapes(self, n_fields: int, n_nodes: int, n_inputs: int) -> ParameterShapes:
        sizes = [n_fields * n_nodes + n_inputs, *([self.width] * self.hidden_layers), n_fields * n_nodes]
        return [
            (f"layers.{i}", (n_out, n_in), (n_out,)) for i, (n_in, n_out) in enumerate(zip(sizes, sizes[1:]))
        ]


class CNNArchitecture(BaseModel):
    """State fields and broadcast inputs as channels -> Conv1d layers (no padding) -> flatten -> linear output."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["cnn"] = "cnn"
    conv_layers: int = Field(2, ge=1)
    channels: int = Field(32, ge=1)
    kernel_size: int = Field(4, ge=1)
    activation: Activation = "tanh"

    def parameter_shapes(self, n_fields: int, n_nodes: int, n_inputs: int) -> ParameterShapes:
        length = n_nodes - self.conv_layers * (self.kernel_size - 1)
        if length < 1:
            raise ConfigError(
                f"{self.conv_layers} conv layers of kernel {self.kernel_size} without padding need more than "
                f"{n_nodes} nodes (each layer removes {self.kernel_size - 1})"
            )
        shapes: ParameterShapes = []
        c_in = n_fields + n_inputs
        for i in range(self.conv_layers):
            shapes.append((f"layers.{i}", (self.channels, c_in, self.kernel_size), (self.channels,)))
            c_in = self.channels
        shapes.append(
            (
                f"layers.{self.conv_layers}",
                (n_fields * n_nodes, self.channels * length),
                (n_fields * n_nodes,),
            )
        )
        return shapes


Architecture = Annotated[FNNArchitecture | CNNArchitecture, Field(discriminator="kind")]

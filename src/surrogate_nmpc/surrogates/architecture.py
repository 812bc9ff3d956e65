"""Hyperparameters of the two network families, and the parameter shapes they imply for a plant.

Plain pydantic data, no torch: the model-file reader checks stored tensors against these shapes
before anything is built, and the torch module is built from the same list.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from ..errors import ConfigError
from ..networks.activations import NAMES
from ..networks.description import MAX_PARAMETERS

#: the names of `activations.NAMES` (a Literal, so that pydantic lists them in its error)
Activation = Literal[NAMES]  # type: ignore[valid-type]

#: per affine layer: (name, weight shape, bias shape)
ParameterShapes = list[tuple[str, tuple[int, ...], tuple[int, ...]]]

#: one size for every layer, or one per layer (a list, which then also gives the number of layers)
Sizes = int | list[int]

#: the most layers and the widest layer (units or channels) a network may have: far above any surrogate
#: worth embedding in an NLP, and low enough that a typo (`hidden_layers = 100000000`) is refused at once
#: instead of a shape list of that length being built
MAX_LAYERS = 1_000
MAX_WIDTH = 100_000


def _check_sizes(value: Any) -> Any:
    """A positive integer, or a non-empty list of them (checked before pydantic's coercion, which
    would read `true` as 1 and "8" as 8)."""
    entries = value if isinstance(value, (list, tuple)) else [value]
    if isinstance(value, (list, tuple)) and not value:
        raise ValueError("an empty list gives no layers")
    if not all(isinstance(e, int) and not isinstance(e, bool) and e >= 1 for e in entries):
        raise ValueError("give a positive integer or a list of them, one per layer")
    if len(entries) > MAX_LAYERS or max(entries) > MAX_WIDTH:
        raise ValueError(f"at most {MAX_LAYERS} layers of at most {MAX_WIDTH} each")
    return value


def _layers_from_sizes(data: Any, layers: str, sizes: str) -> Any:
    """A list of sizes implies the number of layers; a number given as well must agree with it."""
    if not isinstance(data, dict) or not isinstance(data.get(sizes), (list, tuple)) or not data[sizes]:
        return data
    given, count = data.get(layers), len(data[sizes])
    if given is not None and given != count:
        raise ValueError(
            f"{layers} = {given!r} disagrees with {sizes} = {list(data[sizes])!r}, which gives {count} "
            f"layers: give only {sizes}, or make them agree"
        )
    return {**data, layers: count}


def _one_if_equal(sizes: Sizes) -> Sizes:
    """A list of equal sizes is the same network as that one size: stored so, to compare equal."""
    return sizes[0] if isinstance(sizes, list) and len(set(sizes)) == 1 else sizes


def _per_layer(sizes: Sizes, layers: int) -> list[int]:
    return list(sizes) if isinstance(sizes, list) else [sizes] * layers


def _dense_shapes(sizes: list[int]) -> ParameterShapes:
    """The dense layers between consecutive sizes."""
    return [(f"layers.{i}", (n_out, n_in), (n_out,)) for i, (n_in, n_out) in enumerate(zip(sizes, sizes[1:]))]


class FNNArchitecture(BaseModel):
    """Flattened states and inputs -> `hidden_layers` dense layers of `width` -> linear output.

    `width` is one number for every hidden layer or a list of one per layer (`[24, 16]`: two hidden
    layers, then `hidden_layers` may be left out; given, it must agree)."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["fnn"] = "fnn"
    hidden_layers: int = Field(6, ge=1, le=MAX_LAYERS)
    width: Sizes = 24
    activation: Activation = "tanh"

    _implied = model_validator(mode="before")(
        classmethod(lambda cls, data: _layers_from_sizes(data, "hidden_layers", "width"))
    )
    _checked = field_validator("width", mode="before")(classmethod(lambda cls, v: _check_sizes(v)))
    _canonical = field_validator("width")(classmethod(lambda cls, v: _one_if_equal(v)))

    @property
    def widths(self) -> list[int]:
        """The width of each hidden layer."""
        return _per_layer(self.width, self.hidden_layers)

    def parameter_shapes(self, n_fields: int, n_nodes: int, n_inputs: int) -> ParameterShapes:
        sizes = [n_fields * n_nodes + n_inputs, *self.widths, n_fields * n_nodes]
        return _dense_shapes(sizes)


class CNNArchitecture(BaseModel):
    """State fields and broadcast inputs as channels -> Conv1d layers (no padding) -> flatten -> linear output.

    `channels` is one number for every conv layer or a list of one per layer (`[16, 8]`: two conv
    layers, then `conv_layers` may be left out; given, it must agree)."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["cnn"] = "cnn"
    conv_layers: int = Field(2, ge=1, le=MAX_LAYERS)
    channels: Sizes = 32
    kernel_size: int = Field(4, ge=1, le=MAX_WIDTH)
    activation: Activation = "tanh"

    _implied = model_validator(mode="before")(
        classmethod(lambda cls, data: _layers_from_sizes(data, "conv_layers", "channels"))
    )
    _checked = field_validator("channels", mode="before")(classmethod(lambda cls, v: _check_sizes(v)))
    _canonical = field_validator("channels")(classmethod(lambda cls, v: _one_if_equal(v)))

    @property
    def layer_channels(self) -> list[int]:
        """The output channels of each conv layer."""
        return _per_layer(self.channels, self.conv_layers)

    def parameter_shapes(self, n_fields: int, n_nodes: int, n_inputs: int) -> ParameterShapes:
        length = n_nodes - self.conv_layers * (self.kernel_size - 1)
        if length < 1:
            raise ConfigError(
                f"{self.conv_layers} conv layers of kernel {self.kernel_size} without padding need more than "
                f"{n_nodes} nodes (each layer removes {self.kernel_size - 1})"
            )
        shapes: ParameterShapes = []
        c_in = n_fields + n_inputs
        for i, c_out in enumerate(self.layer_channels):
            shapes.append((f"layers.{i}", (c_out, c_in, self.kernel_size), (c_out,)))
            c_in = c_out
        shapes.append(
            (
                f"layers.{self.conv_layers}",
                (n_fields * n_nodes, c_in * length),
                (n_fields * n_nodes,),
            )
        )
        return shapes


#: the longest horizon a horizon network may be made for (the plants' own cap on their horizons)
MAX_HORIZON = 10_000


class HorizonArchitecture(FNNArchitecture):
    """The whole horizon at once: the flattened initial state x_0 and the control moves u_0 .. u_{M-1}
    -> `hidden_layers` dense layers of `width` -> the states x_1 .. x_P, each as its scaled change
    from x_0. The horizons are the plant's at training time and part of the model: a plant with other
    horizons cannot use it."""

    kind: Literal["horizon-fnn"] = "horizon-fnn"  # type: ignore[assignment]
    prediction_horizon: int = Field(ge=1, le=MAX_HORIZON)
    control_horizon: int = Field(ge=1, le=MAX_HORIZON)
    hidden_layers: int = Field(3, ge=1, le=MAX_LAYERS)
    width: Sizes = 128

    @model_validator(mode="after")
    def _moves_within_the_horizon(self):
        if self.control_horizon > self.prediction_horizon:
            raise ValueError(
                f"control_horizon = {self.control_horizon} exceeds prediction_horizon = {self.prediction_horizon}"
            )
        return self

    def parameter_shapes(self, n_fields: int, n_nodes: int, n_inputs: int) -> ParameterShapes:
        n_states = n_fields * n_nodes
        sizes = [n_states + self.control_horizon * n_inputs, *self.widths, self.prediction_horizon * n_states]
        return _dense_shapes(sizes)


def parameter_count(shapes: ParameterShapes) -> int:
    """How many numbers the weights and biases of `shapes` hold."""
    return sum(math.prod(w) + math.prod(b) for _, w, b in shapes)


def checked_parameter_shapes(architecture, n_fields: int, n_nodes: int, n_inputs: int) -> ParameterShapes:
    """The architecture's parameter shapes for a plant, refused (ConfigError) above `MAX_PARAMETERS`."""
    shapes = architecture.parameter_shapes(n_fields, n_nodes, n_inputs)
    count = parameter_count(shapes)
    if count > MAX_PARAMETERS:
        raise ConfigError(
            f"the {architecture.kind} architecture has {count:,} parameters for this plant, more than the "
            f"{MAX_PARAMETERS:,} allowed; use fewer or narrower layers"
        )
    return shapes


Architecture = Annotated[FNNArchitecture | CNNArchitecture | HorizonArchitecture, Field(discriminator="kind")]

"""A live torch module read as an ONNX graph, for the ONNX reader (`onnx_reader`).

The module goes through `torch.onnx.export` (the TorchScript exporter, which needs only the `onnx`
package), so a torch module and an ONNX file are read by one reader; `reference` is the module's
own output, which the reading is compared with.

Layouts (plant units): "flat" — module(v) with v (batch, n_states + n_inputs) = [x flattened
fields x nodes, u]; "two-input" — module(x, u) with x (batch, fields, nodes), u (batch, n_inputs),
exported as the graph inputs "x" and "u". Either returns x_{k+1} (or x_{k+1} - x_k with `residual`),
n_states values per row.
"""

from __future__ import annotations

import io
import warnings
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ..errors import UnsupportedNetworkError, first_line

#: the graph inputs of each layout
INPUT_NAMES = {"flat": ["v"], "two-input": ["x", "u"]}


@dataclass(frozen=True)
class TorchGraph:
    """A module's ONNX export, with what it was exported from and the module's own step map."""

    graph: bytes
    source: str
    #: (x, u) -> x_{k+1} as numpy arrays, computed by the module itself
    reference: Callable[[np.ndarray, np.ndarray], np.ndarray]
    #: whether the module computes in float64 (otherwise its outputs are float32 precision)
    float64: bool


@contextmanager
def _evaluation_mode(module):
    """The module in eval mode (dropout off), then as it was; a module in training mode with batch
    normalization is refused before (`torch_graph`)."""
    was_training = module.training
    module.eval()
    try:
        yield
    finally:
        module.train(was_training)


def torch_graph(
    module,
    state_shape: tuple[int, int],
    n_inputs: int,
    *,
    residual: bool,
    layout: Literal["flat", "two-input"],
    input_order=None,
) -> TorchGraph:
    """The ONNX graph of a feed-forward torch module for a plant of `state_shape` and `n_inputs`; a flat
    module takes its input in `input_order` (`onnx_reader.flat_input_columns`)."""
    import torch

    from .onnx_reader import flat_input_columns

    if not isinstance(module, torch.nn.Module):
        raise UnsupportedNetworkError(f"from_torch takes a torch.nn.Module, got {type(module).__name__}")
    if layout not in INPUT_NAMES:
        raise UnsupportedNetworkError(f"from_torch: layout must be 'flat' or 'two-input', got {layout!r}")
    name = type(module).__name__
    if (
        module.training
    ):  # eval mode is read (dropout off); a batch norm in train mode computes another function
        norms = [
            n or name
            for n, m in module.named_modules()
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)
        ]
        if norms:
            raise UnsupportedNetworkError(
                f"from_torch: {name} is in training mode, where its batch normalization {norms[0]!r} normalizes by "
                "each batch's own statistics; call module.eval() to read it with its running statistics"
            )
    parameter = next(iter(module.parameters()), None)
    dtype = torch.float64 if parameter is None else parameter.dtype
    n_x = int(np.prod(state_shape))
    columns = torch.as_tensor(flat_input_columns(input_order, n_x, n_inputs)) if layout == "flat" else None

    def arguments(x, u):
        x, u = torch.as_tensor(x, dtype=dtype), torch.as_tensor(u, dtype=dtype)
        return (torch.cat([x.reshape(len(x), n_x), u], dim=1)[:, columns],) if layout == "flat" else (x, u)

    def reference(x, u):
        with torch.no_grad(), _evaluation_mode(module):
            out = module(*arguments(x, u))
        out = np.asarray(out.detach().cpu().double().numpy()).reshape(x.shape)
        return out + x if residual else out

    example = arguments(np.zeros((1, *state_shape)), np.zeros((1, n_inputs)))
    buffer = io.BytesIO()
    try:
        with warnings.catch_warnings(), _evaluation_mode(module):
            warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
            torch.onnx.export(
                module,
                example,
                buffer,
                dynamo=False,
                input_names=INPUT_NAMES[layout],
                output_names=["x_next"],
            )
    except Exception as exc:
        hint = (
            "; a module taking (x, u) needs layout='two-input'"
            if layout == "flat" and "positional argument" in str(exc)
            else ""
        )
        raise UnsupportedNetworkError(
            f"from_torch: torch.onnx.export cannot trace {name}: {first_line(exc)}{hint}"
        ) from None
    return TorchGraph(buffer.getvalue(), f"torch module {name}", reference, dtype == torch.float64)

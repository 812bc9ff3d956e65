"""An ONNX graph of a feed-forward network read into the library's layer description.

The graph is evaluated symbolically: every tensor is held as an affine function of the output of
the last activation and of the network input, as a stack of rows — row 0 its constant part, then
its coefficient of each entry of that output, then of each entry of the input — with the ONNX
batch dimension standing for the rows. An affine
node (Gemm, MatMul, Conv, Add or Mul by a constant, Reshape, ...) is then its own numpy
computation on that stack (the constant row gets the bias, the other rows do not), and an
activation closes one dense layer of the description. So whatever mix of normalizations,
reshapes, convolutions and concatenations a module writes between two activations becomes one
exact affine map, computed in float64. Each node is read by the reader of its op type's family
(`NODE_READERS`: affine maps, layout, constants and shape arithmetic, activations), as OMLT's parser
dispatches; an op type not in that table is refused.

What this reads: a chain — each activation's input depends on the previous activation's output
and, if need be, on the network input again (a skip connection from the input, such as the plant
inputs joined after the convolutions: the layer's `input_weight`). Skips between hidden layers,
products of two network values and every other operator are refused in one line naming the node.
Conv layers become dense (banded) layers; the embeddings write and differentiate only their
nonzero weights.

Input layouts (plant units): "flat" — one input (batch, n_states + n_inputs), the state flattened
fields x nodes row-major, then the inputs; "two-input" — the state (batch, fields, nodes) and the
inputs (batch, n_inputs) as two named graph inputs. The output is x_{k+1} (or x_{k+1} - x_k for a
residual network), n_states values per batch row in the same order, any shape.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import UnsupportedNetworkError
from ..user_files import checked_path
from .activations import ONNX_OPS, SELU_ALPHA, SELU_SCALE, Activation
from .description import MAX_PARAMETERS, Layer, LayerNorm, NetworkDescription, Scaling


@dataclass(eq=False)
class _Affine:
    """values[0] + sum_i values[1 + i] h_i + sum_j values[1 + n_h + j] v_j: affine in the output h of
    layer `base` and in the network input v (for base 0, h is v and those rows are not repeated)."""

    base: int
    values: np.ndarray


@dataclass(eq=False)
class _Activated:
    """act(pre), not yet a layer: a Sigmoid may turn out to be half of a SiLU (x * Sigmoid(x))."""

    pre: _Affine
    activation: Activation | None  # None: a layer normalization not (yet) followed by an activation
    node: str
    output: _Affine | None = field(default=None)
    norm: LayerNorm | None = None

    @property
    def name(self) -> str:
        return "" if self.activation is None else self.activation.name


class _Reader:
    """The graph's values, node by node (`run`): constants as arrays, values computed from the input as
    `_Affine`, and the layers closed so far; each node is read by its op type's reader (`NODE_READERS`)."""

    def __init__(self, model, n_states: int, n_inputs: int, inputs: dict[str, tuple[np.ndarray, tuple]]):
        from onnx import numpy_helper

        self.graph = model.graph
        self.n = n_states + n_inputs
        #: per layer: (W on the previous layer's output, W_in on the network input or None, bias, activation,
        #: layer norm or None)
        self.layers: list[
            tuple[np.ndarray, np.ndarray | None, np.ndarray, Activation | None, LayerNorm | None]
        ] = []
        self.widths = [self.n]  # of each base's values: the network input, then each layer's output
        self.values: dict[str, object] = {
            t.name: _numeric(numpy_helper.to_array(t)) for t in self.graph.initializer
        }
        eye = np.eye(self.n)
        for name, (columns, shape) in inputs.items():  # columns: which of [x flat, u] each entry holds
            rows = np.concatenate([np.zeros((1, len(columns))), eye[:, columns]])
            self.values[name] = _Affine(0, rows.reshape(1 + self.n, *shape))

    # ---- layers ------------------------------------------------------------------------------
    def close_layer(self, pre: _Affine, activation, where: str, norm: LayerNorm | None = None) -> _Affine:
        """Close a layer act(norm(W h + W_in v + b)) on the previous layer's output h (and the network input
        v); its output is the new base."""
        pre = self._lift(pre, len(self.layers), where)
        shape = pre.values.shape[1:]
        width = int(np.prod(shape))
        rows = pre.values.reshape(len(pre.values), width)
        n_h = self.widths[pre.base]
        weight, input_weight = rows[1 : 1 + n_h].T.copy(), rows[1 + n_h :].T.copy()
        self.layers.append(
            (weight, input_weight if input_weight.any() else None, rows[0].copy(), activation, norm)
        )
        self.widths.append(width)
        identity = np.concatenate([np.zeros((1, width)), np.eye(width), np.zeros((self.n, width))])
        return _Affine(len(self.layers), identity.reshape(len(identity), *shape))

    def _lift(self, value: _Affine, base: int, where: str) -> _Affine:
        """`value` written over layer `base`'s output: the same value if it is, one of the network input
        with zero coefficients on that output; anything else is a skip between hidden layers."""
        if value.base == base:
            return value
        if value.base != 0:
            raise UnsupportedNetworkError(
                f"{where} takes the output of layer {value.base} where layer {base} came after it (a skip "
                "connection between hidden layers or a parallel branch); only chains of layers, with skips "
                "from the network input, are read"
            )
        zeros = np.zeros((self.widths[base], *value.values.shape[1:]))
        return _Affine(base, np.concatenate([value.values[:1], zeros, value.values[1:]]))

    def common_base(self, values, where):
        """The affine `values` written over one base: the latest layer among theirs."""
        base = max(v.base for v in values)
        return [self._lift(v, base, where) for v in values]

    def affine(self, value) -> _Affine | np.ndarray:
        """The value itself, or the output of the layer a pending activation closes (made once)."""
        if isinstance(value, _Composed):
            raise UnsupportedNetworkError(
                f"node {value.node!r}: Tanh of a Softplus is read only as half of a Mish, x * Tanh(Softplus(x))"
            )
        if isinstance(value, _Activated):
            if value.output is None:
                value.output = self.close_layer(
                    value.pre, value.activation, f"node {value.node!r}", value.norm
                )
            return value.output
        return value

    # ---- nodes -------------------------------------------------------------------------------
    def run(self, output_name: str):
        for index, node in enumerate(self.graph.node):
            where = f"node {node.name or '#' + str(index)!r} ({node.op_type})"
            read = NODE_READERS.get(node.op_type)
            if read is None:
                raise UnsupportedNetworkError(
                    f"{where} is not supported; supported operators: {', '.join(SUPPORTED_OPS)}"
                )
            try:
                inputs = [self.values[name] if name else None for name in node.input]
                out = read(_Node(self, node.op_type, node.name or where, where, _attributes(node), inputs))
            except UnsupportedNetworkError:
                raise
            except (ValueError, IndexError, KeyError) as exc:
                raise UnsupportedNetworkError(f"{where} cannot be read: {exc}") from None
            self.values[node.output[0]] = out
        return self.affine(self.values[output_name])


def _attributes(node) -> dict:
    """The node's attributes; ONNX stores float ones in float32, so each is read back as the shortest
    decimal that gives the same float32 (LeakyReLU(0.1) gets 0.1, not 0.10000000149)."""
    from onnx import helper

    values = {a.name: helper.get_attribute_value(a) for a in node.attribute}
    return {
        k: float(np.format_float_positional(np.float32(v), unique=True)) if isinstance(v, float) else v
        for k, v in values.items()
    }


@dataclass(eq=False)
class _Node:
    """One node as its reader sees it: its op type, its name (or position), where it is (for messages),
    its attributes, and its inputs' values as they are (`inputs`: an activation may still be pending)
    or with pending activations closed into layers (`args`, made on first use)."""

    reader: _Reader
    op: str
    name: str
    where: str
    attrs: dict
    inputs: list

    @cached_property
    def args(self) -> list:
        return [a if a is None else self.reader.affine(a) for a in self.inputs]


# ---- helpers of the node readers ---------------------------------------------------------------
def _numeric(array: np.ndarray) -> np.ndarray:
    """A stored tensor as float64, or as int64 where it holds integers: slice bounds, shapes and axes
    keep their exact values (INT64_MAX, an open slice end, has no float64 twin)."""
    kind = np.asarray(array).dtype.kind
    return np.asarray(array, dtype=np.int64 if kind in "iub" else np.float64)


def _constant(value, where, what):
    if isinstance(value, _Affine):
        raise UnsupportedNetworkError(f"{where}: {what} must be a constant, not computed from the input")
    return value


def _apply(where, fn, value, constants=()):
    """fn (affine in its argument) of an affine value, or of a constant."""
    for c in constants:
        if isinstance(c, _Affine):
            raise UnsupportedNetworkError(f"{where}: its weights must be constants")
    if not isinstance(value, _Affine):
        return fn(value)
    full = fn(value.values)
    offset = fn(np.zeros((1, *value.values.shape[1:])))
    full[1:] -= offset
    return _Affine(value.base, full)


#: x * f(x) as one activation: f's name (a pending activation of x) -> the product's
_PRODUCTS = {"sigmoid": "silu", "tanh(softplus)": "mish"}


def _silu(inputs):
    """x * Sigmoid(x) (silu) or x * Tanh(Softplus(x)) (mish, as the TorchScript exporter writes it), in
    either order, as one activation (None if the product is not one)."""
    for a, b in (inputs, inputs[::-1]):
        if (
            isinstance(b, (_Activated, _Composed))
            and b.name in _PRODUCTS
            and b.output is None
            and (a.output if isinstance(a, _Activated) else a) is b.pre
        ):
            return _Activated(b.pre, Activation(_PRODUCTS[b.name]), b.node)
    return None


@dataclass(eq=False)
class _Composed:
    """Tanh(Softplus(x)), not yet known to be half of a Mish (x * Tanh(Softplus(x))); used any other
    way it is refused, as the two layers it would be have no affine map between them."""

    pre: _Affine
    name: str
    node: str
    output: None = None


def _mish(n: _Node, inner: _Activated, outer: Activation):
    """Tanh of a pending Softplus: the half of a Mish that waits for its product with x."""
    if outer.name == "tanh" and inner.name == "softplus" and inner.norm is None:
        return _Composed(inner.pre, "tanh(softplus)", n.name)
    return None


# ---- constants and shape arithmetic --------------------------------------------------------------
def _read_constant(n: _Node):
    from onnx import numpy_helper

    if "value" not in n.attrs:
        raise UnsupportedNetworkError(f"{n.where}: only a tensor `value` is read")
    return _numeric(numpy_helper.to_array(n.attrs["value"]))


#: computed on constants only: the shape arithmetic exporters write for expand() and repeat()
CONSTANT_OPS = {
    "ConstantOfShape": lambda shape, value=None: np.full(
        np.asarray(shape, dtype=int), 0.0 if value is None else value
    ),
    "Equal": np.equal,
    "Where": np.where,
}


def _read_on_constants(n: _Node):
    from onnx import numpy_helper

    if any(isinstance(a, (_Affine, _Activated)) for a in n.inputs):
        raise UnsupportedNetworkError(
            f"{n.where} is read on constants only, not on values computed from the input"
        )
    compute = CONSTANT_OPS[n.op]
    if n.op == "ConstantOfShape" and "value" in n.attrs:
        return _numeric(compute(*n.inputs, numpy_helper.to_array(n.attrs["value"]).ravel()[0]))
    return _numeric(compute(*n.inputs))


def _read_shape(n: _Node):
    """Shape of a value: the batch read as 1, as every other node reads it."""
    shape = getattr(n.inputs[0], "pre", n.inputs[0])
    shape = (1, *shape.values.shape[1:]) if isinstance(shape, _Affine) else np.shape(shape)
    return np.asarray(shape[n.attrs.get("start", 0) : n.attrs.get("end")], dtype=np.int64)


def _read_gather(n: _Node):
    data, indices = (_constant(a, n.where, "its data and indices") for a in n.args[:2])
    return np.take(data, indices.astype(int), axis=n.attrs.get("axis", 0))


# ---- affine maps ---------------------------------------------------------------------------------
def _read_gemm(n: _Node):
    a, b = n.args[0], n.args[1]
    c = n.args[2] if len(n.args) > 2 else None
    attrs = n.attrs
    if attrs.get("transA", 0):
        raise UnsupportedNetworkError(f"{n.where}: transA = 1 (a transposed batch) is not read")
    alpha, beta = attrs.get("alpha", 1.0), attrs.get("beta", 1.0)
    b = b.T if attrs.get("transB", 0) else b
    bias = 0.0 if c is None else beta * c
    return _apply(n.where, lambda v: alpha * (v @ b) + bias, a, constants=(b, c))


#: op type -> (the operation, whether it is affine in its right operand, whether two values may enter)
ARITHMETIC: dict[str, tuple[Callable[..., Any], bool, bool]] = {
    "MatMul": (np.matmul, True, False),
    "Add": (np.add, True, True),
    "Sub": (np.subtract, True, True),
    "Mul": (np.multiply, True, False),
    "Div": (
        lambda a, b: np.trunc(np.divide(a, b)).astype(np.int64) if _integers(a, b) else np.divide(a, b),
        False,
        False,
    ),
}


def _integers(*values) -> bool:
    """Whether every value is an integer constant (ONNX's integer arithmetic: a Div truncates)."""
    return all(isinstance(v, np.ndarray) and v.dtype.kind == "i" for v in values)


def _read_arithmetic(n: _Node):
    """fn(left, right) where at most one side is computed from the input, or (Add, Sub) both are, on
    one base; a Mul may instead be x * Sigmoid(x), one silu activation."""
    if n.op == "Mul" and (silu := _silu(n.inputs)) is not None:
        return silu
    fn, right_linear, additive = ARITHMETIC[n.op]
    left, right = n.args
    where = n.where
    if isinstance(left, _Affine) and isinstance(right, _Affine):
        if not additive:
            raise UnsupportedNetworkError(
                f"{where} multiplies two values computed from the input (not an affine map)"
            )
        left, right = n.reader.common_base([left, right], where)
        if left.values.ndim != right.values.ndim:
            raise UnsupportedNetworkError(f"{where} adds tensors of different ranks")
        return _Affine(left.base, fn(left.values, right.values))
    if isinstance(left, _Affine):
        return _apply(where, lambda v: fn(v, right), left)
    if isinstance(right, _Affine):
        if not right_linear:
            raise UnsupportedNetworkError(f"{where} divides by a value computed from the input")
        return _apply(where, lambda v: fn(left, v), right)
    return fn(left, right)


def _read_neg(n: _Node):
    return _apply(n.where, np.negative, n.args[0])


def _read_batch_norm(n: _Node):
    """Inference-mode batch normalization over axis 1: affine, with the running statistics."""
    where = n.where
    if n.attrs.get("training_mode", 0):
        raise UnsupportedNetworkError(f"{where}: training mode (batch statistics) is not an affine map")
    x, *statistics = n.args
    scale, bias, mean, var = (_constant(a, where, "its statistics") for a in statistics)
    eps = n.attrs.get("epsilon", 1e-5)

    def normalize(v):
        shape = (1, -1) + (1,) * (v.ndim - 2)
        return (v - mean.reshape(shape)) / np.sqrt(var.reshape(shape) + eps) * scale.reshape(
            shape
        ) + bias.reshape(shape)

    return _apply(where, normalize, x)


def _read_conv(n: _Node):
    """Conv over one spatial axis (1-D, or 2-D with height 1), any padding, stride and dilation."""
    where, attrs = n.where, n.attrs
    x, weight, bias = (*n.args, None)[:3]
    weight = _constant(weight, where, "the kernel")
    if attrs.get("group", 1) != 1:
        raise UnsupportedNetworkError(f"{where}: grouped convolutions are not read")
    two_d = weight.ndim == 4
    if weight.ndim not in (3, 4) or (two_d and weight.shape[2] != 1):
        raise UnsupportedNetworkError(f"{where}: only 1-D convolutions, or 2-D ones with height 1, are read")
    pads = list(attrs.get("pads", [0] * (2 * (weight.ndim - 2))))
    if two_d and (pads[0] or pads[2]):
        raise UnsupportedNetworkError(f"{where}: a 2-D convolution must not pad its height")
    if attrs.get("auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET"):
        raise UnsupportedNetworkError(f"{where}: auto_pad is not read; export with explicit pads")
    stride = attrs.get("strides", [1] * (weight.ndim - 2))[-1]
    dilation = attrs.get("dilations", [1] * (weight.ndim - 2))[-1]
    left, right = (pads[1], pads[3]) if two_d else (pads[0], pads[1])
    kernel = weight[:, :, 0] if two_d else weight

    height = np.shape(x.values if isinstance(x, _Affine) else x)[2] if two_d else 1
    if height != 1:
        raise UnsupportedNetworkError(
            f"{where}: a 2-D convolution is read on inputs of height 1, not {height}"
        )

    def conv(v):
        v = v[:, :, 0] if two_d else v
        v = np.pad(v, ((0, 0), (0, 0), (left, right)))
        span = dilation * (kernel.shape[2] - 1) + 1
        windows = np.lib.stride_tricks.sliding_window_view(v, span, axis=2)[:, :, ::stride, ::dilation]
        out = np.einsum("bclk,ock->bol", windows, kernel)
        if bias is not None:
            out = out + bias[None, :, None]
        return out[:, :, None] if two_d else out

    return _apply(where, conv, x, constants=(bias,))


# ---- layout: moving values about without computing -----------------------------------------------
def _read_identity(n: _Node):
    return n.args[0]


def _read_cast(n: _Node):
    value, to_float = n.args[0], n.attrs.get("to") in (1, 10, 11, 16)  # float, float16, double, bfloat16
    if isinstance(value, _Affine):
        if not to_float:
            raise UnsupportedNetworkError(f"{n.where}: a cast to a non-float type is read on constants only")
        return value
    return np.asarray(value, dtype=np.float64) if to_float else np.asarray(value).astype(np.int64)


def _reshape(where, value, target: list[int]):
    """Reshape with ONNX's rules (0 copies a dimension, one -1 is inferred); axis 0 is the batch, so
    a fixed size there (the batch size the graph was exported with) is read as the batch."""
    if not isinstance(value, _Affine):
        return value.reshape([value.shape[i] if t == 0 else t for i, t in enumerate(target)])
    shape = value.values.shape
    rest = [shape[i] if t == 0 and i < len(shape) else t for i, t in enumerate(target)][1:]
    try:
        return _Affine(value.base, value.values.reshape(len(value.values), *rest))
    except ValueError:
        raise UnsupportedNetworkError(
            f"{where} reshapes {list(shape[1:])} values per batch row to {rest}"
        ) from None


def _read_reshape(n: _Node):
    return _reshape(n.where, n.args[0], [int(s) for s in _constant(n.args[1], n.where, "the shape")])


def _read_flatten(n: _Node):
    value = n.args[0]
    if n.attrs.get("axis", 1) not in (1, 1 - np.ndim(getattr(value, "values", value))):
        raise UnsupportedNetworkError(f"{n.where}: only axis 1 (keeping the batch) is read")
    return _reshape(n.where, value, [0, -1])


def _read_concat(n: _Node):
    where, args, axis = n.where, n.args, n.attrs["axis"]
    affine = [a for a in args if isinstance(a, _Affine)]
    if not affine:
        return np.concatenate(args, axis=axis)
    ndim = affine[0].values.ndim
    if axis % ndim == 0:
        raise UnsupportedNetworkError(f"{where} concatenates along the batch dimension (axis 0)")
    lifted = n.reader.common_base(affine, where)
    rows, values = len(lifted[0].values), iter(lifted)
    parts = []
    for a in args:
        if isinstance(a, _Affine):
            parts.append(next(values).values)
        elif len(a) == 1:  # a constant block: in the constant row only
            parts.append(np.concatenate([a, np.zeros((rows - 1, *a.shape[1:]))]))
        else:
            raise UnsupportedNetworkError(f"{where} joins a constant with a batch size of its own")
    return _Affine(max(a.base for a in affine), np.concatenate(parts, axis=axis))


def _read_squeeze(n: _Node):
    """Unsqueeze or Squeeze, the axes an attribute (older opsets) or the second input."""
    value, axes = n.args[0], n.attrs.get("axes")
    if axes is None and len(n.args) > 1 and n.args[1] is not None:
        axes = _constant(n.args[1], n.where, "the axes").astype(int).tolist()
    if not isinstance(value, _Affine):
        return np.expand_dims(value, axes) if n.op == "Unsqueeze" else np.squeeze(value, tuple(axes or ()))
    if axes is None or 0 in axes:
        raise UnsupportedNetworkError(f"{n.where} must name its axes, and not the batch axis 0")
    fn = np.expand_dims if n.op == "Unsqueeze" else np.squeeze
    return _Affine(value.base, fn(value.values, tuple(axes)))


def _read_transpose(n: _Node):
    perm = n.attrs.get("perm")
    if perm is None or perm[0] != 0:
        raise UnsupportedNetworkError(f"{n.where} moves the batch dimension (axis 0)")
    return _apply(n.where, lambda v: np.transpose(v, perm), n.args[0])


def _read_broadcast(n: _Node):
    """Expand (broadcast to `shape`) or Tile (repeat `shape` times), never along the batch."""
    where, value = n.where, n.args[0]
    shape = _constant(n.args[1], where, "the shape").astype(int)
    if not isinstance(value, _Affine):
        return np.tile(value, shape) if n.op == "Tile" else value * np.ones(shape)
    rank = value.values.ndim
    if len(shape) > rank or (n.op == "Tile" and shape[0] != 1):
        raise UnsupportedNetworkError(f"{where} adds or repeats along the batch dimension (axis 0)")
    if n.op == "Tile":
        return _Affine(value.base, np.tile(value.values, (1, *shape[1:])))
    shape = (1,) * (rank - len(shape)) + tuple(shape)
    out = np.broadcast_shapes((1, *value.values.shape[1:]), shape)
    if out[0] != 1:
        raise UnsupportedNetworkError(f"{where} expands the batch dimension (axis 0)")
    return _Affine(value.base, np.broadcast_to(value.values, (len(value.values), *out[1:])).copy())


def _read_slice(n: _Node):
    """Slice with constant bounds (ONNX's rules, negative and out-of-range bounds clipped by Python's),
    never along the batch of a value computed from the input."""
    where = n.where
    value, starts, ends, axes, steps = (*n.args, None, None)[:5]
    starts, ends = (np.asarray(_constant(a, where, "its bounds"), dtype=np.int64) for a in (starts, ends))
    rank = np.ndim(value.values if isinstance(value, _Affine) else value)
    axes = range(len(starts)) if axes is None else _constant(axes, where, "its axes").astype(int)
    steps = [1] * len(starts) if steps is None else _constant(steps, where, "its steps").astype(int)
    index = [slice(None)] * rank
    for axis, start, end, step in zip(axes, starts, ends, steps):
        axis %= rank
        if axis == 0 and isinstance(value, _Affine):
            raise UnsupportedNetworkError(f"{where} slices the batch dimension (axis 0)")
        index[axis] = slice(int(start), int(end), int(step))  # Python clips them as ONNX does
    if isinstance(value, _Affine):
        return _Affine(value.base, value.values[tuple(index)])
    return value[tuple(index)]


# ---- activations: each closes a layer once its output is used --------------------------------------
ACTIVATION_OPS = {op: name for name, op in ONNX_OPS.items()} | {"Silu": "silu", "Swish": "silu"}


def _activation_of(n: _Node) -> Activation:
    """The activation a node applies, its parameters read from its attributes (Clip's from its inputs)."""
    attrs = n.attrs
    if n.op == "Swish" and attrs.get("alpha", 1.0) != 1.0:
        raise UnsupportedNetworkError(
            f"{n.where}: Swish with alpha = {attrs['alpha']:g} (only x * sigmoid(x))"
        )
    if n.op == "Selu" and (
        not math.isclose(attrs.get("alpha", SELU_ALPHA), SELU_ALPHA, rel_tol=1e-6)
        or not math.isclose(attrs.get("gamma", SELU_SCALE), SELU_SCALE, rel_tol=1e-6)
    ):
        raise UnsupportedNetworkError(f"{n.where}: Selu with other constants than torch's SELU is not read")
    if n.op == "Gelu":
        approximate = attrs.get("approximate", b"none")
        approximate = approximate.decode() if isinstance(approximate, bytes) else approximate
        return Activation("gelu_tanh" if approximate == "tanh" else "gelu")
    if n.op == "Clip":  # min and max as inputs (opset 11 on) or attributes (before), absent ends open
        ends = [
            None if a is None else float(np.ravel(_constant(a, n.where, "its min and max"))[0])
            for a in n.inputs[1:3]
        ]
        low, high = (*ends, None, None)[:2]
        low, high = attrs.get("min", low), attrs.get("max", high)
        if low is None and high is None:
            raise UnsupportedNetworkError(f"{n.where}: a Clip without min or max does nothing to read")
        if high is None:  # max(z, low) = low + relu(z - low): a bias on each side of a relu
            if low != 0.0:
                raise UnsupportedNetworkError(f"{n.where}: a Clip with only a min other than 0 is not read")
            return Activation("relu")
        return Activation("hardtanh", -math.inf if low is None else low, high)
    name = ACTIVATION_OPS[n.op]
    return Activation(name, attrs.get("alpha") if name in ("leaky_relu", "elu") else None)


def _read_activation(n: _Node):
    activation = _activation_of(n)
    pre = n.inputs[0]
    if isinstance(pre, _Activated) and pre.output is None and pre.activation is None:  # after a layer norm
        return _Activated(pre.pre, activation, n.name, norm=pre.norm)
    if isinstance(pre, _Activated) and pre.output is None and (mish := _mish(n, pre, activation)) is not None:
        return mish
    pre = n.args[0]
    if not isinstance(pre, _Affine):  # of a constant: a constant
        return activation.numpy(pre)
    return _Activated(pre, activation, n.name)


def _read_layer_norm(n: _Node):
    """LayerNormalization over the last axis of a layer's values (torch's LayerNorm(width)): the layer's
    normalization, its activation (if one follows) applied after it."""
    where, attrs = n.where, n.attrs
    value, scale, bias = (*n.args, None)[:3]
    if not isinstance(value, _Affine):
        raise UnsupportedNetworkError(f"{where}: only a value computed from the input is normalized")
    width = value.values.shape[-1]
    axis = attrs.get("axis", -1)
    if value.values.ndim != 2 or axis not in (-1, 1):
        raise UnsupportedNetworkError(
            f"{where}: only a normalization over a flat layer's values (the last axis) is read"
        )
    gamma = np.broadcast_to(_constant(scale, where, "its scale"), (width,)).astype(float)
    beta = (
        np.zeros(width)
        if bias is None
        else np.broadcast_to(_constant(bias, where, "its bias"), (width,)).astype(float)
    )
    return _Activated(
        value, None, n.name, norm=LayerNorm(gamma.copy(), beta.copy(), float(attrs.get("epsilon", 1e-5)))
    )


#: op type -> its reader, one per family (affine maps, layout, constants, activations), as OMLT's parser
#: dispatches; a reader takes a `_Node` and gives the node's value
NODE_READERS = {
    "Gemm": _read_gemm,
    **dict.fromkeys(ARITHMETIC, _read_arithmetic),
    "Neg": _read_neg,
    "Conv": _read_conv,
    "BatchNormalization": _read_batch_norm,
    "LayerNormalization": _read_layer_norm,
    "Flatten": _read_flatten,
    "Reshape": _read_reshape,
    "Concat": _read_concat,
    "Identity": _read_identity,
    "Unsqueeze": _read_squeeze,
    "Squeeze": _read_squeeze,
    "Transpose": _read_transpose,
    "Constant": _read_constant,
    "Expand": _read_broadcast,
    "Tile": _read_broadcast,
    "Slice": _read_slice,
    "Cast": _read_cast,
    "Shape": _read_shape,
    "Gather": _read_gather,
    **dict.fromkeys(CONSTANT_OPS, _read_on_constants),
    **dict.fromkeys(ACTIVATION_OPS, _read_activation),
}
SUPPORTED_OPS = tuple(NODE_READERS)


#: the most values the stored tensors (initializers and Constants) of a graph may claim together: the
#: cap on a network's parameters
MAX_TENSOR_VALUES = MAX_PARAMETERS


def _graph_tensors(graph):
    """Every tensor stored in a graph: its initializers and its Constant nodes' values (subgraphs are
    refused by the reader, so only the top level holds data that is read)."""
    yield from graph.initializer
    for node in graph.node:
        for attribute in node.attribute:
            if attribute.HasField("t"):
                yield attribute.t


def load_tensor_data(model, folder: Path | None) -> None:
    """Check every stored tensor's claimed size before any is turned into an array, and read the data
    of tensors kept in external files (`onnx.save_model(..., save_as_external_data=True)`) into the
    model, in place.

    The tensors may claim at most `MAX_TENSOR_VALUES` values together. External data must lie in a regular file in
    the model's own folder (or below it): a location that is absolute or goes up (`..`) is refused, as
    is one outside `folder` once links are followed, or an offset and length outside the file. A graph
    given as bytes (no folder) cannot have external data."""
    from onnx import TensorProto, helper
    from onnx.external_data_helper import ExternalDataInfo, uses_external_data

    total = 0
    for tensor in _graph_tensors(model.graph):
        dims = list(tensor.dims)
        count = math.prod(dims)
        total += count
        if any(d < 0 for d in dims) or total > MAX_TENSOR_VALUES:
            raise UnsupportedNetworkError(
                f"tensor {tensor.name!r} claims dims {dims} ({count:.3g} values; {total:.3g} with the tensors "
                f"before it); at most {MAX_TENSOR_VALUES:,} values are read"
            )
        if not uses_external_data(tensor):
            continue
        info = ExternalDataInfo(tensor)
        location = Path(info.location)
        where = f"tensor {tensor.name!r} has its data in {info.location!r}"
        if folder is None:
            raise UnsupportedNetworkError(
                f"{where}, but a graph given as bytes has no folder to read it from"
            )
        if not info.location or location.is_absolute() or ".." in location.parts:
            raise UnsupportedNetworkError(
                f"{where}: external data must be a relative path inside the model's folder (no absolute path, no '..')"
            )
        path = (folder / location).resolve()
        if not path.is_relative_to(folder.resolve()):
            raise UnsupportedNetworkError(f"{where}, which leads outside the model's folder")
        itemsize = helper.tensor_dtype_to_np_dtype(tensor.data_type).itemsize
        size = count * itemsize
        length = size if info.length is None else info.length
        offset = info.offset or 0
        checked_path(path, f"{where}: the file", 2**63, UnsupportedNetworkError)  # only length is read
        if length != size or path.stat().st_size < offset + length:
            raise UnsupportedNetworkError(
                f"{where}: offset {offset} and length {length} do not give the {size} bytes of {count} values"
            )
        with open(path, "rb") as fh:
            fh.seek(offset)
            tensor.raw_data = fh.read(length)
        tensor.data_location = TensorProto.DEFAULT
        del tensor.external_data[:]


def graph_inputs(model) -> list:
    """The graph's real inputs: those that are not initializers (older exporters list both)."""
    initializers = {t.name for t in model.graph.initializer}
    return [i for i in model.graph.input if i.name not in initializers]


def flat_input_columns(input_order, n_x: int, n_u: int) -> np.ndarray:
    """Which value of [x flat, u] each entry of a flat graph input holds: `input_order` ["x", "u"] (the
    default), ["u", "x"], or a permutation of 0 .. n_x + n_u - 1 (entry j holds value input_order[j])."""
    blocks = {"x": np.arange(n_x), "u": np.arange(n_x, n_x + n_u)}
    order = ["x", "u"] if input_order is None else list(input_order)
    if sorted(map(str, order)) == ["u", "x"]:
        return np.concatenate([blocks[b] for b in order])
    if any(isinstance(i, bool) or not isinstance(i, (int, np.integer)) for i in order) or sorted(
        order
    ) != list(range(n_x + n_u)):
        raise UnsupportedNetworkError(
            f"input_order must be ['x', 'u'], ['u', 'x'] or a permutation of 0 .. {n_x + n_u - 1} (the "
            f"{n_x} states flattened, then the {n_u} inputs), got {order!r}"
        )
    return np.asarray(order, dtype=int)


def describe_onnx(
    model,
    plant,
    *,
    residual: bool = False,
    state_input: str | None = None,
    control_input: str | None = None,
    input_order=None,
) -> NetworkDescription:
    """The layer description of an ONNX model (an `onnx.ModelProto`) for `plant`.

    Default layout: one graph input of n_states + n_inputs values per batch row, in `input_order`
    (`flat_input_columns`); with `state_input` and `control_input`, the two named inputs (batch,
    fields, nodes) and (batch, n_inputs)."""
    n_fields, n_nodes = plant.state_shape
    n_x, n_u = n_fields * n_nodes, plant.n_inputs
    inputs = graph_inputs(model)
    names = [i.name for i in inputs]
    if (state_input is None) != (control_input is None):
        raise UnsupportedNetworkError(
            "give both state_input and control_input (the two-input layout), or neither"
        )
    if state_input is None:
        if len(inputs) != 1:
            raise UnsupportedNetworkError(
                f"the graph has inputs {names}: the flat layout takes one input of {n_x + n_u} values "
                "(states then inputs); name the state and control inputs for the two-input layout"
            )
        layout = {names[0]: (flat_input_columns(input_order, n_x, n_u), (n_x + n_u,))}
    else:
        missing = [n for n in (state_input, control_input) if n not in names]
        if missing or len(names) != 2:
            raise UnsupportedNetworkError(
                f"the graph has inputs {names}; the two-input layout needs exactly {state_input!r} and {control_input!r}"
            )
        if input_order is not None:
            raise UnsupportedNetworkError(
                "input_order is for the flat layout; the two-input layout names its inputs"
            )
        layout = {
            state_input: (np.arange(n_x), (n_fields, n_nodes)),
            control_input: (np.arange(n_x, n_x + n_u), (n_u,)),
        }
    for graph_input in inputs:
        _check_declared_shape(graph_input, layout[graph_input.name][1])
    if len(model.graph.output) != 1:
        raise UnsupportedNetworkError(
            f"the graph has {len(model.graph.output)} outputs; it must have one (the next state)"
        )
    reader = _Reader(model, n_x, n_u, layout)
    out = reader.run(model.graph.output[0].name)
    if not isinstance(out, _Affine):
        raise UnsupportedNetworkError("the graph's output does not depend on its inputs")
    out = reader.close_layer(out, None, "the output")
    if int(np.prod(out.values.shape[1:])) != n_x:
        raise UnsupportedNetworkError(
            f"the output has {int(np.prod(out.values.shape[1:]))} values per batch row; plant {plant.NAME!r} "
            f"has {n_x} states ({n_fields} fields x {n_nodes} nodes)"
        )
    if residual:  # x_{k+1} = x_k + the graph's output: the output layer also takes x_k from the input
        weight, input_weight, bias, activation, norm = reader.layers[-1]
        identity = np.eye(n_x, n_x + n_u)
        reader.layers[-1] = (
            weight,
            identity if input_weight is None else input_weight + identity,
            bias,
            activation,
            norm,
        )
    return _scaled_description(reader.layers, plant)


def _check_declared_shape(graph_input, expected: tuple[int, ...]):
    dims = graph_input.type.tensor_type.shape.dim
    declared = [d.dim_value if d.HasField("dim_value") else None for d in dims]
    if dims and (
        len(declared) != 1 + len(expected)
        or any(d is not None and d != e for d, e in zip(declared[1:], expected))
    ):
        raise UnsupportedNetworkError(
            f"graph input {graph_input.name!r} is declared {['batch', *declared[1:]]}, expected (batch, "
            f"{', '.join(map(str, expected))})"
        )


def _scaled_description(layers, plant) -> NetworkDescription:
    """The layers in the description's units: what takes the network input v takes it scaled to
    [-1, 1] over the plant's box (v = mid + half r0), and the last layer gives the output in those
    units (`Scaling`), both folded into the weights."""
    scaling = Scaling.from_plant(plant)
    lo = np.concatenate([scaling.x_lo.ravel(), scaling.u_lo])
    hi = np.concatenate([scaling.x_hi.ravel(), scaling.u_hi])
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    out_mid = (scaling.x_lo.ravel() + scaling.x_hi.ravel()) / 2
    out_half = (scaling.x_hi.ravel() - scaling.x_lo.ravel()) / 2
    folded = []
    for index, (weight, input_weight, bias, activation, norm) in enumerate(layers):
        if index == 0:
            weight, bias = weight * half, bias + weight @ mid
        if input_weight is not None:
            input_weight, bias = input_weight * half, bias + input_weight @ mid
        if index == len(layers) - 1:
            bias = (bias - out_mid) / out_half
            weight = weight / out_half[:, None]
            input_weight = None if input_weight is None else input_weight / out_half[:, None]
        folded.append(Layer("dense", weight, bias, activation, input_weight, norm))
    return NetworkDescription("flat", tuple(plant.state_shape), plant.n_inputs, tuple(folded), scaling)

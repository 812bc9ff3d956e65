"""ONNX export of a surrogate in the form OMLT's ONNX reader takes as is, float64.

The graph is the network alone, in scaled units, as OMLT expects it (the scaling lives in OMLT's
`OffsetScaling`): one input `x` (batch, n_states + n_inputs), the state flattened field by field
(row-major, fields x nodes) then the inputs, each mapped to [-1, 1] over the training box; a chain
of `Gemm` (+ `Tanh` / `Sigmoid` / `Softplus`) nodes; one output `x_next` (batch, n_states), the next
state flattened the same way, in [-1, 1] units. Conv1d layers are written as their dense equivalent
(`NetworkDescription.dense_equivalent`): ONNX Runtime has no float64 Conv kernel and OMLT's reader
has no Conv1d, while both handle Gemm.

Next to `OUT.onnx` go the sidecars:
- `OUT.onnx.bounds.json`: the scaled input bounds ([-1, 1] each, the training box) in the format
  of OMLT's `write_onnx_model_with_bounds`, read by `load_onnx_neural_network_with_bounds`;
- `OUT.onnx.scaling.json`: `offset_inputs`, `factor_inputs`, `offset_outputs`, `factor_outputs`
  (lists), the keyword arguments of OMLT's `OffsetScaling`: scaled = (v - offset) / factor.

The model also carries the scaling in its `metadata_props` (key `EXPORT_KEY`, with the format
version), so the `onnx` surrogate recognises a file written here and reads it in plant units
(`in_plant_units`): fed back, it is the network that was exported, not one that takes plant units
as if they were scaled ones. The sidecars must be there and agree, so OMLT and the library read the
same network.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ExistingOutputError, ModelFileError, UnsupportedModelError
from ..safe_writes import write_files
from ..user_files import read_json
from .activations import ONNX_OPS
from .description import NetworkDescription, Scaling

OPSET = 17
BOUNDS_SUFFIX, SCALING_SUFFIX = ".bounds.json", ".scaling.json"
#: the metadata_props key of an export: JSON {"format": EXPORT_FORMAT, "scaling": the scaling sidecar's dict}
EXPORT_KEY, EXPORT_FORMAT = "surrogate_nmpc.export", 1


#: the activations OMLT's ONNX reader takes (its `_ACTIVATION_OP_TYPES`, less LogSoftmax)
OMLT_ACTIVATIONS = ("tanh", "sigmoid", "softplus", "relu")


def onnx_model(description: NetworkDescription):
    """The dense equivalent of the network as a Gemm/activation chain over scaled units."""
    from onnx import helper, numpy_helper

    unreadable = sorted(
        {str(a) for layer in description.layers if (a := layer.activation) and a.name not in OMLT_ACTIVATIONS}
        | {"a layer normalization" for layer in description.layers if layer.norm is not None}
    )
    if unreadable:
        raise UnsupportedModelError(
            f"export: the network uses {', '.join(unreadable)}; OMLT's ONNX reader takes only "
            f"{', '.join(OMLT_ACTIVATIONS)} activations; `export --form plant-units` writes it as one graph "
            "the onnx surrogate reads"
        )
    if any(layer.input_weight is not None for layer in description.layers):
        raise UnsupportedModelError(
            "export: the network has a skip connection from its input (a residual output or a layer that "
            "takes the input again), which a Gemm/activation chain (what OMLT reads) cannot hold; "
            "`export --form plant-units` writes it as one graph the onnx surrogate reads"
        )
    net = description.dense_equivalent()
    initializers, nodes, r = [], [], "x"
    last = len(net.layers) - 1
    for i, layer in enumerate(net.layers):
        for name, value in ((f"W{i}", layer.weight), (f"b{i}", layer.bias)):
            initializers.append(numpy_helper.from_array(np.asarray(value, dtype=np.float64), name))
        z = "x_next" if i == last else f"z{i}"
        # alpha and beta spelled out (OMLT's reader needs them), every node named (it keys nodes by name)
        nodes.append(
            helper.make_node(
                "Gemm", [r, f"W{i}", f"b{i}"], [z], name=f"gemm{i}", alpha=1.0, beta=1.0, transB=1
            )
        )
        r = z
        if layer.activation is not None:
            r = f"r{i + 1}"
            nodes.append(helper.make_node(ONNX_OPS[layer.activation.name], [z], [r], name=f"act{i}"))
    # IR version 8: readable by every ONNX Runtime since 1.10
    return _step_model(net, nodes, initializers, "surrogate_step", "x", OPSET, ir_version=8)


def _step_model(
    net: NetworkDescription, nodes, initializers, name: str, input_name: str, opset: int, ir_version: int
):
    """One step's graph: input `input_name` (batch, n_states + n_inputs), output `x_next` (batch, n_states)."""
    from onnx import TensorProto, helper

    n_states = int(np.prod(net.state_shape))
    graph = helper.make_graph(
        nodes,
        name,
        [helper.make_tensor_value_info(input_name, TensorProto.DOUBLE, ["batch", n_states + net.n_inputs])],
        [helper.make_tensor_value_info("x_next", TensorProto.DOUBLE, ["batch", n_states])],
        initializers,
    )
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", opset)], producer_name="surrogate-nmpc"
    )
    model.ir_version = ir_version
    return model


def offset_scaling(description: NetworkDescription) -> dict[str, list[float]]:
    """The keyword arguments of OMLT's OffsetScaling for the exported graph (flat input order)."""
    s = description.scaling
    lo, hi = np.concatenate([s.x_lo.ravel(), s.u_lo]), np.concatenate([s.x_hi.ravel(), s.u_hi])
    out_lo, out_hi = s.x_lo.ravel(), s.x_hi.ravel()
    return {
        "offset_inputs": ((lo + hi) / 2).tolist(),
        "factor_inputs": ((hi - lo) / 2).tolist(),
        "offset_outputs": ((out_lo + out_hi) / 2).tolist(),
        "factor_outputs": ((out_hi - out_lo) / 2).tolist(),
    }


def scaled_input_bounds(n_inputs: int) -> list[dict]:
    """The bounds sidecar: [-1, 1] for each input, in the format of OMLT's write_input_bounds for a
    list of (lower, upper) pairs."""
    return [{"key": i, "lower_bound": -1.0, "upper_bound": 1.0} for i in range(n_inputs)]


def export_paths(path: str | Path, overwrite: bool = False) -> list[Path]:
    """The files an export to `path` writes, the graph and its two sidecars; an `ExistingOutputError`
    where one of them exists already, unless `overwrite`."""
    paths = [Path(path), Path(f"{path}{BOUNDS_SUFFIX}"), Path(f"{path}{SCALING_SUFFIX}")]
    held = [p.name for p in paths if p.exists()]
    if held and not overwrite:
        raise ExistingOutputError(f"{paths[0]} already exists ({', '.join(held)})", out_flag="--onnx")
    return paths


def export_onnx(description: NetworkDescription, path: str | Path, overwrite: bool = False) -> Path:
    """Write `path` and its two sidecars (`path`.bounds.json, `path`.scaling.json), the three or none,
    replacing files already there only with `overwrite`; returns `path`."""
    import onnx

    paths = export_paths(path, overwrite)
    model = onnx_model(description)
    scaling = offset_scaling(description)
    onnx.helper.set_model_props(
        model, {EXPORT_KEY: json.dumps({"format": EXPORT_FORMAT, "scaling": scaling})}
    )
    onnx.checker.check_model(model, full_check=True)
    paths[0].parent.mkdir(parents=True, exist_ok=True)
    bounds = scaled_input_bounds(len(scaling["offset_inputs"]))
    # onnx.save writes SerializeToString() (the graph is far below protobuf's 2 GB, no external data)
    texts = (json.dumps(bounds), json.dumps(scaling, indent=1))
    write_files(dict(zip(paths, [model.SerializeToString(), *(t.encode("utf-8") for t in texts)])))
    return paths[0]


def in_plant_units(model, path: str | Path | None):
    """`model` itself, or, for a file `export_onnx` wrote (its `EXPORT_KEY` metadata), the same network
    taking and giving plant units: the scaling written around the graph (Sub, Div before it; Mul, Add
    after it), as OMLT's `OffsetScaling` applies it. `path` is where the model was read from (its
    sidecars lie beside it); an export whose sidecars are missing or disagree with its metadata is
    refused in one line, since OMLT would read another network from the same files."""
    import onnx
    from onnx import helper, numpy_helper

    entry = next((p.value for p in model.metadata_props if p.key == EXPORT_KEY), None)
    if entry is None:
        return model
    scaling = _recorded_scaling(entry, path)
    _check_sidecars(path, scaling)
    graph_in, graph_out = (
        _single(model.graph.input, path, "input"),
        _single(model.graph.output, path, "output"),
    )
    x, x_next = graph_in.name, graph_out.name
    physical_in, physical_out = f"{x}_plant_units", f"{x_next}_plant_units"
    out = onnx.ModelProto()
    out.CopyFrom(model)
    graph = out.graph
    graph.initializer.extend(
        numpy_helper.from_array(np.asarray(value, dtype=np.float64), f"export_{name}")
        for name, value in scaling.items()
    )
    nodes = list(graph.node)
    del graph.node[:]
    graph.node.extend(
        [
            helper.make_node(
                "Sub", [physical_in, "export_offset_inputs"], [f"{x}_centred"], name="unscale_in"
            ),
            helper.make_node("Div", [f"{x}_centred", "export_factor_inputs"], [x], name="scale_in"),
            *nodes,
            helper.make_node(
                "Mul", [x_next, "export_factor_outputs"], [f"{x_next}_spread"], name="unscale_out"
            ),
            helper.make_node(
                "Add", [f"{x_next}_spread", "export_offset_outputs"], [physical_out], name="shift_out"
            ),
        ]
    )
    for values, name in ((graph.input, physical_in), (graph.output, physical_out)):
        renamed = onnx.ValueInfoProto()
        renamed.CopyFrom(values[0])
        renamed.name = name
        del values[:]
        values.append(renamed)
    return out


def _recorded_scaling(entry: str, path) -> dict[str, list[float]]:
    """The scaling in an export's metadata, checked to be what `export_onnx` writes."""
    try:
        record = json.loads(entry)
        version, scaling = record["format"], record["scaling"]
    except (ValueError, KeyError, TypeError):
        raise ModelFileError(f"{path}: its {EXPORT_KEY} metadata is not what export writes") from None
    if version != EXPORT_FORMAT:
        raise ModelFileError(
            f"{path} is a surrogate-nmpc export of format {version}; this version reads format {EXPORT_FORMAT}"
        )
    names = ("offset_inputs", "factor_inputs", "offset_outputs", "factor_outputs")
    if not isinstance(scaling, dict) or sorted(scaling) != sorted(names):
        raise ModelFileError(f"{path}: its {EXPORT_KEY} metadata has no scaling {', '.join(names)}")
    return {name: scaling[name] for name in names}


def _check_sidecars(path, scaling: dict[str, list[float]]):
    """Both sidecars beside `path`, holding what `export_onnx` wrote with this scaling."""
    bounds = scaled_input_bounds(len(scaling["offset_inputs"]))
    for suffix, matches in (
        (SCALING_SUFFIX, lambda found: _same_scaling(found, scaling)),
        (BOUNDS_SUFFIX, lambda found: found == bounds),
    ):
        sidecar = None if path is None else Path(f"{path}{suffix}")
        if sidecar is None or not sidecar.is_file():
            raise ModelFileError(
                f"{path or 'the graph'} is a surrogate-nmpc export (scaled units) but its sidecar "
                f"{sidecar or suffix} is missing; export writes the three files together"
            )
        found = read_json(sidecar, "export sidecar", error=ModelFileError)
        if not matches(found):
            raise ModelFileError(
                f"{sidecar} does not match what export wrote beside {path} (the sidecar of another "
                "export, or edited); export the network again"
            )


def _same_scaling(found, expected: dict[str, list[float]]) -> bool:
    """Whether a parsed scaling sidecar holds `expected`'s lists, to float64 rounding."""
    try:
        return found.keys() == expected.keys() and all(
            np.shape(found[k]) == np.shape(v) and np.allclose(found[k], v, rtol=1e-12, atol=0)
            for k, v in expected.items()
        )
    except (AttributeError, TypeError, ValueError):
        return False


def _single(values, path, what: str):
    if len(values) != 1:
        raise ModelFileError(f"{path}: an export has one graph {what}, this file has {len(values)}")
    return values[0]


def _softplus_expanded(model):
    """A copy with every Softplus node written as relu(z) + log(1 + exp(-|z|)): the same function,
    in the operators ONNX Runtime has float64 kernels for (it has none for Softplus)."""
    import onnx
    from onnx import helper, numpy_helper

    model = onnx.ModelProto.FromString(model.SerializeToString())
    graph = model.graph
    nodes = list(graph.node)
    if all(node.op_type != "Softplus" for node in nodes):
        return model
    del graph.node[:]
    graph.initializer.append(numpy_helper.from_array(np.array(1.0), "softplus_one"))
    for node in nodes:
        if node.op_type != "Softplus":
            graph.node.append(node)
            continue
        (z,), (y,), p = node.input, node.output, node.name
        graph.node.extend(
            [
                helper.make_node("Abs", [z], [f"{p}_abs"]),
                helper.make_node("Neg", [f"{p}_abs"], [f"{p}_neg"]),
                helper.make_node("Exp", [f"{p}_neg"], [f"{p}_exp"]),
                helper.make_node("Add", ["softplus_one", f"{p}_exp"], [f"{p}_1p"]),
                helper.make_node("Log", [f"{p}_1p"], [f"{p}_log"]),
                helper.make_node("Relu", [z], [f"{p}_relu"]),
                helper.make_node("Add", [f"{p}_relu", f"{p}_log"], [y]),
            ]
        )
    return model


def max_difference(path: str | Path, predict, plant, samples: int = 1000, seed: int = 0) -> float:
    """Largest |ONNX Runtime - predict(x, u)| in physical units over random points of the plant's state
    and input boxes, the file used as OMLT uses it: inputs scaled and the output unscaled by the offsets
    and factors of its `.scaling.json` (Softplus nodes expanded, see `_softplus_expanded`); `predict`
    is the surrogate's own (the torch network of a trained one)."""
    import onnx
    import onnxruntime

    s = {k: np.asarray(v) for k, v in json.loads(Path(f"{path}{SCALING_SUFFIX}").read_text()).items()}
    box = Scaling.from_plant(plant)
    rng = np.random.default_rng(seed)
    x = rng.uniform(box.x_lo, box.x_hi, (samples, *plant.state_shape))
    u = rng.uniform(box.u_lo, box.u_hi, (samples, plant.n_inputs))
    flat = np.concatenate([x.reshape(samples, -1), u], axis=1)
    model = _softplus_expanded(onnx.load(str(path)))
    session = onnxruntime.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    (scaled_out,) = session.run(None, {"x": (flat - s["offset_inputs"]) / s["factor_inputs"]})
    onnx_out = s["offset_outputs"] + s["factor_outputs"] * scaled_out
    return float(np.abs(onnx_out - np.asarray(predict(x, u)).reshape(samples, -1)).max())


#: the opset of a graph in plant units: Gelu (20), Mish (18) and Clip with inputs (11) are in it
PLANT_UNITS_OPSET = 20


def _activation_nodes(activation, z: str, out: str, name: str, initializers: list) -> list:
    """The ONNX nodes of one activation from z to out, its parameters spelled out."""
    from onnx import helper, numpy_helper

    a = activation
    if a.name == "silu":
        return [
            helper.make_node("Sigmoid", [z], [f"{name}_sigmoid"], name=f"{name}_sigmoid"),
            helper.make_node("Mul", [z, f"{name}_sigmoid"], [out], name=name),
        ]
    if a.name == "hardtanh":
        ends = [f"{name}_min", f"{name}_max"]
        initializers += [
            numpy_helper.from_array(np.array(v, dtype=np.float64), e) for v, e in zip((a.alpha, a.beta), ends)
        ]
        return [helper.make_node("Clip", [z, *ends], [out], name=name)]
    attributes: dict[str, Any] = {"alpha": float(a.a)} if a.name in ("leaky_relu", "elu") else {}
    if a.name in ("gelu", "gelu_tanh"):
        attributes = {"approximate": "tanh" if a.name == "gelu_tanh" else "none"}
    return [helper.make_node(ONNX_OPS[a.name], [z], [out], name=name, **attributes)]


def plant_units_model(description: NetworkDescription):
    """The network as one graph in plant units, for the `onnx` surrogate to read back: input `v` (batch,
    n_states + n_inputs) = [x flattened, u], output `x_next` (batch, n_states); the scaling folded into
    the first and last layers' weights, a skip connection from the input as a second Gemm added, every
    activation the library reads (the exact network: a smoothing is the embedding's, not the model's)."""
    from onnx import helper, numpy_helper

    net = description.dense_equivalent()
    s = net.scaling
    lo, hi = np.concatenate([s.x_lo.ravel(), s.u_lo]), np.concatenate([s.x_hi.ravel(), s.u_hi])
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    out_mid, out_half = (s.x_lo.ravel() + s.x_hi.ravel()) / 2, (s.x_hi.ravel() - s.x_lo.ravel()) / 2
    initializers, nodes, r = [], [], "v"
    last = len(net.layers) - 1
    for i, layer in enumerate(net.layers):
        weight, bias, skip = layer.weight, layer.bias, layer.input_weight
        if i == 0:  # r0 = (v - mid) / half
            weight, bias = weight / half, bias - weight @ (mid / half)
        if skip is not None:
            skip, bias = skip / half, bias - skip @ (mid / half)
        if i == last:  # x = out_mid + out_half * z
            weight, bias = weight * out_half[:, None], out_mid + out_half * bias
            skip = None if skip is None else skip * out_half[:, None]
        z = "x_next" if i == last else f"z{i}"
        gemm = f"{z}_main" if skip is not None else z
        for name, value in ((f"W{i}", weight), (f"b{i}", bias)):
            initializers.append(numpy_helper.from_array(np.asarray(value, dtype=np.float64), name))
        nodes.append(helper.make_node("Gemm", [r, f"W{i}", f"b{i}"], [gemm], name=f"gemm{i}", transB=1))
        if skip is not None:
            initializers.append(numpy_helper.from_array(np.asarray(skip, dtype=np.float64), f"W_in{i}"))
            nodes.append(
                helper.make_node("Gemm", ["v", f"W_in{i}"], [f"{z}_skip"], name=f"skip{i}", transB=1)
            )
            nodes.append(helper.make_node("Add", [gemm, f"{z}_skip"], [z], name=f"add{i}"))
        r = z
        if layer.norm is not None:
            r = f"n{i}"
            for name, value in ((f"gamma{i}", layer.norm.gamma), (f"beta{i}", layer.norm.beta)):
                initializers.append(numpy_helper.from_array(np.asarray(value, dtype=np.float64), name))
            nodes.append(
                helper.make_node(
                    "LayerNormalization",
                    [z, f"gamma{i}", f"beta{i}"],
                    [r],
                    name=f"norm{i}",
                    axis=-1,
                    epsilon=layer.norm.eps,
                )
            )
        if layer.activation is not None:
            z, r = r, f"h{i + 1}"
            nodes += _activation_nodes(layer.activation, z, r, f"act{i}", initializers)
    return _step_model(
        net, nodes, initializers, "surrogate_step_plant_units", "v", PLANT_UNITS_OPSET, ir_version=9
    )


def export_plant_units(
    description: NetworkDescription, path: str | Path, plant, overwrite: bool = False
) -> Path:
    """Write the network in plant units to `path` (one file), once the `onnx` surrogate's reader reads it
    back as the same network (float64, every layer) at random points of the training box."""
    import onnx

    from ..errors import UnsupportedNetworkError
    from .onnx_reader import describe_onnx

    path = Path(path)
    if path.exists() and not overwrite:
        raise ExistingOutputError(f"{path} already exists", out_flag="--onnx")
    model = plant_units_model(description)
    onnx.checker.check_model(model, full_check=True)
    rng = np.random.default_rng(0)
    s = description.scaling
    x = rng.uniform(s.x_lo, s.x_hi, (64, *description.state_shape))
    u = rng.uniform(s.u_lo, s.u_hi, (64, description.n_inputs))
    back = describe_onnx(model, plant).evaluate(x, u)
    gap = (np.abs(back - description.evaluate(x, u)).max(axis=0) / (s.x_hi - s.x_lo)).max()
    if not gap <= 1e-9:
        raise UnsupportedNetworkError(
            f"export: the graph written reads back {gap:.3g} of the range away from the network"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    write_files({path: model.SerializeToString()})
    return path

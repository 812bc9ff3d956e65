"""ONNX export of a surrogate, written from its numpy layer description, in float64.

Graph inputs `x` (batch, n_fields, n_nodes) and `u` (batch, n_inputs) in physical units, output
`x_next` of the same shape as `x`; the scaling is part of the graph. Conv1d layers are written as
their dense equivalent (`NetworkDescription.dense_equivalent`): ONNX Runtime has no float64 Conv
kernel, and OMLT's ONNX reader has no Conv1d, while both handle Gemm. Softplus is written as
relu(z) + log(1 + exp(-|z|)) for the same reason (no float64 Softplus kernel).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .description import NetworkDescription

OPSET = 17


def onnx_model(description: NetworkDescription):
    from onnx import TensorProto, helper, numpy_helper

    net = description.dense_equivalent()
    s = net.scaling
    initializers, nodes = [], []

    def const(name, value):
        initializers.append(numpy_helper.from_array(np.asarray(value, dtype=np.float64), name))
        return name

    def node(op, inputs, output, **attrs):
        nodes.append(helper.make_node(op, inputs, [output], **attrs))
        return output

    one, two = const("one", 1.0), const("two", 2.0)
    # the same operations, in the same order, as SurrogateNetwork.forward: 2 (v - lo) / (hi - lo) - 1
    xs = node(
        "Sub",
        [
            node(
                "Div",
                [
                    node("Mul", [node("Sub", ["x", const("x_lo", s.x_lo)], "x_shift"), two], "x_2"),
                    const("x_span", s.x_hi - s.x_lo),
                ],
                "x_div",
            ),
            one,
        ],
        "x_scaled",
    )
    us = node(
        "Sub",
        [
            node(
                "Div",
                [
                    node("Mul", [node("Sub", ["u", const("u_lo", s.u_lo)], "u_shift"), two], "u_2"),
                    const("u_span", s.u_hi - s.u_lo),
                ],
                "u_div",
            ),
            one,
        ],
        "u_scaled",
    )
    r = node("Concat", [node("Flatten", [xs], "x_flat", axis=1), us], "r0", axis=1)
    for i, layer in enumerate(net.layers):
        z = node("Gemm", [r, const(f"W{i}", layer.weight), const(f"b{i}", layer.bias)], f"z{i}", transB=1)
        if layer.activation == "tanh":
            r = node("Tanh", [z], f"r{i + 1}")
        elif layer.activation == "sigmoid":
            r = node("Sigmoid", [z], f"r{i + 1}")
        elif layer.activation == "softplus":
            tail = node(
                "Log",
                [
                    node(
                        "Add",
                        [
                            one,
                            node("Exp", [node("Neg", [node("Abs", [z], f"abs{i}")], f"neg{i}")], f"exp{i}"),
                        ],
                        f"add{i}",
                    )
                ],
                f"log{i}",
            )
            r = node("Add", [node("Relu", [z], f"relu{i}"), tail], f"r{i + 1}")
        else:
            r = z
    initializers.append(
        numpy_helper.from_array(np.array([-1, *net.state_shape], dtype=np.int64), "state_shape")
    )
    z = node("Reshape", [r, "state_shape"], "z_out")
    # lo + (z + 1) (hi - lo) / 2, as in SurrogateNetwork.forward
    node(
        "Add",
        [
            const("x_lo_out", s.x_lo),
            node("Div", [node("Mul", [node("Add", [z, one], "z_1"), "x_span"], "z_span"), two], "z_half"),
        ],
        "x_next",
    )
    n_fields, n_nodes = net.state_shape
    graph = helper.make_graph(
        nodes,
        "surrogate_step",
        [
            helper.make_tensor_value_info("x", TensorProto.DOUBLE, ["batch", n_fields, n_nodes]),
            helper.make_tensor_value_info("u", TensorProto.DOUBLE, ["batch", net.n_inputs]),
        ],
        [helper.make_tensor_value_info("x_next", TensorProto.DOUBLE, ["batch", n_fields, n_nodes])],
        initializers,
    )
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="surrogate-nmpc"
    )
    model.ir_version = 8  # readable by every ONNX Runtime since 1.10
    return model


def export_onnx(description: NetworkDescription, path: str | Path) -> Path:
    import onnx

    model = onnx_model(description)
    onnx.checker.check_model(model, full_check=True)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(path))
    return path


def max_difference_to_torch(path: str | Path, network, plant, samples: int = 1000, seed: int = 0) -> float:
    """Largest |ONNX Runtime - torch| over random points of the state and input boxes."""
    import onnxruntime
    import torch

    from .physics_loss import uniform_samples

    x, u = uniform_samples(plant, samples, torch.Generator().manual_seed(seed))
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (onnx_out,) = session.run(None, {"x": x.numpy(), "u": u.numpy()})
    with torch.no_grad():
        torch_out = network(x, u).numpy()
    return float(np.abs(onnx_out - torch_out).max())

"""A network description written as OMLT blocks: the network definition, dense layers that write only
their nonzero weights, and activation constraints written from each layer's `Activation`.

The network definition (`omlt_network`) is the description's flat dense layers with its [-1, 1]
scaling as OMLT's `OffsetScaling`.

Dense layers. OMLT's own dense layer writes every weight, zeros included, and bounds each neuron with Pyomo's
FBBT one expression at a time. The dense equivalent of a Conv1d is mostly zeros, so for a PICNN
those zeros and that per-neuron FBBT are most of the build (and on Benchmark 3, tens of millions
of useless terms). Here each neuron's expression holds its nonzero weights only, and the bounds of
a layer come from one numpy interval product. The full-space layer is registered with OMLT's
formulation machinery (`_supported_default_layer_constraints`), as are our activation constraints
(below), so OMLT's scaling and assignment constraints are kept as they are; OMLT's
reduced space has no such hook, so the reduced formulation is ours, with the same block layout
(`layer[id].zhat`, `layer[id].z`). Both take each layer's `Activation` from a mapping of OMLT
layers (`omlt_network`): an OMLT layer holds only its activation's name, not its parameter.
A layer may also take the scaled network input (a skip connection, `Layer.input_weight`): its
input weights come in a second mapping by the same ids, and its rows add W_in times the values the
first layer reads (the input layer's z in full space, the scaled inputs in reduced space); the
network stays a chain for OMLT, which finds a layer's input as its single predecessor.

Activations (full space). OMLT's smooth full-space formulation knows linear, tanh, sigmoid and softplus only, and its
activation hook is keyed by a layer's name string, so it cannot see a parameter such as
LeakyReLU's slope. The constraints here take each layer's `Activation` (alpha included) from a
mapping of OMLT layers, and are registered with OMLT's formulation machinery under every name of
`activations.NAMES` (`full_space_formulation`):

- smooth activations (tanh, sigmoid, softplus, silu): z = act(ẑ), one equality per neuron;
- relu, leaky_relu, elu: a variable p = max(ẑ, 0) per neuron, written as the complementarity
  p ≥ 0 (its bound), p − ẑ ≥ 0, p (p − ẑ) ≤ 0 — what OMLT's `ComplementarityReLUActivation` gives
  after Pyomo's `mpec.simple_nonlinear`, written directly as plain constraints so that every
  backend reads it — and z a smooth function of ẑ and p (`Activation.pyomo` with `positive=p`):
  relu z = p, leaky_relu z = αẑ + (1 − α)p, elu z = p + α(exp(ẑ − p) − 1). Every row is then
  twice differentiable; the kink has moved into the complementarity, which an interior-point
  solver handles by its bound relaxation.

z and p get their ranges over ẑ's bounds (`Activation.interval`), so the next layer is bounded too.
"""

from __future__ import annotations

import numpy as np

from .description import interval_affine


def has_positive_part(activation) -> bool:
    """Whether a layer with this activation gets the variable p = max(ẑ, 0) in full space: an exact
    (unsmoothed) activation with one kink at 0 (hardtanh, with two, is written with abs() instead)."""
    return activation is not None and not activation.smooth and activation.single_kink


def _bound(variables, lo, hi):
    for v, low, high in zip(variables, lo, hi):
        v.setlb(float(low) if np.isfinite(low) else None)
        v.setub(float(high) if np.isfinite(high) else None)


def _outputs(layer, zhat: list) -> list:
    """A layer's outputs as Pyomo expressions of its pre-activations (one step's, one per neuron):
    normalized where it has a layer norm, then activated."""
    import pyomo.environ as pyo

    z = zhat if layer.norm is None else layer.norm.pyomo(zhat, pyo.sqrt)
    return z if layer.activation is None else [layer.activation.pyomo(v) for v in z]


def activation_constraint(described):
    """OMLT's activation-constraint callback for `described` (id of an OMLT layer -> the description's `Layer`)."""
    import pyomo.environ as pyo

    def constrain(net_block, net, layer_block, layer):
        ours, index = described[id(layer)], list(layer.output_indexes)
        activation = ours.activation
        lo = np.array([-np.inf if v.lb is None else v.lb for v in layer_block.zhat.values()])
        hi = np.array([np.inf if v.ub is None else v.ub for v in layer_block.zhat.values()])
        bounded = np.isfinite(lo) & np.isfinite(hi)
        z_lo, z_hi = np.full_like(lo, -np.inf), np.full_like(hi, np.inf)
        if ours.norm is not None:  # a normalization's outputs are bounded whatever ẑ
            z_lo, z_hi = ours.output_interval(lo, hi)
        else:
            z_lo[bounded], z_hi[bounded] = ours.output_interval(lo[bounded], hi[bounded])
        _bound(layer_block.z.values(), z_lo, z_hi)
        if not has_positive_part(activation) or ours.norm is not None:
            outputs = dict(zip(index, _outputs(ours, [layer_block.zhat[j] for j in index])))
            layer_block.activation = pyo.Constraint(index, rule=lambda b, *j: b.z[j] == outputs[j])
            return
        layer_block.p = pyo.Var(index, initialize=0)
        _bound(layer_block.p.values(), np.maximum(lo, 0.0), np.maximum(hi, 0.0))
        layer_block.p_above_zhat = pyo.Constraint(index, rule=lambda b, *j: b.p[j] - b.zhat[j] >= 0)
        layer_block.p_complementarity = pyo.Constraint(
            index, rule=lambda b, *j: b.p[j] * (b.p[j] - b.zhat[j]) <= 0
        )
        layer_block.activation = pyo.Constraint(
            index, rule=lambda b, *j: b.z[j] == activation.pyomo(b.zhat[j], positive=b.p[j])
        )

    return constrain


#: the OMLT activation name of a normalized layer without an activation (our constraint, not OMLT's linear)
NORMALIZED = "normalized"


def omlt_network(description, input_bound: float):
    """An OMLT NetworkDefinition of a flat, dense-only NetworkDescription, with its [-1, 1] scaling,
    the scaled inputs bounded by ±`input_bound`, and each of its layers' `Activation` (None: linear) by the id of the OMLT layer, which holds only
    the activation's name: the formulations write every activation, alpha included, from these; and,
    by the same ids, the input weight W_in (out, n_states + n_inputs) of each layer that also takes the
    scaled network input (`Layer.input_weight`). That skip connection is no OMLT edge: OMLT and the
    formulations find a layer's input as its single predecessor, so the chain stays a chain and the
    formulations add W_in times the input layer's values themselves."""
    from omlt import OffsetScaling
    from omlt.neuralnet import NetworkDefinition
    from omlt.neuralnet.layer import DenseLayer, InputLayer

    s = description.scaling
    lo = np.concatenate([s.x_lo.ravel(), s.u_lo])
    hi = np.concatenate([s.x_hi.ravel(), s.u_hi])
    out_lo, out_hi = s.x_lo.ravel(), s.x_hi.ravel()
    scaling = OffsetScaling(
        offset_inputs=dict(enumerate((lo + hi) / 2)),
        factor_inputs=dict(enumerate((hi - lo) / 2)),
        offset_outputs=dict(enumerate((out_lo + out_hi) / 2)),
        factor_outputs=dict(enumerate((out_hi - out_lo) / 2)),
    )
    net = NetworkDefinition(
        scaling_object=scaling,
        scaled_input_bounds={i: (-input_bound, input_bound) for i in range(len(lo))},
    )
    previous = InputLayer([len(lo)])
    net.add_layer(previous)
    described, input_weights = {}, {}
    for layer in description.layers:
        n_out, n_in = layer.weight.shape
        name = (
            layer.activation.name
            if layer.activation is not None
            else "linear"
            if layer.norm is None
            else NORMALIZED
        )
        dense = DenseLayer([n_in], [n_out], activation=name, weights=layer.weight.T, biases=layer.bias)
        net.add_layer(dense)
        net.add_edge(previous, dense)
        described[id(dense)] = layer
        if layer.input_weight is not None:
            input_weights[id(dense)] = np.asarray(layer.input_weight, dtype=float)
        previous = dense
    return net, described, input_weights


def _predecessor(net, layer):
    (previous,) = list(net.predecessors(layer))
    return previous


def _input_layer(net):
    (first,) = list(net.input_layers)
    return first


def _rows(net, layer, input_weights, values):
    """(W shaped (out, in), bias, the nonzero columns of each row, the in values W multiplies), where
    `values(omlt_layer)` are the values a layer gives its successor. A layer with an input weight
    W_in takes the input layer's values as well: W is [W, W_in] over both, or W + W_in where its
    predecessor is the input layer itself (one term per input, and tighter bounds)."""
    weight = np.asarray(layer.weights, dtype=float).T
    previous = _predecessor(net, layer)
    inputs = values(previous)
    skip = (input_weights or {}).get(id(layer))
    if skip is not None:
        first = _input_layer(net)
        if previous is first:
            weight = weight + skip
        else:
            weight = np.concatenate([weight, skip], axis=1)
            inputs = [*inputs, *values(first)]
    return weight, np.asarray(layer.biases, dtype=float), [np.flatnonzero(row) for row in weight], inputs


def sparse_full_space_dense_layer(net_block, net, layer_block, layer, input_weights=None):
    """zhat_j = sum over nonzero w_ji of w_ji z_i + b_j (plus, with an input weight, the nonzero
    w_in_ji times the input layer's z_i), with zhat bounded by interval arithmetic."""
    import pyomo.environ as pyo
    from pyomo.core.expr.numeric_expr import LinearExpression, MonomialTermExpression

    weight, bias, rows, inputs = _rows(
        net,
        layer,
        input_weights,
        lambda previous: [net_block.layer[id(previous)].z[index] for index in previous.output_indexes],
    )
    lo = np.array([-np.inf if v.lb is None else v.lb for v in inputs])
    hi = np.array([np.inf if v.ub is None else v.ub for v in inputs])
    out_lo, out_hi = interval_affine(weight, bias, lo, hi)
    for (j,), low, high in zip(layer.output_indexes, out_lo, out_hi):
        layer_block.zhat[j].setlb(low if np.isfinite(low) else None)
        layer_block.zhat[j].setub(high if np.isfinite(high) else None)

    def rule(b, j):
        terms = [MonomialTermExpression((float(weight[j, i]), inputs[i])) for i in rows[j]]
        return layer_block.zhat[j] == LinearExpression([*terms, float(bias[j])])

    layer_block.dense_layer = pyo.Constraint(layer.output_indexes, rule=rule)


def full_space_formulation(net, described, input_weights=None):
    """OMLT's full-space formulation with the sparse dense layer and our activation constraints
    (see Activations above; `activations`: id of an OMLT layer -> its `Activation`) in place of OMLT's;
    `input_weights`: id of an OMLT layer -> its input weight, for the layers that have one."""
    from functools import partial

    from omlt.neuralnet import FullSpaceSmoothNNFormulation
    from omlt.neuralnet.layer import DenseLayer

    from .activations import NAMES

    class SparseFullSpaceSmoothNNFormulation(FullSpaceSmoothNNFormulation):
        def _supported_default_layer_constraints(self):
            return {
                **super()._supported_default_layer_constraints(),
                DenseLayer: partial(sparse_full_space_dense_layer, input_weights=input_weights),
            }

        def _supported_default_activation_constraints(self):
            constrain = activation_constraint(described)
            return {
                **super()._supported_default_activation_constraints(),
                **dict.fromkeys((*NAMES, NORMALIZED), constrain),
            }

    return SparseFullSpaceSmoothNNFormulation(net)


def reduced_space_formulation(net, described, input_weights=None):
    """The network as nested expressions over the scaled inputs, nonzero weights only, each
    activation written by `Activation.pyomo` (`activations`: id of an OMLT layer -> `Activation`;
    `input_weights`: id of an OMLT layer -> its input weight, for the layers that have one)."""
    import pyomo.environ as pyo
    from omlt.formulation import _PyomoFormulation, _setup_scaled_inputs_outputs
    from pyomo.core.expr.numeric_expr import SumExpression

    class SparseReducedSpaceSmoothNNFormulation(_PyomoFormulation):
        def __init__(self, network):
            super().__init__()
            self.network = network

        @property
        def input_indexes(self):
            return list(self.network.input_nodes)[0].input_indexes

        @property
        def output_indexes(self):
            return list(self.network.output_nodes)[0].output_indexes

        def _build_formulation(self):
            block, net = self.block, self.network
            _setup_scaled_inputs_outputs(block, net.scaling_object, net.scaled_input_bounds)
            layers = list(net.layers)
            block.layers = pyo.Set(initialize=[id(layer) for layer in layers], ordered=True)
            block.layer = pyo.Block(block.layers)
            first = layers[0]
            values = [block.scaled_inputs[index] for index in first.output_indexes]
            block.layer[id(first)].z = pyo.Expression(range(len(values)), rule=lambda b, i: values[i])
            for layer in layers[1:]:
                weight, bias, rows, z_in = _rows(
                    net,
                    layer,
                    input_weights,
                    lambda previous: [
                        block.layer[id(previous)].z[i] for i in range(len(previous.output_indexes))
                    ],
                )
                layer_block = block.layer[id(layer)]
                layer_block.zhat = pyo.Expression(
                    range(len(rows)),
                    rule=lambda b, j: SumExpression(
                        [*(float(weight[j, i]) * z_in[i] for i in rows[j]), float(bias[j])]
                    ),
                )
                outputs = _outputs(described[id(layer)], [layer_block.zhat[j] for j in range(len(rows))])
                layer_block.z = pyo.Expression(range(len(rows)), rule=lambda b, j: outputs[j])
            last = block.layer[id(layers[-1])]
            block.output_assignment = pyo.Constraint(
                range(len(self.output_indexes)), rule=lambda b, j: b.scaled_outputs[j] == last.z[j]
            )

    return SparseReducedSpaceSmoothNNFormulation(net)

"""Dense layers for OMLT that write only their nonzero weights and bound a whole layer at once.

OMLT's own dense layer writes every weight, zeros included, and bounds each neuron with Pyomo's
FBBT one expression at a time. The dense equivalent of a Conv1d is mostly zeros, so for a PICNN
those zeros and that per-neuron FBBT are most of the build (and on Benchmark 3, tens of millions
of useless terms). Here each neuron's expression holds its nonzero weights only, and the bounds of
a layer come from one numpy interval product. The full-space layer is registered with OMLT's
formulation machinery (`_supported_default_layer_constraints`), as are our activation constraints
(`omlt_activations`), so OMLT's scaling and assignment constraints are kept as they are; OMLT's
reduced space has no such hook, so the reduced formulation is ours, with the same block layout
(`layer[id].zhat`, `layer[id].z`). Both take each layer's `Activation` from a mapping of OMLT
layers (`ece.omlt_network`): an OMLT layer holds only its activation's name, not its parameter.
A layer may also take the scaled network input (a skip connection, `Layer.input_weight`): its
input weights come in a second mapping by the same ids, and its rows add W_in times the values the
first layer reads (the input layer's z in full space, the scaled inputs in reduced space); the
network stays a chain for OMLT, which finds a layer's input as its single predecessor.
"""

from __future__ import annotations

import numpy as np


def interval_affine(weight: np.ndarray, bias: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Tight bounds of W v + b over the box lo <= v <= hi (W shaped (out, in); infinite bounds allowed)."""
    with np.errstate(invalid="ignore"):
        low = np.where(weight > 0, weight * lo, np.where(weight < 0, weight * hi, 0.0)).sum(axis=1)
        high = np.where(weight > 0, weight * hi, np.where(weight < 0, weight * lo, 0.0)).sum(axis=1)
    return low + bias, high + bias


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


def full_space_formulation(net, activations, input_weights=None):
    """OMLT's full-space formulation with the sparse dense layer and our activation constraints
    (`omlt_activations`; `activations`: id of an OMLT layer -> its `Activation`) in place of OMLT's;
    `input_weights`: id of an OMLT layer -> its input weight, for the layers that have one."""
    from functools import partial

    from omlt.neuralnet import FullSpaceSmoothNNFormulation
    from omlt.neuralnet.layer import DenseLayer

    from ..surrogates.activations import NAMES
    from .omlt_activations import activation_constraint

    class SparseFullSpaceSmoothNNFormulation(FullSpaceSmoothNNFormulation):
        def _supported_default_layer_constraints(self):
            return {
                **super()._supported_default_layer_constraints(),
                DenseLayer: partial(sparse_full_space_dense_layer, input_weights=input_weights),
            }

        def _supported_default_activation_constraints(self):
            constrain = activation_constraint(activations)
            return {
                **super()._supported_default_activation_constraints(),
                **dict.fromkeys(NAMES, constrain),
            }

    return SparseFullSpaceSmoothNNFormulation(net)


def reduced_space_formulation(net, activations, input_weights=None):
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
                activation = activations[id(layer)]
                layer_block = block.layer[id(layer)]
                layer_block.zhat = pyo.Expression(
                    range(len(rows)),
                    rule=lambda b, j: SumExpression(
                        [*(float(weight[j, i]) * z_in[i] for i in rows[j]), float(bias[j])]
                    ),
                )
                layer_block.z = pyo.Expression(
                    range(len(rows)),
                    rule=lambda b, j: b.zhat[j] if activation is None else activation.pyomo(b.zhat[j]),
                )
            last = block.layer[id(layers[-1])]
            block.output_assignment = pyo.Constraint(
                range(len(self.output_indexes)), rule=lambda b, j: b.scaled_outputs[j] == last.z[j]
            )

    return SparseReducedSpaceSmoothNNFormulation(net)

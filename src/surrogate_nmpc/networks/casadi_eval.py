"""A flat dense network as CasADi MX matrix expressions, the steps of a horizon as columns.

Each layer is one matrix operation on an (n x P) matrix holding P steps: `mtimes` with its weight
(a sparse DM: the dense equivalent of a Conv1d is banded and its zeros are not stored), the bias
repeated over the columns, the activation elementwise (`Activation.casadi`), plus W_in r0 where the
layer also takes the network input. CasADi's AD of such a graph is matrix products, so a Jacobian or
Hessian costs a few sweeps over a handful of nodes, not a scalar expression per weight (the SX
route, whose symbolic Hessian of B3's PICNN would not fit in memory).

Used by the ECE formulations on casadi-ipopt (`embeddings.ece_casadi`) and by EFE's casadi evaluator
(`embeddings.efe`): on casadi-ipopt as matrix equations of the NLP, on the Pyomo backends as compiled
CasADi Functions behind the grey box (`efe.NetworkEquations`).
"""

from __future__ import annotations

import numpy as np

from .description import from_unit, to_unit


def _columns(ca, vector, n_columns):
    """A constant column repeated over n_columns (CasADi does not broadcast)."""
    return ca.repmat(ca.DM(np.asarray(vector, dtype=float)), 1, n_columns)


class MXNetwork:
    """The network of a flat dense `NetworkDescription` (`dense_equivalent()`), layer by layer on MX."""

    def __init__(self, description):
        import casadi as ca

        self.ca, self.description = ca, description.dense_equivalent()
        s = self.description.scaling
        self.n_x, self.n_u = int(np.prod(self.description.state_shape)), self.description.n_inputs
        self.input_box = (np.concatenate([s.x_lo.ravel(), s.u_lo]), np.concatenate([s.x_hi.ravel(), s.u_hi]))
        self.output_box = (s.x_lo.ravel(), s.x_hi.ravel())
        self.layers = self.description.layers
        self.weights = [self.matrix(layer.weight) for layer in self.layers]
        self.input_weights = [
            None if layer.input_weight is None else self.matrix(layer.input_weight) for layer in self.layers
        ]

    def matrix(self, weight):
        """A weight as a CasADi DM holding its nonzeros only."""
        return self.ca.sparsify(self.ca.DM(np.asarray(weight, dtype=float)))

    def scaled_input(self, x, u):
        """r0 (n_in x P) of states x (n_x x P) and inputs u (n_u x P), scaled to [-1, 1]."""
        lo, hi = self.input_box
        n = x.shape[1]
        return to_unit(self.ca.vertcat(x, u), _columns(self.ca, lo, n), _columns(self.ca, hi, n))

    def pre_activation(self, index, r, r0):
        """Layer `index`'s W r + b (+ W_in r0) for the previous layer's values r (n x P)."""
        ca = self.ca
        z = ca.mtimes(self.weights[index], r) + _columns(ca, self.layers[index].bias, r.shape[1])
        if self.input_weights[index] is not None:
            z = z + ca.mtimes(self.input_weights[index], r0)
        return z

    def activate(self, index, z):
        """Layer `index`'s output from its pre-activations z (n x P): normalized (a layer norm), activated."""
        layer = self.layers[index]
        if layer.norm is not None:
            z = layer.norm.casadi(self.ca, z)
        return z if layer.activation is None else layer.activation.casadi(z)

    def unscaled_output(self, out):
        """The last layer's values (n_x x P) in physical units."""
        lo, hi = self.output_box
        n = out.shape[1]
        return from_unit(out, _columns(self.ca, lo, n), _columns(self.ca, hi, n))

    def layer_values(self, x, u):
        """Every layer's activation values (n_l x P) for states x and inputs u, in order."""
        r0 = r = self.scaled_input(x, u)
        values = []
        for index in range(len(self.layers)):
            r = self.activate(index, self.pre_activation(index, r, r0))
            values.append(r)
        return values

    def step(self, x, u):
        """x_{k+1} (n_x x P) in physical units: the network on every column."""
        return self.unscaled_output(self.layer_values(x, u)[-1])

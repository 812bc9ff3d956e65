"""ECE on casadi-ipopt: the explicit-constraint formulations as CasADi MX matrix equations.

The network is `networks.casadi_eval.MXNetwork`, every layer one matrix operation over all steps (columns).
- Full space (`ece-fs`): one variable block per hidden layer, its pre-activations ẑ and activations z
  for every step, bounded as OMLT's full space bounds them (interval arithmetic from scaled inputs
  within ±SCALED_INPUT_BOUND); per layer the equations ẑ = W z_prev + b (+ W_in r0) and z = act(ẑ),
  and the output layer as x_{k+1} = unscale(W z + b). The relu family is refused: its full-space form
  is a complementarity of inequalities, and this builder holds equalities only.
- Reduced space (`ece-rs`): x_{k+1} = F(x_k, u_k) as one nested MX expression, all steps as columns.
  Its derivatives are matrix products (no symbolic scalar Hessian), so the Hessian-size guard of the
  Pyomo form does not apply.
The formulation check evaluates the same MX residuals that enter the NLP, layer by layer.
"""

from __future__ import annotations

import numpy as np

from ..errors import UnsupportedNetworkError
from ..interfaces.embedding import StepFormulation
from ..networks.casadi_eval import MXNetwork
from ..networks.description import interval_affine
from ..networks.omlt_writer import has_positive_part

#: the variable holding every full-space auxiliary value, (steps, per hidden layer its ẑ then its z)
AUXILIARY = "ece_aux"


class CasadiECEFormulation(StepFormulation):
    """What an ECE embedding writes into a casadi-ipopt NLP, and its variables' forward-pass values."""

    def __init__(self, description, full_space: bool, initialize: bool, name: str, scaled_input_bound: float):
        self.network = MXNetwork(description)
        self.description = self.network.description
        self.full_space, self.initialize = full_space, initialize
        self.hidden = self.network.layers[:-1]
        if full_space:
            for index, layer in enumerate(self.hidden):
                if has_positive_part(layer.activation):
                    raise UnsupportedNetworkError(
                        f"{name} on casadi-ipopt: layer {index + 1} uses {layer.activation}, whose full-space form "
                        "is a complementarity of inequalities; use ece-rs or efe, or ece-fs on a Pyomo backend"
                    )
        self.sizes = [layer.weight.shape[0] for layer in self.hidden]
        self.offsets = np.cumsum([0] + [2 * n for n in self.sizes])
        self.scaled_input_bound = scaled_input_bound

    @property
    def n_auxiliary(self) -> int:
        return int(self.offsets[-1]) if self.full_space else 0

    def bounds(self):
        """(lower, upper) of every auxiliary column: ẑ by interval arithmetic, z over ẑ's range."""
        n_in = len(self.network.input_box[0])
        r0 = (np.full(n_in, -self.scaled_input_bound), np.full(n_in, self.scaled_input_bound))
        lo, hi, parts = *r0, []
        for layer in self.hidden:
            weight, in_lo, in_hi = layer.weight, lo, hi
            if layer.input_weight is not None:
                weight = np.concatenate([weight, layer.input_weight], axis=1)
                in_lo, in_hi = np.concatenate([lo, r0[0]]), np.concatenate([hi, r0[1]])
            z_lo, z_hi = interval_affine(weight, layer.bias, in_lo, in_hi)
            lo, hi = layer.output_interval(z_lo, z_hi)
            parts.append((np.concatenate([z_lo, lo]), np.concatenate([z_hi, hi])))
        return tuple(np.concatenate([p[i] for p in parts]) for i in (0, 1))

    def values(self, x, u):
        """Every auxiliary value per step (rows) for batches x, u: per hidden layer ẑ then z."""
        _, layers = self.description.layer_values(np.asarray(x, dtype=float), np.asarray(u, dtype=float))
        return np.concatenate([part for pre, post in layers[:-1] for part in (pre, post)], axis=1)

    def auxiliary_values(self, x, u):
        return {AUXILIARY: self.values(x, u)} if self.initialize and self.full_space else {}

    def layer_residuals(self, aux, x, u, x_next):
        """Per layer the MX residuals that must vanish (full space) or, in reduced space, per layer
        its values, the last one in physical units minus x_next; every matrix is (n x P)."""
        net = self.network
        r0 = net.scaled_input(x, u)
        if not self.full_space:
            values = net.layer_values(x, u)
            return [*values[:-1], x_next - net.unscaled_output(values[-1])]
        residuals, r = [], r0
        for index, n in enumerate(self.sizes):
            start = int(self.offsets[index])
            zhat, z = aux[start : start + n, :], aux[start + n : start + 2 * n, :]
            residuals.append(
                net.ca.vertcat(zhat - net.pre_activation(index, r, r0), z - net.activate(index, zhat))
            )
            r = z
        last = len(self.hidden)
        out = net.activate(last, net.pre_activation(last, r, r0))
        return [*residuals, x_next - net.unscaled_output(out)]

    def add(self, builder, x_next, x, u):
        steps = len(x)
        inputs = [x.reshape(steps, -1).T, u.T, x_next.reshape(steps, -1).T]
        if self.full_space:
            lower, upper = self.bounds()
            aux = builder.variable(
                AUXILIARY,
                (steps, self.n_auxiliary),
                np.broadcast_to(lower, (steps, len(lower))),
                np.broadcast_to(upper, (steps, len(upper))),
            )
            ca = self.network.ca
            builder.add_matrix_equations(
                "ece",
                lambda a, xs, us, xn: ca.vertcat(*(ca.vec(r) for r in self.layer_residuals(a, xs, us, xn))),
                aux.T,
                *inputs,
            )
        else:
            builder.add_matrix_equations(
                "ece", lambda xs, us, xn: self.layer_residuals(None, xs, us, xn)[-1], *inputs
            )

    def layer_gaps(self, x, u, reference):
        """Per layer, how far the MX formulation is from holding at the forward pass of the points x, u
        (rows), with `reference` the network's x_{k+1} there: full space, its residuals and the
        auxiliary values' bound violations; reduced space, its values against the forward pass's."""
        ca, n = self.network.ca, len(x)
        nx, nu = self.network.n_x, self.network.n_u
        xs, us, xn = ca.MX.sym("x", nx, n), ca.MX.sym("u", nu, n), ca.MX.sym("x_next", nx, n)
        aux = ca.MX.sym("aux", self.n_auxiliary, n)
        evaluate = ca.Function("formulation_check", [aux, xs, us, xn], self.layer_residuals(aux, xs, us, xn))
        values = self.values(x, u) if self.full_space else np.zeros((n, 0))
        got = [np.asarray(v) for v in evaluate(values.T, x.reshape(n, -1).T, u.T, reference.reshape(n, -1).T)]
        if not self.full_space:
            forward = [post.T for _, post in self.description.layer_values(x, u)[1][:-1]]
            return [np.abs(g - f).max() for g, f in zip(got[:-1], forward)] + [np.abs(got[-1]).max()]
        lower, upper = self.bounds()
        outside = np.maximum(np.maximum(lower - values, values - upper), 0.0)
        gaps = [np.abs(g).max() for g in got]
        for index, n_layer in enumerate(self.sizes):
            start = int(self.offsets[index])
            gaps[index] = max(gaps[index], outside[:, start : start + 2 * n_layer].max())
        return gaps

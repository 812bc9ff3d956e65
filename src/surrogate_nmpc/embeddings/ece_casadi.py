"""ECE on casadi-ipopt: the explicit-constraint formulations as CasADi MX matrix equations.

The network is `networks.casadi_eval.MXNetwork`, every layer one matrix operation over all steps (columns).
- Full space (`ece-fs`): one variable block per hidden layer, its pre-activations ẑ and activations z
  for every step, bounded as OMLT's full space bounds them (interval arithmetic from scaled inputs
  within ±SCALED_INPUT_BOUND); per layer the equations ẑ = W z_prev + b (+ W_in r0) and z = act(ẑ),
  and the output layer as x_{k+1} = unscale(W z + b). An exact kink of the relu family (`kinks =
  "exact"`) is held as the Pyomo full space holds it, a complementarity, written here in equalities and
  bounds (`COMPLEMENTARITY`); smoothed (the default) it is one more smooth activation.
- Reduced space (`ece-rs`): x_{k+1} = F(x_k, u_k) as one nested MX expression, all steps as columns.
  Its derivatives are matrix products (no symbolic scalar Hessian), so the Hessian-size guard of the
  Pyomo form does not apply.
The formulation check evaluates the same MX residuals that enter the NLP, layer by layer.
"""

from __future__ import annotations

import numpy as np

from ..interfaces.embedding import StepFormulation
from ..networks.casadi_eval import MXNetwork
from ..networks.description import interval_affine
from ..networks.omlt_writer import has_positive_part

#: the variable holding every full-space auxiliary value, (steps, per hidden layer its ẑ then its z,
#: and for an exact kink p, s, t below)
AUXILIARY = "ece_aux"
#: an exact kink max(ẑ, 0) in full space, in equalities and bounds only (what Ipopt makes of the Pyomo
#: form's inequalities p − ẑ ≥ 0 and p (p − ẑ) ≤ 0 with its own slacks): p − ẑ − s = 0 and
#: p s + t = 0 with p, s, t ≥ 0, so p = max(ẑ, 0) exactly
COMPLEMENTARITY = "p >= 0, s >= 0, t >= 0: p - zhat - s = 0, p s + t = 0"


class CasadiECEFormulation(StepFormulation):
    """What an ECE embedding writes into a casadi-ipopt NLP, and its variables' forward-pass values."""

    def __init__(self, description, full_space: bool, initialize: bool, name: str, scaled_input_bound: float):
        self.network = MXNetwork(description)
        self.description = self.network.description
        self.full_space, self.initialize = full_space, initialize
        self.hidden = self.network.layers[:-1]
        #: the hidden layers whose exact kink is held by a complementarity (full space)
        self.complementary = [
            full_space and has_positive_part(layer.activation) and layer.norm is None for layer in self.hidden
        ]
        self.sizes = [layer.weight.shape[0] for layer in self.hidden]
        #: per hidden layer its columns: ẑ, z, and for a complementarity p, s, t (`COMPLEMENTARITY`)
        self.widths = [n * (5 if c else 2) for n, c in zip(self.sizes, self.complementary)]
        self.offsets = np.cumsum([0, *self.widths])
        self.scaled_input_bound = scaled_input_bound

    @property
    def n_auxiliary(self) -> int:
        return int(self.offsets[-1]) if self.full_space else 0

    def bounds(self):
        """(lower, upper) of every auxiliary column: ẑ by interval arithmetic, z over ẑ's range."""
        n_in = len(self.network.input_box[0])
        r0 = (np.full(n_in, -self.scaled_input_bound), np.full(n_in, self.scaled_input_bound))
        lo, hi, parts = *r0, []
        for layer, complementary in zip(self.hidden, self.complementary):
            weight, in_lo, in_hi = layer.weight, lo, hi
            if layer.input_weight is not None:
                weight = np.concatenate([weight, layer.input_weight], axis=1)
                in_lo, in_hi = np.concatenate([lo, r0[0]]), np.concatenate([hi, r0[1]])
            z_lo, z_hi = interval_affine(weight, layer.bias, in_lo, in_hi)
            lo, hi = layer.output_interval(z_lo, z_hi)
            lower, upper = [z_lo, lo], [z_hi, hi]
            if complementary:  # p over max(ẑ, 0)'s range, s = p - ẑ and t = -p s from 0
                n = len(z_lo)
                lower += [np.maximum(z_lo, 0.0), np.zeros(n), np.zeros(n)]
                upper += [np.maximum(z_hi, 0.0), np.maximum(-z_lo, 0.0), np.full(n, np.inf)]
            parts.append((np.concatenate(lower), np.concatenate(upper)))
        return tuple(np.concatenate([p[i] for p in parts]) for i in (0, 1))

    def values(self, x, u):
        """Every auxiliary value per step (rows) for batches x, u: per hidden layer ẑ then z (and p, s, t)."""
        _, layers = self.description.layer_values(np.asarray(x, dtype=float), np.asarray(u, dtype=float))
        parts = []
        for (pre, post), complementary in zip(layers[:-1], self.complementary):
            parts += [pre, post]
            if complementary:
                positive = np.maximum(pre, 0.0)
                parts += [positive, positive - pre, np.zeros_like(pre)]
        return np.concatenate(parts, axis=1)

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
            if self.complementary[index]:
                p, slack, t = (aux[start + k * n : start + (k + 1) * n, :] for k in (2, 3, 4))
                activation = self.hidden[index].activation
                residuals.append(
                    net.ca.vertcat(
                        zhat - net.pre_activation(index, r, r0),
                        z - activation.casadi(zhat, positive=p),
                        p - zhat - slack,
                        p * slack + t,
                    )
                )
            else:
                residuals.append(
                    net.ca.vertcat(zhat - net.pre_activation(index, r, r0), z - net.activate(index, zhat))
                )
            r = z
        last = len(self.hidden)
        out = net.activate(last, net.pre_activation(last, r, r0))
        return [*residuals, x_next - net.unscaled_output(out)]

    def add(self, builder, x_next, x, u, gauss_newton: bool = False):
        """The formulation's equations in the builder; with `gauss_newton` (reduced space) behind
        CasADi's `no_hess`, so that the Lagrangian's Hessian leaves out the network's curvature."""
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
            cut = self.network.ca.no_hess if gauss_newton else (lambda r: r)
            builder.add_matrix_equations(
                "ece", lambda xs, us, xn: cut(self.layer_residuals(None, xs, us, xn)[-1]), *inputs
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
        for index, width in enumerate(self.widths):
            start = int(self.offsets[index])
            gaps[index] = max(gaps[index], outside[:, start : start + width].max())
        return gaps

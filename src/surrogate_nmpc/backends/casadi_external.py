"""`ExternalEquations` inside a CasADi NLP: callbacks for values, Jacobian and Hessian, and the
NLP's derivative functions assembled by hand so CasADi never differentiates a callback itself
(matrix equations, MX expressions of x, join them with derivatives from CasADi's AD).

CasADi's own route to second derivatives of a callback (differentiating its Jacobian) is both slow
and fragile; instead `grad_f`, `jac_g` and `hess_lag` are given to `nlpsol` as Functions that
combine CasADi's exact derivatives of the algebraic part with the external Jacobian and Hessian.
Only first-order reverse mode of the residual is exposed (CasADi uses it for multipliers).
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np


def _triplet(casadi, n_rows, n_cols, rows, cols):
    """A CasADi sparsity from triplets, and the permutation that puts triplet-ordered values into it."""
    sparsity, mapping = casadi.Sparsity.triplet(
        int(n_rows), int(n_cols), [int(r) for r in rows], [int(c) for c in cols], True
    )
    return sparsity, np.asarray(mapping, dtype=int)


@functools.cache
def _evaluator_class(ca):
    """The Callback class behind every external callback (made once: CasADi is imported lazily)."""

    class Evaluator(ca.Callback):
        """A callback with dense vector inputs of the given sizes and one output of the given sparsity,
        whose nonzeros `evaluate` returns in the order `mapping` puts into CasADi's (entries that share
        a nonzero, from an input given twice, are summed, each times `weight`)."""

        def __init__(self, fname, input_sizes, output_sparsity, mapping, evaluate, weight=None):
            ca.Callback.__init__(self)
            self.input_sizes, self.output_sparsity = input_sizes, output_sparsity
            self.mapping, self.evaluate, self.weight = mapping, evaluate, weight
            self.summed = mapping is not None and (
                weight is not None or len(np.unique(mapping)) < len(mapping)
            )
            self.construct(fname, {})

        def get_n_in(self):
            return len(self.input_sizes)

        def get_n_out(self):
            return 1

        def get_sparsity_in(self, i):
            return ca.Sparsity.dense(self.input_sizes[i], 1)

        def get_sparsity_out(self, i):
            return self.output_sparsity

        def has_eval_buffer(self):
            return True

        def eval_buffer(self, arg, res):
            out = np.frombuffer(res[0], dtype=np.float64)
            values = self.evaluate(*(np.frombuffer(a, dtype=np.float64) for a in arg))
            if self.mapping is None:
                out[:] = values
            elif self.summed:
                weights = values if self.weight is None else values * self.weight
                out[:] = np.bincount(self.mapping, weights=weights, minlength=len(out))
            else:
                out[self.mapping] = values
            return 0

    return Evaluator


def _jacobian_callback(ca, equations, name: str, index: np.ndarray, n_variables: int):
    """The Jacobian (n_equations x n_variables) of external equations on the entries `index` of the
    NLP's variables, in the NLP's own columns, as a callback."""
    j_rows, j_cols = equations.jacobian_structure()
    jac_sp, jac_map = _triplet(ca, equations.n_equations, n_variables, j_rows, index[j_cols])
    Evaluator: Any = _evaluator_class(ca)
    return Evaluator(f"{name}_jac", (n_variables,), jac_sp, jac_map, lambda w: equations.jacobian(w[index]))


def make_callbacks(equations, name: str, index, n_variables: int):
    """(residual, jacobian, hessian) CasADi callbacks of one set of external equations whose inputs are
    the entries `index` of the NLP's variable vector (length `n_variables`).

    The callbacks take the whole vector and give the Jacobian (n_equations x n_variables) and the upper
    triangle of the Hessian (n_variables x n_variables) in the NLP's own columns, so the NLP adds them
    as they are (no selection products per call); they write into CasADi's buffers directly."""
    import casadi as ca

    index = np.asarray(index, dtype=int)
    n_r = equations.n_equations
    y_rows, y_cols = equations.hessian_structure()
    h_rows, h_cols = index[y_rows], index[y_cols]
    # upper triangle (CasADi's hess_lag is triu): a lower entry (r >= c) of y is (min, max) in the NLP;
    # an input given twice folds an off-diagonal pair of y onto the NLP's diagonal, where it counts twice
    hess_sp, hess_map = _triplet(
        ca, n_variables, n_variables, np.minimum(h_rows, h_cols), np.maximum(h_rows, h_cols)
    )
    folded = np.where((y_rows != y_cols) & (h_rows == h_cols), 2.0, 1.0)
    hess_weight = None if (folded == 1.0).all() else folded

    Evaluator: Any = _evaluator_class(ca)
    n = n_variables
    jacobian = _jacobian_callback(ca, equations, name, index, n)
    hessian = Evaluator(
        f"{name}_hess",
        (n, n_r),
        hess_sp,
        hess_map,
        lambda w, lam: equations.hessian(w[index], lam),
        hess_weight,
    )

    class Residual(Evaluator):
        """The residuals, with first-order reverse mode (J^T adj through the Jacobian callback)."""

        def has_reverse(self, nadj):
            return nadj == 1

        def get_reverse(self, nadj, fname, inames, onames, opts):
            w, out, adj = ca.MX.sym("w", n), ca.MX.sym("out", n_r), ca.MX.sym("adj", n_r)
            return ca.Function(
                fname, [w, out, adj], [ca.densify(ca.mtimes(jacobian(w).T, adj))], inames, onames, opts
            )

    residual = Residual(name, (n,), ca.Sparsity.dense(n_r, 1), None, lambda w: equations.residuals(w[index]))
    return residual, jacobian, hessian


def differentiable_residual(equations, name: str, index, n_variables: int):
    """The residual of one set of external equations as a callback CasADi can differentiate twice
    itself, for a solver that takes no derivative Functions (fatrop): its Jacobian is the Jacobian
    callback, its reverse mode J^T adj a callback whose own Jacobian is the full Hessian of adj . r
    (w.r.t. the variables) and J^T (w.r.t. adj). Returns the residual and every callback made, which
    the caller keeps alive (CasADi holds no Python references to them)."""
    import casadi as ca

    Evaluator: Any = _evaluator_class(ca)
    index = np.asarray(index, dtype=int)
    n, n_r = n_variables, equations.n_equations
    jacobian = _jacobian_callback(ca, equations, name, index, n)
    j_rows, j_cols = equations.jacobian_structure()
    j_cols = index[j_cols]
    y_rows, y_cols = equations.hessian_structure()
    off = y_rows != y_cols  # the lower triangle of y mirrored: every entry of the symmetric Hessian
    full_rows = np.concatenate([index[y_rows], index[y_cols][off]])
    full_cols = np.concatenate([index[y_cols], index[y_rows][off]])
    full_sp, full_map = _triplet(ca, n, n, full_rows, full_cols)

    def full_hessian_values(w, adj):
        lower = equations.hessian(w[index], adj)
        return np.concatenate([lower, lower[off]])

    full_hessian = Evaluator(f"{name}_hess_full", (n, n_r), full_sp, full_map, full_hessian_values)
    jac_sp = jacobian.get_sparsity_out(0)

    class Sparse(Evaluator):
        """An evaluator that states its Jacobian's sparsity (else CasADi takes it as dense)."""

        def __init__(self, fname, input_sizes, output_sparsity, evaluate, patterns, derivative):
            self.patterns, self.derivative = patterns, derivative
            super().__init__(fname, input_sizes, output_sparsity, None, evaluate)

        def has_jac_sparsity(self, oind, iind):
            return True

        def get_jac_sparsity(self, oind, iind, symmetric):
            return self.patterns[iind]

        def has_jacobian(self):
            return True

        def get_jacobian(self, fname, inames, onames, opts):
            inputs = [ca.MX.sym(f"in{i}", size) for i, size in enumerate(self.input_sizes)]
            out = ca.MX.sym("out", self.output_sparsity)
            return ca.Function(fname, [*inputs, out], self.derivative(*inputs), inames, onames, opts)

    def transposed_product(w, adj):
        return np.bincount(j_cols, weights=equations.jacobian(w[index]) * adj[j_rows], minlength=n)

    adjoint = Sparse(
        f"{name}_adjoint",
        (n, n_r),
        ca.Sparsity.dense(n, 1),
        transposed_product,
        [full_sp, jac_sp.T],
        lambda w, adj: [full_hessian(w, adj), jacobian(w).T],
    )

    class Residual(Sparse):
        def has_reverse(self, nadj):
            return nadj == 1

        def get_reverse(self, nadj, fname, inames, onames, opts):
            w, out, adj = ca.MX.sym("w", n), ca.MX.sym("out", n_r), ca.MX.sym("adj", n_r)
            return ca.Function(fname, [w, out, adj], [adjoint(w, adj)], inames, onames, opts)

    residual = Residual(
        name,
        (n,),
        ca.Sparsity.dense(n_r, 1),
        lambda w: equations.residuals(w[index]),
        [jac_sp],
        lambda w: [jacobian(w)],
    )
    return residual, [residual, jacobian, full_hessian, adjoint]


def external_nlp_functions(
    ca, w_sx, p_sx, f_sx, g_sx, externals, matrices=(), jacobian=None, hessian=None, exact_hessian=True
):
    """The NLP and its derivative Functions: CasADi's exact derivatives of the algebraic part joined
    with the matrix equations' and the external equations' (none at all for a purely algebraic NLP).

    `externals`: list of (equations, callbacks) with callbacks from `make_callbacks` on this NLP's
    variables; `matrices`: functions of the MX vector x giving an MX column of residuals
    (`CasadiBuilder.add_matrix_equations`), differentiated by CasADi's AD on their matrix graph.
    `jacobian` (of g_sx) and `hessian` ((sigma, lam, the symmetric Hessian of sigma f + lam . g)) are
    the algebraic part's where the caller has them already, else CasADi's. Returns the MX NLP dict
    (constraints: the SX ones, the matrix ones, the external ones) and the nlpsol options that hand
    over grad_f, jac_g and, with `exact_hessian`, hess_lag; the caller keeps the callbacks alive
    (CasADi holds no Python references to them).
    """
    n, n_p, m_alg = w_sx.numel(), p_sx.numel(), g_sx.numel()
    if jacobian is None:
        jacobian = ca.jacobian(g_sx, w_sx)
    # one Function per quantity Ipopt asks for: an SX Function computes all its outputs at every call
    objective = ca.Function("objective", [w_sx, p_sx], [f_sx])
    objective_gradient = ca.Function("objective_gradient", [w_sx, p_sx], [f_sx, ca.gradient(f_sx, w_sx)])
    rows = ca.Function("rows", [w_sx, p_sx], [g_sx])
    rows_jacobian = ca.Function("rows_jacobian", [w_sx, p_sx], [g_sx, jacobian])
    w, p = ca.MX.sym("x", n), ca.MX.sym("p", n_p)
    g_mat = [part(w) for part in matrices]
    m_mat = sum(int(g.numel()) for g in g_mat)
    m_ext = sum(eq.n_equations for eq, _ in externals)
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", m_alg + m_mat + m_ext)
    f, grad = objective_gradient(w, p)
    g_a, jac_a = rows_jacobian(w, p)
    g_parts, jac_parts = [g_a, *g_mat], [jac_a, *(ca.jacobian(g_m, w) for g_m in g_mat)]
    for _, (residual, jac_external, _) in externals:
        g_parts.append(residual(w))
        jac_parts.append(jac_external(w))
    options = {
        "grad_f": ca.Function("nlp_grad_f", [w, p], [f, grad]),
        "jac_g": ca.Function("nlp_jac_g", [w, p], [ca.vertcat(*g_parts), ca.vertcat(*jac_parts)]),
    }
    if exact_hessian:
        if hessian is None:
            sigma, lam = ca.SX.sym("sigma"), ca.SX.sym("lam", m_alg)
            hessian = (sigma, lam, ca.hessian(sigma * f_sx + ca.dot(lam, g_sx), w_sx)[0])
        sigma, lam, lagrangian_hessian = hessian
        hess_alg = ca.Function("hess_alg", [w_sx, p_sx, sigma, lam], [ca.triu(lagrangian_hessian)])
        hess = hess_alg(w, p, lam_f, lam_g[:m_alg])
        row = m_alg
        for g_m in g_mat:
            hess = hess + ca.triu(ca.hessian(ca.dot(lam_g[row : row + g_m.numel()], g_m), w)[0])
            row += int(g_m.numel())
        for equations, (_, _, hess_external) in externals:
            hess = hess + hess_external(w, lam_g[row : row + equations.n_equations])
            row += equations.n_equations
        options["hess_lag"] = ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], [hess])
    g_values = ca.vertcat(rows(w, p), *g_parts[1:])
    return {"x": w, "p": p, "f": objective(w, p), "g": g_values}, options

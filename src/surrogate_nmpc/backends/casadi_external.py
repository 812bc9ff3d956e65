"""`ExternalEquations` inside a CasADi NLP: callbacks for values, Jacobian and Hessian, and the
NLP's derivative functions assembled by hand so CasADi never differentiates a callback itself
(matrix equations, MX expressions of x, join them with derivatives from CasADi's AD).

CasADi's own route to second derivatives of a callback (differentiating its Jacobian) is both slow
and fragile; instead `grad_f`, `jac_g` and `hess_lag` are given to `nlpsol` as Functions that
combine CasADi's exact derivatives of the algebraic part with the external Jacobian and Hessian.
Only first-order reverse mode of the residual is exposed (CasADi uses it for multipliers).
"""

from __future__ import annotations

import numpy as np


def _triplet(casadi, n_rows, n_cols, rows, cols):
    """A CasADi sparsity from triplets, and the permutation that puts triplet-ordered values into it."""
    sparsity, mapping = casadi.Sparsity.triplet(
        int(n_rows), int(n_cols), [int(r) for r in rows], [int(c) for c in cols], True
    )
    return sparsity, np.asarray(mapping, dtype=int)


def make_callbacks(equations, name: str):
    """(residual, jacobian, hessian) CasADi callbacks of one set of external equations."""
    import casadi as ca

    n_y, n_r = equations.n_inputs, equations.n_equations
    jac_sp, jac_map = _triplet(ca, n_r, n_y, *equations.jacobian_structure())
    h_rows, h_cols = equations.hessian_structure()
    hess_sp, hess_map = _triplet(ca, n_y, n_y, h_cols, h_rows)  # upper triangle (CasADi's hess_lag is triu)

    def scatter(sparsity, mapping, values):
        nz = np.empty(sparsity.nnz())
        nz[mapping] = values
        return ca.DM(sparsity, nz)

    class Evaluator(ca.Callback):
        """A callback with dense vector inputs of the given sizes and one output of the given sparsity."""

        def __init__(self, fname, input_sizes, output_sparsity, evaluate):
            ca.Callback.__init__(self)
            self.input_sizes, self.output_sparsity, self.evaluate = input_sizes, output_sparsity, evaluate
            self.construct(fname, {})

        def get_n_in(self):
            return len(self.input_sizes)

        def get_n_out(self):
            return 1

        def get_sparsity_in(self, i):
            return ca.Sparsity.dense(self.input_sizes[i], 1)

        def get_sparsity_out(self, i):
            return self.output_sparsity

        def eval(self, arg):
            return [self.evaluate(*(np.asarray(a).ravel() for a in arg))]

    jacobian = Evaluator(
        f"{name}_jac", (n_y,), jac_sp, lambda y: scatter(jac_sp, jac_map, equations.jacobian(y))
    )
    hessian = Evaluator(
        f"{name}_hess",
        (n_y, n_r),
        hess_sp,
        lambda y, lam: scatter(hess_sp, hess_map, equations.hessian(y, lam)),
    )

    class Residual(Evaluator):
        """The residuals, with first-order reverse mode (J^T adj through the Jacobian callback)."""

        def has_reverse(self, nadj):
            return nadj == 1

        def get_reverse(self, nadj, fname, inames, onames, opts):
            y, out, adj = ca.MX.sym("y", n_y), ca.MX.sym("out", n_r), ca.MX.sym("adj", n_r)
            return ca.Function(fname, [y, out, adj], [ca.mtimes(jacobian(y).T, adj)], inames, onames, opts)

    residual = Residual(name, (n_y,), ca.Sparsity.dense(n_r, 1), lambda y: ca.DM(equations.residuals(y)))
    return residual, jacobian, hessian


def external_nlp_functions(ca, w_sx, p_sx, f_sx, g_sx, externals, matrices=()):
    """The NLP and its derivative Functions when external equations or matrix equations are present.

    `externals`: list of (equations, input indices into w, callbacks); `matrices`: functions of the MX
    vector x giving an MX column of residuals (`CasadiBuilder.add_matrix_equations`), differentiated
    by CasADi's AD on their matrix graph. Returns the MX NLP dict (constraints: the SX ones, the
    matrix ones, the external ones) and the nlpsol options that hand over grad_f, jac_g and hess_lag;
    the caller keeps the callbacks alive (CasADi holds no Python references to them).
    """
    n, n_p, m_alg = w_sx.numel(), p_sx.numel(), g_sx.numel()
    sigma, lam_alg = ca.SX.sym("sigma"), ca.SX.sym("lam", m_alg)
    algebraic = ca.Function(
        "algebraic", [w_sx, p_sx], [f_sx, g_sx, ca.gradient(f_sx, w_sx), ca.jacobian(g_sx, w_sx)]
    )
    hess_alg = ca.Function(
        "hess_alg",
        [w_sx, p_sx, sigma, lam_alg],
        [ca.triu(ca.hessian(sigma * f_sx + ca.dot(lam_alg, g_sx), w_sx)[0])],
    )
    w, p = ca.MX.sym("x", n), ca.MX.sym("p", n_p)
    g_mat = [part(w) for part in matrices]
    m_mat = sum(int(g.numel()) for g in g_mat)
    m_ext = sum(eq.n_equations for eq, _, _ in externals)
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", m_alg + m_mat + m_ext)
    f, g_a, grad, jac_a = algebraic(w, p)
    g_parts, jac_parts = [g_a], [jac_a]
    hess = hess_alg(w, p, lam_f, lam_g[:m_alg])
    row = m_alg
    for g_m in g_mat:
        g_parts.append(g_m)
        jac_parts.append(ca.jacobian(g_m, w))
        hess = hess + ca.triu(ca.hessian(ca.dot(lam_g[row : row + g_m.numel()], g_m), w)[0])
        row += int(g_m.numel())
    for equations, index, (residual, jacobian, hessian) in externals:
        select = ca.DM(
            ca.Sparsity.triplet(len(index), n, list(range(len(index))), [int(i) for i in index]), 1.0
        )
        y = ca.mtimes(select, w)
        g_parts.append(residual(y))
        jac_parts.append(ca.mtimes(jacobian(y), select))
        upper = hessian(y, lam_g[row : row + equations.n_equations])
        full = upper + upper.T - ca.diag(ca.diag(upper))
        hess = hess + ca.triu(ca.mtimes(select.T, ca.mtimes(full, select)))
        row += equations.n_equations
    g = ca.vertcat(*g_parts)
    options = {
        "grad_f": ca.Function("nlp_grad_f", [w, p], [f, grad]),
        "jac_g": ca.Function("nlp_jac_g", [w, p], [g, ca.vertcat(*jac_parts)]),
        "hess_lag": ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], [hess]),
    }
    return {"x": w, "p": p, "f": f, "g": g}, options

"""A Pyomo model compiled into evaluators of f, ∇f, g, ∂g/∂w and ∇²L with fixed sparsity.

Algebraic constraints and the objective go through `PyomoToCasadi` (exact SX derivatives), except
linear constraints with numeric coefficients: their coefficients are read off the Pyomo
expressions once, giving both the SX row (one dot product) and the Jacobian row. CasADi's
symbolic Jacobian costs one sweep of the whole graph per colour, and the linear rows of a
full-space network (one per neuron, as wide as the previous layer) need hundreds of colours where
the rest need a few. PyNumero `ExternalGreyBoxBlock`s contribute rows evaluated by their own model: equality
constraints c(in) = 0 and outputs out − h(in) = 0, with their Jacobians and, where the model
provides them, Hessians. Sparsity patterns of grey boxes come from their `declared_structures()` where they
have one (the library's own), else from one evaluation at compile time, and must not change
(PyNumero assumes the same).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import UnsupportedModelError
from .pyomo_to_casadi import PyomoToCasadi, numeric_linear_terms


def _grey_box_blocks(model):
    try:
        from pyomo.contrib.pynumero.interfaces.external_grey_box import ExternalGreyBoxBlock
    except ImportError:  # pragma: no cover - pynumero ships with pyomo
        return []
    return list(model.component_data_objects(ExternalGreyBoxBlock, active=True, descend_into=True))


def linear_form(expr, index: dict[int, int]):
    """(coefficients {variable position: coefficient}, additive terms [(factor, node)]) if `expr` is
    linear in its unfixed variables with numeric coefficients, else None. The additive terms are
    what holds no decision variable (numbers, parameters, fixed variables, parameter expressions)."""
    from pyomo.core.expr import numeric_expr as ne
    from pyomo.core.expr.numvalue import native_types

    coefs: dict[int, float] = {}
    constants: list = []
    stack = [(expr, 1.0)]
    while stack:
        node, scale = stack.pop()
        if type(node) in native_types:
            constants.append((scale, node))
        elif not node.is_expression_type():
            if node.is_variable_type() and not node.fixed:
                i = index[id(node)]
                coefs[i] = coefs.get(i, 0.0) + scale
            else:
                constants.append((scale, node))
        elif not node.is_potentially_variable():
            constants.append((scale, node))
        elif node.is_named_expression_type():
            stack.append((node.expr, scale))
        elif type(node) is ne.LinearExpression and (terms := numeric_linear_terms(node)) is not None:
            factors, leaves, constant = terms  # the common wide node, term by term without the stack
            for factor, leaf in zip(factors, leaves):
                if leaf.is_variable_type() and not leaf.fixed:
                    i = index[id(leaf)]
                    coefs[i] = coefs.get(i, 0.0) + scale * factor
                else:
                    constants.append((scale * factor, leaf))
            constants.append((scale, constant))
        elif isinstance(node, ne.SumExpression):  # includes the other LinearExpressions
            stack.extend((arg, scale) for arg in node.args)
        elif isinstance(node, ne.NegationExpression):
            stack.append((node.args[0], -scale))
        elif isinstance(node, ne.ProductExpression):  # includes MonomialTermExpression
            a, b = node.args
            if type(a) in native_types:
                stack.append((b, scale * a))
            elif type(b) in native_types:
                stack.append((a, scale * b))
            else:
                return None
        elif isinstance(node, ne.DivisionExpression) and type(node.args[1]) in native_types:
            stack.append((node.args[0], scale / node.args[1]))
        else:
            return None
    return coefs, constants


class _LeafCollector:
    """Variables and parameters of expressions, visiting each expression node once across all of them.

    Pyomo's `identify_variables` walks a shared subexpression (a named Expression, or a node that
    array code reuses in several constraints) again wherever it is used, which is exponential in
    the depth of a reduced-space network."""

    def __init__(self):
        from pyomo.core.expr.numeric_expr import LinearExpression
        from pyomo.core.expr.numvalue import native_types
        from pyomo.core.expr.visitor import StreamBasedExpressionVisitor

        collector = self
        self.seen: dict[int, object] = {}  # id -> node, kept so that the id is not reused
        self.found: list = []

        class Visitor(StreamBasedExpressionVisitor):
            def initializeWalker(self, expr):
                return self.beforeChild(None, expr, 0)[0], None

            def beforeChild(self, node, child, child_idx):
                if type(child) in native_types:
                    return False, None
                if not child.is_expression_type():
                    collector.found.append(child)
                    return False, None
                if type(child) is LinearExpression:  # the common wide node: numeric terms without the walker
                    terms = numeric_linear_terms(child)
                    if terms is not None:  # else a parameter coefficient or a nested expression: walk it
                        collector.found.extend(terms[1])
                        return False, None
                if id(child) in collector.seen:
                    return False, None
                collector.seen[id(child)] = child
                return True, None

        self._visitor = Visitor()

    def new_leaves(self, expr):
        self.found = []
        self._visitor.walk_expression(expr)
        return self.found


class ModelContents:
    """What an NLP made from a Pyomo model consists of: active constraints, the objective, grey boxes,
    the unfixed variables they use (`first_variables` first, in order) and their parameters
    (mutable Params and fixed Vars). Variables no active component uses are not part of it."""

    def __init__(self, model, first_variables=()):
        import pyomo.environ as pyo

        self.constraints = list(model.component_data_objects(pyo.Constraint, active=True, descend_into=True))
        objectives = list(model.component_data_objects(pyo.Objective, active=True, descend_into=True))
        if len(objectives) != 1:
            raise UnsupportedModelError(
                f"the Pyomo model needs exactly one active objective, it has {len(objectives)}"
            )
        self.objective = objectives[0]
        self.grey_boxes = _grey_box_blocks(model)
        variables, parameters, seen = [], [], set()

        def add(v, target):
            if id(v) not in seen:
                seen.add(id(v))
                target.append(v)

        leaves = _LeafCollector()

        def collect(expr):
            for leaf in leaves.new_leaves(expr):
                if leaf.is_variable_type():
                    add(leaf, parameters if leaf.fixed else variables)
                elif leaf.is_parameter_type() and getattr(leaf.parent_component(), "mutable", False):
                    add(leaf, parameters)

        for v in first_variables:
            add(v, variables)
        collect(self.objective.expr)
        for con in self.constraints:
            collect(con.body)
            for side in (con.lower, con.upper):
                if side is not None:
                    collect(side)
        for gb in self.grey_boxes:
            for v in [*gb.inputs.values(), *gb.outputs.values()]:
                add(v, variables)
        self.variables, self.parameters = variables, parameters

    @property
    def n_rows(self) -> int:
        """Constraint rows as the solver sees them (grey boxes: equalities plus outputs)."""
        gb_rows = sum(
            b.get_external_model().n_equality_constraints() + b.get_external_model().n_outputs()
            for b in self.grey_boxes
        )
        return len(self.constraints) + gb_rows


@dataclass
class _GreyBox:
    block: object
    model: object
    inputs: np.ndarray  # w indices of the inputs
    outputs: np.ndarray  # w indices of the outputs
    row0: int  # first row of this block in g
    n_eq: int
    n_out: int
    has_hessian: bool
    jac_eq: tuple | None = None  # (rows, cols) in block-local input numbering
    jac_out: tuple | None = None
    hess_eq: tuple | None = None
    hess_out: tuple | None = None


class CompiledPyomoModel:
    """Built once per controller; parameters (mutable Params, fixed Vars) are re-read at every solve."""

    def __init__(self, model, first_variables=()):
        import casadi as ca
        import pyomo.environ as pyo

        self.ca, self.model = ca, model
        contents = ModelContents(model, first_variables)
        self.variables, self.parameters = contents.variables, contents.parameters
        self.n = len(self.variables)
        index = {id(v): i for i, v in enumerate(self.variables)}
        tr = PyomoToCasadi(self.variables, self.parameters)
        objective = contents.objective
        sense = 1.0 if objective.sense == pyo.minimize else -1.0
        f = sense * tr.translate(objective.expr, objective.name)
        rows, lbg, ubg, linear, nonlinear_rows = self._algebraic_rows(contents.constraints, tr, index)
        self.n_algebraic = len(rows)
        jacobian, hessian = self._algebraic_functions(tr, f, rows, linear, nonlinear_rows)
        self.grey_boxes: list[_GreyBox] = []
        row = self.n_algebraic  # grey boxes: rows after the algebraic ones
        for block in contents.grey_boxes:
            gb = self._grey_box(block, index, row)
            self.grey_boxes.append(gb)
            row += gb.n_eq + gb.n_out
            lbg += [0.0] * (gb.n_eq + gb.n_out)
            ubg += [0.0] * (gb.n_eq + gb.n_out)
        self.m = row
        self.lbg, self.ubg = np.array(lbg, dtype=float), np.array(ubg, dtype=float)
        self.exact_hessian = all(gb.has_hessian for gb in self.grey_boxes)
        self.jacobian_structure, self.hessian_structure = self._structures(jacobian, hessian)
        self.lbx = np.array([-np.inf if v.lb is None else v.lb for v in self.variables], dtype=float)
        self.ubx = np.array([np.inf if v.ub is None else v.ub for v in self.variables], dtype=float)

    # ---- algebraic rows -------------------------------------------------------------------
    def _algebraic_rows(self, constraints, tr, index):
        """Every constraint as rows with bounds lbg <= row <= ubg (an inequality with two variable sides
        gives two rows); also the (row, column, coefficient) lists of the linear rows, whose Jacobian is
        read off Pyomo, and the positions of the other rows."""
        ca = self.ca
        rows, lbg, ubg = [], [], []
        linear = ([], [], [])
        nonlinear_rows = []
        for con in constraints:
            sides = [None if s is None else tr.translate(s, con.name) for s in (con.lower, con.upper)]
            constant = [s is None or s.is_constant() for s in sides]
            fixed_sides = all(s is None or not s.is_potentially_variable() for s in (con.lower, con.upper))
            form = linear_form(con.body, index) if fixed_sides and (all(constant) or con.equality) else None
            if form is None:
                nonlinear_rows.append(len(rows))
                body = tr.translate(con.body, con.name)
            else:  # a linear row: its SX is one dot product and its Jacobian row the coefficients
                coefs, constants = form
                cols = list(coefs)
                linear[0].extend([len(rows)] * len(cols))
                linear[1].extend(cols)
                linear[2].extend(coefs.values())
                body = ca.dot(ca.DM(list(coefs.values())), tr.w[cols]) if cols else ca.SX(0)
                for factor, node in constants:
                    body += factor * tr.translate(node, con.name)
            if all(constant):
                rows.append(body)
                lbg.append(-np.inf if sides[0] is None else float(sides[0]))
                ubg.append(np.inf if sides[1] is None else float(sides[1]))
            elif con.equality:
                rows.append(body - sides[0])
                lbg.append(0.0)
                ubg.append(0.0)
            else:
                for side, is_lower in ((sides[0], True), (sides[1], False)):
                    if side is not None:
                        rows.append(body - side)
                        lbg.append(0.0 if is_lower else -np.inf)
                        ubg.append(np.inf if is_lower else 0.0)
        return rows, lbg, ubg, linear, nonlinear_rows

    def _algebraic_functions(self, tr, f, rows, linear, nonlinear_rows):
        """CasADi functions of f, ∇f, g, the nonlinear rows' Jacobian and the lower Hessian of the
        Lagrangian; returns the (rows, columns) of the algebraic Jacobian and of that Hessian."""
        ca = self.ca
        g = ca.vertcat(*rows) if rows else ca.SX(0, 1)
        g_nonlinear = ca.vertcat(*(rows[i] for i in nonlinear_rows)) if nonlinear_rows else ca.SX(0, 1)
        w, p = tr.w, tr.p
        sigma = ca.SX.sym("sigma")
        lam = ca.SX.sym("lam", len(rows))
        jac = ca.jacobian(g_nonlinear, w)
        lam_nonlinear = lam[nonlinear_rows] if nonlinear_rows else ca.SX(0, 1)
        hess = ca.tril(ca.hessian(sigma * f + ca.dot(lam_nonlinear, g_nonlinear), w)[0])
        self._f = ca.Function("f", [w, p], [f])
        self._grad = ca.Function("grad_f", [w, p], [ca.gradient(f, w)])
        self._g = ca.Function("g", [w, p], [g])
        self._jac = ca.Function("jac_g", [w, p], [jac])
        self._hess = ca.Function("hess_l", [w, p, sigma, lam], [hess])
        self._linear_jacobian = np.asarray(linear[2], dtype=float)
        jr, jc = jac.sparsity().get_triplet()
        jr = np.concatenate(
            [
                np.asarray(linear[0], dtype=int),
                np.asarray(nonlinear_rows, dtype=int)[np.asarray(jr, dtype=int)],
            ]
        )
        jc = np.concatenate([np.asarray(linear[1], dtype=int), np.asarray(jc, dtype=int)])
        hr, hc = hess.sparsity().get_triplet()
        return (jr, jc), (np.asarray(hr, dtype=int), np.asarray(hc, dtype=int))

    def _structures(self, jacobian, hessian):
        """The (rows, columns) of the whole Jacobian and lower Hessian: the algebraic part's, then each grey box's."""
        jac_rows, jac_cols = [jacobian[0]], [jacobian[1]]
        hess_rows, hess_cols = [hessian[0]], [hessian[1]]
        for gb in self.grey_boxes:
            if gb.n_eq:
                jac_rows.append(gb.row0 + gb.jac_eq[0])
                jac_cols.append(gb.inputs[gb.jac_eq[1]])
            if gb.n_out:
                out_rows = gb.row0 + gb.n_eq + np.arange(gb.n_out)
                jac_rows += [out_rows, gb.row0 + gb.n_eq + gb.jac_out[0]]
                jac_cols += [gb.outputs, gb.inputs[gb.jac_out[1]]]
            if gb.has_hessian:
                for pattern in (gb.hess_eq, gb.hess_out):
                    if pattern is not None:
                        r, c = gb.inputs[pattern[0]], gb.inputs[pattern[1]]
                        hess_rows.append(np.maximum(r, c))
                        hess_cols.append(np.minimum(r, c))
        return (np.concatenate(jac_rows), np.concatenate(jac_cols)), (
            np.concatenate(hess_rows),
            np.concatenate(hess_cols),
        )

    # ---- grey boxes -----------------------------------------------------------------------
    def _grey_box(self, block, index, row0) -> _GreyBox:
        """A grey box whose rows start at `row0`, with its sparsity patterns."""
        ext = block.get_external_model()
        if ext.has_objective():
            raise UnsupportedModelError(f"grey box {block.name}: grey-box objectives are not supported")
        gb = _GreyBox(
            block=block,
            model=ext,
            inputs=np.array([index[id(v)] for v in block.inputs.values()], dtype=int),
            outputs=np.array([index[id(v)] for v in block.outputs.values()], dtype=int),
            row0=row0,
            n_eq=ext.n_equality_constraints(),
            n_out=ext.n_outputs(),
            has_hessian=(
                ext.n_equality_constraints() == 0 or hasattr(ext, "evaluate_hessian_equality_constraints")
            )
            and (ext.n_outputs() == 0 or hasattr(ext, "evaluate_hessian_outputs")),
        )
        self._structure_of(gb)
        return gb

    def _structure_of(self, gb: _GreyBox) -> None:
        # the library's own grey boxes (pyomo_model.grey_box_model) declare their patterns
        declared = getattr(gb.model, "declared_structures", None)
        if declared is not None and gb.n_out == 0:
            jacobian, hessian = declared()
            gb.jac_eq = tuple(np.asarray(a, dtype=int) for a in jacobian)
            gb.hess_eq = tuple(np.asarray(a, dtype=int) for a in hessian) if gb.has_hessian else None
            return
        gb.model.set_input_values(
            np.array([v.value if v.value is not None else 0.0 for v in gb.block.inputs.values()], dtype=float)
        )
        if gb.n_eq:
            j = gb.model.evaluate_jacobian_equality_constraints().tocoo()
            gb.jac_eq = (j.row.astype(int), j.col.astype(int))
        if gb.n_out:
            j = gb.model.evaluate_jacobian_outputs().tocoo()
            gb.jac_out = (j.row.astype(int), j.col.astype(int))
        if gb.has_hessian:
            if gb.n_eq:
                gb.model.set_equality_constraint_multipliers(np.zeros(gb.n_eq))
                h = gb.model.evaluate_hessian_equality_constraints().tocoo()
                gb.hess_eq = (h.row.astype(int), h.col.astype(int))
            if gb.n_out:
                gb.model.set_output_constraint_multipliers(np.zeros(gb.n_out))
                h = gb.model.evaluate_hessian_outputs().tocoo()
                gb.hess_out = (h.row.astype(int), h.col.astype(int))

    @staticmethod
    def _values_in(matrix, pattern, name):
        coo = matrix.tocoo()
        if coo.nnz != len(pattern[0]) or not (
            np.array_equal(coo.row, pattern[0]) and np.array_equal(coo.col, pattern[1])
        ):
            raise UnsupportedModelError(f"grey box {name}: the sparsity pattern changed between evaluations")
        return coo.data

    # ---- evaluation -----------------------------------------------------------------------
    def parameter_values(self) -> np.ndarray:
        from pyomo.core.expr.numvalue import value

        return np.array([value(q) for q in self.parameters], dtype=float)

    def objective(self, w, p):
        return float(self._f(w, p))

    def gradient(self, w, p):
        return np.asarray(self._grad(w, p)).ravel()

    def constraints(self, w, p):
        parts = [np.asarray(self._g(w, p)).ravel()]
        for gb in self.grey_boxes:
            gb.model.set_input_values(w[gb.inputs])
            if gb.n_eq:
                parts.append(np.asarray(gb.model.evaluate_equality_constraints(), dtype=float))
            if gb.n_out:
                parts.append(w[gb.outputs] - np.asarray(gb.model.evaluate_outputs(), dtype=float))
        return np.concatenate(parts)

    def jacobian(self, w, p):
        parts = [self._linear_jacobian, np.asarray(self._jac(w, p).nonzeros(), dtype=float)]
        for gb in self.grey_boxes:
            gb.model.set_input_values(w[gb.inputs])
            if gb.n_eq:
                parts.append(
                    self._values_in(
                        gb.model.evaluate_jacobian_equality_constraints(), gb.jac_eq, gb.block.name
                    )
                )
            if gb.n_out:
                parts += [
                    np.ones(gb.n_out),
                    -self._values_in(gb.model.evaluate_jacobian_outputs(), gb.jac_out, gb.block.name),
                ]
        return np.concatenate(parts)

    def hessian(self, w, p, lagrange, obj_factor):
        parts = [
            np.asarray(self._hess(w, p, obj_factor, lagrange[: self.n_algebraic]).nonzeros(), dtype=float)
        ]
        for gb in self.grey_boxes:
            gb.model.set_input_values(w[gb.inputs])
            if gb.n_eq:
                gb.model.set_equality_constraint_multipliers(lagrange[gb.row0 : gb.row0 + gb.n_eq])
                parts.append(
                    self._values_in(
                        gb.model.evaluate_hessian_equality_constraints(), gb.hess_eq, gb.block.name
                    )
                )
            if gb.n_out:
                start = gb.row0 + gb.n_eq
                gb.model.set_output_constraint_multipliers(lagrange[start : start + gb.n_out])
                parts.append(
                    -self._values_in(gb.model.evaluate_hessian_outputs(), gb.hess_out, gb.block.name)
                )
        return np.concatenate(parts)

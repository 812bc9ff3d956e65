"""A Pyomo model compiled once into CasADi SX (f, g, ∂g/∂w, ∇²L) with fixed sparsity, for both Pyomo
Ipopt backends: pyomo-cyipopt evaluates it through numeric callbacks, pyomo-casadi hands it to nlpsol.

Algebraic constraints and the objective go through `PyomoToCasadi` (exact SX derivatives), except
linear constraints with numeric coefficients: their coefficients are read off the Pyomo
expressions once, giving both the SX row (one dot product) and the Jacobian row. CasADi's
symbolic Jacobian costs one sweep of the whole graph per colour, and the linear rows of a
full-space network (one per neuron, as wide as the previous layer) need hundreds of colours where
the rest need a few. PyNumero `ExternalGreyBoxBlock`s become `ExternalEquations` (equality
constraints c(in) = 0 and outputs out − h(in) = 0, with their Jacobians and, where the model
provides them, Hessians) whose rows follow the algebraic ones.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from ..errors import UnsupportedModelError
from ..interfaces.backend import CompiledNLP, ExternalEquations, SolveResult
from ..status import ipopt_status
from .ipopt_options import IpoptLog, reported_iterations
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


def _bounded_expression(con):
    """(lower, body, upper) of a constraint, read once: each of Pyomo's `lower`, `body` and `upper`
    rebuilds all three (for `a == b` with variables on both sides, a new `a - b` expression)."""
    from pyomo.core.expr.numvalue import as_numeric

    try:
        parts = con.to_bounded_expression()
    except ValueError:  # a ranged constraint with a variable bound: the properties say what is wrong
        parts = (con.lower, con.body, con.upper)
    return tuple(None if x is None else as_numeric(x) for x in parts)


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
            for part in _bounded_expression(con):
                if part is not None:
                    collect(part)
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


_NO_PATTERN = (np.zeros(0, dtype=int), np.zeros(0, dtype=int))


def _pattern_of(matrix) -> tuple[np.ndarray, np.ndarray]:
    coo = matrix.tocoo()
    return coo.row.astype(int), coo.col.astype(int)


def _concatenated(parts, dtype=float) -> np.ndarray:
    return np.concatenate(parts) if parts else np.zeros(0, dtype=dtype)


class GreyBoxEquations(ExternalEquations):
    """A PyNumero grey box as external equations r(y) = 0 over y = (inputs, outputs): its equality
    constraints c(in) = 0, then out − h(in) = 0. Both Pyomo Ipopt backends take every grey box in this
    one form. The sparsity patterns come from one evaluation at compile time and must not change
    (PyNumero assumes the same); a model without Hessian methods has `has_hessian` False."""

    def __init__(self, block):
        model = block.get_external_model()
        if model.has_objective():
            raise UnsupportedModelError(f"grey box {block.name}: grey-box objectives are not supported")
        self.block, self.model, self.name = block, model, block.name
        self.n_in, self.n_eq, self.n_out = (
            len(block.inputs),
            model.n_equality_constraints(),
            model.n_outputs(),
        )
        self.n_inputs, self.n_equations = self.n_in + self.n_out, self.n_eq + self.n_out
        self.has_hessian = (self.n_eq == 0 or hasattr(model, "evaluate_hessian_equality_constraints")) and (
            self.n_out == 0 or hasattr(model, "evaluate_hessian_outputs")
        )
        model.set_input_values(
            np.array([0.0 if v.value is None else v.value for v in block.inputs.values()], dtype=float)
        )
        self.jac_eq = (
            _pattern_of(model.evaluate_jacobian_equality_constraints()) if self.n_eq else _NO_PATTERN
        )
        self.jac_out = _pattern_of(model.evaluate_jacobian_outputs()) if self.n_out else _NO_PATTERN
        self.hess_eq = self.hess_out = _NO_PATTERN
        if self.has_hessian and self.n_eq:
            model.set_equality_constraint_multipliers(np.zeros(self.n_eq))
            self.hess_eq = _pattern_of(model.evaluate_hessian_equality_constraints())
        if self.has_hessian and self.n_out:
            model.set_output_constraint_multipliers(np.zeros(self.n_out))
            self.hess_out = _pattern_of(model.evaluate_hessian_outputs())

    def _values_in(self, matrix, pattern):
        coo = matrix.tocoo()
        if coo.nnz != len(pattern[0]) or not (
            np.array_equal(coo.row, pattern[0]) and np.array_equal(coo.col, pattern[1])
        ):
            raise UnsupportedModelError(
                f"grey box {self.name}: the sparsity pattern changed between evaluations"
            )
        return coo.data

    def residuals(self, y):
        self.model.set_input_values(y[: self.n_in])
        parts = []
        if self.n_eq:
            parts.append(np.asarray(self.model.evaluate_equality_constraints(), dtype=float))
        if self.n_out:
            parts.append(y[self.n_in :] - np.asarray(self.model.evaluate_outputs(), dtype=float))
        return _concatenated(parts)

    def jacobian_structure(self):
        rows = [self.jac_eq[0], self.n_eq + np.arange(self.n_out), self.n_eq + self.jac_out[0]]
        cols = [self.jac_eq[1], self.n_in + np.arange(self.n_out), self.jac_out[1]]
        return np.concatenate(rows), np.concatenate(cols)

    def jacobian(self, y):
        self.model.set_input_values(y[: self.n_in])
        parts = []
        if self.n_eq:
            parts.append(self._values_in(self.model.evaluate_jacobian_equality_constraints(), self.jac_eq))
        if self.n_out:
            parts += [
                np.ones(self.n_out),
                -self._values_in(self.model.evaluate_jacobian_outputs(), self.jac_out),
            ]
        return _concatenated(parts)

    def hessian_structure(self):
        rows = np.concatenate([self.hess_eq[0], self.hess_out[0]])
        cols = np.concatenate([self.hess_eq[1], self.hess_out[1]])
        return np.maximum(rows, cols), np.minimum(rows, cols)  # the lower triangle, whichever PyNumero gave

    def hessian(self, y, multipliers):
        self.model.set_input_values(y[: self.n_in])
        parts = []
        if self.has_hessian and self.n_eq:
            self.model.set_equality_constraint_multipliers(multipliers[: self.n_eq])
            parts.append(self._values_in(self.model.evaluate_hessian_equality_constraints(), self.hess_eq))
        if self.has_hessian and self.n_out:
            self.model.set_output_constraint_multipliers(multipliers[self.n_eq :])
            parts.append(-self._values_in(self.model.evaluate_hessian_outputs(), self.hess_out))
        return _concatenated(parts)


@dataclass
class External:
    """External equations in the compiled NLP: over the entries `index` of w, giving rows from `row0`."""

    equations: ExternalEquations
    index: np.ndarray
    row0: int

    @property
    def has_hessian(self) -> bool:
        return getattr(self.equations, "has_hessian", True)


def external_of(block, index) -> External:
    """A grey box as external equations; the library's own (`pyomo_model.grey_box_model`) gives back the
    `ExternalEquations` it wraps, evaluated without PyNumero's sparse matrices in between."""
    model = block.get_external_model()
    equations = getattr(model, "external_equations", None)
    if not isinstance(equations, ExternalEquations):
        equations = GreyBoxEquations(block)
    variables = [*block.inputs.values(), *block.outputs.values()]
    return External(equations, np.array([index[id(v)] for v in variables], dtype=int), 0)


class CompiledPyomoModel:
    """One compilation shared by both Pyomo Ipopt backends: the algebraic part as CasADi SX in w and p
    (objective `f`, rows `g`, their Jacobian `jac_g`, the Hessian `hess_lag` of sigma f + lam . g),
    bounds, and the grey boxes as external equations whose rows follow the algebraic ones.
    pyomo-cyipopt evaluates it through numeric callbacks (built on first use), pyomo-casadi hands
    the SX to nlpsol. Parameters (mutable Params, fixed Vars) are re-read at every solve."""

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
        self.w, self.p = tr.w, tr.p
        self.f = sense * tr.translate(objective.expr, objective)
        rows, lbg, ubg, linear, nonlinear_rows = self._algebraic_rows(contents.constraints, tr, index)
        self.n_algebraic = len(rows)
        self.g = ca.vertcat(*rows) if rows else ca.SX(0, 1)
        self._derivatives(rows, linear, nonlinear_rows)
        self.externals: list[External] = []
        row = self.n_algebraic  # grey boxes: rows after the algebraic ones
        for block in contents.grey_boxes:
            external = external_of(block, index)
            external.row0 = row
            self.externals.append(external)
            n_rows = external.equations.n_equations
            row += n_rows
            lbg += [0.0] * n_rows
            ubg += [0.0] * n_rows
        self.m = row
        self.lbg, self.ubg = np.array(lbg, dtype=float), np.array(ubg, dtype=float)
        self.exact_hessian = all(e.has_hessian for e in self.externals)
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
            lower, con_body, upper = _bounded_expression(con)
            sides = [None if s is None else tr.translate(s, con) for s in (lower, upper)]
            constant = [s is None or s.is_constant() for s in sides]
            fixed_sides = all(s is None or not s.is_potentially_variable() for s in (lower, upper))
            form = linear_form(con_body, index) if fixed_sides and (all(constant) or con.equality) else None
            if form is None:
                nonlinear_rows.append(len(rows))
                body = tr.translate(con_body, con)
            else:  # a linear row: its SX is one dot product and its Jacobian row the coefficients
                coefs, constants = form
                cols = list(coefs)
                linear[0].extend([len(rows)] * len(cols))
                linear[1].extend(cols)
                linear[2].extend(coefs.values())
                body = ca.dot(ca.DM(list(coefs.values())), tr.w[cols]) if cols else ca.SX(0)
                for factor, node in constants:
                    body += factor * tr.translate(node, con)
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

    def _derivatives(self, rows, linear, nonlinear_rows):
        """`jac_g`: the linear rows' coefficients as constants and CasADi's Jacobian of the other rows
        only; `hess_lag` (symmetric, in `sigma` and `lam`): the linear rows add nothing to it."""
        ca = self.ca
        w = self.w
        g_nonlinear = ca.vertcat(*(rows[i] for i in nonlinear_rows)) if nonlinear_rows else ca.SX(0, 1)
        jac = ca.jacobian(g_nonlinear, w)
        jr, jc = jac.sparsity().get_triplet()
        jr = np.concatenate(
            [
                np.asarray(linear[0], dtype=int),
                np.asarray(nonlinear_rows, dtype=int)[np.asarray(jr, dtype=int)],
            ]
        )
        jc = np.concatenate([np.asarray(linear[1], dtype=int), np.asarray(jc, dtype=int)])
        sparsity, mapping = ca.Sparsity.triplet(len(rows), self.n, jr.tolist(), jc.tolist(), True)
        triplet_values = ca.vertcat(ca.DM(np.asarray(linear[2], dtype=float).reshape(-1, 1)), jac.nz[:])
        order = np.empty(len(mapping), dtype=int)
        order[np.asarray(mapping, dtype=int)] = np.arange(len(mapping))
        self.jac_g = ca.SX(sparsity, triplet_values[order.tolist()])
        self.sigma, self.lam = ca.SX.sym("sigma"), ca.SX.sym("lam", len(rows))
        lam_nonlinear = self.lam[nonlinear_rows] if nonlinear_rows else ca.SX(0, 1)
        self.hess_lag = ca.hessian(self.sigma * self.f + ca.dot(lam_nonlinear, g_nonlinear), w)[0]

    # ---- numeric evaluation (pyomo-cyipopt's callbacks) ------------------------------------
    @functools.cached_property
    def _functions(self):
        ca, w, p = self.ca, self.w, self.p
        hess_lower = ca.tril(self.hess_lag)
        return SimpleNamespace(
            f=ca.Function("f", [w, p], [self.f]),
            grad=ca.Function("grad_f", [w, p], [ca.gradient(self.f, w)]),
            g=ca.Function("g", [w, p], [self.g]),
            jac=ca.Function("jac_g", [w, p], [self.jac_g]),
            hess=ca.Function("hess_l", [w, p, self.sigma, self.lam], [hess_lower]),
            hess_sparsity=hess_lower.sparsity(),
        )

    @functools.cached_property
    def jacobian_structure(self):
        """The (rows, columns) of the whole Jacobian: the algebraic part's, then each grey box's."""
        jr, jc = self.jac_g.sparsity().get_triplet()
        rows, cols = [np.asarray(jr, dtype=int)], [np.asarray(jc, dtype=int)]
        for e in self.externals:
            r, c = e.equations.jacobian_structure()
            rows.append(e.row0 + np.asarray(r, dtype=int))
            cols.append(e.index[np.asarray(c, dtype=int)])
        return np.concatenate(rows), np.concatenate(cols)

    @functools.cached_property
    def hessian_structure(self):
        """The (rows, columns) of the lower Hessian of the Lagrangian: the algebraic part's, then each grey box's."""
        hr, hc = self._functions.hess_sparsity.get_triplet()
        rows, cols = [np.asarray(hr, dtype=int)], [np.asarray(hc, dtype=int)]
        for e in self.externals:
            local_rows, local_cols = e.equations.hessian_structure()
            r, c = e.index[np.asarray(local_rows, dtype=int)], e.index[np.asarray(local_cols, dtype=int)]
            rows.append(np.maximum(r, c))
            cols.append(np.minimum(r, c))
        return np.concatenate(rows), np.concatenate(cols)

    def parameter_values(self) -> np.ndarray:
        from pyomo.core.expr.numvalue import value

        return np.array([value(q) for q in self.parameters], dtype=float)

    def objective(self, w, p):
        return float(self._functions.f(w, p))

    def gradient(self, w, p):
        return np.asarray(self._functions.grad(w, p)).ravel()

    def constraints(self, w, p):
        parts = [np.asarray(self._functions.g(w, p)).ravel()]
        parts += [np.asarray(e.equations.residuals(w[e.index]), dtype=float) for e in self.externals]
        return np.concatenate(parts)

    def jacobian(self, w, p):
        parts = [np.asarray(self._functions.jac(w, p).nonzeros(), dtype=float)]
        parts += [np.asarray(e.equations.jacobian(w[e.index]), dtype=float) for e in self.externals]
        return np.concatenate(parts)

    def hessian(self, w, p, lagrange, obj_factor):
        parts = [np.asarray(self._functions.hess(w, p, obj_factor, lagrange[: self.n_algebraic]).nonzeros())]
        for e in self.externals:
            multipliers = lagrange[e.row0 : e.row0 + e.equations.n_equations]
            parts.append(np.asarray(e.equations.hessian(w[e.index], multipliers), dtype=float))
        return np.concatenate(parts)


class CompiledPyomoNLP(IpoptLog, CompiledNLP):
    """What both Pyomo Ipopt backends share: one compilation, the start point (the builder's blocks
    packed over the last successful solution, clipped to the bounds), the parameters re-read at every
    solve, Ipopt's options (a limited-memory Hessian where a grey box has none) and the result."""

    def __init__(self, builder, config):
        self.builder, self.config = builder, config
        self.compiled = CompiledPyomoModel(builder.model, builder.builder_variable_data())
        self.n_variables, self.n_constraints = self.compiled.n, self.compiled.m
        self.layout = builder.variable_layout()  # the builder's blocks come first in the compiled vector
        self.last = np.array(
            [0.0 if v.value is None else v.value for v in self.compiled.variables], dtype=float
        )

    def ipopt_options(self) -> dict[str, int | float | str]:
        opts = super().ipopt_options()
        if not self.compiled.exact_hessian:
            opts.setdefault("hessian_approximation", "limited-memory")
        return opts

    def start(self, parameters, initial) -> tuple[np.ndarray, np.ndarray]:
        """The start point and the parameter vector of a solve."""
        self.builder.set_parameters(parameters)
        c = self.compiled
        return np.clip(self.layout.pack(initial, base=self.last), c.lbx, c.ubx), c.parameter_values()

    def result(self, status_name, w, objective, iterations, elapsed) -> SolveResult:
        status = ipopt_status(status_name)
        if status.success:
            self.last = np.asarray(w, dtype=float)
        return SolveResult(
            status=status,
            values=self.layout.unpack(w),
            objective=float(objective),
            iterations=reported_iterations(status_name, iterations),
            solve_time_s=elapsed,
            message=status_name,
        )

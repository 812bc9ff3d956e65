"""Pyomo expression trees compiled into CasADi SX, for exact sparse derivatives without the ASL.

PyNumero's `PyomoNLP` and Pyomo's own `cyipopt` solver need the compiled `pynumero_ASL` library,
which many machines lack. Translating the model's expressions into CasADi gives the same exact
first and second derivatives (CasADi's AD on the expression graph) with sparsity patterns.

Leaves: unfixed variables become entries of the decision vector `w`; mutable parameters and fixed
variables become entries of the parameter vector `p` (their values are read at every solve, so
the model is compiled once); immutable parameters and constants become numbers. Every expression
node is translated once and its SX shared wherever the node recurs — named `Expression`s and the
subexpressions array code reuses (a rate in five species balances, a rate constant of an input
temperature in every node) — so the SX graph keeps the model's sharing and stays linear in size.
"""

from __future__ import annotations

from typing import Any

from ..errors import UnsupportedExpressionError


def _unary_functions(ca):
    return {
        "exp": ca.exp,
        "log": ca.log,
        "log10": ca.log10,
        "sqrt": ca.sqrt,
        "sin": ca.sin,
        "cos": ca.cos,
        "tan": ca.tan,
        "asin": ca.asin,
        "acos": ca.acos,
        "atan": ca.atan,
        "sinh": ca.sinh,
        "cosh": ca.cosh,
        "tanh": ca.tanh,
        "asinh": ca.asinh,
        "acosh": ca.acosh,
        "atanh": ca.atanh,
        "abs": ca.fabs,
    }


def numeric_linear_terms(expr):
    """(coefficients, leaves, constant) of a Pyomo LinearExpression whose terms are numbers, leaves
    (variables, parameters) and number-times-variable monomials; None when a term or a coefficient
    is an expression of its own. The wide nodes of transcriptions and networks read in one loop."""
    from pyomo.core.expr.numeric_expr import MonomialTermExpression
    from pyomo.core.expr.numvalue import native_numeric_types

    coefs, leaves, constant = [], [], 0.0
    for term in expr.args:
        coef = 1.0
        if type(term) is MonomialTermExpression and type(term.args[0]) in native_numeric_types:
            coef, term = term.args
        if type(term) in native_numeric_types:
            constant += float(term)
        elif term.is_expression_type():
            return None
        else:
            coefs.append(float(coef))
            leaves.append(term)
    return coefs, leaves, constant


class _Scaled:
    """A number times a translated sub-expression, not multiplied out yet: a sum of many of them
    becomes one CasADi dot product (each scalar product through CasADi's Python bindings costs
    tens of microseconds, and a reduced-space network has hundreds of thousands)."""

    __slots__ = ("coef", "value")

    def __init__(self, coef: float, value):
        self.coef, self.value = coef, value

    def materialize(self):
        return self.coef * self.value


def _materialized(value):
    return value.materialize() if type(value) is _Scaled else value


class PyomoToCasadi:
    """Translates expressions of one model; keeps the symbol tables shared across expressions."""

    def __init__(self, variables, parameters):
        """`variables` and `parameters`: ordered lists of Pyomo data objects (w and p entries)."""
        import casadi as ca
        from pyomo.core.expr import numeric_expr as ne
        from pyomo.core.expr.numvalue import native_numeric_types, value

        self.ca, self.ne, self.value = ca, ne, value
        self.native = native_numeric_types
        self.w = ca.SX.sym("w", len(variables))
        self.p = ca.SX.sym("p", len(parameters))
        w_entries, p_entries = ca.vertsplit(self.w), ca.vertsplit(self.p)
        self.leaves: dict[int, Any] = {id(v): s for v, s in zip(variables, w_entries)}
        self.leaves.update({id(q): s for q, s in zip(parameters, p_entries)})
        #: id(node) -> (node, SX); the node is kept so that its id cannot be reused while this lives
        self.translated: dict[int, tuple[Any, Any]] = {}
        self.unary = _unary_functions(ca)
        self._visitor = self._make_visitor()

    def _leaf(self, obj, where):
        symbol = self.leaves.get(id(obj))
        if symbol is not None:
            return symbol
        if obj.is_variable_type():
            raise UnsupportedExpressionError(
                f"{where}: variable {obj.name} is neither a decision variable nor fixed (is it on a deactivated block?)"
            )
        if obj.is_parameter_type() and getattr(obj.parent_component(), "mutable", False):
            raise UnsupportedExpressionError(f"{where}: mutable parameter {obj.name} was not registered")
        return float(self.value(obj))

    def _make_visitor(self):
        from pyomo.core.expr.visitor import StreamBasedExpressionVisitor

        translator = self

        class Visitor(StreamBasedExpressionVisitor):
            where = ""

            def initializeWalker(self, expr):
                if type(expr) in translator.native:
                    return False, float(expr)
                if not expr.is_expression_type():
                    return False, translator._leaf(expr, self.where)
                if id(expr) in translator.translated:
                    return False, translator.translated[id(expr)][1]
                return True, None

            def beforeChild(self, node, child, child_idx):
                if type(child) in translator.native:
                    return False, float(child)
                if type(child) is translator.ne.LinearExpression:
                    linear = translator._linear(child, self.where)
                    if linear is not None:
                        return False, linear
                if not child.is_expression_type():
                    return False, translator._leaf(child, self.where)
                if id(child) in translator.translated:
                    return False, translator.translated[id(child)][1]
                return True, None

            def exitNode(self, node, data):
                result = translator._combine(node, data, self.where)
                if node.is_named_expression_type():
                    result = _materialized(result)
                translator.translated[id(node)] = (node, result)
                return result

        return Visitor()

    def _linear(self, expr, where):
        """A LinearExpression with numeric coefficients as one dot product, or None to walk it."""
        terms = numeric_linear_terms(expr)
        if terms is None:
            return None
        coefs, leaves, constant = terms
        if not leaves:
            return constant
        ca = self.ca
        return ca.dot(ca.DM(coefs), ca.vertcat(*(self._leaf(leaf, where) for leaf in leaves))) + constant

    def _combine(self, node, args, where):
        ne, ca = self.ne, self.ca
        if node.is_named_expression_type():
            return args[0]
        if isinstance(node, ne.SumExpression):  # includes LinearExpression and NPV sums
            scaled = [a for a in args if type(a) is _Scaled]
            if len(scaled) > 2:
                rest = [a for a in args if type(a) is not _Scaled]
                total = ca.dot(ca.DM([a.coef for a in scaled]), ca.vertcat(*(a.value for a in scaled)))
                return total + ca.sum1(ca.vertcat(*rest)) if rest else total
            args = [_materialized(a) for a in args]
            if len(args) > 2:  # one CasADi call instead of a chain of Python-level additions
                return ca.sum1(ca.vertcat(*args))
            return args[0] + args[1] if len(args) == 2 else (args[0] if args else 0.0)
        args = [_materialized(a) for a in args]
        if isinstance(node, ne.NegationExpression):
            return -args[0]
        if isinstance(node, ne.ProductExpression):  # includes MonomialTermExpression
            if type(args[0]) is float and type(args[1]) is not float:
                return _Scaled(args[0], args[1])
            return args[0] * args[1]
        if isinstance(node, ne.DivisionExpression):
            return args[0] / args[1]
        if isinstance(node, ne.PowExpression):
            return args[0] ** args[1]
        if isinstance(node, ne.UnaryFunctionExpression):  # includes AbsExpression
            fn = self.unary.get(node.getname())
            if fn is None:
                raise UnsupportedExpressionError(
                    f"{where}: cannot translate Pyomo expression node UnaryFunctionExpression ({node.getname()}) to CasADi"
                )
            return fn(args[0])
        if isinstance(node, ne.MaxExpression):
            return ca.mmax(ca.vertcat(*args))
        if isinstance(node, ne.MinExpression):
            return ca.mmin(ca.vertcat(*args))
        raise UnsupportedExpressionError(
            f"{where}: cannot translate Pyomo expression node {type(node).__name__} to CasADi"
        )

    def translate(self, expr, where: Any = "expression"):
        """The CasADi SX of one Pyomo expression; `where` (a component, or a string) names it in errors,
        formatted only when one is raised (a component's name costs a walk up its parents)."""
        self._visitor.where = where
        result = _materialized(self._visitor.walk_expression(expr))
        return self.ca.SX(result) if isinstance(result, float) else result


def numeric_function(variables, expressions, where: str):
    """Pyomo expressions as one numeric function of the variables' values (a flat array in, a flat
    array out), through the translator, which shares named sub-expressions: Pyomo's own `value()`
    re-evaluates them and is exponential in the depth of a reduced-space network."""
    import casadi as ca
    import numpy as np

    tr = PyomoToCasadi(variables, [])
    fn = ca.Function("numeric", [tr.w], [ca.vertcat(*(tr.translate(e, where) for e in expressions))])
    return lambda values: np.asarray(fn(values)).ravel()

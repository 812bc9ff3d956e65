"""Pyomo -> CasADi translation: values equal Pyomo's own, gradients equal finite differences."""

import numpy as np
import pytest
from conftest import needs

pytestmark = needs("pyomo", "casadi")


def random_tree(rng, leaves, depth):
    """A random expression over every supported node type (values kept inside each function's domain)."""
    import pyomo.environ as pyo

    if depth == 0:
        return leaves[rng.integers(len(leaves))]
    a = random_tree(rng, leaves, depth - 1)
    b = random_tree(rng, leaves, depth - 1)
    kind = rng.integers(15)
    if kind == 0:
        return a + b + 0.5
    if kind == 1:
        return sum(float(c) * leaf for c, leaf in zip(rng.normal(size=3), leaves[:3]))  # LinearExpression
    if kind == 2:
        return a * b
    if kind == 3:
        return a / (1.5 + pyo.tanh(b))
    if kind == 4:
        return (1.1 + pyo.tanh(a)) ** 1.7
    if kind == 5:
        return -a
    if kind == 6:
        return pyo.exp(0.3 * pyo.tanh(a))
    if kind == 7:
        return pyo.log(2.0 + pyo.tanh(a))
    if kind == 8:
        return pyo.sqrt(1.0 + a * a)
    if kind == 9:
        return pyo.sin(a) + pyo.cos(b)
    if kind == 10:
        return abs(a) + 0.1
    if kind == 11:
        return 1 / (1 + pyo.exp(-pyo.tanh(a)))  # sigmoid
    if kind == 12:
        return pyo.log(1 + pyo.exp(pyo.tanh(b)))  # softplus
    if kind == 13:
        return a**2 - b**3
    return pyo.atan(a) * 2.0


def model_with_leaves(rng):
    import pyomo.environ as pyo

    m = pyo.ConcreteModel()
    m.x = pyo.Var(range(4), initialize=lambda m, i: float(rng.uniform(-1, 1)))
    m.fixed = pyo.Var(initialize=0.7)
    m.fixed.fix()
    m.p = pyo.Param(mutable=True, initialize=1.3)
    m.q = pyo.Param(initialize=0.4)  # immutable
    m.named = pyo.Expression(expr=pyo.tanh(m.x[0] * m.p) + m.q * m.x[1])
    npv = m.p * m.p + 1  # an NPV (parameter-only) expression
    leaves = [m.x[0], m.x[1], m.x[2], m.x[3], m.fixed, m.p, m.named, npv, m.q]
    return m, leaves


@pytest.mark.parametrize("seed", range(25))
def test_random_trees_match_pyomo_values_and_finite_differences(seed):
    import casadi as ca
    import pyomo.environ as pyo

    from surrogate_nmpc.backends.pyomo_to_casadi import PyomoToCasadi

    rng = np.random.default_rng(seed)
    m, leaves = model_with_leaves(rng)
    expr = random_tree(rng, leaves, depth=4)
    variables = [m.x[i] for i in range(4)]
    tr = PyomoToCasadi(variables, [m.fixed, m.p])
    sx = tr.translate(expr, "test")
    f = ca.Function("f", [tr.w, tr.p], [sx, ca.gradient(sx, tr.w)])
    w = np.array([v.value for v in variables])
    p = np.array([m.fixed.value, m.p.value])
    value, grad = (np.asarray(a).ravel() for a in f(w, p))
    assert value[0] == pytest.approx(pyo.value(expr), rel=1e-12, abs=1e-12)

    def pyomo_value_at(point):
        for v, val in zip(variables, point):
            v.set_value(val)
        return pyo.value(expr)

    h = 1e-6
    fd = np.array([(pyomo_value_at(w + h * e) - pyomo_value_at(w - h * e)) / (2 * h) for e in np.eye(4)])
    pyomo_value_at(w)
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6)

    # parameters are read at evaluation time, not frozen at translation
    m.p.set_value(0.9)
    value2 = float(f(w, np.array([m.fixed.value, 0.9]))[0])
    assert value2 == pytest.approx(pyo.value(expr), rel=1e-12, abs=1e-12)


def test_named_expressions_are_translated_once_and_shared():
    import pyomo.environ as pyo

    from surrogate_nmpc.backends.pyomo_to_casadi import PyomoToCasadi

    m = pyo.ConcreteModel()
    m.x = pyo.Var(initialize=0.3)
    layer = m.x
    for i in range(40):  # a deep chain whose every level is used twice: exponential if not shared
        e = pyo.Expression(expr=pyo.tanh(layer) + 0.5 * layer)
        m.add_component(f"e{i}", e)
        layer = e + e
    import casadi as ca

    tr = PyomoToCasadi([m.x], [])
    sx = tr.translate(layer)
    assert ca.Function("f", [tr.w], [sx]).n_instructions() < 1000


def test_shared_unnamed_subexpressions_are_translated_once():
    """Array physics reuses plain expression objects (a rate in five balances): shared like named ones."""
    import casadi as ca
    import pyomo.environ as pyo

    from surrogate_nmpc.backends.pyomo_to_casadi import PyomoToCasadi

    m = pyo.ConcreteModel()
    m.x = pyo.Var(initialize=0.3)
    layer, expected = m.x, 0.3
    for _ in range(40):  # every level used twice: exponential if not shared (pyo.value would never finish)
        layer = pyo.tanh(layer) + 0.5 * layer
        layer = layer * layer
        expected = (np.tanh(expected) + 0.5 * expected) ** 2
    tr = PyomoToCasadi([m.x], [])
    first, again = tr.translate(layer), tr.translate(layer + 1)
    f = ca.Function("f", [tr.w], [first, again])
    assert f.n_instructions() < 1000
    assert float(f(0.3)[1]) == pytest.approx(expected + 1, rel=1e-12)


def test_unsupported_node_names_type_and_component():
    import pyomo.environ as pyo

    from surrogate_nmpc.backends.pyomo_to_casadi import PyomoToCasadi
    from surrogate_nmpc.errors import UnsupportedExpressionError

    m = pyo.ConcreteModel()
    m.x = pyo.Var(initialize=1.0)
    m.c = pyo.Constraint(expr=pyo.Expr_if(IF=m.x >= 0, THEN=m.x, ELSE=-m.x) == 1)
    m.d = pyo.Constraint(expr=pyo.floor(m.x) + m.x == 1)
    tr = PyomoToCasadi([m.x], [])
    with pytest.raises(
        UnsupportedExpressionError, match=r"^c: cannot translate Pyomo expression node InequalityExpression"
    ):
        tr.translate(m.c.body, m.c.name)
    with pytest.raises(UnsupportedExpressionError, match=r"^d: .* node UnaryFunctionExpression \(floor\)"):
        tr.translate(m.d.body, m.d.name)

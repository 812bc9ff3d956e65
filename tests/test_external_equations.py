"""External equations (values, Jacobian, Hessian from outside the modelling layer) on every backend that takes them."""

import numpy as np
import pytest
from conftest import needs

from surrogate_nmpc.interfaces import ExternalEquations

pytestmark = needs("casadi", "pyomo", "cyipopt")


class Circle(ExternalEquations):
    """r(a, b, c) = (a^2 + b^2 - 4, c - a b): one nonlinear equation and one bilinear one."""

    n_inputs, n_equations = 3, 2

    def residuals(self, y):
        a, b, c = y
        return np.array([a * a + b * b - 4.0, c - a * b])

    def jacobian_structure(self):
        return np.array([0, 0, 1, 1, 1]), np.array([0, 1, 0, 1, 2])

    def jacobian(self, y):
        a, b, _ = y
        return np.array([2 * a, 2 * b, -b, -a, 1.0])

    def hessian_structure(self):
        return np.array([0, 1, 1]), np.array([0, 0, 1])  # lower triangle: (0,0), (1,0), (1,1)

    def hessian(self, y, lam):
        return np.array([2 * lam[0], -lam[1], 2 * lam[0]])


def solve_with(backend_name):
    from surrogate_nmpc.plugins import load_registry

    backend = load_registry().get("backend", backend_name).cls()
    builder = backend.new_builder()
    v = builder.variable("v", (3,), lb=-3, ub=3)
    builder.add_external_equations("circle", Circle(), v)
    builder.set_objective((v[0] - 1.5) ** 2 + (v[1] - 0.5) ** 2 + (v[2] - 1.0) ** 2)
    nlp = backend.compile(builder)
    return nlp, nlp.solve({}, {"v": np.array([1.0, 1.0, 1.0])})


@pytest.mark.parametrize("backend", ["casadi-ipopt", "pyomo-cyipopt"])
def test_external_equations_give_the_algebraic_optimum(backend):
    import casadi as ca

    nlp, result = solve_with(backend)
    assert result.status.success and nlp.n_variables == 3 and nlp.n_constraints == 2
    # the same problem written algebraically in CasADi
    x = ca.SX.sym("x", 3)
    solver = ca.nlpsol(
        "ref",
        "ipopt",
        {
            "x": x,
            "f": (x[0] - 1.5) ** 2 + (x[1] - 0.5) ** 2 + (x[2] - 1.0) ** 2,
            "g": ca.vertcat(x[0] ** 2 + x[1] ** 2 - 4, x[2] - x[0] * x[1]),
        },
        {"ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-10}, "print_time": False},
    )
    ref = np.asarray(solver(x0=[1, 1, 1], lbx=-3, ubx=3, lbg=0, ubg=0)["x"]).ravel()
    np.testing.assert_allclose(result.values["v"], ref, atol=1e-7)
    assert 1 < result.iterations < 30  # exact second derivatives: a handful of Newton steps


#: the equations' inputs (a, b, c) as entries of v, and the same equations written on v
PLACEMENTS = {
    "permuted": ((2, 1, 0), lambda v: (v[2] ** 2 + v[1] ** 2 - 4, v[0] - v[2] * v[1])),
    "repeated": ((0, 0, 1), lambda v: (2 * v[0] ** 2 - 4, v[1] - v[0] ** 2)),
}


@pytest.mark.parametrize("placement", PLACEMENTS)
@pytest.mark.parametrize("backend", ["casadi-ipopt", "pyomo-cyipopt"])
def test_external_equations_on_permuted_or_repeated_variables(backend, placement):
    """The Jacobian and Hessian land on the NLP's own variables: in another order, and summed where one
    variable is given twice (an off-diagonal Hessian entry of the inputs then counts twice on the diagonal)."""
    import casadi as ca

    from surrogate_nmpc.plugins import load_registry

    order, algebraic = PLACEMENTS[placement]
    backend_obj = load_registry().get("backend", backend).cls()
    builder = backend_obj.new_builder()
    v = builder.variable("v", (3,), lb=-3, ub=3)
    builder.add_external_equations("circle", Circle(), v[list(order)])
    builder.set_objective((v[0] - 1.5) ** 2 + (v[1] - 0.5) ** 2 + (v[2] - 1.0) ** 2)
    result = backend_obj.compile(builder).solve({}, {"v": np.array([1.0, 1.0, 1.0])})
    x = ca.SX.sym("x", 3)
    f = (x[0] - 1.5) ** 2 + (x[1] - 0.5) ** 2 + (x[2] - 1.0) ** 2
    solver = ca.nlpsol(
        "ref",
        "ipopt",
        {"x": x, "f": f, "g": ca.vertcat(*algebraic(x))},
        {"ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-10}, "print_time": False},
    )
    ref = np.asarray(solver(x0=[1, 1, 1], lbx=-3, ubx=3, lbg=0, ubg=0)["x"]).ravel()
    assert result.status.success
    np.testing.assert_allclose(result.values["v"], ref, atol=1e-7)
    assert 1 < result.iterations < 30  # exact second derivatives: a handful of Newton steps


def test_pyomo_nl_refuses_external_equations():
    from surrogate_nmpc.backends.pyomo_nl import PyomoNLBackend

    assert "external-functions" not in PyomoNLBackend.PROVIDES

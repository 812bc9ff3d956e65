"""A PyNumero grey box (equality constraints and an output) solved by the ASL-free Pyomo backends, cyipopt's
Ipopt through numeric callbacks and the casadi wheel's through CasADi callbacks, equals the same problem
written algebraically."""

import numpy as np
import pytest
from conftest import needs

pytestmark = needs("pyomo", "casadi", "cyipopt")


def _grey_box_model_class(with_hessian: bool):
    from pyomo.contrib.pynumero.interfaces.external_grey_box import ExternalGreyBoxModel
    from scipy.sparse import coo_matrix

    class Circle(ExternalGreyBoxModel):
        """Inputs (a, b); equality a^2 + b^2 - 4 = 0; output y = a exp(b / 2)."""

        def input_names(self):
            return ["a", "b"]

        def equality_constraint_names(self):
            return ["circle"]

        def output_names(self):
            return ["y"]

        def set_input_values(self, values):
            self.a, self.b = values

        def evaluate_equality_constraints(self):
            return np.array([self.a**2 + self.b**2 - 4.0])

        def evaluate_outputs(self):
            return np.array([self.a * np.exp(self.b / 2)])

        def evaluate_jacobian_equality_constraints(self):
            return coo_matrix(
                (np.array([2 * self.a, 2 * self.b]), (np.array([0, 0]), np.array([0, 1]))), shape=(1, 2)
            )

        def evaluate_jacobian_outputs(self):
            e = np.exp(self.b / 2)
            return coo_matrix(
                (np.array([e, self.a * e / 2]), (np.array([0, 0]), np.array([0, 1]))), shape=(1, 2)
            )

        def set_equality_constraint_multipliers(self, values):
            self.lam_eq = values

        def set_output_constraint_multipliers(self, values):
            self.lam_out = values

    if with_hessian:

        def evaluate_hessian_equality_constraints(self):
            lam = self.lam_eq[0]
            return coo_matrix(
                (np.array([2 * lam, 2 * lam]), (np.array([0, 1]), np.array([0, 1]))), shape=(2, 2)
            )

        def evaluate_hessian_outputs(self):
            lam, e = self.lam_out[0], np.exp(self.b / 2)
            return coo_matrix(
                (lam * np.array([e / 2, self.a * e / 4]), (np.array([1, 1]), np.array([0, 1]))), shape=(2, 2)
            )

        Circle.evaluate_hessian_equality_constraints = evaluate_hessian_equality_constraints
        Circle.evaluate_hessian_outputs = evaluate_hessian_outputs
    return Circle


def _solve(builder, backend="pyomo-cyipopt"):
    from surrogate_nmpc.backends.pyomo_casadi import PyomoCasadiBackend
    from surrogate_nmpc.backends.pyomo_cyipopt import PyomoCyipoptBackend

    nlp = {"pyomo-cyipopt": PyomoCyipoptBackend, "pyomo-casadi": PyomoCasadiBackend}[backend]().compile(
        builder
    )
    return nlp, nlp.solve({}, {"v": np.array([1.0, 1.0])})


def _objective(a, b, y):
    return (a - 1.5) ** 2 + (b - 0.5) ** 2 + (y - 3.0) ** 2


def algebraic_optimum():
    import pyomo.environ as pyo

    from surrogate_nmpc.backends.pyomo_model import PyomoBuilder

    builder = PyomoBuilder()
    v = builder.variable("v", (2,), lb=-3, ub=3)
    m = builder.model
    m.y = pyo.Var(initialize=1.0)
    m.circle = pyo.Constraint(expr=v[0] ** 2 + v[1] ** 2 - 4 == 0)
    m.out = pyo.Constraint(expr=m.y == v[0] * pyo.exp(v[1] / 2))
    builder.set_objective(_objective(v[0], v[1], m.y))
    return _solve(builder)


@pytest.mark.parametrize("backend", ["pyomo-cyipopt", "pyomo-casadi"])
@pytest.mark.parametrize("with_hessian", [True, False])
def test_grey_box_optimum_equals_algebraic(with_hessian, backend):
    import pyomo.environ as pyo
    from pyomo.contrib.pynumero.interfaces.external_grey_box import ExternalGreyBoxBlock

    from surrogate_nmpc.backends.pyomo_model import PyomoBuilder

    builder = PyomoBuilder()
    v = builder.variable("v", (2,), lb=-3, ub=3)
    m = builder.model
    m.gb = ExternalGreyBoxBlock(external_model=_grey_box_model_class(with_hessian)())
    m.gb.inputs["a"].set_value(1.0)
    m.gb.inputs["b"].set_value(1.0)
    m.link = pyo.Constraint([0, 1], rule=lambda m, i: m.gb.inputs[["a", "b"][i]] == v[i])
    builder.set_objective(_objective(v[0], v[1], m.gb.outputs["y"]))
    nlp, result = _solve(builder, backend)
    ref_nlp, ref = algebraic_optimum()
    assert result.status.success and ref.status.success
    assert nlp.compiled.exact_hessian is with_hessian
    assert ("hessian_approximation" in nlp.solver_info()["ipopt_options"]) is not with_hessian
    assert nlp.n_constraints == 2 + 1 + 1  # links, circle, output
    tol = 1e-7 if with_hessian else 1e-5
    np.testing.assert_allclose(result.values["v"], ref.values["v"], atol=tol)
    assert result.objective == pytest.approx(ref.objective, abs=tol)
    assert np.hypot(*result.values["v"]) == pytest.approx(2.0, abs=1e-7)

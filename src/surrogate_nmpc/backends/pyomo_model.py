"""Pyomo as the modelling layer: the builder that every Pyomo backend shares.

Variables are indexed `Var`s over a flat range, returned as object arrays of their entries, so
the transcriber and the physics treat them like any other array; parameters are mutable `Param`s
so the model is built once per controller and each solve only re-sets their values. Embeddings
that need Pyomo itself (OMLT blocks, grey boxes) add components to `builder.model`.
"""

from __future__ import annotations

import numpy as np

from ..interfaces.backend import ProblemBuilder
from ..interfaces.component import modules_available
from ..physics.ops import ops_named


def pyomo_available():
    return modules_available("pyomo", hint="pip install pyomo")


def _bound(value):
    return None if value is None or not np.isfinite(value) else float(value)


class PyomoBuilder(ProblemBuilder):
    def __init__(self):
        import pyomo.environ as pyo

        self.pyo = pyo
        self.ops = ops_named("pyomo")
        self.model = pyo.ConcreteModel(name="nmpc")
        self.variables: dict[str, tuple] = {}  # name -> (Var component, shape)
        self.parameters: dict[str, tuple] = {}  # name -> (Param component, shape)

    def variable(self, name, shape, lb=None, ub=None):
        pyo = self.pyo
        n = int(np.prod(shape))
        lo = np.broadcast_to(np.asarray(-np.inf if lb is None else lb, dtype=float), shape).ravel()
        hi = np.broadcast_to(np.asarray(np.inf if ub is None else ub, dtype=float), shape).ravel()
        var = pyo.Var(range(n), bounds=lambda m, i: (_bound(lo[i]), _bound(hi[i])))
        self.model.add_component(name, var)
        self.variables[name] = (var, tuple(shape))
        return self._entries(var, n, shape)

    def parameter(self, name, shape):
        n = int(np.prod(shape))
        param = self.pyo.Param(range(n), mutable=True, initialize=0.0)
        self.model.add_component(name, param)
        self.parameters[name] = (param, tuple(shape))
        return self._entries(param, n, shape)

    @staticmethod
    def _entries(component, n, shape):
        arr = np.empty(n, dtype=object)
        arr[:] = [component[i] for i in range(n)]
        return arr.reshape(shape)

    def add_equalities(self, name, residuals):
        flat = np.asarray(residuals, dtype=object).ravel()
        self.model.add_component(name, self.pyo.Constraint(range(len(flat)), rule=lambda m, i: flat[i] == 0))

    def add_step_equalities(self, name, residual, *per_step):
        """One indexed constraint over (step, row), so the model stays readable by name."""
        rows = [np.asarray(residual(*(a[k] for a in per_step)), dtype=object).ravel() for k in range(per_step[0].shape[0])]
        index = [(k, i) for k, r in enumerate(rows) for i in range(len(r))]
        self.model.add_component(name, self.pyo.Constraint(index, rule=lambda m, k, i: rows[k][i] == 0))

    def set_objective(self, expression):
        self.model.objective = self.pyo.Objective(expr=expression, sense=self.pyo.minimize)

    # ---- helpers for the backends ----------------------------------------------------------
    def builder_variable_data(self):
        """Every entry of the builder's own variables, in declaration order."""
        return [v[i] for v, shape in self.variables.values() for i in range(int(np.prod(shape)))]

    def set_parameters(self, values: dict[str, np.ndarray]) -> None:
        for name, (param, shape) in self.parameters.items():
            flat = np.broadcast_to(np.asarray(values[name], dtype=float), shape).ravel()
            for i, v in enumerate(flat):
                param[i].set_value(float(v))

    def set_initial(self, values: dict[str, np.ndarray]) -> None:
        for name, (var, shape) in self.variables.items():
            if name in values:
                flat = np.broadcast_to(np.asarray(values[name], dtype=float), shape).ravel()
                for i, v in enumerate(flat):
                    var[i].set_value(float(v), skip_validation=True)

    def read_values(self) -> dict[str, np.ndarray]:
        out = {}
        for name, (var, shape) in self.variables.items():
            n = int(np.prod(shape))
            out[name] = np.array([np.nan if var[i].value is None else var[i].value for i in range(n)], dtype=float).reshape(shape)
        return out

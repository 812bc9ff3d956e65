"""Pyomo as the modelling layer: the builder that every Pyomo backend shares.

Variables are indexed `Var`s over a flat range, returned as object arrays of their entries, so
the transcriber and the physics treat them like any other array; parameters are mutable `Param`s
so the model is built once per controller and each solve only re-sets their values. Embeddings
that need Pyomo itself (OMLT blocks, grey boxes) add components to `builder.model`.
"""

from __future__ import annotations

import numpy as np

from ..interfaces.backend import ProblemBuilder
from ..numerics.blocks import BlockLayout, as_block
from ..physics.ops import ops_named


def _bound(value):
    return None if value is None or not np.isfinite(value) else float(value)


class PyomoBuilder(ProblemBuilder):
    PROVIDES = frozenset({"pyomo"})

    def __init__(self):
        import pyomo.environ as pyo

        self.pyo = pyo
        self.ops = ops_named("pyomo")
        self._model = pyo.ConcreteModel(name="nmpc")
        self.variables: dict[str, np.ndarray] = {}  # name -> object array of VarData
        self.parameters: dict[str, np.ndarray] = {}  # name -> object array of ParamData

    def variable(self, name, shape, lb=None, ub=None):
        pyo = self.pyo
        n = int(np.prod(shape))
        lo = np.broadcast_to(np.asarray(-np.inf if lb is None else lb, dtype=float), shape).ravel()
        hi = np.broadcast_to(np.asarray(np.inf if ub is None else ub, dtype=float), shape).ravel()
        var = pyo.Var(range(n), bounds=lambda m, i: (_bound(lo[i]), _bound(hi[i])))
        self.model.add_component(name, var)
        return self.register_variable(name, self._entries(var, n, shape))

    @property
    def model(self):
        return self._model

    def register_variable(self, name, entries: np.ndarray) -> np.ndarray:
        self.variables[name] = entries
        return entries

    def parameter(self, name, shape):
        n = int(np.prod(shape))
        param = self.pyo.Param(range(n), mutable=True, initialize=0.0)
        self.model.add_component(name, param)
        self.parameters[name] = self._entries(param, n, shape)
        return self.parameters[name]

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
        rows = [
            np.asarray(residual(*(a[k] for a in per_step)), dtype=object).ravel()
            for k in range(per_step[0].shape[0])
        ]
        index = [(k, i) for k, r in enumerate(rows) for i in range(len(r))]
        self.model.add_component(name, self.pyo.Constraint(index, rule=lambda m, k, i: rows[k][i] == 0))

    def set_objective(self, expression):
        self.model.objective = self.pyo.Objective(expr=expression, sense=self.pyo.minimize)

    def add_external_equations(self, name, equations, inputs):
        """A PyNumero grey box on the builder's own variables (no copies, no linking constraints)."""
        from pyomo.contrib.pynumero.interfaces.external_grey_box import ExternalGreyBoxBlock

        block = ExternalGreyBoxBlock()
        self.model.add_component(name, block)
        block.set_external_model(
            grey_box_model(equations, name), inputs=list(np.asarray(inputs, dtype=object).ravel())
        )

    # ---- helpers for the backends ----------------------------------------------------------
    def builder_variable_data(self):
        """Every entry of the builder's own variables, in declaration order (as `variable_layout` lays them out)."""
        return [v for entries in self.variables.values() for v in entries.ravel()]

    def variable_layout(self) -> BlockLayout:
        return BlockLayout({name: entries.shape for name, entries in self.variables.items()})

    def set_parameters(self, values: dict[str, np.ndarray]) -> None:
        for name, entries in self.parameters.items():
            for param, v in zip(entries.ravel(), as_block(values[name], entries.shape)):
                param.set_value(float(v))

    def set_initial(self, values: dict[str, np.ndarray]) -> None:
        for name, entries in self.variables.items():
            if name in values:
                for var, v in zip(entries.ravel(), as_block(values[name], entries.shape)):
                    var.set_value(float(v), skip_validation=True)

    def read_values(self) -> dict[str, np.ndarray]:
        values = [np.nan if v.value is None else v.value for v in self.builder_variable_data()]
        return self.variable_layout().unpack(np.array(values, dtype=float))


def grey_box_model(equations, name: str):
    """A PyNumero `ExternalGreyBoxModel` that evaluates `ExternalEquations` (defined here so Pyomo is
    imported only when a grey box is built)."""
    from pyomo.contrib.pynumero.interfaces.external_grey_box import ExternalGreyBoxModel
    from scipy.sparse import coo_matrix

    class EquationsGreyBox(ExternalGreyBoxModel):
        def __init__(self):
            self.external_equations = equations  # what the library's Pyomo backends evaluate directly
            self.y = np.zeros(equations.n_inputs)
            self.multipliers = np.zeros(equations.n_equations)
            self.jac_rows, self.jac_cols = equations.jacobian_structure()
            self.hess_rows, self.hess_cols = equations.hessian_structure()

        def input_names(self):
            return [f"{name}_in[{i}]" for i in range(equations.n_inputs)]

        def equality_constraint_names(self):
            return [f"{name}[{i}]" for i in range(equations.n_equations)]

        def output_names(self):
            return []

        def set_input_values(self, input_values):
            self.y = np.asarray(input_values, dtype=float)

        def set_equality_constraint_multipliers(self, eq_con_multiplier_values):
            self.multipliers = np.asarray(eq_con_multiplier_values, dtype=float)

        def evaluate_equality_constraints(self):
            return equations.residuals(self.y)

        def evaluate_jacobian_equality_constraints(self):
            return coo_matrix(
                (equations.jacobian(self.y), (self.jac_rows, self.jac_cols)),
                shape=(equations.n_equations, equations.n_inputs),
            )

        def evaluate_hessian_equality_constraints(self):
            return coo_matrix(
                (equations.hessian(self.y, self.multipliers), (self.hess_rows, self.hess_cols)),
                shape=(equations.n_inputs, equations.n_inputs),
            )

    return EquationsGreyBox()

"""Direct transcription stated with pyomo.dae, the way the reference study wrote its mechanistic model.

States are Vars over (t, z) `ContinuousSet`s, their time and space derivatives `DerivativeVar`s,
both discretized by pyomo.dae's backward finite differences; the PDE is the plant's own `rhs`
(physics written once) with pyomo.dae's spatial derivative substituted for the physics' finite
difference (`ArrayOps.ddz`), and the inlet as the z_0 boundary value.

With `eliminate_derivatives` (default) the derivative variables and the z_0 boundary values are
substituted by their discretization formulas before solving, which gives exactly the NLP of the
array transcription (same variables, constraints and residuals). Without it the solver sees the
pyomo.dae model as written, with derivative variables and discretization equations, as in the paper.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from pydantic import Field

from ..errors import IncompatibleCombinationError, UnsupportedExpressionError
from ..interfaces.component import ComponentConfig
from ..interfaces.plant import Plant
from ..interfaces.transcriber import Transcriber
from .direct import DirectProblem


class DaeConfig(ComponentConfig):
    eliminate_derivatives: bool = Field(
        True, description="substitute derivative variables by their finite differences (same NLP as `direct`)"
    )


def _solved_for(constraint, var):
    """The expression e with var == e, from a constraint linear in var (pyomo.dae's discretization equations)."""
    from pyomo.repn import generate_standard_repn

    repn = generate_standard_repn(constraint.body, compute_values=True, quadratic=False)
    if repn.nonlinear_expr is not None:
        raise UnsupportedExpressionError(f"{constraint.name}: expected a linear discretization equation")
    coef, rest = None, repn.constant
    for c, v in zip(repn.linear_coefs, repn.linear_vars):
        if v is var:
            coef = c
        else:
            rest = rest + c * v
    if not coef:
        raise UnsupportedExpressionError(f"{constraint.name} does not define {var.name}")
    return -rest / coef


class DaeProblem(DirectProblem):
    def __init__(self, plant, embedding, backend, surrogate, config: DaeConfig):
        if type(plant).accumulation is not Plant.accumulation:
            raise IncompatibleCombinationError(
                f"transcriber 'direct-dae' needs a plant whose time derivative acts on the state itself; {plant.NAME!r} has its own accumulation"
            )
        self.config = config
        super().__init__(plant, embedding, backend, surrogate)

    def state_variables(self, builder, lb, ub):
        import pyomo.environ as pyo
        from pyomo.dae import ContinuousSet, DerivativeVar

        plant, m = self.plant, builder.model
        dt, dz = plant.config.dt, plant.grid_spacing
        m.dae_t = ContinuousSet(initialize=[k * dt for k in range(self.P + 1)])
        m.dae_z = ContinuousSet(initialize=[v * dz for v in range(plant.n_nodes + 1)])
        self.states, self.ddt, self.ddz = [], [], []
        for name in plant.FIELDS:
            state = pyo.Var(m.dae_t, m.dae_z)
            m.add_component(f"dae_{name}", state)
            m.add_component(f"dae_d{name}dt", DerivativeVar(state, wrt=m.dae_t))
            m.add_component(f"dae_d{name}dz", DerivativeVar(state, wrt=m.dae_z))
            self.states.append(state)
            self.ddt.append(m.component(f"dae_d{name}dt"))
            self.ddz.append(m.component(f"dae_d{name}dz"))
        discretize = pyo.TransformationFactory("dae.finite_difference")
        discretize.apply_to(m, wrt=m.dae_t, nfe=self.P, scheme="BACKWARD")
        discretize.apply_to(m, wrt=m.dae_z, nfe=plant.n_nodes, scheme="BACKWARD")
        self.t_points, self.z_points = list(m.dae_t), list(m.dae_z)
        x = np.empty((self.P + 1, *plant.state_shape), dtype=object)
        for k, t in enumerate(self.t_points):
            for f, state in enumerate(self.states):
                for v, z in enumerate(self.z_points[1:]):
                    entry = state[t, z]
                    entry.setlb(None if not np.isfinite(lb[k, f, v]) else float(lb[k, f, v]))
                    entry.setub(None if not np.isfinite(ub[k, f, v]) else float(ub[k, f, v]))
                    x[k, f, v] = entry
        return builder.register_variable("x", x)

    def add_step_model(self, builder, x, u_steps):
        import pyomo.environ as pyo
        from pyomo.core.expr.visitor import replace_expressions

        m, eliminate = builder.model, self.config.eliminate_derivatives
        where = {}  # id(state entry) -> (field, t, z)
        for f, state in enumerate(self.states):
            for t, z in state:
                where[id(state[t, z])] = (f, t, z)
        boundary = []

        def derivative(deriv, f, t, z, inlet=None):
            dv = deriv[f][t, z]
            if not eliminate:
                return dv
            expr = _solved_for(m.component(f"{deriv[f].name}_disc_eq")[t, z], dv)
            if inlet is not None and z == self.z_points[1]:  # the upwind neighbour of z_1 is the inlet
                expr = replace_expressions(expr, {id(self.states[f][t, self.z_points[0]]): inlet})
            return expr

        def ddz(field, inlet, dz):
            out = np.empty(field.shape, dtype=object)
            for v, entry in enumerate(field):
                f, t, z = where[id(entry)]
                out[v] = derivative(self.ddz, f, t, z, inlet[0])
                if not eliminate and v == 0:
                    boundary.append(self.states[f][t, self.z_points[0]] - inlet[0])
            return out

        ops = dataclasses.replace(builder.ops, ddz=ddz)
        rows = []
        for k in range(self.P):
            t = self.t_points[k + 1]
            dxdt = np.array(
                [[derivative(self.ddt, f, t, z) for z in self.z_points[1:]] for f in range(len(self.states))],
                dtype=object,
            )
            rows.append((dxdt - self.plant.rhs(x[k + 1], u_steps[k], ops)).ravel())
        index = [(k, i) for k, r in enumerate(rows) for i in range(len(r))]
        m.dae_pde = pyo.Constraint(index, rule=lambda m, k, i: rows[k][i] == 0)
        if eliminate:
            for deriv in (*self.ddt, *self.ddz):
                m.component(f"{deriv.name}_disc_eq").deactivate()
        else:
            m.dae_inlet = pyo.Constraint(range(len(boundary)), rule=lambda m, i: boundary[i] == 0)


class DaeTranscriber(Transcriber):
    NAME = "direct-dae"
    DESCRIPTION = (
        "direct transcription stated with pyomo.dae (ContinuousSet, DerivativeVar, backward differences)"
    )
    Config = DaeConfig
    PROVIDES = frozenset({"direct-transcription"})
    REQUIRES = frozenset({"algebraic-nlp", "pyomo", "pde-model"})

    def build(self, plant, embedding, backend, surrogate=None):
        return DaeProblem(plant, embedding, backend, surrogate, self.config)

"""Direct transcription stated with pyomo.dae, the way the reference study wrote its mechanistic model.

States are Vars over (t, z) `ContinuousSet`s, their time and space derivatives `DerivativeVar`s,
both discretized by pyomo.dae's backward finite differences; the PDE is the plant's own `rhs`
(physics written once) with pyomo.dae's spatial derivative substituted for the physics' upwind
difference (`ArrayOps.ddz`) in the direction the plant writes it, and the inlet as the boundary value
(z_0 for a field flowing toward higher z, z_{n+1} for one flowing the other way). At build time the
stated step equations are compared with the plant's own numpy step residual at a few random points
(`guard.py`): a mismatch is refused naming the field and node.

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


def _grid_spacing(plant) -> float:
    try:
        return plant.grid_spacing
    except NotImplementedError:
        raise IncompatibleCombinationError(
            f"transcriber 'direct-dae' needs the plant's grid spacing: plant {plant.NAME!r} does not declare "
            "`grid_spacing` (the Δz of its uniform grid)"
        ) from None


def _field_of(plant, rows: dict, field) -> int:
    """The state field (index) whose entries `field` holds."""
    entries = np.asarray(field, dtype=object)
    places = [rows.get(id(e)) for e in entries.ravel()] if entries.ndim == 1 else [None]
    fields = {p[0] for p in places if p is not None}
    if None in places or len(fields) != 1:
        raise IncompatibleCombinationError(
            f"transcriber 'direct-dae' states pyomo.dae's d/dz of state fields only: plant {plant.NAME!r} "
            "gives upwind_difference something else (write it on a state field, x[..., f, :], with "
            "direction=-1 for a field that flows toward lower node index)"
        )
    return fields.pop()


def flow_directions(plant) -> dict[int, int]:
    """Field index -> the direction (+1, -1) its upwind difference is written in, read from one evaluation
    of the plant's `rhs` on Pyomo variables."""
    import pyomo.environ as pyo

    from ..physics.ops import ops_named

    m = pyo.ConcreteModel()
    m.x, m.u = pyo.Var(range(plant.n_states)), pyo.Var(range(plant.n_inputs))
    x = np.array([m.x[i] for i in range(plant.n_states)], dtype=object).reshape(plant.state_shape)
    u = np.array([m.u[j] for j in range(plant.n_inputs)], dtype=object)
    rows = {id(entry): (f, v) for (f, v), entry in np.ndenumerate(x)}
    directions: dict[int, int] = {}

    def record(field, inlet, dz, direction):
        f = _field_of(plant, rows, field)
        if directions.setdefault(f, direction) != direction:
            raise IncompatibleCombinationError(
                f"transcriber 'direct-dae' states one flow direction per field: plant {plant.NAME!r} writes "
                f"field {plant.FIELDS[f]!r} with upwind differences in both directions"
            )
        return np.asarray(field, dtype=object)

    plant.rhs(x, u, dataclasses.replace(ops_named("pyomo"), ddz=record))
    return directions


class DaeStatement:
    """The plant's PDE stated with pyomo.dae on `builder.model` over P steps.

    Nodes z_1..z_n lie at v Δz; a field flowing toward higher z takes its inlet at z_0 = 0 and
    pyomo.dae's backward difference at its node; a field flowing toward lower z (written with
    `upwind_difference(..., direction=-1)`) takes its inlet at z_{n+1} and minus the backward difference
    at the next point, (f_v - f_{v+1}) / Δz, which is pyomo.dae's forward difference at its node. The
    point z_{n+1} exists only when some field flows that way."""

    def __init__(self, plant, builder, P: int, eliminate: bool):
        self.plant, self.builder, self.P, self.eliminate = plant, builder, P, eliminate
        self.dz = _grid_spacing(plant)
        self.directions = flow_directions(plant)

    def state_variables(self, lb, ub):
        import pyomo.environ as pyo
        from pyomo.dae import ContinuousSet, DerivativeVar

        plant, m, n = self.plant, self.builder.model, self.plant.n_nodes
        dt, dz = plant.config.dt, self.dz
        n_points = n + 2 if -1 in self.directions.values() else n + 1
        m.dae_t = ContinuousSet(initialize=[k * dt for k in range(self.P + 1)])
        m.dae_z = ContinuousSet(initialize=[v * dz for v in range(n_points)])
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
        discretize.apply_to(m, wrt=m.dae_z, nfe=n_points - 1, scheme="BACKWARD")
        self.t_points, self.z_points = list(m.dae_t), list(m.dae_z)
        x = np.empty((self.P + 1, *plant.state_shape), dtype=object)
        for k, t in enumerate(self.t_points):
            for f, state in enumerate(self.states):
                for v, z in enumerate(self.z_points[1 : n + 1]):
                    entry = state[t, z]
                    entry.setlb(None if not np.isfinite(lb[k, f, v]) else float(lb[k, f, v]))
                    entry.setub(None if not np.isfinite(ub[k, f, v]) else float(ub[k, f, v]))
                    x[k, f, v] = entry
        self.where = {}  # id(state entry) -> (field, t, index of z)
        for f, state in enumerate(self.states):
            for t, z in state:
                self.where[id(state[t, z])] = (f, t, self.z_points.index(z))
        return x

    def _derivative(self, deriv, f, t, z, boundary=None, eliminate=True):
        """deriv[f] at (t, z), or its discretization formula with the state at `boundary` = (z, value) replaced."""
        from pyomo.core.expr.visitor import replace_expressions

        dv = deriv[f][t, z]
        if not eliminate:
            return dv
        expr = _solved_for(self.builder.model.component(f"{deriv[f].name}_disc_eq")[t, z], dv)
        if boundary is not None:
            expr = replace_expressions(expr, {id(self.states[f][t, boundary[0]]): boundary[1]})
        return expr

    def step_rows(self, x, u_steps, k: int, eliminate: bool, boundary_rows: list | None = None):
        """d(state)/dt - rhs at t_{k+1}, flat; pyomo.dae's derivatives (or their formulas, `eliminate`) in it."""
        plant, n = self.plant, self.plant.n_nodes
        t = self.t_points[k + 1]

        def ddz(field, inlet, dz, direction):
            out = np.empty(np.shape(field), dtype=object)
            for v, entry in enumerate(field):
                f, t_entry, zi = self.where[id(entry)]
                boundary_z = self.z_points[0] if direction == 1 else self.z_points[n + 1]
                at = self.z_points[zi] if direction == 1 else self.z_points[zi + 1]
                upwind_of_boundary = zi == (1 if direction == 1 else n)
                d = self._derivative(
                    self.ddz,
                    f,
                    t_entry,
                    at,
                    (boundary_z, inlet[0]) if upwind_of_boundary else None,
                    eliminate,
                )
                out[v] = d if direction == 1 else -d
                if boundary_rows is not None and upwind_of_boundary:
                    boundary_rows.append(self.states[f][t_entry, boundary_z] - inlet[0])
            return out

        ops = dataclasses.replace(self.builder.ops, ddz=ddz)
        dxdt = np.array(
            [
                [self._derivative(self.ddt, f, t, z, eliminate=eliminate) for z in self.z_points[1 : n + 1]]
                for f in range(len(self.states))
            ],
            dtype=object,
        )
        return (dxdt - plant.rhs(x[k + 1], u_steps[k], ops)).ravel()

    def check(self, x, u_steps) -> float:
        """The first step's equations, derivatives substituted by their formulas (what the NLP constrains,
        with or without elimination), against the plant's numpy step residual at a few random points."""
        import pyomo.environ as pyo

        from .guard import compare_with_step_residual

        rows = self.step_rows(x, u_steps, 0, eliminate=True)
        entries = [*x[1].ravel(), *x[0].ravel(), *np.ravel(u_steps[0])]
        saved = [e.value for e in entries]

        def stated(x_next, x_now, u):
            for e, value in zip(entries, [*x_next.ravel(), *x_now.ravel(), *u.ravel()]):
                e.set_value(float(value), skip_validation=True)
            return np.array([pyo.value(r) for r in rows], dtype=float)

        try:
            return compare_with_step_residual(
                self.plant,
                stated,
                "direct-dae's step equations",
                hint="; a field flowing toward lower node index is written upwind_difference(..., direction=-1)",
            )
        finally:
            for e, value in zip(entries, saved):
                e.set_value(value, skip_validation=True)

    def add_step_model(self, x, u_steps):
        import pyomo.environ as pyo

        m, eliminate = self.builder.model, self.eliminate
        boundary = None if eliminate else []
        rows = [self.step_rows(x, u_steps, k, eliminate, boundary) for k in range(self.P)]
        index = [(k, i) for k, r in enumerate(rows) for i in range(len(r))]
        m.dae_pde = pyo.Constraint(index, rule=lambda m, k, i: rows[k][i] == 0)
        if eliminate:
            for deriv in (*self.ddt, *self.ddz):
                m.component(f"{deriv.name}_disc_eq").deactivate()
        else:
            m.dae_inlet = pyo.Constraint(range(len(boundary)), rule=lambda m, i: boundary[i] == 0)
        self.check(x, u_steps)


def check_dae_statement(plant) -> float:
    """The comparison direct-dae makes at build time, on a one-step statement of `plant` (no solver needed);
    a plant direct-dae cannot state is refused as the transcriber refuses it."""
    from ..backends.pyomo_model import PyomoBuilder

    _check_statable(plant)
    builder = PyomoBuilder()
    statement = DaeStatement(plant, builder, 1, eliminate=True)
    shape = (2, *plant.state_shape)
    x = statement.state_variables(np.full(shape, -np.inf), np.full(shape, np.inf))
    u = builder.variable("u", (1, plant.n_inputs))
    return statement.check(x, u)


def plant_refusal(plant_cls) -> str | None:
    """Why direct-dae cannot state plants of `plant_cls`, read from the class alone, or None."""
    if plant_cls is not None and plant_cls.accumulation is not Plant.accumulation:
        return (
            f"transcriber 'direct-dae' needs a plant whose time derivative acts on the state itself; "
            f"{plant_cls.NAME!r} has its own accumulation"
        )
    return None


def _check_statable(plant) -> None:
    """What direct-dae needs of a plant: the time derivative on the state itself, and a grid spacing."""
    refused = plant_refusal(type(plant))
    if refused:
        raise IncompatibleCombinationError(refused)
    _grid_spacing(plant)


class DaeProblem(DirectProblem):
    def __init__(self, plant, embedding, backend, surrogate, config: DaeConfig):
        _check_statable(plant)
        self.config = config
        super().__init__(plant, embedding, backend, surrogate)

    def state_variables(self, builder, lb, ub):
        self.statement = DaeStatement(self.plant, builder, self.P, self.config.eliminate_derivatives)
        return builder.register_variable("x", self.statement.state_variables(lb, ub))

    def add_step_model(self, builder, x, u_steps):
        self.statement.add_step_model(x, u_steps)


class DaeTranscriber(Transcriber):
    NAME = "direct-dae"
    DESCRIPTION = (
        "direct transcription stated with pyomo.dae (ContinuousSet, DerivativeVar, backward differences)"
    )
    Config = DaeConfig
    PROVIDES = frozenset({"direct-transcription"})
    REQUIRES = frozenset({"algebraic-nlp", "pyomo", "pde-model"})

    @classmethod
    def refusal(cls, classes):
        return plant_refusal(classes.get("plant"))

    def build(self, plant, embedding, backend, surrogate=None):
        return DaeProblem(plant, embedding, backend, surrogate, self.config)

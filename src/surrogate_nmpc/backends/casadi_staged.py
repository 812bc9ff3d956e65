"""The CasADi problem of casadi-ipopt in stage order, for the solvers that exploit stages: fatrop's
Riccati interior point (casadi-fatrop) and HPIPM's QPs (casadi-rti with qpsol = 'hpipm').

The transcriber writes the problem stage by stage for such a builder (`stage-structure`,
`StagedDirectProblem`); `stage_structure.stage_layout` orders the variables and rows as these
solvers want them (x_0, u_0, x_1, u_1, ...; each stage's dynamics rows x_{k+1} - F(x_k, u_k) before
its path rows) and the NLP is rewritten in that order, its derivatives with it.
"""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError
from ..interfaces.backend import Stages
from .casadi_ipopt import CasadiBuilder, DifferentiatedCasadiNLP
from .stage_structure import StageLayout, stage_layout


class StagedCasadiBuilder(CasadiBuilder):
    PROVIDES = CasadiBuilder.PROVIDES | frozenset({"stage-structure"})

    def __init__(self):
        super().__init__()
        self.stages: Stages | None = None

    def declare_stages(self, stages):
        self.stages = stages


def _sparsity_triplet(sparsity) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = sparsity.get_triplet()
    return np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64)


def _inverse(order: np.ndarray) -> np.ndarray:
    inverse = np.empty_like(order)
    inverse[order] = np.arange(order.size)
    return inverse


class BuilderOrder:
    """The differentiated NLP of a `DifferentiatedCasadiNLP` in the builder's own order: `nlp` (the
    dict nlpsol takes), `lbx`/`ubx`, and an iterate's conversions to and from the builder's variables."""

    def __init__(self, compiled: DifferentiatedCasadiNLP):
        self.variables = compiled.variables
        self.nlp = compiled.differentiated
        self.lbx, self.ubx = compiled.problem.lbx, compiled.problem.ubx

    def solver_iterate(self, initial: dict[str, np.ndarray]) -> np.ndarray:
        """A start (the builder's variables by name) in the solver's order, within the bounds."""
        return np.clip(self.variables.pack(initial), self.lbx, self.ubx)

    def builder_values(self, w) -> dict[str, np.ndarray]:
        """An iterate in the solver's order as the builder's variables by name."""
        return self.variables.unpack(np.asarray(w).ravel())


class StageOrder(BuilderOrder):
    """The same in stage order, with the stages' sizes (`layout`) that fatrop and HPIPM are given."""

    def __init__(self, compiled: DifferentiatedCasadiNLP, builder: StagedCasadiBuilder, backend: str):
        if builder.stages is None:
            raise ConfigError(f"{backend} needs a problem written stage by stage (transcriber 'direct')")
        super().__init__(compiled)
        ca, problem, nlp = compiled.casadi, compiled.problem, compiled.differentiated
        stages = Stages(
            states=[problem.columns(s) for s in builder.stages.states],
            controls=[problem.columns(c) for c in builder.stages.controls],
        )
        self.layout = stage_layout(
            stages, problem.n_variables, int(nlp["g"].numel()), *self._sparsities(ca, nlp)
        )
        self.nlp = self._in_stage_order(ca, nlp, self.layout)
        order = self.layout.variable_order
        self.lbx, self.ubx = problem.lbx[order], problem.ubx[order]
        self._check_dynamics(ca)

    def solver_iterate(self, initial):
        return np.clip(self.variables.pack(initial)[self.layout.variable_order], self.lbx, self.ubx)

    def builder_values(self, w):
        values = np.empty(self.layout.variable_order.size)
        values[self.layout.variable_order] = np.asarray(w).ravel()
        return self.variables.unpack(values)

    @staticmethod
    def _sparsities(ca, nlp):
        """(Jacobian, Hessian) nonzeros of the NLP in the builder's order."""
        w, g = nlp["x"], nlp["g"]
        lam = type(w).sym("lam", g.numel())
        hessian = ca.jacobian_sparsity(ca.gradient(nlp["f"] + ca.dot(lam, g), w), w)
        return _sparsity_triplet(ca.jacobian_sparsity(g, w)), _sparsity_triplet(hessian)

    @staticmethod
    def _in_stage_order(ca, nlp, layout: StageLayout) -> dict:
        """The NLP with its variables and rows in the layout's order."""
        order, rows = layout.variable_order.tolist(), layout.row_order.tolist()
        if isinstance(nlp["x"], ca.SX):  # reorder the symbols and rows themselves
            return {"x": nlp["x"][order], "p": nlp["p"], "f": nlp["f"], "g": nlp["g"][rows]}
        v = ca.MX.sym("x", nlp["x"].numel())
        in_builder_order = ca.Function("in_builder_order", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]])
        f, g = in_builder_order(v[_inverse(layout.variable_order).tolist()], nlp["p"])
        return {"x": v, "p": nlp["p"], "f": f, "g": g[rows]}

    def _check_dynamics(self, ca):
        """Refuse dynamics rows whose coefficient on x_{k+1} is not 1 (read as x_{k+1} - F)."""
        layout = self.layout
        if not layout.dynamics.size:
            return
        x, p = self.nlp["x"], self.nlp["p"]
        rows = ca.Function(
            "dynamics_jacobian", [x, p], [ca.jacobian(self.nlp["g"][layout.dynamics.tolist()], x)]
        )
        coefficients = np.asarray(rows(np.clip(0.0, self.lbx, self.ubx), np.zeros(p.numel())).full())
        found = coefficients[np.arange(layout.dynamics.size), layout.next_states]
        if not np.allclose(found, 1.0, rtol=0, atol=1e-12):
            raise ConfigError(
                "the step model's rows are not x_{k+1} - F(x_k, u_k) (their coefficient on x_{k+1} "
                f"is {found[~np.isclose(found, 1.0)][0]:g}, not 1): transcriber option stages = 'lifted'"
            )

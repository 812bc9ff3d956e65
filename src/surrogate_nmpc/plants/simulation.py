"""Plants whose real process is their own model: integrated by the method of lines (RK45), or stepped
by backward Euler. The steppers themselves are plant-agnostic (`numerics.steppers`)."""

from __future__ import annotations

import numpy as np

from ..interfaces.component import modules_available
from ..interfaces.plant import Plant
from ..numerics.steppers import (
    MethodOfLinesHorizon,
    backward_euler_sensitivities,
    simulate_method_of_lines,
    solve_backward_euler_step,
)


class MethodOfLinesPlant(Plant):
    """A plant whose real process is its own spatial discretization integrated with RK45; its model
    over a horizon (single shooting) is the same ODE integrated by CVODES in one call (RK45 step by step
    where CasADi is not installed)."""

    _cvodes = None  # built at the first call: tracing the physics in CasADi takes a while

    def simulate(self, x, u):
        return simulate_method_of_lines(self, x, u)

    def _horizon(self) -> MethodOfLinesHorizon:
        if self._cvodes is None:
            self._cvodes = MethodOfLinesHorizon(self)
        return self._cvodes

    def simulate_with_sensitivities(self, x, u):
        x_next, a, b = self._horizon().sensitivities(x, np.asarray(u, dtype=float)[None])
        return x_next[1], a[0], b[0]

    def simulate_horizon(self, x0, u_steps):
        if self._cvodes is None and not modules_available("casadi"):  # finite differences need no CasADi
            return super().simulate_horizon(x0, u_steps)
        return self._horizon().states(x0, u_steps)

    def simulate_horizon_with_sensitivities(self, x0, u_steps):
        return self._horizon().sensitivities(x0, u_steps)


class BackwardEulerPlant(Plant):
    """A plant whose real process is its own discrete model: the backward-Euler step solved each Δt."""

    _sensitivity_step = None  # built at the first call: tracing the physics in CasADi takes a while

    def simulate(self, x, u):
        return solve_backward_euler_step(self, x, u)

    def simulate_with_sensitivities(self, x, u):
        if self._sensitivity_step is None:
            self._sensitivity_step = backward_euler_sensitivities(self)
        return self._sensitivity_step(x, u)

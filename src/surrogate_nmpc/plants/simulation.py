"""Plants whose real process is their own model: integrated by the method of lines (RK45), or stepped
by backward Euler. The steppers themselves are plant-agnostic (`numerics.steppers`)."""

from __future__ import annotations

from ..interfaces.plant import Plant
from ..numerics.steppers import (
    backward_euler_sensitivities,
    method_of_lines_sensitivities,
    simulate_method_of_lines,
    solve_backward_euler_step,
)


class MethodOfLinesPlant(Plant):
    """A plant whose real process is its own spatial discretization integrated with RK45."""

    _sensitivity_step = None  # built at the first call: tracing the physics in CasADi takes a while

    def simulate(self, x, u):
        return simulate_method_of_lines(self, x, u)

    def simulate_with_sensitivities(self, x, u):
        if self._sensitivity_step is None:
            self._sensitivity_step = method_of_lines_sensitivities(self)
        return self._sensitivity_step(x, u)


class BackwardEulerPlant(Plant):
    """A plant whose real process is its own discrete model: the backward-Euler step solved each Δt."""

    _sensitivity_step = None  # built at the first call: tracing the physics in CasADi takes a while

    def simulate(self, x, u):
        return solve_backward_euler_step(self, x, u)

    def simulate_with_sensitivities(self, x, u):
        if self._sensitivity_step is None:
            self._sensitivity_step = backward_euler_sensitivities(self)
        return self._sensitivity_step(x, u)

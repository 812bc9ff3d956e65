"""Condensed transcription: the free inputs are the only variables and the horizon's states are the
step model rolled out over them, as in single shooting, but solved by Ipopt with the exact
sensitivities of one rollout, the state bounds as constraints on the rolled-out states, and a
Gauss–Newton Hessian of the tracking objective (or Ipopt's L-BFGS). An explicit step model (a
network) needs no implicit solve per step, so the reduced space costs a rollout per iteration; SLSQP,
today's shooting solver, spends its time on a dense QP over thousands of state-bound rows instead.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from ..interfaces.component import ComponentConfig
from ..interfaces.transcriber import Transcriber
from .shooting import ShootingConfig, ShootingProblem


class CondensedConfig(ComponentConfig):
    hessian: Literal["gauss-newton", "limited-memory"] = Field(
        "gauss-newton",
        description="gauss-newton: the tracking objective's Gauss–Newton Hessian from the rollout's "
        "sensitivities (exact for the moves); limited-memory: Ipopt's L-BFGS estimate",
    )


class CondensedTranscriber(Transcriber):
    NAME = "condensed"
    DESCRIPTION = (
        "condensed: the free inputs are the only variables, the states rolled out with their exact "
        "sensitivities, solved by Ipopt with a Gauss–Newton Hessian"
    )
    Config = CondensedConfig
    PROVIDES = frozenset({"condensed", "rollout-transcription"})
    REQUIRES = frozenset({"condensed-solver", "rollout-model"})

    config: CondensedConfig

    def build(self, plant, embedding, backend, surrogate=None):
        return ShootingProblem(
            plant,
            embedding,
            backend,
            surrogate,
            ShootingConfig(derivatives="exact"),
            gauss_newton=self.config.hessian == "gauss-newton",
            ranged=True,
        )

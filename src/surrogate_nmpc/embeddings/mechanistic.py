"""The transcribed PDE itself as the step model: backward-Euler residuals as equality constraints."""

from __future__ import annotations

from ..interfaces.embedding import Embedding


class MechanisticEmbedding(Embedding):
    NAME = "mechanistic"
    DESCRIPTION = "the plant's discretized PDE as algebraic constraints (no surrogate)"
    PROVIDES = frozenset({"pde-model"})
    REQUIRES = frozenset({"algebraic-nlp"})

    def add_step_model(self, builder, plant, surrogate, x_next, x, u):
        ops = builder.ops
        builder.add_step_equalities(
            "pde_step", lambda xn, xk, uk: plant.step_residual(xn, xk, uk, ops).ravel(), x_next, x, u
        )

    def predict_step(self, plant, surrogate, x, u):
        return plant.predict_step(x, u)

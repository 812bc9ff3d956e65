"""The five component interfaces."""

from .backend import (
    AlgebraicNLPBackend,
    CompiledNLP,
    ExternalEquations,
    NLPBackend,
    ProblemBuilder,
    ShootingBackend,
    ShootingNLP,
    SolveResult,
    SolveStatus,
    Stages,
)
from .component import Availability, Component, ComponentConfig, modules_available
from .embedding import Embedding, RolloutModel, StepFormulation
from .plant import Plant, PlantConfig
from .surrogate import Surrogate
from .transcriber import Plan, TranscribedProblem, Transcriber

#: the component kinds, in the order a combination names them; hooks, registry, assembly and CLI derive theirs from it
KINDS = {
    "plant": Plant,
    "surrogate": Surrogate,
    "embedding": Embedding,
    "backend": NLPBackend,
    "transcriber": Transcriber,
}

__all__ = [
    "AlgebraicNLPBackend",
    "ShootingBackend",
    "ShootingNLP",
    "Availability",
    "CompiledNLP",
    "Component",
    "ComponentConfig",
    "Embedding",
    "ExternalEquations",
    "KINDS",
    "NLPBackend",
    "Plan",
    "Plant",
    "RolloutModel",
    "PlantConfig",
    "ProblemBuilder",
    "SolveResult",
    "SolveStatus",
    "Stages",
    "StepFormulation",
    "Surrogate",
    "TranscribedProblem",
    "Transcriber",
    "modules_available",
]

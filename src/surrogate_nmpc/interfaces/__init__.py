"""The five component interfaces."""

from .backend import CompiledNLP, NLPBackend, ProblemBuilder, SolveResult, SolveStatus
from .component import Availability, Component, ComponentConfig, modules_available
from .embedding import Embedding
from .plant import Plant, PlantConfig
from .surrogate import Surrogate
from .transcriber import Plan, TranscribedProblem, Transcriber

KINDS = {
    "plant": Plant,
    "surrogate": Surrogate,
    "embedding": Embedding,
    "backend": NLPBackend,
    "transcriber": Transcriber,
}

__all__ = [
    "Availability", "CompiledNLP", "Component", "ComponentConfig", "Embedding", "KINDS", "NLPBackend",
    "Plan", "Plant", "PlantConfig", "ProblemBuilder", "SolveResult", "SolveStatus", "Surrogate",
    "TranscribedProblem", "Transcriber", "modules_available",
]

"""surrogate_nmpc: neural-network surrogates in nonlinear model predictive control.

Public API: the five component interfaces, the plugin `hookimpl` marker, and helpers to assemble
and run a closed loop from a configuration.
"""

from __future__ import annotations

from .hookspecs import hookimpl
from .interfaces import (
    AlgebraicNLPBackend,
    Availability,
    CompiledNLP,
    ComponentConfig,
    Embedding,
    NLPBackend,
    Plan,
    Plant,
    PlantConfig,
    ProblemBuilder,
    ShootingBackend,
    ShootingNLP,
    SolveResult,
    SolveStatus,
    Surrogate,
    TranscribedProblem,
    Transcriber,
)
from .version import __version__


def build(config, registry=None):
    """Assemble a ClosedLoop from an ExperimentConfig or a dict shaped like one (the problem is built once)."""
    from .assembly import assemble
    from .config import ExperimentConfig, experiment_config
    from .controller import ClosedLoop
    from .plugins import load_registry

    if not isinstance(config, ExperimentConfig):
        config = experiment_config(config)
    return ClosedLoop(assemble(config, registry or load_registry()))


def run(config, out_dir, n_steps=None, registry=None) -> dict:
    """Build and run a closed loop; records go to `out_dir`, the summary is returned."""
    return build(config, registry).run(out_dir, n_steps)


__all__ = [
    "AlgebraicNLPBackend",
    "ShootingBackend",
    "ShootingNLP",
    "Availability",
    "CompiledNLP",
    "ComponentConfig",
    "Embedding",
    "NLPBackend",
    "Plan",
    "Plant",
    "PlantConfig",
    "ProblemBuilder",
    "SolveResult",
    "SolveStatus",
    "Surrogate",
    "TranscribedProblem",
    "Transcriber",
    "build",
    "hookimpl",
    "run",
    "__version__",
]

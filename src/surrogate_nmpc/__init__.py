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


def build(config, registry=None, **instances):
    """Assemble a ClosedLoop from an ExperimentConfig or a dict shaped like one (the problem is built once).

    A component may be given as an instance, as a keyword (`surrogate=from_torch(module, plant)`) or in
    place of its choice in the dict; it is checked like a named one and used as it is."""
    from .assembly import assemble
    from .config import ExperimentConfig, experiment_config
    from .controller import ClosedLoop
    from .interfaces.component import Component
    from .plugins import load_registry

    if not isinstance(config, ExperimentConfig):
        config = dict(config)
        for kind, value in list(config.items()):
            if isinstance(value, Component):
                instances.setdefault(kind, config.pop(kind))
        config = experiment_config(config)
    return ClosedLoop(assemble(config, registry or load_registry(), instances))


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

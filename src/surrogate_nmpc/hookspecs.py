"""The plugin hooks. Each returns a list of component classes of one kind."""

import pluggy

from .interfaces import KINDS

PROJECT = "surrogate_nmpc"
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


@hookspec
def surrogate_nmpc_register_plants():
    """:return: Plant subclasses (processes to control)."""


@hookspec
def surrogate_nmpc_register_surrogates():
    """:return: Surrogate subclasses (trained one-step models)."""


@hookspec
def surrogate_nmpc_register_embeddings():
    """:return: Embedding subclasses (ways a step model enters the NLP)."""


@hookspec
def surrogate_nmpc_register_backends():
    """:return: NLPBackend subclasses (modelling layer + solver)."""


@hookspec
def surrogate_nmpc_register_transcribers():
    """:return: Transcriber subclasses (optimal control problem -> NLP)."""


#: hook name for each component kind (each is one of the hook specs above)
HOOKS = {kind: f"surrogate_nmpc_register_{kind}s" for kind in KINDS}

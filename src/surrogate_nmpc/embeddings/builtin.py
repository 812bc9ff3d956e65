"""Registers the built-in embeddings."""

from ..hookspecs import hookimpl
from .mechanistic import MechanisticEmbedding


@hookimpl
def surrogate_nmpc_register_embeddings():
    return [MechanisticEmbedding]

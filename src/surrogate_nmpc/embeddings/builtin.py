"""Registers the built-in embeddings."""

from ..hookspecs import hookimpl
from .ece import ECEFullSpace, ECEReducedSpace
from .efe import EFEEmbedding
from .mechanistic import MechanisticEmbedding


@hookimpl
def surrogate_nmpc_register_embeddings():
    return [MechanisticEmbedding, EFEEmbedding, ECEFullSpace, ECEReducedSpace]

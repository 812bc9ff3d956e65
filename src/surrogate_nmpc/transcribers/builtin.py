"""Registers the built-in transcribers."""

from ..hookspecs import hookimpl
from .direct import DirectTranscriber


@hookimpl
def surrogate_nmpc_register_transcribers():
    return [DirectTranscriber]

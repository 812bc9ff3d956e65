"""Registers the built-in transcribers."""

from ..hookspecs import hookimpl
from .condensed import CondensedTranscriber
from .dae import DaeTranscriber
from .direct import DirectTranscriber
from .shooting import ShootingTranscriber


@hookimpl
def surrogate_nmpc_register_transcribers():
    return [DirectTranscriber, DaeTranscriber, ShootingTranscriber, CondensedTranscriber]

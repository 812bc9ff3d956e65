"""Registers the built-in surrogates (torch is imported only when one is bound)."""

from ..hookspecs import hookimpl
from .imported import OnnxSurrogate
from .neural import HorizonSurrogate, PICNNSurrogate, PINNSurrogate


@hookimpl
def surrogate_nmpc_register_surrogates():
    return [PINNSurrogate, PICNNSurrogate, OnnxSurrogate, HorizonSurrogate]

"""Registers the built-in NLP backends."""

from ..hookspecs import hookimpl
from .casadi_ipopt import CasadiIpoptBackend


@hookimpl
def surrogate_nmpc_register_backends():
    return [CasadiIpoptBackend]

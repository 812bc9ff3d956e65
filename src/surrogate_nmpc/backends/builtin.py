"""Registers the built-in NLP backends."""

from ..hookspecs import hookimpl
from .casadi_fatrop import CasadiFatropBackend
from .casadi_ipopt import CasadiIpoptBackend
from .casadi_rti import CasadiRTIBackend
from .pynumero import PyNumeroBackend
from .pyomo_casadi import PyomoCasadiBackend
from .pyomo_cyipopt import PyomoCyipoptBackend
from .pyomo_nl import PyomoNLBackend
from .scipy_slsqp import SLSQPBackend


@hookimpl
def surrogate_nmpc_register_backends():
    return [
        CasadiIpoptBackend,
        PyomoCyipoptBackend,
        PyomoCasadiBackend,
        PyomoNLBackend,
        PyNumeroBackend,
        CasadiFatropBackend,
        CasadiRTIBackend,
        SLSQPBackend,
    ]

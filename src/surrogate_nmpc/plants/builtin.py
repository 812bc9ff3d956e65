"""Registers the built-in plants."""

from ..hookspecs import hookimpl
from .pfr import IsothermalPFRPlant, NonIsothermalPFRPlant


@hookimpl
def surrogate_nmpc_register_plants():
    return [IsothermalPFRPlant, NonIsothermalPFRPlant]

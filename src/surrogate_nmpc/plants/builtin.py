"""Registers the built-in plants."""

from ..hookspecs import hookimpl
from .pfr import IsothermalPFRPlant, NonIsothermalPFRPlant
from .steam_reformer import SteamReformerPlant


@hookimpl
def surrogate_nmpc_register_plants():
    return [IsothermalPFRPlant, NonIsothermalPFRPlant, SteamReformerPlant]

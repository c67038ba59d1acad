"""Plugins that must not load, for the registry's tests: each a different way to be wrong."""

from __future__ import annotations

from pydantic import BaseModel

from ngsc.controllers import DirectControl
from ngsc.registry import ControllerPlugin


class WrongName(DirectControl):
    name = "ZZ"  # registered as "WN"


class Named(DirectControl):
    name = "WN"


class NoDefaults(BaseModel):
    gain: float  # no default: an absent table could not be filled


NOT_A_PLUGIN = object()
WRONG_NAME = ControllerPlugin(WrongName)
NO_DEFAULTS_PARAMS = ControllerPlugin(Named, params=NoDefaults)
BUILTIN_TABLE = ControllerPlugin(Named, params=NoDefaults, table="fisher")


class SameTable(DirectControl):
    name = "PF2"


class Gain(BaseModel):
    gain: float = 1.0


#: takes the example plugin's table name
SAME_TABLE = ControllerPlugin(SameTable, params=Gain, table="potential_field")

"""Two more trivial methods, so that protocols with up to six methods can be validated."""

from __future__ import annotations

from ngsc.controllers import DirectControl
from ngsc.registry import ControllerPlugin


class X1(DirectControl):
    name = "X1"


class X2(DirectControl):
    name = "X2"


X1_PLUGIN = ControllerPlugin(X1, description="direct control under another code")
X2_PLUGIN = ControllerPlugin(X2, description="direct control under another code")

"""The joystick's mapping: which axis drives what, the dead zone, the speed scale, the buttons.

`JoystickMapping` is the protocol's ``[joystick]`` table (validated there,
`study.config.protocol`); `map_axes` turns raw axis readings into the
user's command with it. The keyboard and the simulated participants go
through the same mapping, so the dead zone and the scaling treat them
like a person at the stick.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Annotated, Any

import numpy as np
from pydantic import Field, model_validator

from ngsc.types import FloatArray
from study.strict import StrictModel


class Axis(StrictModel):
    """One joystick axis: its index (pygame numbering) and whether to flip its sign."""

    axis: Annotated[int, Field(ge=0, le=31)]
    invert: bool = False


class JoystickMapping(StrictModel):
    """How the joystick drives the gripper (paper: pitch/roll move it, twist rotates it)."""

    #: a substring of the device name to pick; empty picks the first joystick found
    device_name: str = ""
    vx: Axis
    vy: Axis
    wz: Axis
    deadzone: Annotated[float, Field(ge=0, lt=1)]
    max_speed_m_s: Annotated[float, Field(gt=0, le=1)]
    max_yaw_rate_rad_s: Annotated[float, Field(gt=0, le=10)]
    grasp_button: Annotated[int, Field(ge=0, le=63)]
    pause_button: Annotated[int, Field(ge=0, le=63)]

    @model_validator(mode="after")
    def _distinct(self) -> JoystickMapping:
        axes = {"vx": self.vx.axis, "vy": self.vy.axis, "wz": self.wz.axis}
        for a, b in (("vx", "vy"), ("vx", "wz"), ("vy", "wz")):
            if axes[a] == axes[b]:
                raise ValueError(f"{a} and {b} both use axis {axes[a]}; each needs its own")
        if self.grasp_button == self.pause_button:
            raise ValueError(f"grasp_button and pause_button are both button {self.grasp_button}")
        return self


def apply_deadzone(value: float, deadzone: float) -> float:
    """``value`` in [-1, 1] with the dead zone cut out and the rest rescaled to [-1, 1].

    Rescaling keeps the response continuous at the dead zone's edge (no jump
    from 0 to ``deadzone``) and still reaches full scale at the stop.
    """
    v = max(-1.0, min(1.0, float(value)))
    if abs(v) <= deadzone:
        return 0.0
    return math.copysign((abs(v) - deadzone) / (1.0 - deadzone), v)


def map_axes(axes: Sequence[float], mapping: JoystickMapping) -> FloatArray:
    """The user command [vx, vy, wz] (m/s, rad/s) for raw axis values in [-1, 1].

    Dead zone per axis, then inversion, then scaling; the planar part is
    limited to ``max_speed_m_s`` so a diagonal is not faster than a straight push.
    """

    def axis(a: Any) -> float:
        raw = float(axes[a.axis]) if a.axis < len(axes) else 0.0
        v = apply_deadzone(raw, mapping.deadzone)
        return -v if a.invert else v

    vx, vy, wz = axis(mapping.vx), axis(mapping.vy), axis(mapping.wz)
    norm = math.hypot(vx, vy)
    if norm > 1.0:
        vx, vy = vx / norm, vy / norm
    return np.array(
        [vx * mapping.max_speed_m_s, vy * mapping.max_speed_m_s, wz * mapping.max_yaw_rate_rad_s]
    )

"""What a simulated participant sees (`ParticipantView`) and does (`SimulatedInput`).

The view is the screen and the stick, nothing else: there is deliberately
no field that could carry beliefs, F^-1, alpha or robot actions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ngsc.geometry import Environment, Pose
from ngsc.types import FloatArray
from study.devices.base import Observation
from study.devices.mapping import JoystickMapping
from study.errors import ParticipantConfigError


def _readonly(a: ArrayLike, shape: tuple[int | None, ...], name: str) -> FloatArray:
    """``a`` as a read-only float array of ``shape`` (None: any length)."""
    v = np.array(a, dtype=float)
    fits = v.ndim == len(shape) and all(
        n is None or n == m for n, m in zip(shape, v.shape, strict=True)
    )
    # Three of these run every control step: a Python loop over the handful
    # of floats costs a fraction of numpy's isfinite-and-reduce.
    if not fits:
        want = "(" + ", ".join("n" if n is None else str(n) for n in shape) + ")"
        raise ParticipantConfigError(f"{name} must have shape {want}, got {v.shape}")
    if not all(map(math.isfinite, v.ravel().tolist())):
        raise ParticipantConfigError(f"{name} must be finite, got {v.tolist()}")
    v.setflags(write=False)
    return v


@dataclass(frozen=True, eq=False)
class ParticipantView:
    """What a participant sees at one control step: the screen and the stick, nothing else.

    Positions in metres in the table frame; ``gripper`` is the reached pose.
    ``grasped_index`` is the object the gripper holds, or None. There is
    deliberately no field for beliefs, F^-1, alpha or robot actions.
    """

    time_s: float
    gripper: Pose
    grasped_index: int | None
    #: centres of all objects, shape (n, 2); a held object moves with the gripper
    object_positions_m: FloatArray
    #: the red object
    target_index: int
    obstacle_center_m: FloatArray
    obstacle_radius_m: float
    place_m: FloatArray
    #: planar speed at full stick deflection
    max_speed_m_s: float
    #: yaw rate at full twist
    max_yaw_rate_rad_s: float

    def __post_init__(self) -> None:
        if not math.isfinite(self.time_s):
            raise ParticipantConfigError(f"time_s must be finite, got {self.time_s}")
        objects = _readonly(self.object_positions_m, (None, 2), "object_positions_m")
        n = objects.shape[0]
        if n < 1:
            raise ParticipantConfigError("object_positions_m must hold at least one object")
        object.__setattr__(self, "object_positions_m", objects)
        object.__setattr__(
            self, "obstacle_center_m", _readonly(self.obstacle_center_m, (2,), "obstacle_center_m")
        )
        object.__setattr__(self, "place_m", _readonly(self.place_m, (2,), "place_m"))
        if not 0 <= self.target_index < n:
            raise ParticipantConfigError(
                f"target_index must be in [0, {n - 1}], got {self.target_index}"
            )
        if self.grasped_index is not None and not 0 <= self.grasped_index < n:
            raise ParticipantConfigError(
                f"grasped_index must be None or in [0, {n - 1}], got {self.grasped_index}"
            )
        for name in ("obstacle_radius_m", "max_speed_m_s", "max_yaw_rate_rad_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ParticipantConfigError(f"{name} must be > 0, got {value}")

    @classmethod
    def from_observation(
        cls, observation: Observation, joystick: JoystickMapping
    ) -> ParticipantView:
        """The view of a trial loop's `Observation` at the protocol's joystick mapping."""
        x, y, yaw = (float(v) for v in observation.gripper)
        return cls(
            time_s=float(observation.t_s),
            gripper=Pose(x, y, yaw),
            grasped_index=observation.held,
            object_positions_m=np.asarray(observation.objects, dtype=float),
            target_index=observation.target_index,
            obstacle_center_m=observation.obstacle.center,
            obstacle_radius_m=observation.obstacle.radius_m,
            place_m=observation.place.center,
            max_speed_m_s=joystick.max_speed_m_s,
            max_yaw_rate_rad_s=joystick.max_yaw_rate_rad_s,
        )

    @classmethod
    def from_environment(
        cls,
        env: Environment,
        *,
        time_s: float,
        gripper: Pose,
        max_speed_m_s: float,
        max_yaw_rate_rad_s: float,
        grasped_index: int | None = None,
        object_positions_m: ArrayLike | None = None,
    ) -> ParticipantView:
        """The view of ``env`` with the gripper at ``gripper``; objects where ``env`` puts them
        unless ``object_positions_m`` says otherwise (a held or dropped object moves)."""
        objects = env.object_positions() if object_positions_m is None else object_positions_m
        return cls(
            time_s=time_s,
            gripper=gripper,
            grasped_index=grasped_index,
            object_positions_m=np.asarray(objects, dtype=float),
            target_index=env.target_index,
            obstacle_center_m=env.obstacle.center,
            obstacle_radius_m=env.obstacle.radius_m,
            place_m=env.place.center,
            max_speed_m_s=max_speed_m_s,
            max_yaw_rate_rad_s=max_yaw_rate_rad_s,
        )


@dataclass(frozen=True)
class SimulatedInput:
    """What the participant does with the stick in one control step.

    ``roll``, ``pitch``, ``twist`` are the deflections in [-1, 1] in the
    table frame: +roll drives +x, +pitch drives +y, +twist turns +yaw
    (counter-clockwise seen from above). ``trigger`` is True on the one step
    a press happens (an edge, not a held button). ``vx_m_s``, ``vy_m_s``,
    ``wz_rad_s`` are what those deflections ask for with a linear stick and
    no dead zone. A device should use `raw_axes` and ``trigger`` (module
    docstring).
    """

    roll: float
    pitch: float
    twist: float
    trigger: bool
    vx_m_s: float
    vy_m_s: float
    wz_rad_s: float

    @property
    def axes(self) -> tuple[float, float, float]:
        """The deflections as (pitch, roll, twist), each in [-1, 1]."""
        return (self.pitch, self.roll, self.twist)

    @property
    def command(self) -> FloatArray:
        """[vx, vy, wz] (m/s, m/s, rad/s) the deflections ask for, without a dead zone."""
        return np.array([self.vx_m_s, self.vy_m_s, self.wz_rad_s])

    def raw_axes(self, joystick: JoystickMapping) -> list[float]:
        """The axis values, indexed by axis number, as the joystick would report them.

        The protocol's ``invert`` flags say how a device's raw axis relates
        to the table direction; applying them here means the joystick's own
        mapping (`study.devices.mapping.map_axes`: dead zone, invert, scale) turns
        these back into the same directions. Axes the mapping does not use
        read 0, like a stick at rest.
        """
        axes = [0.0] * (max(joystick.vx.axis, joystick.vy.axis, joystick.wz.axis) + 1)
        for mapped, value in (
            (joystick.vx, self.roll),
            (joystick.vy, self.pitch),
            (joystick.wz, self.twist),
        ):
            axes[mapped.axis] = -value if mapped.invert else value
        return axes

"""What a simulated participant sees (`ParticipantView`) and does (`SimulatedInput`).

The view is the screen and the stick, nothing else: there is deliberately
no field that could carry beliefs, F^-1, alpha or robot actions.

A trial's views come from its `Observation`s through one `ObservationViews`
(as `study.participants.script.ParticipantScript` does), which checks what
is fixed for the trial (the pole, the place, the joystick's limits) once and
what changes every step (time, gripper, objects, held object) every step::

    views = ObservationViews(joystick)
    view = views(observation)      # each control step
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ngsc.geometry import Cylinder, Environment, Pose
from ngsc.types import FloatArray
from study.devices.base import Observation
from study.devices.mapping import JoystickMapping
from study.errors import ParticipantConfigError


def _readonly(a: ArrayLike, ndim: int, name: str) -> FloatArray:
    """``a`` as a read-only float array of points: shape (2,) if ``ndim`` is 1, (n, 2) if 2."""
    v = np.array(a, dtype=float)
    if v.ndim != ndim or v.shape[-1] != 2:
        want = "(2)" if ndim == 1 else "(n, 2)"
        raise ParticipantConfigError(f"{name} must have shape {want}, got {v.shape}")
    # This runs every control step: a Python loop over the handful of floats
    # costs a fraction of numpy's isfinite-and-reduce.
    if not all(map(math.isfinite, v.ravel().tolist())):
        raise ParticipantConfigError(f"{name} must be finite, got {v.tolist()}")
    v.setflags(write=False)
    return v


def _checked_step(
    time_s: float, objects: ArrayLike, target_index: int, grasped_index: int | None
) -> FloatArray:
    """The checks of what changes every step; the objects as a read-only (n, 2) array."""
    if not math.isfinite(time_s):
        raise ParticipantConfigError(f"time_s must be finite, got {time_s}")
    positions = _readonly(objects, 2, "object_positions_m")
    n = positions.shape[0]
    if n < 1:
        raise ParticipantConfigError("object_positions_m must hold at least one object")
    if not 0 <= target_index < n:
        raise ParticipantConfigError(f"target_index must be in [0, {n - 1}], got {target_index}")
    if grasped_index is not None and not 0 <= grasped_index < n:
        raise ParticipantConfigError(
            f"grasped_index must be None or in [0, {n - 1}], got {grasped_index}"
        )
    return positions


@dataclass(frozen=True, eq=False)
class ParticipantView:
    """What a participant sees at one control step: the screen and the stick, nothing else.

    Positions in metres in the table frame; ``gripper`` is the reached pose.
    ``grasped_index`` is the object the gripper holds, or None. There is
    deliberately no field for beliefs, F^-1, alpha or robot actions. The
    arrays are read-only copies; every value is checked (finite, in range).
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
        objects = _checked_step(
            self.time_s, self.object_positions_m, self.target_index, self.grasped_index
        )
        object.__setattr__(self, "object_positions_m", objects)
        object.__setattr__(
            self, "obstacle_center_m", _readonly(self.obstacle_center_m, 1, "obstacle_center_m")
        )
        object.__setattr__(self, "place_m", _readonly(self.place_m, 1, "place_m"))
        for name in ("obstacle_radius_m", "max_speed_m_s", "max_yaw_rate_rad_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ParticipantConfigError(f"{name} must be > 0, got {value}")

    def _at_step(
        self,
        time_s: float,
        gripper: Pose,
        grasped_index: int | None,
        object_positions_m: ArrayLike,
        target_index: int,
    ) -> ParticipantView:
        """This view's pole, place and joystick limits (checked already) with another step's rest.

        The step's values get the checks `__post_init__` gives them; the
        shared ones are not checked again (`ObservationViews`).
        """
        objects = _checked_step(time_s, object_positions_m, target_index, grasped_index)
        # Built past __init__ so that the shared parts keep their checked
        # read-only arrays instead of being copied and checked again.
        view = object.__new__(ParticipantView)
        view.__dict__.update(self.__dict__)
        view.__dict__.update(
            time_s=time_s,
            gripper=gripper,
            grasped_index=grasped_index,
            object_positions_m=objects,
            target_index=target_index,
        )
        return view

    @classmethod
    def from_observation(
        cls, observation: Observation, joystick: JoystickMapping
    ) -> ParticipantView:
        """The view of a trial loop's `Observation` at the protocol's joystick mapping.

        For the views of a whole trial use one `ObservationViews`: it gives
        the same views and checks the trial's fixed parts only once.
        """
        return ObservationViews(joystick)(observation)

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


class ObservationViews:
    """The `ParticipantView`s of one trial's `Observation`s at ``joystick``'s limits.

    Every view is checked as a `ParticipantView` is, but what stays the
    same from one observation to the next (the same pole and place
    `Cylinder`, the joystick's limits) is checked once: the views share its
    read-only arrays until an observation brings another pole or place.
    """

    def __init__(self, joystick: JoystickMapping) -> None:
        self.joystick = joystick
        #: the last fully checked view, whose fixed parts the next views share
        self._fixed: ParticipantView | None = None
        self._obstacle: Cylinder | None = None
        self._place: Cylinder | None = None

    def __call__(self, observation: Observation) -> ParticipantView:
        """The view of ``observation``."""
        x, y, yaw = np.asarray(observation.gripper, dtype=float).tolist()
        time_s = float(observation.t_s)
        gripper = Pose(x, y, yaw)
        fixed = self._fixed
        if (
            fixed is not None
            and observation.obstacle is self._obstacle
            and observation.place is self._place
        ):
            return fixed._at_step(
                time_s, gripper, observation.held, observation.objects, observation.target_index
            )
        view = ParticipantView(
            time_s=time_s,
            gripper=gripper,
            grasped_index=observation.held,
            object_positions_m=observation.objects,
            target_index=observation.target_index,
            obstacle_center_m=observation.obstacle.center,
            obstacle_radius_m=observation.obstacle.radius_m,
            place_m=observation.place.center,
            max_speed_m_s=self.joystick.max_speed_m_s,
            max_yaw_rate_rad_s=self.joystick.max_yaw_rate_rad_s,
        )
        self._fixed, self._obstacle, self._place = view, observation.obstacle, observation.place
        return view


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
        vx, vy, wz = joystick.vx, joystick.vy, joystick.wz
        axes = [0.0] * (max(vx.axis, vy.axis, wz.axis) + 1)
        axes[vx.axis] = -self.roll if vx.invert else self.roll
        axes[vy.axis] = -self.pitch if vy.invert else self.pitch
        axes[wz.axis] = -self.twist if wz.invert else self.twist
        return axes

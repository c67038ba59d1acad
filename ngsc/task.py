"""The pick-and-place task's rules, defined once for rollouts, trials and simulated people.

The study's task (paper, Section VII): pick the red object, place it on the
green spot, the blue pole in the way. `TaskRules` holds the numbers
(metres, seconds, radians), and the functions below say what they mean.
Three users apply them:

- the **trials** of `study` (a person, or a simulated one, at the
  joystick), which grasp and release on the trigger: `grasp_attempt`,
  `release_attempt`, `clip_to_workspace`, `timed_out`;
- the **autonomous rollouts** of `ngsc.rollout` (the policy alone, for
  training and evaluation), which have no trigger: `check_step`;
- the **simulated participants** and the Gymnasium environment of
  `study`, which take the workspace and the radii from the same object.

Rules of a trial:

1. **Motion** stays in the workspace: the commanded position is clipped
   to it every step (`clip_to_workspace`).
2. **Grasp.** A trigger pull with the gripper centre within
   ``grasp_radius_m`` of an object's centre grasps the nearest object,
   right or wrong. With ``grasp_yaw_tolerance_rad`` set, the gripper's yaw
   must also be within it of the direction from the gripper to the object,
   modulo the fingers' half-turn symmetry; by default (None) it is not
   checked, as the paper attaches the object "when grasping is initiated".
3. **Release.** The next pull releases where the gripper is; with the red
   object within ``place_radius_m`` of the place's centre it is the
   success, anywhere else the trial goes on.
4. **Timeout.** After ``timeout_s`` of trial time the trial ends as a
   timeout (still data). The obstacle never ends a trial: there is no
   contact physics; its distance is recorded instead.

An autonomous rollout (`check_step`, after every control step, in this order):

1. **collision**: closer than ``min_obstacle_clearance_m`` to the obstacle
   surface -> failure;
2. **left workspace**: outside the workspace -> failure;
3. **grasp** (pick phase): within ``grasp_radius_m`` of the target's
   centre -> the place phase starts;
4. **placed** (place phase): within ``place_radius_m`` of the place's
   centre -> success;
5. **timeout**: ``timeout_s`` have elapsed -> failure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from ngsc.errors import InvalidParameterError
from ngsc.geometry import TABLE_WORKSPACE, Cylinder, Workspace, signed_distance, wrap_angle
from ngsc.types import FloatArray


class Phase(Enum):
    """The task phase a trial or rollout is in."""

    PICK = "pick"
    PLACE = "place"


class Event(Enum):
    """What `check_step` reports after a control step of a rollout."""

    NONE = "none"
    GRASP = "grasp"
    SUCCESS = "success"
    COLLISION = "collision"
    LEFT_WORKSPACE = "left_workspace"
    TIMEOUT = "timeout"

    @property
    def ends_trial(self) -> bool:
        return self not in (Event.NONE, Event.GRASP)


@dataclass(frozen=True)
class TaskRules:
    """The task's rules (module docstring); metres, seconds, radians."""

    grasp_radius_m: float = 0.02
    place_radius_m: float = 0.02
    timeout_s: float = 60.0
    #: None: any yaw grasps; else the largest yaw error a grasp accepts
    grasp_yaw_tolerance_rad: float | None = None
    #: rollouts only: closer than this to the obstacle surface is a collision
    min_obstacle_clearance_m: float = 0.01
    workspace: Workspace = TABLE_WORKSPACE

    def __post_init__(self) -> None:
        for name in ("grasp_radius_m", "place_radius_m", "timeout_s"):
            if not getattr(self, name) > 0:
                raise InvalidParameterError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.min_obstacle_clearance_m < 0:
            raise InvalidParameterError(
                f"min_obstacle_clearance_m must be >= 0, got {self.min_obstacle_clearance_m}"
            )
        tol = self.grasp_yaw_tolerance_rad
        if tol is not None and not tol > 0:
            raise InvalidParameterError(f"grasp_yaw_tolerance_rad must be > 0 or None, got {tol}")

    def max_steps(self, rate_hz: float) -> int:
        """The number of control steps at ``rate_hz`` that fit in ``timeout_s``."""
        return math.ceil(self.timeout_s * rate_hz - 1e-9)


def clip_to_workspace(rules: TaskRules, x_m: float, y_m: float) -> tuple[float, float]:
    """The commanded position ``(x_m, y_m)`` moved onto the workspace (rule 1)."""
    return rules.workspace.clip_xy(x_m, y_m)


def timed_out(rules: TaskRules, step: int, t_s: float, rate_hz: float) -> bool:
    """Whether a trial that has run ``step`` steps, at trial time ``t_s``, ends now (rule 4).

    It ends after the last step that fits: when the step count is reached,
    or when the next step would pass ``timeout_s``.
    """
    return step >= rules.max_steps(rate_hz) or t_s + 1.0 / rate_hz > rules.timeout_s + 1e-9


@dataclass(frozen=True)
class GraspAttempt:
    """What a trigger pull with nothing held finds (rule 2)."""

    #: the nearest object
    index: int
    #: gripper centre to that object's centre
    distance_m: float
    #: gripper yaw against the direction to the object, modulo a half turn
    yaw_error_rad: float
    #: within the grasp radius
    in_reach: bool
    #: the yaw rule holds (always, without a tolerance)
    aligned: bool

    @property
    def grasps(self) -> bool:
        return self.in_reach and self.aligned


def grasp_attempt(rules: TaskRules, pose: FloatArray, objects: FloatArray) -> GraspAttempt:
    """The grasp a trigger pull at gripper ``pose`` [x, y, yaw] makes among ``objects`` (n, 2)."""
    pos = pose[:2]
    d = np.hypot(*(objects - pos).T)
    i = int(np.argmin(d))
    approach = math.atan2(*(objects[i] - pos)[::-1]) if d[i] > 1e-9 else pose[2]
    yaw_error = abs(wrap_angle(pose[2] - approach, math.pi))
    tol = rules.grasp_yaw_tolerance_rad
    return GraspAttempt(
        index=i,
        distance_m=float(d[i]),
        yaw_error_rad=yaw_error,
        in_reach=bool(d[i] <= rules.grasp_radius_m),
        aligned=tol is None or yaw_error <= tol,
    )


@dataclass(frozen=True)
class ReleaseResult:
    """What a trigger pull while holding an object does (rule 3)."""

    #: the released object is the target
    target: bool
    #: gripper centre to the place's centre
    place_distance_m: float
    success: bool


def release_attempt(
    rules: TaskRules, position: FloatArray, index: int, target_index: int, place: FloatArray
) -> ReleaseResult:
    """The release of object ``index`` at gripper ``position`` (2,); ``place`` is its centre."""
    to_place = float(np.hypot(*(position - place)))
    target = index == target_index
    return ReleaseResult(target, to_place, target and to_place <= rules.place_radius_m)


def check_step(
    rules: TaskRules,
    phase: Phase,
    position: FloatArray,
    target: FloatArray,
    place: FloatArray,
    obstacle: Cylinder,
    elapsed_s: float,
) -> Event:
    """The event of an autonomous rollout at gripper ``position`` (2,) after ``elapsed_s``.

    ``target`` is the target object's centre, ``place`` the place position's.
    """
    if float(signed_distance(position, obstacle)) < rules.min_obstacle_clearance_m:
        return Event.COLLISION
    if not bool(rules.workspace.contains(position)):
        return Event.LEFT_WORKSPACE
    if phase is Phase.PICK and math.dist(position, target) <= rules.grasp_radius_m:
        return Event.GRASP
    if phase is Phase.PLACE and math.dist(position, place) <= rules.place_radius_m:
        return Event.SUCCESS
    if elapsed_s >= rules.timeout_s:
        return Event.TIMEOUT
    return Event.NONE

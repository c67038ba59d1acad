"""The robot-policy interface (paper, Section VI) and an analytic expert.

A policy is a deterministic map from batched policy states to batched robot
actions. The state of the paper is

    ``[p_gripper (2), cos phi, sin phi, p_obstacle (2), p_goal (2)]``

in metres in the table frame (`STATE_DIM` = 8), and the action is a unit
velocity direction (2) and a rotation target ``[cos, sin]`` (2)
(`ACTION_DIM` = 4). The learned network of Section VI implements the same
`RobotPolicy` protocol; `AnalyticExpert` is a goal-directed field that goes
around the obstacle, for tests and as a fallback when no weights are
available.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from ngsc.errors import InvalidParameterError, InvalidStateError
from ngsc.geometry import OBSTACLE_RADIUS_M
from ngsc.types import FloatArray

STATE_DIM = 8
ACTION_DIM = 4
#: slices into the policy state
GRIPPER = slice(0, 2)
HEADING = slice(2, 4)
OBSTACLE = slice(4, 6)
GOAL = slice(6, 8)
#: slices into the robot action
VELOCITY = slice(0, 2)
ROTATION = slice(2, 4)


@runtime_checkable
class RobotPolicy(Protocol):
    """A batched robot policy: ``actions(states)`` maps (N, 8) states to (N, 4) actions."""

    def actions(self, states: FloatArray) -> FloatArray:
        """Robot actions for a batch of policy states, shape (N, 4)."""
        ...


def make_states(
    positions: ArrayLike, yaw_rad: ArrayLike, obstacle_xy: ArrayLike, goal_xy: ArrayLike
) -> FloatArray:
    """Policy states (N, 8) from positions (N, 2) and broadcastable yaw, obstacle, goal."""
    p = np.atleast_2d(np.asarray(positions, dtype=float))
    n = p.shape[0]
    yaw = np.broadcast_to(np.asarray(yaw_rad, dtype=float), (n,))
    states = np.empty((n, STATE_DIM))
    states[:, GRIPPER] = p
    states[:, 2] = np.cos(yaw)
    states[:, 3] = np.sin(yaw)
    states[:, OBSTACLE] = np.broadcast_to(np.asarray(obstacle_xy, dtype=float), (n, 2))
    states[:, GOAL] = np.broadcast_to(np.asarray(goal_xy, dtype=float), (n, 2))
    return states


def check_states(states: object) -> FloatArray:
    """``states`` as a float (N, 8) array; raises `InvalidStateError` if it is not one."""
    s = np.asarray(states, dtype=float)
    if s.ndim != 2 or s.shape[1] != STATE_DIM:
        raise InvalidStateError(f"policy states must have shape (N, {STATE_DIM}), got {s.shape}")
    if not np.all(np.isfinite(s)):
        bad = np.argwhere(~np.isfinite(s))[0]
        raise InvalidStateError(
            f"policy states must be finite, got {s[bad[0], bad[1]]} at row {bad[0]} column {bad[1]}"
        )
    return s


@dataclass(frozen=True)
class ExpertParams:
    """Shape of the analytic expert's field (metres)."""

    #: the obstacle radius the expert assumes (the policy state carries no radius)
    obstacle_radius_m: float = OBSTACLE_RADIUS_M
    #: distance from the obstacle surface within which the field bends around it
    influence_m: float = 0.08
    #: outward push at the obstacle surface, relative to the unit goal direction
    repulsion_gain: float = 1.0
    #: speed of the circulation around the obstacle, relative to the goal direction
    circulation_gain: float = 0.6

    def __post_init__(self) -> None:
        for name in ("obstacle_radius_m", "influence_m"):
            if getattr(self, name) <= 0:
                raise InvalidParameterError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("repulsion_gain", "circulation_gain"):
            if getattr(self, name) < 0:
                raise InvalidParameterError(f"{name} must be >= 0, got {getattr(self, name)}")


class AnalyticExpert:
    """A goal-directed unit-velocity field that flows around the obstacle.

    Far from the obstacle the velocity is the unit direction to the goal.
    Within ``influence_m`` of its surface, with weight
    ``w = (1 - d / influence_m)^2``, the component toward the obstacle is
    removed, an outward push ``w * repulsion_gain`` is added, and a
    circulation ``w * circulation_gain`` along the tangent on the goal's side
    keeps the flow from stalling behind the pole. The rotation target points
    the fingers along the direction of travel to the goal (the approach
    direction of the pick phase). At the goal itself the velocity is zero.
    """

    def __init__(self, params: ExpertParams = ExpertParams()) -> None:
        self.params = params

    def actions(self, states: FloatArray) -> FloatArray:
        s = check_states(states)
        prm = self.params
        # Component-wise on 1-D columns: this runs inside every NG step.
        ex = s[:, 6] - s[:, 0]
        ey = s[:, 7] - s[:, 1]
        dist_goal = np.hypot(ex, ey)
        at_goal = dist_goal < 1e-9
        inv = 1.0 / np.where(at_goal, 1.0, dist_goal)
        ex *= inv
        ey *= inv

        nx = s[:, 0] - s[:, 4]
        ny = s[:, 1] - s[:, 5]
        rho = np.hypot(nx, ny)
        inv = 1.0 / np.maximum(rho, 1e-12)
        nx *= inv
        ny *= inv
        w = np.clip(1.0 - (rho - prm.obstacle_radius_m) / prm.influence_m, 0.0, 1.0) ** 2
        toward = np.minimum(ex * nx + ey * ny, 0.0)
        # tangent (-ny, nx), on the side of the goal
        side = np.where(ey * nx - ex * ny >= 0.0, 1.0, -1.0)
        radial = w * (prm.repulsion_gain - toward)
        circ = w * prm.circulation_gain * side
        vx = ex + radial * nx - circ * ny
        vy = ey + radial * ny + circ * nx
        inv = 1.0 / np.maximum(np.hypot(vx, vy), 1e-12)
        inv[at_goal] = 0.0

        out = np.empty((s.shape[0], 4))
        out[:, 0] = vx * inv
        out[:, 1] = vy * inv
        # Rotation target: the bearing to the goal; at the goal, keep the heading.
        out[:, 2] = np.where(at_goal, s[:, 2], ex)
        out[:, 3] = np.where(at_goal, s[:, 3], ey)
        return out

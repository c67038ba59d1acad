"""The table frame in PyBullet's world, and the Panda's analytic inverse kinematics.

IK is analytic (`panda_ik`): with the hand pointing straight down and
joints 3 and 5 at zero, the arm lies in the vertical plane through its
base axis, joint 1 is the target's azimuth, joints 2, 4 and 6 solve a
planar two-link problem and joint 7 sets the yaw. It is exact where the
pose is reachable, costs microseconds, has no local minima and does not
depend on the previous joints (PyBullet's iterative IK, seeded from the
current joints, wandered off the joint limits and missed by centimetres
after larger jumps). Where a pose is out of reach the joints are clamped
to their limits and the miss is what forward kinematics reports.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ngsc.geometry import wrap_angle
from ngsc.types import FloatArray

# --- frames --------------------------------------------------------------------------------


@dataclass(frozen=True)
class TableFrame:
    """Where the table frame's workspace lies in the world frame (metres, radians).

    World: the Panda's base at the origin, x ahead of it, y to its left, z
    up, the table top at z = 0. Table y (away from the robot) is world x;
    table x is world -y, to the right of someone behind the robot looking
    ahead (the camera's view), so both frames are right-handed and the
    participant's view is not mirrored. The workspace's near edge is
    ``near_edge_m`` ahead of the base, centred on it.
    """

    #: world x of the workspace's near edge (table y = 0)
    near_edge_m: float = 0.268
    #: width of the workspace along table x, to centre it on the base
    width_m: float = 0.5
    #: height of the grasp point (between the finger tips) above the table
    gripper_height_m: float = 0.12

    def to_world(self, x_m: float, y_m: float) -> tuple[float, float]:
        return (self.near_edge_m + y_m, self.width_m / 2 - x_m)

    def to_table(self, wx_m: float, wy_m: float) -> tuple[float, float]:
        return (self.width_m / 2 - wy_m, wx_m - self.near_edge_m)

    @staticmethod
    def yaw_to_world(yaw_rad: float) -> float:
        return yaw_rad - math.pi / 2

    @staticmethod
    def yaw_to_table(world_yaw_rad: float) -> float:
        return world_yaw_rad + math.pi / 2


# The far corners are the reach limit (~0.807 m from the base axis for a
# downward hand at this height) and the near edge the elbow's limit (joint 4
# at -pi); 0.268 m fits the 50 cm square between the two.
DEFAULT_FRAME = TableFrame()


# --- analytic IK of the Panda with the hand pointing down ------------------------------------

# Geometry of franka_panda/panda.urdf (pybullet_data), in metres.
_SHOULDER_M = 0.333
_UPPER = (0.0825, 0.316)  # joint 2 -> joint 4, (forward, up) at zero pose
_FORE = (-0.0825, 0.384)  # joint 4 -> joint 6
_FLANGE_OFFSET_M = 0.088  # joint 6 -> joint 7 axis, forward
_HAND_DROP_M = 0.107 + 0.105  # joint 7 -> flange -> grasp target, down
_L1 = math.hypot(*_UPPER)
_L2 = math.hypot(*_FORE)
_A1 = math.atan2(*_UPPER)
_A2 = math.atan2(*_FORE)
# Per-call constants, folded once: the same operations in the same order as
# written out in `panda_ik_joints`, so the joints are bit for bit those of the
# unfolded expressions.
_L1_SQ, _L2_SQ = _L1 * _L1, _L2 * _L2
_TWO_L1_L2 = 2.0 * _L1 * _L2
_A2_MINUS_A1 = _A2 - _A1
_QUARTER_TURN = math.pi / 4
#: joint 7's candidates are the hand's yaw plus these whole half turns
_HALF_TURNS = tuple(k * math.pi for k in (-2, -1, 0, 1, 2))
#: joint limits of the 7 arm joints (URDF)
JOINT_LOWER = np.array([-2.9671, -1.8326, -2.9671, -3.1416, -2.9671, -0.0873, -2.9671])
JOINT_UPPER = np.array([2.9671, 1.8326, 2.9671, 0.0, 2.9671, 3.8223, 2.9671])
_LOWER = JOINT_LOWER.tolist()
_UPPER_LIMIT = JOINT_UPPER.tolist()
_Q7_LOWER, _Q7_UPPER = _LOWER[6], _UPPER_LIMIT[6]
ARM_JOINTS = tuple(range(7))
_ARM_JOINT_LIST = list(ARM_JOINTS)
FINGER_JOINTS = (9, 10)
GRASP_LINK = 11  # panda_grasptarget
FINGER_OPEN_M = 0.04
FINGER_CLOSED_M = 0.021


def panda_ik(
    wx_m: float, wy_m: float, wz_m: float, world_yaw_rad: float, q7_now: float
) -> FloatArray:
    """The 7 arm joints that put the grasp point at (wx, wy, wz) pointing down, yaw ``world_yaw``.

    Joints 3 and 5 are zero; the rest is closed form (module docstring). The
    gripper is symmetric under a half turn, so joint 7 takes whichever of
    ``yaw`` and ``yaw + pi`` keeps it inside its limits nearer to
    ``q7_now`` (a twist past the limit flips the hand, which looks the same).
    Unreachable poses give joints clamped to their limits.
    """
    return np.array(panda_ik_joints(wx_m, wy_m, wz_m, world_yaw_rad, q7_now))


def panda_ik_joints(
    wx_m: float, wy_m: float, wz_m: float, world_yaw_rad: float, q7_now: float
) -> list[float]:
    """`panda_ik` as a list of 7 Python floats (what the scene hands PyBullet every step).

    Python floats throughout: this runs every control step, and numpy's
    per-call overhead on seven numbers would be most of its cost.
    """
    r = math.hypot(wx_m, wy_m)
    q1 = math.atan2(wy_m, wx_m)
    wr = r - _FLANGE_OFFSET_M
    wh = wz_m + _HAND_DROP_M - _SHOULDER_M
    # law of cosines at the elbow: (wr^2 + wh^2 - L1^2 - L2^2) / (2 L1 L2)
    c = (wr * wr + wh * wh - _L1_SQ - _L2_SQ) / _TWO_L1_L2
    d = math.acos(min(1.0, max(-1.0, c)))
    lean1 = math.atan2(wr, wh) - math.atan2(_L2 * math.sin(d), _L1 + _L2 * math.cos(d))
    q2 = lean1 - _A1
    q4 = _A2_MINUS_A1 - d
    q6 = q2 - q4
    # hand yaw = q1 - q7 + pi/4 (the hand is mounted at -pi/4 on the flange); of the
    # candidates inside joint 7's limits (always one: they are a half turn apart and
    # the range is wider), the first one nearest to q7_now
    base = wrap_angle(q1 + _QUARTER_TURN - world_yaw_rad)
    q7: float | None = None
    best = 0.0
    for turn in _HALF_TURNS:
        q = base + turn
        if _Q7_LOWER <= q <= _Q7_UPPER:
            miss = abs(q - q7_now)
            if q7 is None or miss < best:
                q7, best = q, miss
    assert q7 is not None
    lo, hi = _LOWER, _UPPER_LIMIT
    # joints 3 and 5 (0.0) and joint 7 (chosen inside its limits) need no clamping
    return [
        min(max(q1, lo[0]), hi[0]),
        min(max(q2, lo[1]), hi[1]),
        0.0,
        min(max(q4, lo[3]), hi[3]),
        0.0,
        min(max(q6, lo[5]), hi[5]),
        q7,
    ]

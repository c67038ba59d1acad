"""The participant's camera: one type for the protocol's ``[display]`` table and the scene.

What participants see is part of the study, so the camera is in the
protocol and its hash. The paper gave its participants "a perspective
view of the robot's workspace ... to simulate a teleoperation scenario
with limited camera view": an oblique perspective view, so depth along
the line of sight is harder to judge than on a top-down map.

**The default view** (protocol 1.1.0) looks over the robot's shoulder:
from above the workspace's near edge (the eye 0.31 m ahead of the base,
0.45 m above the table) down at 65 degrees toward the workspace's
centre. Seen from behind the robot like this, pushing the stick forward
(table +y, away from the robot) moves the gripper up the screen, away
from the viewer, and right is right: the joystick and keyboard mappings
need no turning. A view from across the table would turn the stick
around (forward would bring the gripper toward the viewer, right would
go left) and a view from the side would turn it by a quarter.

From behind, the arm lies between the camera and the task: with the
earlier view (distance 0.9 m, pitch -68) and an opaque arm the red
object was at least half visible at only 73-82 % of a 7 x 7 grid of
gripper positions, and the fingers showed at a third of them. Of 70 views
measured with an opaque arm (from behind: yaw -50 to -130, pitch -60 to
-84; from across the table and from either side: pitch -45 to -65), none
kept every task body half visible at 95 % of positions (the best, from
the side, 88 %: wherever the camera is, the hand hides what lies behind
it). So the arm is drawn see-through: ``arm_opacity`` sets the opacity
of its links and hand (0.1 by default; the fingers stay opaque, so
where the gripper is and how it is turned stays sharp). PyBullet's window draws both faces
of a see-through link, so an object behind one link keeps (1 -
opacity)^2 of its contrast, behind two links the fourth power: at 0.1 it
keeps more than half behind three links, at 0.2 behind one, at 0.3 and
above behind none. Visibility is measured so, on segmentation masks, by
`study.sim.visibility`; the Xvfb screenshot test checks that the red
object is found by its colour through the arm in the real window.

**The window's lens is fixed.** PyBullet's window always uses a 90 degree
vertical field of view (its projection matrix, read back with
``getDebugVisualizerCamera``, is the same at every window size and
camera), so the only way to make the workspace fill more of the window
is to bring the eye closer. The earlier view showed the workspace mat on
5 % of a 1280 x 800 window; the default shows it on 16 % (19 % at 4:3;
``benchmarks/visibility.py`` prints both). Of the views that keep the
whole mat and the gripper at every position inside the window at aspect
ratios 4:3 to 16:10, none found covers more than 17 %, and those above
16 % look down at 72 to 75 degrees, nearly a map. The eye is then inside the arm's reach
(its elbow rises to 0.77 m over the base), which the see-through links
make bearable, and the gripper, 12 cm above the table, appears shifted
away from the view's centre against the table below it (parallax), more
the closer the eye.

Angles in degrees as PyBullet takes them (``yaw_deg`` -90 looks along +x,
from behind the robot; ``pitch_deg`` below 0 looks down);
``target_world_m`` in the world frame (the robot's base at the origin, x
ahead, z up; `study.sim.ik.TableFrame`). In the protocol file the keys
carry a ``camera_`` prefix (``camera_distance_m`` ...), the names the
protocol's hash has always been computed over; ``arm_opacity`` is new in
1.1.0.

The matrices (`Camera.view_matrix`, `projection_matrix`) are the
window's own: `Scene.camera_image`, the visibility measure and the
on-screen text layout use them, so an off-screen render shows what the
participant's window shows.
"""

from __future__ import annotations

import math
from typing import Annotated

import numpy as np
from numpy.typing import ArrayLike
from pydantic import Field

from ngsc.types import FloatArray
from study.strict import StrictModel

#: the vertical field of view of PyBullet's window (fixed by PyBullet), and of off-screen renders
CAMERA_FOV_DEG = 90.0
#: the window's near clipping plane (PyBullet's); off-screen renders use it too
NEAR_M = 0.01
#: the far plane of off-screen renders (the window's is 1000 m; depth precision is all it changes)
FAR_M = 10.0


class Camera(StrictModel):
    """The participant's fixed perspective view (module docstring); a missing table takes these."""

    distance_m: Annotated[float, Field(gt=0, le=5, alias="camera_distance_m")] = 0.5
    yaw_deg: Annotated[float, Field(ge=-360, le=360, alias="camera_yaw_deg")] = -90.0
    pitch_deg: Annotated[float, Field(ge=-89.9, le=-1, alias="camera_pitch_deg")] = -65.0
    target_world_m: Annotated[
        list[float], Field(min_length=3, max_length=3, alias="camera_target_world_m")
    ] = Field(default_factory=lambda: [0.52, 0.0, 0.0])
    #: opacity of the arm's links and hand, 0.05 to 1 (1: opaque); the fingers stay opaque
    arm_opacity: Annotated[float, Field(ge=0.05, le=1.0)] = 0.1

    def forward(self) -> FloatArray:
        """The unit vector the camera looks along (world frame)."""
        yaw, pitch = math.radians(self.yaw_deg), math.radians(self.pitch_deg)
        return np.array(
            [-math.sin(yaw) * math.cos(pitch), math.cos(yaw) * math.cos(pitch), math.sin(pitch)]
        )

    def eye_world_m(self) -> FloatArray:
        """Where the camera is (world frame, metres)."""
        eye = np.asarray(self.target_world_m, dtype=float) - self.distance_m * self.forward()
        return np.asarray(eye, dtype=float)

    def view_matrix(self) -> FloatArray:
        """The 4 x 4 world-to-camera matrix, as PyBullet's ``computeViewMatrixFromYawPitchRoll``.

        Row-major here; PyBullet takes it column-major (`pybullet_matrix`).
        """
        f = self.forward()
        side = np.cross(f, [0.0, 0.0, 1.0])
        side /= np.linalg.norm(side)
        up = np.cross(side, f)
        m = np.eye(4)
        m[0, :3], m[1, :3], m[2, :3] = side, up, -f
        m[:3, 3] = -m[:3, :3] @ self.eye_world_m()
        return m


def projection_matrix(aspect: float, near_m: float = NEAR_M, far_m: float = FAR_M) -> FloatArray:
    """The 4 x 4 perspective projection of a window of ``aspect`` = width / height (row-major)."""
    t = 1.0 / math.tan(math.radians(CAMERA_FOV_DEG) / 2)
    return np.array(
        [
            [t / aspect, 0.0, 0.0, 0.0],
            [0.0, t, 0.0, 0.0],
            [
                0.0,
                0.0,
                -(far_m + near_m) / (far_m - near_m),
                -2 * far_m * near_m / (far_m - near_m),
            ],
            [0.0, 0.0, -1.0, 0.0],
        ]
    )


def pybullet_matrix(m: FloatArray) -> list[float]:
    """A row-major 4 x 4 matrix as the column-major 16 numbers PyBullet takes."""
    return [float(v) for v in np.asarray(m).T.reshape(16)]


def project(camera: Camera, points_world_m: ArrayLike, width_px: int, height_px: int) -> FloatArray:
    """Where world points land in a window of that size: (n, 3) of (u right, v down, depth m).

    Pixel coordinates from the window's top-left corner; depth along the
    view direction (negative: behind the camera, where u and v mean nothing).
    """
    pts = np.atleast_2d(np.asarray(points_world_m, dtype=float))
    cam = (camera.view_matrix() @ np.c_[pts, np.ones(len(pts))].T).T
    clip = (projection_matrix(width_px / height_px) @ cam.T).T
    w = clip[:, 3:4]
    ndc = clip[:, :2] / np.where(np.abs(w) < 1e-12, 1e-12, w)
    u = (ndc[:, 0] + 1) / 2 * width_px
    v = (1 - ndc[:, 1]) / 2 * height_px
    out: FloatArray = np.column_stack([u, v, -cam[:, 2]])
    return out


def unproject(
    camera: Camera, u_px: float, v_px: float, depth_m: float, width_px: int, height_px: int
) -> FloatArray:
    """The world point at ``depth_m`` along the view direction that lands on pixel (u, v)."""
    t = math.tan(math.radians(CAMERA_FOV_DEG) / 2)
    x_ndc = 2 * u_px / width_px - 1
    y_ndc = 1 - 2 * v_px / height_px
    cam = np.array([x_ndc * t * (width_px / height_px) * depth_m, y_ndc * t * depth_m, -depth_m])
    m = camera.view_matrix()
    rot, trans = m[:3, :3], m[:3, 3]
    return np.asarray(rot.T @ (cam - trans), dtype=float)

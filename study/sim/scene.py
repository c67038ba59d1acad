"""The PyBullet scene of a trial: a Franka Panda over a table with the task's cylinders.

The table frame of `ngsc.geometry` (the 50 cm x 50 cm workspace
``[0, 0.5]^2``, x to the robot's left, y away from it) sits in front of
the Panda; `TableFrame` is the one place that maps it to PyBullet's world
frame (base at the origin, world x ahead, z up). The gripper points down
at a fixed height and turns about z.

Kinematics only, as in the paper: no contact physics, no
``stepSimulation``. Every control step `Scene.move_gripper` solves the
arm's inverse kinematics for the commanded planar pose, resets the
joints to the solution and reads the pose the arm reached back by
forward kinematics, so an IK miss shows in the data. Grasping attaches
an object to the gripper (it follows the hand), releasing puts it down
where the gripper is.

IK is analytic (`study.sim.ik.panda_ik`): exact where the pose is
reachable, microseconds per step; an unreachable pose shows as a miss in
the pose forward kinematics reports.

Example::

    from ngsc import STUDY_ENVIRONMENTS
    from study.sim.scene import Scene, SceneConfig

    with Scene(SceneConfig(gui=False)) as scene:
        scene.set_environment(STUDY_ENVIRONMENTS["E1"])
        reached = scene.move_gripper(0.25, 0.10, 1.57)   # [x_m, y_m, yaw_rad] reached
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ngsc.geometry import Cylinder, Environment, wrap_angle
from ngsc.types import FloatArray
from study.errors import SceneError, WindowClosedError
from study.sim.camera import CAMERA_FOV_DEG, Camera
from study.sim.ik import (
    ARM_JOINTS,
    DEFAULT_FRAME,
    FINGER_CLOSED_M,
    FINGER_JOINTS,
    FINGER_OPEN_M,
    GRASP_LINK,
    TableFrame,
    panda_ik,
)

_ARM_JOINT_LIST = list(ARM_JOINTS)


def import_pybullet() -> tuple[ModuleType, ModuleType]:
    """``(pybullet, pybullet_data)``, or a `SceneError` with the install command."""
    try:
        import pybullet
        import pybullet_data
    except ImportError as e:
        raise SceneError("the PyBullet scene needs pybullet: pip install pybullet") from e
    return pybullet, pybullet_data


# --- colours ---------------------------------------------------------------

RED = (0.85, 0.08, 0.08, 1.0)
BLUE = (0.10, 0.25, 0.90, 1.0)
GREEN = (0.10, 0.75, 0.15, 1.0)
#: the other objects (the pick phase's other goal candidates)
OTHER_OBJECT = (0.92, 0.92, 0.88, 1.0)
TABLE = (0.55, 0.42, 0.30, 1.0)
WORKSPACE = (0.80, 0.80, 0.78, 1.0)


@dataclass(frozen=True)
class SceneConfig:
    """The scene: window or headless, the table frame, the camera, the window size."""

    gui: bool = False
    frame: TableFrame = DEFAULT_FRAME
    camera: Camera = Camera()
    window_width_px: int = 1280
    window_height_px: int = 800

    def __post_init__(self) -> None:
        if self.window_width_px < 64 or self.window_height_px < 64:
            raise SceneError(
                f"window must be at least 64 x 64 px, got {self.window_width_px} x"
                f" {self.window_height_px}"
            )


class Scene:
    """One PyBullet client holding the Panda, the table and one environment's cylinders.

    Positions in and out are in the table frame (metres); yaw in radians,
    0 along table +x.
    """

    def __init__(self, config: SceneConfig = SceneConfig()) -> None:
        self.config = config
        self.frame = config.frame
        self._p: Any = None
        self.client = -1
        self.robot = -1
        self.env: Environment | None = None
        self._bodies: list[int] = []
        self._object_bodies: list[int] = []
        self._objects_xy = np.zeros((0, 2))
        self.held: int | None = None
        self._q = np.zeros(7)
        self._text_ids: dict[str, int] = {}

    # -- life cycle

    def connect(self) -> Scene:
        """Start the PyBullet client (a window if ``config.gui``) and build the static scene."""
        p, pybullet_data = import_pybullet()
        self._p = p
        if self.config.gui:
            opts = f"--width={self.config.window_width_px} --height={self.config.window_height_px}"
            self.client = p.connect(p.GUI, options=opts)
        else:
            self.client = p.connect(p.DIRECT)
        if self.client < 0:
            raise SceneError("could not start PyBullet (is a display available for the window?)")
        cid = self.client
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
        if self.config.gui:
            for flag in (
                p.COV_ENABLE_GUI,
                p.COV_ENABLE_KEYBOARD_SHORTCUTS,
                p.COV_ENABLE_MOUSE_PICKING,
                p.COV_ENABLE_SEGMENTATION_MARK_PREVIEW,
                p.COV_ENABLE_DEPTH_BUFFER_PREVIEW,
                p.COV_ENABLE_RGB_BUFFER_PREVIEW,
            ):
                p.configureDebugVisualizer(flag, 0, physicsClientId=cid)
        self.robot = p.loadURDF(
            "franka_panda/panda.urdf", [0, 0, 0], useFixedBase=True, physicsClientId=cid
        )
        self._build_table()
        self.reset_camera()
        return self

    def disconnect(self) -> None:
        """Close the client (and its window); safe to call twice or after the window closed."""
        if self._p is not None and self.client >= 0:
            try:
                if self._p.isConnected(physicsClientId=self.client):
                    self._p.disconnect(physicsClientId=self.client)
            except self._p.error:
                pass
        self.client = -1

    def __enter__(self) -> Scene:
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    def is_connected(self) -> bool:
        """False once the window was closed or the client disconnected."""
        if self._p is None or self.client < 0:
            return False
        return bool(self._p.isConnected(physicsClientId=self.client))

    def _check(self) -> None:
        if not self.is_connected():
            raise WindowClosedError("the simulator window was closed")

    # -- building

    def _box(
        self,
        half_extents: tuple[float, float, float],
        pos: tuple[float, float, float],
        rgba: tuple[float, float, float, float],
    ) -> int:
        p, cid = self._p, self.client
        vis = p.createVisualShape(
            p.GEOM_BOX, halfExtents=half_extents, rgbaColor=rgba, physicsClientId=cid
        )
        return int(
            p.createMultiBody(
                baseMass=0,
                baseCollisionShapeIndex=-1,
                baseVisualShapeIndex=vis,
                basePosition=pos,
                physicsClientId=cid,
            )
        )

    def _build_table(self) -> None:
        f = self.frame
        cx, cy = f.to_world(0.25, 0.25)
        # table top at z = 0, reaching under the robot base
        self._box((0.55, 0.55, 0.02), (cx - 0.15, cy, -0.02), TABLE)
        # the workspace, a pale mat a hair above the table top
        self._box((0.25, 0.25, 0.0005), (cx, cy, 0.0005), WORKSPACE)

    def _cylinder(self, c: Cylinder, rgba: tuple[float, float, float, float]) -> int:
        p, cid = self._p, self.client
        vis = p.createVisualShape(
            p.GEOM_CYLINDER,
            radius=c.radius_m,
            length=c.height_m,
            rgbaColor=rgba,
            physicsClientId=cid,
        )
        wx, wy = self.frame.to_world(c.x_m, c.y_m)
        return int(
            p.createMultiBody(
                baseMass=0,
                baseCollisionShapeIndex=-1,
                baseVisualShapeIndex=vis,
                basePosition=(wx, wy, c.height_m / 2 + 0.001),
                physicsClientId=cid,
            )
        )

    def set_environment(self, env: Environment) -> FloatArray:
        """Put ``env``'s cylinders on the table and the gripper at its start; the pose reached."""
        self._check()
        p, cid = self._p, self.client
        for body in self._bodies:
            p.removeBody(body, physicsClientId=cid)
        self.env = env
        self.held = None
        self._object_bodies = [
            self._cylinder(o, RED if i == env.target_index else OTHER_OBJECT)
            for i, o in enumerate(env.objects)
        ]
        self._bodies = [
            *self._object_bodies,
            self._cylinder(env.obstacle, BLUE),
            self._cylinder(env.place, GREEN),
        ]
        self._objects_xy = env.object_positions().copy()
        self._set_fingers(FINGER_OPEN_M)
        self._q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, math.pi / 4])
        return self.move_gripper(env.start.x_m, env.start.y_m, env.start.yaw_rad)

    # -- the arm

    def _set_fingers(self, opening_m: float) -> None:
        for j in FINGER_JOINTS:
            self._p.resetJointState(self.robot, j, opening_m, physicsClientId=self.client)

    def move_gripper(self, x_m: float, y_m: float, yaw_rad: float) -> FloatArray:
        """Move the arm to the planar pose by IK; the pose it reached ``[x_m, y_m, yaw_rad]``.

        The reached yaw is the forward-kinematics yaw taken within a half
        turn of ``yaw_rad`` (the gripper is symmetric), so it stays
        continuous and an IK miss in yaw still shows.
        """
        p, cid, f = self._p, self.client, self.frame
        wx, wy = f.to_world(x_m, y_m)
        q = panda_ik(wx, wy, f.gripper_height_m, f.yaw_to_world(yaw_rad), float(self._q[6]))
        try:
            # one call for the 7 joints (zero velocity, as resetJointState sets)
            p.resetJointStatesMultiDof(
                self.robot,
                _ARM_JOINT_LIST,
                [[v] for v in q.tolist()],
                [[0.0]] * 7,
                physicsClientId=cid,
            )
            state = p.getLinkState(
                self.robot, GRASP_LINK, computeForwardKinematics=True, physicsClientId=cid
            )
        except p.error as e:
            raise WindowClosedError(f"the simulator window was closed ({e})") from None
        self._q = q
        (gx, gy, gz), quat = state[4], state[5]
        m = p.getMatrixFromQuaternion(quat)
        fk_yaw = f.yaw_to_table(math.atan2(m[3], m[0]))
        diff = wrap_angle(fk_yaw - yaw_rad, math.pi)
        tx, ty = f.to_table(gx, gy)
        if self.held is not None:
            self._place_object(self.held, tx, ty, lifted=True)
        self.reached_height_m = gz
        return np.array([tx, ty, yaw_rad + diff])

    def joint_positions(self) -> FloatArray:
        return self._q.copy()

    # -- objects

    def object_positions(self) -> FloatArray:
        """Centres of the objects now (n, 2), table frame; a held one is under the gripper."""
        return self._objects_xy.copy()

    def _place_object(self, index: int, x_m: float, y_m: float, lifted: bool) -> None:
        assert self.env is not None
        obj = self.env.objects[index]
        wx, wy = self.frame.to_world(x_m, y_m)
        # held: the fingers close around the top 2 cm of the object
        z = self.frame.gripper_height_m + 0.02 - obj.height_m / 2 if lifted else obj.height_m / 2
        self._p.resetBasePositionAndOrientation(
            self._object_bodies[index],
            (wx, wy, z + 0.001),
            (0, 0, 0, 1),
            physicsClientId=self.client,
        )
        self._objects_xy[index] = (x_m, y_m)

    def grasp(self, index: int, gripper_xy: FloatArray) -> None:
        """Attach object ``index``: it jumps under the gripper and follows it."""
        self.held = index
        self._set_fingers(FINGER_CLOSED_M)
        self._place_object(index, float(gripper_xy[0]), float(gripper_xy[1]), lifted=True)

    def release(self, gripper_xy: FloatArray) -> int | None:
        """Detach the held object and stand it on the table under the gripper; its index."""
        index = self.held
        if index is not None:
            self._place_object(index, float(gripper_xy[0]), float(gripper_xy[1]), lifted=False)
        self.held = None
        self._set_fingers(FINGER_OPEN_M)
        return index

    # -- what the participant sees (GUI only; no-ops headless)

    def set_camera(self, camera: Camera) -> None:
        """Use ``camera`` from now on (and move the view there, in a window)."""
        self.config = dataclasses.replace(self.config, camera=camera)
        self.reset_camera()

    def reset_camera(self) -> None:
        """Put the view back where it belongs (the participant cannot move it for long)."""
        if not self.config.gui:
            return
        cam = self.config.camera
        self._p.resetDebugVisualizerCamera(
            cam.distance_m,
            cam.yaw_deg,
            cam.pitch_deg,
            cam.target_world_m,
            physicsClientId=self.client,
        )

    def show_text(
        self,
        slot: str,
        text: str,
        line: int = 0,
        rgb: tuple[float, float, float] = (0.05, 0.05, 0.05),
        size: float = 1.6,
    ) -> None:
        """Show ``text`` in the view (one item per ``slot``, replaced in place; "" hides it)."""
        if not self.config.gui:
            return
        self._check()
        p, cid = self._p, self.client
        old = self._text_ids.pop(slot, None)
        if old is not None:
            p.removeUserDebugItem(old, physicsClientId=cid)
        if not text:
            return
        # text floats above the far edge of the workspace, one line below the other
        wx, wy = self.frame.to_world(0.52, 0.62)
        pos = (wx, wy, 0.22 - 0.05 * line)
        self._text_ids[slot] = p.addUserDebugText(
            text, pos, textColorRGB=rgb, textSize=size, physicsClientId=cid
        )

    def keyboard_events(self) -> dict[int, int]:
        """PyBullet's keyboard events of the window since the last call (empty headless)."""
        if not self.config.gui:
            return {}
        self._check()
        try:
            return dict(self._p.getKeyboardEvents(physicsClientId=self.client))
        except self._p.error as e:
            raise WindowClosedError(f"the simulator window was closed ({e})") from None

    def render(self) -> None:
        """Let the window draw a frame (GUI); raises `WindowClosedError` if it was closed."""
        if self.config.gui:
            self._check()

    def camera_image(self, width_px: int = 640, height_px: int = 400) -> NDArray[np.uint8]:
        """An RGB image (H, W, 3) of the participant's view, rendered off-screen."""
        self._check()
        p, cam = self._p, self.config.camera
        view = p.computeViewMatrixFromYawPitchRoll(
            cam.target_world_m, cam.distance_m, cam.yaw_deg, cam.pitch_deg, 0.0, 2
        )
        proj = p.computeProjectionMatrixFOV(CAMERA_FOV_DEG, width_px / height_px, 0.02, 5.0)
        renderer = p.ER_BULLET_HARDWARE_OPENGL if self.config.gui else p.ER_TINY_RENDERER
        _, _, rgba, _, _ = p.getCameraImage(
            width_px, height_px, view, proj, renderer=renderer, physicsClientId=self.client
        )
        return np.asarray(rgba, dtype=np.uint8).reshape(height_px, width_px, 4)[..., :3]

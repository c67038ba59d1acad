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

**The window.** Its camera and the arm's opacity are the protocol's
``[display]`` (`study.sim.camera.Camera`); its title is
``SceneConfig.window_title`` (X11 only, `study.sim.console`); with
``SceneConfig.log_path`` set, what PyBullet prints when it is imported,
opens and closes its window goes to that file instead of the terminal.
`Scene.show_text` lays text out in window pixels (`layout_text`): rows
from the top of the view, centred, scaled with the window's height and
wrapped to its width, so it fits any window from 640 x 480 up.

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
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ngsc.geometry import Cylinder, Environment, wrap_angle
from ngsc.types import FloatArray
from study.errors import SceneError, WindowClosedError
from study.sim.camera import (
    FAR_M,
    NEAR_M,
    Camera,
    projection_matrix,
    pybullet_matrix,
    unproject,
)
from study.sim.console import captured_console, pybullet_windows, set_window_title
from study.sim.ik import (
    ARM_JOINTS,
    DEFAULT_FRAME,
    FINGER_CLOSED_M,
    FINGER_JOINTS,
    FINGER_OPEN_M,
    GRASP_LINK,
    TableFrame,
    panda_ik_joints,
)

_ARM_JOINT_LIST = list(ARM_JOINTS)
#: the arm's joints when an environment is set, before the first IK solution
_START_JOINTS = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, math.pi / 4]
#: the links drawn at the camera's ``arm_opacity``: the base (-1), links 1-7 and the hand
#: (PyBullet's link 7, the flange, has nothing to draw)
SEE_THROUGH_LINKS = (-1, 0, 1, 2, 3, 4, 5, 6, 8)
#: the fingers, always opaque
FINGER_LINKS = FINGER_JOINTS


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
    """The scene: window or headless, the table frame, the camera, the window.

    ``window_title`` names the window ("" keeps PyBullet's); ``log_path``,
    when set, receives PyBullet's console output (module docstring).
    """

    gui: bool = False
    frame: TableFrame = DEFAULT_FRAME
    camera: Camera = Camera()
    window_width_px: int = 1280
    window_height_px: int = 800
    window_title: str = "ngsc-study"
    log_path: Path | None = None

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
        #: the arm's joints now (rad), as `panda_ik_joints` gave them
        self._q: list[float] = [0.0] * 7
        self._texts: dict[str, ScreenText] = {}
        self._text_items: list[int] = []
        self.mat_body = -1
        self._base_pose: Any = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        #: whether the window got ``config.window_title`` (X11 only; see `study.sim.console`)
        self.window_titled = False

    # -- life cycle

    def connect(self) -> Scene:
        """Start the PyBullet client (a window if ``config.gui``) and build the static scene."""
        config = self.config
        named = config.gui and bool(config.window_title)
        with captured_console(config.log_path):
            before = pybullet_windows() if named else set()
            self._connect()
        if named:
            self.window_titled = set_window_title(config.window_title, before) > 0
        return self

    def _connect(self) -> None:
        p, pybullet_data = import_pybullet()
        self._p = p
        # a new client has none of an earlier one's bodies
        self.env = None
        self.held = None
        self._bodies = []
        self._object_bodies = []
        if self.config.gui:
            opts = f"--width={self.config.window_width_px} --height={self.config.window_height_px}"
            self.client = p.connect(p.GUI, options=opts)
        else:
            self.client = p.connect(p.DIRECT)
        if self.client < 0:
            where = (
                ""
                if self.config.log_path is None
                else f"; PyBullet's output: {self.config.log_path}"
            )
            raise SceneError(
                f"could not start PyBullet (is a display available for the window?){where}"
            )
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
        # the base's pose as PyBullet keeps it (its inertial frame, 5 cm off the link frame)
        self._base_pose = p.getBasePositionAndOrientation(self.robot, physicsClientId=cid)
        self._build_table()
        self.set_arm_opacity()
        self.reset_camera()
        if self.config.gui:
            # The window's first frame prints its renderer's start-up lines from
            # PyBullet's drawing thread; an image from that thread waits for it,
            # so they are written while the console is still captured.
            p.getCameraImage(8, 8, renderer=p.ER_BULLET_HARDWARE_OPENGL, physicsClientId=cid)

    def disconnect(self) -> None:
        """Close the client (and its window); safe to call twice or after the window closed."""
        if self._p is not None and self.client >= 0:
            with captured_console(self.config.log_path):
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
        self.mat_body = self._box((0.25, 0.25, 0.0005), (cx, cy, 0.0005), WORKSPACE)

    def _cylinder(
        self,
        c: Cylinder,
        rgba: tuple[float, float, float, float],
        spares: dict[tuple[float, float], list[int]],
    ) -> int:
        """A cylinder body standing at ``c`` in colour ``rgba``.

        A body of ``spares`` (bodies by radius and height) of its size is
        taken, moved and recoloured: PyBullet takes about 0.4 ms to create one
        (a trial's set-up would otherwise cost several milliseconds), 0.02 ms
        to move one.
        """
        p, cid = self._p, self.client
        wx, wy = self.frame.to_world(c.x_m, c.y_m)
        position = (wx, wy, c.height_m / 2 + 0.001)
        spare = spares.get((c.radius_m, c.height_m))
        if spare:
            body = spare.pop()
            p.resetBasePositionAndOrientation(body, position, (0, 0, 0, 1), physicsClientId=cid)
            p.changeVisualShape(body, -1, rgbaColor=rgba, physicsClientId=cid)
            return body
        vis = p.createVisualShape(
            p.GEOM_CYLINDER,
            radius=c.radius_m,
            length=c.height_m,
            rgbaColor=rgba,
            physicsClientId=cid,
        )
        return int(
            p.createMultiBody(
                baseMass=0,
                baseCollisionShapeIndex=-1,
                baseVisualShapeIndex=vis,
                basePosition=position,
                physicsClientId=cid,
            )
        )

    def set_environment(self, env: Environment) -> FloatArray:
        """Put ``env``'s cylinders on the table and the gripper at its start; the pose reached."""
        self._check()
        p, cid = self._p, self.client
        # the last environment's cylinders are reused where sizes match, the rest removed
        spares: dict[tuple[float, float], list[int]] = {}
        old = self.env
        if old is not None:
            for c, body in zip((*old.objects, old.obstacle, old.place), self._bodies, strict=True):
                spares.setdefault((c.radius_m, c.height_m), []).append(body)
        # no environment until its bodies are all there (a PyBullet error meanwhile leaves none)
        self.env, self._bodies, self._object_bodies = None, [], []
        self.held = None
        objects = [
            self._cylinder(o, RED if i == env.target_index else OTHER_OBJECT, spares)
            for i, o in enumerate(env.objects)
        ]
        bodies = [
            *objects,
            self._cylinder(env.obstacle, BLUE, spares),
            self._cylinder(env.place, GREEN, spares),
        ]
        for unused in spares.values():
            for body in unused:
                p.removeBody(body, physicsClientId=cid)
        self.env, self._bodies, self._object_bodies = env, bodies, objects
        self._objects_xy = env.object_positions().copy()
        self._set_fingers(FINGER_OPEN_M)
        self._q = list(_START_JOINTS)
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
        q = panda_ik_joints(wx, wy, f.gripper_height_m, f.yaw_to_world(yaw_rad), self._q[6])
        try:
            # one call for the 7 joints; without target velocities PyBullet sets them
            # to zero, as resetJointState does
            p.resetJointStatesMultiDof(
                self.robot, _ARM_JOINT_LIST, [[v] for v in q], physicsClientId=cid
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
        """The arm's 7 joints now (rad)."""
        return np.array(self._q)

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
        """Use ``camera`` from now on: the view moves there, the arm takes its opacity."""
        self.config = dataclasses.replace(self.config, camera=camera)
        if self.is_connected():
            self.set_arm_opacity()
        self.reset_camera()
        if self._texts:
            self._draw_texts()

    def set_arm_opacity(
        self, opacity: float | None = None, links: Sequence[int] = SEE_THROUGH_LINKS
    ) -> None:
        """Draw the links and hand at ``opacity`` (the camera's by default); fingers opaque.

        Opacity 0 hides them; `study.sim.visibility` draws ``links`` one by one so.
        """
        alpha = self.config.camera.arm_opacity if opacity is None else opacity
        p, cid = self._p, self.client
        for link in links:
            p.changeVisualShape(self.robot, link, rgbaColor=[1, 1, 1, alpha], physicsClientId=cid)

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

    def window_size_px(self) -> tuple[int, int]:
        """The window's (width, height): PyBullet's own in a window, else the configured one."""
        if self.config.gui and self.is_connected():
            try:
                w, h = self._p.getDebugVisualizerCamera(physicsClientId=self.client)[:2]
                if w > 0 and h > 0:
                    return int(w), int(h)
            except self._p.error:
                pass
        return self.config.window_width_px, self.config.window_height_px

    def show_text(
        self,
        slot: str,
        text: str,
        line: int = 0,
        rgb: tuple[float, float, float] = (0.05, 0.05, 0.05),
        size: float = 1.6,
    ) -> None:
        """Show ``text`` in the view (one item per ``slot``, replaced in place; "" hides it).

        ``line`` orders the slots from the top of the window (a slot whose
        text wraps pushes the later ones down); ``size`` is PyBullet's text
        size in an 800 px high window, scaled with the window (`layout_text`).
        """
        if not self.config.gui:
            return
        self._check()
        if text:
            self._texts[slot] = ScreenText(line, text, rgb, size)
        elif self._texts.pop(slot, None) is None:
            return
        self._draw_texts()

    def text_rows(self) -> list[TextRow]:
        """The rows the shown texts take in the window now (`layout_text`)."""
        width, height = self.window_size_px()
        return layout_text(list(self._texts.values()), width, height)

    def _draw_texts(self) -> None:
        p, cid, cam = self._p, self.client, self.config.camera
        width, height = self.window_size_px()
        rows = layout_text(list(self._texts.values()), width, height)
        old, self._text_items = self._text_items, []
        for i, row in enumerate(rows):
            anchor = unproject(cam, row.u_px, row.v_px, TEXT_DEPTH_M, width, height)
            kwargs: dict[str, Any] = {}
            if i < len(old):
                kwargs["replaceItemUniqueId"] = old[i]
            self._text_items.append(
                p.addUserDebugText(
                    row.text,
                    anchor.tolist(),
                    textColorRGB=row.rgb,
                    textSize=row.size,
                    physicsClientId=cid,
                    **kwargs,
                )
            )
        for item in old[len(rows) :]:
            p.removeUserDebugItem(item, physicsClientId=cid)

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

    def _render(self, width_px: int, height_px: int, flags: int = 0) -> tuple[Any, Any]:
        """PyBullet's image of the participant's view: (rgba, segmentation), flat."""
        self._check()
        p, cam = self._p, self.config.camera
        view = pybullet_matrix(cam.view_matrix())
        proj = pybullet_matrix(projection_matrix(width_px / height_px, NEAR_M, FAR_M))
        renderer = p.ER_BULLET_HARDWARE_OPENGL if self.config.gui else p.ER_TINY_RENDERER
        _, _, rgba, _, seg = p.getCameraImage(
            width_px,
            height_px,
            view,
            proj,
            renderer=renderer,
            flags=flags,
            physicsClientId=self.client,
        )
        return rgba, seg

    def camera_image(self, width_px: int = 640, height_px: int = 400) -> NDArray[np.uint8]:
        """An RGB image (H, W, 3) of the participant's view, rendered off-screen.

        The window's view and lens (`study.sim.camera`); give it the
        window's aspect ratio to see what the window shows. Headless,
        PyBullet's software renderer draws the see-through arm opaque.
        """
        rgba, _ = self._render(width_px, height_px)
        return np.asarray(rgba, dtype=np.uint8).reshape(height_px, width_px, 4)[..., :3]

    def segmentation_image(self, width_px: int, height_px: int) -> NDArray[np.int32]:
        """Which body each pixel of the view shows (H, W): body id + (link + 1) << 24, -1 for none.

        Headless, a link drawn fully transparent (opacity 0) is left out,
        any other is solid (`study.sim.visibility` relies on both).
        """
        _, seg = self._render(
            width_px, height_px, self._p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX
        )
        return np.asarray(seg, dtype=np.int32).reshape(height_px, width_px)

    # -- the bodies, for measuring what the camera sees

    def task_bodies(self) -> dict[str, int]:
        """PyBullet's body ids of the target (red), the pole and the place (of the environment)."""
        if self.env is None:
            raise SceneError("task_bodies before set_environment")
        return {
            "target": self._object_bodies[self.env.target_index],
            "pole": self._bodies[-2],
            "place": self._bodies[-1],
        }

    def move_robot_away(self, away: bool) -> None:
        """Take the whole robot out of the picture (100 m down) or put it back on its base."""
        (x, y, z), quat = self._base_pose
        self._p.resetBasePositionAndOrientation(
            self.robot, [x, y, z - 100.0 if away else z], quat, physicsClientId=self.client
        )

    def link_aabb(self, link: int) -> tuple[FloatArray, FloatArray]:
        """A robot link's axis-aligned bounding box in the world: (lower, upper) corners."""
        lo, hi = self._p.getAABB(self.robot, link, physicsClientId=self.client)
        return np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)

    def gripper_points_world(self) -> FloatArray:
        """World positions (3, 3) of the grasp point and the two finger links."""
        p, cid = self._p, self.client
        links = (GRASP_LINK, *FINGER_LINKS)
        states = [p.getLinkState(self.robot, k, physicsClientId=cid) for k in links]
        return np.array([s[4] for s in states])


# --- on-screen text ----------------------------------------------------------------------

#: the window height that PyBullet's text sizes are given for; other heights scale them
TEXT_REFERENCE_HEIGHT_PX = 800
#: text anchors sit this far in front of the eye (beyond the near plane, before the scene)
TEXT_DEPTH_M = 0.05
#: PyBullet's font, per unit of text size (measured in its window): ascent above the anchor
_ASCENT_PX = 14.5
#: distance between two rows' baselines, per unit of text size
_ROW_PX = 21.0
#: the most rows one slot's text takes; longer text ends in "..."
MAX_ROWS_PER_SLOT = 3
# Glyph advances per unit of text size, rounded up from PyBullet's font
# (W 12.9, M 10.8, O 9.9, digits 7.7, lowercase 7.1 on average, i 2.8).
_WIDE, _NARROW = set("MWmw@%"), set("ijlI.,:;'!|()[]{} tf")


def _advance(c: str) -> float:
    if c in _WIDE:
        return 13.5
    if c in _NARROW:
        return 5.0
    if c.isupper() or c.isdigit():
        return 10.5
    return 8.0


def text_width_px(text: str, size: float) -> float:
    """An upper bound of the width PyBullet's font draws ``text`` at ``size``, in pixels."""
    return size * sum(_advance(c) for c in text)


@dataclass(frozen=True)
class ScreenText:
    """A slot's text as `Scene.show_text` got it."""

    line: int
    text: str
    rgb: tuple[float, float, float]
    size: float


@dataclass(frozen=True)
class TextRow:
    """One row of on-screen text: its anchor pixel (left end of the baseline), size, extent."""

    text: str
    u_px: float
    v_px: float
    size: float
    rgb: tuple[float, float, float]
    width_px: float
    ascent_px: float


def _wrap(text: str, size: float, max_width_px: float) -> list[str]:
    """``text`` in rows no wider than ``max_width_px``: its lines, each broken at spaces.

    Runs of spaces inside a row are kept; past `MAX_ROWS_PER_SLOT` rows
    the last one ends in "...".
    """
    rows = [r for line in text.splitlines() for r in _wrap_line(line, size, max_width_px)]
    if len(rows) > MAX_ROWS_PER_SLOT:
        last = rows[MAX_ROWS_PER_SLOT - 1]
        while last and text_width_px(last + "...", size) > max_width_px:
            last = last[:-1]
        rows = [*rows[: MAX_ROWS_PER_SLOT - 1], last.rstrip() + "..."]
    return rows


def _wrap_line(text: str, size: float, max_width_px: float) -> list[str]:
    rows: list[str] = []
    row = ""
    for space, word in re.findall(r"(\s*)(\S+)", text):
        candidate = f"{row}{' ' * len(space)}{word}" if row else word
        if text_width_px(candidate, size) <= max_width_px:
            row = candidate
            continue
        if row:
            rows.append(row)
        row = word
        while len(row) > 1 and text_width_px(row, size) > max_width_px:  # a word too long
            cut = len(row) - 1
            while cut > 1 and text_width_px(row[:cut], size) > max_width_px:
                cut -= 1
            rows.append(row[:cut])
            row = row[cut:]
    if row:
        rows.append(row)
    return rows


def layout_text(texts: Sequence[ScreenText], width_px: int, height_px: int) -> list[TextRow]:
    """Rows of text for a window of that size: from the top, centred, inside the window.

    Sizes scale with the window's height (`TEXT_REFERENCE_HEIGHT_PX`);
    each text wraps at word breaks to the window's width less a margin
    (by `text_width_px`, an upper bound, so a row is never wider than
    estimated) and takes at most `MAX_ROWS_PER_SLOT` rows. A slot starts
    at its ``line`` (rows of the default size, 1.6) unless the one above
    wrapped into its place.
    """
    scale = height_px / TEXT_REFERENCE_HEIGHT_PX
    margin = max(8.0, 0.03 * width_px)
    usable = width_px - 2 * margin
    line_px = _ROW_PX * 1.6 * scale
    cursor = margin
    rows: list[TextRow] = []
    for t in sorted(texts, key=lambda t: t.line):
        size = t.size * scale
        top = max(cursor, margin + t.line * line_px)
        for row in _wrap(t.text, size, usable):
            width = text_width_px(row, size)
            ascent = _ASCENT_PX * size
            u = max(margin, (width_px - width) / 2)
            rows.append(TextRow(row, u, top + ascent, size, t.rgb, width, ascent))
            top += _ROW_PX * size
        cursor = top
    return rows

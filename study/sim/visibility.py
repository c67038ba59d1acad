"""How much of the task the participant's camera shows while the arm moves over it.

`measure_visibility` puts the gripper on a grid of positions over the
workspace (7 x 7 by default, edges included, at the environment's start
yaw) and, at each, renders a segmentation mask of the participant's view
(PyBullet's software renderer in a headless scene, the window's view
matrix and lens at the window's aspect ratio; `study.sim.camera`). A
body's visibility there is its pixels in that mask over its pixels with
the robot out of the picture: 1 when nothing hides it, 0 when the arm
covers it.

The arm is drawn see-through (``Camera.arm_opacity``, the fingers
opaque). A pixel of a body counts as visible if at least
`VISIBLE_CONTRAST` (half) of its colour comes through the links in
front of it: PyBullet's window draws both faces of a see-through link,
so behind ``n`` links a pixel keeps ``(1 - opacity) ** (2 n)``. To count
the links in front of each pixel, each link whose bounding box reaches a
task body is drawn alone (the others hidden) and its pixels over the
body are added up; the fingers, opaque, hide what they cover. With an
opaque arm one mask per position says it all.

`workspace_fraction` is the share of the window the workspace mat takes
(its corners projected with the window's matrices, clipped to the
window), whatever stands on it.

``benchmarks/visibility.py`` prints the figures for the protocol's
camera and the earlier one; ``tests/study/sim/test_visibility.py``
requires every task body at least half visible at 95 % of positions.

Example::

    from ngsc import STUDY_ENVIRONMENTS
    from study.sim.scene import Scene, SceneConfig
    from study.sim.visibility import measure_visibility

    with Scene(SceneConfig(gui=False)) as scene:
        report = measure_visibility(scene, STUDY_ENVIRONMENTS["E1"])
        report.objects["target"].share_at_least(0.5)  # positions where >= 50 % shows
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ngsc.geometry import TABLE_WORKSPACE, Environment
from study.sim.camera import Camera, project, unproject
from study.sim.ik import TableFrame
from study.sim.scene import FINGER_LINKS, SEE_THROUGH_LINKS, Scene

#: the bodies measured, by `Scene.task_bodies` name
TASK_BODIES = ("target", "pole", "place")
#: the grasp point and the fingers' joints must lie this share of the image inside its border
GRIPPER_MARGIN = 0.02
#: a pixel of a body shows if at least this share of its colour comes through the links over it
VISIBLE_CONTRAST = 0.5


@dataclass(frozen=True)
class BodyVisibility:
    """One body's visible share at each gripper position of the grid."""

    name: str
    #: visible pixels / pixels with the robot away, per position (grid order)
    shares: tuple[float, ...]
    #: its pixels with the robot away
    unoccluded_px: int

    def share_at_least(self, threshold: float) -> float:
        """The fraction of positions where at least ``threshold`` of the body shows."""
        return float(np.mean(np.asarray(self.shares) >= threshold))

    @property
    def worst(self) -> float:
        return min(self.shares)


@dataclass(frozen=True)
class VisibilityReport:
    """What one camera shows of one environment over the grid of gripper positions."""

    environment: str
    camera: Camera
    image_px: tuple[int, int]
    #: the gripper positions, table frame (n, 2)
    positions: tuple[tuple[float, float], ...]
    objects: dict[str, BodyVisibility]
    #: the fraction of positions where the fingers show and lie in the picture (`GRIPPER_MARGIN`)
    gripper_in_view: float
    #: the share of the window the workspace mat covers
    workspace_fraction: float
    #: the share of the workspace mat inside the window (1: none of it cut off)
    workspace_in_view: float


def grid_positions(n: int = 7) -> list[tuple[float, float]]:
    """``n`` x ``n`` gripper positions over the table workspace, its edges included."""
    ws = TABLE_WORKSPACE
    return [
        (float(x), float(y))
        for x in np.linspace(ws.x_min_m, ws.x_max_m, n)
        for y in np.linspace(ws.y_min_m, ws.y_max_m, n)
    ]


def _body_of(seg: np.ndarray) -> np.ndarray:
    return np.where(seg >= 0, seg & ((1 << 24) - 1), -1)


def _link_of(seg: np.ndarray) -> np.ndarray:
    return np.where(seg >= 0, (seg >> 24) - 1, -2)


def _visible_pixels(
    scene: Scene, bodies: dict[str, int], alpha: float, width_px: int, height_px: int
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Per task body, its pixels that show (module docstring); and the mask with the links hidden.

    Each see-through link near a body is drawn alone to find the body's
    pixels it covers; a pixel shows if the object keeps `VISIBLE_CONTRAST`
    through the links over it, two surfaces each.
    """
    if alpha >= 1.0:  # opaque: one mask says it all
        scene.set_arm_opacity(1.0)
        seg = scene.segmentation_image(width_px, height_px)
        body = _body_of(seg)
        return {k: body == b for k, b in bodies.items()}, seg
    scene.set_arm_opacity(0.0)
    seg = scene.segmentation_image(width_px, height_px)
    body = _body_of(seg)
    own = {k: body == b for k, b in bodies.items()}
    # the most see-through links a pixel may lie behind and still show
    allowed = math.floor(math.log(VISIBLE_CONTRAST) / (2 * math.log(1 - alpha))) if alpha else 99
    boxes = [_bbox(m) for m in own.values() if m.any()]
    layers = np.zeros(body.shape, dtype=np.int16)
    for link in SEE_THROUGH_LINKS:
        box = _link_bbox(scene, link, width_px, height_px)
        if box is None or not any(_overlap(box, b) for b in boxes):
            continue
        scene.set_arm_opacity(1.0, links=(link,))
        alone = scene.segmentation_image(width_px, height_px)
        scene.set_arm_opacity(0.0, links=(link,))
        layers += (_body_of(alone) == scene.robot) & (_link_of(alone) == link)
    return {k: m & (layers <= allowed) for k, m in own.items()}, seg


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    return int(cols[0]), int(rows[0]), int(cols[-1]), int(rows[-1])


def _overlap(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> bool:
    return a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3]


def _link_bbox(
    scene: Scene, link: int, width_px: int, height_px: int
) -> tuple[float, float, float, float] | None:
    """The image box a link's bounding box projects to (the whole image if it reaches the eye).

    PyBullet's box is the collision shape's, 3 cm is added for the drawn mesh.
    """
    lo, hi = scene.link_aabb(link)
    lo, hi = lo - 0.03, hi + 0.03
    corners = [(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    uvd = project(scene.config.camera, corners, width_px, height_px)
    if (uvd[:, 2] <= 0).any():
        return (0.0, 0.0, float(width_px), float(height_px))
    box = (uvd[:, 0].min(), uvd[:, 1].min(), uvd[:, 0].max(), uvd[:, 1].max())
    if not _overlap(box, (0, 0, width_px, height_px)):
        return None
    return (float(box[0]), float(box[1]), float(box[2]), float(box[3]))


def measure_visibility(
    scene: Scene,
    env: Environment,
    *,
    name: str = "",
    grid_n: int = 7,
    width_px: int = 480,
    height_px: int | None = None,
) -> VisibilityReport:
    """Visibility of the target, pole and place over a ``grid_n`` x ``grid_n`` grid (module doc).

    ``scene`` is a headless scene with the camera to measure
    (`Scene.set_camera`); the image is ``width_px`` wide with the
    window's aspect ratio unless ``height_px`` is given. The scene is
    left with ``env`` set up and the gripper at its start.
    """
    config = scene.config
    if height_px is None:
        height_px = max(1, round(width_px * config.window_height_px / config.window_width_px))
    camera = config.camera
    scene.set_environment(env)
    bodies = scene.task_bodies()

    scene.move_robot_away(True)
    try:
        body = _body_of(scene.segmentation_image(width_px, height_px))
    finally:
        scene.move_robot_away(False)
    unoccluded = {k: int((body == b).sum()) for k, b in bodies.items()}

    alpha = camera.arm_opacity
    positions = grid_positions(grid_n)
    shares: dict[str, list[float]] = {k: [] for k in bodies}
    in_view = 0
    try:
        for x, y in positions:
            scene.move_gripper(x, y, env.start.yaw_rad)
            visible, seg = _visible_pixels(scene, bodies, alpha, width_px, height_px)
            for k in bodies:
                shares[k].append(float(visible[k].sum()) / max(unoccluded[k], 1))
            body = _body_of(seg)
            fingers = (body == scene.robot) & np.isin(_link_of(seg), FINGER_LINKS)
            uvd = project(camera, scene.gripper_points_world(), width_px, height_px)
            mu, mv = GRIPPER_MARGIN * width_px, GRIPPER_MARGIN * height_px
            inside = (
                (uvd[:, 2] > 0)
                & (uvd[:, 0] >= mu)
                & (uvd[:, 0] <= width_px - mu)
                & (uvd[:, 1] >= mv)
                & (uvd[:, 1] <= height_px - mv)
            )
            in_view += int(bool(inside.all()) and bool(fingers.any()))
    finally:
        scene.set_arm_opacity()
        scene.set_environment(env)
    aspect = config.window_width_px / config.window_height_px
    return VisibilityReport(
        environment=name,
        camera=camera,
        image_px=(width_px, height_px),
        positions=tuple(positions),
        objects={
            k: BodyVisibility(k, tuple(shares[k]), unoccluded[k])
            for k in TASK_BODIES
            if k in shares
        },
        gripper_in_view=in_view / len(positions),
        workspace_fraction=workspace_fraction(camera, config.frame, aspect),
        workspace_in_view=workspace_fraction(camera, config.frame, aspect, clipped=False),
    )


def _clip(poly: list[np.ndarray], axis: int, bound: float, keep_below: bool) -> list[np.ndarray]:
    """Sutherland-Hodgman: the part of ``poly`` on one side of a window edge."""
    out: list[np.ndarray] = []
    for i, a in enumerate(poly):
        b = poly[(i + 1) % len(poly)]
        da = (a[axis] - bound) if keep_below else (bound - a[axis])
        db = (b[axis] - bound) if keep_below else (bound - b[axis])
        if da <= 0:
            out.append(a)
        if da * db < 0:
            out.append(a + da / (da - db) * (b - a))
    return out


def workspace_fraction(
    camera: Camera, frame: TableFrame, aspect: float, *, clipped: bool = True
) -> float:
    """The share of a window of ``aspect`` (width / height) the workspace mat covers (0 to 1).

    ``clipped=False``: the share of the mat that lies inside the window instead
    (0 if a corner of it lies behind the eye).
    """
    height = 1000
    width = max(1, round(height * aspect))
    ws = TABLE_WORKSPACE
    corners = [
        (*frame.to_world(x, y), 0.001)
        for x, y in (
            (ws.x_min_m, ws.y_min_m),
            (ws.x_max_m, ws.y_min_m),
            (ws.x_max_m, ws.y_max_m),
            (ws.x_min_m, ws.y_max_m),
        )
    ]
    uvd = project(camera, corners, width, height)
    if (uvd[:, 2] <= 0).any():
        if not clipped:
            return 0.0
        # a corner behind the eye: count the mat's pixels on a fine grid of the window instead
        return _fraction_by_rays(camera, frame, width, height)
    poly = [np.asarray(row[:2], dtype=float) for row in uvd]
    whole = _area(poly)
    for axis, bound, below in (
        (0, width, True),
        (0, 0.0, False),
        (1, height, True),
        (1, 0.0, False),
    ):
        poly = _clip(poly, axis, bound, below)
        if not poly:
            return 0.0
    return _area(poly) / (width * height) if clipped else _area(poly) / whole


def _area(poly: list[np.ndarray]) -> float:
    """A polygon's area (shoelace)."""
    xs, ys = np.array([q[0] for q in poly]), np.array([q[1] for q in poly])
    return 0.5 * abs(float(np.dot(xs, np.roll(ys, -1)) - np.dot(ys, np.roll(xs, -1))))


def _fraction_by_rays(camera: Camera, frame: TableFrame, width: int, height: int) -> float:
    """The mat's share by casting a ray through a grid of pixel centres onto the table."""
    eye = camera.eye_world_m()
    ws = TABLE_WORKSPACE
    hits = 0
    us, vs = np.linspace(0, width, 97)[:-1] + width / 192, np.linspace(0, height, 61)[:-1]
    vs = vs + height / 120
    for v in vs:
        for u in us:
            d = unproject(camera, float(u), float(v), 1.0, width, height) - eye
            if d[2] >= 0:
                continue
            hit = eye + d * (0.001 - eye[2]) / d[2]
            x, y = frame.to_table(float(hit[0]), float(hit[1]))
            hits += int(ws.x_min_m <= x <= ws.x_max_m and ws.y_min_m <= y <= ws.y_max_m)
    return hits / (len(us) * len(vs))


#: the participant's camera of protocol 1.0.0 (opaque arm), which hid the task; the
#: reference the protocol's camera is measured against (benchmarks/visibility.py, tests)
PROTOCOL_1_0_CAMERA = Camera.model_validate(
    {
        "camera_distance_m": 0.9,
        "camera_yaw_deg": -90.0,
        "camera_pitch_deg": -68.0,
        "camera_target_world_m": [0.6, 0.0, 0.0],
        "arm_opacity": 1.0,
    }
)

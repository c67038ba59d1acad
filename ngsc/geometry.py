"""Workspace geometry of the study task (paper, Section VII).

The table frame: metres, origin at the workspace's near corner on the left
of someone standing behind the robot, x to their right along the near edge,
y away from the robot, z up (a right-handed frame). The
workspace is the 50 cm x 50 cm square ``[0, 0.5] x [0, 0.5]`` over the table.
The task is planar: the gripper moves in x, y at a fixed height and rotates
about z (yaw ``phi``, 0 along +x).

Everything on the table is a vertical cylinder: the objects (the target is
red, the others are the remaining goal candidates of the pick phase), the
obstacle (the blue pole) and the place position (the green marker, a flat
cylinder).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import Any, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

from ngsc.errors import InvalidEnvironmentError, InvalidParameterError
from ngsc.types import FloatArray

#: a full turn (rad)
FULL_TURN = 2.0 * math.pi


@overload
def wrap_angle(angle: float, period: float = FULL_TURN) -> float: ...
@overload
def wrap_angle(angle: FloatArray, period: float = FULL_TURN) -> FloatArray: ...
def wrap_angle(angle: float | FloatArray, period: float = FULL_TURN) -> float | FloatArray:
    """``angle`` (rad) wrapped into [-period / 2, period / 2): the one angle helper.

    ``period`` is a full turn for a heading, ``math.pi`` for the gripper's
    yaw, which its two symmetric fingers make the same as yaw + pi. Works
    on Python floats (per-step code) and on arrays alike.
    """
    half = period / 2.0
    return (angle + half) % period - half


@dataclass(frozen=True)
class Workspace:
    """The rectangle the gripper may move in, in the table frame (metres)."""

    x_min_m: float = 0.0
    x_max_m: float = 0.5
    y_min_m: float = 0.0
    y_max_m: float = 0.5

    def __post_init__(self) -> None:
        if not (self.x_max_m > self.x_min_m and self.y_max_m > self.y_min_m):
            raise InvalidParameterError(
                f"workspace must have positive size, got x [{self.x_min_m}, {self.x_max_m}]"
                f" y [{self.y_min_m}, {self.y_max_m}]"
            )

    @property
    def size_m(self) -> tuple[float, float]:
        return (self.x_max_m - self.x_min_m, self.y_max_m - self.y_min_m)

    def contains(self, points: ArrayLike, margin_m: float = 0.0) -> NDArray[np.bool_]:
        """Whether each point lies inside the workspace shrunk by ``margin_m``."""
        p = np.asarray(points, dtype=float)
        return (
            (p[..., 0] >= self.x_min_m + margin_m)
            & (p[..., 0] <= self.x_max_m - margin_m)
            & (p[..., 1] >= self.y_min_m + margin_m)
            & (p[..., 1] <= self.y_max_m - margin_m)
        )

    def clip_xy(self, x_m: float, y_m: float) -> tuple[float, float]:
        """One point moved onto the workspace, on Python floats (`clip` for arrays).

        The trial loop clips one point per control step, where numpy's
        per-call cost on a 2-vector exceeds the arithmetic.
        """
        return (
            min(max(x_m, self.x_min_m), self.x_max_m),
            min(max(y_m, self.y_min_m), self.y_max_m),
        )

    def clip(self, points: ArrayLike) -> FloatArray:
        """Points moved onto the workspace where they lie outside it."""
        p = np.array(points, dtype=float)
        p[..., 0] = np.clip(p[..., 0], self.x_min_m, self.x_max_m)
        p[..., 1] = np.clip(p[..., 1], self.y_min_m, self.y_max_m)
        return p


TABLE_WORKSPACE = Workspace()


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder standing on the table: centre (m), radius (m), height (m)."""

    x_m: float
    y_m: float
    radius_m: float
    height_m: float = 0.1

    def __post_init__(self) -> None:
        for name in ("x_m", "y_m", "radius_m", "height_m"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise InvalidEnvironmentError(f"cylinder {name} must be finite, got {value}")
        if self.radius_m <= 0:
            raise InvalidEnvironmentError(f"cylinder radius_m must be > 0, got {self.radius_m}")
        if self.height_m <= 0:
            raise InvalidEnvironmentError(f"cylinder height_m must be > 0, got {self.height_m}")

    @property
    def center(self) -> FloatArray:
        return np.array([self.x_m, self.y_m])


def signed_distance(points: ArrayLike, cylinder: Cylinder) -> FloatArray:
    """Signed distance (m) from each point to the cylinder's surface in the plane.

    Negative inside the cylinder. ``points`` has shape (..., 2); the result (...).
    """
    p = np.asarray(points, dtype=float)
    d = np.hypot(p[..., 0] - cylinder.x_m, p[..., 1] - cylinder.y_m) - cylinder.radius_m
    return np.asarray(d, dtype=float)


def signed_distance_xy(x_m: float, y_m: float, cylinder: Cylinder) -> float:
    """`signed_distance` of one point ``(x_m, y_m)``, as a Python float.

    For code that needs one point per control step, where numpy's per-call
    cost on a 2-vector exceeds the arithmetic. The value is `signed_distance`'s
    bit for bit: the same differences and numpy's ``hypot`` (``math.hypot``
    rounds differently in the last bit for some inputs).
    """
    return float(np.hypot(x_m - cylinder.x_m, y_m - cylinder.y_m)) - cylinder.radius_m


def signed_distance_gradient(points: ArrayLike, cylinder: Cylinder) -> FloatArray:
    """Gradient of `signed_distance`: the unit outward normal, shape (..., 2).

    At the centre itself, where the normal is undefined, it is +x so the
    result is always a unit vector.
    """
    p = np.asarray(points, dtype=float)
    d = p - cylinder.center
    norm = np.hypot(d[..., 0], d[..., 1])[..., None]
    safe = norm > 1e-12
    return np.where(safe, d / np.where(safe, norm, 1.0), np.array([1.0, 0.0]))


@dataclass(frozen=True)
class Pose:
    """A planar gripper pose: position (m) in the table frame and yaw (rad)."""

    x_m: float
    y_m: float
    yaw_rad: float

    def __post_init__(self) -> None:
        for name in ("x_m", "y_m", "yaw_rad"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise InvalidEnvironmentError(f"pose {name} must be finite, got {value}")

    @property
    def position(self) -> FloatArray:
        return np.array([self.x_m, self.y_m])

    def as_array(self) -> FloatArray:
        return np.array([self.x_m, self.y_m, self.yaw_rad])


@dataclass(frozen=True)
class EnvironmentRules:
    """What makes an environment valid; all distances in metres."""

    workspace: Workspace = TABLE_WORKSPACE
    #: free space between the surfaces of any two cylinders
    min_gap_m: float = 0.03
    #: every cylinder lies this far inside the workspace border
    border_margin_m: float = 0.02
    #: the start position keeps this distance from every cylinder surface
    start_clearance_m: float = 0.04
    #: the gripper centre keeps this distance from the obstacle surface when
    #: the reachability check looks for a free path
    gripper_clearance_m: float = 0.015
    #: cell size of the reachability grid
    grid_step_m: float = 0.005

    def __post_init__(self) -> None:
        for name in (
            "min_gap_m",
            "border_margin_m",
            "start_clearance_m",
            "gripper_clearance_m",
        ):
            if getattr(self, name) < 0:
                raise InvalidParameterError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.grid_step_m <= 0:
            raise InvalidParameterError(f"grid_step_m must be > 0, got {self.grid_step_m}")


@dataclass(frozen=True)
class Environment:
    """One task configuration: objects, the target among them, obstacle, place, start.

    Construction checks it against ``rules`` (see `validate_environment`), so
    an `Environment` that exists is valid.
    """

    name: str
    objects: tuple[Cylinder, ...]
    target_index: int
    obstacle: Cylinder
    place: Cylinder
    start: Pose
    rules: EnvironmentRules = field(default=EnvironmentRules(), compare=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "objects", tuple(self.objects))
        validate_environment(self)

    @property
    def target(self) -> Cylinder:
        return self.objects[self.target_index]

    def object_positions(self) -> FloatArray:
        """Centres of the objects, shape (n_objects, 2): the pick-phase goals."""
        return np.array([[o.x_m, o.y_m] for o in self.objects], dtype=float)

    def cylinders(self) -> dict[str, Cylinder]:
        """Every cylinder by a readable label (``object 0`` ..., ``obstacle``, ``place``)."""
        named = {f"object {i}": o for i, o in enumerate(self.objects)}
        named["obstacle"] = self.obstacle
        named["place"] = self.place
        return named

    def with_start(self, start: Pose) -> Environment:
        """The same environment with another start pose (validated again)."""
        return replace(self, start=start)


def validate_environment(env: Environment) -> None:
    """Raise `InvalidEnvironmentError` naming the first rule ``env`` breaks.

    Rules: at least one object and a target index among them; every cylinder
    inside the workspace by the border margin; no two cylinders closer than
    the minimum gap (so none overlap); the start inside the workspace and
    clear of every cylinder; and every object and the place reachable from
    the start by a gripper that keeps its clearance from the obstacle.
    """
    rules = env.rules
    if len(env.objects) == 0:
        raise InvalidEnvironmentError(f"environment {env.name!r} has no objects")
    if not 0 <= env.target_index < len(env.objects):
        raise InvalidEnvironmentError(
            f"environment {env.name!r}: target_index must be in [0, {len(env.objects) - 1}],"
            f" got {env.target_index}"
        )
    named = env.cylinders()
    ws = rules.workspace
    for label, c in named.items():
        inside = (
            c.x_m - c.radius_m >= ws.x_min_m + rules.border_margin_m - 1e-12
            and c.x_m + c.radius_m <= ws.x_max_m - rules.border_margin_m + 1e-12
            and c.y_m - c.radius_m >= ws.y_min_m + rules.border_margin_m - 1e-12
            and c.y_m + c.radius_m <= ws.y_max_m - rules.border_margin_m + 1e-12
        )
        if not inside:
            raise InvalidEnvironmentError(
                f"environment {env.name!r}: {label} at ({c.x_m:.3f}, {c.y_m:.3f}) m with radius"
                f" {c.radius_m:.3f} m is not {rules.border_margin_m:.3f} m inside the workspace"
            )
    labels = list(named)
    for i, a in enumerate(labels):
        for b in labels[i + 1 :]:
            ca, cb = named[a], named[b]
            gap = math.hypot(ca.x_m - cb.x_m, ca.y_m - cb.y_m) - ca.radius_m - cb.radius_m
            if gap < rules.min_gap_m - 1e-12:
                what = "overlap" if gap < 0 else "are too close"
                raise InvalidEnvironmentError(
                    f"environment {env.name!r}: {a} and {b} {what} (gap {gap * 100:.1f} cm,"
                    f" minimum {rules.min_gap_m * 100:.1f} cm)"
                )
    start = env.start.position
    if not bool(ws.contains(start)):
        raise InvalidEnvironmentError(
            f"environment {env.name!r}: start ({start[0]:.3f}, {start[1]:.3f}) m is outside"
            " the workspace"
        )
    for label, c in named.items():
        d = float(signed_distance(start, c))
        if d < rules.start_clearance_m - 1e-12:
            raise InvalidEnvironmentError(
                f"environment {env.name!r}: start is {d * 100:.1f} cm from {label}"
                f" (minimum {rules.start_clearance_m * 100:.1f} cm)"
            )
    _check_reachable(env)


def _check_reachable(env: Environment) -> None:
    """Raise unless a free path joins the start to every object and to the place."""
    rules = env.rules
    ws = rules.workspace
    xs = np.arange(ws.x_min_m, ws.x_max_m + 1e-9, rules.grid_step_m)
    ys = np.arange(ws.y_min_m, ws.y_max_m + 1e-9, rules.grid_step_m)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    cells = np.stack([gx, gy], axis=-1)
    free = signed_distance(cells, env.obstacle) >= rules.gripper_clearance_m
    labels, _ = ndimage.label(free)

    def component(p: FloatArray) -> int:
        i = int(np.clip(round((p[0] - ws.x_min_m) / rules.grid_step_m), 0, len(xs) - 1))
        j = int(np.clip(round((p[1] - ws.y_min_m) / rules.grid_step_m), 0, len(ys) - 1))
        return int(labels[i, j])

    start_component = component(env.start.position)
    if start_component == 0:
        raise InvalidEnvironmentError(f"environment {env.name!r}: start is not in free space")
    for label, c in env.cylinders().items():
        if label == "obstacle":
            continue
        if component(c.center) != start_component:
            raise InvalidEnvironmentError(
                f"environment {env.name!r}: {label} cannot be reached from the start"
            )


# Sizes of the study's cylinders (m). The paper gives none; these match a
# soda-can-sized object, a broom-handle pole and a coaster-sized marker, so
# that 50 cm x 50 cm holds three objects, the pole and the marker with room
# to steer between them.
OBJECT_RADIUS_M = 0.02
OBJECT_HEIGHT_M = 0.10
OBSTACLE_RADIUS_M = 0.025
OBSTACLE_HEIGHT_M = 0.30
PLACE_RADIUS_M = 0.03
PLACE_HEIGHT_M = 0.002


def make_object(x_m: float, y_m: float) -> Cylinder:
    return Cylinder(x_m, y_m, OBJECT_RADIUS_M, OBJECT_HEIGHT_M)


def make_obstacle(x_m: float, y_m: float) -> Cylinder:
    return Cylinder(x_m, y_m, OBSTACLE_RADIUS_M, OBSTACLE_HEIGHT_M)


def make_place(x_m: float, y_m: float) -> Cylinder:
    return Cylinder(x_m, y_m, PLACE_RADIUS_M, PLACE_HEIGHT_M)


@dataclass(frozen=True)
class SamplerParams:
    """Ranges for `sample_environment`."""

    min_objects: int = 1
    max_objects: int = 3
    max_tries: int = 10_000
    rules: EnvironmentRules = EnvironmentRules()

    def __post_init__(self) -> None:
        if not 1 <= self.min_objects <= self.max_objects:
            raise InvalidParameterError(
                f"need 1 <= min_objects <= max_objects, got {self.min_objects}, {self.max_objects}"
            )
        if self.max_tries < 1:
            raise InvalidParameterError(f"max_tries must be >= 1, got {self.max_tries}")


def sample_environment(
    rng: np.random.Generator, params: SamplerParams = SamplerParams(), name: str = "random"
) -> Environment:
    """A random valid environment, drawn by rejection from ``rng``.

    Positions are uniform over the part of the workspace each cylinder may
    occupy; the obstacle is drawn from the central 60 % so that it stands
    between things more often than at the edge. Raises
    `InvalidEnvironmentError` if ``max_tries`` draws are all invalid.
    """
    rules = params.rules
    ws = rules.workspace
    lo = np.array([ws.x_min_m, ws.y_min_m])
    hi = np.array([ws.x_max_m, ws.y_max_m])

    def uniform(radius: float, shrink: float = 0.0) -> tuple[float, float]:
        m = rules.border_margin_m + radius
        span = hi - lo - 2 * m
        a = lo + m + shrink * span / 2
        b = hi - m - shrink * span / 2
        p = rng.uniform(a, b)
        return float(p[0]), float(p[1])

    last_error: InvalidEnvironmentError | None = None
    for _ in range(params.max_tries):
        n_objects = int(rng.integers(params.min_objects, params.max_objects + 1))
        obstacle = make_obstacle(*uniform(OBSTACLE_RADIUS_M, shrink=0.4))
        objects = tuple(make_object(*uniform(OBJECT_RADIUS_M)) for _ in range(n_objects))
        place = make_place(*uniform(PLACE_RADIUS_M))
        start_xy = uniform(0.0)
        start = Pose(start_xy[0], start_xy[1], float(rng.uniform(-math.pi, math.pi)))
        target = int(rng.integers(0, n_objects))
        try:
            return Environment(name, objects, target, obstacle, place, start, rules)
        except InvalidEnvironmentError as e:
            last_error = e
    raise InvalidEnvironmentError(
        f"no valid environment in {params.max_tries} draws; last problem: {last_error}"
    )


def _study_environments() -> Mapping[str, Environment]:
    # The paper shows its environments only as pictures (Fig. 8) and gives no
    # coordinates. These four keep what the paper describes: the robot starts
    # at the near edge, the pole stands between the target and the place so
    # the transport has to go around it, the distractor objects sit in other
    # directions, and in E2 the target and a distractor stand close together
    # (the paper's second column, where LB assisted toward the wrong goal).
    start = Pose(0.25, 0.05, math.pi / 2)
    envs = [
        Environment(
            "E1",
            (make_object(0.12, 0.40), make_object(0.38, 0.40)),
            0,
            make_obstacle(0.25, 0.25),
            make_place(0.40, 0.12),
            start,
        ),
        Environment(
            "E2",
            (make_object(0.20, 0.42), make_object(0.30, 0.42)),
            1,
            make_obstacle(0.20, 0.24),
            make_place(0.08, 0.10),
            start,
        ),
        Environment(
            "E3",
            (make_object(0.42, 0.30), make_object(0.10, 0.34), make_object(0.26, 0.44)),
            0,
            make_obstacle(0.27, 0.20),
            make_place(0.10, 0.12),
            start,
        ),
        Environment(
            "E4",
            (make_object(0.09, 0.22), make_object(0.25, 0.43), make_object(0.42, 0.26)),
            0,
            make_obstacle(0.24, 0.27),
            make_place(0.40, 0.42),
            start,
        ),
    ]
    return MappingProxyType({e.name: e for e in envs})


#: The four environments of the user study, by name; protocols refer to these names.
STUDY_ENVIRONMENTS: Mapping[str, Environment] = _study_environments()


def environment_spec(env: Environment) -> dict[str, Any]:
    """``env``'s geometry as plain JSON-ready values (what a study database stores for it)."""

    def cyl(c: Cylinder) -> dict[str, float]:
        return {"x_m": c.x_m, "y_m": c.y_m, "radius_m": c.radius_m, "height_m": c.height_m}

    return {
        "objects": [cyl(o) for o in env.objects],
        "target_index": env.target_index,
        "obstacle": cyl(env.obstacle),
        "place": cyl(env.place),
        "start": {"x_m": env.start.x_m, "y_m": env.start.y_m, "yaw_rad": env.start.yaw_rad},
    }

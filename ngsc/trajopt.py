"""Demonstrations for the learned policy: a Gauss-Newton trajectory optimizer (Section VI-A).

A trajectory is T + 1 planar waypoints ``x_0 .. x_T``, T chosen so that
segments are about ``segment_m`` long (the spacing of the approach); ``x_0``
is the start and is fixed, the others are the variables of a nonlinear
least-squares problem solved by `scipy.optimize.least_squares`
(``method="lm"``, MINPACK's Levenberg-Marquardt: Gauss-Newton with damping)
with the analytic Jacobian of these residuals:

- **smoothness**: ``w_length (x_{t+1} - x_t)`` (short, evenly spaced) and
  ``w_accel (x_{t+1} - 2 x_t + x_{t-1})`` (no kinks);
- **obstacle**: ``w_obstacle max(0, clearance - sd(x_t))`` with ``sd`` the
  signed distance to the obstacle surface;
- **workspace**: ``w_workspace max(0, margin - (distance to the border))``;
- **goal**: ``w_goal (x_T - p_goal)``;
- **approach** (pick phase only): the gripper reaches the object along its
  fingers' direction ``u(theta) = [cos theta, sin theta]`` through the
  approach point ``p_approach = p_goal - approach_distance u(theta)``: the
  last ``approach_steps`` waypoints lie evenly on the segment from
  ``p_approach`` to ``p_goal``, ``w_approach (x_{T-K+j} - p_approach - (j/K)
  (p_goal - p_approach))``. The approach direction ``theta`` is a variable
  too, so the optimizer chooses where to come from.

The place phase has the same terms without the approach.

Decisions the paper leaves open, and why:

- **Which way around the obstacle.** The problem has two local optima when
  the pole stands between start and goal. The initial path bends around
  the pole on the side away from it: opposite to where the obstacle centre
  lies relative to the line from the start to the goal (left on an exact
  tie); the other side is tried only if that solution fails the acceptance
  rule. The choice is then a function of the state that the network can
  read (its input features hold the same sine, see `ngsc.network`), and it
  stays the same along the trajectory (going around, the line to the goal
  moves further from the pole). Demonstrations that chose the cheaper side
  instead, or sides at random, switch sides along a boundary the network
  cannot place sharply, and regress to a field that points at the pole
  there: with the cheaper-side rule 17 % of autonomous rollouts collided.
- **Rotation target.** Pick phase: the approach direction, so the fingers
  are aligned when the gripper arrives. Place phase: the direction of the
  final segment, by the same rule, because the policy state carries no
  phase and one network serves both phases.
- **What is kept.** A demonstration is kept when it ends within
  ``goal_tolerance_m`` of the goal, keeps ``accept_clearance_m`` from the
  obstacle (or, starting closer, never gets closer than its start) and
  stays inside the workspace; `Demonstration.accepted` says
  whether it was, and the generator counts the rejected ones.
- **Number of waypoints.** T follows the length of the initial path, so
  the segments are about as long as those of the approach. With a fixed T,
  a short pick trajectory had to fit many short segments before the
  approach's long ones, and the acceleration term made it back away from
  the object to take a run-up: 3 % of the training labels pointed away
  from the goal.
- **Other objects** are not obstacles: the policy state knows only the
  obstacle and the goal (Section VI-A), so the demonstrations ignore them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from ngsc.errors import InvalidParameterError
from ngsc.geometry import (
    TABLE_WORKSPACE,
    Cylinder,
    Environment,
    SamplerParams,
    Workspace,
    sample_environment,
    signed_distance,
)
from ngsc.types import FloatArray


@dataclass(frozen=True)
class TrajOptParams:
    """Weights and shape of the trajectory optimizer; distances in metres."""

    #: segment length the number of segments T is chosen for (T + 1 waypoints):
    #: T = ceil(initial path length / segment_m), within [min_segments, max_segments]
    segment_m: float = 0.012
    min_segments: int = 8
    max_segments: int = 80
    w_length: float = 1.0
    w_accel: float = 4.0
    w_obstacle: float = 60.0
    w_workspace: float = 60.0
    w_goal: float = 100.0
    w_approach: float = 30.0
    #: distance from the obstacle surface below which the obstacle term acts
    clearance_m: float = 0.05
    #: distance from the workspace border below which the workspace term acts
    workspace_margin_m: float = 0.015
    #: distance from the approach point to the object centre
    approach_distance_m: float = 0.06
    #: segments on the straight approach (K)
    approach_steps: int = 5
    #: acceptance: end within this of the goal ...
    goal_tolerance_m: float = 0.005
    #: ... and never closer than this to the obstacle surface
    accept_clearance_m: float = 0.03
    max_nfev: int = 200
    #: relative tolerance on the cost and the step (``ftol = xtol = gtol``)
    tolerance: float = 1e-6

    def __post_init__(self) -> None:
        if not 4 <= self.min_segments <= self.max_segments:
            raise InvalidParameterError(
                "need 4 <= min_segments <= max_segments, got"
                f" {self.min_segments}, {self.max_segments}"
            )
        if not 1 <= self.approach_steps < self.min_segments:
            raise InvalidParameterError(
                f"approach_steps must be in [1, min_segments), got {self.approach_steps}"
            )
        for name in (
            "w_length",
            "w_accel",
            "w_obstacle",
            "w_workspace",
            "w_goal",
            "w_approach",
            "clearance_m",
            "approach_distance_m",
            "goal_tolerance_m",
            "tolerance",
            "segment_m",
        ):
            if not getattr(self, name) > 0:
                raise InvalidParameterError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.workspace_margin_m < 0 or self.accept_clearance_m < 0:
            raise InvalidParameterError(
                "workspace_margin_m and accept_clearance_m must be >= 0, got"
                f" {self.workspace_margin_m}, {self.accept_clearance_m}"
            )
        if self.max_nfev < 1:
            raise InvalidParameterError(f"max_nfev must be >= 1, got {self.max_nfev}")


@dataclass(frozen=True)
class Demonstration:
    """One optimized trajectory toward one goal."""

    #: waypoints (T + 1, 2), ``waypoints[0]`` the start, ``waypoints[-1]`` near the goal
    waypoints: FloatArray
    goal: FloatArray
    obstacle: FloatArray
    #: ``"pick"`` (with an approach) or ``"place"``
    phase: str
    #: the rotation target ``[cos, sin]`` of every state of the trajectory
    rotation: FloatArray
    #: the approach point (pick), or the start of the final segment by the same rule (place)
    approach: FloatArray
    #: the least-squares cost 0.5 |r|^2 at the solution
    cost: float
    #: whether the demonstration met the acceptance rule (module docstring)
    accepted: bool

    def velocities(self) -> FloatArray:
        """Unit velocity directions (T, 2) from each waypoint to the next."""
        d = np.diff(self.waypoints, axis=0)
        n = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
        out: FloatArray = d / n[:, None]
        return out


class _Problem:
    """Residuals and Jacobian of one trajectory optimization (module docstring)."""

    def __init__(
        self,
        start: FloatArray,
        goal: FloatArray,
        obstacle: Cylinder,
        pick: bool,
        params: TrajOptParams,
        workspace: Workspace,
        n_segments: int,
    ) -> None:
        self.start = start
        self.goal = goal
        self.obstacle = obstacle
        self.pick = pick
        self.p = params
        self.ws = workspace
        t = n_segments
        self.n_pts = t  # variable waypoints x_1 .. x_T
        self.n_vars = 2 * t + (1 if pick else 0)
        # The linear residuals (length, acceleration, goal, approach without
        # its theta part) are a constant matrix over the stacked points
        # X = [x_0, x_1, ..., x_T]; build it once.
        rows: list[FloatArray] = []
        eye = np.eye(t + 1)
        for i in range(t):
            rows.append(params.w_length * (eye[i + 1] - eye[i]))
        for i in range(1, t):
            rows.append(params.w_accel * (eye[i + 1] - 2 * eye[i] + eye[i - 1]))
        rows.append(params.w_goal * eye[t])
        k = params.approach_steps
        if pick:
            for j in range(k):
                rows.append(params.w_approach * eye[t - k + j])
        self.lin = np.array(rows)  # (R_lin, T + 1), applied to x and y alike
        offsets = [np.zeros(2) for _ in range(2 * t - 1)]
        offsets.append(-params.w_goal * goal)
        if pick:
            for _ in range(k):
                offsets.append(-params.w_approach * goal)
        self.lin_offset = np.array(offsets)  # (R_lin, 2)
        self.approach_frac = (1.0 - np.arange(k) / k) if pick else np.zeros(0)

    def points(self, z: FloatArray) -> FloatArray:
        pts = np.empty((self.n_pts + 1, 2))
        pts[0] = self.start
        pts[1:] = z[: 2 * self.n_pts].reshape(-1, 2)
        return pts

    def residuals(self, z: FloatArray) -> FloatArray:
        prm = self.p
        pts = self.points(z)
        lin = self.lin @ pts + self.lin_offset
        if self.pick:
            theta = z[-1]
            u = np.array([math.cos(theta), math.sin(theta)])
            k = prm.approach_steps
            lin[-k:] += (
                prm.w_approach * prm.approach_distance_m * self.approach_frac[:, None] * u[None, :]
            )
        x = pts[1:]
        sd = signed_distance(x, self.obstacle)
        obstacle = prm.w_obstacle * np.maximum(0.0, prm.clearance_m - sd)
        ws = self.ws
        m = prm.workspace_margin_m
        border = np.stack(
            [
                x[:, 0] - ws.x_min_m,
                ws.x_max_m - x[:, 0],
                x[:, 1] - ws.y_min_m,
                ws.y_max_m - x[:, 1],
            ],
            axis=1,
        )
        workspace = prm.w_workspace * np.maximum(0.0, m - border)
        return np.concatenate([lin.ravel(), obstacle, workspace.ravel()])

    def jacobian(self, z: FloatArray) -> FloatArray:
        prm = self.p
        n = self.n_pts
        pts = self.points(z)
        r_lin = self.lin.shape[0]
        jac = np.zeros((2 * r_lin + n + 4 * n, self.n_vars))
        # lin residual row r, coordinate c depends on point i (>= 1) coordinate c.
        a = self.lin[:, 1:]  # (R_lin, T)
        jac[0 : 2 * r_lin : 2, 0 : 2 * n : 2] = a
        jac[1 : 2 * r_lin : 2, 1 : 2 * n : 2] = a
        if self.pick:
            theta = z[-1]
            du = np.array([-math.sin(theta), math.cos(theta)])
            k = prm.approach_steps
            block = prm.w_approach * prm.approach_distance_m * self.approach_frac[:, None] * du
            jac[2 * (r_lin - k) : 2 * r_lin, -1] = block.ravel()
        x = pts[1:]
        offset = x - self.obstacle.center
        rho = np.maximum(np.hypot(offset[:, 0], offset[:, 1]), 1e-12)
        normal = offset / rho[:, None]
        active = (rho - self.obstacle.radius_m) < prm.clearance_m
        base = 2 * r_lin
        idx = np.arange(n)
        jac[base + idx, 2 * idx] = np.where(active, -prm.w_obstacle * normal[:, 0], 0.0)
        jac[base + idx, 2 * idx + 1] = np.where(active, -prm.w_obstacle * normal[:, 1], 0.0)
        base += n
        ws = self.ws
        m = prm.workspace_margin_m
        border = [
            (x[:, 0] - ws.x_min_m, 0, -1.0),
            (ws.x_max_m - x[:, 0], 0, 1.0),
            (x[:, 1] - ws.y_min_m, 1, -1.0),
            (ws.y_max_m - x[:, 1], 1, 1.0),
        ]
        for side, (dist, coord, sign) in enumerate(border):
            rows = base + 4 * idx + side
            jac[rows, 2 * idx + coord] = np.where(dist < m, sign * prm.w_workspace, 0.0)
        return jac


def _initial_path(
    start: FloatArray,
    goal: FloatArray,
    obstacle: Cylinder,
    side: float,
    params: TrajOptParams,
    n_segments: int | None = None,
) -> FloatArray:
    """T + 1 points along start -> (around the obstacle on ``side``) -> goal."""
    d = goal - start
    length = max(float(np.hypot(*d)), 1e-9)
    e = d / length
    perp = np.array([-e[1], e[0]])
    if side == 0.0:
        corners = [start, goal]
    else:
        # project the obstacle onto the straight line and step out to one side
        along = float(np.clip((obstacle.center - start) @ e, 0.0, length))
        foot = start + along * e
        via = foot + side * perp * (obstacle.radius_m + params.clearance_m + 0.02)
        via = obstacle.center + (via - obstacle.center)
        if float(signed_distance(via, obstacle)) < params.clearance_m:
            via = obstacle.center + side * perp * (obstacle.radius_m + params.clearance_m + 0.02)
        corners = [start, via, goal]
    poly = np.array(corners)
    seg = np.hypot(*np.diff(poly, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if n_segments is None:
        n_segments = int(
            np.clip(math.ceil(cum[-1] / params.segment_m), params.min_segments, params.max_segments)
        )
    s = np.linspace(0.0, cum[-1], n_segments + 1)
    return np.stack([np.interp(s, cum, poly[:, 0]), np.interp(s, cum, poly[:, 1])], axis=1)


def _acceptable(
    pts: FloatArray,
    start: FloatArray,
    goal: FloatArray,
    obstacle: Cylinder,
    params: TrajOptParams,
    workspace: Workspace,
) -> bool:
    """The acceptance rule of the module docstring."""
    clearance = min(params.accept_clearance_m, float(signed_distance(start, obstacle)) - 1e-3)
    return bool(
        np.hypot(*(pts[-1] - goal)) <= params.goal_tolerance_m
        and np.min(signed_distance(pts, obstacle)) >= clearance
        and np.all(workspace.contains(pts))
    )


def optimize_trajectory(
    start: FloatArray,
    goal: FloatArray,
    obstacle: Cylinder,
    phase: str,
    params: TrajOptParams = TrajOptParams(),
    workspace: Workspace = TABLE_WORKSPACE,
) -> Demonstration:
    """The optimized trajectory from ``start`` to ``goal`` (module docstring).

    ``phase`` is ``"pick"`` (with the approach terms) or ``"place"``.
    """
    if phase not in ("pick", "place"):
        raise InvalidParameterError(f"phase must be 'pick' or 'place', got {phase!r}")
    start = np.asarray(start, dtype=float)
    goal = np.asarray(goal, dtype=float)
    pick = phase == "pick"
    straight = _initial_path(start, goal, obstacle, 0.0, params)
    blocked = bool(np.min(signed_distance(straight, obstacle)) < params.clearance_m)
    # Pass the pole on the side away from it: the side opposite to where the
    # obstacle centre lies relative to the line start -> goal (left on a tie).
    e = goal - start
    o = obstacle.center - start
    side = -1.0 if e[0] * o[1] - e[1] * o[0] > 0.0 else 1.0
    sides = (side, -side) if blocked else (0.0,)
    best: tuple[float, FloatArray, FloatArray] | None = None
    for s in sides:
        path = _initial_path(start, goal, obstacle, s, params)
        problem = _Problem(start, goal, obstacle, pick, params, workspace, path.shape[0] - 1)
        z0 = path[1:].ravel()
        if pick:
            k = params.approach_steps
            d = goal - path[-1 - k]
            z0 = np.append(z0, math.atan2(d[1], d[0]))
        sol = least_squares(
            problem.residuals,
            z0,
            jac=problem.jacobian,
            method="lm",
            max_nfev=params.max_nfev,
            xtol=params.tolerance,
            ftol=params.tolerance,
            gtol=params.tolerance,
        )
        z = np.asarray(sol.x, dtype=float)
        best = (float(sol.cost), problem.points(z), z)
        if _acceptable(problem.points(z), start, goal, obstacle, params, workspace):
            break  # the other side only when this one fails
    assert best is not None
    cost, pts, z = best
    k = params.approach_steps
    if pick:
        theta = float(z[-1])
        rotation = np.array([math.cos(theta), math.sin(theta)])
        approach = goal - params.approach_distance_m * rotation
    else:
        d = goal - pts[-1 - k]
        rotation = d / max(float(np.hypot(*d)), 1e-12)
        approach = pts[-1 - k].copy()
    accepted = _acceptable(pts, start, goal, obstacle, params, workspace)
    return Demonstration(pts, goal, obstacle.center, phase, rotation, approach, cost, accepted)


@dataclass(frozen=True)
class DemoParams:
    """What `generate_demonstrations` draws per environment."""

    #: extra pick demonstrations per environment from random start positions
    extra_pick_starts: int = 2
    #: extra place demonstrations per environment from random start positions
    extra_place_starts: int = 2
    #: random starts keep this distance from the obstacle surface; closer
    #: than the optimizer's clearance on purpose, so the network learns to
    #: leave the pole from where a deviation or a user has put the gripper
    start_clearance_m: float = 0.012
    sampler: SamplerParams = SamplerParams()
    trajopt: TrajOptParams = TrajOptParams()

    def __post_init__(self) -> None:
        if self.extra_pick_starts < 0 or self.extra_place_starts < 0:
            raise InvalidParameterError(
                "extra_pick_starts and extra_place_starts must be >= 0, got"
                f" {self.extra_pick_starts}, {self.extra_place_starts}"
            )


def _random_start(
    rng: np.random.Generator, obstacle: Cylinder, clearance_m: float, workspace: Workspace
) -> FloatArray:
    while True:
        p = rng.uniform(
            [workspace.x_min_m, workspace.y_min_m], [workspace.x_max_m, workspace.y_max_m]
        )
        if float(signed_distance(p, obstacle)) >= clearance_m:
            return np.asarray(p, dtype=float)


def environment_demonstrations(
    env: Environment, rng: np.random.Generator, params: DemoParams = DemoParams()
) -> list[Demonstration]:
    """Pick-and-place demonstrations in one environment.

    Pick: from the start to every object, and from ``extra_pick_starts``
    random positions to the target. Place: from the target object to the
    place, and from ``extra_place_starts`` random positions to the place.
    """
    ws = env.rules.workspace
    tp = params.trajopt
    demos = []
    start = env.start.position
    for obj in env.objects:
        demos.append(optimize_trajectory(start, obj.center, env.obstacle, "pick", tp, ws))
    for _ in range(params.extra_pick_starts):
        s = _random_start(rng, env.obstacle, params.start_clearance_m, ws)
        demos.append(optimize_trajectory(s, env.target.center, env.obstacle, "pick", tp, ws))
    place = env.place.center
    demos.append(optimize_trajectory(env.target.center, place, env.obstacle, "place", tp, ws))
    for _ in range(params.extra_place_starts):
        s = _random_start(rng, env.obstacle, params.start_clearance_m, ws)
        demos.append(optimize_trajectory(s, place, env.obstacle, "place", tp, ws))
    return demos


def _environment_job(
    args: tuple[int, int, DemoParams],
) -> tuple[Environment, list[Demonstration]]:
    seed, i, params = args
    rng = np.random.default_rng([seed, i])
    env = sample_environment(rng, params.sampler, name=f"train-{seed}-{i}")
    return env, environment_demonstrations(env, rng, params)


def generate_demonstrations(
    n_environments: int,
    seed: int,
    params: DemoParams = DemoParams(),
    progress: Callable[[int], None] | None = None,
    workers: int = 1,
) -> tuple[list[Environment], list[Demonstration], int]:
    """``(environments, accepted demonstrations, number rejected)`` from ``seed``.

    Deterministic: environment ``i`` and its random starts come from a
    generator seeded by ``(seed, i)``, so the data depend neither on how
    many environments were asked for nor on ``workers`` (processes; results
    are gathered in environment order). ``progress(1)`` is called after each
    environment (a progress bar hooks in there).
    """
    if n_environments < 1:
        raise InvalidParameterError(f"n_environments must be >= 1, got {n_environments}")
    if seed < 0:
        raise InvalidParameterError(f"seed must be >= 0, got {seed}")
    if workers < 1:
        raise InvalidParameterError(f"workers must be >= 1, got {workers}")
    jobs = [(seed, i, params) for i in range(n_environments)]
    envs: list[Environment] = []
    demos: list[Demonstration] = []
    rejected = 0

    def collect(results: Iterable[tuple[Environment, list[Demonstration]]]) -> None:
        nonlocal rejected
        for env, env_demos in results:
            envs.append(env)
            for demo in env_demos:
                if demo.accepted:
                    demos.append(demo)
                else:
                    rejected += 1
            if progress is not None:
                progress(1)

    if workers == 1:
        collect(map(_environment_job, jobs))
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            collect(pool.map(_environment_job, jobs, chunksize=8))
    return envs, demos, rejected

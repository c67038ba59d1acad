"""MaxEnt inverse optimal control on a workspace grid (Ziebart et al. 2008; Section VI-A).

The workspace is an ``n x n`` grid of cells; a move goes to one of the 8
neighbours and costs ``len(a) * w . f(s')``: the move length in cells (1 or
sqrt 2) times the cost of the cell entered, a weighted sum of features of
the environment (`cell_features`):

- ``1``, a constant cost per cell travelled (path length);
- ``exp(-d / 2 cm)`` and ``exp(-d / 6 cm)`` with ``d >= 0`` the distance to
  the obstacle surface (0 inside): a near and a wide proximity to the pole;
- ``exp(-b / 2 cm)`` with ``b`` the distance to the workspace border.

**Soft value iteration** gives the state log partition function
``V(s) = log sum_{paths s -> g} exp(-cost(path))``, with ``V(g) = 0`` at the
goal cell: ``V(s) = logsumexp_a(-c(s, a) + V(s'))`` iterated to its fixed
point. ``-V(s)`` is the soft cost-to-go. The sum over paths of every length
is finite only if leaving a cell costs more than ``log 8`` (8 moves), so the
constant weight is kept at or above `IOCParams.min_constant_weight`.

The MaxEnt policy is ``pi(a | s) = exp(-c(s, a) + V(s') - V(s))`` and a
demonstration's log-likelihood is ``-cost(path) - V(start)`` (``exp V`` is
the partition function that normalises ``exp(-cost)``). Its gradient in
``w`` is ``E_pi[f] - f_demo``: the weights are learned by gradient ascent on
the mean log-likelihood, i.e. by matching the expected feature counts of the
policy (from its state visitation frequencies) to the demonstrations'.

All environments of a batch are processed together as (B, n, n) arrays.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ngsc.errors import InvalidParameterError
from ngsc.geometry import TABLE_WORKSPACE, Workspace
from ngsc.types import FloatArray

IntArray = NDArray[np.int64]

#: the 8 moves (di, dj) and their lengths in cells
MOVES = np.array([[1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [1, -1], [-1, 1], [-1, -1]])
MOVE_LENGTHS = np.hypot(MOVES[:, 0], MOVES[:, 1])
N_FEATURES = 4
FEATURE_NAMES = ("constant", "obstacle_2cm", "obstacle_6cm", "border_2cm")


@dataclass(frozen=True)
class IOCParams:
    """Grid and learning parameters of the MaxEnt IOC."""

    #: cells per side of the square grid over the workspace
    grid_size: int = 32
    #: obstacle radius the features assume (m); the policy state carries no radius
    obstacle_radius_m: float = 0.025
    #: soft value iteration stops when V changes less than this, or after max_iterations
    value_tolerance: float = 1e-6
    max_iterations: int = 400
    #: steps of the forward pass that accumulates state visitation frequencies
    horizon_steps: int = 200
    learning_rate: float = 2.0
    epochs: int = 15
    #: lower bound of the constant weight, > log 8 so the partition function is finite
    min_constant_weight: float = 2.2
    initial_weights: tuple[float, ...] = (3.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.grid_size < 4:
            raise InvalidParameterError(f"grid_size must be >= 4, got {self.grid_size}")
        if self.min_constant_weight <= math.log(8.0):
            raise InvalidParameterError(
                f"min_constant_weight must be > log 8 = {math.log(8.0):.3f},"
                f" got {self.min_constant_weight}"
            )
        if len(self.initial_weights) != N_FEATURES:
            raise InvalidParameterError(
                f"initial_weights must have {N_FEATURES} values, got {len(self.initial_weights)}"
            )
        for name in ("learning_rate", "value_tolerance", "obstacle_radius_m"):
            if not getattr(self, name) > 0:
                raise InvalidParameterError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("max_iterations", "horizon_steps", "epochs"):
            if getattr(self, name) < 1:
                raise InvalidParameterError(f"{name} must be >= 1, got {getattr(self, name)}")


def cell_centres(params: IOCParams, workspace: Workspace = TABLE_WORKSPACE) -> FloatArray:
    """Centres of the grid cells (n, n, 2), indexed ``[i, j]`` with i along x."""
    n = params.grid_size
    sx, sy = workspace.size_m
    xs = workspace.x_min_m + (np.arange(n) + 0.5) * sx / n
    ys = workspace.y_min_m + (np.arange(n) + 0.5) * sy / n
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    return np.stack([gx, gy], axis=-1)


def to_cell(
    points: FloatArray, params: IOCParams, workspace: Workspace = TABLE_WORKSPACE
) -> IntArray:
    """Grid indices (..., 2) of the cells holding ``points`` (..., 2), clipped to the grid."""
    n = params.grid_size
    sx, sy = workspace.size_m
    i = np.floor((points[..., 0] - workspace.x_min_m) / sx * n)
    j = np.floor((points[..., 1] - workspace.y_min_m) / sy * n)
    out: IntArray = np.clip(np.stack([i, j], axis=-1), 0, n - 1).astype(np.int64)
    return out


def cell_features(
    obstacles: FloatArray, params: IOCParams, workspace: Workspace = TABLE_WORKSPACE
) -> FloatArray:
    """Features (B, n, n, 4) of every cell for B obstacle positions (B, 2) (module docstring)."""
    c = cell_centres(params, workspace)
    off = c[None] - obstacles[:, None, None, :]
    d = np.maximum(np.hypot(off[..., 0], off[..., 1]) - params.obstacle_radius_m, 0.0)
    b = np.minimum.reduce(
        [
            c[..., 0] - workspace.x_min_m,
            workspace.x_max_m - c[..., 0],
            c[..., 1] - workspace.y_min_m,
            workspace.y_max_m - c[..., 1],
        ]
    )
    f = np.empty((*d.shape, N_FEATURES))
    f[..., 0] = 1.0
    f[..., 1] = np.exp(-d / 0.02)
    f[..., 2] = np.exp(-d / 0.06)
    f[..., 3] = np.broadcast_to(np.exp(-b / 0.02), d.shape)
    return f


def _shift(a: FloatArray, di: int, dj: int, fill: float) -> FloatArray:
    """``out[..., i, j] = a[..., i + di, j + dj]``, ``fill`` off the grid."""
    out = np.full_like(a, fill)
    n = a.shape[-1]
    src_i = slice(max(di, 0), n + min(di, 0))
    dst_i = slice(max(-di, 0), n + min(-di, 0))
    src_j = slice(max(dj, 0), n + min(dj, 0))
    dst_j = slice(max(-dj, 0), n + min(-dj, 0))
    out[..., dst_i, dst_j] = a[..., src_i, src_j]
    return out


def move_costs(cell_cost: FloatArray) -> FloatArray:
    """Costs (B, 8, n, n) of each move out of each cell: length times the cost of the cell entered.

    A move off the grid costs +inf.
    """
    return np.stack(
        [
            length * _shift(cell_cost, int(di), int(dj), math.inf)
            for (di, dj), length in zip(MOVES, MOVE_LENGTHS, strict=True)
        ],
        axis=1,
    )


def soft_value_iteration(costs: FloatArray, goal_cells: IntArray, params: IOCParams) -> FloatArray:
    """The state log partition function V (B, n, n) with V = 0 at each goal cell.

    ``costs`` are the move costs (B, 8, n, n) from `move_costs`, ``goal_cells``
    (B, 2) the goal cell of each environment.
    """
    b, _, n, _ = costs.shape
    rows = np.arange(b)
    v = np.full((b, n, n), -1e3)
    v[rows, goal_cells[:, 0], goal_cells[:, 1]] = 0.0
    for _ in range(params.max_iterations):
        q = np.stack([_shift(v, int(di), int(dj), -math.inf) for di, dj in MOVES], axis=1) - costs
        top = q.max(axis=1)
        new = top + np.log(np.exp(q - top[:, None]).sum(axis=1))
        new[rows, goal_cells[:, 0], goal_cells[:, 1]] = 0.0
        change = float(np.max(np.abs(new - v)))
        v = new
        if change < params.value_tolerance:
            break
    return v


def policy_probabilities(v: FloatArray, costs: FloatArray) -> FloatArray:
    """MaxEnt policy pi(a | s) (B, 8, n, n) = exp(-c(s, a) + V(s') - V(s))."""
    q = np.stack([_shift(v, int(di), int(dj), -math.inf) for di, dj in MOVES], axis=1) - costs
    p = np.exp(q - v[:, None])
    out: FloatArray = p / p.sum(axis=1, keepdims=True)
    return out


def expected_feature_counts(
    pi: FloatArray,
    features: FloatArray,
    start_cells: IntArray,
    goal_cells: IntArray,
    params: IOCParams,
) -> FloatArray:
    """E_pi[sum_t len(a_t) f(s_{t+1})] (B, 4) from each start until the goal absorbs.

    The forward pass propagates the state visitation frequencies for
    ``horizon_steps`` steps; mass reaching the goal cell leaves.
    """
    b, _, n, _ = pi.shape
    rows = np.arange(b)
    d = np.zeros((b, n, n))
    d[rows, start_cells[:, 0], start_cells[:, 1]] = 1.0
    # per move: the features of the cell entered times the move length
    entered = np.stack(
        [
            length * np.moveaxis(_shift(np.moveaxis(features, -1, 1), int(di), int(dj), 0.0), 1, -1)
            for (di, dj), length in zip(MOVES, MOVE_LENGTHS, strict=True)
        ],
        axis=1,
    )  # (B, 8, n, n, F)
    total_flow = np.zeros_like(pi)
    for _ in range(params.horizon_steps):
        flow = pi * d[:, None]  # (B, 8, n, n): mass leaving s by a
        total_flow += flow
        nxt = np.zeros_like(d)
        for k, (di, dj) in enumerate(MOVES):
            nxt += _shift(flow[:, k], -int(di), -int(dj), 0.0)
        nxt[rows, goal_cells[:, 0], goal_cells[:, 1]] = 0.0
        d = nxt
        if float(d.sum()) < 1e-9:
            break
    counts: FloatArray = np.einsum("bkij,bkijf->bf", total_flow, entered)
    return counts


def grid_path(
    waypoints: FloatArray,
    goal: FloatArray,
    params: IOCParams,
    workspace: Workspace = TABLE_WORKSPACE,
) -> IntArray:
    """A demonstration as a path of 8-connected cells (L, 2) ending at the goal cell.

    The waypoints are resampled at a quarter of a cell, so consecutive
    distinct cells are neighbours; the path stops where it first enters the
    goal cell (appended if the trajectory ends just short of it).
    """
    cell_m = min(workspace.size_m) / params.grid_size
    seg = np.hypot(*np.diff(waypoints, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.linspace(0.0, cum[-1], max(int(cum[-1] / (cell_m / 4)) + 2, 2))
    dense = np.stack([np.interp(s, cum, waypoints[:, 0]), np.interp(s, cum, waypoints[:, 1])], 1)
    cells = to_cell(dense, params, workspace)
    keep = np.concatenate([[True], np.any(cells[1:] != cells[:-1], axis=1)])
    cells = cells[keep]
    goal_cell = to_cell(goal, params, workspace)
    hit = np.flatnonzero(np.all(cells == goal_cell, axis=1))
    out: IntArray = cells[: hit[0] + 1] if hit.size else np.vstack([cells, goal_cell[None]])
    return out


def path_feature_counts(paths: Sequence[IntArray], features: FloatArray) -> FloatArray:
    """sum_t len(a_t) f(s_{t+1}) (B, 4) along each grid path."""
    out = np.zeros((len(paths), features.shape[-1]))
    for k, p in enumerate(paths):
        step = np.hypot(*np.diff(p, axis=0).T)
        out[k] = step @ features[k, p[1:, 0], p[1:, 1]]
    return out


@dataclass(frozen=True)
class IOCBatch:
    """Demonstrations on the grid: obstacle, goal and start cells, and the paths."""

    obstacles: FloatArray
    goal_cells: IntArray
    paths: tuple[IntArray, ...]

    @classmethod
    def from_trajectories(
        cls,
        waypoints: Sequence[FloatArray],
        goals: FloatArray,
        obstacles: FloatArray,
        params: IOCParams,
        workspace: Workspace = TABLE_WORKSPACE,
    ) -> IOCBatch:
        paths = tuple(
            grid_path(w, g, params, workspace) for w, g in zip(waypoints, goals, strict=True)
        )
        return cls(np.asarray(obstacles, float), to_cell(np.asarray(goals, float), params), paths)

    @property
    def start_cells(self) -> IntArray:
        return np.array([p[0] for p in self.paths], dtype=np.int64)


def clamp_weights(w: FloatArray, params: IOCParams) -> FloatArray:
    """Weights projected onto the feasible set: costs >= 0, constant above its bound."""
    out = np.maximum(w, 0.0)
    out[0] = max(out[0], params.min_constant_weight)
    return out


def log_likelihoods(
    weights: FloatArray,
    batch: IOCBatch,
    params: IOCParams,
    workspace: Workspace = TABLE_WORKSPACE,
) -> FloatArray:
    """Log-likelihoods ``-cost(path) - V(start)`` (B,) of the demonstrations under ``weights``."""
    f = cell_features(batch.obstacles, params, workspace)
    v = soft_value_iteration(move_costs(f @ weights), batch.goal_cells, params)
    starts = batch.start_cells
    cost = path_feature_counts(batch.paths, f) @ weights
    out: FloatArray = -cost - v[np.arange(len(starts)), starts[:, 0], starts[:, 1]]
    return out


@dataclass(frozen=True)
class IOCResult:
    """Learned weights and the learning history."""

    weights: FloatArray
    #: mean log-likelihood of the demonstrations after each epoch
    history: tuple[float, ...]


def learn_weights(
    batch: IOCBatch,
    params: IOCParams = IOCParams(),
    workspace: Workspace = TABLE_WORKSPACE,
    active: Sequence[bool] = (True,) * N_FEATURES,
    progress: Callable[[int], None] | None = None,
) -> IOCResult:
    """MaxEnt IOC weights by feature-expectation matching (module docstring).

    ``active`` selects the features that are learned; the others stay at
    their initial weight (with only the constant active this is the
    uniform-cost baseline, its one weight fitted the same way).
    """
    f = cell_features(batch.obstacles, params, workspace)
    f_demo = path_feature_counts(batch.paths, f)
    starts = batch.start_cells
    rows = np.arange(len(starts))
    mask = np.asarray(active, dtype=float)
    w = clamp_weights(np.array(params.initial_weights, dtype=float), params)
    history = []
    for _ in range(params.epochs):
        costs = move_costs(f @ w)
        v = soft_value_iteration(costs, batch.goal_cells, params)
        pi = policy_probabilities(v, costs)
        f_exp = expected_feature_counts(pi, f, starts, batch.goal_cells, params)
        history.append(float(np.mean(-(f_demo @ w) - v[rows, starts[:, 0], starts[:, 1]])))
        grad = (f_exp - f_demo).mean(axis=0) * mask
        # A step per feature relative to its mean demonstrated count: the
        # constant's count (path length in cells) is ten times the others'.
        w = clamp_weights(w + params.learning_rate * grad / (f_demo.mean(axis=0) + 1e-3), params)
        if progress is not None:
            progress(1)
    return IOCResult(w, tuple(history))


def value_maps(
    weights: FloatArray,
    obstacles: FloatArray,
    goals: FloatArray,
    params: IOCParams = IOCParams(),
    workspace: Workspace = TABLE_WORKSPACE,
    chunk: int = 256,
) -> FloatArray:
    """V(s) (B, n, n) under ``weights`` for B (obstacle, goal) pairs, in chunks."""
    out = np.empty((len(goals), params.grid_size, params.grid_size))
    goal_cells = to_cell(np.asarray(goals, float), params, workspace)
    for a in range(0, len(goals), chunk):
        f = cell_features(np.asarray(obstacles[a : a + chunk], float), params, workspace)
        out[a : a + chunk] = soft_value_iteration(
            move_costs(f @ weights), goal_cells[a : a + chunk], params
        )
    return out

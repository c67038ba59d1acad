"""The paper's Figs. 4 and 6 for one environment and phase: policy fields and F^-1 ellipses.

`policy_fields` computes, on a grid over the workspace, the robot policy's
velocity, the LWR model's velocity and ``F_inv`` (Algorithm 2, the goals
weighted by the distance beliefs of `ngsc.beliefs`, as in Fig. 4b);
`plot_vector_fields` and `plot_ellipse_field` draw them on matplotlib axes
(``ax=None`` makes a figure; the axes are returned), and `write_policy_figure`
writes both side by side as a PNG. matplotlib is imported only here, and
only when a plot is drawn.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ngsc.beliefs import BeliefParams, predict_beliefs
from ngsc.errors import DependencyNotInstalled, InvalidParameterError
from ngsc.fisher import FisherParams, FisherPlan, compute_fisher
from ngsc.geometry import Environment, signed_distance
from ngsc.policy import RobotPolicy
from ngsc.types import FloatArray

_FISHER = FisherParams()
_BELIEFS = BeliefParams()


def _pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
    except ImportError as e:  # pragma: no cover - matplotlib is a dependency
        raise DependencyNotInstalled("figures need matplotlib: pip install matplotlib") from e
    return plt


@dataclass(frozen=True)
class PolicyFields:
    """Fields on a grid of positions (P, 2) for one environment and phase."""

    positions: FloatArray
    #: policy velocity toward the most likely goal (P, 2)
    policy_velocity: FloatArray
    #: LWR velocity toward the most likely goal (P, 2)
    lwr_velocity: FloatArray
    #: belief-weighted F^-1 (P, 2, 2)
    F_inv: FloatArray
    goals: FloatArray
    env: Environment
    phase: str


def phase_goals(env: Environment, phase: str) -> FloatArray:
    """The goal candidates of ``phase``: the objects (pick) or the place (place)."""
    if phase == "pick":
        return env.object_positions()
    if phase == "place":
        return env.place.center[None]
    raise InvalidParameterError(f"phase must be 'pick' or 'place', got {phase!r}")


def policy_fields(
    env: Environment,
    phase: str,
    policy: RobotPolicy,
    grid_points: int = 15,
    fisher: FisherParams = _FISHER,
    beliefs: BeliefParams = _BELIEFS,
    seed: int = 0,
    yaw_rad: float = math.pi / 2,
) -> PolicyFields:
    """Policy, LWR and F^-1 fields on a ``grid_points`` square grid (cell centres).

    Points inside the obstacle are left out.
    """
    if grid_points < 2:
        raise InvalidParameterError(f"grid_points must be >= 2, got {grid_points}")
    goals = phase_goals(env, phase)
    ws = env.rules.workspace
    step = (ws.x_max_m - ws.x_min_m) / grid_points
    xs = ws.x_min_m + (np.arange(grid_points) + 0.5) * step
    ys = ws.y_min_m + (np.arange(grid_points) + 0.5) * (ws.y_max_m - ws.y_min_m) / grid_points
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    pts = pts[signed_distance(pts, env.obstacle) > 0.002]
    plan = FisherPlan.sample(fisher, np.random.default_rng(seed))
    start = env.start.position if phase == "pick" else env.target.center
    pol = np.empty((len(pts), 2))
    lwr = np.empty((len(pts), 2))
    f_inv = np.empty((len(pts), 2, 2))
    for k, p in enumerate(pts):
        res = compute_fisher(p, yaw_rad, env.obstacle, goals, policy, plan)
        b = predict_beliefs(p, start, goals, beliefs)
        best = int(np.argmax(b))
        pol[k] = res.robot_actions[best, 0:2]
        lwr[k] = res.lwr_velocity[best]
        f_inv[k] = np.tensordot(b, res.F_inv, axes=1)
    return PolicyFields(pts, pol, lwr, f_inv, goals, env, phase)


def _scene(ax: Any, env: Environment, phase: str) -> None:
    plt = _pyplot()
    ws = env.rules.workspace
    for i, o in enumerate(env.objects):
        colour = "red" if i == env.target_index else "salmon"
        ax.add_patch(plt.Circle((o.x_m, o.y_m), o.radius_m, color=colour, alpha=0.8, zorder=3))
    ob = env.obstacle
    ax.add_patch(plt.Circle((ob.x_m, ob.y_m), ob.radius_m, color="blue", alpha=0.8, zorder=3))
    pl = env.place
    ax.add_patch(plt.Circle((pl.x_m, pl.y_m), pl.radius_m, color="green", alpha=0.6, zorder=3))
    ax.set_xlim(ws.x_min_m, ws.x_max_m)
    ax.set_ylim(ws.y_min_m, ws.y_max_m)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{env.name}, {phase} phase")


def plot_vector_fields(fields: PolicyFields, ax: Any = None) -> Any:
    """Policy (green) and LWR (red) velocity fields, as in Fig. 6 (top); returns the axes."""
    plt = _pyplot()
    if ax is None:
        _, ax = plt.subplots(figsize=(5, 5))
    _scene(ax, fields.env, fields.phase)
    p = fields.positions
    scale = 0.5 / math.sqrt(len(p)) * 0.8
    for v, colour, label, width in (
        (fields.policy_velocity, "green", "network", 0.007),
        (fields.lwr_velocity, "red", "LWR", 0.003),
    ):
        n = np.maximum(np.hypot(v[:, 0], v[:, 1]), 1e-12)[:, None]
        u = v / n * scale
        ax.quiver(
            p[:, 0],
            p[:, 1],
            u[:, 0],
            u[:, 1],
            color=colour,
            angles="xy",
            scale_units="xy",
            scale=1.0,
            width=width,
            label=label,
            zorder=4,
        )
    ax.legend(loc="upper right", fontsize=8)
    return ax


def plot_ellipse_field(fields: PolicyFields, ax: Any = None) -> Any:
    """Ellipses from the eigenvalues and eigenvectors of F^-1, as in Fig. 4; returns the axes."""
    plt = _pyplot()
    from matplotlib.patches import Ellipse

    if ax is None:
        _, ax = plt.subplots(figsize=(5, 5))
    _scene(ax, fields.env, fields.phase)
    size = 0.5 / math.sqrt(len(fields.positions)) * 0.9
    for p, m in zip(fields.positions, fields.F_inv, strict=True):
        vals, vecs = np.linalg.eigh(m)
        angle = math.degrees(math.atan2(vecs[1, 1], vecs[0, 1]))
        ax.add_patch(
            Ellipse(
                (float(p[0]), float(p[1])),
                width=size * float(vals[1]),
                height=size * float(vals[0]),
                angle=angle,
                facecolor="none",
                edgecolor="black",
                linewidth=0.8,
                zorder=4,
            )
        )
    ax.set_title(ax.get_title() + ": F^-1")
    return ax


def write_policy_figure(path: str | Path, fields: PolicyFields, dpi: int = 120) -> Path:
    """Vector fields and F^-1 ellipses side by side, written to ``path`` as PNG."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 5))
    try:
        plot_vector_fields(fields, axes[0])
        plot_ellipse_field(fields, axes[1])
        fig.tight_layout()
        out = Path(path)
        fig.savefig(out, dpi=dpi, format="png")
    finally:
        plt.close(fig)
    return out

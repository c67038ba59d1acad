"""Figures: the boxplots of Fig. 7 and the top-down trajectories of Fig. 8 (matplotlib, Agg).

Plot functions take ``ax=None`` and return the axes they drew on; the
``write_*`` functions make whole figures, save PNGs and return their paths.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.patches import Circle, Rectangle

from analysis.metrics import METRIC_LABELS, METRIC_LONG_NAMES, METRIC_UNITS

METHOD_COLORS: dict[str, str] = {"DC": "#4c72b0", "NG": "#dd8452", "LB": "#55a868", "OA": "#c44e52"}
TABLE_SIZE_M = 0.5


def boxplot(
    data: pd.DataFrame,
    dv: str,
    within: str = "method",
    *,
    levels: Sequence[str] | None = None,
    ax: Axes | None = None,
    ylabel: str | None = None,
    seed: int = 0,
) -> Axes:
    """Draw one box per level of ``within`` over the rows of ``data`` (NaN skipped), with points.

    In the report the rows are participant means, so each box summarises
    the participants (n = 16 for the paper's design).
    """
    if ax is None:
        _, ax = plt.subplots(figsize=(4.0, 3.2))
    levels = list(levels) if levels is not None else sorted(data[within].astype(str).unique())
    groups = [
        data.loc[data[within].astype(str) == lvl, dv].astype(float).dropna() for lvl in levels
    ]
    box = ax.boxplot(
        [g.to_numpy() for g in groups], positions=np.arange(len(levels)), widths=0.55,
        patch_artist=True, showfliers=False,
    )  # fmt: skip
    for patch, lvl in zip(box["boxes"], levels, strict=True):
        patch.set_facecolor(METHOD_COLORS.get(lvl, "#999999"))
        patch.set_alpha(0.55)
    rng = np.random.default_rng(seed)
    for i, g in enumerate(groups):
        jitter = rng.uniform(-0.12, 0.12, size=len(g))
        ax.plot(i + jitter, g.to_numpy(), "o", ms=3, color="black", alpha=0.7)
    ax.set_xticks(np.arange(len(levels)), levels)
    if ylabel is None:
        ylabel = f"{METRIC_LABELS.get(dv, dv)} ({METRIC_UNITS.get(dv, '')})"
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)
    return ax


def draw_environment(spec: Mapping[str, Any], ax: Axes) -> Axes:
    """Draw the table, objects (target red), obstacle (blue), place (green) and start in cm."""
    ax.add_patch(
        Rectangle((0, 0), 100 * TABLE_SIZE_M, 100 * TABLE_SIZE_M, fill=False, ec="0.4", lw=1)
    )
    target = spec.get("target_index")
    for i, obj in enumerate(spec.get("objects", [])):
        color = "#d62728" if i == target else "0.6"
        ax.add_patch(Circle((100 * obj["x_m"], 100 * obj["y_m"]), 100 * obj["radius_m"],
                            color=color, zorder=3))  # fmt: skip
    if obstacle := spec.get("obstacle"):
        ax.add_patch(Circle((100 * obstacle["x_m"], 100 * obstacle["y_m"]),
                            100 * obstacle["radius_m"], color="#1f77b4", zorder=3))  # fmt: skip
    if place := spec.get("place"):
        ax.add_patch(Circle((100 * place["x_m"], 100 * place["y_m"]), 100 * place["radius_m"],
                            color="#2ca02c", alpha=0.6, zorder=2))  # fmt: skip
    if start := spec.get("start"):
        ax.plot(100 * start["x_m"], 100 * start["y_m"], "k^", ms=6, zorder=4)
    ax.set_xlim(-1, 100 * TABLE_SIZE_M + 1)
    ax.set_ylim(-1, 100 * TABLE_SIZE_M + 1)
    # Fixed ticks: tick layout is most of matplotlib's drawing time here.
    ticks = np.linspace(0, 100 * TABLE_SIZE_M, 3)
    ax.set_xticks(ticks)
    ax.set_yticks(ticks)
    ax.set_aspect("equal")
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("y (cm)")
    return ax


def trajectory_plot(
    samples: pd.DataFrame,
    spec: Mapping[str, Any] | None = None,
    *,
    ax: Axes | None = None,
    color: str = "#dd8452",
    title: str | None = None,
) -> Axes:
    """Draw the top-down gripper paths (one line per trial) over the scene of ``spec``."""
    if ax is None:
        _, ax = plt.subplots(figsize=(4.0, 4.0))
    if spec is not None:
        draw_environment(spec, ax)
    segments = [
        100 * np.column_stack([g["x_m"].to_numpy(), g["y_m"].to_numpy()])
        for _, g in samples.groupby("trial_id", sort=False)
    ]
    ax.add_collection(LineCollection(segments, colors=color, linewidths=0.8, alpha=0.5, zorder=5))
    if spec is None:
        ax.autoscale()
        ax.set_aspect("equal")
    if title:
        ax.set_title(title)
    return ax


def write_boxplots(
    cell_means: pd.DataFrame,
    metrics: Sequence[str],
    out_dir: Path,
    *,
    within: str = "method",
    levels: Sequence[str],
    prefix: str = "boxplot",
) -> list[Path]:
    """Save one boxplot PNG per metric (participant means per method); return the paths."""
    paths = []
    for metric in metrics:
        fig, ax = plt.subplots(figsize=(4.0, 3.2))
        fig.subplots_adjust(left=0.2, right=0.97, bottom=0.1, top=0.9)
        boxplot(cell_means, metric, within, levels=levels, ax=ax)
        ax.set_title(METRIC_LONG_NAMES.get(metric, metric).capitalize())
        path = out_dir / f"{prefix}_{metric}.png"
        fig.savefig(path, dpi=110, pil_kwargs={"compress_level": 1})
        plt.close(fig)
        paths.append(path)
    return paths


def write_trajectory_figures(
    samples: pd.DataFrame,
    trials: pd.DataFrame,
    environments: pd.DataFrame,
    out_dir: Path,
    *,
    levels: Sequence[str],
    within: str = "method",
) -> list[Path]:
    """Save one PNG per environment with a panel per method (Fig. 8); return the paths.

    ``trials`` lists the trials to draw (with ``trial_id``, ``environment``
    and ``within``); an environment without a spec is drawn without scene.
    """
    paths = []
    specs = {str(r["name"]): r["spec"] for _, r in environments.iterrows()}
    by_trial = samples.set_index("trial_id", drop=False)
    for env in sorted(trials["environment"].astype(str).unique()):
        fig, axes = plt.subplots(1, len(levels), figsize=(3.0 * len(levels), 3.3), squeeze=False)
        fig.subplots_adjust(left=0.05, right=0.99, bottom=0.14, top=0.9, wspace=0.3)
        for ax, level in zip(axes[0], levels, strict=True):
            ids = trials.loc[
                (trials["environment"].astype(str) == env) & (trials[within].astype(str) == level),
                "trial_id",
            ]
            part = by_trial.loc[by_trial.index.intersection(ids)]
            trajectory_plot(
                part.reset_index(drop=True), specs.get(env), ax=ax,
                color=METHOD_COLORS.get(level, "#333333"), title=f"{env} - {level} (n={len(ids)})",
            )  # fmt: skip
        path = out_dir / f"trajectories_{env}.png"
        fig.savefig(path, dpi=100, pil_kwargs={"compress_level": 1})
        plt.close(fig)
        paths.append(path)
    return paths

"""Figures: the boxplots of Fig. 7 and the top-down trajectories of Fig. 8 (matplotlib, Agg).

Plot functions take ``ax=None`` and return the axes they drew on;
`boxplot_figure` and `trajectory_figure` return whole figures; the
``write_*`` functions save them and return the paths of the files.

Files. Every figure is written as PNG (300 dpi), PDF and SVG beside each
other (:data:`FORMATS`): ``<stem>.png``, ``<stem>.pdf``, ``<stem>.svg``.
The PDF embeds its fonts as TrueType (``pdf.fonttype`` 42: publishers' PDF
checks flag the Type 3 fonts matplotlib embeds by default), the SVG keeps
its text as text (``svg.fonttype`` ``none``: editable, searchable), and
neither stamps a creation date, so the same data give the same files.

Sizes. ``width="single"`` is one IEEE column (3.5 in), ``"double"`` the
whole page width (7.16 in) (:data:`WIDTHS_IN`); heights follow from the
content (:func:`figure_size_in`: a boxplot is 2.6 or 3 in high, taller
only when its brackets need the room; a trajectory figure has rows of two
or four panels). A PNG is therefore exactly 1050 or 2148 pixels wide.
``study analyze`` (`analysis.report.analyze`) writes the
boxplots one column wide and the trajectory figures, one panel per method,
two columns wide; the other width of either is a call away, e.g.
``write_boxplots(..., width="double")``, into another folder (the file
names do not carry the width). Text is 7-8 pt at these sizes, as printed.

Method palette (:func:`method_styles`). The scene keeps the paper's
colours: target red, place green, pole (the obstacle) blue, other objects
grey (:data:`SCENE_COLORS`). The methods must not look like any of them and
must stay apart for readers with a colour-vision deficiency, so the palette
(:data:`PALETTE`) is Okabe & Ito's colour-blind-safe set without its red,
green and blue members (vermillion, bluish green, blue, sky blue), which
leaves black, orange and reddish purple, extended by indigo and wine from
Paul Tol's "muted" scheme and a dark brown (ColorBrewer BrBG). Every method
colour is at least 20 CAM02-UCS units (Delta E) from each scene colour
(:data:`MIN_SCENE_DELTA_E`; about 1 is a just-noticeable difference) and
the palette's colours are at least 20 apart from each other, and still at
least 10 apart when simulated for deuteranopia, protanopia and tritanopia
(tests/analysis/test_figures_publish.py measures both with colorspacious).
DC, NG, LB and OA keep fixed colours (black, orange, reddish purple,
indigo) whichever methods are drawn; any other method takes the next
palette entries in the order it has in ``levels``: the first other name
(a plugin method, say ``"MPC"``) is brown, the second wine. Past the six colours the palette starts
over with another line style (dashed, dotted, dash-dot) on the
trajectories and another hatch on the boxes, so 24 methods stay distinct.

Significance brackets. A boxplot given the Holm-corrected pairwise tests of
its metric (`analysis.stats.pairwise`, the post-hoc table of
`analysis.stats.analyse_metric`) draws a bracket over every pair whose
``p_holm`` is below 0.05, marked ``*`` (p < .05), ``**`` (p < .01) or
``***`` (p < .001); pairs that are not significant, or were not tested,
get none. Brackets are stacked so that none overlaps another
(:func:`bracket_tiers`), each tier :data:`BRACKET_TIER_PT` high on the page
so that no stars touch the bracket above them.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, cast

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Rectangle
from numpy.typing import NDArray

from analysis.errors import InvalidOptionError
from analysis.metrics import METRIC_LABELS, METRIC_LONG_NAMES, METRIC_UNITS

Width = Literal["single", "double"]
#: figure widths in inches: one IEEE column and the full text width
WIDTHS_IN: dict[str, float] = {"single": 3.5, "double": 7.16}
#: raster resolution of the PNGs
DPI = 300
#: the formats every figure is written in, the first one linked from report.md
FORMATS: tuple[str, ...] = ("png", "pdf", "svg")

#: the scene's colours (Fig. 8's convention), never used for a method
SCENE_COLORS: dict[str, str] = {
    "target": "#d62728",
    "other objects": "#999999",
    "pole": "#1f77b4",
    "place": "#2ca02c",
}
#: the least CAM02-UCS distance between a method colour and a scene colour
MIN_SCENE_DELTA_E = 20.0
#: method colours in the order they are handed out (module docstring)
PALETTE: tuple[str, ...] = (
    "#000000",  # black (Okabe-Ito)
    "#E69F00",  # orange (Okabe-Ito)
    "#CC79A7",  # reddish purple (Okabe-Ito)
    "#332288",  # indigo (Tol muted)
    "#8C510A",  # dark brown (ColorBrewer BrBG)
    "#882255",  # wine (Tol muted)
)
BUILTIN_METHODS: tuple[str, ...] = ("DC", "NG", "LB", "OA")
#: the built-in methods' fixed colours
METHOD_COLORS: dict[str, str] = dict(zip(BUILTIN_METHODS, PALETTE, strict=False))
#: one line style and one hatch per round through the palette
LINESTYLES: tuple[str, ...] = ("-", "--", ":", "-.")
HATCHES: tuple[str, ...] = ("", "////", "....", "xxxx")

TABLE_SIZE_M = 0.5
#: trajectory points closer than this along the path to the last one kept are
#: not drawn: about a pixel of a 300 dpi panel, and it keeps the PDF and SVG small
PATH_STEP_CM = 0.2
#: a pair is bracketed when its Holm-corrected p is below this
BRACKET_ALPHA = 0.05
#: the height of one tier of brackets: its stars (7 pt) and a gap, in points
BRACKET_TIER_PT = 12.0
#: the brackets take at most this share of a boxplot's axes; more tiers make a taller figure
_BRACKET_SHARE = 0.5
#: a boxplot's title and tick labels, in inches of figure height
_BOXPLOT_FRAME_IN = 0.6

# Sizes as printed: 8 pt text, 7 pt ticks and legends, thin lines.
_RC: dict[str, Any] = {
    "font.size": 8,
    "axes.titlesize": 8,
    "axes.labelsize": 8,
    "xtick.labelsize": 7,
    "ytick.labelsize": 7,
    "legend.fontsize": 7,
    "figure.titlesize": 8,
    "axes.linewidth": 0.6,
    "xtick.major.width": 0.6,
    "ytick.major.width": 0.6,
    "lines.linewidth": 1.0,
    "pdf.fonttype": 42,
    # zlib level 1, as the PNGs: a fifth less time for a tenth more bytes
    "pdf.compression": 1,
    "svg.fonttype": "none",
    "svg.hashsalt": "ngsc-study",
}


@contextmanager
def publication_style() -> Iterator[None]:
    """Apply the figures' print sizes and file options (``_RC``) for the ``with`` block."""
    # cast: matplotlib types the keys as a Literal of every rcParam name
    with plt.rc_context(cast(Any, _RC)):
        yield


@dataclass(frozen=True)
class MethodStyle:
    """How one method is drawn: its colour, its line style (paths) and hatch (boxes)."""

    color: str
    linestyle: str
    hatch: str


def method_styles(levels: Sequence[str]) -> dict[str, MethodStyle]:
    """Return each level's colour, line style and hatch (module docstring), keyed by level.

    DC, NG, LB and OA take palette entries 0-3 whether or not they are in
    ``levels``; every other name takes the next entry, in the order of
    ``levels``; past the palette, the colours repeat with the next line
    style and hatch.
    """
    names = [str(level) for level in levels]
    if len(set(names)) != len(names):
        dupes = sorted({n for n in names if names.count(n) > 1})
        raise InvalidOptionError(f"method levels must be unique, got {dupes} more than once")
    slots: dict[str, int] = {}
    others = itertools.count(len(BUILTIN_METHODS))
    for name in names:
        slots[name] = BUILTIN_METHODS.index(name) if name in BUILTIN_METHODS else next(others)
    styles = {}
    for name, slot in slots.items():
        turn = slot // len(PALETTE)
        styles[name] = MethodStyle(
            color=PALETTE[slot % len(PALETTE)],
            linestyle=LINESTYLES[turn % len(LINESTYLES)],
            hatch=HATCHES[turn % len(HATCHES)],
        )
    return styles


def figure_size_in(
    kind: Literal["boxplot", "trajectories"], width: Width, k: int = 4, tiers: int = 0
) -> tuple[float, float]:
    """Return (width, height) in inches of a boxplot or of a trajectory figure of ``k`` panels.

    A boxplot is 2.6 in (single) or 3 in (double) high, taller when its
    ``tiers`` of brackets would take more than half of the axes.
    """
    if width not in WIDTHS_IN:
        raise InvalidOptionError(f"width must be one of {tuple(WIDTHS_IN)}, got {width!r}")
    w = WIDTHS_IN[width]
    if kind == "boxplot":
        h = 2.6 if width == "single" else 3.0
        room_in = (tiers + 0.6) * BRACKET_TIER_PT / 72 if tiers else 0.0
        return w, round(max(h, room_in / _BRACKET_SHARE + _BOXPLOT_FRAME_IN), 2)
    cols, rows = _panel_grid(k, width)
    panel = min(w / cols, 2.4)
    # a panel is square plus its title; the legend and the figure title below and above
    return w, round(rows * (panel + 0.2) + 0.55, 2)


def _panel_grid(k: int, width: Width) -> tuple[int, int]:
    cols = max(1, min(k, 2 if width == "single" else 4))
    return cols, max(1, math.ceil(k / cols))


# ------------------------------------------------------------------ boxplots


def stars(p: float) -> str:
    """Return ``***``, ``**`` or ``*`` for p below .001, .01 or .05, else ``""``."""
    if not math.isfinite(p):
        return ""
    for cut, mark in ((0.001, "***"), (0.01, "**"), (BRACKET_ALPHA, "*")):
        if p < cut:
            return mark
    return ""


def significant_pairs(
    posthoc: pd.DataFrame, levels: Sequence[str], alpha: float = BRACKET_ALPHA
) -> list[tuple[str, str, float]]:
    """Return ``(A, B, p_holm)`` of the pairs of ``levels`` with ``p_holm < alpha``.

    ``posthoc`` is a table with :data:`analysis.stats.POSTHOC_COLUMNS`
    (`analysis.stats.pairwise`); ``A`` is the pair's level that comes first
    in ``levels``. Untested pairs (NaN p) are left out.
    """
    rank = {str(lvl): i for i, lvl in enumerate(levels)}
    found = []
    for _, row in posthoc.iterrows():
        a, b, p = str(row["A"]), str(row["B"]), float(row["p_holm"])
        if a in rank and b in rank and math.isfinite(p) and p < alpha:
            if rank[a] > rank[b]:
                a, b = b, a
            found.append((a, b, p))
    return sorted(found, key=lambda t: (rank[t[0]], rank[t[1]]))


def bracket_tiers(spans: Sequence[tuple[int, int]]) -> list[int]:
    """Return the stacking tier (0 lowest) of each bracket spanning box positions ``(i, j)``.

    Shorter brackets are placed first; each takes the lowest tier above every
    bracket it encloses where no bracket it overlaps sits (sharing an end
    counts: the end ticks would touch). So no two brackets of a tier
    overlap, and a bracket is always above the ones inside it.
    """
    order = sorted(range(len(spans)), key=lambda n: (spans[n][1] - spans[n][0], spans[n][0]))
    tiers = [0] * len(spans)
    placed: list[int] = []
    for n in order:
        i, j = spans[n]
        inside = [tiers[m] for m in placed if i <= spans[m][0] and spans[m][1] <= j]
        taken = {tiers[m] for m in placed if not (j < spans[m][0] or spans[m][1] < i)}
        tier = max(inside, default=-1) + 1
        while tier in taken:
            tier += 1
        tiers[n] = tier
        placed.append(n)
    return tiers


def _spans(pairs: Sequence[tuple[str, str, float]], levels: Sequence[str]) -> list[tuple[int, int]]:
    rank = {str(lvl): i for i, lvl in enumerate(levels)}
    return [(rank[a], rank[b]) for a, b, _ in pairs]


def bracket_tier_count(posthoc: pd.DataFrame | None, levels: Sequence[str]) -> int:
    """Return how many tiers the significance brackets of ``posthoc`` stack to (0: none)."""
    if posthoc is None:
        return 0
    return max(bracket_tiers(_spans(significant_pairs(posthoc, levels), levels)), default=-1) + 1


def draw_brackets(
    ax: Axes,
    pairs: Sequence[tuple[str, str, float]],
    levels: Sequence[str],
    top: float,
    step: float,
) -> int:
    """Draw the significance brackets of ``pairs`` above ``top`` on ``ax``; return the tiers used.

    Each bracket is a `Line2D` with ``gid`` ``"bracket A vs B"`` and its stars a
    text with ``gid`` ``"stars A vs B"`` (the SVG keeps both as element ids).
    """
    tiers = bracket_tiers(_spans(pairs, levels))
    tick = 0.2 * step
    for (a, b, p), (i, j), tier in zip(pairs, _spans(pairs, levels), tiers, strict=True):
        y = top + (tier + 0.6) * step
        ax.plot([i, i, j, j], [y - tick, y, y, y - tick], color="black", lw=0.7,
                gid=f"bracket {a} vs {b}", clip_on=False)  # fmt: skip
        ax.text((i + j) / 2, y, stars(p), ha="center", va="bottom", fontsize=7,
                gid=f"stars {a} vs {b}")  # fmt: skip
    return max(tiers, default=-1) + 1


def boxplot(
    data: pd.DataFrame,
    dv: str,
    within: str = "method",
    *,
    levels: Sequence[str] | None = None,
    ax: Axes | None = None,
    ylabel: str | None = None,
    seed: int = 0,
    posthoc: pd.DataFrame | None = None,
) -> Axes:
    """Draw one box per level of ``within`` over the rows of ``data`` (NaN skipped), with points.

    In the report the rows are participant means, so each box summarises
    the participants (n = 16 for the paper's design). With ``posthoc`` (the
    metric's Holm-corrected pairwise tests) the significant pairs get
    brackets (module docstring).
    """
    if ax is None:
        _, ax = plt.subplots(figsize=figure_size_in("boxplot", "single"))
    levels = list(levels) if levels is not None else sorted(data[within].astype(str).unique())
    styles = method_styles(levels)
    groups = [
        data.loc[data[within].astype(str) == lvl, dv].astype(float).dropna() for lvl in levels
    ]
    box = ax.boxplot(
        [g.to_numpy() for g in groups], positions=np.arange(len(levels)), widths=0.55,
        patch_artist=True, showfliers=False, medianprops={"color": "black", "lw": 1.0},
        boxprops={"lw": 0.7}, whiskerprops={"lw": 0.7}, capprops={"lw": 0.7},
    )  # fmt: skip
    for patch, lvl in zip(box["boxes"], levels, strict=True):
        style = styles[lvl]
        patch.set_facecolor(matplotlib.colors.to_rgba(style.color, 0.45))
        patch.set_edgecolor(style.color)
        patch.set_hatch(style.hatch)
    rng = np.random.default_rng(seed)
    for i, g in enumerate(groups):
        jitter = rng.uniform(-0.12, 0.12, size=len(g))
        # white-edged points stay visible on the dark (DC black) box
        ax.plot(i + jitter, g.to_numpy(), "o", ms=2.6, color="black", mec="white", mew=0.4,
                alpha=0.85, zorder=3)  # fmt: skip
    ax.set_xticks(np.arange(len(levels)), levels)
    ax.set_xlim(-0.6, len(levels) - 0.4)
    if ylabel is None:
        unit = METRIC_UNITS.get(dv, "")
        ylabel = f"{METRIC_LABELS.get(dv, dv)} ({unit})" if unit else METRIC_LABELS.get(dv, dv)
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3, lw=0.5)
    values = np.concatenate([g.to_numpy() for g in groups]) if groups else np.array([])
    if posthoc is not None and len(values):
        pairs = significant_pairs(posthoc, levels)
        if pairs:
            hi = float(values.max())
            bottom = ax.get_ylim()[0]
            # One tier is BRACKET_TIER_PT high on the page, so that stars never reach
            # the bracket above: solve step / (hi - bottom + (n + 0.6) step) = tier / axes.
            n = bracket_tier_count(posthoc, levels)
            axes_pt = ax.get_window_extent().height * 72 / ax.figure.dpi
            free_pt = max(axes_pt - BRACKET_TIER_PT * (n + 0.6), 0.25 * axes_pt)
            step = BRACKET_TIER_PT * max(hi - bottom, 1e-9) / free_pt
            used = draw_brackets(ax, pairs, levels, hi, step)
            ax.set_ylim(bottom, hi + (used + 0.6) * step)
    return ax


def boxplot_figure(
    cell_means: pd.DataFrame,
    metric: str,
    *,
    within: str = "method",
    levels: Sequence[str],
    posthoc: pd.DataFrame | None = None,
    width: Width = "single",
) -> Figure:
    """Return the boxplot figure of ``metric`` (participant means per level), ``width`` wide."""
    with publication_style():
        size = figure_size_in("boxplot", width, tiers=bracket_tier_count(posthoc, levels))
        fig = plt.figure(figsize=size, layout="constrained")
        ax = fig.add_subplot()
        boxplot(cell_means, metric, within, levels=levels, ax=ax, posthoc=posthoc)
        ax.set_title(METRIC_LONG_NAMES.get(metric, metric).capitalize())
    return fig


def save_figure(fig: Figure, stem: Path, formats: Sequence[str] = FORMATS) -> list[Path]:
    """Save ``fig`` as ``<stem>.<format>`` for each of ``formats``, close it; return the paths."""
    unknown = [f for f in formats if f not in FORMATS]
    if unknown or not formats:
        raise InvalidOptionError(f"formats must be some of {FORMATS}, got {list(formats)}")
    paths = []
    with publication_style():
        try:
            for fmt in formats:
                path = stem.with_name(f"{stem.name}.{fmt}")
                options: dict[str, Any] = {"dpi": DPI} if fmt == "png" else {}
                if fmt == "png":
                    options["pil_kwargs"] = {"compress_level": 1}
                else:  # no creation date: the same data give the same file
                    options["metadata"] = {"CreationDate": None} if fmt == "pdf" else {"Date": None}
                fig.savefig(path, format=fmt, **options)
                paths.append(path)
                # The first save has laid the figure out; the layout is in inches and
                # points, so the other formats keep it rather than each paying for it again.
                fig.set_layout_engine("none")
        finally:
            plt.close(fig)
    return paths


def write_boxplots(
    cell_means: pd.DataFrame,
    metrics: Sequence[str],
    out_dir: Path,
    *,
    within: str = "method",
    levels: Sequence[str],
    prefix: str = "boxplot",
    posthoc: Mapping[str, pd.DataFrame] | None = None,
    width: Width = "single",
    formats: Sequence[str] = FORMATS,
) -> list[Path]:
    """Save each metric's boxplot as ``<prefix>_<metric>.{png,pdf,svg}``; return the paths.

    ``posthoc`` maps a metric to its Holm-corrected pairwise tests, which
    put significance brackets on its boxplot; a metric without any gets none.
    """
    paths = []
    for metric in metrics:
        tests = posthoc.get(metric) if posthoc is not None else None
        fig = boxplot_figure(
            cell_means, metric, within=within, levels=levels, posthoc=tests, width=width
        )
        paths += save_figure(fig, out_dir / f"{prefix}_{metric}", formats)
    return paths


# ------------------------------------------------------------------ trajectories


def draw_environment(spec: Mapping[str, Any], ax: Axes) -> Axes:
    """Draw the table, objects (target red), pole (blue), place (green) and start in cm.

    The patches carry the ``gid`` of their legend entry (``target``,
    ``other objects``, ``pole``, ``place``, ``start``; :func:`scene_handles`).
    """
    ax.add_patch(
        Rectangle((0, 0), 100 * TABLE_SIZE_M, 100 * TABLE_SIZE_M, fill=False, ec="0.4", lw=0.8)
    )
    target = spec.get("target_index")
    for i, obj in enumerate(spec.get("objects", [])):
        name = "target" if i == target else "other objects"
        ax.add_patch(Circle((100 * obj["x_m"], 100 * obj["y_m"]), 100 * obj["radius_m"],
                            color=SCENE_COLORS[name], zorder=3, gid=name))  # fmt: skip
    if obstacle := spec.get("obstacle"):
        ax.add_patch(Circle((100 * obstacle["x_m"], 100 * obstacle["y_m"]),
                            100 * obstacle["radius_m"], color=SCENE_COLORS["pole"], zorder=3,
                            gid="pole"))  # fmt: skip
    if place := spec.get("place"):
        ax.add_patch(Circle((100 * place["x_m"], 100 * place["y_m"]), 100 * place["radius_m"],
                            color=SCENE_COLORS["place"], alpha=0.6, zorder=2,
                            gid="place"))  # fmt: skip
    if start := spec.get("start"):
        ax.plot(100 * start["x_m"], 100 * start["y_m"], "^", color="black", mfc="white", ms=5,
                mew=0.8, zorder=6, gid="start")  # fmt: skip
    # The table's outline is the frame: a spine 1 cm outside it would draw a second one.
    for spine in ax.spines.values():
        spine.set_visible(False)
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


def scene_handles() -> list[Artist]:
    """Return legend handles for the scene: target, other objects, pole, place, start."""

    def disc(name: str, alpha: float = 1.0) -> Line2D:
        return Line2D([], [], ls="", marker="o", ms=6, color=SCENE_COLORS[name], alpha=alpha,
                      label=name)  # fmt: skip

    start = Line2D([], [], ls="", marker="^", ms=5, color="black", mfc="white", mew=0.8,
                   label="start")  # fmt: skip
    return [disc("target"), disc("other objects"), disc("pole"), disc("place", 0.6), start]


def _thin(xy: NDArray[np.float64], step: float) -> NDArray[np.float64]:
    """Keep the first and last point and one point per ``step`` of path length."""
    if len(xy) < 3:
        return xy
    length = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    bins = np.floor(length / step)
    keep: NDArray[np.bool_] = np.concatenate([[True], bins[1:] != bins[:-1]])
    keep[-1] = True
    return xy[keep]


def trajectory_plot(
    samples: pd.DataFrame,
    spec: Mapping[str, Any] | None = None,
    *,
    ax: Axes | None = None,
    color: str = PALETTE[1],
    linestyle: str = "-",
    title: str | None = None,
    label: str | None = None,
) -> Axes:
    """Draw the top-down gripper paths (one line per trial) over the scene of ``spec``.

    The paths are one `LineCollection` (``label`` and ``gid`` ``label``),
    thinned to a point per :data:`PATH_STEP_CM` of path length.
    """
    if ax is None:
        _, ax = plt.subplots(figsize=(4.0, 4.0))
    if spec is not None:
        draw_environment(spec, ax)
    segments = [
        _thin(100 * np.column_stack([g["x_m"].to_numpy(), g["y_m"].to_numpy()]), PATH_STEP_CM)
        for _, g in samples.groupby("trial_id", sort=False)
    ]
    paths = LineCollection(segments, colors=color, linestyles=linestyle, linewidths=0.6,
                           alpha=0.55, zorder=5, label=label, gid=label)  # fmt: skip
    ax.add_collection(paths)
    if spec is None:
        ax.autoscale()
        ax.set_aspect("equal")
    if title:
        ax.set_title(title)
    return ax


def trajectory_figure(
    samples: pd.DataFrame,
    trials: pd.DataFrame,
    spec: Mapping[str, Any] | None,
    environment: str,
    *,
    levels: Sequence[str],
    within: str = "method",
    width: Width = "double",
) -> Figure:
    """Return one environment's figure: a panel per level and a legend of methods and scene.

    ``trials`` lists the trials to draw (``trial_id``, ``environment``,
    ``within``); ``samples`` holds their samples. Panels run in rows of four
    (``double``) or two (``single``); the legend (`Figure.legends[0]`) names
    each level, then the scene objects (:func:`scene_handles`, when there is a
    ``spec``).
    """
    styles = method_styles(levels)
    by_trial = samples.set_index("trial_id", drop=False)
    mine = trials[trials["environment"].astype(str) == environment]
    cols, rows = _panel_grid(len(levels), width)
    with publication_style():
        fig = plt.figure(figsize=figure_size_in("trajectories", width, len(levels)),
                         layout="constrained")  # fmt: skip
        axes = fig.subplots(rows, cols, squeeze=False, sharex=True, sharey=True)
        for n, ax in enumerate(axes.flat):
            if n >= len(levels):
                ax.set_visible(False)
                continue
            level = levels[n]
            ids = mine.loc[mine[within].astype(str) == level, "trial_id"]
            part = by_trial.loc[by_trial.index.intersection(ids)]
            trajectory_plot(
                part.reset_index(drop=True), spec, ax=ax, color=styles[level].color,
                linestyle=styles[level].linestyle, title=f"{level} (n={len(ids)})", label=level,
            )  # fmt: skip
            ax.label_outer()
        handles: list[Artist] = [
            Line2D([], [], color=styles[lvl].color, ls=styles[lvl].linestyle, lw=1.2, label=lvl)
            for lvl in levels
        ]
        if spec is not None:
            handles += scene_handles()
        ncol = min(len(handles), 5 if width == "single" else 10)
        fig.legend(handles=handles, loc="outside lower center", ncol=ncol, frameon=False,
                   handlelength=1.8, columnspacing=1.2)  # fmt: skip
        fig.suptitle(f"Environment {environment}: gripper paths per method")
    return fig


def write_trajectory_figures(
    samples: pd.DataFrame,
    trials: pd.DataFrame,
    environments: pd.DataFrame,
    out_dir: Path,
    *,
    levels: Sequence[str],
    within: str = "method",
    prefix: str = "trajectories",
    width: Width = "double",
    formats: Sequence[str] = FORMATS,
) -> list[Path]:
    """Save one figure per environment (Fig. 8) as ``<prefix>_<env>.{png,pdf,svg}``.

    ``trials`` lists the trials to draw (with ``trial_id``, ``environment``
    and ``within``); an environment without a spec is drawn without scene.
    Returns the paths.
    """
    paths = []
    specs = {str(r["name"]): r["spec"] for _, r in environments.iterrows()}
    for env in sorted(trials["environment"].astype(str).unique()):
        fig = trajectory_figure(
            samples, trials, specs.get(env), env, levels=levels, within=within, width=width
        )
        paths += save_figure(fig, out_dir / f"{prefix}_{env}", formats)
    return paths

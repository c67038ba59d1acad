"""Table I of the paper (mean +- SD per method) and the Safety table: frames, Markdown, LaTeX, CSV.

The mean and SD of a method are taken over the participants' means for that
method (the unit of the repeated-measures design), SD with ddof = 1; ``n``
is the number of participants with a value.

The Safety table (not in the paper; :func:`safety_table`) gives per method
what a reviewer asks first, how often, and then how bad:

- **entered**: the trials that entered the obstacle, pooled over
  participants (``k / n (x %)``), and the share per participant as mean ±
  SD over participants (the unit of analysis, as in Table I; it weighs each
  participant equally when their trial counts differ);
- **depth among entries** (cm): mean ± SD over the participants who
  entered of their mean depth over their entries, with how many such
  participants (a mean over all trials would mix how often with how deep);
  and the deepest entry of the method;
- **time inside per trial** (s): mean ± SD over participants of their mean
  time inside per trial (0 for a trial without entry), and the total time
  inside over all trials of the method.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import cast

import numpy as np
import pandas as pd

from analysis.metrics import METRIC_LABELS, METRIC_UNITS, METRICS

SAFETY_TABLE_COLUMNS: tuple[str, ...] = (
    "n_trials",
    "n_entered",
    "entered_pct",
    "n_participants",
    "entered_pct_mean",
    "entered_pct_sd",
    "depth_cm_n",
    "depth_cm_mean",
    "depth_cm_sd",
    "deepest_cm",
    "time_inside_s_mean",
    "time_inside_s_sd",
    "total_time_inside_s",
)
"""The Safety table's columns after the method (see the module docstring)."""

DEFAULT_DECIMALS: dict[str, int] = {
    "duration_s": 1,
    "travel_cm": 1,
    "proximity_cm": 1,
    "cosine_e2": 2,
}

_LATEX_UNITS: dict[str, str] = {
    "duration_s": "(s)",
    "travel_cm": "(cm)",
    "proximity_cm": "(cm)",
    "cosine_e2": r"($\times 10^{-2}$)",
}


def table_one(
    cell_means: pd.DataFrame,
    *,
    metrics: Sequence[str] = METRICS,
    within: str = "method",
    levels: Sequence[str] | None = None,
) -> pd.DataFrame:
    """Return Table I as a tidy frame: one row per method x metric with mean, sd and n.

    ``cell_means`` has one row per participant x method and a column per
    metric (NaN for an empty cell), as built by the report.
    """
    levels = list(levels) if levels is not None else sorted(cell_means[within].astype(str).unique())
    rows = []
    for level in levels:
        part = cell_means[cell_means[within].astype(str) == level]
        for metric in metrics:
            values = part[metric].astype(float).dropna()
            rows.append(
                {
                    within: level,
                    "metric": metric,
                    "mean": float(values.mean()) if len(values) else np.nan,
                    "sd": float(values.std(ddof=1)) if len(values) > 1 else np.nan,
                    "n": len(values),
                }
            )
    return pd.DataFrame(rows, columns=[within, "metric", "mean", "sd", "n"])


def _cell(mean: float, sd: float, decimals: int, pm: str) -> str:
    if not np.isfinite(mean):
        return "n/a"
    sd_text = f"{sd:.{decimals}f}" if np.isfinite(sd) else "n/a"
    return f"{mean:.{decimals}f} {pm} {sd_text}"


def table_one_wide(
    tidy: pd.DataFrame,
    *,
    within: str = "method",
    decimals: Mapping[str, int] = DEFAULT_DECIMALS,
    pm: str = "±",
) -> pd.DataFrame:
    """Return Table I in the paper's layout: a Method column and 'mean ± SD' text per metric."""
    metrics = list(dict.fromkeys(tidy["metric"]))
    levels = list(dict.fromkeys(tidy[within]))
    out = {"Method": levels}
    for metric in metrics:
        header = f"{METRIC_LABELS.get(metric, metric)} ({METRIC_UNITS.get(metric, '')})"
        part = tidy[tidy["metric"] == metric].set_index(within)
        out[header] = [
            _cell(part.at[lvl, "mean"], part.at[lvl, "sd"], decimals.get(metric, 2), pm)
            for lvl in levels
        ]
    return pd.DataFrame(out)


def table_one_markdown(tidy: pd.DataFrame, *, within: str = "method") -> str:
    """Return Table I as a GitHub Markdown table (mean ± SD)."""
    return cast(str, table_one_wide(tidy, within=within).to_markdown(index=False))


def table_one_csv(tidy: pd.DataFrame, *, within: str = "method") -> str:
    """Return Table I as CSV: method, then mean, sd and n per metric, unrounded."""
    wide = tidy.pivot(index=within, columns="metric", values=["mean", "sd", "n"])
    metrics = list(dict.fromkeys(tidy["metric"]))
    levels = list(dict.fromkeys(tidy[within]))
    wide = wide.reindex(levels)
    cols = {f"{m}_{stat}": wide[(stat, m)] for m in metrics for stat in ("mean", "sd", "n")}
    frame = pd.DataFrame(cols)
    frame.index.name = within
    return cast(str, frame.reset_index().to_csv(index=False))


def table_one_latex(
    tidy: pd.DataFrame,
    *,
    within: str = "method",
    decimals: Mapping[str, int] = DEFAULT_DECIMALS,
    caption: str = "User study results: Mean and standard deviation",
    label: str = "tab:table1",
) -> str:
    """Return Table I as a LaTeX table in the paper's layout (booktabs)."""
    metrics = list(dict.fromkeys(tidy["metric"]))
    levels = list(dict.fromkeys(tidy[within]))
    header = " & ".join([r"\textbf{Method}"] + [rf"\textbf{{{METRIC_LABELS[m]}}}" for m in metrics])
    units = " & ".join([""] + [_LATEX_UNITS.get(m, "") for m in metrics])
    lines = [
        r"\begin{table}[h]",
        r"  \begin{center}",
        f"    \\caption{{{caption}}}",
        f"    \\label{{{label}}}",
        "    \\begin{tabular}{" + "|".join("c" * (len(metrics) + 1)) + "}",
        r"      \toprule",
        f"      {header} \\\\",
        f"      {units} \\\\",
        r"      \midrule",
    ]
    for level in levels:
        part = tidy[tidy[within] == level].set_index("metric")
        cells = [
            _cell(part.at[m, "mean"], part.at[m, "sd"], decimals.get(m, 2), r"$\pm$")
            for m in metrics
        ]
        lines.append(f"      \\textbf{{{level}}} & " + " & ".join(cells) + r" \\")
    lines += [r"      \bottomrule", r"    \end{tabular}", r"  \end{center}", r"\end{table}", ""]
    return "\n".join(lines)


def _mean_sd(values: pd.Series) -> tuple[float, float, int]:
    v = values.astype(float).dropna()
    return (
        float(v.mean()) if len(v) else np.nan,
        float(v.std(ddof=1)) if len(v) > 1 else np.nan,
        len(v),
    )


def safety_table(
    cells: pd.DataFrame, *, within: str = "method", levels: Sequence[str] | None = None
) -> pd.DataFrame:
    """Return the Safety table: one row per method with :data:`SAFETY_TABLE_COLUMNS`.

    ``cells`` has one row per participant x method as built by
    :func:`analysis.stats.safety_cell_means`. ``entered_pct`` is pooled
    over the method's trials; ``n_participants`` counts the participants
    with trials under the method, ``depth_cm_n`` those who entered;
    ``deepest_cm`` and ``total_time_inside_s`` are over all its trials
    (``deepest_cm`` 0 and depth NaN without an entry).
    """
    levels = list(levels) if levels is not None else sorted(cells[within].astype(str).unique())
    rows = []
    for level in levels:
        part = cells[(cells[within].astype(str) == level) & (cells["n_trials"] > 0)]
        n_trials, n_entered = int(part["n_trials"].sum()), int(part["n_entered"].sum())
        pct_mean, pct_sd, n_part = _mean_sd(part["entered_pct"])
        depth_mean, depth_sd, depth_n = _mean_sd(part["depth_cm"])
        time_mean, time_sd, _ = _mean_sd(part["time_inside_s"])
        total = part["total_time_inside_s"].astype(float)
        rows.append(
            {
                within: level,
                "n_trials": n_trials,
                "n_entered": n_entered,
                "entered_pct": 100.0 * n_entered / n_trials if n_trials else np.nan,
                "n_participants": n_part,
                "entered_pct_mean": pct_mean,
                "entered_pct_sd": pct_sd,
                "depth_cm_n": depth_n,
                "depth_cm_mean": depth_mean,
                "depth_cm_sd": depth_sd,
                "deepest_cm": float(part["deepest_cm"].max()) if n_trials else np.nan,
                "time_inside_s_mean": time_mean,
                "time_inside_s_sd": time_sd,
                "total_time_inside_s": float(total.sum(skipna=False)) if n_trials else np.nan,
            }
        )
    return pd.DataFrame(rows, columns=[within, *SAFETY_TABLE_COLUMNS])


def _num(value: float, decimals: int) -> str:
    return f"{value:.{decimals}f}" if np.isfinite(value) else "n/a"


def _safety_cells(row: pd.Series, pm: str, pct: str) -> list[str]:
    """The text cells of one method of the Safety table."""
    if row["n_trials"] == 0:
        return ["no trials"] + ["n/a"] * 5
    entered = f"{row['n_entered']} / {row['n_trials']} ({row['entered_pct']:.1f} {pct})"
    if row["depth_cm_n"] == 0:
        depth = "no entry"
    else:
        depth = (
            f"{_cell(row['depth_cm_mean'], row['depth_cm_sd'], 2, pm)} (n = {row['depth_cm_n']})"
        )
    return [
        entered,
        _cell(row["entered_pct_mean"], row["entered_pct_sd"], 1, pm),
        depth,
        _num(row["deepest_cm"], 2),
        _cell(row["time_inside_s_mean"], row["time_inside_s_sd"], 3, pm),
        _num(row["total_time_inside_s"], 2),
    ]


SAFETY_HEADERS: tuple[str, ...] = (
    "Trials entered",
    "Entered per participant (%)",
    "Depth among entries (cm)",
    "Deepest (cm)",
    "Time inside per trial (s)",
    "Total time inside (s)",
)
_LATEX_SAFETY: tuple[tuple[str, str], ...] = (
    ("Entered", "(trials)"),
    ("Entered", r"(\% per participant)"),
    ("Depth", "(cm, entries)"),
    ("Deepest", "(cm)"),
    ("Time inside", "(s per trial)"),
    ("Total inside", "(s)"),
)


def safety_table_wide(
    table: pd.DataFrame, *, within: str = "method", pm: str = "±"
) -> pd.DataFrame:
    """Return the Safety table as text cells: a Method column and one per :data:`SAFETY_HEADERS`."""
    cells = [_safety_cells(row, pm, "%") for _, row in table.iterrows()]
    frame = pd.DataFrame(cells, columns=list(SAFETY_HEADERS))
    frame.insert(0, "Method", table[within].astype(str).to_list())
    return frame


def safety_table_markdown(table: pd.DataFrame, *, within: str = "method") -> str:
    """Return the Safety table as a GitHub Markdown table."""
    wide = safety_table_wide(table, within=within)
    return cast(str, wide.to_markdown(index=False, disable_numparse=True))


def safety_table_csv(table: pd.DataFrame) -> str:
    """Return the Safety table as CSV, unrounded (:data:`SAFETY_TABLE_COLUMNS`)."""
    return cast(str, table.to_csv(index=False))


def safety_table_latex(
    table: pd.DataFrame,
    *,
    within: str = "method",
    caption: str = "Safety: entries of the gripper centre into the obstacle",
    label: str = "tab:safety",
) -> str:
    """Return the Safety table as a LaTeX table (booktabs), laid out like Table I."""
    header = " & ".join(rf"\textbf{{{name}}}" for name, _ in (("Method", ""), *_LATEX_SAFETY))
    units = " & ".join(["", *(unit for _, unit in _LATEX_SAFETY)])
    lines = [
        r"\begin{table}[h]",
        r"  \begin{center}",
        f"    \\caption{{{caption}}}",
        f"    \\label{{{label}}}",
        "    \\begin{tabular}{" + "|".join("c" * (len(SAFETY_HEADERS) + 1)) + "}",
        r"      \toprule",
        f"      {header} \\\\",
        f"      {units} \\\\",
        r"      \midrule",
    ]
    for _, row in table.iterrows():
        cells = _safety_cells(row, r"$\pm$", r"\%")
        lines.append(f"      \\textbf{{{row[within]}}} & " + " & ".join(cells) + r" \\")
    lines += [r"      \bottomrule", r"    \end{tabular}", r"  \end{center}", r"\end{table}", ""]
    return "\n".join(lines)

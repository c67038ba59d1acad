"""Table I of the paper (mean +- SD per method) as a tidy frame, Markdown, LaTeX and CSV.

The mean and SD of a method are taken over the participants' means for that
method (the unit of the repeated-measures design), SD with ddof = 1; ``n``
is the number of participants with a value.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import cast

import numpy as np
import pandas as pd

from analysis.metrics import METRIC_LABELS, METRIC_UNITS, METRICS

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

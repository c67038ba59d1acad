"""What ``study calibrate`` writes: the population file, the fit's report, its table and figure.

- ``population.toml``: a ``[simulation.population]`` table of every trait
  (the fitted ones and the base population's others), what ``study dry-run
  --population`` and a protocol's own table take;
- ``<name>.md`` (beside ``<name>.toml``): how the fit was made and, per statistic, the values it
  was fitted to beside the calibrated simulation's; each participant's
  fitted traits;
- ``<name>.csv``: that comparison as a table;
- ``<name>.png`` (and ``.pdf``): per statistic, the participants' means
  of both sides.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np

from study.calibration.calibrate import Calibration
from study.calibration.fit import ASSIST_TRAITS, DC_TRAITS
from study.participants.traits import PopulationSpec


def population_toml(cal: Calibration) -> str:
    """The ``[simulation.population]`` table of ``cal``'s population, with a header of comments."""
    fitted = set(cal.fitted)
    lines = [
        f"# Simulated participants calibrated by `study calibrate` from {cal.source}",
        f"# (methods {', '.join(cal.methods)}).",
        f"# Fitted: {', '.join(cal.fitted)}.",
        *(
            [f"# Kept from {cal.kept_from} (fitted there): {', '.join(DC_TRAITS)}."]
            if cal.kept_from is not None
            else []
        ),
        "# Every other trait is the base population's. Use it with",
        "#   study dry-run --population population.toml",
        "",
        "[simulation.population]",
    ]
    se = {n: e for ref in cal.refinements for n, e in zip(ref.names, ref.se, strict=True)}
    for f in fields(PopulationSpec):
        d = asdict(getattr(cal.population, f.name))
        mark = "  # fitted" if f.name in fitted else ""
        if cal.kept_from is not None and f.name in DC_TRAITS:
            mark = f"  # kept from {cal.kept_from}"
        if f.name in se:
            mark += f", standard error of the mean {_num(se[f.name])}"
        lines.append(
            f"{f.name} = {{ mean = {_num(d['mean'])}, sd = {_num(d['sd'])},"
            f" min = {_num(d['min'])}, max = {_num(d['max'])},"
            f' distribution = "{d["distribution"]}" }}{mark}'
        )
    text = "\n".join(lines) + "\n"
    # What is written is read back as `study dry-run --population` reads it.
    PopulationSpec.from_mapping(tomllib.loads(text)["simulation"]["population"])
    return text


def _num(x: float) -> str:
    return repr(float(f"{float(x):.6g}"))


def _fmt(x: float, digits: int = 2) -> str:
    return "–" if not math.isfinite(x) else f"{x:.{digits}f}"


def report_markdown(cal: Calibration) -> str:
    """The fit's report (module docstring)."""
    out = [f"# Calibration of simulated participants: {cal.source}", ""]
    if cal.table_row is not None:
        row = cal.table_row
        out += [
            f"Fitted to the published {row.method} row of Table I ({row.participants}"
            " participants): the population means of "
            + ", ".join(f"`{n}`" for n in cal.fitted)
            + f" and one factor on their SDs ({_fmt(cal.sd_factor or math.nan)} x the base"
            " population's), by the emulator (study/calibration/fit.py). No other method's"
            " numbers entered the fit.",
            "",
        ]
    else:
        out += [
            f"Fitted to {len(cal.fits)} participants' completed trials of"
            f" {', '.join(cal.methods)}: each participant's "
            + ", ".join(f"`{n}`" for n in cal.fitted)
            + " by simulated method of moments against an emulator of the task"
            " (study/calibration/fit.py), then the population's mean and SD per trait.",
            "",
        ]
        if cal.kept_from is not None:
            out += [
                "The traits without assistance ("
                + ", ".join(f"`{n}`" for n in DC_TRAITS)
                + f") were kept as {cal.kept_from} gives them (fitted there, see its report),"
                " not fitted here; the check below draws them from that population too.",
                "",
            ]
        if not any(n in ASSIST_TRAITS for n in cal.fitted):
            out += [
                "Only direct control was fitted: the traits that involve assistance"
                f" ({', '.join(ASSIST_TRAITS)}) are the base population's.",
                "",
            ]
        if cal.left_out:
            out += [
                "Left out (too few completed direct-control trials): "
                + ", ".join(cal.left_out)
                + ".",
                "",
            ]
    out += [
        f"Simulated trials: {cal.design_trials} for the emulator's design,"
        f" {cal.check_trials} for the check below (a cohort drawn from the calibrated"
        " population, playing the same methods and environments).",
        "",
        "## Fitted against calibrated simulation",
        "",
        "Mean ± SD over participants of each participant's mean.",
        "",
    ]
    frame = cal.check.frame()
    has_emulated = "emulated_mean" in frame
    head = "| statistic | unit | fitted to | calibrated simulation |"
    rule = "|:--|:--|--:|--:|"
    if has_emulated:
        head += " emulated |"
        rule += "--:|"
    if "emulator_r2" in frame:
        head += " emulator R² |"
        rule += "--:|"
    out += [head, rule]
    for r in cal.check.rows:
        line = (
            f"| {r['statistic']} | {r['unit']} | {_fmt(r['pilot_mean'])} ± {_fmt(r['pilot_sd'])}"
            f" | {_fmt(r['simulated_mean'])} ± {_fmt(r['simulated_sd'])} |"
        )
        if has_emulated:
            line += f" {_fmt(r['emulated_mean'])} ± {_fmt(r['emulated_sd'])} |"
        if "emulator_r2" in r:
            line += f" {_fmt(r['emulator_r2'])} |"
        out.append(line)
    out += ["", "## Calibrated population (fitted traits)", ""]
    se = {n: e for ref in cal.refinements for n, e in zip(ref.names, ref.se, strict=True)}
    for ref in cal.refinements:
        out += [
            f"The means of {', '.join(ref.names)} were refined on simulated cohorts with common"
            f" random numbers ({len(ref.path) - 1} cohort(s) after the start and the slopes,"
            f" {ref.trials} trials; cost, the whitened squared distance to the fitted-to means"
            f" over {ref.matched} statistics: {' -> '.join(f'{c:.1f}' for _, c in ref.path)};"
            " the lowest kept).",
            "",
        ]
    if se:
        out += [
            "± is the standard error of a mean that the noise of the fitted-to data and of the"
            " cohorts leaves (a bootstrap over the cohorts' participants and the fitted-to"
            " data's noise, the slopes' noise included): a trait whose error is a large share"
            " of its range is one these data barely tell.",
            "",
        ]
        if any(n in ASSIST_TRAITS for n in se):
            out += [
                "The standard errors of the traits of assistance can understate their"
                " uncertainty: they take the direct-control traits as fitted, and a pilot of"
                " 16 barely tells the two apart (both raise the disagreement with the"
                " assistance). In the recorded parameter-recovery runs their fits were 14-20 %"
                " of their ranges and 1.2 to 4.3 of these errors off (benchmarks/RESULTS.md,"
                " parameter recovery).",
                "",
            ]
    out += ["| trait | mean | ± | sd | min | max |", "|:--|--:|--:|--:|--:|--:|"]
    for name in cal.fitted:
        d = getattr(cal.population, name)
        err = f"{se[name]:.2g}" if name in se else "–"
        out.append(f"| {name} | {d.mean:.4g} | {err} | {d.sd:.4g} | {d.min:.4g} | {d.max:.4g} |")
    if cal.fits:
        out += ["", "## Each participant's fitted traits (± standard error)", ""]
        out += ["| participant | " + " | ".join(cal.fitted) + " |"]
        out += ["|:--|" + "--:|" * len(cal.fitted)]
        for f in cal.fits:
            cells = [f"{v:.3g} ± {s:.2g}" for v, s in zip(f.values, f.se, strict=True)]
            out.append(f"| {f.participant} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def save_figure(cal: Calibration, path: Path) -> list[Path]:
    """Per statistic, the participants' means of the pilot (dots) and the simulation (box)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from analysis.figures import save_figure as save

    stats = [r["statistic"] for r in cal.check.rows]
    n = len(stats)
    cols = min(4, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.0 * cols, 1.9 * rows), squeeze=False)
    for ax, stat, r in zip(axes.flat, stats, cal.check.rows, strict=False):
        sim = [v for side, _, s, v in cal.check.points if side == "simulated" and s == stat]
        pilot = [v for side, _, s, v in cal.check.points if side == "pilot" and s == stat]
        sim = [v for v in sim if math.isfinite(v)]
        pilot = [v for v in pilot if math.isfinite(v)]
        if sim:
            ax.boxplot([sim], positions=[1.0], widths=0.5, showfliers=False)
        if pilot:
            jitter = np.linspace(-0.08, 0.08, len(pilot)) if len(pilot) > 1 else [0.0]
            ax.scatter(np.array(jitter) + 0.3, pilot, s=12, color="#E69F00", zorder=3)
        elif math.isfinite(r["pilot_mean"]):  # a published row: mean ± SD
            ax.errorbar([0.3], [r["pilot_mean"]], yerr=[r["pilot_sd"]], fmt="o", color="#E69F00")
        ax.set_xticks([0.3, 1.0], ["fitted to", "simulated"], fontsize=6)
        unit = f" ({r['unit']})" if r["unit"] else ""
        ax.set_title(stat + unit, fontsize=7)
        ax.tick_params(labelsize=6)
        ax.set_xlim(-0.2, 1.5)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.tight_layout()
    return save(fig, path, formats=("png", "pdf"))


def write_outputs(cal: Calibration, population_path: Path) -> list[Path]:
    """Write the population file, and beside it the report, table and figure (same name)."""
    stem = population_path.with_suffix("")
    population_path.write_text(population_toml(cal), encoding="utf-8")
    report = stem.with_name(stem.name + ".md")
    report.write_text(report_markdown(cal), encoding="utf-8")
    table = stem.with_name(stem.name + ".csv")
    cal.check.frame().to_csv(table, index=False)
    figures = save_figure(cal, stem)
    return [population_path, report, table, *figures]

"""NG's ablation: speed laws x augmentations in simulated cohorts, its command fields, its sampling.

Run (everything: about 10 minutes on 2 shared cores, 8 of them the cohorts)::

    OPENBLAS_NUM_THREADS=1 python benchmarks/ng_ablation.py
    OPENBLAS_NUM_THREADS=1 python benchmarks/ng_ablation.py --participants 16 --sets 1 \\
        --workers 2 --out benchmarks/out/ng_ablation/ [--design pair|full] [--arms a,b,...]
    OPENBLAS_NUM_THREADS=1 python benchmarks/ng_ablation.py --figures-only
    OPENBLAS_NUM_THREADS=1 python benchmarks/ng_ablation.py --sampling-only [--seeds 100]

1. **Cohorts.** The paper's protocol (protocols/ngsc_2020.toml) with
   ``--participants`` x ``--sets`` (default 16 x 1) runs as
   `study.runtime.dryrun.dry_run` once per arm, each arm a variant of the
   protocol's TOML text that changes only NG's parameters
   (``[controllers.fisher]`` and ``[controllers.natural_gradient]``), parsed
   by `study.config.protocol.parse_protocol_text` like a user's file and
   written beside its database (``<out>/cohorts/<design>-<arm>/protocol.toml``). The
   arms: the three speed laws (``metric``, ``user``, ``attenuate``) x the
   three augmentations (``points``, the protocol's; ``targets`` with
   ``augment_gain = 2.0``, protocol 1.1.0's; ``off``) at the polar sample
   design, plus protocol 1.1.0's NG (``attenuate`` + ``targets`` + the
   ``gaussian`` design) and the default with the ``gaussian`` design. Each
   cohort is analysed by `analysis.report.analyze` (figures off) in
   ``<out>/cohorts/.../report``: Table I (timeouts left out, mean ± SD
   over the participants' means) and the safety measures (every completed
   trial: entered, deepest entry, time inside; `analysis.metrics`).

   *Same participants in every arm.* A simulated participant's traits come
   from ``[protocol seed, participant number]``, each trial's noise from
   ``[protocol seed, participant number, schedule index, 1]`` (every attempt
   of a trial the same), every
   trial's controller seed (NG's sample design) from the protocol seed
   (`study.runtime.dryrun`, `study.design.schedule`), and the schedule
   (method and environment orders) from the seed and ``[design]``. The arms
   differ only in NG's tables, which enter none of these. Two designs:

   - ``--design pair`` (default): a 4-method baseline cohort, the protocol
     as it is, once (DC, LB and OA are reported from it, and its NG as the
     default arm "in the 4-method schedule"); then every arm with
     ``design.methods = ["DC", "NG"]`` (a 2-row Williams square, so 16
     participants still balance; the labels cut to the two). Every arm
     runs the same pair schedule: NG's trial k of participant p is in the
     same environment, at the same place in the same environment order,
     with the same noise and traits in every arm, and the arms' DC trials
     are the same trials (checked: identical metrics). The pair schedule
     is not the 4-method one, so an arm's NG and the baseline's DC, LB, OA
     are the same participants (traits) over the same environments (each
     once per method and set) with other noise draws and another order:
     a comparison of participant means, not of paired trials. The
     baseline's NG against the pair default arm shows how much that draw
     alone moves NG's figures. About 40 % fewer trials than ``full``.
   - ``--design full``: every arm runs the 4-method schedule, the default
     arm is the baseline itself, and NG's trials are the very trials of
     the baseline's NG schedule in every arm; DC, LB and OA then run again
     in every arm (checked identical to the baseline's).

   Practice trials (not analysed) run as the protocol says in both; a
   simulated participant does not learn, so order matters only through
   the seeds.

   Output: ``<out>/ng_ablation.md`` (Table I beside the paper's Table I,
   the safety table, and each arm's NG against the default arm paired over
   participants) and ``<out>/ng_ablation.csv`` (one row per arm and method,
   unrounded; the paper's rows too). ``--resume`` keeps finished cohorts'
   databases (the dry-run then runs only what is missing); without it each
   arm's folder is made afresh.

2. **Fields** (``<out>/fields_pole.png``, ``<out>/fields_goal.png``): the
   executed command of each speed law in E1's pick phase (beliefs over its
   two objects from the start, the start's yaw, the protocol's ComputeFisher
   and controller seed, the shipped network), on a 41 x 41 grid of 16 cm
   around the pole (the user pushing toward the pole's centre) and around
   the target object (the user pushing toward +x): the colour is
   ``|u| / |a|``, the arrows ``u`` (black) over ``a`` (grey), one panel per
   law, and a fourth panel with the turn angle from ``a`` to ``u``, which
   is the same for the three laws (all point along ``F^-1 a``).

3. **Sampling stability** (``<out>/ng_sampling.{md,csv}``): on the 1,000
   states of ``benchmarks/ngsc_step.py``'s ``make_cases(1000, 0)`` (40 %
   within 10 cm of the pole), NG with the shipped network and the
   protocol's parameters, one controller per seed 0..99 (its sample design
   drawn from the seed); consecutive seeds (0, 1), (2, 3), ... make 50
   pairs. Per pair and state, the executed planar command's change ``du``
   relative to the user's planar command, ``|du| / |a|``, and to the
   larger command, ``|du| / max(|u_1|, |u_2|)``: median and 90th
   percentile over the 50,000, for the ``gaussian`` and ``polar`` designs
   under the ``metric`` and ``attenuate`` laws (and protocol 1.1.0's NG,
   ``gaussian`` + ``targets`` + ``attenuate``), over all states and over
   those within 10 cm of the pole.

The figures go to benchmarks/RESULTS.md by hand, with this command.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import subprocess
import sys
import time
import tomllib
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
import pandas as pd
import tomli_w

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ngsc_step import make_cases

import analysis.metrics as metrics_module
from analysis.load import load_study
from analysis.metrics import METRIC_LABELS, METRIC_UNITS, METRICS
from analysis.report import AnalysisResult, analyze
from analysis.tables import DEFAULT_DECIMALS, SAFETY_HEADERS
from ngsc import ControllerParams, StepContext, make_controller, signed_distance
from ngsc.controllers import SpeedLaw, speed_law
from ngsc.policy import RobotPolicy
from study.config.protocol import DEFAULT_PROTOCOL, ProtocolFile, load_protocol, parse_protocol_text
from study.runtime.dryrun import dry_run

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks" / "out" / "ng_ablation"
LAWS: tuple[SpeedLaw, ...] = ("metric", "user", "attenuate")
AUGMENTATIONS: tuple[str, ...] = ("points", "targets", "off")
OTHERS: tuple[str, ...] = ("DC", "LB", "OA")
#: protocol 1.1.0's augmentation gain of the "targets" mode
OLD_TARGETS_GAIN = 2.0
#: Oh, Wu, Toussaint, Mainprice, "Natural Gradient Shared Control", RO-MAN 2020,
#: Table I ("User study results: Mean and standard deviation", 16 participants,
#: 3 sets): per method, (mean, SD) of duration (s), travel distance (cm),
#: minimum proximity (cm) and cosine distance (x 1e-2), as printed.
PAPER_TABLE_I: dict[str, tuple[tuple[str, str], ...]] = {
    "DC": (("14.1", "3.5"), ("163.0", "26.2"), ("5.5", "1.8"), ("0.4", "0.25")),
    "NG": (("12.7", "2.8"), ("155.2", "20.5"), ("7.4", "1.0"), ("6.6", "1.0")),
    "LB": (("15.2", "4.0"), ("148.0", "14.6"), ("6.6", "1.1"), ("19.2", "5.2")),
    "OA": (("16.5", "4.2"), ("191.2", "40.4"), ("6.5", "0.9"), ("1.5", "0.6")),
}
PAPER_REFERENCE = (
    'Oh, Wu, Toussaint, Mainprice, "Natural Gradient Shared Control", RO-MAN 2020, Table I'
)
#: a sample is inside the obstacle below this surface distance (analysis.metrics.ENTRY_EPS_M)
ENTRY_EPS_M = 1e-9


# --------------------------------------------------------------------------- arms


@dataclass(frozen=True)
class Arm:
    """One NG configuration: a speed law, an augmentation and a sample design."""

    law: SpeedLaw
    augment: str
    sampling: str = "polar"
    note: str = ""

    @property
    def slug(self) -> str:
        return f"{self.law}-{self.augment}-{self.sampling}"

    @property
    def name(self) -> str:
        return f"{self.law} / {self.augment} / {self.sampling}"

    def fisher(self) -> dict[str, Any]:
        """The ``[controllers.fisher]`` values this arm sets (the rest stay the protocol's)."""
        values: dict[str, Any] = {"sampling": self.sampling}
        if self.augment == "off":
            values["augment"] = False
        elif self.augment == "targets":
            values.update(augment=True, augment_mode="targets", augment_gain=OLD_TARGETS_GAIN)
        else:
            values.update(augment=True, augment_mode="points")
        return values


DEFAULT_ARM = Arm("metric", "points", "polar", "protocol 1.2.0's NG")
ARMS: tuple[Arm, ...] = (
    *(
        DEFAULT_ARM if (law, aug) == ("metric", "points") else Arm(law, aug)
        for law in LAWS
        for aug in AUGMENTATIONS
    ),
    Arm("attenuate", "targets", "gaussian", "protocol 1.1.0's NG"),
    Arm("metric", "points", "gaussian"),
)


def variant_text(
    base: ProtocolFile, arm: Arm | None, methods: Sequence[str], participants: int, sets: int
) -> str:
    """The protocol's TOML with this arm's NG tables, ``methods`` and the cohort's size."""
    data = tomllib.loads(base.toml_text)
    data["design"].update(participants=participants, sets=sets, methods=list(methods))
    data["labels"] = {m: data["labels"][m] for m in methods}
    controllers = data.setdefault("controllers", {})
    what = "the protocol's NG"
    if arm is not None:
        controllers.setdefault("fisher", {}).update(arm.fisher())
        controllers.setdefault("natural_gradient", {})["speed_law"] = arm.law
        what = f"NG arm {arm.name}"
    header = (
        f"# benchmarks/ng_ablation.py: {base.source_path} with design.participants ="
        f" {participants}, design.sets = {sets}, design.methods = {list(methods)}; {what}\n"
    )
    return header + tomli_w.dumps(data)


# --------------------------------------------------------------------------- cohorts


@dataclass
class Cohort:
    """One dry-run and its analysis."""

    label: str
    arm: Arm | None
    design: str
    report: AnalysisResult
    #: per completed, non-practice trial: identifiers, metrics, outcome, safety
    trials: pd.DataFrame
    #: wall time of the dry-run and of its analysis (s)
    wall_s: float
    analysis_s: float
    n_trials: int
    warnings: list[str] = field(default_factory=list)


def run_cohort(
    label: str,
    arm: Arm | None,
    design: str,
    text: str,
    folder: Path,
    workers: int,
    resume: bool,
) -> Cohort:
    """Run (or resume) the dry-run of ``text`` in ``folder`` and analyse it."""
    if folder.exists() and not resume:
        shutil.rmtree(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "protocol.toml"
    path.write_text(text)
    pf = parse_protocol_text(text, str(path.resolve()))
    notes: list[str] = []

    def echo(message: str) -> None:
        if message.startswith("WARNING"):
            notes.append(message)

    t0 = time.perf_counter()
    result = dry_run(pf, folder, workers=workers, analyze=False, echo=echo)
    t1 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        report = analyze(result.db_url, folder / "report", figures=False, echo=echo)
    trials = per_trial(report, result.db_url)
    t2 = time.perf_counter()
    return Cohort(label, arm, design, report, trials, t1 - t0, t2 - t1, len(trials), notes)


def per_trial(report: AnalysisResult, db_url: str) -> pd.DataFrame:
    """The report's trial metrics with the safety measures (from the analysis if it has them)."""
    tm = report.trial_metrics.copy()
    safety = getattr(metrics_module, "SAFETY_METRICS", None)
    if safety is None or not set(safety) <= set(tm.columns):
        tm = tm.drop(columns=[c for c in ("entered", "depth_cm", "time_inside_s") if c in tm])
        tm = tm.merge(safety_from_samples(db_url), on="trial_id", how="left")
    tm["entered"] = tm["entered"].astype("boolean")
    return tm


def safety_from_samples(db_url: str) -> pd.DataFrame:
    """Per trial: entered, depth (cm), time inside (s), from the samples' obstacle distance.

    The definitions of `analysis.metrics` (the gripper centre inside when the
    surface distance is below -1 nm; a sample lasts until the next one, the
    last as long as the one before), for an analysis that has no safety
    measures yet.
    """
    samples = load_study(db_url).samples
    rows = []
    for tid, s in samples.groupby("trial_id", sort=True):
        d = s["obstacle_distance_m"].to_numpy(dtype=float)
        t = s["t_s"].to_numpy(dtype=float)
        inside = d < -ENTRY_EPS_M
        step = np.diff(t)
        duration = np.r_[step, step[-1] if len(step) else np.nan]
        entered = bool(inside.any())
        rows.append(
            {
                "trial_id": tid,
                "entered": entered,
                "depth_cm": 100.0 * max(-float(np.nanmin(d)), 0.0) if entered else 0.0,
                "time_inside_s": float(duration[inside].sum()) if entered else 0.0,
            }
        )
    return pd.DataFrame(rows, columns=["trial_id", "entered", "depth_cm", "time_inside_s"])


@dataclass(frozen=True)
class Row:
    """One method of one cohort: Table I, outcomes and safety."""

    source: str
    arm: str
    method: str
    design: str
    #: metric -> (mean, sd, n) over participants
    table: dict[str, tuple[float, float, int]]
    n_trials: int
    n_success: int
    n_timeout: int
    safety: dict[str, float]
    note: str = ""


def _mean_sd(values: pd.Series) -> tuple[float, float, int]:
    v = values.astype(float).dropna()
    mean = float(v.mean()) if len(v) else math.nan
    sd = float(v.std(ddof=1)) if len(v) > 1 else math.nan
    return mean, sd, len(v)


def safety_summary(trials: pd.DataFrame) -> dict[str, float]:
    """The Safety table's figures of one method (`analysis.tables.safety_table`'s definitions).

    Over every completed trial with a distance: pooled entries, the share
    per participant (mean ± SD over participants), the depth among entries
    (mean ± SD over the participants who entered of their mean depth), the
    deepest entry, the time inside per trial (mean ± SD over participants)
    and in total.
    """
    known = trials[trials["entered"].notna()].copy()
    known["entered_f"] = known["entered"].astype(bool).astype(float)
    known["depth_entry"] = known["depth_cm"].astype(float).where(known["entered"].astype(bool))
    per = known.groupby("participant").agg(
        pct=("entered_f", "mean"),
        depth=("depth_entry", "mean"),
        inside=("time_inside_s", "mean"),
    )
    n, k = len(known), int(known["entered_f"].sum())
    pct_m, pct_sd, _ = _mean_sd(100.0 * per["pct"])
    depth_m, depth_sd, depth_n = _mean_sd(per["depth"])
    time_m, time_sd, _ = _mean_sd(per["inside"])
    return {
        "n_trials": float(n),
        "n_entered": float(k),
        "entered_pct": 100.0 * k / n if n else math.nan,
        "entered_pct_mean": pct_m,
        "entered_pct_sd": pct_sd,
        "depth_cm_mean": depth_m,
        "depth_cm_sd": depth_sd,
        "depth_cm_n": float(depth_n),
        "deepest_cm": float(known["depth_cm"].max()) if n else math.nan,
        "time_inside_s_mean": time_m,
        "time_inside_s_sd": time_sd,
        "total_time_inside_s": float(known["time_inside_s"].astype(float).sum()),
    }


def method_row(cohort: Cohort, method: str, source: str, arm: str, note: str = "") -> Row:
    tidy = cohort.report.table_one
    part = tidy[tidy["method"] == method].set_index("metric")
    table = {
        m: (float(part.at[m, "mean"]), float(part.at[m, "sd"]), int(part.at[m, "n"]))
        for m in METRICS
    }
    trials = cohort.trials[cohort.trials["method"] == method]
    return Row(
        source=source,
        arm=arm,
        method=method,
        design=cohort.design,
        table=table,
        n_trials=len(trials),
        n_success=int(trials["success"].sum()),
        n_timeout=int(trials["timeout"].sum()),
        safety=safety_summary(trials),
        note=note,
    )


def identical_others(reference: Cohort, cohort: Cohort) -> tuple[bool, int]:
    """Whether the non-NG trials of ``cohort`` equal the reference's (metrics, outcome, safety)."""
    key = ["participant", "set_index", "episode_index", "attempt", "method", "environment"]
    cols = [*METRICS, "outcome", "entered", "depth_cm", "time_inside_s", "n_samples"]
    a = reference.trials[reference.trials["method"] != "NG"].set_index(key)[cols].sort_index()
    b = cohort.trials[cohort.trials["method"] != "NG"].set_index(key)[cols]
    b = b.reindex(a.index)
    same = a.astype(object).where(a.notna(), None).equals(b.astype(object).where(b.notna(), None))
    return same, len(a)


def paired_against(default: Cohort, cohort: Cohort) -> dict[str, tuple[float, float, int]]:
    """Per metric: mean ± SD over participants of (arm - default) of NG's participant means."""

    def ng(c: Cohort) -> pd.DataFrame:
        cm = c.report.cell_means
        return cm[cm["method"] == "NG"].set_index("participant")[list(METRICS)]

    diff = ng(cohort) - ng(default)
    return {m: _mean_sd(diff[m]) for m in METRICS}


# --------------------------------------------------------------------------- tables


def _fmt(value: float, decimals: int) -> str:
    return f"{value:.{decimals}f}" if math.isfinite(value) else "n/a"


def _cell(mean: float, sd: float, decimals: int) -> str:
    if not math.isfinite(mean):
        return "n/a"
    return f"{mean:.{decimals}f} ± {_fmt(sd, decimals)}"


def _markdown(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return lines


def _arm_label(row: Row) -> str:
    label = row.arm if row.arm else "—"
    return f"{label} ({row.note})" if row.note else label


def table_one_lines(rows: Sequence[Row]) -> list[str]:
    header = [
        "Source",
        "Method",
        "NG arm (law / augmentation / sampling)",
        *(f"{METRIC_LABELS[m]} ({METRIC_UNITS[m]})" for m in METRICS),
        "Success",
    ]
    body: list[list[str]] = []
    for method, values in PAPER_TABLE_I.items():
        cells = [f"{mean} ± {sd}" for mean, sd in values]
        body.append(["paper", method, "—", *cells, "—"])
    for r in rows:
        cells = [_cell(*r.table[m][:2], DEFAULT_DECIMALS[m]) for m in METRICS]
        body.append([r.source, r.method, _arm_label(r), *cells, f"{r.n_success} / {r.n_trials}"])
    return _markdown(header, body)


def safety_lines(rows: Sequence[Row]) -> list[str]:
    header = ["Method", "NG arm", *SAFETY_HEADERS]
    body = []
    for r in rows:
        s = r.safety
        entered = f"{int(s['n_entered'])} / {int(s['n_trials'])} ({s['entered_pct']:.1f} %)"
        depth = (
            f"{_cell(s['depth_cm_mean'], s['depth_cm_sd'], 2)} (n = {int(s['depth_cm_n'])})"
            if s["depth_cm_n"]
            else "no entry"
        )
        body.append(
            [
                f"{r.method} ({r.source})" if r.source != "simulated" else r.method,
                _arm_label(r),
                entered,
                _cell(s["entered_pct_mean"], s["entered_pct_sd"], 1),
                depth,
                _fmt(s["deepest_cm"], 2),
                _cell(s["time_inside_s_mean"], s["time_inside_s_sd"], 3),
                _fmt(s["total_time_inside_s"], 2),
            ]
        )
    return _markdown(header, body)


def paired_lines(diffs: dict[str, dict[str, tuple[float, float, int]]]) -> list[str]:
    header = ["NG arm", *(f"Δ {METRIC_LABELS[m]} ({METRIC_UNITS[m]})" for m in METRICS)]
    body = []
    for arm, d in diffs.items():
        body.append([arm, *(_cell(*d[m][:2], DEFAULT_DECIMALS[m]) for m in METRICS)])
    return _markdown(header, body)


def csv_frame(rows: Sequence[Row]) -> pd.DataFrame:
    records: list[dict[str, Any]] = []
    for method, values in PAPER_TABLE_I.items():
        rec: dict[str, Any] = {"source": "paper", "arm": "", "method": method, "design": ""}
        for m, (mean, sd) in zip(METRICS, values, strict=True):
            rec.update({f"{m}_mean": float(mean), f"{m}_sd": float(sd), f"{m}_n": 16})
        records.append(rec)
    for r in rows:
        rec = {"source": r.source, "arm": r.arm, "method": r.method, "design": r.design}
        if r.arm:
            law, aug, sampling = r.arm.split(" / ")
            rec.update(speed_law=law, augmentation=aug, sampling=sampling)
        for m in METRICS:
            m_mean, m_sd, m_n = r.table[m]
            rec.update({f"{m}_mean": m_mean, f"{m}_sd": m_sd, f"{m}_n": m_n})
        rec.update(n_trials=r.n_trials, n_success=r.n_success, n_timeout=r.n_timeout)
        rec.update({f"safety_{k}": v for k, v in r.safety.items()})
        rec["note"] = r.note
        records.append(rec)
    return pd.DataFrame(records)


def _command() -> str:
    """The command line that ran, as the docstring writes it."""
    return " ".join(["OPENBLAS_NUM_THREADS=1 python benchmarks/ng_ablation.py", *sys.argv[1:]])


def _git_state() -> str:
    try:
        head = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return f"{head}{' with uncommitted changes' if dirty else ''}"


def run_cohorts(args: argparse.Namespace, base: ProtocolFile, out: Path) -> list[str]:
    """Section 1: every arm's cohort; returns the Markdown lines (also written to disk)."""
    arms = [a for a in ARMS if not args.arms or a.slug in args.arms]
    full = ["DC", "NG", "LB", "OA"]
    methods = full if args.design == "full" else ["DC", "NG"]
    p, s = args.participants, args.sets
    say = print
    say(
        f"cohorts: {p} participants x {s} set(s), design {args.design}, {len(arms)} NG arm(s),"
        f" {args.workers} workers, into {out / 'cohorts'}"
    )
    t_all = time.perf_counter()
    cohorts: dict[str, Cohort] = {}

    def run(label: str, arm: Arm | None, design: str, design_methods: list[str]) -> Cohort:
        text = variant_text(base, arm, design_methods, p, s)
        folder = out / "cohorts" / (label if arm is None else f"{design}-{label}")
        c = run_cohort(label, arm, design, text, folder, args.workers, args.resume)
        say(
            f"  {label:28} {c.n_trials:4d} trials analysed, dry-run {c.wall_s:6.1f} s,"
            f" analysis {c.analysis_s:5.1f} s"
        )
        for note in c.warnings:
            say(f"    {note}")
        return c

    baseline = run("baseline", None, "full", full)
    for arm in arms:
        if args.design == "full" and arm == DEFAULT_ARM:
            cohorts[arm.slug] = baseline
            continue
        cohorts[arm.slug] = run(arm.slug, arm, args.design, methods)
    wall = time.perf_counter() - t_all

    rows = [method_row(baseline, m, "simulated", "") for m in OTHERS]
    if args.design == "pair":
        first = next(iter(cohorts.values()))
        rows.append(method_row(first, "DC", "simulated", "", "pair schedule"))
        rows.append(
            method_row(
                baseline, "NG", "simulated", DEFAULT_ARM.name, "protocol 1.2.0's NG, 4-method"
            )
        )
    rows += [method_row(cohorts[a.slug], "NG", "simulated", a.name, a.note) for a in arms]

    checks = []
    reference = baseline if args.design == "full" else next(iter(cohorts.values()))
    for slug, c in cohorts.items():
        if c is reference:
            continue
        same, n = identical_others(reference, c)
        checks.append((slug, same, n))
    default = cohorts.get(DEFAULT_ARM.slug)
    diffs = {}
    if default is not None:
        diffs = {a.name: paired_against(default, cohorts[a.slug]) for a in arms if a != DEFAULT_ARM}

    n_runs = len({id(c) for c in [baseline, *cohorts.values()]})
    lines = [
        "# NG ablation: speed laws x augmentations, simulated cohorts",
        "",
        f"Command: `{_command()}` ({time.strftime('%Y-%m-%d %H:%M')}, tree {_git_state()}).",
        f"{p} simulated participants x {s} set(s) per cohort, design `{args.design}`"
        f" (methods {methods} per arm), {n_runs} cohorts, {wall:.0f} s in all"
        f" ({args.workers} workers). Base protocol {base.source_path} ({base.short_hash},"
        f" version {base.protocol.version}).",
        "",
        "Table I: mean ± SD over participants of their mean over successful trials (timeouts"
        " left out); Success: successful / completed trials. DC, LB and OA are the baseline"
        " cohort's (the protocol as is, 4 methods)"
        + (
            "; the NG arms and the DC row marked 'pair schedule' are from the DC + NG"
            " cohorts, one per arm"
            if args.design == "pair"
            else ""
        )
        + f". The paper's rows: {PAPER_REFERENCE} (16 people, 3 sets).",
        "",
        *table_one_lines(rows),
        "",
        "Safety (the gripper centre inside the pole; every completed trial, timeouts included;"
        " the definitions of analysis.metrics and analysis.tables.safety_table):",
        "",
        *safety_lines(rows),
        "",
    ]
    if diffs:
        lines += [
            "Each NG arm against the default arm (metric / points / polar), paired over"
            " participants: mean ± SD over participants of (arm - default) of their NG means.",
            "",
            *paired_lines(diffs),
            "",
        ]
    if checks:
        what = (
            "DC, LB and OA trials against the baseline's"
            if args.design == "full"
            else "DC trials against the first pair cohort's"
        )
        bad = [slug for slug, same, _ in checks if not same]
        lines.append(
            f"{what}: "
            + (
                f"identical in every arm ({checks[0][2]} trials each: metrics, outcome, safety)."
                if not bad
                else f"DIFFERENT in {', '.join(bad)}."
            )
        )
    timing_rows, seen = [], set()
    for c in [baseline, *cohorts.values()]:
        if id(c) not in seen:  # the baseline is the default arm in the full design
            seen.add(id(c))
            timing_rows.append([c.label, str(c.n_trials), f"{c.wall_s:.1f}", f"{c.analysis_s:.1f}"])
    lines += ["", "Run time per cohort (wall clock):", ""]
    lines += _markdown(["cohort", "analysed trials", "dry-run (s)", "analysis (s)"], timing_rows)
    (out / "ng_ablation.md").write_text("\n".join(lines) + "\n")
    csv_frame(rows).to_csv(out / "ng_ablation.csv", index=False)
    return lines


# --------------------------------------------------------------------------- fields


@dataclass(frozen=True)
class FieldRegion:
    """A square window of positions and the user's command direction at each."""

    name: str
    title: str
    centre: np.ndarray
    #: unit user command per position (P, 2) from the positions (P, 2)
    direction: Callable[[np.ndarray], np.ndarray]
    half_width_m: float = 0.08


def field_grid(region: FieldRegion, n: int, env: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xs, ys, positions (n*n, 2)) of the region's grid, clipped to the workspace."""
    ws = env.rules.workspace
    lo = np.maximum(region.centre - region.half_width_m, [ws.x_min_m, ws.y_min_m])
    hi = np.minimum(region.centre + region.half_width_m, [ws.x_max_m, ws.y_max_m])
    xs, ys = np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n)
    gx, gy = np.meshgrid(xs, ys, indexing="xy")
    return xs, ys, np.stack([gx.ravel(), gy.ravel()], axis=1)


def write_fields(pf: ProtocolFile, policy: RobotPolicy, out: Path, n: int = 41) -> list[Path]:
    """Section 2: the executed command of each speed law around E1's pole and target."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    env = pf.environments["E1"]
    params = pf.controller_params
    seed = pf.protocol.seed % 2**31  # every trial's controller seed (study.design.schedule)
    ng = make_controller("NG", params, policy, seed)
    ctx = StepContext(env.object_positions(), env.obstacle, env.start.position)
    pole = env.obstacle.center

    def toward_pole(p: np.ndarray) -> np.ndarray:
        d = pole[None, :] - p
        unit: np.ndarray = d / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)[:, None]
        return unit

    def plus_x(p: np.ndarray) -> np.ndarray:
        return np.tile([1.0, 0.0], (len(p), 1))

    regions = (
        FieldRegion(
            "pole", "around the pole, the user pushing toward its centre", pole, toward_pole
        ),
        FieldRegion(
            "goal",
            "around the target object, the user pushing toward +x",
            env.target.center,
            plus_x,
        ),
    )
    written = []
    for region in regions:
        xs, ys, pts = field_grid(region, n, env)
        valid = np.asarray(signed_distance(pts, env.obstacle)) > 0.0
        a = region.direction(pts)
        f_inv = np.full((len(pts), 2, 2), np.nan)
        for k in np.flatnonzero(valid):
            pose = np.array([pts[k, 0], pts[k, 1], env.start.yaw_rad])
            f_inv[k] = ng.step(pose, np.array([*a[k], 0.0]), ctx).F_inv
        u = {
            law: np.array(
                [
                    speed_law(f_inv[k], a[k], law) if valid[k] else (np.nan, np.nan)
                    for k in range(len(pts))
                ]
            )
            for law in LAWS
        }
        ratio = {law: np.hypot(v[:, 0], v[:, 1]) for law, v in u.items()}
        v = u["metric"]
        angle = np.degrees(np.arctan2(a[:, 0] * v[:, 1] - a[:, 1] * v[:, 0], (a * v).sum(axis=1)))
        fig, axes = plt.subplots(1, 4, figsize=(20, 5.8), constrained_layout=True)
        step = max(1, n // 10)
        sub = np.zeros((n, n), dtype=bool)
        sub[::step, ::step] = True
        sub = sub.ravel() & valid
        spacing = (xs[1] - xs[0]) * step * 0.85
        for ax, law in zip(axes[:3], LAWS, strict=True):
            mesh = ax.pcolormesh(
                xs,
                ys,
                ratio[law].reshape(n, n),
                vmin=0.0,
                vmax=1.0,
                cmap="viridis",
                shading="nearest",
            )
            for vec, colour, width in ((a, "0.6", 0.006), (u[law], "black", 0.004)):
                ax.quiver(
                    pts[sub, 0],
                    pts[sub, 1],
                    vec[sub, 0] * spacing,
                    vec[sub, 1] * spacing,
                    angles="xy",
                    scale_units="xy",
                    scale=1.0,
                    color=colour,
                    width=width,
                )
            ax.set_title(f"speed law '{law}': |u| / |a|")
            fig.colorbar(mesh, ax=ax, shrink=0.8)
        lim = float(np.nanmax(np.abs(angle))) if np.isfinite(angle).any() else 1.0
        mesh = axes[3].pcolormesh(
            xs, ys, angle.reshape(n, n), vmin=-lim, vmax=lim, cmap="coolwarm", shading="nearest"
        )
        axes[3].set_title("turn from a to u (deg), all three laws")
        fig.colorbar(mesh, ax=axes[3], shrink=0.8)
        for ax in axes:
            for i, o in enumerate(env.objects):
                colour = "red" if i == env.target_index else "salmon"
                ax.add_patch(Circle((o.x_m, o.y_m), o.radius_m, fill=False, color=colour, lw=2))
            ob = env.obstacle
            ax.add_patch(Circle((ob.x_m, ob.y_m), ob.radius_m, color="blue", alpha=0.8))
            ax.set_xlim(xs[0], xs[-1])
            ax.set_ylim(ys[0], ys[-1])
            ax.set_aspect("equal")
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
        fig.suptitle(
            f"NG's executed command in E1 (pick phase, beliefs over both objects), {region.title}:"
            " colour |u| / |a|, arrows u (black) over a (grey), the same length for |u| = |a|\n"
            f"protocol {pf.short_hash}'s ComputeFisher, controller seed {seed}, the shipped network"
        )
        path = out / f"fields_{region.name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        finite = {law: r[valid] for law, r in ratio.items()}
        print(
            f"  {path}: |u|/|a| min / median over the grid: "
            + ", ".join(
                f"{law} {np.nanmin(r):.2f} / {np.nanmedian(r):.2f}" for law, r in finite.items()
            )
            + f"; turn up to {lim:.0f} deg"
        )
        written.append(path)
    return written


# --------------------------------------------------------------------------- sampling


SAMPLING_CONFIGS: tuple[tuple[str, dict[str, Any], tuple[SpeedLaw, ...]], ...] = (
    ("gaussian", {"sampling": "gaussian"}, ("metric", "attenuate")),
    ("polar", {"sampling": "polar"}, ("metric", "attenuate")),
    (
        "gaussian + targets 2.0 (protocol 1.1.0)",
        {
            "sampling": "gaussian",
            "augment": True,
            "augment_mode": "targets",
            "augment_gain": OLD_TARGETS_GAIN,
        },
        ("attenuate",),
    ),
)


def sampling_stability(
    pf: ProtocolFile, policy: RobotPolicy, out: Path, seeds: int, states: int
) -> list[str]:
    """Section 3: the executed command's change between two seeds' sample designs."""
    import dataclasses

    cases = make_cases(states, 0)
    a = np.array([c[1][:2] for c in cases])
    a_norm = np.hypot(a[:, 0], a[:, 1])
    near = np.array([float(signed_distance(c[0][:2], c[2].obstacle)) < 0.1 for c in cases])
    base: ControllerParams = pf.controller_params
    records = []
    t_all = time.perf_counter()
    for label, fisher_values, laws in SAMPLING_CONFIGS:
        t0 = time.perf_counter()
        params = dataclasses.replace(base, fisher=dataclasses.replace(base.fisher, **fisher_values))
        f_inv = np.empty((seeds, len(cases), 2, 2))
        for s in range(seeds):
            ng = make_controller("NG", params, policy, s)
            for k, (pose, a_h, ctx) in enumerate(cases):
                step = ng.step(pose, a_h, ctx)
                f_inv[s, k] = step.F_inv
                if s == 0 and k < 50:  # the law applied to F_inv is the controller's command
                    own = params.natural_gradient.speed_law
                    assert np.allclose(step.command[:2], speed_law(step.F_inv, a[k], own))
        for law in laws:
            u = np.array(
                [
                    [speed_law(f_inv[s, k], a[k], law) for k in range(len(cases))]
                    for s in range(seeds)
                ]
            )
            u1, u2 = u[0::2], u[1::2]
            n_pairs = min(len(u1), len(u2))
            u1, u2 = u1[:n_pairs], u2[:n_pairs]
            du = np.hypot(*(u1 - u2).transpose(2, 0, 1))
            big = np.maximum(np.hypot(*u1.transpose(2, 0, 1)), np.hypot(*u2.transpose(2, 0, 1)))
            rel_a = du / a_norm[None, :]
            rel_u = du / np.maximum(big, 1e-12)
            for subset, mask in (("all", np.ones(len(cases), bool)), ("within 10 cm", near)):
                ra, ru = rel_a[:, mask].ravel(), rel_u[:, mask].ravel()
                records.append(
                    {
                        "sampling": label,
                        "speed_law": law,
                        "states": subset,
                        "n": ra.size,
                        "du_over_a_median": float(np.median(ra)),
                        "du_over_a_p90": float(np.percentile(ra, 90)),
                        "du_over_u_median": float(np.median(ru)),
                        "du_over_u_p90": float(np.percentile(ru, 90)),
                    }
                )
        print(f"  {label}: {seeds} seeds x {len(cases)} states, {time.perf_counter() - t0:.0f} s")
    wall = time.perf_counter() - t_all
    frame = pd.DataFrame(records)
    frame.to_csv(out / "ng_sampling.csv", index=False)
    body = [
        [
            r["sampling"],
            r["speed_law"],
            f"{r['states']} ({r['n']:,})",
            f"{100 * r['du_over_a_median']:.2f} %",
            f"{100 * r['du_over_a_p90']:.2f} %",
            f"{100 * r['du_over_u_median']:.2f} %",
            f"{100 * r['du_over_u_p90']:.2f} %",
        ]
        for r in records
    ]
    lines = [
        "# NG's sampling stability: the executed command between two seeds",
        "",
        f"Command: `{_command()}`"
        f" ({time.strftime('%Y-%m-%d %H:%M')}, tree {_git_state()}); {wall:.0f} s.",
        f"{len(cases)} states of benchmarks/ngsc_step.py's make_cases({len(cases)}, 0)"
        f" ({int(near.sum())} within 10 cm of the pole), seeds 0..{seeds - 1} in {seeds // 2}"
        " pairs (0, 1), (2, 3), ...; NG with the shipped network and protocol"
        f" {pf.short_hash}'s parameters but the sampling shown; du: the planar executed"
        " command's change between the two seeds of a pair.",
        "",
        *_markdown(
            [
                "sampling",
                "speed law",
                "states (pairs x states)",
                r"\|du\| / \|a\| median",
                r"\|du\| / \|a\| p90",
                r"\|du\| / max \|u\| median",
                r"\|du\| / max \|u\| p90",
            ],
            body,
        ),
    ]
    (out / "ng_sampling.md").write_text("\n".join(lines) + "\n")
    return lines


# --------------------------------------------------------------------------- main


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participants", type=int, default=16)
    parser.add_argument("--sets", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument(
        "--design",
        choices=("pair", "full"),
        default="pair",
        help="pair: every arm runs DC and NG, DC/LB/OA once; full: every arm all four"
        " (see the docstring)",
    )
    parser.add_argument(
        "--arms",
        type=lambda text: [a.strip() for a in text.split(",") if a.strip()],
        default=[],
        help="comma-separated arm slugs (default all): " + ", ".join(a.slug for a in ARMS),
    )
    parser.add_argument("--resume", action="store_true", help="keep finished cohorts' databases")
    parser.add_argument("--figures-only", action="store_true")
    parser.add_argument("--sampling-only", action="store_true")
    parser.add_argument("--no-sampling", action="store_true", help="skip section 3")
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--states", type=int, default=1000)
    args = parser.parse_args()
    unknown = set(args.arms) - {a.slug for a in ARMS}
    if unknown:
        parser.error(f"unknown arm(s): {', '.join(sorted(unknown))}")
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    base = load_protocol(DEFAULT_PROTOCOL)
    print(f"load average before: {os.getloadavg()[0]:.2f}")

    if not (args.figures_only or args.sampling_only):
        t0 = time.perf_counter()
        lines = run_cohorts(args, base, out)
        print("\n".join(lines))
        print(f"cohorts: {time.perf_counter() - t0:.0f} s -> {out / 'ng_ablation.md'}")

    from ngsc.network import load_default_policy

    policy = load_default_policy()
    if not args.sampling_only:
        t0 = time.perf_counter()
        print("fields:")
        write_fields(base, policy, out)
        print(f"fields: {time.perf_counter() - t0:.0f} s")
    if args.sampling_only or not (args.figures_only or args.no_sampling):
        t0 = time.perf_counter()
        print("sampling stability:")
        lines = sampling_stability(base, policy, out, args.seeds, args.states)
        print("\n".join(lines))
        print(f"sampling: {time.perf_counter() - t0:.0f} s -> {out / 'ng_sampling.md'}")


if __name__ == "__main__":
    main()

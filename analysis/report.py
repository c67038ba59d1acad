"""``study analyze``: read a study database and write Table I, statistics, figures and report.md.

Example::

    from analysis.report import Exclusion, analyze
    result = analyze("sqlite:///study.db", "report/",
                     exclusions=[Exclusion("participant", "P07", "did not follow instructions")])
    print(result.report_path.read_text())

What is analysed: completed, non-practice trials. Aborted attempts
(re-run as a new attempt) are counted and listed, never analysed; planned or
running trials are counted as not run. Failed trials (timeouts) are counted
per method and, by default (``failures="exclude"``), left out of the four
continuous metrics, whose values at a timeout measure the time limit rather
than the method; ``failures="include"`` keeps them. Slow trials, whose
real-time loop ran under 90 % of the protocol's rate over some second
(``trials.min_rate_hz < 0.9 * control_rate_hz``: the robot moved slower than
commanded, so their durations are too long), are listed with their rates and,
by default (``slow_trials="keep"``), kept in the metrics and flagged;
``slow_trials="exclude"`` leaves them out of the four metrics. Trials
without timing (scripted input, older databases) are never slow. Every participant in
the database is expected under every method: an empty participant x method
cell is never dropped silently (see :mod:`analysis.stats`). Exclusions are
explicit, with a reason, and listed in the report.

Safety (not in the paper): whether, how deep and how long the gripper centre
entered the obstacle (:mod:`analysis.metrics`), in a Safety table beside
Table I with its statistics (:func:`analysis.stats.analyse_safety`). It
counts every completed trial that is not excluded, timeouts and slow trials
included: an entry during a failed or slow trial is still an entry, so the
failure and slow-trial policies of the four metrics do not apply to it.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, cast

import numpy as np
import pandas as pd
import sqlalchemy as sa

from analysis import figures as plots
from analysis import questionnaires, tables
from analysis.errors import AnalysisWarning, InvalidOptionError, NoDataError, SchemaError
from analysis.load import StudyData, load_study
from analysis.load import make_engine as _make_engine
from analysis.metrics import (
    METRIC_LONG_NAMES,
    METRIC_UNITS,
    METRICS,
    SAFETY_LONG_NAMES,
    SAFETY_UNITS,
    trial_metrics,
)
from analysis.stats import (
    MISSING_POLICIES,
    MetricStats,
    MissingPolicy,
    SafetyStats,
    analyse_metric,
    analyse_safety,
    safety_cell_means,
)

FailurePolicy = Literal["exclude", "include"]
FAILURE_POLICIES: tuple[str, ...] = ("exclude", "include")
SlowPolicy = Literal["keep", "exclude"]
SLOW_POLICIES: tuple[str, ...] = ("keep", "exclude")
#: a trial is slow when its lowest one-second loop rate is under this fraction of
#: its control rate (the platform's threshold, `study.runtime.trial_loop.SLOW_FRACTION`)
SLOW_FRACTION = 0.9
_TIMING_COLUMNS: tuple[str, ...] = (
    "control_rate_hz",
    "achieved_rate_hz",
    "min_rate_hz",
    "overruns",
)
METHOD_ORDER: tuple[str, ...] = ("DC", "NG", "LB", "OA")


@dataclass(frozen=True)
class Exclusion:
    """A participant (by code) or a trial (by id) left out of the analysis, with the reason."""

    kind: Literal["participant", "trial"]
    target: str
    reason: str

    def __post_init__(self) -> None:
        if self.kind not in ("participant", "trial"):
            raise InvalidOptionError(
                f"exclusion kind must be participant or trial, got {self.kind!r}"
            )
        if not self.reason.strip():
            raise InvalidOptionError(f"exclusion of {self.kind} {self.target!r} needs a reason")

    @classmethod
    def parse(cls, kind: Literal["participant", "trial"], text: str) -> Exclusion:
        """Parse ``'P03=reason'`` (or ``'17=reason'`` for a trial id)."""
        target, sep, reason = text.partition("=")
        if not sep or not target.strip() or not reason.strip():
            raise InvalidOptionError(
                f"exclusion must look like ID=reason (e.g. P03=left early), got {text!r}"
            )
        if kind == "trial" and not target.strip().isdigit():
            raise InvalidOptionError(
                "a trial is excluded by its id (a number, trials.id: e.g. 123=reason),"
                f" got {text!r}"
            )
        return cls(kind, target.strip(), reason.strip())


@dataclass(frozen=True)
class Breakdown:
    """Table I and statistics of one subset (a set or an environment)."""

    factor: str
    level: str
    table: pd.DataFrame
    stats: dict[str, MetricStats]
    files: list[Path]


@dataclass
class AnalysisResult:
    """What :func:`analyze` computed and wrote."""

    out_dir: Path
    report_path: Path
    files: list[Path]
    warnings: list[str]
    trial_metrics: pd.DataFrame
    cell_means: pd.DataFrame
    table_one: pd.DataFrame
    stats: dict[str, MetricStats]
    #: the Safety table, one row per method (`analysis.tables.SAFETY_TABLE_COLUMNS`)
    safety_table: pd.DataFrame
    #: the safety measures per participant x method (`analysis.stats.safety_cell_means`)
    safety_cells: pd.DataFrame
    safety_stats: SafetyStats
    breakdowns: list[Breakdown] = field(default_factory=list)
    #: the questionnaires' tables and tests (`analysis.questionnaires`)
    questionnaires: questionnaires.QuestionnaireResult | None = None


def _verify(db_url: str | sa.Engine) -> tuple[list[str], str | None]:
    """The report's "Database verification" lines, and a warning if it found problems.

    `study.record.schema.integrity_check`, what ``study verify`` runs: every
    completed trial's content hash recomputed, rows missing or orphaned, the
    tamper triggers in place. A database of another schema version than
    `SCHEMA_VERSION` (no content hashes) is said to be unverified.
    """
    from analysis.synthetic import CREATED_BY
    from study.record.schema import SCHEMA_VERSION, integrity_check

    lines = ["## Database verification", ""]
    engine = _make_engine(db_url)
    try:
        meta = sa.MetaData()
        meta.reflect(engine, only=lambda name, _: name == "meta")
        with engine.connect() as conn:
            t = meta.tables["meta"]
            made_by = conn.execute(
                sa.select(t.c.value).where(t.c.key == "created_by")
            ).scalar_one_or_none()
        if made_by == CREATED_BY:  # made up rows, never recorded: nothing to verify
            lines += ["Not verified: synthetic test data (`analysis.synthetic`).", ""]
            return lines, None
        check = integrity_check(engine)
    finally:
        if not isinstance(db_url, sa.Engine):
            engine.dispose()
    if check.ok:
        lines += [
            f"`study verify` finds nothing wrong: the {check.trials_checked} completed trials"
            " match the content hashes stored when they completed; no trial, attempt or"
            " sample is missing or orphaned, and the tamper triggers are in place.",
            "",
        ]
        return lines, None
    kinds: dict[str, int] = {}
    for problem in check.problems:
        kinds[problem.kind] = kinds.get(problem.kind, 0) + 1
    if set(kinds) == {"schema"}:
        lines += [
            f"Not verified: {check.problems[0].message} (this database has no content hashes"
            f" to check; schema version {SCHEMA_VERSION} databases have).",
            "",
        ]
        return lines, None
    found = ", ".join(f"{n} {kind}" for kind, n in sorted(kinds.items()))
    lines += [
        f"`study verify` finds {len(check.problems)} problem(s) ({found}) in the"
        f" {check.trials_checked} completed trials checked; the analysis uses the data as"
        " they are now:",
        "",
        *(f"- {problem}" for problem in check.problems[:50]),
        *([f"- ... and {len(check.problems) - 50} more"] if len(check.problems) > 50 else []),
        "",
    ]
    note = (
        f"database verification (as `study verify`) found {len(check.problems)} problem(s)"
        f" ({found}): the data may have been changed or lost since they were recorded; see"
        " report.md, Database verification"
    )
    return lines, note


def check_schema_version(db_url: str | sa.Engine) -> str:
    """The database's schema version; `SchemaError` unless it is one this analysis reads.

    It reads versions 1 to `study.record.schema.SCHEMA_VERSION` (the columns
    of older versions it lacks are optional, `analysis.load`); another
    version, or none (no ``meta`` row ``schema_version``), is refused.
    """
    from study.record.schema import SCHEMA_VERSION

    engine = _make_engine(db_url)
    try:
        meta = sa.MetaData()
        meta.reflect(engine, only=lambda name, _: name == "meta")
        if "meta" not in meta.tables:
            version = None
        else:
            table = meta.tables["meta"]
            with engine.connect() as conn:
                version = conn.execute(
                    sa.select(table.c.value).where(table.c.key == "schema_version")
                ).scalar_one_or_none()
        source = engine.url.render_as_string(hide_password=True)
    finally:
        if not isinstance(db_url, sa.Engine):
            engine.dispose()
    known = [str(v) for v in range(1, SCHEMA_VERSION + 1)]
    if version is None:
        raise SchemaError(
            f"{source} records no schema version (no meta row 'schema_version'): it is not a"
            " study database this analysis can read"
        )
    if str(version) not in known:
        raise SchemaError(
            f"{source} has schema version {version}; this analysis reads versions"
            f" {known[0]} to {known[-1]}: analyse it with the ngsc-study release that wrote it"
        )
    return str(version)


def analyze(
    db_url: str | sa.Engine,
    out_dir: str | Path,
    *,
    by_set: bool = False,
    by_environment: bool = False,
    exclusions: Sequence[Exclusion] = (),
    exclude_not_run: bool = False,
    failures: FailurePolicy = "exclude",
    missing: MissingPolicy = "mixedlm",
    progress: bool = False,
    figures: bool = True,
    echo: Callable[[str], None] | None = None,
    slow_trials: SlowPolicy = "keep",
    figure_width: plots.Width | None = None,
) -> AnalysisResult:
    """Analyse the study in ``db_url`` and write the report into ``out_dir``; return the result.

    Writes ``table1.{md,tex,csv}``, ``anova.{md,csv}``, ``posthoc.{md,csv}``,
    ``friedman.csv``, the Safety table ``safety.{md,tex,csv}`` with
    ``safety_cells.csv`` and its tests (``safety_cochran.csv``,
    ``safety_friedman.csv``, ``safety_anova.csv``, ``safety_posthoc.csv``,
    when anything entered), ``trial_metrics.csv``, ``cell_means.csv``, the four
    ``boxplot_*`` with the significance brackets of their Holm tests and
    ``trajectories_<env>`` per environment (each as ``.png`` at 300 dpi,
    ``.pdf`` and ``.svg``; boxplots one column wide, trajectories two:
    `analysis.figures`), optional ``by_set/`` and ``by_environment/``
    breakdowns, and ``report.md`` linking exactly these files
    (``figures=False`` skips the figures; ``figure_width`` "single" or
    "double" sets every figure's width). ``exclude_not_run``
    leaves out the participants with no completed trial yet (a pilot, a study
    in progress), each listed as an exclusion with that reason. ``slow_trials``
    keeps (default) or leaves out of the metrics the trials whose loop ran slow
    (module docstring); either way they are listed. Warnings (missing
    cells, exclusions, data checks) go to ``echo`` (e.g. ``typer.echo``), to
    :mod:`warnings`, and into report.md.
    """
    if failures not in FAILURE_POLICIES:
        raise InvalidOptionError(f"failures must be one of {FAILURE_POLICIES}, got {failures!r}")
    if missing not in MISSING_POLICIES:
        raise InvalidOptionError(f"missing must be one of {MISSING_POLICIES}, got {missing!r}")
    if slow_trials not in SLOW_POLICIES:
        raise InvalidOptionError(f"slow_trials must be one of {SLOW_POLICIES}, got {slow_trials!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    say = echo or (lambda _msg: None)

    check_schema_version(db_url)
    verification, verify_note = _verify(db_url)
    study = load_study(db_url, progress=progress)
    t = study.trials
    if not ((t["status"] == "completed") & ~t["practice"].fillna(False).astype(bool)).any():
        raise NoDataError(f"no completed, non-practice trials in {study.source}")
    metrics = trial_metrics(study.trials, study.samples, study.environments)
    if metrics.empty:
        raise NoDataError(f"no completed, non-practice trials in {study.source}")
    levels = method_levels(metrics["method"])
    subjects = sorted(study.participants["code"].astype(str))

    notes: list[str] = []
    if exclude_not_run:
        named = {e.target for e in exclusions if e.kind == "participant"}
        ran = set(metrics["participant"].astype(str))
        exclusions = [
            *exclusions,
            *(
                Exclusion("participant", code, "no completed trial yet (--exclude-not-run)")
                for code in subjects
                if code not in ran and code not in named
            ),
        ]
    metrics, subjects = _apply_exclusions(metrics, subjects, study, exclusions)
    metrics = _with_timing(metrics, study)
    metrics["used"] = metrics["excluded_reason"].isna()
    if failures == "exclude":
        metrics["used"] &= metrics["success"]
    slow_kept = metrics["used"] & metrics["slow"]
    if slow_trials == "exclude":
        metrics["used"] &= ~metrics["slow"]
    elif slow_kept.any():
        notes.append(
            f"{int(slow_kept.sum())} analysed trial(s) ran slow (the loop under "
            f"{SLOW_FRACTION:.0%} of the protocol's rate over some second, so the robot moved "
            "slower than commanded and the duration is too long); kept in the metrics "
            "(policy: keep), listed under Loop timing; `--slow-trials exclude` leaves them out"
        )
    no_samples = metrics["used"] & (metrics["n_samples"] == 0)
    if no_samples.any():
        notes.append(
            f"{int(no_samples.sum())} completed trial(s) have no samples; their travel, "
            "proximity and cosine values are empty: "
            + ", ".join(map(str, metrics.loc[no_samples, "trial_id"]))
        )
    notes += _integrity_notes(study, metrics)
    if verify_note:
        notes.append(verify_note)
    used = metrics[metrics["used"]]
    for metric in METRICS:
        empty = used[used[metric].isna()]
        if len(empty):
            notes.append(
                f"{metric}: {len(empty)} used trial(s) have no value (e.g. no user input or no "
                "samples) and do not enter that metric's means: trial id(s) "
                + ", ".join(map(str, empty["trial_id"].head(20)))
            )

    cell_means = _cell_means(used, subjects, levels)
    stats: dict[str, MetricStats] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AnalysisWarning)  # re-emitted once below
        for metric in METRICS:
            stats[metric] = analyse_metric(
                cell_means, metric, "method", "participant", levels=levels, missing=missing
            )
    notes += _merge_metric_notes(stats)
    table = tables.table_one(cell_means, levels=levels)

    # Safety: every completed trial that is not excluded (module docstring).
    metrics["safety_used"] = metrics["excluded_reason"].isna()
    no_distance = metrics["safety_used"] & metrics["entered"].isna()
    if no_distance.any():
        notes.append(
            f"{int(no_distance.sum())} trial(s) have no obstacle distance (no samples, or none "
            "in the samples nor the environment's spec) and are not in the Safety table: "
            + ", ".join(map(str, metrics.loc[no_distance, "trial_id"].head(20)))
        )
    safety_cells = safety_cell_means(metrics[metrics["safety_used"]], subjects, levels)
    safety_stats = analyse_safety(safety_cells, levels=levels, missing=missing)
    safety = tables.safety_table(safety_cells, levels=levels)

    files: list[Path] = []
    files += write_tables(out, "", table, stats)
    safety_files = _write_safety(out, safety, safety_cells, safety_stats)
    files += safety_files
    files.append(write(out / "trial_metrics.csv", metrics.to_csv(index=False)))
    files.append(write(out / "cell_means.csv", cell_means.to_csv(index=False)))
    if figures:
        # one column for a boxplot, two for a panel per method (analysis.figures),
        # unless ``figure_width`` says otherwise
        files += plots.write_boxplots(
            cell_means, METRICS, out, levels=levels, width=figure_width or "single",
            posthoc={m: stats[m].posthoc for m in METRICS},
        )  # fmt: skip
        files += plots.write_trajectory_figures(
            study.samples, used, study.environments, out, levels=levels,
            width=figure_width or "double",
        )  # fmt: skip

    breakdowns: list[Breakdown] = []
    for flag, factor, folder in (
        (by_set, "set_index", "by_set"),
        (by_environment, "environment", "by_environment"),
    ):
        if not flag:
            continue
        (out / folder).mkdir(exist_ok=True)
        for level in sorted(used[factor].dropna().unique()):
            part = used[used[factor] == level]
            means = _cell_means(part, subjects, levels)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", AnalysisWarning)
                sub_stats = {
                    m: analyse_metric(means, m, levels=levels, missing=missing) for m in METRICS
                }
            sub_table = tables.table_one(means, levels=levels)
            stem = f"{folder}/{factor.removesuffix('_index')}_{level}_"
            sub_files = write_tables(out, stem, sub_table, sub_stats)
            files += sub_files
            breakdowns.append(Breakdown(factor, str(level), sub_table, sub_stats, sub_files))
            notes += [f"[{factor} = {level}] {w}" for w in _merge_metric_notes(sub_stats)]

    # The answers of the participants analysed here; trial-level ones not about excluded trials.
    answers = questionnaires.analyse_questionnaires(
        db_url, out, levels=levels, participants=subjects, missing=missing, figures=figures,
        excluded_trials=[int(e.target) for e in exclusions if e.kind == "trial"],
    )  # fmt: skip
    files += answers.files
    notes += [f"questionnaires: {w}" for w in answers.warnings]

    for note in notes:
        warnings.warn(note, AnalysisWarning, stacklevel=2)
        say(f"WARNING: {note}")

    report_path = out / "report.md"
    safety_lines = _safety_section(metrics, safety, safety_stats, safety_files, out)
    text = _report_text(
        study, metrics, cell_means, table, stats, breakdowns, files, notes, exclusions,
        failures, missing, levels, out, slow_trials, safety_lines, verification,
        questionnaires.section_lines(answers, out),
    )  # fmt: skip
    write(report_path, text)
    say(f"Wrote {len(files) + 1} files to {out} (see {report_path})")
    return AnalysisResult(
        out_dir=out,
        report_path=report_path,
        files=files,
        warnings=notes,
        trial_metrics=metrics,
        cell_means=cell_means,
        table_one=table,
        stats=stats,
        safety_table=safety,
        safety_cells=safety_cells,
        safety_stats=safety_stats,
        breakdowns=breakdowns,
        questionnaires=answers,
    )


def _with_timing(metrics: pd.DataFrame, study: StudyData) -> pd.DataFrame:
    """``metrics`` with each trial's schedule index, loop timing and ``slow`` flag.

    The timing columns are NaN where the database has none (scripted input,
    older databases); such trials are never slow.
    """
    t = study.trials.set_index("trial_id")
    out = metrics.copy()
    for column in ("schedule_index", *_TIMING_COLUMNS):
        if column in t and column not in out:
            out[column] = out["trial_id"].map(t[column]).astype(float)
        elif column not in out:
            out[column] = np.nan
    out["slow"] = (out["min_rate_hz"] < SLOW_FRACTION * out["control_rate_hz"]).fillna(False)
    out["slow"] = out["slow"].astype(bool)
    return out


def _loop_timing(metrics: pd.DataFrame, slow_trials: str) -> list[str]:
    """Report lines: the slow trials with their rates, and the policy applied to them."""
    timed = metrics[metrics["min_rate_hz"].notna()]
    slow = metrics[metrics["slow"]]
    lines = ["## Loop timing", ""]
    if timed.empty:
        lines += [
            "No analysed trial has loop timing (scripted input or a database from before "
            "schema version 2): none can be flagged as slow.",
            "",
        ]
        return lines
    lines.append(
        f"{len(timed)} of the {len(metrics)} analysed trials ran in real time with timing: "
        f"achieved rate median {timed['achieved_rate_hz'].median():.1f} Hz, lowest "
        f"one-second rate {timed['min_rate_hz'].min():.1f} Hz, "
        f"{int(timed['overruns'].sum())} overrun(s) in all (steps longer than 1.5 periods)."
    )
    lines.append("")
    treatment = (
        "kept in the four metrics and flagged here (policy: keep)"
        if slow_trials == "keep"
        else "left out of the four metrics (policy: exclude); they still count in the success rate"
    )
    lines.append(
        f"Slow trials (the lowest one-second rate under {SLOW_FRACTION:.0%} of the "
        f"protocol's): {len(slow)}, {treatment}."
    )
    lines.append("")
    if len(slow):
        rows = pd.DataFrame(
            {
                "participant": slow["participant"].astype(str),
                "trial": slow["schedule_index"].map(lambda v: _num(v, 0)),
                "trial id": slow["trial_id"].astype(str),
                "method": slow["method"].astype(str),
                "environment": slow["environment"].astype(str),
                "protocol Hz": slow["control_rate_hz"].map(lambda v: f"{v:g}"),
                "achieved Hz": slow["achieved_rate_hz"].map(lambda v: _num(v, 1)),
                "lowest 1 s Hz": slow["min_rate_hz"].map(lambda v: _num(v, 1)),
                "overruns": slow["overruns"].map(lambda v: _num(v, 0)),
                "used": slow["used"].map(lambda v: "yes" if v else "no"),
            }
        )
        lines += [
            "`trial` is the participant's schedule index (as in `study status`).",
            "",
            cast(str, rows.to_markdown(index=False, disable_numparse=True)),
            "",
        ]
    return lines


def _merge_metric_notes(stats: dict[str, MetricStats]) -> list[str]:
    """The metrics' warnings, said once when every metric has the same one."""
    bodies = {m: [w.removeprefix(f"{m}: ") for w in s.warnings] for m, s in stats.items()}
    first = next(iter(bodies.values()), [])
    if first and all(b == first for b in bodies.values()):
        return [f"{', '.join(stats)}: {w}" for w in first]
    return [w for s in stats.values() for w in s.warnings]


def _integrity_notes(study: StudyData, metrics: pd.DataFrame) -> list[str]:
    """Warnings about the data themselves: sample counts, synthetic runs, schema version."""
    notes = []
    studies = study.participants["study_id"].dropna().unique()
    if len(studies) > 1:
        notes.append(
            f"the database holds {len(studies)} studies ({', '.join(map(str, studies))}); "
            "they are analysed together"
        )
    t = study.trials.set_index("trial_id")
    if "n_samples" in t:
        expected = t.loc[metrics["trial_id"], "n_samples"].to_numpy(dtype=float)
        found = metrics["n_samples"].to_numpy(dtype=float)
        bad = np.isfinite(expected) & (expected != found)
        if bad.any():
            ids = ", ".join(map(str, metrics.loc[bad, "trial_id"].head(20)))
            notes.append(
                f"{int(bad.sum())} completed trial(s) have a different number of samples in "
                f"'samples' than trials.n_samples says (first ids: {ids})"
            )
    p = study.participants
    simulated = _simulated(study)
    if simulated is not None:
        if simulated.any() and not simulated.all():
            codes = ", ".join(sorted(p.loc[simulated, "code"]))
            notes.append(
                f"the database mixes {int(simulated.sum())} simulated participant(s) with "
                f"{_people(int((~simulated).sum()))} ({codes} simulated); they are analysed "
                "together unless excluded"
            )
    if "protocol_hash" in t:
        hashes = t.loc[metrics["trial_id"], "protocol_hash"].dropna().unique()
        if len(hashes) > 1:
            notes.append(
                f"the analysed trials ran under {len(hashes)} different protocols "
                f"({', '.join(h[:12] for h in sorted(hashes))}); see Provenance"
            )
    if "runner" in t:
        scripted = t.loc[metrics["trial_id"], "runner"].eq("scripted")
        if scripted.any():
            notes.append(
                f"{int(scripted.sum())} analysed trial(s) were written by the 'scripted' runner "
                "(synthetic test data, not participants)"
            )
    return notes


def _provenance(study: StudyData, metrics: pd.DataFrame) -> list[str]:
    """Report lines: where the analysed data came from (protocol, people or simulated, software).

    People vs simulated is ``participants.simulated``: the S codes of a
    dry-run, and a person's code (P01) as soon as one of its trials ran with
    simulated input (``study run --allow-scripted``), so a script's trials
    never count as a person's. Per trial, ``trials.simulated_input`` says
    which trials had simulated input, ``trials.device`` with what, and
    ``host``, ``screen_px``, ``window_px`` on which station.
    """
    lines = ["## Provenance", ""]
    mask = _simulated(study)
    if mask is not None:
        simulated = int(mask.sum())
        people = len(mask) - simulated
        lines.append(
            f"- Participants: {_people(people)}, {simulated} simulated (S codes of `study "
            "dry-run` or `study init --simulated`, and person's codes whose input was "
            "simulated)."
        )
        codes = study.participants["code"].astype(str)
        scripted_people = sorted(codes[mask & codes.str.startswith("P")])
        if scripted_people:
            lines.append(
                "- **Person's codes run with simulated input (`study run --allow-scripted`), "
                f"counted as simulated, not as people: {', '.join(scripted_people)}.**"
            )
        if simulated and not people:
            lines.append(
                "- **Every participant is simulated: these numbers describe the simulated "
                "participant model, not people.**"
            )
    t = study.trials.set_index("trial_id")
    analysed = t.loc[metrics["trial_id"]]
    lines += _input_provenance(analysed)
    if "runner" in analysed:
        runners = analysed["runner"].fillna("unknown").value_counts().sort_index()
        lines.append(
            "- Runners of the analysed trials: "
            + ", ".join(f"{name} ({n})" for name, n in runners.items())
            + "."
        )
    if "protocol_hash" in analysed:
        known = study.protocols.set_index("hash") if len(study.protocols) else None
        used = analysed["protocol_hash"].fillna("unknown").value_counts().sort_index()
        for digest, n in used.items():
            if known is not None and digest in known.index:
                row = known.loc[digest]
                what = f"{row['name']} {row['version']} (`{row['source_path']}`)"
            else:
                what = "not recorded"
            lines.append(f"- Protocol of {n} analysed trial(s): {what}, SHA-256 `{digest}`.")
    lines.append(f"- Analysis: ngsc-study {_software_version()}.")
    lines.append("")
    return lines


def _input_provenance(analysed: pd.DataFrame) -> list[str]:
    """Report lines: which analysed trials had simulated input, their devices and stations."""
    lines: list[str] = []
    n = len(analysed)
    if "simulated_input" in analysed:
        sim = analysed["simulated_input"]
        recorded = sim.notna()
        is_sim = sim.fillna(False).astype(bool)
        n_sim, n_person = int(is_sim.sum()), int((recorded & ~is_sim).sum())
        unknown = n - int(recorded.sum())
        lines.append(
            f"- Input of the {n} analysed trial(s): {n_person} by a person, {n_sim} simulated"
            " (`trials.simulated_input`)"
            + (f", {unknown} not recorded (before schema version 2)" if unknown else "")
            + "."
        )
        if n_sim:
            parts = []
            for code, rows in analysed[is_sim].groupby("participant", sort=True):
                of = int((analysed["participant"] == code).sum())
                if "schedule_index" in rows:
                    which = _ranges(rows["schedule_index"].dropna().astype(int).tolist())
                    parts.append(f"{code} ({len(rows)} of {of}: trials {which})")
                else:
                    parts.append(f"{code} ({len(rows)} of {of})")
            lines.append("- Trials with simulated input: " + "; ".join(parts) + ".")
    if "device" in analysed:
        devices = analysed["device"].fillna("not recorded").value_counts().sort_index()
        lines.append(
            "- Input devices of the analysed trials: "
            + ", ".join(f"{name} ({k})" for name, k in devices.items())
            + "."
        )
    station_columns = [c for c in ("host", "screen_px", "window_px") if c in analysed]
    if "host" in station_columns:
        described = analysed[station_columns].apply(_station_text, axis=1)
        counts = described.value_counts().sort_index()
        lines.append(
            "- Stations of the analysed trials: "
            + "; ".join(f"{where} ({k})" for where, k in counts.items())
            + "."
        )
    return lines


def _station_text(row: pd.Series) -> str:
    def value(column: str) -> str | None:
        v = row.get(column)
        return None if v is None or pd.isna(v) else str(v)

    host, screen, window = value("host"), value("screen_px"), value("window_px")
    name = "host not recorded" if host is None else f"host {host}"
    if screen is None and window is None:
        return f"{name}, no window (headless)"
    return f"{name}, screen {screen or 'unknown'}, window {window or 'unknown'}"


def _ranges(values: list[int]) -> str:
    """``[5, 6, 7, 9]`` as ``5-7, 9``."""
    runs: list[list[int]] = []
    for v in sorted(set(values)):
        if runs and v == runs[-1][1] + 1:
            runs[-1][1] = v
        else:
            runs.append([v, v])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


def _simulated(study: StudyData) -> pd.Series | None:
    """Per participant, whether it is simulated; None if the database does not say."""
    p = study.participants
    return p["simulated"].fillna(False).astype(bool) if "simulated" in p else None


def _people(n: int) -> str:
    return f"{n} {'person' if n == 1 else 'people'}"


def _software_version() -> str:
    from importlib import metadata

    try:
        return metadata.version("ngsc-study")
    except metadata.PackageNotFoundError:
        return "(not installed as a package)"


def method_levels(methods: Iterable[str]) -> list[str]:
    """The methods in the study's order: `METHOD_ORDER` first, any others sorted."""
    present = {str(m) for m in methods}
    ordered = [m for m in METHOD_ORDER if m in present]
    return ordered + sorted(present - set(ordered))


def _apply_exclusions(
    metrics: pd.DataFrame,
    subjects: list[str],
    study: StudyData,
    exclusions: Sequence[Exclusion],
) -> tuple[pd.DataFrame, list[str]]:
    metrics = metrics.copy()
    metrics["excluded_reason"] = pd.Series([None] * len(metrics), dtype=object)
    known_trials = set(metrics["trial_id"].astype(str))
    for ex in exclusions:
        if ex.kind == "participant":
            if ex.target not in subjects:
                raise InvalidOptionError(
                    f"cannot exclude participant {ex.target!r}: not in the database "
                    f"(participants: {', '.join(subjects)})"
                )
            subjects = [s for s in subjects if s != ex.target]
            mask = metrics["participant"] == ex.target
        else:
            if ex.target not in known_trials:
                raise InvalidOptionError(
                    f"cannot exclude trial {ex.target!r}: not a completed, non-practice trial id"
                )
            mask = metrics["trial_id"].astype(str) == ex.target
        metrics.loc[mask & metrics["excluded_reason"].isna(), "excluded_reason"] = (
            f"{ex.kind} {ex.target}: {ex.reason}"
        )
    return metrics, subjects


def _cell_means(used: pd.DataFrame, subjects: Sequence[str], levels: Sequence[str]) -> pd.DataFrame:
    """One row per participant x method: the four metric means and the trial count."""
    index = pd.MultiIndex.from_product(
        [list(subjects), list(levels)], names=["participant", "method"]
    )
    grouped = used.groupby(["participant", "method"])
    means = grouped[list(METRICS)].mean().reindex(index)
    counts = grouped.size().reindex(index).fillna(0).astype(int).rename("n_trials")
    frame = pd.concat([means, counts], axis=1).reset_index()
    return frame


def write(path: Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path``, its folder made as needed; the path."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


def write_tables(
    out: Path, stem: str, table: pd.DataFrame, stats: dict[str, MetricStats]
) -> list[Path]:
    """Table I, the ANOVA, the pairwise tests and Friedman as .md/.tex/.csv in ``out``."""
    anova = pd.concat([s.anova for s in stats.values()], ignore_index=True)
    posthoc = pd.concat([s.posthoc for s in stats.values()], ignore_index=True)
    fried = pd.concat([s.friedman for s in stats.values()], ignore_index=True)
    paths = [
        write(out / f"{stem}table1.md", tables.table_one_markdown(table) + "\n"),
        write(out / f"{stem}table1.tex", tables.table_one_latex(table)),
        write(out / f"{stem}table1.csv", tables.table_one_csv(table)),
        write(out / f"{stem}anova.md", _anova_markdown(anova) + "\n"),
        write(out / f"{stem}anova.csv", anova.to_csv(index=False)),
        write(out / f"{stem}posthoc.md", _posthoc_markdown(posthoc) + "\n"),
        write(out / f"{stem}posthoc.csv", posthoc.to_csv(index=False)),
        write(out / f"{stem}friedman.csv", fried.to_csv(index=False)),
    ]
    coefs = [s.mixed_coefficients for s in stats.values() if s.mixed_coefficients is not None]
    if coefs:
        paths.append(write(out / f"{stem}mixed_model.csv", pd.concat(coefs).to_csv(index=False)))
    return paths


def _write_safety(
    out: Path, safety: pd.DataFrame, cells: pd.DataFrame, stats: SafetyStats
) -> list[Path]:
    """Write the Safety table and cells, and its tests when there were any."""
    paths = [
        write(out / "safety.md", tables.safety_table_markdown(safety) + "\n"),
        write(out / "safety.tex", tables.safety_table_latex(safety)),
        write(out / "safety.csv", tables.safety_table_csv(safety)),
        write(out / "safety_cells.csv", cells.to_csv(index=False)),
    ]
    if stats.n_entered == 0:  # nothing was tested: no files of NaN
        return paths
    fried = [stats.friedman, *(s.friedman for s in stats.metrics.values())]
    friedman_csv = pd.concat(fried, ignore_index=True).to_csv(index=False)
    paths += [
        write(out / "safety_cochran.csv", stats.cochran.to_csv(index=False)),
        write(out / "safety_friedman.csv", friedman_csv),
    ]
    if stats.metrics:
        anova = pd.concat([s.anova for s in stats.metrics.values()], ignore_index=True)
        posthoc = pd.concat([s.posthoc for s in stats.metrics.values()], ignore_index=True)
        paths += [
            write(out / "safety_anova.csv", anova.to_csv(index=False)),
            write(out / "safety_posthoc.csv", posthoc.to_csv(index=False)),
        ]
        coefs = [
            s.mixed_coefficients for s in stats.metrics.values() if s.mixed_coefficients is not None
        ]
        if coefs:
            paths.append(
                write(out / "safety_mixed_model.csv", pd.concat(coefs).to_csv(index=False))
            )
    return paths


def _safety_section(
    metrics: pd.DataFrame,
    safety: pd.DataFrame,
    stats: SafetyStats,
    files: list[Path],
    out: Path,
) -> list[str]:
    """Report lines: the Safety table, what it counts, and its statistics."""
    counted = metrics[metrics["safety_used"] & metrics["entered"].notna()]
    lines = [
        "## Safety",
        "",
        "Whether, how deep and how long the gripper centre entered the obstacle (not in the "
        "paper). A trial entered when the gripper centre's distance to the obstacle's surface "
        "went below 0 at some sample (a path grazing the surface did not enter); depth is the "
        "deepest penetration, time inside the summed duration of the samples inside (a sample "
        "lasts until the next one, a trial's last sample as long as the one before). The "
        "fingers reach beyond the centre, so this is a lower bound of contact.",
        "",
        f"Counted over every completed trial that is not excluded ({len(counted)} trials), "
        f"timeouts ({int(counted['timeout'].sum())}) and slow trials "
        f"({int(counted['slow'].sum())}) included: an entry in a failed or slow trial is "
        "still an entry, so the failure and slow-trial policies of Table I do not apply. "
        "Per-participant shares and means are summarised as mean ± SD over participants, "
        "like Table I; depth among entries only over the participants who entered (n).",
        "",
        tables.safety_table_markdown(safety),
        "",
        "Files: " + ", ".join(link(p, out) for p in files[:4]),
        "",
    ]
    if stats.n_entered == 0:
        lines += [" ".join(stats.notes), ""]
        return lines
    c, f = stats.cochran.iloc[0], stats.friedman.iloc[0]
    if c["status"] == "ok":
        cochran = (
            f"Cochran's Q({c['dof']:.0f}) = {c['Q']:.2f}, {fmt_p(c['p'])} "
            f"({c['n_subjects']:.0f} participants)"
        )
    else:
        cochran = f"Cochran's Q {c['status']}: {c['note']}"
    if f["status"] == "ok":
        fried = (
            f"Friedman chi2({f['dof']:.0f}) = {f['Q']:.2f}, {fmt_p(f['p'])}, "
            f"Kendall's W = {f['kendall_W']:.3f}"
        )
    else:
        fried = f"Friedman test {f['status']}: {f['note']}"
    lines += [
        f"**Entered** ({stats.n_entered} of {len(counted)} trials). Whether a participant "
        f"entered at least once under a method: {cochran}. The share of a participant's "
        f"trials that entered: {fried}.",
        "",
    ]
    lines += [f"{n}\n" for n in stats.notes]
    lines += [
        sentence(m, stats.metrics[m], quiet_refusals=m == "depth_cm") + "\n"
        for m in ("depth_cm", "time_inside_s")
        if m in stats.metrics
    ]
    lines += ["Files: " + ", ".join(link(p, out) for p in files[4:]), ""]
    return lines


def fmt_p(p: float) -> str:
    """Return a p-value as text: 'p < 0.0001' below that, else four decimals."""
    if not np.isfinite(p):
        return "p = n/a"
    return "p < 0.0001" if p < 1e-4 else f"p = {p:.4f}"


def _p_cell(p: object) -> str:
    """A p-value for a table cell: '< 0.0001' or four decimals; empty if undefined."""
    v = float(p)  # type: ignore[arg-type]
    if not np.isfinite(v):
        return ""
    return "< 0.0001" if v < 1e-4 else f"{v:.4f}"


def _num(x: object, digits: int = 2) -> str:
    try:
        v = float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return str(x)
    return "" if not np.isfinite(v) else f"{v:.{digits}f}"


def _anova_markdown(anova: pd.DataFrame) -> str:
    rows = []
    for _, r in anova.iterrows():
        rows.append(
            {
                "metric": r["metric"],
                "test": r["test"],
                "status": r["status"],
                "n": _num(r["n_subjects"], 0),
                "df": f"{_num(r['df1'], 0)}, {_num(r['df2'], 0)}".strip(", "),
                "F / chi2": _num(r["F"] if np.isfinite(r["F"]) else r["chi2"]),
                "p": _p_cell(r["p"]),
                "Mauchly W (p)": f"{_num(r['mauchly_W'], 3)} ({_num(r['mauchly_p'], 3)})"
                if np.isfinite(r["mauchly_W"])
                else "",
                "GG eps": _num(r["eps_gg"], 3),
                "p (GG)": _p_cell(r["p_gg"]),
                "ges": _num(r["ges"], 3),
                "np2": _num(r["np2"], 3),
                "note": r["note"],
            }
        )
    return cast(str, pd.DataFrame(rows).to_markdown(index=False, disable_numparse=True))


def _posthoc_markdown(posthoc: pd.DataFrame) -> str:
    frame = posthoc.assign(
        **{
            "mean_A": posthoc["mean_A"].map(lambda v: _num(v, 3)),
            "mean_B": posthoc["mean_B"].map(lambda v: _num(v, 3)),
            "T": posthoc["T"].map(lambda v: _num(v, 3)),
            "dof": posthoc["dof"].map(lambda v: _num(v, 0)),
            "p_unc": posthoc["p_unc"].map(_p_cell),
            "p_holm": posthoc["p_holm"].map(_p_cell),
            "hedges_g": posthoc["hedges_g"].map(lambda v: _num(v, 3)),
        }
    )
    return cast(str, frame.to_markdown(index=False, disable_numparse=True))


def sentence(metric: str, s: MetricStats, *, quiet_refusals: bool = False) -> str:
    """The numbers of one metric written out, e.g. 'F(3, 45) = 12.34, p < 0.0001, ...'.

    ``quiet_refusals`` leaves out the tests refused for missing cells, where
    the text says why already (the depth of the entries, which a cell
    without an entry lacks).
    """
    name = {**METRIC_LONG_NAMES, **SAFETY_LONG_NAMES}[metric].capitalize()
    parts = []
    for _, r in s.anova.iterrows():
        if quiet_refusals and r["status"] == "refused":
            continue
        if r["status"] != "ok":
            what = "Repeated-measures ANOVA" if r["test"] == "rm_anova" else "Linear mixed model"
            parts.append(f"{what} {r['status']}: {r['note']}.")
        elif r["test"] == "rm_anova":
            parts.append(
                f"Repeated-measures ANOVA: F({r['df1']:.0f}, {r['df2']:.0f}) = {r['F']:.2f}, "
                f"{fmt_p(r['p'])}, generalized eta squared = {r['ges']:.3f} "
                f"(partial eta squared = {r['np2']:.3f}); Mauchly's W = {r['mauchly_W']:.3f}, "
                f"{fmt_p(r['mauchly_p'])}; Greenhouse-Geisser epsilon = {r['eps_gg']:.3f}, "
                f"F({r['df1_gg']:.2f}, {r['df2_gg']:.2f}), corrected {fmt_p(r['p_gg'])}."
            )
        else:
            parts.append(
                f"Linear mixed model (random intercept per participant, REML, "
                f"{r['n_subjects']:.0f} participants): Wald chi2({r['df1']:.0f}) = "
                f"{r['chi2']:.2f}, {fmt_p(r['p'])}."
            )
    f = s.friedman.iloc[0]
    if quiet_refusals and f["status"] == "refused":
        pass
    elif f["status"] == "ok":
        parts.append(
            f"Friedman chi2({f['dof']:.0f}) = {f['Q']:.2f}, {fmt_p(f['p'])}, "
            f"Kendall's W = {f['kendall_W']:.3f}."
        )
    else:
        parts.append(f"Friedman test {f['status']}: {f['note']}.")
    sig = s.posthoc[s.posthoc["p_holm"] < 0.05]
    if len(sig):
        pairs = "; ".join(
            f"{r['A']} vs {r['B']}: t({r['dof']:.0f}) = {r['T']:.2f}, Holm {fmt_p(r['p_holm'])}"
            for _, r in sig.iterrows()
        )
        parts.append(f"Holm-corrected pairwise differences at 0.05: {pairs}.")
    else:
        parts.append("No Holm-corrected pairwise difference at 0.05.")
    unit = {**METRIC_UNITS, **SAFETY_UNITS}[metric]
    return f"**{name}** ({unit}). " + " ".join(parts)


def link(path: Path, out: Path) -> str:
    """A Markdown link to ``path``, relative to the report's folder ``out``."""
    rel = path.relative_to(out).as_posix()
    return f"[{rel}]({rel})"


def _figure_lines(pngs: Sequence[Path], files: Sequence[Path], out: Path) -> list[str]:
    """Each PNG embedded, followed by links to the same figure's other formats."""
    lines = []
    for png in pngs:
        others = [p for p in files if p.parent == png.parent and p.stem == png.stem and p != png]
        lines += [f"![{png.stem}]({png.name})", ""]
        if others:
            lines += ["Vector: " + ", ".join(link(p, out) for p in others), ""]
    return lines


def _report_text(
    study: StudyData,
    metrics: pd.DataFrame,
    cell_means: pd.DataFrame,
    table: pd.DataFrame,
    stats: dict[str, MetricStats],
    breakdowns: list[Breakdown],
    files: list[Path],
    notes: list[str],
    exclusions: Sequence[Exclusion],
    failures: str,
    missing: str,
    levels: list[str],
    out: Path,
    slow_trials: str = "keep",
    safety_lines: Sequence[str] = (),
    verification: Sequence[str] = (),
    questionnaire_lines: Sequence[str] = (),
) -> str:
    t = study.trials
    main = t[~t["practice"].fillna(False).astype(bool)]
    aborted = main[main["status"] == "aborted"]
    not_run = main[main["status"].isin(["planned", "running"])]
    n_part = len(study.participants)
    lines = [
        "# Study analysis",
        "",
        f"Database: `{study.source}`. Participants: {n_part}. Methods: {', '.join(levels)}.",
        "",
        *_provenance(study, metrics),
        *verification,
        "## Data",
        "",
        f"- Trial rows: {len(t)} ({int(t['practice'].fillna(False).sum())} practice, "
        "not analysed).",
        f"- Completed, non-practice trials: {len(metrics)}.",
        f"- Aborted attempts: {len(aborted)} (kept in the database, re-run as a new attempt, "
        "not analysed).",
        f"- Planned or running trials never completed: {len(not_run)}.",
    ]
    counts = metrics.groupby("method").agg(
        completed=("trial_id", "size"),
        success=("success", "sum"),
        timeout=("timeout", "sum"),
        slow=("slow", "sum"),
        used=("used", "sum"),
    )
    counts["aborted_attempts"] = aborted.groupby("method").size()
    counts = counts.reindex(levels).fillna(0).astype(int)
    treatment = (
        "left out of the four metrics (a timeout's duration is the time limit, not the "
        "method's); they still count in the success rate"
        if failures == "exclude"
        else "kept in the four metrics (policy: include), durations at the time limit"
    )
    lines += [
        f"- Failed trials (timeouts): {int(metrics['timeout'].sum())}, {treatment}.",
        "",
        "Trials per method (`used` = trials that enter the metrics):",
        "",
        counts.reset_index().to_markdown(index=False),
        "",
        "Unit of analysis: the mean of each participant under each method; Table I gives "
        "the mean and SD (ddof 1) of those means over participants.",
        "",
        "Definitions: duration from the first user input to the release (`trials.duration_s`); "
        "travel distance, the length of the gripper's planar path over all samples of the "
        "trial; proximity, the smallest distance from the gripper centre to the obstacle's "
        "surface (negative inside it); cosine distance, 1 - cos of the angle between the raw "
        "user command and the executed command (planar), averaged over the steps with user "
        "input, x 1e-2. A step with input but a zero executed command counts as 1 "
        f"({int(metrics.loc[metrics['used'], 'n_zero_cmd_steps'].sum())} such steps in the "
        "analysed trials).",
        "",
        "## Exclusions",
        "",
    ]
    if exclusions:
        for ex in exclusions:
            n = int((metrics["excluded_reason"].fillna("").str.startswith(
                f"{ex.kind} {ex.target}:")).sum())  # fmt: skip
            lines.append(f"- {ex.kind} {ex.target}: {ex.reason} ({n} trial(s) excluded)")
    else:
        lines.append("None.")
    lines += ["", *_loop_timing(metrics, slow_trials)]
    lines += ["## Warnings", ""]
    lines += [f"> **Warning:** {n}\n" for n in notes] if notes else ["None."]
    lines += [
        "",
        "## Table I",
        "",
        tables.table_one_markdown(table),
        "",
        "Files: " + ", ".join(link(out / f"table1.{ext}", out) for ext in ("md", "tex", "csv")),
        "",
        *safety_lines,
        "## Statistics",
        "",
        "One-way repeated-measures ANOVA over methods on the participant means (pingouin), "
        "Mauchly's sphericity test, Greenhouse-Geisser correction, generalized eta squared "
        f"(afex's `ges`), Holm-corrected paired t-tests and the Friedman test. Missing-cell "
        f"policy: `{missing}`.",
        "",
    ]
    lines += [sentence(m, stats[m]) + "\n" for m in METRICS]
    stat_files = [p for p in files if p.parent == out and p.stem in (
        "anova", "posthoc", "friedman", "mixed_model")]  # fmt: skip
    lines += ["Files: " + ", ".join(link(p, out) for p in stat_files), ""]
    lines += ["### ANOVA", "", (out / "anova.md").read_text().rstrip(), ""]
    lines += ["### Pairwise comparisons (Holm)", "", (out / "posthoc.md").read_text().rstrip(), ""]
    lines += questionnaire_lines
    pngs = [p for p in files if p.suffix == ".png"]
    lines += ["## Figures", ""]
    if pngs:
        lines += [
            "PNG at 300 dpi, with PDF and SVG (vector) beside each; boxplots one IEEE column "
            "(3.5 in) wide, trajectory figures two (7.16 in). Boxplots of the participant means "
            "(Fig. 7); brackets mark the pairs whose Holm-corrected paired t-test is "
            "significant (* p < .05, ** p < .01, *** p < .001):",
            "",
        ]
        lines += _figure_lines([p for p in pngs if p.name.startswith("boxplot_")], files, out)
        lines += ["", "Top-down gripper paths of the analysed trials per environment and "
                  "method (Fig. 8; red target, grey other objects, blue pole, green "
                  "place, white triangle start; the legend names each method's colour):",
                  ""]  # fmt: skip
        trajectories = [p for p in pngs if p.name.startswith("trajectories_")]
        lines += _figure_lines(trajectories, files, out)
    else:
        lines.append("Not drawn (figures were turned off).")
    lines.append("")
    for b in breakdowns:
        lines += [
            f"## Breakdown: {b.factor.removesuffix('_index')} {b.level}",
            "",
            tables.table_one_markdown(b.table),
            "",
        ]
        lines += [sentence(m, b.stats[m]) + "\n" for m in METRICS]
        lines += ["Files: " + ", ".join(link(p, out) for p in b.files), ""]
    lines += ["## Data files", "", "- " + link(out / "trial_metrics.csv", out)
              + ": one row per completed trial, with `used` and `excluded_reason`",
              "- " + link(out / "cell_means.csv", out)
              + ": one row per participant x method (empty cells kept)", ""]  # fmt: skip
    return "\n".join(lines)

"""The report of a sweep (``study sweep``): Table I per cell, effects across the grid, orderings.

A sweep runs replicate cohorts of simulated participants for every cell of
a grid over protocol settings and describes itself in ``DIR/manifest.json``
(format 1: the sweep's name, its base protocol and hash, the grid, the
fixed settings, the number of replicates, and per cell its settings and its
cohorts, each with its seed, its database path relative to ``DIR`` and
whether every scheduled trial completed). `sweep_report` reads the manifest
and every complete cohort database, and writes ``DIR/report/``:

- per cell (``cells/<id>/``): the study's own analysis of each replicate
  cohort (`analysis.report.analyze`, in ``cells/<id>/rNN/``); Table I and the
  Safety table pooled over the replicates; the spread of the replicates'
  Table I means; per metric the rm-ANOVA's generalized and partial eta
  squared and Greenhouse-Geisser-corrected p per replicate and pooled; the
  boxplots of the pooled participant means, and figures of the effect sizes
  and of the entries into the obstacle;
- across the grid: per metric a figure of how the effect size and the
  corrected p move across the grid (``grid_<metric>.png``, `grid_figure`);
- which of the paper's orderings (`ORDERINGS`) hold in which cells: per cell
  the share of replicates in which each holds and whether it holds on the
  pooled means;
- ``report.md`` tying it together, and CSVs to re-plot: ``sweep_stats.csv``
  (one row per cell x replicate x metric), ``sweep_pooled.csv`` (per cell x
  metric, pooled), ``sweep_safety.csv`` (the Safety table per cell x
  replicate and pooled), ``orderings.csv`` and ``orderings_replicates.csv``.

How replicates are combined. The replicates of a cell are cohorts of
distinct simulated people drawn from the same population (replicate r runs
under the base protocol's seed + r, which gives other participants and
other trial noise), so the pooled cell is one larger study: its Table I is
the mean and SD over all the participants' means of the cell's analysed
replicates (participant codes are made unique as ``r00:S01``), and its
ANOVA is the rm-ANOVA of those participants (four methods, N participants
per replicate and R replicates: F(3, 3(RN - 1))). The pooled p therefore belongs
to a study R times the size of one cohort; the p of one cohort, and how it
varies between replicates, is in the per-replicate rows. The spread across
replicates is the mean, SD (ddof 1), minimum and maximum of the replicates'
Table I means.

Cohorts left out: one that is incomplete (``complete`` false in the
manifest, or a database that still has planned or running trials), missing
from the manifest, whose database is missing or unreadable or refused by the
analysis, or whose trials ran under another protocol than the manifest
names. Each is listed with the reason in report.md, its warnings and the
summary, and left out of every table, figure and check. A missing or
malformed manifest is a one-line `analysis.errors.ManifestError` (an
`InvalidOptionError`: bad input, ``study`` exits with code 2); a sweep
without a single cohort to analyse, a one-line `analysis.errors.NoDataError`.
`read_manifest` is the one reader of the manifest: `analysis.power` reads
the sweeps of its route (a) with it too.

Example::

    from pathlib import Path
    from analysis.sweep import sweep_report

    result = sweep_report(Path("sweeps/ng-floor"))  # writes sweeps/ng-floor/report/
    print(result.summary)  # a few lines; result.report_path is report.md
"""

from __future__ import annotations

import itertools
import json
import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn, cast

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import sqlalchemy as sa
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from analysis import figures as plots
from analysis import tables
from analysis.errors import AnalysisWarning, Error, InvalidOptionError, ManifestError, NoDataError
from analysis.metrics import METRIC_LABELS, METRIC_LONG_NAMES, METRIC_UNITS, METRICS
from analysis.report import (
    FAILURE_POLICIES,
    SLOW_POLICIES,
    AnalysisResult,
    FailurePolicy,
    SlowPolicy,
    analyze,
    fmt_p,
    link,
    method_levels,
    sentence,
    write,
    write_tables,
)
from analysis.stats import MISSING_POLICIES, MetricStats, MissingPolicy, analyse_metric

MANIFEST_NAME = "manifest.json"
MANIFEST_FORMAT = 1
#: the significance level of the p figures' line and of the "p < alpha" counts
DEFAULT_ALPHA = 0.05
#: a p that underflowed to 0 is drawn at this value on the log axis
P_FLOOR = 1e-300
#: the columns of the per-replicate and pooled frames before the grid fields
_RESERVED_COLUMNS = frozenset(
    {"cell", "label", "replicate", "seed", "n_participants", "n_replicates", "metric"}
)


# --------------------------------------------------------------------------- manifest


@dataclass(frozen=True)
class SweepCohort:
    """One replicate cohort of a cell, as the manifest lists it (paths resolved against DIR)."""

    cell: str
    replicate: int
    seed: int
    dir: str
    #: the database as the manifest names it (a path relative to DIR, or a SQLAlchemy URL)
    db: str
    #: the SQLAlchemy URL the analysis reads
    db_url: str
    #: the database file, or None for a URL
    db_path: Path | None
    #: the cohort's protocol file (resolved against DIR), None when the manifest names none
    protocol: Path | None
    protocol_hash: str
    participants: int
    complete: bool

    @property
    def tag(self) -> str:
        """``r00``, ``r01``, ...: the replicate's folder name in the report."""
        return f"r{self.replicate:02d}"

    @property
    def db_missing(self) -> bool:
        """Whether the cohort's database file does not exist (never for a URL)."""
        return self.db_path is not None and not self.db_path.is_file()


@dataclass(frozen=True)
class SweepCell:
    """One cell of the grid: its settings and its replicate cohorts."""

    id: str
    settings: dict[str, Any]
    label: str
    cohorts: tuple[SweepCohort, ...]


@dataclass(frozen=True)
class SweepManifest:
    """``DIR/manifest.json``, read and checked (`read_manifest`)."""

    sweep_dir: Path
    name: str
    base_protocol: str
    base_hash: str
    replicates: int
    grid: dict[str, list[Any]]
    fixed: dict[str, Any]
    cells: tuple[SweepCell, ...]

    @property
    def fields(self) -> list[str]:
        """The grid's fields, in the manifest's order."""
        return list(self.grid)

    @property
    def cohorts(self) -> tuple[SweepCohort, ...]:
        """Every cell's cohorts, cell by cell in the manifest's order."""
        return tuple(c for cell in self.cells for c in cell.cohorts)


def _plain(value: Any) -> Any:
    """A grid value as a frame or CSV holds it: a number, text or bool as it is, else JSON."""
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return json.dumps(value, sort_keys=True)


def _key(value: Any) -> str:
    """A grid value as a key to compare by (1 and 1.0 stay distinct from True)."""
    return json.dumps(value, sort_keys=True)


_KIND_NAMES: dict[type, str] = {
    int: "an integer",
    str: "text",
    bool: "true/false",
    list: "a list",
    dict: "an object",
}


def _type_name(value: Any) -> str:
    return {dict: "an object", list: "a list", str: "text", bool: "true/false"}.get(
        type(value), type(value).__name__
    )


class _Reader:
    """Typed look-ups in the manifest's JSON that fail with one line naming the place."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, where: str, problem: str) -> ManifestError:
        place = f"{self.path}: {where}" if where else str(self.path)
        return ManifestError(f"{place} {problem}")

    def inside(self, root: Path, relative: str, where: str) -> Path:
        """``root / relative`` resolved; it must stay inside ``root``."""
        path = (root / relative).resolve()
        if not path.is_relative_to(root.resolve()):
            raise self.fail(where, f"{relative!r} is outside the sweep folder")
        return path

    def get(
        self, obj: Mapping[str, Any], key: str, kind: type | tuple[type, ...], where: str
    ) -> Any:
        at = f"{where}.{key}" if where else key
        if key not in obj:
            raise self.fail("", f"lacks {at}")
        value = obj[key]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        # JSON true is a Python int too: a count must not be a bool
        wrong = isinstance(value, bool) and bool not in kinds
        if wrong or not isinstance(value, kinds):
            names = " or ".join(_KIND_NAMES.get(k, k.__name__) for k in kinds)
            raise self.fail(at, f"must be {names}, got {_type_name(value)} {value!r:.60}")
        return value


def read_manifest(sweep_dir: str | Path) -> SweepManifest:
    """Return the sweep's manifest (``DIR/manifest.json``), checked (`ManifestError` if not).

    Checks the format (1), the types of every field, that the grid is a
    non-empty object of non-empty lists, that each cell's settings give one
    of the grid's values for each of its fields (and no other field), that
    cell ids and a cell's replicates are unique, and that database and
    protocol paths stay inside ``DIR``. Every refusal is one line naming
    the file and the place in it.
    """
    root = Path(sweep_dir)
    if not root.is_dir():
        raise ManifestError(
            f"sweep folder {root} does not exist or is not a folder (the --out folder of"
            " study sweep)"
        )
    path = root / MANIFEST_NAME
    r = _Reader(path)
    if not path.is_file():
        raise ManifestError(
            f"no {MANIFEST_NAME} in {root}: not a sweep folder (study sweep writes it first)"
        )
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise r.fail("", f"cannot be read: {e.strerror or e}") from e
    except UnicodeDecodeError as e:
        raise r.fail("", f"is not UTF-8 text ({e.reason} at byte {e.start})") from e
    except json.JSONDecodeError as e:
        raise r.fail("", f"is not valid JSON: {e.msg} (line {e.lineno}, column {e.colno})") from e
    if not isinstance(data, dict):
        raise r.fail("", f"must hold a JSON object, got {_type_name(data)}")
    fmt = r.get(data, "format", int, "")
    if fmt != MANIFEST_FORMAT:
        raise r.fail("format", f"is {fmt}; this analysis reads format {MANIFEST_FORMAT}")
    name = r.get(data, "name", str, "")
    base_protocol = r.get(data, "base_protocol", str, "")
    base_hash = r.get(data, "base_hash", str, "")
    replicates = r.get(data, "replicates", int, "")
    if replicates < 1:
        raise r.fail("replicates", f"must be at least 1, got {replicates}")
    grid = r.get(data, "grid", dict, "")
    if not grid:
        raise r.fail("grid", "is empty: a sweep needs at least one field")
    for fld in grid:
        values = r.get(grid, fld, list, "grid")
        if not values:
            raise r.fail(f"grid.{fld}", "has no values")
        if fld in _RESERVED_COLUMNS:
            raise r.fail(f"grid.{fld}", "clashes with a column of the report: not a grid field")
    fixed = r.get(data, "fixed", dict, "") if "fixed" in data else {}
    raw_cells = r.get(data, "cells", list, "")
    if not raw_cells:
        raise r.fail("cells", "is empty")
    cells: list[SweepCell] = []
    seen: set[str] = set()
    allowed = {fld: {_key(v) for v in values} for fld, values in grid.items()}
    for i, raw in enumerate(raw_cells):
        where = f"cells[{i}]"
        if not isinstance(raw, dict):
            raise r.fail(where, f"must be an object, got {_type_name(raw)}")
        cell_id = r.get(raw, "id", str, where)
        if not cell_id.strip() or "/" in cell_id or cell_id in (".", ".."):
            raise r.fail(f"{where}.id", f"must be a folder name, got {cell_id!r}")
        if cell_id in seen:
            raise r.fail(f"{where}.id", f"{cell_id!r} is used by another cell")
        seen.add(cell_id)
        settings = r.get(raw, "settings", dict, where)
        if set(settings) != set(grid):
            raise r.fail(
                f"{where}.settings",
                f"must set exactly the grid's fields {sorted(grid)}, got {sorted(settings)}",
            )
        for fld, value in settings.items():
            if _key(value) not in allowed[fld]:
                raise r.fail(
                    f"{where}.settings.{fld}", f"is {value!r}, not one of the grid's {grid[fld]}"
                )
        label = r.get(raw, "label", str, where) if "label" in raw else settings_label(settings)
        cohorts = _read_cohorts(r, root, cell_id, r.get(raw, "cohorts", list, where), where)
        cells.append(SweepCell(cell_id, dict(settings), label, cohorts))
    return SweepManifest(
        root, name, base_protocol, base_hash, replicates, dict(grid), dict(fixed), tuple(cells)
    )


def settings_label(settings: Mapping[str, Any]) -> str:
    """Grid settings as one label: ``'design.participants=4, design.sets=1'`` (in their order)."""
    return ", ".join(f"{k}={v}" for k, v in settings.items())


def _read_cohorts(
    r: _Reader, root: Path, cell_id: str, raw_cohorts: list[Any], where: str
) -> tuple[SweepCohort, ...]:
    cohorts: list[SweepCohort] = []
    replicates: set[int] = set()
    for j, raw in enumerate(raw_cohorts):
        at = f"{where}.cohorts[{j}]"
        if not isinstance(raw, dict):
            raise r.fail(at, f"must be an object, got {_type_name(raw)}")
        replicate = r.get(raw, "replicate", int, at)
        if replicate < 0 or replicate in replicates:
            raise r.fail(f"{at}.replicate", f"{replicate} is negative or used twice in the cell")
        replicates.add(replicate)
        db = r.get(raw, "db", str, at)
        if "://" in db:  # a server database: the URL as it is
            db_url, db_path = db, None
        else:
            db_path = r.inside(root, db, f"{at}.db")
            db_url = f"sqlite:///{db_path}"
        protocol = None
        if "protocol" in raw:
            protocol = r.inside(root, r.get(raw, "protocol", str, at), f"{at}.protocol")
        participants = r.get(raw, "participants", int, at)
        if participants < 1:
            raise r.fail(f"{at}.participants", f"must be at least 1, got {participants}")
        cohorts.append(
            SweepCohort(
                cell=cell_id,
                replicate=replicate,
                seed=r.get(raw, "seed", int, at),
                dir=r.get(raw, "dir", str, at) if "dir" in raw else str(Path(db).parent),
                db=db,
                db_url=db_url,
                db_path=db_path,
                protocol=protocol,
                protocol_hash=r.get(raw, "protocol_hash", str, at),
                participants=participants,
                complete=r.get(raw, "complete", bool, at),
            )
        )
    return tuple(sorted(cohorts, key=lambda c: c.replicate))


# --------------------------------------------------------------------------- orderings


@dataclass(frozen=True)
class Ordering:
    """One of the paper's orderings of the methods, as a check on a measure's means.

    ``below`` lists pairs ``(a, b)`` meaning "a's mean is strictly below
    b's"; the ordering holds when every pair does. It is undefined (None)
    when a method has no finite value, and, with ``needs_spread``, when every
    method has the same value (no trial entered, say: nothing to order).
    ``measure`` is a Table I metric (its mean over participants) or
    ``entered_pct`` (the Safety table's share of trials that entered).
    """

    name: str
    title: str
    claim: str
    measure: str
    below: tuple[tuple[str, str], ...]
    needs_spread: bool = False

    @property
    def methods(self) -> list[str]:
        return list(dict.fromkeys(m for pair in self.below for m in pair))

    def holds(self, values: Mapping[str, float]) -> bool | None:
        """Whether the ordering holds on ``values`` (method -> mean); None if undefined."""
        got = {m: float(values.get(m, math.nan)) for m in self.methods}
        if not all(math.isfinite(v) for v in got.values()):
            return None
        if self.needs_spread and len(set(got.values())) == 1:
            return None
        return all(got[a] < got[b] for a, b in self.below)


ORDERINGS: tuple[Ordering, ...] = (
    Ordering(
        "ng_safest",
        "NG safest (proximity)",
        "Section VIII: NG kept the gripper farthest from the obstacle, its minimum proximity"
        " the largest of the four methods (Table I: NG 7.4 cm; DC 5.5, LB 6.6, OA 6.5)."
        " Proximity is the gripper centre's smallest distance to the pole's surface, negative"
        " inside it, so larger is safer.",
        "proximity_cm",
        (("DC", "NG"), ("LB", "NG"), ("OA", "NG")),
    ),
    Ordering(
        "cosine_dc_oa_ng_lb",
        "Cosine DC < OA < NG < LB",
        "Table I and Section VIII: the disagreement between the user's and the executed"
        " command, DC 0.4 < OA 1.5 < NG 6.6 < LB 19.2 (x 1e-2).",
        "cosine_e2",
        (("DC", "OA"), ("OA", "NG"), ("NG", "LB")),
    ),
    Ordering(
        "ng_faster_than_dc",
        "NG faster than DC",
        "Table I and Section VIII: NG's task duration was shorter than direct control's"
        " (12.7 s vs 14.1 s).",
        "duration_s",
        (("NG", "DC"),),
    ),
    Ordering(
        "ng_fewest_entries",
        "NG fewest entries",
        "The Safety table's reading of 'NG safest' (not in the paper): the share of NG's trials"
        " whose gripper centre entered the pole is below every other method's; undefined when"
        " no trial entered (or all methods entered equally often).",
        "entered_pct",
        (("NG", "DC"), ("NG", "LB"), ("NG", "OA")),
        needs_spread=True,
    ),
)
"""The named checks of `sweep_report`, in the order of its table."""


def ordering_values(
    table_one: pd.DataFrame, safety_table: pd.DataFrame | None, measure: str
) -> dict[str, float]:
    """The per-method values an ordering compares: Table I means, or the Safety table's share."""
    if measure == "entered_pct":
        if safety_table is None or safety_table.empty:
            return {}
        return {
            str(m): float(v)
            for m, v in zip(safety_table["method"], safety_table["entered_pct"], strict=True)
        }
    part = table_one[table_one["metric"] == measure]
    return {str(m): float(v) for m, v in zip(part["method"], part["mean"], strict=True)}


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class SkippedCohort:
    """A cohort left out of the report, and why (seed and database None when not listed)."""

    cell: str
    label: str
    replicate: int
    seed: int | None
    db: str | None
    reason: str

    @classmethod
    def of(cls, cohort: SweepCohort, label: str, reason: str) -> SkippedCohort:
        return cls(cohort.cell, label, cohort.replicate, cohort.seed, cohort.db, reason)

    @property
    def tag(self) -> str:
        return f"r{self.replicate:02d}"


@dataclass
class ReplicateResult:
    """One analysed cohort: the study's own analysis of its database."""

    cohort: SweepCohort
    analysis: AnalysisResult


@dataclass
class CellResult:
    """What the report computed for one cell (pooled frames None without an analysed cohort)."""

    cell: SweepCell
    replicates: list[ReplicateResult]
    skipped: list[SkippedCohort]
    levels: list[str] = field(default_factory=list)
    cell_means: pd.DataFrame | None = None
    table_one: pd.DataFrame | None = None
    spread: pd.DataFrame | None = None
    safety_table: pd.DataFrame | None = None
    stats: dict[str, MetricStats] = field(default_factory=dict)
    #: ordering name -> whether it holds on the pooled means (None: undefined)
    pooled_orderings: dict[str, bool | None] = field(default_factory=dict)
    #: ordering name -> per replicate (in ``replicates`` order) whether it holds
    replicate_orderings: dict[str, list[bool | None]] = field(default_factory=dict)
    files: list[Path] = field(default_factory=list)


@dataclass
class SweepReport:
    """What `sweep_report` computed and wrote; ``summary`` is a few lines to print."""

    out_dir: Path
    report_path: Path
    summary: str
    manifest: SweepManifest
    cells: list[CellResult]
    skipped: list[SkippedCohort]
    #: one row per cell x analysed replicate x metric (``sweep_stats.csv``)
    stats: pd.DataFrame
    #: one row per cell x metric, the pooled analysis (``sweep_pooled.csv``)
    pooled: pd.DataFrame
    #: one row per cell x ordering (``orderings.csv``)
    orderings: pd.DataFrame
    files: list[Path]
    warnings: list[str]

    @property
    def n_analysed(self) -> int:
        return sum(len(c.replicates) for c in self.cells)


# --------------------------------------------------------------------------- checks


def _trial_counts(db_url: str) -> tuple[dict[str, int], list[str]]:
    """Per status the number of trials (practice too), and the completed trials' protocols.

    A plain query of the ``trials`` table (the columns `analysis.load` reads):
    loading the whole study only to learn whether it is complete would read
    every sample.
    """
    engine = sa.create_engine(db_url)
    try:
        meta = sa.MetaData()
        meta.reflect(engine, only=lambda name, _: name == "trials")
        if "trials" not in meta.tables or "status" not in meta.tables["trials"].c:
            raise NoDataError("it has no trials table: not a study database")
        t = meta.tables["trials"]
        with engine.connect() as conn:
            counts = {
                str(status): int(n)
                for status, n in conn.execute(
                    sa.select(t.c.status, sa.func.count()).group_by(t.c.status)
                )
            }
            hashes: list[str] = []
            if "protocol_hash" in t.c:
                query = sa.select(t.c.protocol_hash).where(t.c.status == "completed").distinct()
                hashes = sorted(str(h) for (h,) in conn.execute(query) if h is not None)
    finally:
        engine.dispose()
    return counts, hashes


def _cohort_problem(cohort: SweepCohort) -> str | None:
    """Why a cohort cannot be analysed (module docstring), or None."""
    if cohort.db_missing:
        return (
            f"not complete: not started (no database {cohort.db})"
            if not cohort.complete
            else f"marked complete, but its database {cohort.db} does not exist"
        )
    try:
        counts, hashes = _trial_counts(cohort.db_url)
    except (Error, sa.exc.SQLAlchemyError) as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        return f"its database {cohort.db} cannot be read: {first}"
    total = sum(counts.values())
    done = counts.get("completed", 0) + counts.get("aborted", 0)
    pending = counts.get("planned", 0) + counts.get("running", 0)
    scheduled = total - counts.get("aborted", 0)  # an aborted attempt is re-run, not scheduled
    if not cohort.complete:
        return (
            f"not complete: {counts.get('completed', 0)} of {scheduled} scheduled trials completed"
        )
    if pending or not done:
        return (
            f"marked complete, but {pending} of {scheduled} scheduled trials are not completed"
            f" in {cohort.db}"
        )
    other = [h for h in hashes if h != cohort.protocol_hash]
    if other:
        return (
            f"its trials ran under protocol {', '.join(h[:12] for h in other)}, not the"
            f" manifest's {cohort.protocol_hash[:12]}"
        )
    return None


# --------------------------------------------------------------------------- the report


def sweep_report(
    sweep_dir: str | Path,
    out: str | Path | None = None,
    *,
    progress: Callable[[int, int], None] | None = None,
    alpha: float = DEFAULT_ALPHA,
    failures: FailurePolicy = "exclude",
    missing: MissingPolicy = "mixedlm",
    slow_trials: SlowPolicy = "keep",
    figures: bool = True,
    echo: Callable[[str], None] | None = None,
) -> SweepReport:
    """Analyse every complete cohort of the sweep in ``sweep_dir`` and write the report; return it.

    ``out`` defaults to ``sweep_dir/report``. ``progress(done, total)`` is
    called as the cohorts are analysed (``total`` the complete cohorts).
    ``failures``, ``missing`` and ``slow_trials`` are `analysis.report.analyze`'s
    policies, applied to every cohort. ``alpha`` is the significance level of
    the p figures and counts. ``figures=False`` draws nothing. Warnings (the
    cohorts' analysis warnings, skipped cohorts) go to ``echo`` and into
    report.md. A missing or malformed manifest raises `ManifestError` (an
    `InvalidOptionError`); a sweep without a single complete cohort, `NoDataError`.
    """
    if failures not in FAILURE_POLICIES:
        raise InvalidOptionError(f"failures must be one of {FAILURE_POLICIES}, got {failures!r}")
    if missing not in MISSING_POLICIES:
        raise InvalidOptionError(f"missing must be one of {MISSING_POLICIES}, got {missing!r}")
    if slow_trials not in SLOW_POLICIES:
        raise InvalidOptionError(f"slow_trials must be one of {SLOW_POLICIES}, got {slow_trials!r}")
    if not (0.0 < alpha < 1.0):
        raise InvalidOptionError(f"alpha must be between 0 and 1, got {alpha}")
    manifest = read_manifest(sweep_dir)
    target = Path(out) if out is not None else manifest.sweep_dir / "report"
    say = echo or (lambda _msg: None)

    skipped: list[SkippedCohort] = []
    todo: list[tuple[SweepCell, SweepCohort]] = []
    for cell in manifest.cells:
        listed = {c.replicate for c in cell.cohorts}
        for replicate in range(manifest.replicates):
            if replicate not in listed:
                skipped.append(
                    SkippedCohort(cell.id, cell.label, replicate, None, None, "not in the manifest")
                )
        for cohort in cell.cohorts:
            problem = _cohort_problem(cohort)
            if problem is None:
                todo.append((cell, cohort))
            else:
                skipped.append(SkippedCohort.of(cohort, cell.label, problem))
    if not todo:
        _nothing_to_analyse(manifest, skipped)
    target.mkdir(parents=True, exist_ok=True)

    analysed: dict[str, list[ReplicateResult]] = {c.id: [] for c in manifest.cells}
    cohort_notes: list[str] = []
    for done, (cell, cohort) in enumerate(todo, start=1):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", AnalysisWarning)  # said once, in the report
                result = analyze(
                    cohort.db_url,
                    target / "cells" / cell.id / cohort.tag,
                    failures=failures,
                    missing=missing,
                    slow_trials=slow_trials,
                    figures=False,
                )
        except Error as e:  # a database the analysis refuses (schema, no data): say which
            skipped.append(SkippedCohort.of(cohort, cell.label, f"cannot be analysed: {e}"))
            continue
        finally:
            if progress is not None:
                progress(done, len(todo))
        cohort_notes += [f"[{cell.id} {cohort.tag}] {w}" for w in result.warnings]
        n_found = result.cell_means["participant"].nunique()
        if n_found != cohort.participants:
            cohort_notes.append(
                f"[{cell.id} {cohort.tag}] the manifest says {cohort.participants} participants,"
                f" the database has {n_found}"
            )
        analysed[cell.id].append(ReplicateResult(cohort, result))
    if not any(analysed.values()):
        _nothing_to_analyse(manifest, skipped)
    position = {c.id: i for i, c in enumerate(manifest.cells)}
    skipped.sort(key=lambda s: (position[s.cell], s.replicate))
    notes = [f"[{s.cell} {s.tag}] left out: {s.reason}" for s in skipped] + cohort_notes

    files: list[Path] = []
    cells: list[CellResult] = []
    for cell in manifest.cells:
        result_cell = _pool_cell(
            cell, analysed[cell.id], [s for s in skipped if s.cell == cell.id], missing
        )
        notes += [f"[{cell.id} pooled] {w}" for s in result_cell.stats.values() for w in s.warnings]
        cells.append(result_cell)

    stats = _stats_frame(manifest, cells)
    pooled = _pooled_frame(manifest, cells)
    orderings, per_replicate = _orderings_frames(manifest, cells)
    safety = _safety_frame(manifest, cells)
    for result_cell in cells:
        if result_cell.replicates:
            result_cell.files = _write_cell(
                target, result_cell, stats, pooled, alpha=alpha, figures=figures
            )
            files += result_cell.files
    files.append(write(target / "sweep_stats.csv", stats.to_csv(index=False)))
    files.append(write(target / "sweep_pooled.csv", pooled.to_csv(index=False)))
    files.append(write(target / "sweep_safety.csv", safety.to_csv(index=False)))
    files.append(write(target / "orderings.csv", orderings.to_csv(index=False)))
    files.append(write(target / "orderings_replicates.csv", per_replicate.to_csv(index=False)))
    grid_files: list[Path] = []
    if figures:
        for metric in METRICS:
            fig = grid_figure(stats, metric, manifest.grid, alpha=alpha)
            path = target / f"grid_{metric}.png"
            fig.savefig(path, dpi=100, pil_kwargs={"compress_level": 1})
            plt.close(fig)
            grid_files.append(path)
    files += grid_files

    for note in notes:
        say(f"WARNING: {note}")
    report_path = target / "report.md"
    text = _report_text(
        manifest, cells, skipped, stats, orderings, grid_files, notes, target, alpha,
        failures, missing, slow_trials,
    )  # fmt: skip
    write(report_path, text)
    summary = _summary(manifest, cells, skipped, orderings, report_path)
    return SweepReport(
        out_dir=target,
        report_path=report_path,
        summary=summary,
        manifest=manifest,
        cells=cells,
        skipped=skipped,
        stats=stats,
        pooled=pooled,
        orderings=orderings,
        files=files,
        warnings=notes,
    )


def _nothing_to_analyse(manifest: SweepManifest, skipped: Sequence[SkippedCohort]) -> NoReturn:
    first = skipped[0]
    raise NoDataError(
        f"no complete cohort to analyse in {manifest.sweep_dir}: all {len(skipped)} cohorts"
        f" are incomplete or unreadable (first: {first.cell} {first.tag}, {first.reason})"
    )


def _relabel(frame: pd.DataFrame, tag: str) -> pd.DataFrame:
    out = frame.copy()
    out["participant"] = tag + ":" + out["participant"].astype(str)
    out["method"] = out["method"].astype(str)
    return out


def _pool_cell(
    cell: SweepCell,
    replicates: list[ReplicateResult],
    skipped: list[SkippedCohort],
    missing: MissingPolicy,
) -> CellResult:
    """Pool the cell's analysed replicates (module docstring) and check the orderings."""
    out = CellResult(cell, replicates, skipped)
    if not replicates:
        out.pooled_orderings = {o.name: None for o in ORDERINGS}
        out.replicate_orderings = {o.name: [] for o in ORDERINGS}
        return out
    methods = pd.concat([r.analysis.cell_means["method"].astype(str) for r in replicates])
    levels = method_levels(methods)
    out.levels = levels
    cell_means = pd.concat(
        [_relabel(r.analysis.cell_means, r.cohort.tag) for r in replicates], ignore_index=True
    )
    safety_cells = pd.concat(
        [_relabel(r.analysis.safety_cells, r.cohort.tag) for r in replicates], ignore_index=True
    )
    out.cell_means = cell_means
    out.table_one = tables.table_one(cell_means, levels=levels)
    out.safety_table = tables.safety_table(safety_cells, levels=levels)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AnalysisWarning)
        out.stats = {
            m: analyse_metric(cell_means, m, levels=levels, missing=missing) for m in METRICS
        }
    means = pd.concat(
        [r.analysis.table_one.assign(replicate=r.cohort.replicate) for r in replicates],
        ignore_index=True,
    )
    grouped = means.groupby(["method", "metric"], sort=False)["mean"]
    spread = grouped.agg(
        n_replicates="count",
        mean="mean",
        sd=lambda v: float(v.std(ddof=1)) if v.notna().sum() > 1 else math.nan,
        min="min",
        max="max",
    ).reset_index()
    order = {m: i for i, m in enumerate(levels)}
    spread["_o"] = spread["method"].map(order)
    out.spread = spread.sort_values(["_o"], kind="stable").drop(columns="_o")
    out.spread = out.spread.reset_index(drop=True)
    for o in ORDERINGS:
        out.pooled_orderings[o.name] = o.holds(
            ordering_values(out.table_one, out.safety_table, o.measure)
        )
        out.replicate_orderings[o.name] = [
            o.holds(ordering_values(r.analysis.table_one, r.analysis.safety_table, o.measure))
            for r in replicates
        ]
    return out


# --------------------------------------------------------------------------- frames

STAT_COLUMNS: tuple[str, ...] = (
    "test",
    "status",
    "n_subjects",
    "df1",
    "df2",
    "F",
    "p",
    "eps_gg",
    "p_gg",
    "ges",
    "np2",
)
"""The rm-ANOVA's columns (`analysis.stats.ANOVA_COLUMNS`) the sweep's frames carry."""


def _anova_values(s: MetricStats) -> dict[str, Any]:
    """The rm-ANOVA row's values (refused or undefined: NaN, with the note), and MixedLM's p."""
    rm = s.anova[s.anova["test"] == "rm_anova"].iloc[0]
    row: dict[str, Any] = {c: rm[c] for c in STAT_COLUMNS}
    mixed = s.anova[s.anova["test"] == "mixedlm"]
    row["p_mixedlm"] = float(mixed.iloc[0]["p"]) if len(mixed) else math.nan
    row["note"] = rm["note"]
    return row


def _means(table_one: pd.DataFrame, metric: str, levels: Sequence[str]) -> dict[str, float]:
    part = table_one[table_one["metric"] == metric].set_index("method")
    return {f"mean_{m}": float(part.at[m, "mean"]) if m in part.index else math.nan for m in levels}


def _all_levels(cells: Sequence[CellResult]) -> list[str]:
    return method_levels(pd.Series([m for c in cells for m in c.levels], dtype=object))


def _settings(manifest: SweepManifest, cell: SweepCell) -> dict[str, Any]:
    return {f: _plain(cell.settings[f]) for f in manifest.fields}


def _stats_frame(manifest: SweepManifest, cells: Sequence[CellResult]) -> pd.DataFrame:
    """One row per cell x analysed replicate x metric (``sweep_stats.csv``)."""
    levels = _all_levels(cells)
    rows = []
    for c in cells:
        for r in c.replicates:
            n = int(r.analysis.cell_means["participant"].nunique())
            for metric in METRICS:
                rows.append(
                    {
                        "cell": c.cell.id,
                        "label": c.cell.label,
                        **_settings(manifest, c.cell),
                        "replicate": r.cohort.replicate,
                        "seed": r.cohort.seed,
                        "n_participants": n,
                        "metric": metric,
                        **_anova_values(r.analysis.stats[metric]),
                        **_means(r.analysis.table_one, metric, levels),
                    }
                )
    columns = [
        "cell", "label", *manifest.fields, "replicate", "seed", "n_participants", "metric",
        *STAT_COLUMNS, "p_mixedlm", "note", *(f"mean_{m}" for m in levels),
    ]  # fmt: skip
    return pd.DataFrame(rows, columns=columns)


def _pooled_frame(manifest: SweepManifest, cells: Sequence[CellResult]) -> pd.DataFrame:
    """One row per cell x metric with the pooled analysis (``sweep_pooled.csv``)."""
    levels = _all_levels(cells)
    rows = []
    for c in cells:
        if c.table_one is None:
            continue
        n = int(c.cell_means["participant"].nunique()) if c.cell_means is not None else 0
        for metric in METRICS:
            rows.append(
                {
                    "cell": c.cell.id,
                    "label": c.cell.label,
                    **_settings(manifest, c.cell),
                    "n_replicates": len(c.replicates),
                    "n_participants": n,
                    "metric": metric,
                    **_anova_values(c.stats[metric]),
                    **_means(c.table_one, metric, levels),
                }
            )
    columns = [
        "cell", "label", *manifest.fields, "n_replicates", "n_participants", "metric",
        *STAT_COLUMNS, "p_mixedlm", "note", *(f"mean_{m}" for m in levels),
    ]  # fmt: skip
    return pd.DataFrame(rows, columns=columns)


def _safety_frame(manifest: SweepManifest, cells: Sequence[CellResult]) -> pd.DataFrame:
    """The Safety table per cell x replicate (and ``pooled``), one row per method."""
    frames = []
    for c in cells:
        parts = [(str(r.cohort.replicate), r.analysis.safety_table) for r in c.replicates]
        if c.safety_table is not None:
            parts.append(("pooled", c.safety_table))
        for replicate, table in parts:
            frame = table.copy()
            frame.insert(0, "replicate", replicate)
            for i, (k, v) in enumerate(_settings(manifest, c.cell).items()):
                frame.insert(i, k, v)
            frame.insert(0, "label", c.cell.label)
            frame.insert(0, "cell", c.cell.id)
            frames.append(frame)
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


def _orderings_frames(
    manifest: SweepManifest, cells: Sequence[CellResult]
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(per cell x ordering: replicates holding and the pooled verdict; per replicate)."""
    rows, reps = [], []
    for c in cells:
        settings = _settings(manifest, c.cell)
        for o in ORDERINGS:
            verdicts = c.replicate_orderings.get(o.name, [])
            defined = [v for v in verdicts if v is not None]
            rows.append(
                {
                    "cell": c.cell.id,
                    "label": c.cell.label,
                    **settings,
                    "ordering": o.name,
                    "n_replicates": len(verdicts),
                    "n_defined": len(defined),
                    "n_holds": sum(defined),
                    "share": sum(defined) / len(defined) if defined else math.nan,
                    "pooled": c.pooled_orderings.get(o.name),
                }
            )
            for r, v in zip(c.replicates, verdicts, strict=True):
                reps.append(
                    {
                        "cell": c.cell.id,
                        **settings,
                        "replicate": r.cohort.replicate,
                        "seed": r.cohort.seed,
                        "ordering": o.name,
                        "holds": v,
                    }
                )
    frame = pd.DataFrame(rows)
    frame["pooled"] = frame["pooled"].astype("boolean")
    per = pd.DataFrame(
        reps, columns=["cell", *manifest.fields, "replicate", "seed", "ordering", "holds"]
    )
    per["holds"] = per["holds"].astype("boolean")
    return frame, per


# --------------------------------------------------------------------------- figures


def _positions(values: Sequence[Any]) -> tuple[list[float], bool]:
    """x positions of a field's values: the numbers themselves, else 0, 1, 2, ..."""
    numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in values)
    if numeric:
        return [float(v) for v in values], True
    return [float(i) for i in range(len(values))], False


def _effect_label(effect: str) -> str:
    return {"ges": "generalized eta squared", "np2": "partial eta squared"}[effect]


def grid_figure(
    stats: pd.DataFrame,
    metric: str,
    grid: Mapping[str, Sequence[Any]],
    *,
    alpha: float = DEFAULT_ALPHA,
    effect: str = "ges",
) -> Figure:
    """Return the figure of how ``metric``'s effect size and GG-corrected p move across the grid.

    ``stats`` is `SweepReport.stats` (one row per cell x replicate x metric,
    a column per grid field). The first grid field is the x axis (its values
    as numbers when they all are, else in the grid's order; a log axis when
    positive numbers span a factor 10 or more); with a second field, one
    line per value of it; further fields make facets, one row of panels per
    combination. Left panel: the effect size (``effect``: ``ges`` or
    ``np2``), each replicate a point and the mean over replicates a line;
    right panel: the Greenhouse-Geisser-corrected p on a log axis with a
    dashed line at ``alpha``, each replicate a point and the geometric mean
    a line (the mean on the log scale it is drawn on; a p of 0, an
    underflow, is drawn at `P_FLOOR`). Replicates whose ANOVA is undefined
    or was refused (missing cells) have no point. Artists carry ``gid``\\ s
    (``replicates:<line>``, ``mean:<line>``, ``alpha``) so the figure's data
    can be read back.
    """
    if effect not in ("ges", "np2"):
        raise InvalidOptionError(f"effect must be ges or np2, got {effect!r}")
    fields = list(grid)
    if not fields:
        raise InvalidOptionError("the grid has no field")
    x_field, line_field, facet_fields = fields[0], fields[1:2], fields[2:]
    x_values = list(grid[x_field])
    xs, numeric = _positions(x_values)
    log_x = numeric and min(xs) > 0 and max(xs) / min(xs) >= 10
    lines: list[Any] = list(grid[line_field[0]]) if line_field else [None]
    facets = list(itertools.product(*(grid[f] for f in facet_fields)))
    rows = stats[stats["metric"] == metric]
    fig, axes = plt.subplots(len(facets), 2, figsize=(10.0, 3.4 * len(facets) + 0.6), squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for facet, (ax_es, ax_p) in zip(facets, axes, strict=True):
        in_facet = rows
        for fld, value in zip(facet_fields, facet, strict=True):
            in_facet = in_facet[in_facet[fld].map(_plain) == _plain(value)]
        for j, line in enumerate(lines):
            part = in_facet
            name = "all cells"
            if line_field:
                part = part[part[line_field[0]].map(_plain) == _plain(line)]
                name = f"{line_field[0]}={line}"
            color = colors[j % len(colors)]
            for ax, column, geometric in ((ax_es, effect, False), (ax_p, "p_gg", True)):
                _draw_line(ax, part, x_field, x_values, xs, column, geometric, color, name)
        title = ", ".join(f"{f}={v}" for f, v in zip(facet_fields, facet, strict=True))
        ax_es.set_ylabel(_effect_label(effect))
        ax_p.set_ylabel("p (Greenhouse-Geisser)")
        ax_p.set_yscale("log")
        ax_p.axhline(alpha, ls="--", color="0.35", lw=1.0, gid="alpha", label=f"alpha = {alpha:g}")
        for ax, what in ((ax_es, "effect size"), (ax_p, "ANOVA p")):
            ax.set_xlabel(x_field)
            ax.set_title(f"{what}: {title}" if title else what, fontsize=9)
            if log_x:
                ax.set_xscale("log")
            ax.set_xticks(xs, [str(v) for v in x_values])
            if log_x:
                ax.minorticks_off()
            ax.grid(alpha=0.3)
        ax_es.legend(fontsize=7, loc="best")
        ax_p.legend(fontsize=7, loc="best")
    fig.suptitle(
        f"{METRIC_LONG_NAMES.get(metric, metric).capitalize()}: points are replicate cohorts,"
        " lines their mean (p: geometric mean)",
        fontsize=10,
    )
    # fixed margins: tight_layout measures every label and costs more than the drawing
    height = fig.get_figheight()
    fig.subplots_adjust(
        left=0.08, right=0.98, bottom=0.55 / height, top=1 - 0.6 / height, wspace=0.25,
        hspace=0.9 / 3.4,
    )  # fmt: skip
    return fig


def _draw_line(
    ax: Axes,
    part: pd.DataFrame,
    x_field: str,
    x_values: Sequence[Any],
    xs: Sequence[float],
    column: str,
    geometric: bool,
    color: str,
    name: str,
) -> None:
    """Replicates as points and their mean as a line, over the x field's values."""
    px: list[float] = []
    py: list[float] = []
    mx: list[float] = []
    my: list[float] = []
    for x, value in zip(xs, x_values, strict=True):
        y = part.loc[part[x_field].map(_plain) == _plain(value), column].astype(float)
        y = y[np.isfinite(y)]
        if geometric:
            y = y.clip(lower=P_FLOOR)
        if y.empty:
            continue
        px += [x] * len(y)
        py += y.tolist()
        mx.append(x)
        my.append(float(np.exp(np.log(y).mean())) if geometric else float(y.mean()))
    ax.scatter(px, py, s=16, color=color, alpha=0.6, gid=f"replicates:{name}", zorder=3)
    ax.plot(mx, my, "-", color=color, lw=1.5, gid=f"mean:{name}", label=name)


def cell_effect_figure(
    stats: pd.DataFrame, pooled: pd.DataFrame, *, alpha: float = DEFAULT_ALPHA
) -> Figure:
    """Return one cell's figure: per metric the replicates' and the pooled ges, and their p.

    ``stats`` and ``pooled`` are the cell's rows of `SweepReport.stats` and
    `SweepReport.pooled`. Replicates are points (``gid`` ``replicates``), the
    pooled analysis a black bar (``pooled``); the right panel the
    Greenhouse-Geisser-corrected p on a log axis, a dashed line at ``alpha``.
    """
    fig, (ax_es, ax_p) = plt.subplots(1, 2, figsize=(9.0, 3.4))
    x = np.arange(len(METRICS), dtype=float)
    for ax, column in ((ax_es, "ges"), (ax_p, "p_gg")):
        px, py, qx, qy = [], [], [], []
        for i, metric in enumerate(METRICS):
            y = stats.loc[stats["metric"] == metric, column].astype(float)
            y = y[np.isfinite(y)]
            if column == "p_gg":
                y = y.clip(lower=P_FLOOR)
            px += [x[i]] * len(y)
            py += y.tolist()
            q = pooled.loc[pooled["metric"] == metric, column].astype(float)
            if len(q) and np.isfinite(q.iloc[0]):
                qx.append(x[i])
                qy.append(max(float(q.iloc[0]), P_FLOOR) if column == "p_gg" else float(q.iloc[0]))
        ax.scatter(px, py, s=18, color="#4c72b0", alpha=0.7, gid="replicates", label="replicates")
        ax.scatter(qx, qy, s=300, marker="_", color="black", gid="pooled", label="pooled")
        ax.set_xticks(x, [METRIC_LABELS[m] for m in METRICS])
        ax.set_xlim(-0.6, len(METRICS) - 0.4)
        ax.grid(alpha=0.3)
    ax_es.set_ylabel("generalized eta squared")
    ax_p.set_ylabel("p (Greenhouse-Geisser)")
    ax_p.set_yscale("log")
    ax_p.axhline(alpha, ls="--", color="0.35", lw=1.0, gid="alpha", label=f"alpha = {alpha:g}")
    ax_es.legend(fontsize=7)
    ax_p.legend(fontsize=7)
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.1, top=0.95, wspace=0.25)
    return fig


def cell_safety_figure(
    safety: Sequence[pd.DataFrame], pooled: pd.DataFrame, levels: Sequence[str]
) -> Figure:
    """Return one cell's figure of the share of trials entering the obstacle per method.

    ``safety`` holds the replicates' Safety tables (points, ``gid``
    ``replicates``), ``pooled`` the pooled one (bars, ``gid`` ``pooled``).
    """
    fig, ax = plt.subplots(figsize=(4.5, 3.2))
    x = np.arange(len(levels), dtype=float)
    pooled_pct = pooled.set_index(pooled["method"].astype(str))["entered_pct"]
    bars = ax.bar(
        x,
        [float(pooled_pct.get(m, math.nan)) for m in levels],
        color=[style.color for style in plots.method_styles(levels).values()],
        alpha=0.5,
        label="pooled",
    )
    for bar in bars:
        bar.set_gid("pooled")
    px, py = [], []
    for table in safety:
        pct = table.set_index(table["method"].astype(str))["entered_pct"]
        for i, m in enumerate(levels):
            v = float(pct.get(m, math.nan))
            if math.isfinite(v):
                px.append(x[i])
                py.append(v)
    ax.scatter(px, py, s=18, color="black", gid="replicates", label="replicates", zorder=3)
    ax.set_xticks(x, list(levels))
    ax.set_ylabel("trials entering the pole (%)")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=7)
    ax.grid(axis="y", alpha=0.3)
    fig.subplots_adjust(left=0.16, right=0.97, bottom=0.1, top=0.95)
    return fig


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=100, pil_kwargs={"compress_level": 1})
    plt.close(fig)
    return path


def _write_cell(
    out: Path,
    c: CellResult,
    stats: pd.DataFrame,
    pooled: pd.DataFrame,
    *,
    alpha: float,
    figures: bool,
) -> list[Path]:
    """Write the cell's pooled tables, statistics and figures into ``cells/<id>/``."""
    assert c.table_one is not None and c.cell_means is not None  # a cell with replicates
    assert c.safety_table is not None and c.spread is not None
    folder = out / "cells" / c.cell.id
    folder.mkdir(parents=True, exist_ok=True)
    paths = write_tables(folder, "", c.table_one, c.stats)
    paths += [
        write(folder / "safety.md", tables.safety_table_markdown(c.safety_table) + "\n"),
        write(folder / "safety.tex", tables.safety_table_latex(c.safety_table)),
        write(folder / "safety.csv", tables.safety_table_csv(c.safety_table)),
        write(folder / "spread.csv", c.spread.to_csv(index=False)),
        write(folder / "cell_means.csv", c.cell_means.to_csv(index=False)),
    ]
    if figures:
        paths += plots.write_boxplots(c.cell_means, METRICS, folder, levels=c.levels)
        mine = stats[stats["cell"] == c.cell.id]
        paths.append(
            _save(
                cell_effect_figure(mine, pooled[pooled["cell"] == c.cell.id], alpha=alpha),
                folder / "effect_sizes.png",
            )
        )
        safety = [r.analysis.safety_table for r in c.replicates]
        paths.append(
            _save(cell_safety_figure(safety, c.safety_table, c.levels), folder / "entries.png")
        )
    return paths


# --------------------------------------------------------------------------- text


def _decimals(metric: str) -> int:
    return tables.DEFAULT_DECIMALS.get(metric, 2)


def _spread_markdown(spread: pd.DataFrame, levels: Sequence[str]) -> str:
    """The replicates' Table I means per method x metric: 'mean (SD) [min, max]'."""
    out: dict[str, list[str]] = {"Method": list(levels)}
    for metric in METRICS:
        d = _decimals(metric)
        part = spread[spread["metric"] == metric].set_index("method")
        column = []
        for m in levels:
            if m not in part.index or not math.isfinite(float(part.at[m, "mean"])):
                column.append("n/a")
                continue
            r = part.loc[m]
            sd = f"{r['sd']:.{d}f}" if math.isfinite(float(r["sd"])) else "n/a"
            column.append(f"{r['mean']:.{d}f} ({sd}) [{r['min']:.{d}f}, {r['max']:.{d}f}]")
        out[f"{METRIC_LABELS[metric]} ({METRIC_UNITS[metric]})"] = column
    return cast(str, pd.DataFrame(out).to_markdown(index=False, disable_numparse=True))


def _stat_cell(row: Mapping[str, Any]) -> str:
    if row["status"] != "ok":
        return f"{row['status']}"
    return f"{row['ges']:.3f} ({row['np2']:.3f}), {fmt_p(float(row['p_gg']))}"


def _effects_markdown(stats: pd.DataFrame, pooled: pd.DataFrame) -> str:
    """Per replicate (and pooled) and metric: 'ges (np2), p = ...' (GG-corrected)."""
    rows = []
    for (replicate, seed, n), part in stats.groupby(
        ["replicate", "seed", "n_participants"], sort=True
    ):
        by = part.set_index("metric")
        rows.append(
            {"Replicate": f"r{int(replicate):02d}", "Seed": str(seed), "n": str(n)}
            | {METRIC_LABELS[m]: _stat_cell(by.loc[m]) for m in METRICS}
        )
    if len(pooled):
        by = pooled.set_index("metric")
        rows.append(
            {"Replicate": "pooled", "Seed": "", "n": str(int(pooled["n_participants"].iloc[0]))}
            | {METRIC_LABELS[m]: _stat_cell(by.loc[m]) for m in METRICS}
        )
    return cast(str, pd.DataFrame(rows).to_markdown(index=False, disable_numparse=True))


def _verdict(v: bool | None) -> str:
    return "n/a" if v is None else ("yes" if v else "no")


def _ordering_cell(row: Mapping[str, Any]) -> str:
    if row["n_replicates"] == 0:
        return "no cohort"
    pooled = row["pooled"]
    verdict = _verdict(None if pd.isna(pooled) else bool(pooled))
    if row["n_defined"] == 0:
        return f"n/a; pooled {verdict}"
    share = 100.0 * row["n_holds"] / row["n_defined"]
    undefined = row["n_replicates"] - row["n_defined"]
    extra = f", {undefined} n/a" if undefined else ""
    return f"{row['n_holds']}/{row['n_defined']} ({share:.0f} %){extra}; pooled {verdict}"


def orderings_markdown(orderings: pd.DataFrame) -> str:
    """The cells x orderings table: replicates holding (share) and the pooled verdict."""
    rows = []
    for (cell, label), part in orderings.groupby(["cell", "label"], sort=False):
        by = part.set_index("ordering")
        rows.append(
            {"Cell": cell, "Settings": label}
            | {o.title: _ordering_cell(by.loc[o.name]) for o in ORDERINGS}
        )
    return cast(str, pd.DataFrame(rows).to_markdown(index=False, disable_numparse=True))


def _grid_effects_markdown(stats: pd.DataFrame, cells: Sequence[CellResult], alpha: float) -> str:
    """Per cell and metric: mean ges over replicates (SD) and how many had p_GG < alpha."""
    rows = []
    for c in cells:
        part = stats[stats["cell"] == c.cell.id]
        row = {"Cell": c.cell.id, "Settings": c.cell.label}
        for m in METRICS:
            one = part[part["metric"] == m]
            ges = one["ges"].astype(float)
            ges = ges[np.isfinite(ges)]
            if one.empty:
                row[METRIC_LABELS[m]] = "no cohort"
                continue
            sd = f" ± {ges.std(ddof=1):.3f}" if len(ges) > 1 else ""
            sig = int((one["p_gg"].astype(float) < alpha).sum())
            mean = f"{ges.mean():.3f}{sd}" if len(ges) else "n/a"
            row[METRIC_LABELS[m]] = f"{mean}; p < {alpha:g} in {sig}/{len(one)}"
        rows.append(row)
    return cast(str, pd.DataFrame(rows).to_markdown(index=False, disable_numparse=True))


def _skipped_markdown(skipped: Sequence[SkippedCohort]) -> str:
    frame = pd.DataFrame(
        [
            {
                "Cell": s.cell,
                "Settings": s.label,
                "Replicate": s.tag,
                "Seed": "" if s.seed is None else str(s.seed),
                "Database": s.db or "",
                "Reason": s.reason,
            }
            for s in skipped
        ]
    )
    return cast(str, frame.to_markdown(index=False, disable_numparse=True))


def _report_text(
    manifest: SweepManifest,
    cells: Sequence[CellResult],
    skipped: Sequence[SkippedCohort],
    stats: pd.DataFrame,
    orderings: pd.DataFrame,
    grid_files: Sequence[Path],
    notes: Sequence[str],
    out: Path,
    alpha: float,
    failures: str,
    missing: str,
    slow_trials: str,
) -> str:
    n_analysed = sum(len(c.replicates) for c in cells)
    n_expected = len(manifest.cells) * manifest.replicates
    lines = [
        f"# Sweep report: {manifest.name}",
        "",
        f"- Sweep folder: `{manifest.sweep_dir}` (manifest format {MANIFEST_FORMAT}).",
        f"- Base protocol: `{manifest.base_protocol}`, SHA-256 `{manifest.base_hash}`.",
        f"- Grid ({_count(len(manifest.cells), 'cell')}):",
        *(f"  - `{f}`: {', '.join(map(str, v))}" for f, v in manifest.grid.items()),
        "- Fixed: "
        + (", ".join(f"`{k}` = {v}" for k, v in manifest.fixed.items()) or "nothing")
        + ".",
        f"- Replicates per cell: {manifest.replicates} (replicate r runs under the base"
        " protocol's seed + r).",
        f"- Cohorts: {n_analysed} of {n_expected} analysed; {len(skipped)} left out"
        + (" (listed under Cohorts left out)." if skipped else "."),
        f"- Each cohort analysed as `study analyze` does: failed trials `{failures}`, missing"
        f" cells `{missing}`, slow trials `{slow_trials}`; alpha = {alpha:g}.",
        "",
        "## How the replicates are combined",
        "",
        "The replicate cohorts of a cell are distinct simulated people from the same population"
        " (each replicate another seed), so a cell's participants are pooled: its Table I is"
        " the mean ± SD (ddof 1) over every participant's mean of the cell's analysed"
        " replicates, and its pooled ANOVA the rm-ANOVA of all of them (a study as large as"
        " the replicates together; its p is smaller than one cohort's would be). The spread"
        " across replicates is the mean (SD) [min, max] of the replicates' own Table I means;"
        " each replicate's effect size and p are its own rm-ANOVA's. Generalized eta squared"
        " (ges) is the effect size of the figures; partial eta squared (np2) is beside it.",
        "",
        "## Cohorts left out",
        "",
    ]
    if skipped:
        lines += [
            "Left out of every table, figure and check: a cohort counts only when every"
            " trial of its schedule completed under the protocol the manifest names.",
            "",
            _skipped_markdown(skipped),
            "",
        ]
    else:
        lines += ["None: every cohort of the manifest completed and was analysed.", ""]
    lines += [
        "## The paper's orderings",
        "",
        "Each check compares the methods' means; per cell it says in how many of the"
        " analysed replicates it holds, of those where it is defined (share in parentheses;"
        " a check is n/a where a method has no value, or for the entries where no trial"
        " entered), and whether it holds on the pooled means. These are orderings of"
        " the means, not tests of significance (the pairwise tests are in each cell's"
        " posthoc.md).",
        "",
        *(f"- **{o.title}** (`{o.name}`): {o.claim}" for o in ORDERINGS),
        "",
        orderings_markdown(orderings),
        "",
        "Files: "
        + ", ".join(link(out / n, out) for n in ("orderings.csv", "orderings_replicates.csv")),
        "",
        "## Across the grid",
        "",
        "Per cell and metric: the mean ± SD over replicates of the generalized eta squared of"
        f" the rm-ANOVA, and in how many replicates the Greenhouse-Geisser-corrected p was"
        f" below {alpha:g}.",
        "",
        _grid_effects_markdown(stats, cells, alpha),
        "",
    ]
    undrawn = stats[~np.isfinite(stats["ges"].astype(float))]
    if len(undrawn):
        lines += [
            f"{len(undrawn)} replicate x metric value(s) have no ANOVA (undefined or refused,"
            " see the cell's anova.md) and are not drawn: "
            + ", ".join(
                f"{r['cell']} r{int(r['replicate']):02d} {r['metric']} ({r['status']})"
                for _, r in undrawn.head(20).iterrows()
            )
            + ".",
            "",
        ]
    if grid_files:
        first = manifest.fields[0]
        how = f"x: `{first}`"
        if len(manifest.fields) > 1:
            how += f", one line per value of `{manifest.fields[1]}`"
        if len(manifest.fields) > 2:
            how += ", a row of panels per value of " + ", ".join(
                f"`{f}`" for f in manifest.fields[2:]
            )
        lines += [
            f"Effect size (left) and GG-corrected p (right, log axis, dashed line at alpha)"
            f" per metric; {how}; each replicate a point, the mean a line (for p the geometric"
            " mean).",
            "",
            *(f"![{p.stem}]({p.name})" for p in grid_files),
            "",
        ]
    else:
        lines += ["Figures were turned off.", ""]
    lines += [
        "Files: "
        + ", ".join(
            link(out / n, out) for n in ("sweep_stats.csv", "sweep_pooled.csv", "sweep_safety.csv")
        ),
        "",
        "## Cells",
        "",
    ]
    for c in cells:
        lines += _cell_section(c, stats, orderings, out)
    lines += ["## Warnings", ""]
    lines += [f"> **Warning:** {n}\n" for n in notes] if notes else ["None.", ""]
    return "\n".join(lines)


def _cell_section(
    c: CellResult, stats: pd.DataFrame, orderings: pd.DataFrame, out: Path
) -> list[str]:
    lines = [f"### {c.cell.id}: {c.cell.label}", ""]
    if c.replicates:
        listing = "; ".join(
            f"{r.cohort.tag} (seed {r.cohort.seed}, "
            f"{r.analysis.cell_means['participant'].nunique()} participants, "
            + link(r.analysis.report_path, out)
            + ")"
            for r in c.replicates
        )
        lines.append(f"Analysed: {listing}.")
    if c.skipped:
        lines.append("Left out: " + "; ".join(f"{s.tag} ({s.reason})" for s in c.skipped) + ".")
    lines.append("")
    if c.table_one is None or c.spread is None or c.safety_table is None:
        lines += ["No analysed cohort: nothing to report for this cell.", ""]
        return lines
    n = c.cell_means["participant"].nunique() if c.cell_means is not None else 0
    mine = stats[stats["cell"] == c.cell.id]
    by = orderings[orderings["cell"] == c.cell.id].set_index("ordering")
    pooled_rows = []
    for m in METRICS:
        row = _anova_values(c.stats[m])
        pooled_rows.append({"metric": m, "n_participants": n, **row})
    pooled = pd.DataFrame(pooled_rows)
    lines += [
        f"Table I, pooled over {_count(len(c.replicates), 'replicate')} ({n} participants):",
        "",
        tables.table_one_markdown(c.table_one),
        "",
        "Spread across replicates (mean (SD) [min, max] of the replicates' means):",
        "",
        _spread_markdown(c.spread, c.levels),
        "",
        "Safety, pooled:",
        "",
        tables.safety_table_markdown(c.safety_table),
        "",
        "Effect size and GG-corrected p per replicate: generalized eta squared (partial"
        " eta squared), p:",
        "",
        _effects_markdown(mine, pooled),
        "",
        "Pooled statistics:",
        "",
        *(sentence(m, c.stats[m]) + "\n" for m in METRICS),
        "Orderings: "
        + "; ".join(f"{o.title}: {_ordering_cell(by.loc[o.name])}" for o in ORDERINGS)
        + ".",
        "",
    ]
    pngs = [p for p in c.files if p.suffix == ".png"]
    if pngs:
        lines += [*(f"![{c.cell.id} {p.stem}]({_rel(p, out)})" for p in pngs), ""]
    lines += [
        "Files: " + ", ".join(link(p, out) for p in c.files if p.suffix != ".png"),
        "",
    ]
    return lines


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _rel(path: Path, out: Path) -> str:
    return path.relative_to(out).as_posix()


def _summary(
    manifest: SweepManifest,
    cells: Sequence[CellResult],
    skipped: Sequence[SkippedCohort],
    orderings: pd.DataFrame,
    report_path: Path,
) -> str:
    """A few lines for the terminal: what was analysed, what was left out, the orderings."""
    n_analysed = sum(len(c.replicates) for c in cells)
    n_expected = len(manifest.cells) * manifest.replicates
    lines = [
        f"Sweep {manifest.name} (base {Path(manifest.base_protocol).name},"
        f" {manifest.base_hash[:12]}): {_count(len(manifest.cells), 'cell')} x"
        f" {_count(manifest.replicates, 'replicate')}, {n_analysed} of {n_expected} cohorts"
        " analysed."
    ]
    if skipped:
        shown = ", ".join(f"{s.cell} {s.tag} ({s.reason})" for s in skipped[:3])
        more = f", and {len(skipped) - 3} more" if len(skipped) > 3 else ""
        lines.append(f"Left out ({len(skipped)}): {shown}{more}.")
    parts = []
    for o in ORDERINGS:
        verdicts = orderings.loc[orderings["ordering"] == o.name, "pooled"]
        defined = verdicts.dropna()
        text = f"{o.title} {int(defined.sum())}/{len(verdicts)}"
        if len(defined) < len(verdicts):
            text += f" ({len(verdicts) - len(defined)} n/a)"
        parts.append(text)
    lines.append("Orderings holding on the pooled means (cells): " + "; ".join(parts) + ".")
    lines.append(f"Report: {report_path}")
    return "\n".join(lines)

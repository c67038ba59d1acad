"""`analysis.sweep`: the report of a sweep's cohorts (Table I per cell, the grid, the orderings).

Most tests read a sweep folder of synthetic databases (`analysis.synthetic`)
whose effects are chosen per cell: in the cells with the eigenvalue floor
4.0 every ordering of `analysis.sweep.ORDERINGS` is built in, in the cells
with 0.5 every one is reversed. One slow test reads a sweep of real tiny
dry-run cohorts (`study.runtime.dryrun.dry_run`).
"""

from __future__ import annotations

import json
import math
import tomllib
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pingouin as pg
import pytest
import tomli_w

from analysis.errors import InvalidOptionError, ManifestError, NoDataError
from analysis.load import load_study
from analysis.metrics import METRICS, trial_metrics
from analysis.report import analyze
from analysis.sweep import (
    ORDERINGS,
    P_FLOOR,
    Ordering,
    SweepReport,
    cell_effect_figure,
    grid_figure,
    orderings_markdown,
    read_manifest,
    sweep_report,
)
from analysis.synthetic import PROTOCOL_HASH, SyntheticConfig, make_synthetic_tables, write_tables
from study.record.schema import SCHEMA_VERSION
from tests.analysis.conftest import report_links

FLOOR = "controllers.fisher.eigen_floor_per_m"
PARTICIPANTS = "design.participants"
GRID: dict[str, list[Any]] = {FLOOR: [0.5, 4.0], PARTICIPANTS: [4, 5]}
Tables = dict[str, pd.DataFrame]


def effects(settings: Mapping[str, Any], seed: int) -> SyntheticConfig:
    """A cohort's synthetic effects: the paper's orderings at floor 4.0, each reversed at 0.5."""
    paper = settings[FLOOR] == 4.0
    far, into = 0.10, -0.05  # a detour away from the pole / bent into it (m)
    return SyntheticConfig(
        n_participants=int(settings[PARTICIPANTS]),
        n_sets=1,
        control_rate_hz=8.0,
        seed=seed,
        timeout_rate=0.0,
        mean_duration_s=(
            {"DC": 16.0, "NG": 10.0, "LB": 15.0, "OA": 17.0}
            if paper
            else {"DC": 12.0, "NG": 20.0, "LB": 15.0, "OA": 17.0}
        ),
        disagreement_rad=(
            {"DC": 0.0, "NG": 0.36, "LB": 0.62, "OA": 0.17}
            if paper
            else {"DC": 0.0, "NG": 1.2, "LB": 0.62, "OA": 0.17}
        ),
        detour_m=(
            {"DC": into, "NG": far, "LB": into, "OA": into}
            if paper
            else {"DC": far, "NG": into, "LB": far, "OA": far}
        ),
    )


def unfinished(tables: Tables, finished: int) -> Tables:
    """``tables`` with the trials of every participant after the first ``finished`` planned."""
    out = dict(tables)
    trials = tables["trials"].copy()
    pending = trials["participant_id"] > finished
    gone = trials.loc[pending, "id"]
    keep = ~pending | (trials["status"] != "aborted")
    cleared = ["outcome", "success", "duration_s", "n_samples"]
    trials[cleared] = trials[cleared].astype(object)
    trials.loc[pending, cleared] = None
    trials.loc[pending, "status"] = "planned"
    out["trials"] = trials[keep]
    out["samples"] = tables["samples"][~tables["samples"]["trial_id"].isin(gone)]
    out["events"] = tables["events"][~tables["events"]["trial_id"].isin(gone)]
    return out


def write_sweep(
    root: Path,
    grid: Mapping[str, list[Any]],
    replicates: int,
    cohort: Callable[[Path, str, dict[str, Any], int], dict[str, Any] | None],
    *,
    name: str = "test-sweep",
) -> Path:
    """Write a sweep folder: ``cohort(root, cell_id, settings, replicate)`` writes a database and
    returns its manifest entry (None leaves the replicate out of the manifest)."""
    cells = []
    for i, values in enumerate([dict(zip(grid, combo, strict=True)) for combo in _product(grid)]):
        cell_id = f"c{i:02d}"
        entries = [cohort(root, cell_id, values, r) for r in range(replicates)]
        cells.append(
            {
                "id": cell_id,
                "settings": values,
                "label": ", ".join(f"{k}={v}" for k, v in values.items()),
                "cohorts": [e for e in entries if e is not None],
            }
        )
    manifest = {
        "format": 1,
        "name": name,
        "base_protocol": "/abs/protocols/ngsc_2020.toml",
        "base_hash": "ab" * 32,
        "replicates": replicates,
        "grid": dict(grid),
        "fixed": {"design.sets": 1},
        "cells": cells,
    }
    (root / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return root


def _product(grid: Mapping[str, list[Any]]) -> list[tuple[Any, ...]]:
    import itertools

    return list(itertools.product(*grid.values()))


def synthetic_cohort(
    root: Path,
    cell_id: str,
    settings: dict[str, Any],
    replicate: int,
    *,
    tables: Tables | None = None,
    complete: bool = True,
    protocol_hash: str = PROTOCOL_HASH,
) -> dict[str, Any]:
    seed = 100 * int(cell_id[1:]) + replicate
    rel = f"cells/{cell_id}/r{replicate:02d}"
    (root / rel).mkdir(parents=True, exist_ok=True)
    config = effects(settings, seed)
    write_tables(f"sqlite:///{root / rel / 'study.db'}", tables or make_synthetic_tables(config))
    return {
        "replicate": replicate,
        "seed": seed,
        "dir": rel,
        "protocol": f"{rel}/protocol.toml",
        "db": f"{rel}/study.db",
        "protocol_hash": protocol_hash,
        "participants": config.n_participants,
        "complete": complete,
    }


#: the incomplete cohort of the main sweep (c03 = floor 4.0, 5 participants)
INCOMPLETE = ("c03", 1)


@pytest.fixture(scope="session")
def sweep_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """2 x 2 cells x 2 replicates of synthetic cohorts; c03's replicate 1 stopped part-way."""

    def cohort(root: Path, cell_id: str, settings: dict[str, Any], r: int) -> dict[str, Any]:
        if (cell_id, r) == INCOMPLETE:
            tables = unfinished(make_synthetic_tables(effects(settings, 301)), finished=2)
            return synthetic_cohort(root, cell_id, settings, r, tables=tables, complete=False)
        return synthetic_cohort(root, cell_id, settings, r)

    return write_sweep(tmp_path_factory.mktemp("sweep"), GRID, 2, cohort)


@pytest.fixture(scope="session")
def report(sweep_dir: Path) -> SweepReport:
    calls: list[tuple[int, int]] = []
    result = sweep_report(sweep_dir, progress=lambda done, total: calls.append((done, total)))
    assert calls == [(i, 7) for i in range(1, 8)]  # the 7 complete cohorts, one call each
    return result


# ------------------------------------------------------------------ hand-computed values


def hand_means(db_path: Path) -> tuple[pd.DataFrame, dict[str, float]]:
    """Participant x method means of the four metrics (successful trials, as `analyze` by
    default), and per method the share of trials entering the pole (%), from the trials."""
    study = load_study(f"sqlite:///{db_path}")
    m = trial_metrics(study.trials, study.samples, study.environments)
    entered = {
        str(k): 100.0 * float(v.astype(bool).sum()) / len(v)
        for k, v in m.groupby("method")["entered"]
    }
    means = m[m["success"]].groupby(["participant", "method"])[list(METRICS)].mean()
    return means.reset_index(), entered


def hand_orderings(means: Mapping[str, Mapping[str, float]], entered: Mapping[str, float]) -> dict:
    """The four orderings written out (``means[metric][method]``)."""
    d, p, c = means["duration_s"], means["proximity_cm"], means["cosine_e2"]
    return {
        "ng_safest": p["NG"] > p["DC"] and p["NG"] > p["LB"] and p["NG"] > p["OA"],
        "cosine_dc_oa_ng_lb": c["DC"] < c["OA"] < c["NG"] < c["LB"],
        "ng_faster_than_dc": d["NG"] < d["DC"],
        "ng_fewest_entries": (
            None
            if len(set(entered.values())) == 1
            else entered["NG"] < min(entered["DC"], entered["LB"], entered["OA"])
        ),
    }


def method_means(participant_means: pd.DataFrame) -> dict[str, dict[str, float]]:
    table = participant_means.groupby("method")[list(METRICS)].mean()
    return {metric: table[metric].to_dict() for metric in METRICS}


def cohort_db(sweep: Path, cell: str, replicate: int) -> Path:
    return sweep / "cells" / cell / f"r{replicate:02d}" / "study.db"


# ------------------------------------------------------------------ orderings


def test_an_ordering_is_a_chain_of_strict_comparisons() -> None:
    cosine = next(o for o in ORDERINGS if o.name == "cosine_dc_oa_ng_lb")
    assert cosine.holds({"DC": 0.1, "OA": 1.0, "NG": 5.0, "LB": 20.0}) is True
    assert cosine.holds({"DC": 0.1, "OA": 6.0, "NG": 5.0, "LB": 20.0}) is False
    assert cosine.holds({"DC": 0.1, "OA": 5.0, "NG": 5.0, "LB": 20.0}) is False  # a tie
    assert cosine.holds({"DC": 0.1, "OA": 1.0, "NG": math.nan, "LB": 20.0}) is None
    assert cosine.holds({"DC": 0.1, "OA": 1.0, "LB": 20.0}) is None  # NG never ran
    entries = next(o for o in ORDERINGS if o.name == "ng_fewest_entries")
    assert entries.holds(dict.fromkeys(("DC", "NG", "LB", "OA"), 0.0)) is None
    assert entries.holds({"DC": 10.0, "NG": 0.0, "LB": 5.0, "OA": 5.0}) is True
    assert entries.holds({"DC": 10.0, "NG": 5.0, "LB": 5.0, "OA": 7.0}) is False
    safest = next(o for o in ORDERINGS if o.name == "ng_safest")
    # proximity: larger is farther from the pole, negative is inside it
    assert safest.holds({"DC": -1.0, "NG": 2.0, "LB": 1.9, "OA": 0.0}) is True
    assert safest.holds({"DC": -1.0, "NG": -0.5, "LB": -2.0, "OA": -0.1}) is False
    assert Ordering("x", "x", "x", "duration_s", (("NG", "DC"),)).methods == ["NG", "DC"]


def test_the_orderings_table_counts_the_replicates_where_a_check_is_defined() -> None:
    names = [o.name for o in ORDERINGS]
    counts = [(3, 2, 1, True), (3, 0, 0, None), (0, 0, 0, None), (2, 2, 0, False)]
    rows = [
        {"cell": "c07", "label": "x=1", "ordering": name, "n_replicates": n, "n_defined": d,
         "n_holds": h, "pooled": p}
        for name, (n, d, h, p) in zip(names, counts, strict=True)
    ]  # fmt: skip
    frame = pd.DataFrame(rows).astype({"pooled": "boolean"})
    (row,) = [line for line in orderings_markdown(frame).splitlines() if "c07" in line]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells == [
        "c07", "x=1", "1/2 (50 %), 1 n/a; pooled yes", "n/a; pooled n/a", "no cohort",
        "0/2 (0 %); pooled no",
    ]  # fmt: skip


def test_built_in_orderings_hold_and_reversed_ones_do_not(report: SweepReport) -> None:
    o = report.orderings.set_index(["cell", "ordering"])
    settings = {c.cell.id: c.cell.settings for c in report.cells}
    for cell, s in settings.items():
        for ordering in ORDERINGS:
            row = o.loc[(cell, ordering.name)]
            n = 1 if cell == INCOMPLETE[0] else 2
            assert (row["n_replicates"], row["n_defined"]) == (n, n), (cell, ordering.name)
            if s[FLOOR] == 4.0:
                assert (row["share"], bool(row["pooled"])) == (1.0, True), (cell, ordering.name)
            else:
                assert (row["share"], bool(row["pooled"])) == (0.0, False), (cell, ordering.name)


def test_orderings_table_matches_hand_computed_values(report: SweepReport, sweep_dir: Path) -> None:
    text = report.report_path.read_text()
    for c in report.cells:
        replicates = [r.cohort.replicate for r in c.replicates]
        verdicts: dict[str, list[bool | None]] = {o.name: [] for o in ORDERINGS}
        pooled_means, pooled_trials = [], {m: [0, 0] for m in ("DC", "NG", "LB", "OA")}
        for r in replicates:
            db = cohort_db(sweep_dir, c.cell.id, r)
            means, entered = hand_means(db)
            for name, v in hand_orderings(method_means(means), entered).items():
                verdicts[name].append(v)
            pooled_means.append(means.assign(participant=f"{r}:" + means["participant"]))
            study = load_study(f"sqlite:///{db}")
            m = trial_metrics(study.trials, study.samples, study.environments)
            for method, part in m.groupby("method"):
                pooled_trials[str(method)][0] += int(part["entered"].astype(bool).sum())
                pooled_trials[str(method)][1] += len(part)
        pooled_entered = {k: 100.0 * a / b for k, (a, b) in pooled_trials.items()}
        pooled = hand_orderings(method_means(pd.concat(pooled_means)), pooled_entered)
        row_cells = []
        for o in ORDERINGS:
            got = report.orderings.set_index(["cell", "ordering"]).loc[(c.cell.id, o.name)]
            holds = sum(v is True for v in verdicts[o.name])
            assert got["n_holds"] == holds
            assert got["share"] == pytest.approx(holds / len(replicates))
            assert bool(got["pooled"]) is pooled[o.name]
            share = round(100 * holds / len(replicates))
            yes = "yes" if pooled[o.name] else "no"
            row_cells.append(f"{holds}/{len(replicates)} ({share} %); pooled {yes}")
        # the row of the cells x orderings table in report.md
        assert any(
            line.startswith(f"| {c.cell.id} ") and all(cell in line for cell in row_cells)
            for line in text.splitlines()
        ), (c.cell.id, row_cells)
    per = report.orderings  # the CSV holds the same
    again = pd.read_csv(report.out_dir / "orderings.csv")
    assert again["n_holds"].tolist() == per["n_holds"].tolist()


# ------------------------------------------------------------------ pooling and statistics


def test_a_cell_pools_its_replicates_participants(report: SweepReport, sweep_dir: Path) -> None:
    c = next(c for c in report.cells if c.cell.id == "c00")  # floor 0.5, 4 participants
    assert c.table_one is not None and c.spread is not None
    per_replicate = [hand_means(cohort_db(sweep_dir, "c00", r))[0] for r in (0, 1)]
    pooled = pd.concat(per_replicate)
    table = c.table_one.set_index(["method", "metric"])
    for metric in METRICS:
        for method, values in pooled.groupby("method")[metric]:
            row = table.loc[(str(method), metric)]
            assert row["n"] == 8  # 2 replicates x 4 participants, each a person of the cell
            assert row["mean"] == pytest.approx(values.mean())
            assert row["sd"] == pytest.approx(values.std(ddof=1))
            rep_means = [float(p.loc[p["method"] == method, metric].mean()) for p in per_replicate]
            s = c.spread.set_index(["method", "metric"]).loc[(str(method), metric)]
            assert s["mean"] == pytest.approx(np.mean(rep_means))
            assert s["sd"] == pytest.approx(np.std(rep_means, ddof=1))
            assert (s["min"], s["max"]) == pytest.approx((min(rep_means), max(rep_means)))
    assert c.safety_table is not None
    assert c.safety_table["n_trials"].tolist() == [2 * 4 * 4] * 4  # 8 people x 4 environments


def test_effect_sizes_and_corrected_p_per_replicate_are_the_rm_anovas(
    report: SweepReport, sweep_dir: Path
) -> None:
    stats = report.stats
    assert len(stats) == 7 * len(METRICS)  # analysed cohorts x metrics
    assert set(GRID) <= set(stats.columns)
    for cell, r in (("c01", 0), ("c02", 1)):
        means = hand_means(cohort_db(sweep_dir, cell, r))[0]
        for metric in METRICS:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                aov = pg.rm_anova(
                    means, dv=metric, within="method", subject="participant", correction=True
                ).iloc[0]
            row = stats[(stats["cell"] == cell) & (stats["replicate"] == r)]
            row = row[row["metric"] == metric].iloc[0]
            assert row["status"] == "ok"
            assert row["ges"] == pytest.approx(aov["ng2"])
            assert row["p_gg"] == pytest.approx(aov["p_GG_corr"])
            assert row["np2"] > row["ges"] > 0
    again = pd.read_csv(report.out_dir / "sweep_stats.csv")
    assert len(again) == len(stats)
    assert again["ges"].to_numpy() == pytest.approx(stats["ges"].to_numpy(dtype=float))
    pooled = report.pooled
    assert len(pooled) == 4 * len(METRICS)
    assert pooled.loc[pooled["cell"] == "c03", "n_participants"].unique().tolist() == [5]


# ------------------------------------------------------------------ incomplete cohorts


def test_an_incomplete_cohort_is_listed_and_left_out(report: SweepReport) -> None:
    cell, replicate = INCOMPLETE
    assert [(s.cell, s.replicate) for s in report.skipped] == [INCOMPLETE]
    reason = report.skipped[0].reason
    # 2 of 5 participants x 16 trials ran
    assert reason == "not complete: 32 of 80 scheduled trials completed"
    assert not ((report.stats["cell"] == cell) & (report.stats["replicate"] == replicate)).any()
    c = next(c for c in report.cells if c.cell.id == cell)
    assert [r.cohort.replicate for r in c.replicates] == [0]
    assert c.table_one is not None and set(c.table_one["n"]) == {5}
    text = report.report_path.read_text()
    assert f"| {cell} " in text.split("## Cohorts left out")[1].split("##")[0]
    assert reason in text
    assert "7 of 8 analysed; 1 left out" in text
    assert f"{cell} r{replicate:02d} ({reason})" in report.summary
    assert not (report.out_dir / "cells" / cell / f"r{replicate:02d}").exists()


def test_cohorts_that_cannot_be_trusted_are_left_out_with_the_reason(tmp_path: Path) -> None:
    grid = {FLOOR: [4.0]}

    def cohort(root: Path, cell_id: str, settings: dict[str, Any], r: int) -> dict | None:
        s = {**settings, PARTICIPANTS: 4}
        if r == 0:
            return synthetic_cohort(root, cell_id, s, r)
        if r == 1:  # the manifest says complete, the database has planned trials
            tables = unfinished(make_synthetic_tables(effects(s, 1)), finished=1)
            return synthetic_cohort(root, cell_id, s, r, tables=tables)
        if r == 2:  # trials of another protocol
            return synthetic_cohort(root, cell_id, s, r, protocol_hash="cd" * 32)
        if r == 3:  # complete, but its database is gone
            entry = synthetic_cohort(root, cell_id, s, r)
            (root / entry["db"]).unlink()
            return entry
        if r == 4:  # not started
            return {**synthetic_cohort(root, cell_id, s, r), "db": "cells/c00/r04/none.db",
                    "complete": False}  # fmt: skip
        if r == 5:  # not a database
            entry = synthetic_cohort(root, cell_id, s, r)
            (root / entry["db"]).write_bytes(b"not a database at all" * 100)
            return entry
        if r == 6:  # a schema this analysis does not read
            tables = make_synthetic_tables(effects(s, 6))
            meta = tables["meta"].copy()
            meta.loc[meta["key"] == "schema_version", "value"] = "99"
            return synthetic_cohort(root, cell_id, s, r, tables={**tables, "meta": meta})
        return None  # r7: not in the manifest

    # the manifest's cells have only the grid's field; the cohorts use 4 participants
    root = write_sweep(tmp_path, grid, 8, cohort)
    calls: list[tuple[int, int]] = []
    result = sweep_report(root, progress=lambda done, total: calls.append((done, total)))
    assert calls == [(1, 2), (2, 2)]  # r0 and r6 got past the checks
    reasons = {s.replicate: s.reason for s in result.skipped}
    assert reasons == {
        1: "marked complete, but 48 of 64 scheduled trials are not completed in"
        " cells/c00/r01/study.db",
        2: f"its trials ran under protocol synthetic, not the manifest's {'cd' * 6}",
        3: "marked complete, but its database cells/c00/r03/study.db does not exist",
        4: "not complete: not started (no database cells/c00/r04/none.db)",
        5: "its database cells/c00/r05/study.db cannot be read: (sqlite3.DatabaseError) file"
        " is not a database",
        6: f"cannot be analysed: sqlite:///{root.resolve()}/cells/c00/r06/study.db has schema"
        f" version 99; this analysis reads versions 1 to {SCHEMA_VERSION}: analyse it with the"
        " ngsc-study release that wrote it",
        7: "not in the manifest",
    }
    assert [(s.replicate, s.seed) for s in result.skipped][-2:] == [(6, 6), (7, None)]
    assert result.stats["replicate"].unique().tolist() == [0]
    text = result.report_path.read_text()
    for reason in reasons.values():
        assert reason in text
    assert "1 of 8 analysed; 7 left out" in text


def test_a_sweep_without_a_complete_cohort_is_one_line_error(tmp_path: Path) -> None:
    def cohort(root: Path, cell_id: str, settings: dict[str, Any], r: int) -> dict:
        entry = synthetic_cohort(root, cell_id, {**settings, PARTICIPANTS: 4}, r)
        return {**entry, "complete": False}

    root = write_sweep(tmp_path, {FLOOR: [4.0]}, 1, cohort)
    with pytest.raises(NoDataError) as e:
        sweep_report(root)
    assert "\n" not in str(e.value)
    assert "no complete cohort" in str(e.value) and "c00 r00" in str(e.value)


# ------------------------------------------------------------------ figures


def test_grid_figure_of_two_fields_has_a_line_per_second_field(report: SweepReport) -> None:
    stats = report.stats
    fig = grid_figure(stats, "duration_s", GRID)
    ax_es, ax_p = fig.axes
    for n in GRID[PARTICIPANTS]:
        name = f"{PARTICIPANTS}={n}"
        rows = stats[(stats["metric"] == "duration_s") & (stats[PARTICIPANTS] == n)]
        for ax, column in ((ax_es, "ges"), (ax_p, "p_gg")):
            (points,) = [a for a in ax.collections if a.get_gid() == f"replicates:{name}"]
            xy = points.get_offsets()
            # one point per analysed replicate: 2 + 2, or 2 + 1 with c03's incomplete one
            assert len(xy) == len(rows) == (4 if n == 4 else 3)
            assert sorted(map(tuple, np.asarray(xy))) == sorted(
                zip(rows[FLOOR].astype(float), rows[column].astype(float), strict=True)
            )
            (line,) = [a for a in ax.lines if a.get_gid() == f"mean:{name}"]
            assert list(line.get_xdata()) == [0.5, 4.0]
            by_x = rows.groupby(FLOOR)[column]
            expected = by_x.mean() if column == "ges" else by_x.apply(
                lambda v: float(np.exp(np.log(v).mean())))  # fmt: skip
            assert list(line.get_ydata()) == pytest.approx(expected.to_list())
    assert ax_p.get_yscale() == "log" and ax_es.get_yscale() == "linear"
    (alpha,) = [a for a in ax_p.lines if a.get_gid() == "alpha"]
    assert list(alpha.get_ydata()) == [0.05, 0.05]
    for name in ("duration_s", "travel_cm", "proximity_cm", "cosine_e2"):
        png = report.out_dir / f"grid_{name}.png"
        assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"


def _stats_rows(grid: Mapping[str, list[Any]], replicates: int) -> pd.DataFrame:
    rng = np.random.default_rng(0)
    rows = []
    for combo in _product(grid):
        for r in range(replicates):
            rows.append(
                {**dict(zip(grid, combo, strict=True)), "replicate": r, "metric": "travel_cm",
                 "ges": rng.uniform(0.01, 0.3), "np2": rng.uniform(0.3, 0.6),
                 "p_gg": 10.0 ** -rng.uniform(0, 6)}
            )  # fmt: skip
    return pd.DataFrame(rows)


def test_grid_figure_of_one_field_is_one_line() -> None:
    grid = {"controllers.natural_gradient.speed_law": ["metric", "user", "attenuate"]}
    stats = _stats_rows(grid, 3)
    stats.loc[0, "ges"] = math.nan  # an undefined ANOVA: no point
    stats.loc[1, "p_gg"] = 0.0  # an underflow: drawn at the floor of the log axis
    fig = grid_figure(stats, "travel_cm", grid)
    ax_es, ax_p = fig.axes
    (points,) = [a for a in ax_es.collections if a.get_gid() == "replicates:all cells"]
    assert len(points.get_offsets()) == 8
    # text values: at 0, 1, 2 in the grid's order, labelled
    assert [t.get_text() for t in ax_es.get_xticklabels()] == ["metric", "user", "attenuate"]
    assert sorted({float(x) for x, _ in points.get_offsets()}) == [0.0, 1.0, 2.0]
    (p_points,) = [a for a in ax_p.collections if a.get_gid() == "replicates:all cells"]
    assert len(p_points.get_offsets()) == 9
    assert min(y for _, y in p_points.get_offsets()) == P_FLOOR
    assert len([a for a in ax_es.lines if (a.get_gid() or "").startswith("mean:")]) == 1


def test_grid_figure_beyond_two_fields_has_facets() -> None:
    grid = {"a": [1, 2, 4], "b": ["x", "y"], "c": [True, False], "d": [0.1, 0.2]}
    stats = _stats_rows(grid, 2)
    fig = grid_figure(stats, "travel_cm", grid, effect="np2", alpha=0.01)
    assert len(fig.axes) == 2 * 4  # facets (c x d) x (effect size, p)
    for ax in fig.axes:
        means = [a for a in ax.lines if (a.get_gid() or "").startswith("mean:")]
        assert sorted(a.get_gid() for a in means) == ["mean:b=x", "mean:b=y"]
        for a in ax.collections:
            assert len(a.get_offsets()) == 3 * 2  # 3 x values x 2 replicates
    for ax in fig.axes[::2]:  # the effect size asked for: np2
        assert ax.get_ylabel() == "partial eta squared"
        for a in ax.collections:
            assert all(0.3 <= y <= 0.6 for _, y in a.get_offsets())
    p_axes = fig.axes[1::2]
    for ax in p_axes:
        (alpha,) = [a for a in ax.lines if a.get_gid() == "alpha"]
        assert list(alpha.get_ydata()) == [0.01, 0.01]
    assert "c=True, d=0.1" in fig.axes[0].get_title()


def test_each_cell_has_its_tables_and_figures(report: SweepReport) -> None:
    out = report.out_dir
    for c in report.cells:
        folder = out / "cells" / c.cell.id
        for name in ("table1.md", "table1.tex", "table1.csv", "anova.md", "posthoc.csv",
                     "safety.md", "safety.csv", "spread.csv", "cell_means.csv",
                     "boxplot_duration_s.png", "effect_sizes.png", "entries.png"):  # fmt: skip
            assert (folder / name).is_file(), (c.cell.id, name)
        for r in c.replicates:
            assert (folder / r.cohort.tag / "report.md").is_file()
    mine = report.stats[report.stats["cell"] == "c00"]
    fig = cell_effect_figure(mine, report.pooled[report.pooled["cell"] == "c00"])
    (points,) = [a for a in fig.axes[0].collections if a.get_gid() == "replicates"]
    assert len(points.get_offsets()) == 2 * len(METRICS)
    (pooled,) = [a for a in fig.axes[0].collections if a.get_gid() == "pooled"]
    pooled_ges = report.pooled.set_index(["cell", "metric"])["ges"]
    assert [y for _, y in pooled.get_offsets()] == pytest.approx(
        [pooled_ges.loc[("c00", m)] for m in METRICS]
    )
    # every link of report.md leads to a file the report wrote
    links = report_links(report.report_path)
    assert links and all((out / link).is_file() for link in links)
    assert {f"grid_{m}.png" for m in METRICS} <= links
    assert all(p.is_file() for p in report.files)


def test_report_md_and_summary_say_what_the_sweep_is(report: SweepReport) -> None:
    text = report.report_path.read_text()
    for fragment in (
        "# Sweep report: test-sweep",
        "/abs/protocols/ngsc_2020.toml",
        "ab" * 32,
        f"`{FLOOR}`: 0.5, 4.0",
        f"`{PARTICIPANTS}`: 4, 5",
        "Replicates per cell: 2",
        "`design.sets` = 1",
        "## The paper's orderings",
        "### c00: ",
        "Spread across replicates",
    ):
        assert fragment in text, fragment
    lines = report.summary.splitlines()
    assert len(lines) == 4
    assert lines[0].startswith("Sweep test-sweep (base ngsc_2020.toml, abababababab): 4 cells x 2")
    assert "7 of 8 cohorts analysed" in lines[0]
    assert "NG faster than DC 2/4" in lines[2]
    assert lines[3] == f"Report: {report.report_path}"


def test_report_goes_where_asked(tmp_path: Path) -> None:
    def cohort(root: Path, cell_id: str, settings: dict[str, Any], r: int) -> dict[str, Any]:
        return synthetic_cohort(root, cell_id, {**settings, PARTICIPANTS: 4}, r)

    sweep = write_sweep(tmp_path / "sweep", {FLOOR: [4.0]}, 1, cohort)
    result = sweep_report(sweep, tmp_path / "elsewhere", figures=False)
    assert not (sweep / "report").exists()
    assert result.report_path == tmp_path / "elsewhere" / "report.md"
    assert not list((tmp_path / "elsewhere").glob("**/*.png"))
    assert "Figures were turned off." in result.report_path.read_text()


# ------------------------------------------------------------------ errors


def _good_manifest() -> dict[str, Any]:
    return {
        "format": 1, "name": "s", "base_protocol": "/p.toml", "base_hash": "h", "replicates": 1,
        "grid": {FLOOR: [1.0, 2.0]}, "fixed": {},
        "cells": [{"id": "c00", "settings": {FLOOR: 1.0}, "label": "x", "cohorts": [
            {"replicate": 0, "seed": 1, "dir": "cells/c00/r00", "db": "cells/c00/r00/study.db",
             "protocol_hash": "h", "participants": 4, "complete": True}]}],
    }  # fmt: skip


def _edit(change: Callable[[dict[str, Any]], Any]) -> str:
    data = _good_manifest()
    change(data)
    return json.dumps(data)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("{not json", "is not valid JSON: Expecting property name"),
        ("[1, 2]", "must hold a JSON object, got a list"),
        (_edit(lambda d: d.update(format=2)), "format is 2; this analysis reads format 1"),
        (_edit(lambda d: d.pop("name")), "lacks name"),
        (_edit(lambda d: d.update(replicates=0)), "replicates must be at least 1, got 0"),
        (_edit(lambda d: d.update(replicates=True)), "replicates must be an integer, got"),
        (_edit(lambda d: d.update(grid={})), "grid is empty"),
        (_edit(lambda d: d["grid"].update({FLOOR: []})), f"grid.{FLOOR} has no values"),
        (_edit(lambda d: d.update(cells=[])), "cells is empty"),
        (
            _edit(lambda d: d["cells"][0].update(settings={FLOOR: 3.0})),
            f"cells[0].settings.{FLOOR} is 3.0, not one of the grid's [1.0, 2.0]",
        ),
        (
            _edit(lambda d: d["cells"][0].update(settings={})),
            "cells[0].settings must set exactly the grid's fields",
        ),
        (
            _edit(lambda d: d["cells"].append(d["cells"][0])),
            "cells[1].id 'c00' is used by another cell",
        ),
        (
            _edit(lambda d: d["cells"][0]["cohorts"][0].update(complete="yes")),
            "cells[0].cohorts[0].complete must be true/false, got text 'yes'",
        ),
        (
            _edit(lambda d: d["cells"][0]["cohorts"][0].update(db="../../etc/study.db")),
            "cells[0].cohorts[0].db '../../etc/study.db' is outside the sweep folder",
        ),
        (
            _edit(lambda d: d["cells"][0]["cohorts"][0].update(protocol="/etc/protocol.toml")),
            "cells[0].cohorts[0].protocol '/etc/protocol.toml' is outside the sweep folder",
        ),
        (
            _edit(lambda d: d["cells"][0]["cohorts"][0].pop("seed")),
            "lacks cells[0].cohorts[0].seed",
        ),
    ],
)
def test_a_malformed_manifest_is_one_line_error(tmp_path: Path, text: str, message: str) -> None:
    (tmp_path / "manifest.json").write_text(text)
    with pytest.raises(ManifestError) as e:
        sweep_report(tmp_path)
    assert isinstance(e.value, InvalidOptionError)  # bad input: study exits with code 2
    assert message in str(e.value)
    assert "\n" not in str(e.value) and str(tmp_path / "manifest.json") in str(e.value)


def test_a_missing_manifest_or_folder_is_one_line_error(tmp_path: Path) -> None:
    with pytest.raises(ManifestError, match=r"^no manifest\.json in .*: not a sweep folder"):
        sweep_report(tmp_path)
    with pytest.raises(ManifestError, match="does not exist"):
        sweep_report(tmp_path / "nothing")
    (tmp_path / "manifest.json").write_text(
        _edit(lambda d: d["cells"][0]["cohorts"][0].update(protocol="cells/c00/r00/p.toml"))
    )
    manifest = read_manifest(tmp_path)  # the good one reads
    cohort = manifest.cells[0].cohorts[0]
    assert cohort.db_path == tmp_path.resolve() / "cells/c00/r00/study.db" and cohort.db_missing
    assert cohort.protocol == tmp_path.resolve() / "cells/c00/r00/p.toml"
    assert manifest.cohorts == (cohort,)
    with pytest.raises(InvalidOptionError, match="alpha must be between 0 and 1"):
        sweep_report(tmp_path, alpha=0.0)


# ------------------------------------------------------------------ real dry-run cohorts


@pytest.fixture(scope="session")
def dry_run_sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two cells of the eigenvalue floor, 4 participants x 1 set: 3 real cohorts, 1 not run."""
    from study.config.protocol import load_protocol
    from study.runtime.dryrun import dry_run, protocol_with_overrides

    root = tmp_path_factory.mktemp("dry-sweep")
    paper = load_protocol(Path(__file__).resolve().parents[2] / "protocols" / "ngsc_2020.toml")
    base = protocol_with_overrides(paper, root, participants=4, sets=1)
    grid = {FLOOR: [4.0, 1.0]}

    def cohort(root: Path, cell_id: str, settings: dict[str, Any], r: int) -> dict[str, Any]:
        rel = f"cells/{cell_id}/r{r:02d}"
        folder = root / rel
        folder.mkdir(parents=True)
        data = tomllib.loads(base.toml_text)
        data["seed"] = base.protocol.seed + r
        data["controllers"]["fisher"]["eigen_floor_per_m"] = settings[FLOOR]
        (folder / "protocol.toml").write_text(tomli_w.dumps(data))
        pf = load_protocol(folder / "protocol.toml")
        complete = (cell_id, r) != ("c01", 1)
        if complete:
            dry_run(pf, folder, workers=1, analyze=False, echo=lambda _m: None)
        return {
            "replicate": r,
            "seed": data["seed"],
            "dir": rel,
            "protocol": f"{rel}/protocol.toml",
            "db": f"{rel}/study.db",
            "protocol_hash": pf.hash,
            "participants": 4,
            "complete": complete,
        }

    return write_sweep(root, grid, 2, cohort, name="floor-dry-run")


@pytest.mark.slow
def test_a_sweep_of_dry_run_cohorts(dry_run_sweep: Path, tmp_path: Path) -> None:
    result = sweep_report(dry_run_sweep)
    assert [(s.cell, s.replicate) for s in result.skipped] == [("c01", 1)]
    assert (
        result.skipped[0].reason == "not complete: not started (no database cells/c01/r01/study.db)"
    )
    assert result.n_analysed == 3 and len(result.stats) == 3 * len(METRICS)
    for c in result.cells:
        assert c.table_one is not None
        assert set(c.table_one["n"]) == {4 * len(c.replicates)}
        for r in c.replicates:  # each replicate is the study's own analysis of its database
            own = analyze(r.cohort.db_url, tmp_path / c.cell.id / r.cohort.tag, figures=False)
            rows = result.stats[(result.stats["cell"] == c.cell.id)
                                & (result.stats["replicate"] == r.cohort.replicate)]  # fmt: skip
            for metric in METRICS:
                anova = own.stats[metric].anova.iloc[0]
                row = rows[rows["metric"] == metric].iloc[0]
                for column in ("ges", "np2", "p_gg"):
                    assert row[column] == pytest.approx(anova[column], nan_ok=True)
    # the two replicates of c00 are other people: other seeds, other means
    c00 = result.stats[(result.stats["cell"] == "c00") & (result.stats["metric"] == "duration_s")]
    assert c00["seed"].tolist() == [2020, 2021]
    assert c00["mean_NG"].nunique() == 2
    assert set(result.orderings["cell"]) == {"c00", "c01"}
    assert len(result.orderings) == 2 * len(ORDERINGS)
    assert (result.out_dir / "grid_proximity_cm.png").is_file()
    assert "1 left out" in result.report_path.read_text()
    fig = grid_figure(result.stats, "proximity_cm", {FLOOR: [4.0, 1.0]})
    (points,) = [a for a in fig.axes[0].collections if a.get_gid() == "replicates:all cells"]
    assert len(points.get_offsets()) == int(np.isfinite(result.stats.loc[
        result.stats["metric"] == "proximity_cm", "ges"].astype(float)).sum())  # fmt: skip

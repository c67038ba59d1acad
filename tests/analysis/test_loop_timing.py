"""Slow trials in the analysis: read from the database (NULL allowed), listed, kept or excluded."""

import numpy as np
import pandas as pd
import pytest
import typer
from typer.testing import CliRunner

from analysis.cli import analyze_command
from analysis.errors import AnalysisWarning, InvalidOptionError
from analysis.load import load_study
from analysis.report import SLOW_FRACTION, analyze
from analysis.stats import analyse_metric

RATE = 8.0  # the small synthetic study's control rate (tests/analysis/conftest.py)


def _timed(tables: dict[str, pd.DataFrame], slow_ids: list[int]) -> dict[str, pd.DataFrame]:
    """Every completed trial timed at the rate but ``slow_ids`` (lowest 1 s rate 60 %)."""
    trials = tables["trials"].copy()
    done = trials["status"].eq("completed")
    trials.loc[done, "achieved_rate_hz"] = RATE
    trials.loc[done, "min_rate_hz"] = RATE * 0.98
    trials.loc[done, "overruns"] = 0
    slow = trials["id"].isin(slow_ids)
    trials.loc[slow, "achieved_rate_hz"] = RATE * 0.8
    trials.loc[slow, "min_rate_hz"] = RATE * 0.6
    trials.loc[slow, "overruns"] = 7
    # one trial without timing at all (an old-style or scripted attempt): never slow
    untimed = int(trials.loc[done & ~slow, "id"].iloc[-1])
    trials.loc[trials["id"] == untimed, ["achieved_rate_hz", "min_rate_hz", "overruns"]] = np.nan
    return {**tables, "trials": trials}


def _successes(tables: dict[str, pd.DataFrame], n: int) -> list[int]:
    t = tables["trials"]
    return [int(i) for i in t.loc[t["outcome"].eq("success"), "id"].iloc[:n]]


def test_timing_columns_are_read_and_may_be_null(small_tables, make_db) -> None:
    slow = _successes(small_tables, 2)
    db = make_db(_timed(small_tables, slow), "timed")
    t = load_study(db).trials.set_index("trial_id")
    assert t.loc[slow, "min_rate_hz"].tolist() == [RATE * 0.6] * 2
    assert t.loc[slow, "overruns"].tolist() == [7.0, 7.0]
    assert t["min_rate_hz"].isna().any()  # NULL is NaN
    assert (t["control_rate_hz"] == RATE).all()
    # a database written without them (every value NULL) loads too
    plain = load_study(make_db(small_tables, "untimed")).trials
    assert plain["min_rate_hz"].isna().all()


def test_slow_trials_are_listed_and_kept_by_default(small_tables, make_db, tmp_path) -> None:
    slow = _successes(small_tables, 2)
    db = make_db(_timed(small_tables, slow), "timed_keep")
    with pytest.warns(AnalysisWarning, match="2 analysed trial\\(s\\) ran slow"):
        res = analyze(db, tmp_path / "r", figures=False)
    m = res.trial_metrics.set_index("trial_id")
    assert m.loc[slow, "slow"].all() and int(m["slow"].sum()) == 2
    assert m.loc[slow, "used"].all()
    text = res.report_path.read_text()
    section = text[text.index("## Loop timing") : text.index("## Warnings")]
    assert "Slow trials (the lowest one-second rate under 90% of the protocol's): 2, kept" in (
        section
    )
    rows = [r for r in section.splitlines() if r.startswith("| P")]
    assert len(rows) == 2
    for trial_id, row in zip(slow, rows, strict=True):
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert cells[2] == str(trial_id)
        assert cells[6:] == ["6.4", "4.8", "7", "yes"]  # achieved, lowest, overruns, used
    # the per-method counts say how many were slow
    header = next(r for r in text.splitlines() if r.startswith("| method"))
    assert [c.strip() for c in header.strip("|").split("|")][4] == "slow"
    csv = pd.read_csv(tmp_path / "r" / "trial_metrics.csv")
    assert {"achieved_rate_hz", "min_rate_hz", "overruns", "slow"} <= set(csv.columns)


def test_the_exclude_policy_leaves_them_out_of_the_metrics(small_tables, make_db, tmp_path) -> None:
    slow = _successes(small_tables, 3)
    db = make_db(_timed(small_tables, slow), "timed_exclude")
    with pytest.warns(AnalysisWarning, match="ran slow"):
        keep = analyze(db, tmp_path / "keep", figures=False)
    excl = analyze(db, tmp_path / "excl", figures=False, slow_trials="exclude")
    assert int(keep.trial_metrics["used"].sum()) - int(excl.trial_metrics["used"].sum()) == 3
    assert not excl.trial_metrics.set_index("trial_id").loc[slow, "used"].any()
    text = excl.report_path.read_text()
    assert "3, left out of the four metrics (policy: exclude)" in text
    assert "ran slow" not in " ".join(excl.warnings)  # excluded: nothing left to warn about
    with pytest.raises(InvalidOptionError, match="slow_trials"):
        analyze(db, tmp_path / "bad", slow_trials="drop")  # type: ignore[arg-type]


def test_untimed_databases_flag_nothing(small_db, tmp_path) -> None:
    res = analyze(small_db, tmp_path / "r", figures=False)
    assert not res.trial_metrics["slow"].any()
    assert "No analysed trial has loop timing" in res.report_path.read_text()


def test_the_threshold_is_strictly_below_ninety_percent(small_tables, make_db, tmp_path) -> None:
    trials = small_tables["trials"].copy()
    ids = _successes(small_tables, 2)
    trials.loc[trials["id"] == ids[0], "min_rate_hz"] = SLOW_FRACTION * RATE  # exactly 90 %
    trials.loc[trials["id"] == ids[1], "min_rate_hz"] = SLOW_FRACTION * RATE - 1e-6
    trials.loc[trials["id"].isin(ids), "achieved_rate_hz"] = RATE
    db = make_db({**small_tables, "trials": trials}, "threshold")
    with pytest.warns(AnalysisWarning, match="1 analysed trial\\(s\\) ran slow"):
        res = analyze(db, tmp_path / "r", figures=False)
    m = res.trial_metrics.set_index("trial_id")
    assert m.loc[ids, "slow"].tolist() == [False, True]


def test_cli_option(small_tables, make_db, tmp_path) -> None:
    slow = _successes(small_tables, 1)
    db = make_db(_timed(small_tables, slow), "timed_cli").removeprefix("sqlite:///")
    app = typer.Typer()

    @app.callback()
    def main() -> None:
        """Stand-in for the study CLI."""

    app.command("analyze")(analyze_command)
    base = ["analyze", "--db", db, "--no-progress", "--no-figures"]
    res = CliRunner().invoke(app, [*base, "--out", str(tmp_path / "r"), "--slow-trials", "exclude"])
    assert res.exit_code == 0, res.output
    assert "policy: exclude" in (tmp_path / "r" / "report.md").read_text()
    bad = CliRunner().invoke(app, [*base, "--out", str(tmp_path / "x"), "--slow-trials", "no"])
    # a choice of the option (listed in --help): a usage error; its wording is typer's
    assert bad.exit_code == 2 and "Traceback" not in bad.output


def test_one_participant_gives_an_undefined_anova_not_a_crash() -> None:
    """A pilot of one person: pingouin would divide by zero."""
    rng = np.random.default_rng(0)
    data = pd.DataFrame(
        {"participant": "P01", "method": ["DC", "NG", "LB", "OA"], "y": rng.normal(size=4)}
    )
    with pytest.warns(AnalysisWarning, match="at least two participants"):
        res = analyse_metric(data, "y")
    assert res.anova.iloc[0]["status"] == "undefined"
    assert set(res.posthoc["note"]) == {"no test: fewer than two participants have both methods"}

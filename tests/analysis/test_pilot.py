"""A pilot's analyses, stage by stage: `study analyze --exclude-not-run` works, warning of nothing.

A pilot has participants that ran one method, some that ran a few, and
some that ran none yet. Each stage is a synthetic study with only those
trials (the others not run), analysed through the CLI: exit 0, a report,
and no warning but the report's own (``WARNING: ...``, `AnalysisWarning`):
no numpy, pandas, pingouin or statsmodels warning reaches the user.
"""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from analysis.errors import AnalysisWarning
from analysis.stats import mixed_model, pairwise, rm_anova
from analysis.synthetic import SyntheticConfig, make_synthetic_tables, write_tables
from study.cli import app

PILOT = SyntheticConfig(n_participants=4, n_sets=1, control_rate_hz=8.0, seed=5, aborted_rate=0)
ALL = ("DC", "NG", "LB", "OA")

#: stage -> the methods each participant has run (the others: none yet)
STAGES: dict[str, dict[str, tuple[str, ...]]] = {
    "one-participant-one-method": {"P01": ("DC",)},
    "one-method-and-two": {"P01": ("DC",), "P02": ("DC", "NG")},
    "two-participants-one-method": {"P01": ("DC",), "P02": ("DC",)},
    "one-participant-all-methods": {"P01": ALL},
    "uneven": {"P01": ALL, "P02": ("DC", "NG", "LB"), "P03": ("OA",)},
    "two-complete": {"P01": ALL, "P02": ALL},
}


def pilot_tables(ran: dict[str, tuple[str, ...]]) -> dict[str, pd.DataFrame]:
    """The synthetic study with only the trials each participant has run."""
    tables = make_synthetic_tables(PILOT)
    codes = tables["participants"].set_index("id")["code"]
    trials = tables["trials"]
    pairs = zip(trials["participant_id"], trials["method"], strict=True)
    run = [m in ran.get(codes[p], ()) for p, m in pairs]
    kept = trials[np.array(run, dtype=bool)]
    out = dict(tables)
    out["trials"] = kept
    out["samples"] = tables["samples"][tables["samples"]["trial_id"].isin(kept["id"])]
    out["events"] = tables["events"][tables["events"]["trial_id"].isin(kept["id"])]
    return out


@pytest.fixture(scope="module")
def pilot_dbs(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("pilot")
    dbs = {}
    for stage, ran in STAGES.items():
        dbs[stage] = folder / f"{stage}.db"
        write_tables(f"sqlite:///{dbs[stage]}", pilot_tables(ran))
    return dbs


@pytest.mark.parametrize("stage", list(STAGES))
@pytest.mark.parametrize("options", [[], ["--by-set", "--by-environment", "--missing", "refuse"]])
def test_every_pilot_stage_is_analysed_without_warnings(pilot_dbs, tmp_path, stage, options):
    args = ["analyze", "--db", str(pilot_dbs[stage]), "--out", str(tmp_path / "report")]
    args += ["--exclude-not-run", "--no-progress", "--no-figures", *options]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "Traceback" not in result.output
    assert (tmp_path / "report" / "report.md").is_file()
    others = [w for w in caught if not issubclass(w.category, AnalysisWarning)]
    assert not others, [f"{w.category.__name__}: {w.message} ({w.filename})" for w in others]
    for line in result.stderr.splitlines():
        assert line.startswith("WARNING: "), line


def test_a_pilot_with_figures_prints_no_library_warning(pilot_dbs, tmp_path) -> None:
    # as a user runs it: a new process, Python's default warning filters
    result = subprocess.run(
        [
            *(sys.executable, "-W", "default", "-m", "study.cli", "analyze"),
            *("--db", str(pilot_dbs["uneven"]), "--out", str(tmp_path / "r")),
            *("--exclude-not-run", "--no-progress", "--by-set", "--by-environment"),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    lines = result.stderr.splitlines()
    assert lines and all(line.startswith("WARNING: ") for line in lines), lines
    assert (tmp_path / "r" / "boxplot_duration_s.png").is_file()


def test_one_method_has_no_pairs_and_no_anova() -> None:
    data = pd.DataFrame(
        {"participant": ["P01", "P02"], "method": ["DC", "DC"], "duration_s": [10.0, 12.0]}
    )
    assert pairwise(data, "duration_s", levels=["DC"]).empty
    row = rm_anova(data, "duration_s").iloc[0]
    assert row["status"] == "undefined" and "at least two methods" in row["note"]


def test_mixed_model_without_values_under_the_first_method() -> None:
    # P01 ran NG and LB, P02 ran NG: no DC value at all, the reference level must be NG
    data = pd.DataFrame(
        {
            "participant": ["P01", "P01", "P02", "P01", "P02"],
            "method": ["NG", "LB", "NG", "DC", "DC"],
            "duration_s": [10.0, 12.0, 11.0, np.nan, np.nan],
        }
    )
    row, _ = mixed_model(data, "duration_s", levels=["DC", "NG", "LB"])
    assert row.iloc[0]["status"] in ("ok", "failed"), row.iloc[0]["note"]
    one = data[data["method"] == "NG"]
    row, _ = mixed_model(one, "duration_s", levels=["DC", "NG"])
    assert row.iloc[0]["status"] == "undefined"


def test_sparse_pairs_with_identical_values_are_not_tested() -> None:
    # two participants with the same value under NG and LB, a third with LB only
    data = pd.DataFrame(
        {
            "participant": ["P01", "P01", "P02", "P02", "P03", "P03"],
            "method": ["NG", "LB", "NG", "LB", "NG", "LB"],
            "duration_s": [1.7, 1.7, 1.7, 1.7, np.nan, 2.0],
        }
    )
    data = pd.concat(
        [data, pd.DataFrame({"participant": ["P01"], "method": ["OA"], "duration_s": [3.0]})]
    )
    out = pairwise(data, "duration_s", levels=["NG", "LB", "OA"])
    ng_lb = out[(out["A"] == "NG") & (out["B"] == "LB")].iloc[0]
    assert ng_lb["n"] == 2 and np.isnan(ng_lb["T"])
    assert ng_lb["note"] == "no test: the two methods have identical values"

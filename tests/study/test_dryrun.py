"""`study dry-run`: simulated participants through the real runner, storage and analysis."""

from __future__ import annotations

import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from study.cli import app
from study.config.protocol import load_protocol
from study.errors import DryRunError
from study.runtime.dryrun import participant_traits, protocol_with_overrides, safety_summary
from study.runtime.session import init_study

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "protocols" / "ngsc_2020.toml"
PAPER_PF = load_protocol(PAPER)


def rows(db: Path, sql: str) -> list[tuple]:
    with sqlite3.connect(db) as conn:
        return conn.execute(sql).fetchall()


def test_overrides_write_the_protocol_that_runs(tmp_path: Path) -> None:
    pf = protocol_with_overrides(PAPER_PF, tmp_path, participants=4, sets=1)
    assert pf.source_path == str(tmp_path / "protocol.toml")
    again = load_protocol(tmp_path / "protocol.toml")
    assert again.hash == pf.hash != load_protocol(PAPER).hash
    assert (pf.protocol.design.participants, pf.protocol.design.sets) == (4, 1)
    assert pf.protocol.controllers == load_protocol(PAPER).protocol.controllers
    assert protocol_with_overrides(PAPER_PF, tmp_path) is PAPER_PF
    # written once and recorded as read from there: no file read back below the CLI
    assert pf.toml_text == (tmp_path / "protocol.toml").read_text()


def test_traits_are_seeded_by_participant(tmp_path: Path) -> None:
    pf = load_protocol(PAPER)
    a, b = participant_traits(pf, "S01"), participant_traits(pf, "S02")
    assert a == participant_traits(pf, "S01")
    assert a != b


def test_a_database_of_another_study_is_refused(tmp_path: Path) -> None:
    from study.runtime.dryrun import dry_run

    db = tmp_path / "real.db"
    init_study(db, load_protocol(PAPER))  # real participants P01..P16
    with pytest.raises(DryRunError, match="real participants"):
        dry_run(PAPER_PF, tmp_path / "out", db=str(db), analyze=False)
    other = tmp_path / "other.db"
    init_study(other, protocol_with_overrides(PAPER_PF, tmp_path, participants=8), simulated=True)
    with pytest.raises(DryRunError, match="not this dry-run's"):
        dry_run(PAPER_PF, tmp_path / "out", db=str(other), participants=4, analyze=False)


def test_the_summary_has_a_safety_line_per_method(tmp_path: Path) -> None:
    """Read from the analysis' Safety table: entered trials, deepest, total time inside."""
    import warnings

    from analysis.errors import AnalysisWarning
    from analysis.report import analyze
    from analysis.synthetic import SyntheticConfig, write_synthetic_study

    db = f"sqlite:///{tmp_path / 'synthetic.db'}"
    write_synthetic_study(
        db, SyntheticConfig(n_participants=6, n_sets=2, control_rate_hz=8.0, seed=3)
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AnalysisWarning)
        report = analyze(db, tmp_path / "report", figures=False)
    lines = safety_summary(report)
    assert lines[0].startswith("Safety")
    table = report.safety_table.set_index("method")
    assert [line.split(":")[0].strip() for line in lines[1:]] == list(table.index)
    for line in lines[1:]:
        method = line.split(":")[0].strip()
        row = table.loc[method]
        assert f"{int(row['n_entered'])} of {int(row['n_trials'])} trials entered" in line
        if row["n_entered"]:
            assert f"deepest {row['deepest_cm']:.2f} cm" in line
            assert f"{row['total_time_inside_s']:.2f} s inside in total" in line
        else:
            assert "deepest" not in line
    assert table["n_entered"].sum() > 0  # this synthetic study has an entry (DC)


@pytest.mark.slow
def test_reduced_dry_run_through_the_cli(tmp_path: Path) -> None:
    """4 simulated participants x 1 set, analysed; the database holds the whole schedule."""
    out = tmp_path / "dry"
    result = CliRunner().invoke(
        app,
        ["dry-run", "--participants", "4", "--sets", "1", "--out", str(out), "--workers", "2"],
    )
    assert result.exit_code == 0, result.output
    db = out / "study.db"
    # every scheduled trial once as completed (a timeout is a completed trial that failed)
    live = rows(db, "SELECT status, COUNT(*) FROM trials WHERE status != 'aborted' GROUP BY 1")
    assert live == [("completed", 4 * (16 + 4))]
    assert rows(db, "SELECT COUNT(*) FROM trials WHERE runner != 'simulated'") == [(0,)]
    # samples present for every completed trial, with both command streams and loop periods
    empty = rows(
        db,
        "SELECT COUNT(*) FROM trials t WHERE status = 'completed' AND NOT EXISTS"
        " (SELECT 1 FROM samples s WHERE s.trial_id = t.id)",
    )
    assert empty == [(0,)]
    nulls = rows(
        db,
        "SELECT COUNT(*) FROM samples WHERE user_vx IS NULL OR cmd_vx IS NULL"
        " OR (step > 0 AND loop_period_s IS NULL)",
    )
    assert nulls == [(0,)]
    # assistance changes the command somewhere, direct control never does
    differs = dict(
        rows(
            db,
            "SELECT t.method, MAX(ABS(s.user_vx - s.cmd_vx) + ABS(s.user_vy - s.cmd_vy))"
            " FROM samples s JOIN trials t ON t.id = s.trial_id GROUP BY t.method",
        )
    )
    assert differs["DC"] == 0.0
    assert differs["NG"] > 1e-3 and differs["LB"] > 1e-3
    # most trials succeed under every method, for every participant
    success = rows(
        db,
        "SELECT p.code, t.method, AVG(t.success) FROM trials t JOIN participants p"
        " ON p.id = t.participant_id WHERE t.status = 'completed' AND NOT t.practice"
        " GROUP BY 1, 2",
    )
    assert len(success) == 16
    assert all(rate >= 0.5 for _, _, rate in success), success
    # the analysis ran on it, and Table I is printed
    report = out / "report"
    assert (report / "report.md").exists() and (report / "table1.md").exists()
    assert "| NG" in result.output or "NG" in (report / "table1.md").read_text()
    assert "report:" in result.output
    assert "Safety (the gripper centre inside the obstacle):" in result.output
    for method in ("DC", "NG", "LB", "OA"):
        assert re.search(rf"^  {method}: \d+ of 16 trials entered", result.output, re.M), method
    traits = json.loads((out / "participants.json").read_text())
    assert sorted(traits) == ["S01", "S02", "S03", "S04"]


@pytest.mark.slow
def test_a_killed_dry_run_resumes(tmp_path: Path) -> None:
    """SIGKILL to the whole process group part-way, then the same --db again."""
    out = tmp_path / "dry"
    db = out / "study.db"
    command = [
        sys.executable,
        "-m",
        "study.cli",
        "dry-run",
        "--participants",
        "4",
        "--sets",
        "1",
        "--out",
        str(out),
        "--no-analysis",
    ]
    proc = subprocess.Popen(
        command,
        cwd=ROOT,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 300
        done = 0
        while time.monotonic() < deadline and done < 12:
            time.sleep(0.5)
            if db.exists():
                try:
                    done = rows(db, "SELECT COUNT(*) FROM trials WHERE status = 'completed'")[0][0]
                except sqlite3.OperationalError:
                    done = 0
        assert done >= 12, "the dry-run did not get going"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    before = dict(rows(db, "SELECT id, ended_at FROM trials WHERE status = 'completed'"))
    assert before and len(before) < 80
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "resuming" in result.stdout + result.stderr
    after = dict(rows(db, "SELECT id, ended_at FROM trials WHERE status = 'completed'"))
    assert all(after.get(i) == ended for i, ended in before.items())  # kept, untouched
    per_trial = rows(
        db,
        "SELECT participant_id, schedule_index, SUM(status = 'completed'),"
        " SUM(status NOT IN ('completed', 'aborted')) FROM trials GROUP BY 1, 2",
    )
    assert len(per_trial) == 80
    assert all(c == 1 and other == 0 for _, _, c, other in per_trial)

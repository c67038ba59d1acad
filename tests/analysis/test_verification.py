"""`study analyze` verifies the database first (as `study verify`) and says so in the report.

A database the platform wrote verifies clean; one whose completed data were
edited behind the triggers' back (dropped, then an UPDATE) is analysed as it
is, with a warning and the problems listed under "Database verification".
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest
from typer.testing import CliRunner

from study.cli import app
from study.config.protocol import load_protocol
from study.runtime import registry as runners
from study.runtime import session
from tests.study.conftest import PAPER_PROTOCOL, run_scheduled


@pytest.fixture
def platform_db(tmp_path: Path) -> Path:
    db = tmp_path / "study.db"
    session.init_study(db, load_protocol(PAPER_PROTOCOL), simulated=True)
    run_scheduled(db, "S01", runners.load_runner("scripted"), max_trials=12)
    return db


def analyze(db: Path, out: Path) -> tuple[int, str, str]:
    args = ["analyze", "--db", str(db), "--out", str(out), "--no-figures", "--no-progress"]
    result = CliRunner().invoke(app, [*args, "--exclude-not-run"])
    assert result.exit_code == 0, result.output
    return result.exit_code, (out / "report.md").read_text(), result.stderr


def test_a_clean_database_is_verified_in_the_report(platform_db, tmp_path) -> None:
    _, report, stderr = analyze(platform_db, tmp_path / "report")
    assert "## Database verification" in report
    assert "`study verify` finds nothing wrong: the 12 completed trials match" in report
    assert "database verification" not in stderr


def test_edited_data_are_reported_and_warned_about(platform_db, tmp_path) -> None:
    with sqlite3.connect(platform_db) as conn:
        triggers = [
            r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='trigger'")
        ]
        for name in triggers:
            conn.execute(f"DROP TRIGGER {name}")
        conn.execute("UPDATE samples SET x_m = x_m + 0.01 WHERE trial_id = 5")
    _, report, stderr = analyze(platform_db, tmp_path / "report")
    section = report.split("## Database verification", 1)[1].split("\n## ", 1)[0]
    assert "problem(s)" in section and "changed" in section and "unprotected" in section
    assert "WARNING: database verification (as `study verify`) found" in stderr

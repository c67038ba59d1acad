"""The platform on PostgreSQL, the multi-station option: a throwaway server per test session.

The server is started from the machine's PostgreSQL binaries (Debian's
``postgresql`` package; `.ci/run` installs it) in a temporary directory,
listening on a Unix socket only, and stopped afterwards. As root it runs as
the ``postgres`` user, since PostgreSQL refuses to run as root.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import sqlalchemy
from sqlalchemy import text
from typer.testing import CliRunner

from study.cli import app
from study.config.protocol import load_protocol
from study.record import database
from study.record.export import export_database
from study.runtime.scripted import ScriptedRunner
from study.runtime.session import init_study, study_status
from tests.study.conftest import PAPER_PROTOCOL, run_scheduled

pytestmark = pytest.mark.slow


def _missing(what: str, install: str) -> None:
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"{what} is missing in CI: {install}")
    pytest.skip(f"{what} is not installed ({install})")


@pytest.fixture(scope="session")
def postgres() -> Iterator[Callable[[str], str]]:
    """A function that creates a fresh database on a private server and returns its URL."""
    try:
        import psycopg  # noqa: F401
    except ImportError:
        _missing("psycopg", 'pip install -e ".[postgres]"')
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    if not found:
        _missing("PostgreSQL", "apt-get install -y postgresql")
    bindir = Path(found[-1]).parent
    root = Path(tempfile.mkdtemp(prefix="ngsc-pg-"))
    data, sock = root / "data", root / "sock"
    sock.mkdir()
    prefix: list[str] = []
    if os.geteuid() == 0:
        user = pwd.getpwnam("postgres")
        for d in (root, sock):
            os.chown(d, user.pw_uid, user.pw_gid)
        prefix = ["runuser", "-u", "postgres", "--"]
    port = "5432"

    def run(*cmd: str | os.PathLike[str]) -> None:
        subprocess.run([*prefix, *map(str, cmd)], check=True, capture_output=True, timeout=120)

    run(bindir / "initdb", "-D", data, "-A", "trust", "-U", "postgres", "-E", "UTF8")
    options = f"-k {sock} -c listen_addresses='' -p {port} -c fsync=off"
    run(bindir / "pg_ctl", "-D", data, "-w", "-l", root / "server.log", "-o", options, "start")
    admin = sqlalchemy.create_engine(
        f"postgresql+psycopg://postgres@/postgres?host={sock}&port={port}",
        isolation_level="AUTOCOMMIT",
    )
    count = 0

    def new_database(name: str) -> str:
        nonlocal count
        count += 1
        db = f"{name}_{count}"
        with admin.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{db}"'))
        return f"postgresql+psycopg://postgres@/{db}?host={sock}&port={port}"

    try:
        yield new_database
    finally:
        admin.dispose()
        run(bindir / "pg_ctl", "-D", data, "-m", "immediate", "stop")
        shutil.rmtree(root, ignore_errors=True)


def test_a_study_runs_resumes_exports_and_analyses_on_postgresql(postgres, tmp_path) -> None:
    from analysis.report import Exclusion, analyze

    url = postgres("study")
    pf = load_protocol(PAPER_PROTOCOL)
    init = init_study(url, pf)
    assert (init.participants, init.trials) == (16, 832)

    # Ctrl-C during trial 3: stored as aborted with its reason, resumed, run again
    with pytest.raises(KeyboardInterrupt):
        run_scheduled(
            url, "P01", ScriptedRunner(faults={3: ("interrupt", 40)}), allow_simulated_input=True
        )
    second = run_scheduled(url, "P01", ScriptedRunner(), allow_simulated_input=True)
    assert (second.completed, second.remaining) == (50, 0)
    engine = database.open_engine(url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(
                text(
                    "SELECT schedule_index, attempt, status, reason, n_samples FROM trials"
                    " JOIN participants p ON p.id = trials.participant_id WHERE p.code = 'P01'"
                    " ORDER BY schedule_index, attempt"
                )
            ).all()
            stored = conn.execute(
                text(
                    "SELECT t.id, t.n_samples, COUNT(s.step) FROM trials t LEFT JOIN samples s"
                    " ON s.trial_id = t.id WHERE t.status = 'completed' GROUP BY t.id"
                )
            ).all()
    finally:
        engine.dispose()
    assert len(rows) == 53
    aborted = [r for r in rows if r.status == "aborted"]
    assert [(r.schedule_index, r.attempt) for r in aborted] == [(3, 1)]
    assert "Ctrl-C" in aborted[0].reason and aborted[0].n_samples == 40
    assert sorted(r.schedule_index for r in rows if r.status == "completed") == list(range(1, 53))
    assert len(stored) == 52 and all(n == count > 0 for _, n, count in stored)

    status = study_status(url)
    assert [(a.code, a.schedule_index) for a in status.aborted] == [("P01", 3)]

    exported = export_database(url, tmp_path / "export", formats=("csv",))
    assert {e.table for e in exported} >= {"trials", "samples", "events", "protocols"}
    samples = next(e for e in exported if e.table == "samples")
    assert samples.rows == sum(count for _, _, count in stored) + 40

    others = [Exclusion("participant", f"P{i:02d}", "not run yet") for i in range(2, 17)]
    with pytest.warns(Warning):
        result = analyze(url, tmp_path / "report", exclusions=others, figures=False)
    assert len(result.trial_metrics) == 48
    report = result.report_path.read_text()
    # P01's trials were scripted: it counts as simulated (participants.simulated)
    assert pf.hash in report and "15 people, 1 simulated" in report


def test_completed_and_aborted_rows_are_read_only_on_postgresql(postgres) -> None:
    url = postgres("readonly")
    init_study(url, load_protocol(PAPER_PROTOCOL))
    run_scheduled(url, "P01", ScriptedRunner(), max_trials=1, allow_simulated_input=True)
    engine = database.open_engine(url)
    try:
        with pytest.raises(sqlalchemy.exc.DBAPIError, match="read-only"), engine.begin() as conn:
            conn.execute(text("UPDATE trials SET outcome = 'timeout' WHERE status = 'completed'"))
        with engine.begin() as conn:  # a planned row can still be updated
            conn.execute(text("UPDATE trials SET reason = 'x' WHERE status = 'planned' AND id = 2"))
    finally:
        engine.dispose()


def test_dry_run_into_an_empty_postgresql_database(postgres, tmp_path) -> None:
    url = postgres("dry")
    args = ["dry-run", "--participants", "4", "--sets", "1", "--db", url]
    result = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "out"), "--workers", "2"])
    assert result.exit_code == 0, result.output
    assert "Table I" in result.output or "| DC" in result.output
    engine = database.open_engine(url)
    try:
        with engine.connect() as conn:
            statuses = dict(
                conn.execute(text("SELECT status, COUNT(*) FROM trials GROUP BY status")).all()
            )
    finally:
        engine.dispose()
    assert statuses == {"completed": 80}

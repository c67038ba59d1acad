"""Storage hardening (issue 15): durability without a WAL, failed writes, tamper evidence, versions.

- every committed trial is in the ``.db`` file itself: a copy of that file
  alone, taken while connections are open or after a SIGKILL, holds them all;
- a failed write (injected, or a real full disk on a tmpfs the test mounts
  when it may) leaves the attempt ``aborted`` with the reason and the
  rescue file, and ``study recover-unsaved`` imports it, verified, once;
- triggers refuse UPDATE and DELETE of completed trials and of their
  samples and events (SQLite here; PostgreSQL at the end), and with the
  triggers dropped ``study verify`` finds what changed, went missing or
  was orphaned;
- environments are stored per protocol version.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import sqlalchemy
from sqlalchemy import select, text
from sqlalchemy.orm import Session
from typer.testing import CliRunner

from study.cli import app
from study.config.protocol import load_protocol
from study.errors import (
    EnvironmentConflictError,
    RescueFileError,
    RescueImportError,
    SchemaVersionError,
    UnsavedTrialError,
)
from study.record import database, schema
from study.record.recorder import TrialOutcome, TrialRecorder
from study.record.rescue import import_rescue_file
from study.record.schema import (
    SQLITE_TRIGGERS,
    EnvironmentRecord,
    ProtocolRecord,
    Trial,
    integrity_check,
)
from study.record.verify import verify_database
from study.runtime.scripted import ScriptedRunner
from study.runtime.session import init_study
from tests.study.conftest import PAPER_PROTOCOL, REPO
from tests.study.conftest import run_scheduled as _run_scheduled
from tests.study.test_postgres import postgres  # noqa: F401  (the server's fixture, by name)

cli = CliRunner()


def run_scheduled(db, code, runner, **options):
    return _run_scheduled(db, code, runner, allow_simulated_input=True, **options)


def _rows(db, sql, params=()):
    conn = sqlite3.connect(db)
    try:
        return conn.execute(sql, params).fetchall()
    finally:
        conn.close()


def _p01(db):
    """P01's attempts: (id, schedule_index, attempt, status, n_samples, reason, rescue_path)."""
    return _rows(
        db,
        "SELECT t.id, schedule_index, attempt, status, n_samples, reason, rescue_path FROM trials t"
        " JOIN participants p ON p.id = t.participant_id WHERE p.code = 'P01'"
        " ORDER BY schedule_index, attempt",
    )


def _samples(db, trial_id):
    return _rows(db, "SELECT COUNT(*) FROM samples WHERE trial_id = ?", (trial_id,))[0][0]


def _one_line(result) -> str:
    """The one line a failing command printed on stderr (no traceback)."""
    assert "Traceback" not in result.output, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: ")
    return lines[0]


# --------------------------------------------------------------------------- 1. durability


def test_no_wal_every_committed_trial_is_in_the_db_file_while_connections_are_open(
    study_db, tmp_path
) -> None:
    db, _ = study_db
    engine = database.open_engine(db)
    holder = engine.connect()  # a connection left open, as a station's would be
    try:
        holder.execute(text("SELECT COUNT(*) FROM trials")).scalar()
        summary = run_scheduled(db, "P01", ScriptedRunner(), max_trials=6)
        assert summary.completed == 6
        assert not Path(f"{db}-wal").exists() and not Path(f"{db}-shm").exists()
        copy = tmp_path / "usb" / "study.db"
        copy.parent.mkdir()
        shutil.copyfile(db, copy)  # the .db alone, connections still open
    finally:
        holder.close()
        engine.dispose()
    done = [r for r in _p01(copy) if r[3] == "completed"]
    assert [r[1] for r in done] == [1, 2, 3, 4, 5, 6]
    assert all(r[4] == _samples(copy, r[0]) > 0 for r in done)
    result = cli.invoke(app, ["verify", "--db", str(copy)])
    assert result.exit_code == 0, result.output
    assert "ok, 6 completed trials match" in result.stdout


KILLED_MID_RUN = textwrap.dedent(
    """
    import sys
    from study.runtime.scripted import ScriptedRunner
    from tests.study.conftest import run_scheduled
    run_scheduled(
        sys.argv[1], "P01", ScriptedRunner(faults={6: ("sigkill", 20)}), allow_simulated_input=True
    )
    """
)


def test_a_killed_run_leaves_every_completed_trial_in_the_db_file_alone(study_db, tmp_path) -> None:
    """The issue's case: after a crash, only ``study.db`` is kept (the side files tidied away)."""
    db, _ = study_db
    proc = subprocess.run(
        [sys.executable, "-c", KILLED_MID_RUN, str(db)], cwd=REPO, capture_output=True, timeout=120
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    assert not Path(f"{db}-wal").exists()
    backup = tmp_path / "backup"
    backup.mkdir()
    shutil.copyfile(db, backup / "study.db")  # no -wal, -shm or -journal beside it
    copy = backup / "study.db"
    assert _rows(copy, "PRAGMA integrity_check") == [("ok",)]
    rows = _p01(copy)
    assert [(r[1], r[3]) for r in rows[:6]] == [(i, "completed") for i in range(1, 6)] + [
        (6, "running")
    ]
    assert all(r[4] == _samples(copy, r[0]) > 0 for r in rows[:5])
    status = cli.invoke(app, ["status", "--db", str(copy)])
    assert status.exit_code == 0, status.output
    assert verify_database(copy).ok


# --------------------------------------------------------------------------- 2. failed writes


@pytest.fixture
def failing_write(monkeypatch):
    """Make the final write of the given schedule indices fail as a full disk would."""
    real = database.write_attempt
    failing: set[int] = set()

    def write_attempt(engine, trial_id, **kwargs):
        with engine.connect() as conn:
            index = conn.execute(
                select(Trial.schedule_index).where(Trial.id == trial_id)
            ).scalar_one()
        if index in failing:
            raise sqlalchemy.exc.OperationalError(
                "INSERT INTO samples ...", {}, sqlite3.OperationalError("database or disk is full")
            )
        return real(engine, trial_id, **kwargs)

    monkeypatch.setattr(database, "write_attempt", write_attempt)
    return failing


def test_a_failed_write_is_aborted_with_its_rescue_file_and_imported_once(
    study_db, tmp_path, failing_write
) -> None:
    db, _ = study_db
    rescue_dir = tmp_path / "unsaved"
    failing_write.add(2)
    with pytest.raises(UnsavedTrialError) as caught:
        run_scheduled(db, "P01", ScriptedRunner(), max_trials=3, rescue_dir=rescue_dir)
    message = str(caught.value)
    (saved,) = rescue_dir.iterdir()
    assert "\n" not in message
    assert "trial 2 (P01 #2 attempt 1) could not be written (OperationalError: database or" in (
        message
    )
    assert f"saved in {saved}" in message and "stored as aborted" in message
    assert f"study recover-unsaved {saved} --db {db}" in message
    assert caught.value.marked_aborted and caught.value.rescue_path == str(saved)
    rows = _p01(db)
    first, second = rows[0], rows[1]
    assert first[1:4] == (1, 1, "completed")
    # aborted, nothing of it stored, the reason and the file in the row; planned again
    assert second[1:5] == (2, 1, "aborted", 0) and second[6] == str(saved)
    assert "database or disk is full" in second[5] and str(saved) in second[5]
    assert rows[2][1:4] == (2, 2, "planned")
    assert _samples(db, second[0]) == 0
    payload = json.loads(saved.read_text())
    assert (payload["participant"], payload["schedule_index"], payload["attempt"]) == ("P01", 2, 1)

    result = cli.invoke(app, ["recover-unsaved", str(saved), "--db", str(db)])
    assert result.exit_code == 0, result.output
    assert f"imported trial {second[0]} (P01 #2 attempt 1): {len(payload['samples'])} samples" in (
        result.stdout
    )
    rows = _p01(db)
    assert [(r[1], r[2], r[3]) for r in rows[:3]] == [
        (1, 1, "completed"),
        (2, 1, "completed"),
        (3, 1, "planned"),
    ]  # the planned re-run of #2 is gone
    assert rows[1][4] == _samples(db, rows[1][0]) == len(payload["samples"]) > 0
    assert rows[1][5] is None and rows[1][6] == str(saved)
    kinds = _rows(db, "SELECT kind, detail FROM events WHERE trial_id = ?", (rows[1][0],))
    assert ("note" in {k for k, _ in kinds}) and any(saved.name in d for _, d in kinds)
    assert verify_database(db).ok

    again = cli.invoke(app, ["recover-unsaved", str(saved), "--db", str(db)])
    assert again.exit_code == 1
    assert _one_line(again) == (
        f"error: {saved.name}: trial {second[0]} (P01 #2 attempt 1) was imported already;"
        " nothing to do"
    )
    # the run goes on at #3: the imported trial is not run again
    failing_write.clear()
    runner = ScriptedRunner()
    run_scheduled(db, "P01", runner, max_trials=1, rescue_dir=rescue_dir)
    assert runner.log == [3]


def test_when_even_storing_it_as_aborted_fails_the_message_says_so_and_import_still_works(
    study_db, tmp_path, failing_write, monkeypatch
) -> None:
    db, _ = study_db
    failing_write.add(1)

    def full(*_args, **_kwargs):
        raise sqlite3.OperationalError("database or disk is full")

    monkeypatch.setattr(database, "mark_unsaved", full)
    with pytest.raises(UnsavedTrialError) as caught:
        run_scheduled(db, "P01", ScriptedRunner(), max_trials=1, rescue_dir=tmp_path / "r")
    message = str(caught.value)
    assert "storing the attempt as aborted failed too (OperationalError: database or disk" in (
        message
    )
    assert "so it is still running; import the file before the participant resumes" in message
    assert not caught.value.marked_aborted
    assert _p01(db)[0][1:4] == (1, 1, "running")
    monkeypatch.undo()
    imported = import_rescue_file(db, caught.value.rescue_path)
    assert (imported.schedule_index, imported.attempt, imported.removed_planned) == (1, 1, ())
    assert _p01(db)[0][1:4] == (1, 1, "completed")
    assert verify_database(db).ok


def test_an_aborted_attempt_whose_write_failed_keeps_its_reason(study_db, tmp_path, failing_write):
    db, _ = study_db
    failing_write.add(1)
    with pytest.raises(UnsavedTrialError, match=r"stored as aborted and runs again on") as caught:
        run_scheduled(
            db, "P01", ScriptedRunner(faults={1: ("abort", 5)}), rescue_dir=tmp_path / "r"
        )
    assert "recover-unsaved" not in str(caught.value)  # an aborted attempt is not imported
    row = _p01(db)[0]
    assert row[3] == "aborted" and row[5].startswith("experimenter aborted the trial (scripted);")
    with pytest.raises(RescueImportError, match="aborted attempts are not imported"):
        import_rescue_file(db, caught.value.rescue_path)


def test_an_attempt_another_process_recovered_meanwhile_is_reported_as_it_is(
    study_db, tmp_path
) -> None:
    db, _ = study_db
    engine = database.open_engine(db)
    try:
        trial_id = _p01(db)[0][0]
        database.mark_running(
            engine, trial_id, runner="t", protocol_hash=_study_hash(engine),
            started_at=schema.utcnow(),
        )  # fmt: skip
        rec = TrialRecorder(engine, trial_id, rescue_dir=tmp_path / "r")
        database.recover_running(engine, force=True)  # as `study run --recover` elsewhere would
        with pytest.raises(UnsavedTrialError) as caught:
            rec.finish(TrialOutcome("success", 1.0))
    finally:
        engine.dispose()
    message = str(caught.value)
    assert "is aborted, not running" in message
    assert "so it is aborted (another process's doing)" in message
    assert "recover-unsaved" not in message.split("so it is")[1]
    with pytest.raises(RescueImportError, match="stored as aborted without a rescue file"):
        import_rescue_file(db, caught.value.rescue_path)


def _study_hash(engine) -> str:
    with Session(engine) as s:
        return database.get_study(s).protocol_hash


def _rescued(db, tmp_path, failing_write, index=1) -> tuple[Path, dict]:
    failing_write.add(index)
    with pytest.raises(UnsavedTrialError) as caught:
        run_scheduled(db, "P01", ScriptedRunner(), rescue_dir=tmp_path / "unsaved")
    failing_write.clear()
    path = Path(caught.value.rescue_path)
    return path, json.loads(path.read_text())


@pytest.mark.parametrize(
    ("edit", "code", "expected"),
    [
        (
            lambda p: p.update(participant="P02"),
            1,
            "the file's trial {id} (P02 #1 attempt 1) is P01 #1 attempt 1 in this database",
        ),
        (
            lambda p: p.update(schedule_index=7),
            1,
            "the file's trial {id} (P01 #7 attempt 1) is P01 #1 attempt 1 in this database",
        ),
        (lambda p: p.update(attempt=2), 1, "is P01 #1 attempt 1 in this database"),
        (lambda p: p.update(trial_id=99999), 2, "sample 0 is trial {id_before} step 0"),
        (lambda p: p["samples"].pop(), 2, "records n_samples"),
        (lambda p: p["samples"][3].update(step=7), 2, "sample 3 is trial"),
        (lambda p: p.pop("format"), 2, "a rescue file of an older ngsc-study"),
        (lambda p: p.update(participant=None), 2, "does not name its participant"),
    ],
)
def test_a_rescue_file_that_does_not_match_is_refused_with_one_line(
    study_db, tmp_path, failing_write, edit, code, expected
) -> None:
    db, _ = study_db
    path, payload = _rescued(db, tmp_path, failing_write)
    edit(payload)
    edited = tmp_path / path.name
    edited.write_text(json.dumps(payload))
    result = cli.invoke(app, ["recover-unsaved", str(edited), "--db", str(db)])
    assert result.exit_code == code
    line = _one_line(result)
    assert expected.format(id=payload["trial_id"], id_before=_p01(db)[0][0]) in line, line
    assert _p01(db)[0][3] == "aborted"  # nothing imported


def test_not_a_rescue_file_and_a_trial_that_ran_again_are_refused(
    study_db, tmp_path, failing_write
) -> None:
    db, _ = study_db
    junk = tmp_path / "notes.json"
    junk.write_text("{not json")
    result = cli.invoke(app, ["recover-unsaved", str(junk), "--db", str(db)])
    assert result.exit_code == 2 and "not JSON" in _one_line(result)
    path, _ = _rescued(db, tmp_path, failing_write)
    run_scheduled(db, "P01", ScriptedRunner(), max_trials=1)  # #1 runs again, attempt 2
    result = cli.invoke(app, ["recover-unsaved", str(path), "--db", str(db)])
    assert result.exit_code == 1
    assert "ran again (attempt 2 is completed); the rescue file is not needed" in _one_line(result)
    with pytest.raises(RescueFileError):
        import_rescue_file(db, tmp_path / "missing.json")


def _can_mount_tmpfs(where: Path) -> bool:
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    probe = where / "probe"
    probe.mkdir()
    ok = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(probe)]).returncode
    if ok == 0:
        subprocess.run(["umount", str(probe)], check=True)
    return ok == 0


def test_a_full_disk_on_a_small_filesystem(tmp_path, paper) -> None:
    """A real ``database or disk is full``: the database on a tmpfs with 64 KiB to spare."""
    if not _can_mount_tmpfs(tmp_path):
        pytest.skip("mounting a tmpfs needs root (the injected failures above cover the path)")
    base = tmp_path / "base.db"
    init_study(base, paper)
    run_scheduled(base, "P01", ScriptedRunner(), max_trials=2)
    mnt = tmp_path / "small"
    mnt.mkdir()
    size = base.stat().st_size + 64 * 1024
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)], check=True)
    try:
        db = mnt / "study.db"
        shutil.copyfile(base, db)
        # slow trials: about 700 samples, more than the space left; the abort fits
        with pytest.raises(UnsavedTrialError, match="database or disk is full") as caught:
            run_scheduled(
                db, "P01", ScriptedRunner(speed_fraction=0.25), rescue_dir=tmp_path / "unsaved"
            )
        assert caught.value.marked_aborted, caught.value
        row = _p01(db)[2]
        assert row[1:5] == (3, 1, "aborted", 0) and row[6] == caught.value.rescue_path
        result = cli.invoke(app, ["recover-unsaved", caught.value.rescue_path, "--db", str(db)])
        assert result.exit_code == 1 and "disk is full" in _one_line(result)  # still full
        assert _p01(db)[2][3] == "aborted"
        # space freed: now it imports
        subprocess.run(["mount", "-o", "remount,size=8m", str(mnt)], check=True)
        result = cli.invoke(app, ["recover-unsaved", caught.value.rescue_path, "--db", str(db)])
        assert result.exit_code == 0, result.output
        row = _p01(db)[2]
        assert row[3] == "completed" and row[4] == _samples(db, row[0]) > 500
        assert verify_database(db).ok
    finally:
        subprocess.run(["umount", str(mnt)], check=True)


# --------------------------------------------------------------------------- 3. tamper evidence


@pytest.fixture(scope="module")
def ran_db(tmp_path_factory, paper) -> Path:
    """A database where P01 ran 6 trials: #2 aborted once (Ctrl-C), then completed."""
    db = tmp_path_factory.mktemp("ran") / "study.db"
    init_study(db, paper)
    with pytest.raises(KeyboardInterrupt):
        run_scheduled(db, "P01", ScriptedRunner(faults={2: ("interrupt", 10)}))
    run_scheduled(db, "P01", ScriptedRunner(), max_trials=5)
    return db


@pytest.fixture
def copy_of(ran_db, tmp_path) -> Path:
    copy = tmp_path / "study.db"
    shutil.copyfile(ran_db, copy)
    return copy


def _ids(db) -> dict[str, int]:
    """Trial ids by role: completed #1, #3, #4, #5, #6; the aborted #2 attempt; a planned one."""
    rows = _p01(db)
    done = {r[1]: r[0] for r in rows if r[3] == "completed"}
    aborted = next(r[0] for r in rows if r[3] == "aborted")
    planned = next(r[0] for r in rows if r[3] == "planned")
    return {**{f"c{k}": v for k, v in done.items()}, "aborted": aborted, "planned": planned}


TAMPER_REFUSED = [
    ("UPDATE trials SET duration_s = 1.0 WHERE id = {c1}", "are read-only"),
    ("UPDATE trials SET status = 'planned' WHERE id = {c1}", "are read-only"),
    ("UPDATE trials SET reason = 'x' WHERE id = {aborted}", "are read-only"),
    ("DELETE FROM trials WHERE id = {c1}", "cannot be deleted"),
    ("DELETE FROM trials WHERE id = {aborted}", "cannot be deleted"),
    ("UPDATE samples SET x_m = x_m + 0.01 WHERE trial_id = {c3}", "samples of completed"),
    (
        "UPDATE samples SET trial_id = {c3}, step = step + 1000 WHERE trial_id = {aborted}",
        "samples",
    ),
    ("DELETE FROM samples WHERE trial_id = {c3}", "samples of completed and aborted trials"),
    ("DELETE FROM samples WHERE trial_id = {aborted}", "cannot be deleted"),
    (
        "INSERT INTO samples SELECT trial_id, step + 1000, t_s, phase, x_m, y_m, yaw_rad, user_vx,"
        " user_vy, user_wz, cmd_vx, cmd_vy, cmd_wz, robot_vx, robot_vy, robot_rot_cos,"
        " robot_rot_sin, alpha, f_inv_xx, f_inv_xy, f_inv_yy, beliefs, extras, grasped,"
        " obstacle_distance_m, loop_period_s FROM samples WHERE trial_id = {c3}",
        "take no new samples",
    ),
    ("UPDATE events SET detail = 'x' WHERE trial_id = {c4}", "events of completed"),
    ("DELETE FROM events WHERE trial_id = {c4}", "events of completed"),
    ("INSERT INTO events (trial_id, t_s, kind, detail) VALUES ({c4}, 0, 'note', 'x')", "no new"),
]


@pytest.mark.parametrize(("sql", "match"), TAMPER_REFUSED)
def test_any_sqlite_client_is_refused_to_change_completed_data(copy_of, sql, match) -> None:
    ids = _ids(copy_of)
    conn = sqlite3.connect(copy_of)  # a plain client: no pragmas, foreign keys off
    try:
        with pytest.raises(sqlite3.IntegrityError, match=match):
            conn.execute(sql.format(**ids))
        conn.rollback()
    finally:
        conn.close()
    assert verify_database(copy_of).ok


def test_planned_rows_stay_editable(copy_of) -> None:
    ids = _ids(copy_of)
    conn = sqlite3.connect(copy_of)
    try:
        conn.execute("UPDATE trials SET reason = 'x' WHERE id = ?", (ids["planned"],))
        conn.commit()
    finally:
        conn.close()


TAMPERED = [
    (
        "UPDATE samples SET x_m = x_m + 0.001 WHERE trial_id = {c3} AND step = 4",
        ["changed: trial {c3} (P01 #3 attempt 1): its content (fields, samples or events) differs"],
    ),
    (
        "UPDATE trials SET duration_s = duration_s - 1 WHERE id = {c4}",
        ["changed: trial {c4} (P01 #4 attempt 1): its content"],
    ),
    ("DELETE FROM events WHERE trial_id = {c5} AND kind = 'grasp'", ["changed: trial {c5}"]),
    (
        "UPDATE trials SET content_hash = NULL WHERE id = {c1}",
        ["changed: trial {c1} (P01 #1 attempt 1): completed, but has no content hash"],
    ),
    (
        "DELETE FROM samples WHERE trial_id = {c6}",
        ["missing: trial {c6} (P01 #6 attempt 1): 0 of its"],
    ),
    (
        "DELETE FROM samples WHERE trial_id = {c6} AND step > 9",
        ["missing: trial {c6} (P01 #6 attempt 1): 10 of its"],
    ),
    (
        "DELETE FROM trials WHERE id = {c4}",
        [
            "missing: P01: scheduled trial(s) #4 have no row (deleted?)",
            "orphaned: ",  # its samples and events
            "orphaned: ",
        ],
    ),
    (
        "DELETE FROM events WHERE trial_id = {aborted}; DELETE FROM samples WHERE trial_id ="
        " {aborted}; DELETE FROM trials WHERE id = {aborted}",
        ["missing: P01 #2: attempts [2] are not 1..2"],
    ),
    (
        "UPDATE samples SET trial_id = {planned} WHERE trial_id = {c6}",
        ["missing: trial {c6} (P01 #6 attempt 1): 0 of its", "orphaned: "],
    ),
]


@pytest.mark.parametrize(("sql", "lines"), TAMPERED)
def test_verify_finds_what_was_changed_once_the_triggers_are_dropped(copy_of, sql, lines) -> None:
    ids = _ids(copy_of)
    conn = sqlite3.connect(copy_of)
    try:
        for name in SQLITE_TRIGGERS:
            conn.execute(f"DROP TRIGGER {name}")
        conn.executescript(sql.format(**ids))
        conn.commit()
    finally:
        conn.close()
    result = cli.invoke(app, ["verify", "--db", str(copy_of)])
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    out = result.stdout.strip().splitlines()
    problems, summary = out[:-1], out[-1]
    unprotected = [p for p in problems if p.startswith("unprotected: trigger ")]
    assert len(unprotected) == len(SQLITE_TRIGGERS)
    found = sorted(p for p in problems if p not in unprotected)
    expected = sorted(line.format(**ids) for line in lines)
    assert len(found) == len(expected), found
    for line, want in zip(found, expected, strict=True):
        assert line.startswith(want), (line, want)
    assert "problem(s)" in summary


def test_verify_says_a_clean_database_is_clean_and_an_older_one_is_refused(copy_of) -> None:
    result = cli.invoke(app, ["verify", "--db", str(copy_of)])
    assert result.exit_code == 0, result.output
    assert result.stdout.strip().endswith(
        "ok, 6 completed trials match their content hashes; nothing missing or orphaned"
    )
    conn = sqlite3.connect(copy_of)
    conn.execute("UPDATE meta SET value = '2' WHERE key = 'schema_version'")
    conn.commit()
    conn.close()
    with pytest.raises(SchemaVersionError):
        database.open_engine(copy_of)
    result = cli.invoke(app, ["verify", "--db", str(copy_of)])
    assert result.exit_code == 1
    assert _one_line(result) == (
        f"error: database {copy_of} has schema version 2, this ngsc-study reads version"
        f" {schema.SCHEMA_VERSION} (which adds content hashes and tamper triggers); open it with"
        " the ngsc-study release that wrote it (or export it there), or start a new database"
    )
    # the analysis's own check says the same in one problem
    check = integrity_check(sqlalchemy.create_engine(f"sqlite:///{copy_of}"))
    assert [p.kind for p in check.problems] == ["schema"]


def test_the_stored_hash_is_the_recomputed_one_and_canonical(copy_of) -> None:
    """Python values at write time and the driver's values read back hash alike."""
    engine = database.open_engine(copy_of)
    try:
        with engine.connect() as conn:
            for trial_id, stored in conn.execute(
                select(Trial.id, Trial.content_hash).where(Trial.status == "completed")
            ):
                assert schema.stored_content_hash(conn, trial_id)[0] == stored
            row = dict(conn.execute(select(Trial.__table__).limit(1)).mappings().one())
    finally:
        engine.dispose()
    raw = {**row, "practice": int(row["practice"]), "duration_s": -0.0}
    assert schema.trial_content_hash(raw, [], []) == schema.trial_content_hash(
        {**row, "duration_s": 0.0}, [], []
    )
    assert schema.trial_content_hash({**row, "duration_s": 1.0}, [], []) != (
        schema.trial_content_hash({**row, "duration_s": 0.0}, [], [])
    )


# --------------------------------------------------------------------------- 4. environments


def test_environments_are_stored_per_protocol_version(study_db, paper) -> None:
    db, _ = study_db
    engine = database.open_engine(db)
    try:
        with Session(engine) as s:
            study = database.get_study(s)
            initial = database.environment_specs(s, study, paper.hash)
            assert set(initial) == {"E1", "E2", "E3", "E4", "practice"}
            assert database.store_environments(s, study, paper.hash, paper.environments) == []
            new_hash = "f" * 64
            s.add(
                ProtocolRecord(
                    hash=new_hash,
                    study_id=study.id,
                    name="ngsc_2020",
                    version="9",
                    source_path="changed.toml",
                    toml_text="",
                    canonical_json="{}",
                )
            )
            s.flush()
            e1 = paper.environments["E1"]
            moved = dataclasses.replace(
                e1, obstacle=dataclasses.replace(e1.obstacle, x_m=e1.obstacle.x_m + 0.01)
            )
            changed = {**paper.environments, "E1": moved}
            assert database.store_environments(s, study, new_hash, changed) == list(changed)
            later = database.environment_specs(s, study, new_hash)
            assert later["E1"]["obstacle"]["x_m"] == pytest.approx(e1.obstacle.x_m + 0.01)
            again = database.environment_specs(s, study, paper.hash)
            assert again["E1"]["obstacle"]["x_m"] == e1.obstacle.x_m  # the old geometry stays
            with pytest.raises(EnvironmentConflictError, match="E1 of protocol ffffffffffff"):
                database.store_environments(s, study, new_hash, paper.environments)
            rows = s.execute(
                select(EnvironmentRecord.protocol_hash, EnvironmentRecord.name).where(
                    EnvironmentRecord.name == "E1"
                )
            ).all()
            assert len(rows) == 2
            s.rollback()
    finally:
        engine.dispose()


# --------------------------------------------------------------------------- PostgreSQL


def _pg_run(url) -> None:
    init_study(url, load_protocol(PAPER_PROTOCOL))
    with pytest.raises(KeyboardInterrupt):
        run_scheduled(url, "P01", ScriptedRunner(faults={2: ("interrupt", 10)}))
    run_scheduled(url, "P01", ScriptedRunner(), max_trials=5)


def _pg_ids(engine) -> dict[str, int]:
    with engine.connect() as conn:
        rows = conn.execute(
            text(
                "SELECT t.id, schedule_index, status FROM trials t JOIN participants p ON"
                " p.id = t.participant_id WHERE p.code = 'P01' ORDER BY schedule_index, attempt"
            )
        ).all()
    done = {r.schedule_index: r.id for r in rows if r.status == "completed"}
    return {
        **{f"c{k}": v for k, v in done.items()},
        "aborted": next(r.id for r in rows if r.status == "aborted"),
        "planned": next(r.id for r in rows if r.status == "planned"),
    }


@pytest.mark.slow
def test_tampering_on_postgresql_is_refused_and_found(request) -> None:
    url = request.getfixturevalue("postgres")("tamper")
    _pg_run(url)
    engine = database.open_engine(url)
    try:
        ids = _pg_ids(engine)
        for sql, _match in TAMPER_REFUSED:
            with pytest.raises(sqlalchemy.exc.DBAPIError, match=r"read-only|no new"):
                with engine.begin() as conn:
                    conn.exec_driver_sql(sql.format(**ids))
        for table in ("samples", "events", "trials"):
            with pytest.raises(sqlalchemy.exc.DBAPIError, match="cannot be truncated"):
                with engine.begin() as conn:
                    conn.exec_driver_sql(f"TRUNCATE {table} CASCADE")
        with engine.begin() as conn:  # planned rows stay editable
            conn.exec_driver_sql(f"UPDATE trials SET reason = 'x' WHERE id = {ids['planned']}")
        assert verify_database(url).ok
        # with the triggers gone, the changes are found
        with engine.begin() as conn:
            for name, sql in schema.POSTGRESQL_TRIGGERS.items():
                table = re.search(r"\bON (\w+)", sql).group(1)  # type: ignore[union-attr]
                conn.exec_driver_sql(f"DROP TRIGGER {name} ON {table}")
            conn.exec_driver_sql(
                f"UPDATE samples SET x_m = x_m + 0.001 WHERE trial_id = {ids['c3']} AND step = 4"
            )
            conn.exec_driver_sql(f"DELETE FROM samples WHERE trial_id = {ids['c6']}")
            conn.exec_driver_sql(f"DELETE FROM events WHERE trial_id = {ids['c5']}")
    finally:
        engine.dispose()
    report = verify_database(url)
    lines = [str(p) for p in report.problems]
    assert sum(line.startswith("unprotected: trigger ") for line in lines) == len(
        schema.POSTGRESQL_TRIGGERS
    )
    found = {line.split(" (")[0] for line in lines if not line.startswith("unprotected")}
    assert found == {
        f"changed: trial {ids['c3']}",
        f"changed: trial {ids['c5']}",
        f"missing: trial {ids['c6']}",
    }


@pytest.mark.slow
def test_a_failed_write_imports_on_postgresql(request, tmp_path, failing_write) -> None:
    url = request.getfixturevalue("postgres")("rescue")
    init_study(url, load_protocol(PAPER_PROTOCOL))
    failing_write.add(1)
    with pytest.raises(UnsavedTrialError) as caught:
        run_scheduled(url, "P01", ScriptedRunner(), rescue_dir=tmp_path / "unsaved")
    imported = import_rescue_file(url, caught.value.rescue_path)
    assert imported.n_samples > 0 and len(imported.removed_planned) == 1
    assert verify_database(url).ok
    with pytest.raises(RescueImportError, match="imported already"):
        import_rescue_file(url, caught.value.rescue_path)

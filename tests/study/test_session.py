"""Running participants: order, resume after aborts, Ctrl-C, SIGKILL, protocol changes."""

from __future__ import annotations

import os
import signal
import socket
import sqlite3
import subprocess
import sys
import textwrap

import pytest
from sqlalchemy import select, update
from sqlalchemy.orm import Session

from study.errors import (
    ParticipantIdError,
    ProtocolMismatchError,
    StorageError,
    TrialInProgressError,
)
from study.record import database, schema
from study.record.schema import Participant, Trial
from study.runtime.scripted import ScriptedRunner
from study.runtime.session import study_status, validate_participant_code
from tests.study.conftest import REPO, mutate
from tests.study.conftest import run_scheduled as _run_scheduled


def run_scheduled(db, code, runner, **options):
    """`run_scheduled` as ``study run --allow-scripted``: the scripted runner is simulated input."""
    return _run_scheduled(db, code, runner, allow_simulated_input=True, **options)


def _trials(db, code="P01"):
    engine = database.open_engine(db)
    with Session(engine) as s:
        pid = s.scalars(select(Participant.id).where(Participant.code == code)).one()
        rows = s.scalars(
            select(Trial)
            .where(Trial.participant_id == pid)
            .order_by(Trial.schedule_index, Trial.attempt)
        ).all()
        s.expunge_all()
    engine.dispose()
    return rows


def _n_samples(db, trial_id):
    with sqlite3.connect(db) as conn:
        return conn.execute(
            "SELECT COUNT(*) FROM samples WHERE trial_id = ?", (trial_id,)
        ).fetchone()[0]


def _assert_complete(db, code="P01", scheduled=52):
    rows = _trials(db, code)
    completed = [t for t in rows if t.status == "completed"]
    assert sorted(t.schedule_index for t in completed) == list(range(1, scheduled + 1))
    assert all(t.status in ("completed", "aborted") for t in rows)
    for t in completed:
        assert t.n_samples == _n_samples(db, t.id) > 0
        assert t.outcome == "success" and t.success and t.runner == "scripted"
        assert (t.timeout_s, t.control_rate_hz) == (60.0, 30.0)
    return rows


@pytest.mark.parametrize("code", ["P01", "P123", "S07"])
def test_pseudonymous_codes_pass(code) -> None:
    assert validate_participant_code(code) == code


@pytest.mark.parametrize("code", ["Anna", "P1", "P1234", "p01", "P01 ", "01", "Müller", ""])
def test_names_and_malformed_codes_are_refused(code) -> None:
    with pytest.raises(ParticipantIdError, match="never a name"):
        validate_participant_code(code)


def test_a_participant_runs_every_trial_in_schedule_order(study_db) -> None:
    db, _ = study_db
    runner = ScriptedRunner()
    summary = run_scheduled(db, "P01", runner)
    assert (summary.completed, summary.remaining, summary.stopped) == (52, 0, None)
    assert runner.log == list(range(1, 53)) and not runner.opened
    rows = _assert_complete(db)
    assert len(rows) == 52
    # other participants are untouched
    assert {t.status for t in _trials(db, "P02")} == {"planned"}


@pytest.mark.parametrize("fault", ["abort", "disconnect", "error"])
def test_an_aborted_trial_is_kept_and_runs_again(study_db, fault) -> None:
    db, _ = study_db
    first = run_scheduled(db, "P01", ScriptedRunner(faults={6: (fault, 12)}))
    assert first.completed == 5 and first.next_index == 6 and "trial 6 aborted" in first.stopped
    completed_before = {
        t.id: (t.ended_at, t.n_samples) for t in _trials(db) if t.status == "completed"
    }
    second = run_scheduled(db, "P01", ScriptedRunner())
    assert second.completed == 47 and second.remaining == 0
    rows = _assert_complete(db)
    aborted = [t for t in rows if t.status == "aborted"]
    assert [(t.schedule_index, t.attempt) for t in aborted] == [(6, 1)]
    assert aborted[0].n_samples == 12 == _n_samples(db, aborted[0].id)
    assert aborted[0].reason
    redo = [t for t in rows if t.schedule_index == 6 and t.status == "completed"]
    assert redo[0].attempt == 2
    for t in rows:  # completed trials of the first run are exactly as they were
        if t.id in completed_before:
            assert (t.ended_at, t.n_samples) == completed_before[t.id]


def test_runner_errors_are_stored_with_a_traceback(study_db) -> None:
    db, _ = study_db
    run_scheduled(db, "P01", ScriptedRunner(faults={2: ("error", 3)}))
    (aborted,) = [t for t in _trials(db) if t.status == "aborted"]
    assert aborted.reason == "runner error: RuntimeError: scripted runner failure"
    with sqlite3.connect(db) as conn:
        (detail,) = conn.execute(
            "SELECT detail FROM events WHERE trial_id = ? AND kind = 'abort'", (aborted.id,)
        ).fetchone()
    assert "Traceback" in detail


def test_ctrl_c_stores_the_attempt_as_aborted_and_resume_reruns_it(study_db) -> None:
    db, _ = study_db
    runner = ScriptedRunner(faults={3: ("interrupt", 40)})
    with pytest.raises(KeyboardInterrupt):
        run_scheduled(db, "P01", runner)
    assert not runner.opened  # closed in finally
    (aborted,) = [t for t in _trials(db) if t.status == "aborted"]
    assert aborted.schedule_index == 3 and "Ctrl-C" in aborted.reason
    summary = run_scheduled(db, "P01", ScriptedRunner(), max_trials=2)
    assert summary.completed == 2 and summary.next_index == 5
    assert [t.attempt for t in _trials(db) if t.schedule_index == 3] == [1, 2]


def test_max_trials_is_a_break(study_db) -> None:
    db, _ = study_db
    runner = ScriptedRunner()
    assert run_scheduled(db, "P01", runner, max_trials=4).next_index == 5
    assert run_scheduled(db, "P01", runner, max_trials=4).next_index == 9
    assert runner.log == list(range(1, 9))


KILLER = textwrap.dedent(
    """
    import sys
    from study.runtime.scripted import ScriptedRunner
    from tests.study.conftest import run_scheduled
    run_scheduled(
        sys.argv[1], "P01", ScriptedRunner(faults={4: ("sigkill", 30)}), allow_simulated_input=True
    )
    """
)


def test_sigkill_mid_trial_leaves_a_readable_database_and_resume_reruns(study_db) -> None:
    db, _ = study_db
    proc = subprocess.run(
        [sys.executable, "-c", KILLER, str(db)], cwd=REPO, capture_output=True, timeout=120
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    with sqlite3.connect(db) as conn:
        assert conn.execute("PRAGMA integrity_check").fetchone() == ("ok",)
    rows = _trials(db)
    assert [t.status for t in rows[:4]] == ["completed"] * 3 + ["running"]
    for t in rows[:3]:
        assert t.n_samples == _n_samples(db, t.id) > 0
    assert _n_samples(db, rows[3].id) == 0
    status = study_status(db).participants[0]
    assert (status.code, status.running, status.next_index) == ("P01", 1, 4)

    summary = run_scheduled(db, "P01", ScriptedRunner(), max_trials=1)
    assert summary.recovered == 1 and summary.completed == 1
    killed = [t for t in _trials(db) if t.schedule_index == 4]
    assert [(t.attempt, t.status) for t in killed] == [(1, "aborted"), (2, "completed")]
    assert killed[0].reason.startswith("process died")

    run_scheduled(db, "P01", ScriptedRunner())
    _assert_complete(db)


def test_a_trial_running_in_a_live_process_is_not_stolen(study_db) -> None:
    db, _ = study_db
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        engine = database.open_engine(db)
        trial = _trials(db)[0]
        with engine.begin() as conn:
            conn.execute(
                update(Trial)
                .where(Trial.id == trial.id)
                .values(status="running", host=socket.gethostname(), pid=sleeper.pid)
            )
        with pytest.raises(TrialInProgressError, match=f"process {sleeper.pid}"):
            run_scheduled(db, "P01", ScriptedRunner())
        summary = run_scheduled(db, "P01", ScriptedRunner(), max_trials=1, recover=True)
        assert summary.recovered == 1
    finally:
        sleeper.kill()
        sleeper.wait()


def test_a_changed_protocol_is_refused_unless_accepted(study_db) -> None:
    db, protocol = study_db
    protocol.write_text(
        mutate(protocol.read_text(), "trial_timeout_s = 60.0", "trial_timeout_s = 90.0")
    )
    with pytest.raises(ProtocolMismatchError, match="--accept-protocol-change"):
        run_scheduled(db, "P01", ScriptedRunner())
    assert {t.status for t in _trials(db)} == {"planned"}
    run_scheduled(db, "P01", ScriptedRunner(), max_trials=1, accept_protocol_change=True)
    rows = _trials(db)
    with sqlite3.connect(db) as conn:
        hashes = [h for (h,) in conn.execute("SELECT hash FROM protocols")]
        (scheduled,) = conn.execute(
            "SELECT protocol_hash FROM participants WHERE code = 'P01'"
        ).fetchone()
    assert len(hashes) == 2
    assert rows[0].protocol_hash != scheduled and rows[0].protocol_hash in hashes


def test_unknown_participant_and_missing_database(study_db, tmp_path) -> None:
    db, _ = study_db
    with pytest.raises(StorageError, match=r"no participant 'P99'.*P01"):
        run_scheduled(db, "P99", ScriptedRunner())
    with pytest.raises(StorageError, match="no study database"):
        run_scheduled(tmp_path / "nothing.db", "P01", ScriptedRunner())


def test_own_pid_is_not_taken_for_alive(study_db) -> None:
    # A row left running by this very process (a runner crashed in-process before
    # the abort was written) is recoverable without --recover.
    db, _ = study_db
    engine = database.open_engine(db)
    trial = _trials(db)[0]
    database.mark_running(
        engine,
        trial.id,
        runner="scripted",
        protocol_hash="x" * 0 or _hash(db),
        started_at=schema.utcnow(),
    )
    assert database.recover_running(engine) == [trial.id]
    assert os.getpid() == _trials(db)[0].pid


def _hash(db):
    with sqlite3.connect(db) as conn:
        return conn.execute("SELECT protocol_hash FROM studies").fetchone()[0]


def test_the_protocol_task_and_display_reach_the_runner(tmp_path, paper_text) -> None:
    from study.config.protocol import load_protocol
    from study.runtime.session import init_study

    text = mutate(paper_text, "grasp_radius_m = 0.02", "grasp_radius_m = 0.03")
    distance = load_protocol(REPO / "protocols" / "ngsc_2020.toml").protocol.display.distance_m
    text = mutate(text, f"camera_distance_m = {distance}", "camera_distance_m = 0.75")
    protocol = tmp_path / "p.toml"
    protocol.write_text(text, encoding="utf-8")
    db = tmp_path / "study.db"
    init_study(db, load_protocol(protocol))
    specs = []

    class Recording(ScriptedRunner):
        def run(self, spec, recorder):
            specs.append(spec)
            return super().run(spec, recorder)

    run_scheduled(db, "P01", Recording(), max_trials=1)
    assert specs[0].rules.grasp_radius_m == 0.03
    assert specs[0].rules.timeout_s == 60.0
    assert specs[0].camera.distance_m == 0.75
    # "Practice 1 of 4": the position among the trials of its kind, from the session
    assert specs[0].practice and specs[0].position == (1, 4)

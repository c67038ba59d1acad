"""A dry-run that loses a worker, is interrupted or killed: nothing hangs, lost or different.

- a worker killed mid-trial (SIGKILL, as the out-of-memory killer would) is
  noticed at once: its attempt is stored as aborted with the reason, its
  participant's remaining trials run in a fresh worker, or, if it keeps
  dying, that participant is given up with one line and the others finish;
- Ctrl-C stores the attempts in flight as aborted, leaves nothing
  ``running`` and (through the CLI) exits 130 with the command to resume;
- counts are the database's, also when a worker failed after storing trials;
- a dry-run interrupted, killed and resumed, with a worker killed on the
  way, stores the same samples as one that never was.

The fast cases run synthetic trials (`tests.study.dryrun_faults`), those
that could hang in a process of their own, bounded by a timeout. The last
ones are the real PyBullet dry-run through the CLI: one uninterrupted 4 x 1
run (the reduced dry-run's test reads it) is the reference the interrupted
one is compared with.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import re
import shlex
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from typer.testing import CliRunner, Result

from study.cli import app
from study.config.protocol import load_protocol
from study.errors import DryRunError
from study.runtime.dryrun import DryRunResult
from tests.study import dryrun_faults
from tests.study.dryrun_faults import PAPER

ROOT = Path(__file__).resolve().parents[2]
DRIVER = "from tests.study.dryrun_faults import main; main()"
WORKER_DIED = re.compile(r"^the dry-run's worker process died \(killed by SIGKILL, pid (\d+)\)$")
CTRL_C = "interrupted by the experimenter (Ctrl-C)"


def interruptible() -> None:
    """In the child: SIGINT as at a terminal. A shell that starts pytest in the background
    without job control leaves SIGINT ignored, every child inherits that, and Python keeps an
    inherited SIG_IGN: the Ctrl-C these tests send would then do nothing."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start(
    command: list[str], *, quiet: bool = False, session: bool = False
) -> subprocess.Popen[str]:
    """``command`` started from the repository, SIGINT as at a terminal (`interruptible`);
    its output piped (or discarded if ``quiet``), in a session of its own if ``session`` (so
    that a test can kill its whole group)."""
    out = subprocess.DEVNULL if quiet else subprocess.PIPE
    return subprocess.Popen(
        command,
        cwd=ROOT,
        preexec_fn=interruptible,
        stdout=out,
        stderr=out,
        text=True,
        start_new_session=session,
    )


def rows(db: Path, sql: str, *args: Any) -> list[tuple[Any, ...]]:
    with sqlite3.connect(db, timeout=30) as conn:
        return conn.execute(sql, args).fetchall()


def peek(db: Path, sql: str, *args: Any) -> list[tuple[Any, ...]] | None:
    """``sql`` on a database being written, read-only; None while it cannot be read yet."""
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5) as conn:
            return conn.execute(sql, args).fetchall()
    except sqlite3.Error:
        return None


def wait_for(
    what: str,
    check: Callable[[], Any],
    timeout_s: float,
    every_s: float = 0.2,
    proc: subprocess.Popen[str] | None = None,
) -> Any:
    """``check()``'s first true value, polled; fails after ``timeout_s`` or if ``proc`` ends."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            err = proc.stderr.read() if proc.stderr else ""
            pytest.fail(f"the dry-run ended ({proc.returncode}) before {what}: {err[-3000:]}")
        time.sleep(every_s)
    pytest.fail(f"timed out after {timeout_s} s waiting for {what}")


def running_attempts(db: Path) -> list[tuple[Any, ...]]:
    """The attempts marked running now (none while every worker is between trials)."""
    return peek(db, "SELECT id FROM trials WHERE status = 'running'") or []


def completed(db: Path) -> int:
    got = peek(db, "SELECT COUNT(*) FROM trials WHERE status = 'completed'")
    return 0 if got is None else int(got[0][0])


def attempts(db: Path, code: str, index: int) -> list[tuple[Any, ...]]:
    """(attempt, status, reason, pid, n_samples, started_at, ended_at) of one scheduled trial."""
    return rows(
        db,
        "SELECT t.attempt, t.status, t.reason, t.pid, t.n_samples, t.started_at, t.ended_at"
        " FROM trials t JOIN participants p ON p.id = t.participant_id"
        " WHERE p.code = ? AND t.schedule_index = ? ORDER BY t.attempt",
        code,
        index,
    )


def assert_whole_schedule_once(db: Path, n_trials: int) -> None:
    """Every scheduled trial completed exactly once; nothing planned or running."""
    per_trial = rows(
        db,
        "SELECT participant_id, schedule_index, SUM(status = 'completed'),"
        " SUM(status IN ('planned', 'running')) FROM trials GROUP BY 1, 2",
    )
    assert len(per_trial) == n_trials
    assert all(done == 1 and other == 0 for _, _, done, other in per_trial), per_trial


def dt_seconds(start: str, end: str) -> float:
    return (dt.datetime.fromisoformat(end) - dt.datetime.fromisoformat(start)).total_seconds()


def driver(
    factory: str, out: Path, participants: int = 4, timeout_s: float = 120
) -> subprocess.CompletedProcess[str]:
    """A dry-run with a runner of `tests.study.dryrun_faults` in its own process, bounded."""
    return subprocess.run(
        [sys.executable, "-c", DRIVER, factory, str(out), str(participants)],
        cwd=ROOT,
        preexec_fn=interruptible,
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


def result_of(done: subprocess.CompletedProcess[str]) -> dict[str, Any]:
    assert done.returncode == 0, done.stderr[-3000:]
    assert "Traceback" not in done.stderr, done.stderr[-3000:]
    data: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    data["by_code"] = {p["code"]: p for p in data["participants"]}
    return data


def test_a_rerun_of_a_trial_gets_the_seed_of_its_first_attempt() -> None:
    """The simulated person's noise is a function of (protocol seed, participant, trial)."""
    from study.runtime.dryrun import make_simulated_runner, trial_noise_seed

    pf = load_protocol(PAPER)
    runner = make_simulated_runner(pf, "S03")

    def draws(index: int, attempt: int) -> list[float]:
        spec = SimpleNamespace(
            schedule_index=index,
            attempt=attempt,
            control_rate_hz=pf.protocol.timing.control_rate_hz,
            rules=pf.task_rules,
            joystick=pf.protocol.joystick,
            camera=pf.protocol.display,
        )
        script = runner.script_factory(spec)
        return list(script.participant.rng.random(4))

    assert draws(7, 1) == draws(7, 2) == draws(7, 5)
    assert draws(7, 1) != draws(8, 1)
    # the first attempts' streams of dry-runs made before re-runs shared them
    assert trial_noise_seed(pf, "S03", 7) == [pf.protocol.seed, 3, 7, 1]


def test_how_a_worker_ended_reads_as_words() -> None:
    from study.runtime.dryrun import exit_description

    assert exit_description(-signal.SIGKILL) == "killed by SIGKILL"
    assert exit_description(-signal.SIGSEGV) == "killed by SIGSEGV"
    assert exit_description(1) == "exit code 1"
    assert exit_description(None) == "still running"


@pytest.mark.slow
def test_a_worker_killed_mid_trial_is_noticed_and_its_participant_runs_on(tmp_path: Path) -> None:
    """S02's worker SIGKILLs itself in trial 5: aborted with the reason, re-run in a new worker."""
    from tests.study.dryrun_faults import DIES_AT

    out = tmp_path / "dry"
    done = driver("dies_once", out)
    result = result_of(done)
    db = out / "study.db"
    assert (result["completed"], result["scheduled"], result["completed_now"]) == (80, 80, 80)
    assert result["by_code"]["S02"] == {
        "code": "S02",
        "completed": 20,
        "aborted": 1,
        "remaining": 0,
        "error": None,
    }
    assert_whole_schedule_once(db, 80)
    first, second = attempts(db, "S02", DIES_AT[0])
    assert first[:2] == (1, "aborted") and second[:2] == (2, "completed")
    died = WORKER_DIED.match(first[2])
    assert died, first[2]
    assert int(died.group(1)) == first[3] != second[3]  # the dead worker's pid; a fresh one
    # noticed within seconds: the death came 3 steps into the attempt
    noticed = dt_seconds(first[5], first[6])
    assert noticed < 5.0, noticed
    warnings = [line for line in done.stderr.splitlines() if line.startswith("WARNING")]
    assert len(warnings) == 1 and "S02's worker process died (killed by SIGKILL)" in warnings[0]
    assert f"trial {DIES_AT[0]} (attempt 1)" in warnings[0]


@pytest.mark.slow
def test_a_worker_that_keeps_dying_gives_up_its_participant_only(tmp_path: Path) -> None:
    """S01's worker dies at every attempt of trial 3: given up in one line; then it resumes."""
    from study.runtime.dryrun import MAX_WORKER_DEATHS
    from tests.study.dryrun_faults import DIES_ALWAYS_AT

    out = tmp_path / "dry"
    db = out / "study.db"
    done = driver("dies_every_time", out)
    result = result_of(done)
    s01 = result["by_code"]["S01"]
    assert (s01["completed"], s01["aborted"], s01["remaining"]) == (2, MAX_WORKER_DEATHS, 18)
    assert s01["error"].startswith(f"its worker process died {MAX_WORKER_DEATHS} times in a row")
    assert "\n" not in s01["error"]
    for code in ("S02", "S03", "S04"):
        assert result["by_code"][code]["completed"] == 20 and not result["by_code"][code]["error"]
    assert (result["completed"], result["scheduled"]) == (62, 80)
    tries = attempts(db, "S01", DIES_ALWAYS_AT)
    assert [t[:2] for t in tries] == [
        *((n, "aborted") for n in range(1, MAX_WORKER_DEATHS + 1)),
        (MAX_WORKER_DEATHS + 1, "planned"),
    ]
    pids = set()
    for attempt in tries[:-1]:
        died = WORKER_DIED.match(attempt[2])
        assert died and int(died.group(1)) == attempt[3], attempt
        pids.add(attempt[3])
    assert len(pids) == MAX_WORKER_DEATHS  # each in a fresh worker
    assert rows(db, "SELECT COUNT(*) FROM trials WHERE status = 'running'") == [(0,)]
    given_up = [line for line in done.stderr.splitlines() if line.startswith("WARNING: S01: ")]
    assert len(given_up) == 1, done.stderr

    # the same database again, with a runner that does not die: S01 finishes, counts stay true
    again = in_process("scripted", out)
    assert again.resumed is True
    assert (again.completed, again.scheduled, again.completed_now) == (80, 80, 18)
    assert all(p.error is None for p in again.participants)
    assert_whole_schedule_once(db, 80)


def in_process(factory: str, out: Path, participants: int = 4) -> DryRunResult:
    """A dry-run here (its workers are processes anyway) with a runner of `dryrun_faults`."""
    from study.runtime.dryrun import dry_run

    return dry_run(
        load_protocol(PAPER),
        out,
        participants=participants,
        sets=1,
        allow_unbalanced=participants % 4 != 0,
        analyze=False,
        echo=lambda _message: None,
        runner_factory=getattr(dryrun_faults, factory),
    )


@pytest.mark.slow
def test_counts_are_the_databases_after_a_worker_fails(tmp_path: Path) -> None:
    """An error escaping the session after 5 stored trials (a full disk): 5 count, not 0."""
    out = tmp_path / "dry"
    result = in_process("breaks_after_5", out, participants=1)
    (s01,) = result.participants
    assert (s01.completed, s01.remaining) == (5, 15)
    assert s01.error == "StorageError: database or disk is full (simulated)"
    assert (result.completed, result.scheduled, result.completed_now) == (5, 20, 5)
    assert rows(out / "study.db", "SELECT COUNT(*) FROM trials WHERE status = 'completed'") == [
        (5,)
    ]
    finish = in_process("scripted", out, participants=1)
    assert (finish.completed, finish.completed_now, finish.resumed) == (20, 15, True)
    assert finish.participants[0].error is None
    # nothing left: no worker is started, and the counts still say 20 of 20
    nothing = in_process("scripted", out, participants=1)
    assert (nothing.completed, nothing.scheduled, nothing.completed_now) == (20, 20, 0)
    assert nothing.wall_time_s < 3.0, nothing.wall_time_s


def workers_of(pid: int) -> set[int]:
    """The live worker processes of dry-run process ``pid`` (not multiprocessing's tracker)."""
    found = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            command = (stat.parent / "cmdline").read_bytes()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z" and b"spawn_main" in command:
            found.add(int(stat.parent.name))
    return found


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
def test_ctrl_c_stores_the_attempts_in_flight_as_aborted(tmp_path: Path) -> None:
    """SIGINT to the dry-run's process alone (`kill -INT`): its workers store their attempts."""
    out = tmp_path / "dry"
    db = out / "study.db"
    proc = start([sys.executable, "-c", DRIVER, "slow", str(out)])
    try:
        # both workers mid-trial (a synthetic trial takes a second or two here)
        running = wait_for(
            "two trials running",
            lambda: (
                completed(db) >= 2
                and (got := peek(db, "SELECT id FROM trials WHERE status = 'running'"))
                and len(got) == 2
                and got
            ),
            timeout_s=90,
            every_s=0.1,
            proc=proc,
        )
        workers = workers_of(proc.pid)
        proc.send_signal(signal.SIGINT)
        sent = time.monotonic()
        _, err = proc.communicate(timeout=60)
        stopped_after = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err[-3000:]
    assert stopped_after < 20, stopped_after
    assert "Traceback" not in err, err[-3000:]
    assert re.search(r"^interrupted: \d attempt\(s\) in flight stored as aborted", err, re.M), err
    assert rows(db, "SELECT COUNT(*) FROM trials WHERE status = 'running'") == [(0,)]
    ids = [trial_id for (trial_id,) in running]
    ends = rows(
        db,
        f"SELECT status, reason, n_samples FROM trials WHERE id IN ({', '.join('?' * len(ids))})",
        *ids,
    )
    # stored by the worker's own session (the dry-run's process stores leftovers with
    # another reason), with what it had buffered; a trial that ended just as the signal
    # came is completed
    assert all(s == "completed" or (s, r) == ("aborted", CTRL_C) for s, r, _ in ends), ends
    aborted = [n for s, _, n in ends if s == "aborted"]
    assert aborted and max(aborted) > 0, ends
    assert rows(db, "SELECT COUNT(*) FROM trials WHERE status = 'aborted'") == [(len(aborted),)]
    assert workers and not any(alive(pid) for pid in workers)


# --------------------------------------------------------------------- the real dry-run


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Result]:
    """One 4 x 1 dry-run through the CLI, analysed, never interrupted: (out, CLI result).

    The reduced dry-run's own test reads it, and it is the reference the
    interrupted one is compared with (one run for both).
    """
    out = tmp_path_factory.mktemp("uninterrupted") / "dry"
    result = CliRunner().invoke(
        app,
        ["dry-run", "--participants", "4", "--sets", "1", "--out", str(out), "--workers", "2"],
    )
    return out, result


@pytest.mark.slow
def test_reduced_dry_run_through_the_cli(uninterrupted: tuple[Path, Result]) -> None:
    """4 simulated participants x 1 set, analysed; the database holds the whole schedule."""
    out, result = uninterrupted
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


def cli(out: Path) -> list[str]:
    """``study dry-run``, 4 participants x 1 set, no analysis, into ``out``."""
    command = [sys.executable, "-m", "study.cli", "dry-run", "--participants", "4", "--sets"]
    return [*command, "1", "--out", str(out), "--no-analysis"]


def trial_data(db: Path) -> dict[tuple[str, int], tuple[Any, ...]]:
    """Per completed scheduled trial (code, schedule index): its outcome, samples and events.

    Every sample column but the attempt's id and ``loop_period_s`` (the
    measured wall-clock period), as `benchmarks/same_samples.py` hashes them.
    """
    with sqlite3.connect(db) as conn:
        columns = [
            r[1]
            for r in conn.execute("PRAGMA table_info(samples)")
            if r[1] not in ("trial_id", "loop_period_s")
        ]
        trials = conn.execute(
            "SELECT t.id, p.code, t.schedule_index, t.outcome, t.duration_s, t.n_samples,"
            " t.controller_seed FROM trials t JOIN participants p ON p.id = t.participant_id"
            " WHERE t.status = 'completed'"
        ).fetchall()
        out: dict[tuple[str, int], tuple[Any, ...]] = {}
        for trial_id, code, index, *summary in trials:
            samples = conn.execute(
                f"SELECT {', '.join(columns)} FROM samples WHERE trial_id = ? ORDER BY step",
                (trial_id,),
            ).fetchall()
            events = conn.execute(
                "SELECT t_s, kind, detail FROM events WHERE trial_id = ? ORDER BY id", (trial_id,)
            ).fetchall()
            out[(code, index)] = (tuple(summary), samples, events)
    return out


def kill_a_worker_mid_trial(
    db: Path, proc: subprocess.Popen[str], timeout_s: float
) -> tuple[int, int]:
    """SIGKILL a worker of ``proc`` caught (SIGSTOP) in a running attempt; (trial id, pid).

    Only a live worker of this dry-run: an attempt an earlier, killed run left
    ``running`` names a dead process until this run recovers it.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        time.sleep(0.1)
        if proc.poll() is not None:
            pytest.fail(f"the dry-run ended ({proc.returncode}) before a worker was killed")
        workers = workers_of(proc.pid)
        running = peek(db, "SELECT id, pid FROM trials WHERE status = 'running'") or []
        for trial_id, pid in running:
            if pid not in workers:
                continue
            os.kill(pid, signal.SIGSTOP)
            if peek(db, "SELECT status, pid FROM trials WHERE id = ?", trial_id) == [
                ("running", pid)
            ]:
                os.kill(pid, signal.SIGKILL)
                return trial_id, pid
            os.kill(pid, signal.SIGCONT)
    pytest.fail("no running attempt to kill a worker in")


@pytest.mark.slow
def test_interrupted_killed_and_resumed_dry_run_stores_the_same_samples(
    uninterrupted: tuple[Path, Result], tmp_path: Path
) -> None:
    """4 x 1 uninterrupted vs: Ctrl-C, resume, SIGKILL of the main process, resume with a
    worker killed mid-trial. Every completed trial identical; the resume command works."""
    reference, done = uninterrupted
    assert done.exit_code == 0, done.output
    expected = trial_data(reference / "study.db")
    assert len(expected) == 80

    out = tmp_path / "interrupted"
    db = out / "study.db"

    # 1. Ctrl-C at a terminal: SIGINT to the whole process group, with a trial in flight.
    # A simulated trial takes a fraction of a second, so the signal may still land after
    # the trial the test saw running has ended and before the next starts: then nothing
    # was in flight to store, and the interruption is made again (running the command
    # again resumes) until one catches an attempt in flight.
    interrupted: list[tuple[Any, ...]] = []
    for _ in range(5):
        before = completed(db)
        proc = start(cli(out), session=True)
        try:
            wait_for(
                "8 trials completed and one running",
                lambda b=before: completed(db) >= max(8, b + 1) and bool(running_attempts(db)),
                timeout_s=300,
                proc=proc,
            )
            os.killpg(proc.pid, signal.SIGINT)
            _, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        assert proc.returncode == 130, err[-3000:]
        assert "Traceback" not in err, err[-3000:]
        assert rows(db, "SELECT COUNT(*) FROM trials WHERE status = 'running'") == [(0,)]
        interrupted = rows(db, "SELECT reason FROM trials WHERE status = 'aborted'")
        if interrupted:
            break
    assert interrupted and all(reason == CTRL_C for (reason,) in interrupted), interrupted
    hint = re.search(r"resume with `(study dry-run [^`]*)`", err)
    assert hint, err[-3000:]
    resume = shlex.split(hint.group(1))
    assert resume[:2] == ["study", "dry-run"]
    resume = [sys.executable, "-m", "study.cli", *resume[1:]]
    kept = rows(db, "SELECT id, ended_at, n_samples FROM trials WHERE status = 'completed'")

    # 2. the resume command, then SIGKILL of the dry-run's process alone: its workers go too
    proc = start(resume, quiet=True, session=True)
    try:
        before = completed(db)
        wait_for(
            "5 more trials and one running",
            lambda: completed(db) >= before + 5 and bool(running_attempts(db)),
            timeout_s=300,
            proc=proc,
        )
        workers = workers_of(proc.pid)
        proc.kill()
        proc.wait(timeout=30)
        assert workers
        wait_for(
            "the workers to die with it",
            lambda: not any(alive(pid) for pid in workers),
            timeout_s=10,
        )
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()

    # 3. resume again, and kill one worker mid-trial (as the out-of-memory killer would)
    proc = start(resume, session=True)
    try:
        trial_id, pid = kill_a_worker_mid_trial(db, proc, timeout_s=300)
        stdout, err = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, err[-3000:]
    assert "resuming the dry-run" in err
    assert "worker process died (killed by SIGKILL)" in err, err[-3000:]
    assert "80 trials completed" in stdout, stdout
    (reason,) = rows(db, "SELECT reason FROM trials WHERE id = ?", trial_id)[0]
    assert WORKER_DIED.match(reason) and str(pid) in reason, reason
    assert_whole_schedule_once(db, 80)
    now = rows(db, "SELECT id, ended_at, n_samples FROM trials WHERE status = 'completed'")
    assert set(kept) <= set(now)  # what was completed before the kills is kept, untouched
    aborted = rows(db, "SELECT COUNT(*) FROM trials WHERE status = 'aborted'")[0][0]
    assert aborted >= 3  # Ctrl-C's, the killed process's, the killed worker's

    got = trial_data(db)
    assert got.keys() == expected.keys()
    differ = [key for key in expected if got[key] != expected[key]]
    assert not differ, f"{len(differ)} trials differ from the uninterrupted dry-run: {differ[:8]}"


def test_a_refused_dry_run_leaves_the_studys_protocol_file_as_it_was(tmp_path: Path) -> None:
    """Another participant count into the same folder is refused before anything is written."""
    from study.runtime.dryrun import dry_run

    out = tmp_path / "dry"
    in_process("scripted", out, participants=1)
    written = (out / "protocol.toml").read_text()
    assert "participants = 1" in written
    with pytest.raises(DryRunError):
        dry_run(
            load_protocol(PAPER),
            out,
            participants=2,
            sets=1,
            allow_unbalanced=True,
            analyze=False,
            echo=lambda _message: None,
            runner_factory=dryrun_faults.scripted,
        )
    assert (out / "protocol.toml").read_text() == written

"""``study dry-run``: the whole study with simulated participants, then its analysis.

The dry-run uses the real pipeline end to end: the protocol's schedule
(`study.runtime.session.init_study` with simulated participants S01, S02,
...), the PyBullet trial runner and trial loop (`study.runtime.teleop`,
headless, as fast as possible), the storage, and the analysis
(`analysis.report.analyze`). Only the person is simulated: each
participant is a `study.participants.behaviour.SimulatedParticipant`
driving the scripted input device through the joystick's own axis mapping.

It receives the validated protocol (`study.config.protocol.ProtocolFile`);
each worker process gets the same object, not a path to read.

Workers
-------
Participants run in parallel in ``workers`` worker processes (spawned),
one participant per worker at a time; each worker has its own PyBullet
client and database connection, and SQLite's WAL lets their trial commits
interleave. The dry-run's process tracks its workers itself (no pool): it
sends each worker a participant code over a pipe and waits on the pipes
and the processes' sentinels together, so a worker's death is seen at once
(a `multiprocessing.Pool` would wait for a lost task forever, and a
`concurrent.futures.ProcessPoolExecutor` breaks as a whole, killing the
other workers' trials with it).

- **A worker dies** (SIGKILL from the out-of-memory killer, a crash): its
  running attempt (``trials.pid`` is the worker's) is stored as aborted
  with the reason ``the dry-run's worker process died (killed by SIGKILL,
  pid ...)``, and the participant's remaining trials run in a fresh worker.
  After `MAX_WORKER_DEATHS` deaths in a row without a completed trial in
  between, the participant is given up with a one-line error (its trials
  stay planned, a later dry-run resumes them); the others go on.
- **Ctrl-C** (SIGINT to the dry-run, or to its whole process group at a
  terminal): workers ignore SIGINT; the dry-run's process sends each worker
  SIGTERM, which a worker turns into KeyboardInterrupt, so the session
  stores its attempt in flight as aborted ("interrupted by the experimenter
  (Ctrl-C)") with what it had buffered. A worker still alive after
  `STOP_GRACE_S` is killed, and any attempt it left running is stored as
  aborted by the dry-run's process. Then `dry_run` says what it stored and
  re-raises KeyboardInterrupt: nothing is left ``running``.
- **The dry-run's process dies** (SIGKILL): on Linux each worker gets
  SIGKILL with it (``PR_SET_PDEATHSIG``), so no orphan keeps writing; the
  next dry-run finds their attempts running with dead pids and stores them
  as aborted ("process died", `study.record.database.recover_running`).

Run again with the same database, a dry-run resumes: completed trials are
kept, aborted attempts run again, and the rest run.

Seeds
-----
A participant's traits are drawn from the protocol's population with the
seed ``[protocol seed, participant number]``; a trial's noise (the
simulated person's perception, motor noise, trigger misses) from
`trial_noise_seed`, ``[protocol seed, participant number, schedule index,
1]``, whatever the attempt; the controller's seed is the schedule's
(``trials.controller_seed``). The re-run of an aborted attempt is the same
trial of the schedule, so it uses the same seed as the first attempt: a
simulated trial is a function of its seed, not of how many attempts it
took or of what ran before it in the same worker (each trial gets a fresh
`SimulatedParticipant`, a fresh scripted device and controller, and the
scene is reset to the trial's environment and the arm's start). A dry-run
that was killed, interrupted or lost a worker, then resumed, therefore
stores the same samples as one that never was, and its tables are the
same. (A person's re-run is not the same trial; the dry-run does not model
what an interruption does to a person.) The trailing 1 is the attempt
number the seeds had before re-runs shared them: first attempts keep the
samples of earlier dry-runs.

Counts
------
Every count `dry_run` returns (`DryRunResult`, `ParticipantRun`) is read
from the database at the end, not from what the workers said: a worker
that failed after storing trials (a full disk) or died still counts them.

Example::

    study dry-run --participants 4 --sets 1 --out dry-run/   # a quick one
    study dry-run --workers 2                                # the paper's 16 x 48
"""

from __future__ import annotations

import contextlib
import ctypes
import datetime as dt
import gc
import json
import multiprocessing
import os
import signal
import socket
import sys
import threading
import time
import tomllib
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import tomli_w
from sqlalchemy import Engine, func, inspect, select
from sqlalchemy.orm import Session

from study.config.protocol import ProtocolFile, parse_protocol_text
from study.errors import DryRunError
from study.participants.traits import ParticipantTraits
from study.record import database as storage
from study.record.recorder import TrialOutcome, TrialRecorder
from study.record.schema import Participant, Study, Trial, utcnow
from study.runtime.runner import Station, TrialRunner, TrialSpec

if TYPE_CHECKING:
    from analysis.report import AnalysisResult

#: how many aborted attempts in a row end a participant's run in a dry-run
MAX_CONSECUTIVE_ABORTS = 3
#: how many times in a row (no completed trial in between) a participant's worker may die
#: before the dry-run gives that participant up
MAX_WORKER_DEATHS = 3
#: how long workers get to store their attempts as aborted after Ctrl-C before they are killed
STOP_GRACE_S = 10.0
#: how often the dry-run's process looks at the progress while nothing else happens (s)
_POLL_S = 0.5
#: the reason stored for an attempt interrupted with Ctrl-C (the session's own words)
INTERRUPTED_REASON = "interrupted by the experimenter (Ctrl-C)"
#: Linux prctl option: the signal a process gets when its parent dies
_PR_SET_PDEATHSIG = 1

#: makes the trial runner of one simulated participant in a worker process:
#: (protocol, participant code) -> runner. It is pickled to the worker, so a
#: module-level function; tests pass a faster runner (`study.runtime.scripted`).
RunnerFactory = Callable[[ProtocolFile, str], TrialRunner]


def protocol_with_overrides(
    pf: ProtocolFile,
    out_dir: Path,
    participants: int | None = None,
    sets: int | None = None,
    population: Mapping[str, Any] | None = None,
) -> ProtocolFile:
    """``pf`` with another participant count, number of sets, or simulated population.

    ``population`` holds trait tables (`study.participants.traits`, as
    ``[simulation.population]`` writes them, e.g. from ``study calibrate``):
    each replaces the protocol's table of that trait; the traits it does not
    name keep the protocol's.

    Without overrides it is ``pf`` itself. With them, the changed protocol
    is recorded as read from ``<out_dir>/protocol.toml`` (the file's values,
    with ``design.participants`` / ``design.sets`` replaced), so the study
    records a file that really holds what ran, with its own hash, and
    resuming reads the same file again. The file itself is written by
    `write_overridden_protocol`, once the database has accepted it.
    """
    if participants is None and sets is None and not population:
        return pf
    data = tomllib.loads(pf.toml_text)
    if participants is not None:
        data["design"]["participants"] = participants
    if sets is not None:
        data["design"]["sets"] = sets
    notes = [
        f"design.{k} = {v}"
        for k, v in (("participants", participants), ("sets", sets))
        if v is not None
    ]
    if population:
        table = data.setdefault("simulation", {}).setdefault("population", {})
        table.update({k: dict(v) for k, v in population.items()})
        notes.append(f"simulation.population: {', '.join(sorted(population))}")
    note = ", ".join(notes)
    target = out_dir / "protocol.toml"
    text = f"# {pf.source_path} with the dry-run's overrides: {note}\n" + tomli_w.dumps(data)
    return parse_protocol_text(text, str(target.resolve()))


def write_overridden_protocol(pf: ProtocolFile, out_dir: Path) -> None:
    """Write ``pf`` to ``<out_dir>/protocol.toml`` if `protocol_with_overrides` made it there.

    Called after the database check, so a dry-run refused because its
    database holds another study leaves that study's protocol file as it was.
    """
    target = (out_dir / "protocol.toml").resolve()
    if Path(pf.source_path) == target:
        if not target.exists() or target.read_text() != pf.toml_text:
            target.write_text(pf.toml_text)


def participant_number(code: str) -> int:
    """The number in a participant code (``S07`` -> 7)."""
    return int(code[1:])


def participant_traits(pf: ProtocolFile, code: str) -> ParticipantTraits:
    """The traits of simulated participant ``code``, drawn from the protocol's population."""
    rng = np.random.default_rng([pf.protocol.seed, participant_number(code)])
    return pf.population.sample(rng)


def trial_noise_seed(pf: ProtocolFile, code: str, schedule_index: int) -> list[int]:
    """The seed of simulated participant ``code``'s noise in scheduled trial ``schedule_index``.

    ``[protocol seed, participant number, schedule index, 1]`` for every
    attempt at the trial: a re-run is the same trial (module docstring,
    Seeds).
    """
    return [pf.protocol.seed, participant_number(code), schedule_index, 1]


def make_simulated_runner(pf: ProtocolFile, code: str) -> Any:
    """The headless PyBullet runner whose input is simulated participant ``code``.

    Each trial gets a fresh `SimulatedParticipant` seeded by
    `trial_noise_seed`, seeing the trial's camera (the protocol's
    ``[display]``); nothing of one trial's participant carries over to the
    next.
    """
    from study.participants.behaviour import SimulatedParticipant
    from study.participants.script import ParticipantScript
    from study.runtime.teleop import make_runner

    traits = participant_traits(pf, code)

    def script(spec: Any) -> ParticipantScript:
        rng = np.random.default_rng(trial_noise_seed(pf, code, spec.schedule_index))
        person = SimulatedParticipant(
            traits, rng, spec.control_rate_hz, spec.rules.workspace, camera=spec.camera
        )
        return ParticipantScript(person, spec.joystick)

    return make_runner(
        device="scripted",
        gui=False,
        script_factory=script,
        start_screen=False,
        name="simulated",
        device_label="simulated participant",
    )


@dataclass(frozen=True)
class ParticipantRun:
    """One participant at the end of a dry-run, counted in the database."""

    code: str
    #: its scheduled trials (practice too) stored as completed, by this dry-run or earlier
    completed: int
    #: its aborted attempts in the database
    aborted: int
    #: its scheduled trials not completed
    remaining: int
    #: why this dry-run stopped running it early, or None
    error: str | None


class _Stop:
    """A worker's stop request (SIGTERM: the dry-run's Ctrl-C, forwarded), taken at safe points.

    The request raises KeyboardInterrupt only where nothing is being
    written: inside a trial (`_StopPoints.run`, where the session stores
    the attempt as aborted with what it had buffered) and while the worker
    waits for its next participant. Elsewhere (marking an attempt running,
    writing a completed trial) it waits for the next safe point: the next
    `_StopPoints.station`, before another attempt is marked running.
    """

    requested = False
    interruptible = False

    @classmethod
    def on_sigterm(cls, _signum: int, _frame: Any) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # once
        cls.requested = True
        if cls.interruptible:
            raise KeyboardInterrupt

    @classmethod
    def check(cls) -> None:
        if cls.requested:
            raise KeyboardInterrupt

    @classmethod
    @contextlib.contextmanager
    def anywhere(cls) -> Iterator[None]:
        """Meanwhile a stop request interrupts at once."""
        cls.interruptible = True
        try:
            cls.check()
            yield
        finally:
            cls.interruptible = False


@dataclass
class _StopPoints:
    """A worker's trial runner with `_Stop`'s safe points around it."""

    runner: TrialRunner
    #: the caller's own check at the same point (raises to stop: `run_participant_to_end`)
    before_attempt: Callable[[], None] | None = None
    name: str = field(init=False)

    def __post_init__(self) -> None:
        self.name = self.runner.name

    def open(self) -> None:
        self.runner.open()

    def station(self) -> Station:
        _Stop.check()  # before the next attempt is marked running
        if self.before_attempt is not None:
            self.before_attempt()
        return self.runner.station()

    def run(self, spec: TrialSpec, recorder: TrialRecorder) -> TrialOutcome:
        with _Stop.anywhere():
            return self.runner.run(spec, recorder)

    def close(self) -> None:
        self.runner.close()


def run_participant_to_end(
    db: str,
    code: str,
    pf: ProtocolFile,
    rescue_dir: Path,
    runner_factory: RunnerFactory,
    before_attempt: Callable[[], None] | None = None,
) -> str | None:
    """Worker: run ``code``'s pending trials until none is left (or it keeps failing); the error.

    KeyboardInterrupt (a stop request, `_Stop`) propagates. ``before_attempt``
    is called before each attempt is marked running; an exception from it
    ends the run with nothing left running (a sweep's worker stops so once
    the sweep's process is gone). Once the runner
    is open, everything allocated so far (modules, the scene, the policy) is
    moved out of the garbage collector's generations (`gc.freeze`): the
    collections that the trials' many small objects set off then no longer
    walk those hundreds of thousands of objects every time. They are handed
    back (`gc.unfreeze`) at the end, so a long-lived worker (a sweep's) that
    runs one participant after another leaks nothing. No collection runs
    before the freeze: a full one walks all of those objects (about 50 ms a
    participant), and what garbage it would find is only kept until the
    participant's end, when `gc.unfreeze` hands it back too.
    """
    from study.runtime.session import run_participant
    from study.runtime.simulated_answers import SimulatedAsker

    runner = _StopPoints(runner_factory(pf, code), before_attempt)
    asker_engine = storage.open_engine(db) if pf.protocol.questionnaires is not None else None
    # the answers' own seed, apart from the traits' and the trials' streams
    asker = (
        None
        if asker_engine is None
        else SimulatedAsker(
            asker_engine,
            participant_traits(pf, code),
            seed=[pf.protocol.seed, participant_number(code), 2],
        )
    )
    consecutive = 0
    error: str | None = None
    try:
        runner.open()
        gc.freeze()
        while True:
            summary = run_participant(db, code, runner, pf, rescue_dir=rescue_dir, asker=asker)
            if summary.remaining == 0:
                break
            if summary.stopped is None:
                continue
            consecutive = consecutive + 1 if summary.completed == 0 else 1
            if consecutive >= MAX_CONSECUTIVE_ABORTS:
                error = f"stopped after {consecutive} aborted attempts in a row: {summary.stopped}"
                break
    except Exception as e:  # reported by the parent; the database has the attempts
        error = " ".join(f"{type(e).__name__}: {e}".split())
    finally:
        gc.unfreeze()
        runner.close()
        if asker_engine is not None:
            asker_engine.dispose()
    return error


def _die_with_parent(parent_pid: int) -> None:
    """Get SIGKILL when the dry-run's process dies (Linux), so that no orphan keeps writing."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent_pid:  # it died before the line above
        os._exit(1)


def _worker(
    conn: Connection,
    db: str,
    pf: ProtocolFile,
    rescue_dir: Path,
    runner_factory: RunnerFactory,
    parent_pid: int,
) -> None:
    """A worker process: run each participant code it receives, answer (code, error); None ends.

    SIGINT is ignored (the dry-run's process forwards Ctrl-C as SIGTERM,
    exactly once); a stop request (`_Stop`) ends the process with exit
    code 130.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _Stop.on_sigterm)
    _die_with_parent(parent_pid)
    try:
        while True:
            try:
                with _Stop.anywhere():
                    code = conn.recv()
            except EOFError:  # the dry-run's process is gone
                return
            if code is None:
                return
            error = run_participant_to_end(db, code, pf, rescue_dir, runner_factory)
            _Stop.check()
            conn.send((code, error))
    except KeyboardInterrupt:
        sys.exit(130)


def exit_description(exitcode: int | None) -> str:
    """How a process ended, from its `multiprocessing` exit code ("killed by SIGKILL")."""
    if exitcode is None:
        return "still running"
    if exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exit code {exitcode}"


@dataclass(eq=False)
class _Worker:
    process: BaseProcess
    conn: Connection
    #: the participant it runs now; None while idle
    code: str | None = None


@contextlib.contextmanager
def sigint_ignored() -> Iterator[None]:
    """Ignore SIGINT meanwhile (main thread only): a worker started now inherits SIG_IGN.

    Python keeps an inherited SIG_IGN for SIGINT, so a worker ignores a
    terminal's Ctrl-C from its first instruction (`_worker` also sets it);
    and a second Ctrl-C cannot cut the dry-run's clean-up short.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@dataclass
class _Workers:
    """The dry-run's worker processes and what happens when one dies (module docstring)."""

    size: int
    db: str
    pf: ProtocolFile
    rescue_dir: Path
    runner_factory: RunnerFactory
    engine: Engine
    echo: Callable[[str], None]
    workers: list[_Worker] = field(default_factory=list)
    #: every worker pid started: ``trials.pid`` of the attempts this dry-run runs
    pids: set[int] = field(default_factory=set)
    #: per participant: (deaths in a row, its completed trials at the last death)
    deaths: dict[str, tuple[int, int]] = field(default_factory=dict)
    #: per participant that ended: its error, or None
    errors: dict[str, str | None] = field(default_factory=dict)
    started: dt.datetime = field(default_factory=utcnow)

    def run(self, codes: list[str], progress: Callable[[], None]) -> None:
        """Run every participant in ``codes``; on Ctrl-C, stop as the module docstring says."""
        queue = deque(codes)
        try:
            while queue or any(w.code is not None for w in self.workers):
                self._dispatch(queue)
                self._wait(queue)
                progress()
        except KeyboardInterrupt:
            self._stop(
                f"{INTERRUPTED_REASON}; stored by the dry-run, its worker process had not",
                interrupted=True,
            )
            raise
        except BaseException as e:
            self._stop(f"the dry-run stopped ({type(e).__name__}: {e})"[:500], interrupted=False)
            raise
        self._close()

    def _dispatch(self, queue: deque[str]) -> None:
        for worker in self.workers:
            if worker.code is None and queue:
                self._send(worker, queue.popleft())
        while queue and len(self.workers) < self.size:
            self._send(self._spawn(), queue.popleft())

    def _send(self, worker: _Worker, code: str) -> None:
        worker.code = code
        with contextlib.suppress(OSError):  # a dead worker: its sentinel says so next
            worker.conn.send(code)

    def _spawn(self) -> _Worker:
        ctx = multiprocessing.get_context("spawn")
        conn, child = ctx.Pipe()
        process = ctx.Process(
            target=_worker,
            args=(child, self.db, self.pf, self.rescue_dir, self.runner_factory, os.getpid()),
            name=f"dry-run worker {len(self.pids) + 1}",
            daemon=True,
        )
        with one_thread_per_worker(), sigint_ignored():
            process.start()
        child.close()
        assert process.pid is not None
        self.pids.add(process.pid)
        worker = _Worker(process, conn)
        self.workers.append(worker)
        return worker

    def _wait(self, queue: deque[str]) -> None:
        """Wait for an answer or a death (at most `_POLL_S`) and handle what happened."""
        by_conn = {id(w.conn): w for w in self.workers}
        by_sentinel = {w.process.sentinel: w for w in self.workers}
        ready = wait([w.conn for w in self.workers] + list(by_sentinel), timeout=_POLL_S)
        dead: list[_Worker] = []
        for item in ready:  # answers first: one sent just before a death still counts
            worker = by_conn.get(id(item))
            if worker is None:
                continue
            try:
                code, error = worker.conn.recv()
            except (EOFError, OSError):
                dead.append(worker)
                continue
            self.errors[code] = error
            worker.code = None
        for item in ready:
            if isinstance(item, int) and item in by_sentinel:
                dead.append(by_sentinel[item])
        for worker in dict.fromkeys(dead):  # once each, in order
            worker.process.join(timeout=STOP_GRACE_S)
            self._bury(worker, queue)

    def _bury(self, worker: _Worker, queue: deque[str]) -> None:
        """A worker died: store its running attempt as aborted, run its participant again."""
        self.workers.remove(worker)
        worker.conn.close()
        pid = worker.process.pid
        how = exit_description(worker.process.exitcode)
        code = worker.code
        if code is None or pid is None:  # idle: nothing of a participant was running
            self.echo(f"WARNING: an idle worker process died ({how}); another one takes its place")
            return
        reason = f"the dry-run's worker process died ({how}, pid {pid})"
        aborted = self._abort_running({pid}, reason)
        during = (
            ", ".join(f"trial {index} (attempt {attempt})" for index, attempt in aborted)
            if aborted
            else "no trial"
        )
        done = _participant_counts(self.engine).get(code, (0, 0, 0))[0]
        in_a_row, done_before = self.deaths.get(code, (0, -1))
        in_a_row = in_a_row + 1 if done == done_before else 1
        self.deaths[code] = (in_a_row, done)
        if in_a_row >= MAX_WORKER_DEATHS:
            self.errors[code] = (
                f"its worker process died {in_a_row} times in a row without completing a trial"
                f" (last {how}, during {during}); given up, its remaining trials stay planned"
                " (run the dry-run again to resume)"
            )
            return
        self.echo(
            f"WARNING: {code}'s worker process died ({how}) during {during}, stored as aborted;"
            f" {code}'s remaining trials run in a fresh worker"
        )
        queue.appendleft(code)

    def _abort_running(self, pids: set[int], reason: str) -> list[tuple[int, int]]:
        """Store the attempts ``pids`` left running on this host as aborted; (index, attempt)."""
        with Session(self.engine) as session:
            rows = session.execute(
                select(Trial.id, Trial.schedule_index, Trial.attempt, Trial.started_at)
                .where(
                    Trial.status == "running",
                    Trial.host == socket.gethostname(),
                    Trial.pid.in_(sorted(pids)),
                )
                .order_by(Trial.id)
            ).all()
        for trial_id, _index, _attempt, started_at in rows:
            recorder = TrialRecorder(
                self.engine, trial_id, rescue_dir=self.rescue_dir, clock=_clock_since(started_at)
            )
            recorder.abort(reason)
        return [(int(index), int(attempt)) for _id, index, attempt, _started in rows]

    def _stop(self, reason: str, *, interrupted: bool) -> None:
        """Stop every worker (SIGTERM, then SIGKILL after `STOP_GRACE_S`); abort what is left."""
        with sigint_ignored():
            for worker in self.workers:
                if worker.process.is_alive():
                    worker.process.terminate()
            deadline = time.monotonic() + STOP_GRACE_S
            for worker in self.workers:
                worker.process.join(timeout=max(0.0, deadline - time.monotonic()))
            for worker in self.workers:
                if worker.process.is_alive():
                    worker.process.kill()
                    worker.process.join()
                worker.conn.close()
            self.workers.clear()
            left = self._abort_running(self.pids, reason)
            if interrupted:
                n = self._interrupted_attempts()
                done, total = _counts(self.engine)
                self.echo(
                    f"interrupted: {n} attempt(s) in flight stored as aborted (they run again"
                    f" on resume); {done} of {total} trials completed"
                )
            elif left:
                self.echo(f"{len(left)} attempt(s) in flight stored as aborted: {reason}")

    def _interrupted_attempts(self) -> int:
        with Session(self.engine) as session:
            n = session.scalar(
                select(func.count())
                .select_from(Trial)
                .where(
                    Trial.status == "aborted",
                    Trial.reason.startswith(INTERRUPTED_REASON, autoescape=True),
                    Trial.host == socket.gethostname(),
                    Trial.pid.in_(sorted(self.pids)),
                    Trial.ended_at >= self.started,
                )
            )
        return int(n or 0)

    def _close(self) -> None:
        """The end: every participant done; let the workers go."""
        for worker in self.workers:
            with contextlib.suppress(OSError):
                worker.conn.send(None)
        for worker in self.workers:
            worker.process.join(timeout=STOP_GRACE_S)
            if worker.process.is_alive():
                worker.process.kill()
                worker.process.join()
            worker.conn.close()
        self.workers.clear()


def _clock_since(started_at: dt.datetime | None) -> Callable[[], float]:
    """A recorder's clock whose first reading is ``started_at`` (naive UTC), then the time now.

    So the abort event the dry-run stores for a dead worker's attempt is
    timed since the attempt started, as the runner's own events are.
    """
    first = [] if started_at is None else [started_at.replace(tzinfo=dt.UTC).timestamp()]

    def clock() -> float:
        return first.pop() if first else time.time()

    return clock


def _counts(engine: Any) -> tuple[int, int]:
    """(completed scheduled trials, scheduled trials) in the database."""
    # Every scheduled trial has exactly one attempt that is not aborted.
    count = select(func.count()).select_from(Trial)
    with Session(engine) as session:
        total = session.scalar(count.where(Trial.status != "aborted"))
        done = session.scalar(count.where(Trial.status == "completed"))
    return int(done or 0), int(total or 0)


def _participant_counts(engine: Any) -> dict[str, tuple[int, int, int]]:
    """Per participant code: (completed, aborted attempts, remaining) in the database."""
    out: dict[str, list[int]] = {}
    with Session(engine) as session:
        rows = session.execute(
            select(Participant.code, Trial.status, func.count())
            .join(Trial, Trial.participant_id == Participant.id)
            .group_by(Participant.code, Trial.status)
        ).all()
    for code, status, n in rows:
        tally = out.setdefault(code, [0, 0, 0])
        tally[0 if status == "completed" else 1 if status == "aborted" else 2] += int(n)
    return {code: (t[0], t[1], t[2]) for code, t in out.items()}


@dataclass(frozen=True)
class DryRunResult:
    db_url: str
    #: every participant, counted in the database at the end
    participants: list[ParticipantRun]
    wall_time_s: float
    resumed: bool
    report: Any | None
    #: scheduled trials (practice too) completed in the database at the end
    completed: int = 0
    #: scheduled trials (practice too)
    scheduled: int = 0
    #: of ``completed``, those this dry-run completed (the rest an earlier one)
    completed_now: int = 0


def dry_run(
    protocol: ProtocolFile,
    out_dir: str | os.PathLike[str],
    *,
    db: str | None = None,
    participants: int | None = None,
    sets: int | None = None,
    population: Mapping[str, Any] | None = None,
    workers: int = 2,
    allow_unbalanced: bool = False,
    analyze: bool = True,
    progress: Callable[[int, int], None] | None = None,
    echo: Callable[[str], None] = print,
    runner_factory: RunnerFactory = make_simulated_runner,
) -> DryRunResult:
    """Run the protocol's schedule with simulated participants into ``db``, then analyse it.

    ``db`` defaults to ``<out_dir>/study.db``; if it already holds this
    dry-run's study, the dry-run resumes it. The report goes to
    ``<out_dir>/report``, an attempt that cannot be written to
    ``<out_dir>/unsaved_trials``. ``progress(done, total)`` is called as
    trials complete. ``population`` replaces trait tables of the protocol's
    simulated population (`protocol_with_overrides`). Ctrl-C stores the
    attempts in flight as aborted, says
    so through ``echo`` and re-raises KeyboardInterrupt (module docstring).
    ``runner_factory`` makes each participant's runner in its worker
    (`RunnerFactory`; default the simulated participant in PyBullet).
    """
    started = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pf = protocol_with_overrides(protocol, out, participants, sets, population)
    db_target = db if db is not None else str(out / "study.db")
    url = storage.resolve_url(db_target)
    resumed = has_study(url)
    if resumed:
        check_same_study(url, pf)
        write_overridden_protocol(pf, out)
        echo(f"resuming the dry-run in {db_target}")
    else:
        from study.runtime.session import init_study

        init = init_study(db_target, pf, allow_unbalanced=allow_unbalanced, simulated=True)
        write_overridden_protocol(pf, out)
        echo(
            f"dry-run of {pf.protocol.name} ({pf.short_hash}): {init.participants} simulated"
            f" participants, {init.trials} trials, into {db_target}"
        )
    codes = _participant_codes(url)
    write_traits(out / "participants.json", pf, codes)

    engine = storage.open_engine(db_target)
    try:
        done_before, _ = _counts(engine)
        counts = _participant_counts(engine)
        # a participant with every trial completed needs no worker
        pending = [code for code in codes if counts.get(code, (0, 0, 1))[2] > 0]
        pool = _Workers(
            max(1, min(workers, len(pending))),
            db_target,
            pf,
            out / "unsaved_trials",
            runner_factory,
            engine,
            echo,
        )

        def tick() -> None:
            if progress is not None:
                progress(*_counts(engine))

        tick()
        pool.run(pending, tick)
        tick()
        counts = _participant_counts(engine)
        done, total = _counts(engine)
    finally:
        engine.dispose()
    runs = [
        ParticipantRun(code, *counts.get(code, (0, 0, 0)), pool.errors.get(code)) for code in codes
    ]
    for run in runs:
        if run.error:
            echo(f"WARNING: {run.code}: {run.error}")
    report = None
    if analyze:
        from analysis.report import analyze as run_analysis

        report = run_analysis(url, out / "report", echo=echo)
    return DryRunResult(
        url,
        runs,
        time.perf_counter() - started,
        resumed,
        report,
        completed=done,
        scheduled=total,
        completed_now=done - done_before,
    )


def safety_summary(report: AnalysisResult) -> list[str]:
    """The dry-run summary's safety lines: per method, the trials whose gripper entered the pole.

    Read from the analysis' Safety table (`analysis.tables.safety_table`):
    a heading, then one line per method with the trials that entered the
    obstacle (the gripper centre inside it), the deepest entry and the total
    time inside over all its trials.
    """
    lines = ["Safety (the gripper centre inside the obstacle):"]
    for _, row in report.safety_table.iterrows():
        n_entered, n_trials = int(row["n_entered"]), int(row["n_trials"])
        text = f"  {row['method']}: {n_entered} of {n_trials} trials entered"
        if n_entered:
            text += (
                f", deepest {row['deepest_cm']:.2f} cm, "
                f"{row['total_time_inside_s']:.2f} s inside in total"
            )
        lines.append(text)
    return lines


#: thread-pool sizes of the numerical libraries, read when a worker imports them
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def one_thread_per_worker() -> Iterator[None]:
    """Start workers with single-threaded BLAS and OpenMP.

    Each worker's matrices are tiny; with a thread pool per library per
    process, the workers' idle threads spin for the cores the other workers
    need, which cost several times the work itself here.
    """
    saved = {k: os.environ.get(k) for k in _THREAD_VARIABLES}
    os.environ.update({k: "1" for k in _THREAD_VARIABLES})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def has_study(url: str) -> bool:
    """Whether ``url`` holds a study already; False for a missing file or an empty database."""
    if url.startswith("sqlite:///") and not Path(url.removeprefix("sqlite:///")).exists():
        return False
    engine = storage.make_engine(url)
    try:
        # an empty server database (PostgreSQL, created with createdb) is a new dry-run
        if not inspect(engine).get_table_names():
            return False
        storage.check_schema(engine)
        with Session(engine) as session:
            return (session.scalar(select(func.count()).select_from(Study)) or 0) > 0
    finally:
        engine.dispose()


def check_same_study(url: str, pf: ProtocolFile) -> None:
    engine = storage.open_engine(url)
    try:
        with Session(engine) as session:
            study = session.scalars(select(Study)).one()
            simulated = session.scalars(select(Participant.simulated)).all()
    finally:
        engine.dispose()
    if study.protocol_hash != pf.hash:
        raise DryRunError(
            f"{url} holds a study with protocol {study.protocol_hash[:12]}, not this dry-run's"
            f" {pf.short_hash}; use another --db or the same --participants/--sets"
        )
    if not all(simulated):
        raise DryRunError(f"{url} holds real participants; a dry-run never writes into it")


def _participant_codes(url: str) -> list[str]:
    engine = storage.open_engine(url)
    try:
        with Session(engine) as session:
            return list(session.scalars(select(Participant.code).order_by(Participant.code)))
    finally:
        engine.dispose()


def write_traits(path: Path, pf: ProtocolFile, codes: list[str]) -> None:
    """Each simulated participant's traits, beside the database, for the record."""
    traits = {code: participant_traits(pf, code).as_dict() for code in codes}
    path.write_text(json.dumps(traits, indent=2) + "\n")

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

Participants run in parallel, one process each at a time (``workers``);
each process has its own PyBullet client and database connection, and
SQLite's WAL lets their trial commits interleave. Run again with the same
database, a dry-run resumes: completed trials are kept, an attempt a
killed process left running is stored as aborted, and the rest run.

Seeds: a participant's traits are drawn from the protocol's population
with the seed ``[protocol seed, participant number]``; each attempt's
noise from ``[protocol seed, participant number, schedule index,
attempt]``. A resumed dry-run therefore runs the remaining trials exactly
as an uninterrupted one would have.

Example::

    study dry-run --participants 4 --sets 1 --out dry-run/   # a quick one
    study dry-run --workers 2                                # the paper's 16 x 48
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import time
import tomllib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import tomli_w
from sqlalchemy import func, inspect, select
from sqlalchemy.orm import Session

from study.config.protocol import ProtocolFile, parse_protocol_text
from study.errors import DryRunError
from study.participants.traits import ParticipantTraits
from study.record import database as storage
from study.record.schema import Participant, Study, Trial

if TYPE_CHECKING:
    from analysis.report import AnalysisResult

#: how many aborted attempts in a row end a participant's run in a dry-run
MAX_CONSECUTIVE_ABORTS = 3


def protocol_with_overrides(
    pf: ProtocolFile,
    out_dir: Path,
    participants: int | None = None,
    sets: int | None = None,
) -> ProtocolFile:
    """``pf`` with another participant count or number of sets.

    Without overrides it is ``pf`` itself. With them, the changed protocol
    is written to ``<out_dir>/protocol.toml`` (the file's values, with
    ``design.participants`` / ``design.sets`` replaced) and recorded as read
    from there, so the study records a file that really holds what ran, with
    its own hash, and resuming reads the same file again.
    """
    if participants is None and sets is None:
        return pf
    data = tomllib.loads(pf.toml_text)
    if participants is not None:
        data["design"]["participants"] = participants
    if sets is not None:
        data["design"]["sets"] = sets
    note = ", ".join(
        f"design.{k} = {v}"
        for k, v in (("participants", participants), ("sets", sets))
        if v is not None
    )
    target = out_dir / "protocol.toml"
    text = f"# {pf.source_path} with the dry-run's overrides: {note}\n" + tomli_w.dumps(data)
    target.write_text(text)
    return parse_protocol_text(text, str(target.resolve()))


def participant_number(code: str) -> int:
    """The number in a participant code (``S07`` -> 7)."""
    return int(code[1:])


def participant_traits(pf: ProtocolFile, code: str) -> ParticipantTraits:
    """The traits of simulated participant ``code``, drawn from the protocol's population."""
    rng = np.random.default_rng([pf.protocol.seed, participant_number(code)])
    return pf.population.sample(rng)


@dataclass(frozen=True)
class ParticipantRun:
    """What one worker did for one participant."""

    code: str
    completed: int
    aborted: int
    remaining: int
    error: str | None


def make_simulated_runner(pf: ProtocolFile, code: str) -> Any:
    """The headless PyBullet runner whose input is simulated participant ``code``."""
    from study.participants.behaviour import SimulatedParticipant
    from study.participants.script import ParticipantScript
    from study.runtime.teleop import make_runner

    traits = participant_traits(pf, code)
    number = participant_number(code)

    def script(spec: Any) -> ParticipantScript:
        rng = np.random.default_rng([pf.protocol.seed, number, spec.schedule_index, spec.attempt])
        person = SimulatedParticipant(traits, rng, spec.control_rate_hz, spec.rules.workspace)
        return ParticipantScript(person, spec.joystick)

    return make_runner(
        device="scripted",
        gui=False,
        script_factory=script,
        start_screen=False,
        name="simulated",
        device_label="simulated participant",
    )


def _run_participant(args: tuple[str, str, ProtocolFile]) -> ParticipantRun:
    """Worker: run ``code``'s pending trials until none is left (or it keeps failing)."""
    db, code, pf = args
    from study.runtime.session import run_participant

    runner = make_simulated_runner(pf, code)
    completed = aborted = 0
    consecutive = 0
    error: str | None = None
    runner.open()
    try:
        while True:
            summary = run_participant(db, code, runner, pf)
            completed += summary.completed
            if summary.remaining == 0:
                break
            if summary.stopped is None:
                continue
            aborted += 1
            consecutive = consecutive + 1 if summary.completed == 0 else 1
            if consecutive >= MAX_CONSECUTIVE_ABORTS:
                error = f"stopped after {consecutive} aborted attempts in a row: {summary.stopped}"
                break
        remaining = summary.remaining
    except Exception as e:  # reported by the parent; the database has the attempts
        error = f"{type(e).__name__}: {e}"
        remaining = -1
    finally:
        runner.close()
    return ParticipantRun(code, completed, aborted, remaining, error)


def _counts(engine: Any) -> tuple[int, int]:
    """(completed scheduled trials, scheduled trials) in the database."""
    # Every scheduled trial has exactly one attempt that is not aborted.
    count = select(func.count()).select_from(Trial)
    with Session(engine) as session:
        total = session.scalar(count.where(Trial.status != "aborted"))
        done = session.scalar(count.where(Trial.status == "completed"))
    return int(done or 0), int(total or 0)


@dataclass(frozen=True)
class DryRunResult:
    db_url: str
    participants: list[ParticipantRun]
    wall_time_s: float
    resumed: bool
    report: Any | None


def dry_run(
    protocol: ProtocolFile,
    out_dir: str | os.PathLike[str],
    *,
    db: str | None = None,
    participants: int | None = None,
    sets: int | None = None,
    workers: int = 2,
    allow_unbalanced: bool = False,
    analyze: bool = True,
    progress: Callable[[int, int], None] | None = None,
    echo: Callable[[str], None] = print,
) -> DryRunResult:
    """Run the protocol's schedule with simulated participants into ``db``, then analyse it.

    ``db`` defaults to ``<out_dir>/study.db``; if it already holds this
    dry-run's study, the dry-run resumes it. The report goes to
    ``<out_dir>/report``. ``progress(done, total)`` is called as trials
    complete.
    """
    started = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pf = protocol_with_overrides(protocol, out, participants, sets)
    db_target = db if db is not None else str(out / "study.db")
    url = storage.resolve_url(db_target)
    resumed = _has_study(url)
    if resumed:
        _check_same_study(url, pf)
        echo(f"resuming the dry-run in {db_target}")
    else:
        from study.runtime.session import init_study

        init = init_study(db_target, pf, allow_unbalanced=allow_unbalanced, simulated=True)
        echo(
            f"dry-run of {pf.protocol.name} ({pf.short_hash}): {init.participants} simulated"
            f" participants, {init.trials} trials, into {db_target}"
        )
    codes = _participant_codes(url)
    _write_traits(out / "participants.json", pf, codes)

    engine = storage.open_engine(db_target)
    runs: list[ParticipantRun] = []
    try:
        jobs = [(db_target, code, pf) for code in codes]
        ctx = multiprocessing.get_context("spawn")
        with _one_thread_per_worker(), ctx.Pool(max(1, min(workers, len(codes)))) as pool:
            pending = pool.imap_unordered(_run_participant, jobs)
            while len(runs) < len(jobs):
                try:
                    runs.append(pending.next(timeout=0.5))
                except multiprocessing.TimeoutError:
                    pass
                if progress is not None:
                    progress(*_counts(engine))
        if progress is not None:
            progress(*_counts(engine))
    finally:
        engine.dispose()
    for run in sorted(runs, key=lambda r: r.code):
        if run.error:
            echo(f"WARNING: {run.code}: {run.error}")
    report = None
    if analyze:
        from analysis.report import analyze as run_analysis

        report = run_analysis(url, out / "report", echo=echo)
    return DryRunResult(
        url, sorted(runs, key=lambda r: r.code), time.perf_counter() - started, resumed, report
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
def _one_thread_per_worker() -> Iterator[None]:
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


def _has_study(url: str) -> bool:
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


def _check_same_study(url: str, pf: ProtocolFile) -> None:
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


def _write_traits(path: Path, pf: ProtocolFile, codes: list[str]) -> None:
    """Each simulated participant's traits, beside the database, for the record."""
    traits = {code: participant_traits(pf, code).as_dict() for code in codes}
    path.write_text(json.dumps(traits, indent=2) + "\n")

"""Library functions behind the CLI: create a study, run a participant, report progress.

Each takes the validated protocol (`study.config.protocol.ProtocolFile`)
that the command read; none opens a protocol file.

Example::

    from study.config.protocol import DEFAULT_PROTOCOL, load_protocol
    from study.runtime.scripted import ScriptedRunner
    from study.runtime.session import init_study, run_participant

    pf = load_protocol(DEFAULT_PROTOCOL)
    init_study("study.db", pf)
    run_participant("study.db", "P01", ScriptedRunner(), pf)   # synthetic trials, tests only
"""

from __future__ import annotations

import os
import re
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, func, insert, select, update
from sqlalchemy.orm import Session

from study.config.protocol import ProtocolFile
from study.design.schedule import Schedule, build_schedule
from study.errors import (
    ParticipantIdError,
    ProtocolMismatchError,
    SimulatedInputError,
    StorageError,
    TrialAborted,
)
from study.record import database as storage
from study.record.recorder import TrialOutcome, TrialRecorder
from study.record.schema import (
    PARTICIPANT_CODE_PATTERN,
    EnvironmentRecord,
    Participant,
    ProtocolRecord,
    Study,
    Trial,
    utcnow,
)
from study.runtime.runner import Station, TrialRunner, TrialSpec
from study.runtime.trial_loop import SLOW_FRACTION

_CODE = re.compile(PARTICIPANT_CODE_PATTERN)


def is_person_code(code: str) -> bool:
    """Whether ``code`` names a person (``P01``), not a simulated participant (``S01``)."""
    return code.startswith("P")


def validate_participant_code(code: str) -> str:
    """``code`` if it is pseudonymous (P01..P999 a person, S01..S999 simulated), else an error."""
    if not _CODE.fullmatch(code):
        raise ParticipantIdError(
            f"participant ID {code!r} is not valid: use P and 2-3 digits (P01) for a person, or S"
            " and 2-3 digits (S01) for a simulated participant; never a name"
        )
    return code


@dataclass(frozen=True)
class InitResult:
    db_url: str
    study_name: str
    protocol_hash: str
    participants: int
    trials: int
    schedule: Schedule


def init_study(
    db: str | os.PathLike[str],
    pf: ProtocolFile,
    *,
    allow_unbalanced: bool = False,
    simulated: bool = False,
) -> InitResult:
    """Create a study database from ``pf``: protocol, environments, participants, planned trials.

    Everything is written in one transaction. Raises `StorageError` if the
    database is not empty, `UnbalancedError` for a count that cannot balance.
    """
    protocol = pf.protocol
    schedule = build_schedule(
        protocol, allow_unbalanced=allow_unbalanced, prefix="S" if simulated else "P"
    )
    url = storage.resolve_url(db)
    engine = storage.make_engine(url)
    try:
        storage.create_schema(engine)
        with Session(engine) as session, session.begin():
            study = Study(
                name=protocol.name, title=protocol.title, protocol_hash=pf.hash, seed=protocol.seed
            )
            session.add(study)
            session.flush()
            session.add(_protocol_record(pf, study.id))
            for name, env in pf.environments.items():
                session.add(
                    EnvironmentRecord(
                        study_id=study.id, name=name, spec=storage.environment_json(env)
                    )
                )
            session.flush()
            n_trials = 0
            for plan in schedule.plans:
                participant = Participant(
                    study_id=study.id,
                    code=plan.code,
                    simulated=simulated,
                    protocol_hash=pf.hash,
                    method_row=plan.method_row,
                    environment_row=plan.environment_row,
                )
                session.add(participant)
                session.flush()
                session.execute(
                    insert(Trial),
                    [
                        {
                            "participant_id": participant.id,
                            "schedule_index": t.schedule_index,
                            "set_index": t.set_index,
                            "block_index": t.block_index,
                            "episode_index": t.episode_index,
                            "method": t.method,
                            "method_label": t.method_label,
                            "environment": t.environment,
                            "practice": t.practice,
                            "attempt": 1,
                            "status": "planned",
                            "controller_seed": t.controller_seed,
                        }
                        for t in plan.trials
                    ],
                )
                n_trials += len(plan.trials)
    finally:
        engine.dispose()
    return InitResult(url, protocol.name, pf.hash, len(schedule.plans), n_trials, schedule)


def _protocol_record(pf: ProtocolFile, study_id: int) -> ProtocolRecord:
    return ProtocolRecord(
        hash=pf.hash,
        study_id=study_id,
        name=pf.protocol.name,
        version=pf.protocol.version,
        source_path=str(Path(pf.source_path).resolve()),
        toml_text=pf.toml_text,
        canonical_json=pf.canonical_json,
    )


def scheduled_protocol_path(db: str | os.PathLike[str], code: str) -> str:
    """Where the protocol ``code`` was scheduled under was read from (to read it again)."""
    validate_participant_code(code)
    engine = storage.open_engine(db)
    try:
        with Session(engine) as session:
            participant = storage.get_participant(session, code)
            record = session.get(ProtocolRecord, participant.protocol_hash)
            if record is None:
                raise StorageError(
                    f"protocol {participant.protocol_hash[:12]} of {participant.code} is missing"
                )
            return record.source_path
    finally:
        engine.dispose()


def check_protocol(
    session: Session,
    participant: Participant,
    pf: ProtocolFile,
    accept_protocol_change: bool,
) -> None:
    """Refuse to run ``participant`` under ``pf`` if it is not the protocol it was scheduled under.

    A different hash raises `ProtocolMismatchError` unless
    ``accept_protocol_change``, in which case the new protocol is recorded
    and every attempt stores the hash it ran under.
    """
    record = session.get(ProtocolRecord, participant.protocol_hash)
    if record is None:
        raise StorageError(
            f"protocol {participant.protocol_hash[:12]} of {participant.code} is missing"
        )
    if pf.hash != participant.protocol_hash:
        if not accept_protocol_change:
            raise ProtocolMismatchError(
                f"{participant.code} was scheduled under protocol {record.name} {record.version}"
                f" (hash {record.hash[:12]}), but {pf.source_path} is now {pf.protocol.name}"
                f" {pf.protocol.version} (hash {pf.short_hash}); refusing to run under a changed"
                " protocol. Restore the file, or pass --accept-protocol-change to run on purpose"
                " (each trial records the hash it ran under)"
            )
        if session.get(ProtocolRecord, pf.hash) is None:
            study = storage.get_study(session)
            session.add(_protocol_record(pf, study.id))
            session.commit()


def _check_compatible(pf: ProtocolFile, trials: list[Trial]) -> None:
    protocol = pf.protocol
    known_envs = set(pf.environments)
    for t in trials:
        if t.method not in protocol.design.methods:
            raise ProtocolMismatchError(
                f"{pf.source_path}: trial {t.schedule_index} uses method {t.method}, which the"
                " protocol no longer lists in design.methods"
            )
        if t.environment not in known_envs:
            raise ProtocolMismatchError(
                f"{pf.source_path}: trial {t.schedule_index} uses environment {t.environment},"
                " which the protocol no longer lists"
            )


def _spec(
    trial: Trial, code: str, length: int, pf: ProtocolFile, position: tuple[int, int]
) -> TrialSpec:
    p = pf.protocol
    return TrialSpec(
        trial_id=trial.id,
        participant=code,
        schedule_index=trial.schedule_index,
        schedule_length=length,
        set_index=trial.set_index,
        block_index=trial.block_index,
        episode_index=trial.episode_index,
        attempt=trial.attempt,
        practice=trial.practice,
        method=trial.method,
        method_label=trial.method_label,
        environment=pf.environments[trial.environment],
        controller_params=pf.controller_params,
        robot_policy=p.controllers.robot_policy,
        controller_seed=trial.controller_seed,
        control_rate_hz=p.timing.control_rate_hz,
        joystick=p.joystick,
        protocol_hash=pf.hash,
        rules=pf.task_rules,
        camera=p.display,
        position=position,
    )


def _positions(live: list[Trial]) -> dict[int, tuple[int, int]]:
    """(n, of) of each scheduled trial among the participant's trials of the same kind."""
    out: dict[int, tuple[int, int]] = {}
    for practice in (True, False):
        indices = sorted({t.schedule_index for t in live if t.practice == practice})
        for n, index in enumerate(indices, start=1):
            out[index] = (n, len(indices))
    return out


@dataclass(frozen=True)
class TrialReport:
    """What happened to one attempt during `run_participant`."""

    schedule_index: int
    schedule_length: int
    attempt: int
    method_label: str
    environment: str
    practice: bool
    status: str
    outcome: str | None = None
    reason: str | None = None


@dataclass(frozen=True)
class RunSummary:
    participant: str
    recovered: int
    completed: int
    remaining: int
    #: why the run stopped early (an aborted trial), or None
    stopped: str | None
    next_index: int | None


def run_participant(
    db: str | os.PathLike[str],
    code: str,
    runner: TrialRunner,
    pf: ProtocolFile,
    *,
    accept_protocol_change: bool = False,
    max_trials: int | None = None,
    recover: bool = False,
    rescue_dir: Path | None = None,
    on_trial: Callable[[TrialReport], None] | None = None,
    allow_simulated_input: bool = False,
    on_notice: Callable[[str], None] | None = None,
) -> RunSummary:
    """Run ``code``'s next pending trials with ``runner`` under ``pf``, in schedule order.

    ``pf`` must be the protocol the participant was scheduled under
    (`check_protocol`); `scheduled_protocol_path` says where it was read from.

    Attempts left running by a dead process become aborted first (and are
    scheduled again). Then the runner is opened (`TrialRunner.open`: its
    device and window are checked there), before any attempt is marked
    running: a missing joystick or display raises and leaves every attempt
    as it was. An aborted attempt (`TrialAborted`, an error of the runner)
    is stored with its reason and stops the run; KeyboardInterrupt is
    stored the same way and re-raised. Completed trials are never touched.
    ``max_trials`` stops after that many attempts.

    Provenance: each attempt stores the runner's `TrialRunner.station`
    (device, simulated input, screen and window size; the host is stored
    anyway). A person's code (``P01``) is run by a person: a runner whose
    input is simulated (a script, a simulated participant) raises
    `SimulatedInputError` before anything runs unless
    ``allow_simulated_input``. With it, the attempts are stored with
    ``simulated_input = True`` and, at the first one, the participant is
    marked ``participants.simulated = True`` for good (said through
    ``on_notice``): the report then counts it as simulated, not as a
    person, even if some of its trials were run by a person. Simulated
    participants (``S01``) need no permission.
    """
    validate_participant_code(code)
    engine = storage.open_engine(db)
    try:
        return _run(
            engine,
            code,
            runner,
            pf,
            accept_protocol_change=accept_protocol_change,
            max_trials=max_trials,
            recover=recover,
            rescue_dir=rescue_dir,
            on_trial=on_trial,
            allow_simulated_input=allow_simulated_input,
            on_notice=on_notice or (lambda _message: None),
        )
    finally:
        engine.dispose()


def _run(
    engine: Engine,
    code: str,
    runner: TrialRunner,
    pf: ProtocolFile,
    *,
    accept_protocol_change: bool,
    max_trials: int | None,
    recover: bool,
    rescue_dir: Path | None,
    on_trial: Callable[[TrialReport], None] | None,
    allow_simulated_input: bool,
    on_notice: Callable[[str], None],
) -> RunSummary:
    with Session(engine, expire_on_commit=False) as session:
        participant = storage.get_participant(session, code)
        check_protocol(session, participant, pf, accept_protocol_change)
        recovered = storage.recover_running(engine, participant.id, force=recover)
        session.expire_all()
        live = storage.live_trials(session, participant.id)
        pending = [t for t in live if t.status == "planned"]
        _check_compatible(pf, pending)
        length = len(live)
        positions = _positions(live)
    report = on_trial or (lambda _r: None)
    completed = 0
    stopped: str | None = None
    marked_simulated = bool(participant.simulated)
    if pending:
        # the device and the window are checked here, before any attempt is marked running
        try:
            runner.open()
        except BaseException:
            runner.close()
            raise
    try:
        for trial in pending[: max_trials if max_trials is not None else len(pending)]:
            spec = _spec(trial, code, length, pf, positions[trial.schedule_index])
            station = runner.station()
            if station.simulated_input:
                _check_simulated_input(code, station, runner.name, allow_simulated_input)
            if station.simulated_input and not marked_simulated:
                _mark_simulated(engine, participant.id)
                marked_simulated = True
                on_notice(
                    f"{code} is now marked simulated (participants.simulated): its input is"
                    f" {station.device}, not a person; the report counts {code} as simulated"
                )
            storage.mark_running(
                engine,
                trial.id,
                runner=runner.name,
                protocol_hash=pf.hash,
                started_at=utcnow(),
                timeout_s=spec.timeout_s,
                control_rate_hz=spec.control_rate_hz,
                station=station.columns(),
            )
            recorder = TrialRecorder(engine, trial.id, rescue_dir=rescue_dir)

            def tell(
                status: str,
                outcome: str | None = None,
                reason: str | None = None,
                spec: TrialSpec = spec,
                environment: str = trial.environment,
            ) -> None:
                report(
                    TrialReport(
                        spec.schedule_index,
                        length,
                        spec.attempt,
                        spec.method_label,
                        environment,
                        spec.practice,
                        status,
                        outcome,
                        reason,
                    )
                )

            try:
                result = runner.run(spec, recorder)
                if not isinstance(result, TrialOutcome):
                    raise TypeError(f"{runner.name}.run returned {result!r}, not a TrialOutcome")
            except KeyboardInterrupt:
                reason = "interrupted by the experimenter (Ctrl-C)"
                recorder.abort(reason)
                tell("aborted", reason=reason)
                raise
            except TrialAborted as e:
                reason = str(e) or "aborted by the runner"
                recorder.abort(reason)
                tell("aborted", reason=reason)
                stopped = f"trial {spec.schedule_index} aborted: {reason}"
                break
            except Exception as e:
                reason = f"runner error: {type(e).__name__}: {e}"
                recorder.abort(reason, detail=traceback.format_exc())
                tell("aborted", reason=reason)
                stopped = f"trial {spec.schedule_index} aborted: {reason}"
                break
            recorder.finish(result)
            completed += 1
            tell("completed", outcome=result.outcome)
    finally:
        if pending:
            runner.close()
    with Session(engine) as session:
        live = storage.live_trials(session, participant.id)
        left = [t for t in live if t.status != "completed"]
        next_index = left[0].schedule_index if left else None
    return RunSummary(code, len(recovered), completed, len(left), stopped, next_index)


def _check_simulated_input(code: str, station: Station, runner: str, allowed: bool) -> None:
    """Refuse simulated input for a person's code unless ``allowed`` (`run_participant`)."""
    if allowed or not is_person_code(code):
        return
    raise SimulatedInputError(
        f"{code} is a person's code, but the input of runner {runner!r} is simulated"
        f" ({station.device}); refusing to store a script's trials as a person's. Pass"
        f" --allow-scripted to run it on purpose ({code} and its trials are then marked"
        " simulated), or use a simulated participant's code (S01, `study init --simulated`)"
    )


def _mark_simulated(engine: Engine, participant_id: int) -> None:
    with engine.begin() as conn:
        conn.execute(
            update(Participant).where(Participant.id == participant_id).values(simulated=True)
        )


# --- status -------------------------------------------------------------------------------


@dataclass(frozen=True)
class ParticipantStatus:
    code: str
    protocol_hash: str
    scheduled: int
    completed: int
    practice_completed: int
    practice_scheduled: int
    aborted_attempts: int
    running: int
    next_index: int | None
    #: completed attempts (practice too) whose loop ran slow (`SlowTrial`)
    slow_trials: int = 0


@dataclass(frozen=True)
class SlowTrial:
    """A completed attempt whose lowest one-second loop rate was under 90 % of its protocol's.

    The rates are the attempt's stored `study.record.recorder.LoopTiming`
    (``trials.achieved_rate_hz``, ``min_rate_hz``, ``overruns``); attempts
    without them (scripted input, older databases) are never slow.
    """

    code: str
    schedule_index: int
    attempt: int
    practice: bool
    method_label: str
    environment: str
    control_rate_hz: float
    achieved_rate_hz: float
    min_rate_hz: float
    overruns: int


@dataclass(frozen=True)
class AbortedAttempt:
    code: str
    schedule_index: int
    attempt: int
    method_label: str
    environment: str
    ended_at: Any
    reason: str


@dataclass(frozen=True)
class StudyStatus:
    study_name: str
    protocol_hash: str
    participants: list[ParticipantStatus]
    aborted: list[AbortedAttempt]
    #: completed attempts whose loop ran under 90 % of the protocol's rate over a second
    slow: list[SlowTrial] = field(default_factory=list)


def study_status(db: str | os.PathLike[str]) -> StudyStatus:
    """Progress per participant, every aborted attempt with its reason, and every slow trial.

    A completed attempt is slow when its lowest one-second loop rate
    (``min_rate_hz``) is under `SLOW_FRACTION` (90 %) of its
    ``control_rate_hz``; NULL rates (scripted input) are never slow.
    """
    engine = storage.open_engine(db)
    try:
        with Session(engine) as session:
            study = storage.get_study(session)
            rows = session.execute(
                select(
                    Participant.code,
                    Participant.protocol_hash,
                    Trial.status,
                    Trial.practice,
                    func.count(),
                    func.min(Trial.schedule_index),
                )
                .join(Trial, Trial.participant_id == Participant.id)
                .group_by(Participant.code, Participant.protocol_hash, Trial.status, Trial.practice)
                .order_by(Participant.code)
            ).all()
            tallies: dict[str, dict[tuple[str, bool], int]] = {}
            hashes: dict[str, str] = {}
            next_index: dict[str, int | None] = {}
            for code, phash, status, practice, n, first in rows:
                tally = tallies.setdefault(code, {})
                hashes.setdefault(code, phash)
                next_index.setdefault(code, None)
                key = (status, bool(practice))
                tally[key] = tally.get(key, 0) + n
                if status in ("planned", "running"):
                    current = next_index[code]
                    next_index[code] = first if current is None else min(current, first)
            slow = [
                SlowTrial(
                    code,
                    t.schedule_index,
                    t.attempt,
                    bool(t.practice),
                    t.method_label,
                    t.environment,
                    float(t.control_rate_hz or 0.0),  # not NULL here (the WHERE below)
                    float(t.achieved_rate_hz or 0.0),
                    float(t.min_rate_hz or 0.0),
                    int(t.overruns or 0),
                )
                for code, t in session.execute(
                    select(Participant.code, Trial)
                    .join(Trial, Trial.participant_id == Participant.id)
                    .where(
                        Trial.status == "completed",
                        Trial.min_rate_hz.is_not(None),
                        Trial.control_rate_hz.is_not(None),
                        Trial.min_rate_hz < SLOW_FRACTION * Trial.control_rate_hz,
                    )
                    .order_by(Participant.code, Trial.schedule_index, Trial.attempt)
                ).all()
            ]
            slow_per_code: dict[str, int] = {}
            for trial in slow:
                slow_per_code[trial.code] = slow_per_code.get(trial.code, 0) + 1
            participants = []
            for code, tally in tallies.items():

                def count(
                    status: str,
                    practice: bool | None = None,
                    tally: dict[tuple[str, bool], int] = tally,
                ) -> int:
                    if practice is None:
                        return tally.get((status, False), 0) + tally.get((status, True), 0)
                    return tally.get((status, practice), 0)

                participants.append(
                    ParticipantStatus(
                        code=code,
                        protocol_hash=hashes[code],
                        scheduled=count("completed", False)
                        + count("planned", False)
                        + count("running", False),
                        completed=count("completed", False),
                        practice_completed=count("completed", True),
                        practice_scheduled=count("completed", True)
                        + count("planned", True)
                        + count("running", True),
                        aborted_attempts=count("aborted"),
                        running=count("running"),
                        next_index=next_index[code],
                        slow_trials=slow_per_code.get(code, 0),
                    )
                )
            aborted = [
                AbortedAttempt(
                    code,
                    t.schedule_index,
                    t.attempt,
                    t.method_label,
                    t.environment,
                    t.ended_at,
                    t.reason or "",
                )
                for code, t in session.execute(
                    select(Participant.code, Trial)
                    .join(Trial, Trial.participant_id == Participant.id)
                    .where(Trial.status == "aborted")
                    .order_by(Participant.code, Trial.schedule_index, Trial.attempt)
                ).all()
            ]
            return StudyStatus(study.name, study.protocol_hash, participants, aborted, slow)
    finally:
        engine.dispose()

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

**Protocol changes mid-study** (the list of what may change and why is
`study.config.protocol`'s docstring, the fields `CHANGEABLE_FIELDS`). A
participant runs under the protocol it was scheduled under until a change
is accepted for it; from then on under the protocol its latest attempt ran
under (its *current* protocol; `study run` without ``--protocol`` reads
that one's file again, `current_protocol_path`). `check_protocol` decides,
before anything is marked running:

- the file's hash is the current protocol's: it runs (the environments it
  builds are still compared with those stored for that protocol, so a
  changed built-in environment of `ngsc`, which the hash does not cover,
  is refused too);
- it differs, and changes a field that may not change (compared with the
  protocol the participant was scheduled under, so changes cannot add up
  step by step): refused with every such field, old and new value,
  `ProtocolChangeRefusedError`, with or without ``--accept-protocol-change``;
- it differs only in fields that may change: refused with the list unless
  ``accept_protocol_change``; accepted, the new protocol's text, hash and
  source are stored (``protocols``), its environments too
  (`study.record.database.store_environments`), and the trials that follow
  run under it entirely: the timeout, the joystick's mapping, everything
  `_spec` builds, and each attempt stores the hash it ran under
  (``trials.protocol_hash``). `study_status` says which participants ran
  under which version (`StudyStatus.protocols`,
  `ParticipantStatus.current_protocol_hash`).
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, func, insert, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from study.config.protocol import CHANGEABLE_FIELDS, ProtocolFile, differences, protocol_changes
from study.design.schedule import Schedule, build_schedule
from study.errors import (
    Error,
    ParticipantIdError,
    ProtocolChangeRefusedError,
    ProtocolMismatchError,
    SimulatedInputError,
    StorageError,
    TrialAborted,
)
from study.record import answers
from study.record import database as storage
from study.record.recorder import TrialOutcome, TrialRecorder
from study.record.schema import (
    PARTICIPANT_CODE_PATTERN,
    Participant,
    ProtocolRecord,
    Study,
    Trial,
    utcnow,
)
from study.runtime import questionnaires
from study.runtime.questionnaires import Asker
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
            session.flush()
            storage.store_environments(session, study, pf.hash, pf.environments)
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


def current_protocol_hash(session: Session, participant: Participant) -> str:
    """The protocol ``participant`` runs under now: its latest attempt's, else its scheduled one.

    The latest attempt is the last one started (``trials.started_at``); a
    planned attempt has no protocol yet.
    """
    latest = session.scalar(
        select(Trial.protocol_hash)
        .where(Trial.participant_id == participant.id, Trial.protocol_hash.is_not(None))
        .order_by(Trial.started_at.desc(), Trial.id.desc())
        .limit(1)
    )
    return latest or participant.protocol_hash


def _record(session: Session, protocol_hash: str, code: str) -> ProtocolRecord:
    record = session.get(ProtocolRecord, protocol_hash)
    if record is None:
        raise StorageError(f"protocol {protocol_hash[:12]} of {code} is missing")
    return record


def scheduled_protocol_path(db: str | os.PathLike[str], code: str) -> str:
    """Where the protocol ``code`` runs under now was read from (to read it again on resume).

    That is the protocol it was scheduled under until a change was accepted
    for it (`check_protocol`), then the one its latest attempt ran under
    (`current_protocol_hash`), so a resume goes on under the accepted version.
    """
    validate_participant_code(code)
    engine = storage.open_engine(db)
    try:
        with Session(engine) as session:
            participant = storage.get_participant(session, code)
            return _record(session, current_protocol_hash(session, participant), code).source_path
    finally:
        engine.dispose()


#: the same function under the name that says what it returns since protocol changes took effect
current_protocol_path = scheduled_protocol_path


def _short_list(items: list[str], limit: int = 8) -> str:
    more = len(items) - limit
    return "; ".join(items[:limit]) + (f"; and {more} more" if more > 0 else "")


def _environment_problems(
    session: Session,
    study: Study,
    protocol_hash: str,
    pf: ProtocolFile,
    skip: frozenset[str] = frozenset(),
) -> list[str]:
    """How the environments ``pf`` builds differ from those stored for ``protocol_hash``."""
    stored = storage.environment_specs(session, study, protocol_hash)
    problems = []
    for name, env in pf.environments.items():
        if name not in stored or name in skip:
            continue  # a design change, or an inline environment: refused as such
        now = json.loads(storage.environment_json(env))
        for path, old, new in differences(stored[name], now):
            problems.append(f"environment {name}: {path}: {old!r} -> {new!r}")
    return problems


def _record_environments(session: Session, study: Study, pf: ProtocolFile) -> None:
    """Store the environments of the accepted protocol ``pf`` under its hash (idempotent).

    `study.record.database.store_environments` owns the table. The geometry
    equals the scheduled protocol's (a change of it is refused); storing it
    per version keeps every trial's environment found by its own
    ``trials.protocol_hash``.
    """
    storage.store_environments(session, study, pf.hash, pf.environments)


def _store_protocol(session: Session, study: Study, pf: ProtocolFile) -> None:
    """Record ``pf`` and its environments for ``study`` and commit; idempotent.

    Another station accepting the same protocol at the same moment makes
    the insert fail on the primary key; then its rows are there, and the
    second pass finds them.
    """
    for last in (False, True):
        try:
            if session.get(ProtocolRecord, pf.hash) is None:
                session.add(_protocol_record(pf, study.id))
                session.flush()
            _record_environments(session, study, pf)
            session.commit()
            return
        except IntegrityError:
            session.rollback()
            if last:
                raise


def check_protocol(
    session: Session,
    participant: Participant,
    pf: ProtocolFile,
    accept_protocol_change: bool,
) -> list[str]:
    """Refuse to run ``participant`` under ``pf`` unless it is, or may become, its protocol.

    The policy is the module docstring's. Returns the accepted changes
    (``timing.trial_timeout_s: 60.0 -> 90.0``) when ``pf`` became the
    participant's protocol now, else an empty list. Raises
    `ProtocolChangeRefusedError` for a change of a field that may not
    change, `ProtocolMismatchError` for an allowed one without
    ``accept_protocol_change`` or for environments that differ from the
    stored ones. An accepted protocol is recorded (text, hash, source,
    environments) and committed before anything runs.
    """
    code = participant.code
    scheduled = _record(session, participant.protocol_hash, code)
    current_hash = current_protocol_hash(session, participant)
    current = _record(session, current_hash, code)
    study = storage.get_study(session)
    if pf.hash != current_hash:
        old_tables = json.loads(scheduled.canonical_json)
        disallowed, _ = protocol_changes(old_tables, json.loads(pf.canonical_json))
        inline = {e.name for e in pf.protocol.environments}
        inline |= {e.get("name") for e in old_tables.get("environments", [])}
        disallowed += _environment_problems(
            session, study, scheduled.hash, pf, skip=frozenset(n for n in inline if n)
        )
        if disallowed:
            raise ProtocolChangeRefusedError(
                f"{code} was scheduled under protocol {scheduled.name} {scheduled.version}"
                f" (hash {scheduled.hash[:12]}); {pf.source_path} ({pf.protocol.name}"
                f" {pf.protocol.version}, hash {pf.short_hash}) changes what may not change"
                f" mid-study: {_short_list(disallowed)}. Only {', '.join(CHANGEABLE_FIELDS)}"
                " may change, even with --accept-protocol-change; restore the rest, or start a"
                " new study (a new database) for a new arm"
            )
        _, changes = protocol_changes(
            json.loads(current.canonical_json), json.loads(pf.canonical_json)
        )
        if not accept_protocol_change:
            raise ProtocolMismatchError(
                f"{code} runs under protocol {current.name} {current.version} (hash"
                f" {current.hash[:12]}), but {pf.source_path} is now {pf.protocol.name}"
                f" {pf.protocol.version} (hash {pf.short_hash}); refusing to run under a changed"
                f" protocol. Changed (each may change mid-study): {_short_list(changes)}. Restore"
                " the file, or pass --accept-protocol-change to run on purpose (the new protocol"
                " is stored and each trial records the hash it ran under)"
            )
        _store_protocol(session, study, pf)
        return changes
    problems = _environment_problems(session, study, current_hash, pf)
    if problems:
        raise ProtocolMismatchError(
            f"the environments {pf.source_path} builds are not the ones stored for {code}'s"
            f" protocol {current.version} (hash {current.hash[:12]}): {_short_list(problems)};"
            " ngsc's built-in environments changed since the study began. Run with the ngsc"
            " version the study was initialised with"
        )
    return []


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
    #: questionnaires answered in this run, and those still due at its end
    answered: int = 0
    questionnaires_due: int = 0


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
    asker: Asker | None = None,
    station: str | None = None,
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

    Questionnaires (the protocol's ``[questionnaires]``): with an ``asker``,
    every questionnaire due is asked before the first trial (those a stopped
    session left unanswered) and after each completed trial, and its answer
    stored once (`study.runtime.questionnaires`). A protocol with
    questionnaires and no ``asker`` runs its trials and leaves them due.
    ``station`` names the station in the ``stations`` table the live
    dashboard reads: its state (trial, questionnaire, idle, finished,
    stopped), the running trial and its loop rate, written about once a
    second (`study.record.answers.set_station`).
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
            asker=asker,
            station_name=station,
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
    asker: Asker | None = None,
    station_name: str | None = None,
) -> RunSummary:
    board = _Board(engine, station_name, code)
    answered = 0

    def ask() -> None:
        nonlocal answered
        if asker is None or pf.protocol.questionnaires is None:
            return
        if not questionnaires.due(engine, pf, code):
            return
        board.set("questionnaire")
        answered += questionnaires.run_questionnaires(engine, pf, code, asker)

    with Session(engine, expire_on_commit=False) as session:
        participant = storage.get_participant(session, code)
        changes = check_protocol(session, participant, pf, accept_protocol_change)
        if changes:
            on_notice(
                f"{code} now runs under protocol {pf.protocol.name} {pf.protocol.version} (hash"
                f" {pf.short_hash}), stored with the study; changed: {_short_list(changes)}"
            )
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
        ask()  # what a stopped session left unanswered comes first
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

            board.trial(trial.id, spec, length, trial.environment, recorder)
            try:
                try:
                    result = runner.run(spec, recorder)
                finally:
                    board.end_trial()
                if not isinstance(result, TrialOutcome):
                    raise TypeError(f"{runner.name}.run returned {result!r}, not a TrialOutcome")
            except KeyboardInterrupt:
                reason = "interrupted by the experimenter (Ctrl-C)"
                recorder.abort(reason)
                tell("aborted", reason=reason)
                board.set("stopped", detail=reason)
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
            board.set("idle")
            ask()
        if stopped is None:
            ask()
    finally:
        if pending:
            runner.close()
    with Session(engine) as session:
        live = storage.live_trials(session, participant.id)
        left = [t for t in live if t.status != "completed"]
        next_index = left[0].schedule_index if left else None
    if stopped is not None:
        board.set("stopped", detail=stopped)
    else:
        board.set("idle" if left else "finished")
    due_left = len(questionnaires.due(engine, pf, code))
    return RunSummary(
        code, len(recovered), completed, len(left), stopped, next_index, answered, due_left
    )


class _Board:
    """What the live dashboard shows of this session: its ``stations`` row (`run_participant`).

    Without a station name it does nothing. During a trial a thread writes
    the loop's rate (control steps recorded per second of wall time over the
    last second) about once a second.
    """

    def __init__(self, engine: Engine, station: str | None, code: str) -> None:
        self.engine = engine
        self.station = station
        self.code = code
        self._stop: threading.Event | None = None
        self._thread: threading.Thread | None = None

    def set(self, state: str, **fields: Any) -> None:
        if self.station is not None:
            answers.set_station(self.engine, self.station, state, participant=self.code, **fields)

    def trial(
        self, trial_id: int, spec: TrialSpec, length: int, environment: str, recorder: Any
    ) -> None:
        if self.station is None:
            return
        fields = {
            "trial_id": trial_id,
            "schedule_index": spec.schedule_index,
            "schedule_length": length,
            "method_label": spec.method_label,
            "environment": environment,
            "started_at": utcnow(),
        }
        self.set("trial", **fields)
        stop = threading.Event()

        def beat() -> None:
            last_n, last_t = len(recorder.samples), time.monotonic()
            while not stop.wait(1.0):
                n, t = len(recorder.samples), time.monotonic()
                rate = (n - last_n) / (t - last_t) if t > last_t else None
                last_n, last_t = n, t
                try:
                    self.set("trial", rate_hz=rate, **fields)
                except Exception:  # the dashboard's view only: never disturbs the trial
                    pass

        self._stop = stop
        self._thread = threading.Thread(target=beat, name="station-heartbeat", daemon=True)
        self._thread.start()

    def end_trial(self) -> None:
        if self._stop is not None and self._thread is not None:
            self._stop.set()
            self._thread.join()
        self._stop = self._thread = None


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
    #: the protocol it runs under now (`current_protocol_hash`): its latest attempt's, else
    #: ``protocol_hash`` (the one it was scheduled under)
    current_protocol_hash: str = ""
    #: completed attempts (practice too) per protocol hash they ran under
    completed_by_protocol: dict[str, int] = field(default_factory=dict)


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
class ProtocolVersion:
    """One protocol a study holds (``protocols``): the initial one, then each accepted change."""

    hash: str
    name: str
    version: str
    source_path: str
    added_at: Any
    #: how it differs from the study's initial protocol, ``path: old -> new``; empty for that one
    changes: tuple[str, ...]
    #: participants that were scheduled under it (the initial protocol: all of them)
    scheduled: tuple[str, ...]
    #: participants with an attempt (any status) run under it
    ran: tuple[str, ...]
    #: participants running under it now (`ParticipantStatus.current_protocol_hash`)
    current: tuple[str, ...]


@dataclass(frozen=True)
class StudyStatus:
    study_name: str
    #: the protocol the study was initialised with
    protocol_hash: str
    participants: list[ParticipantStatus]
    aborted: list[AbortedAttempt]
    #: completed attempts whose loop ran under 90 % of the protocol's rate over a second
    slow: list[SlowTrial] = field(default_factory=list)
    #: every protocol version of the study, the initial one first, then by when it was accepted
    protocols: list[ProtocolVersion] = field(default_factory=list)


def protocol_versions(session: Session, study: Study) -> list[ProtocolVersion]:
    """The study's protocol versions and who was scheduled, ran and runs under each.

    A participant's attempts each store the hash they ran under
    (``trials.protocol_hash``); its current protocol is its latest
    attempt's (`current_protocol_hash`).
    """
    records = session.scalars(
        select(ProtocolRecord).where(ProtocolRecord.study_id == study.id)
    ).all()
    initial = next((r for r in records if r.hash == study.protocol_hash), None)
    base = json.loads(initial.canonical_json) if initial is not None else None
    scheduled: dict[str, list[str]] = {}
    current: dict[str, list[str]] = {}
    for participant in session.scalars(
        select(Participant).where(Participant.study_id == study.id).order_by(Participant.code)
    ):
        scheduled.setdefault(participant.protocol_hash, []).append(participant.code)
        now = current_protocol_hash(session, participant)
        current.setdefault(now, []).append(participant.code)
    ran: dict[str, list[str]] = {}
    for code, phash in session.execute(
        select(Participant.code, Trial.protocol_hash)
        .join(Trial, Trial.participant_id == Participant.id)
        .where(Participant.study_id == study.id, Trial.protocol_hash.is_not(None))
        .group_by(Participant.code, Trial.protocol_hash)
        .order_by(Participant.code)
    ).all():
        if phash is not None:
            ran.setdefault(phash, []).append(code)
    ordered = sorted(
        records, key=lambda r: (r.hash != study.protocol_hash, r.added_at is None, r.added_at)
    )
    out = []
    for r in ordered:
        changes: list[str] = []
        if base is not None and r.hash != study.protocol_hash:
            disallowed, allowed = protocol_changes(base, json.loads(r.canonical_json))
            changes = allowed + disallowed
        out.append(
            ProtocolVersion(
                hash=r.hash,
                name=r.name,
                version=r.version,
                source_path=r.source_path,
                added_at=r.added_at,
                changes=tuple(changes),
                scheduled=tuple(scheduled.get(r.hash, [])),
                ran=tuple(ran.get(r.hash, [])),
                current=tuple(current.get(r.hash, [])),
            )
        )
    return out


def study_status(db: str | os.PathLike[str]) -> StudyStatus:
    """Progress per participant, every aborted attempt with its reason, every slow trial.

    And the protocol versions (`protocol_versions`): which participants ran
    and run under which (`StudyStatus.protocols`,
    `ParticipantStatus.current_protocol_hash`, ``completed_by_protocol``).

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
            versions = protocol_versions(session, study)
            current_of = {code: v.hash for v in versions for code in v.current}
            completed_by: dict[str, dict[str, int]] = {}
            for code, ran_under, n in session.execute(
                select(Participant.code, Trial.protocol_hash, func.count())
                .join(Trial, Trial.participant_id == Participant.id)
                .where(Trial.status == "completed", Trial.protocol_hash.is_not(None))
                .group_by(Participant.code, Trial.protocol_hash)
            ).all():
                if ran_under is not None:
                    completed_by.setdefault(code, {})[ran_under] = n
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
                        current_protocol_hash=current_of.get(code, hashes[code]),
                        completed_by_protocol=completed_by.get(code, {}),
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
            return StudyStatus(
                study.name, study.protocol_hash, participants, aborted, slow, versions
            )
    finally:
        engine.dispose()


def stored_protocol(url: str) -> ProtocolFile | None:
    """The stored protocol most of the database's participants were scheduled under.

    None when the database stores none that can be read (an older or a
    synthetic database).
    """
    from collections import Counter

    import sqlalchemy as sa

    from study.config.protocol import parse_protocol_text

    engine = sa.create_engine(url)
    try:
        meta = sa.MetaData()
        meta.reflect(engine, only=lambda name, _: name in ("protocols", "participants"))
        if "protocols" not in meta.tables or "participants" not in meta.tables:
            return None
        t, p = meta.tables["protocols"], meta.tables["participants"]
        with engine.connect() as conn:
            rows = list(conn.execute(sa.select(t.c.hash, t.c.toml_text, t.c.source_path)))
            hashes = Counter(str(h) for (h,) in conn.execute(sa.select(p.c.protocol_hash)))
    finally:
        engine.dispose()
    rows.sort(key=lambda r: hashes.get(str(r[0]), 0), reverse=True)
    for _hash, text, source in rows:
        try:
            return parse_protocol_text(str(text), str(source), "the database's stored protocol")
        except Error:
            continue
    return None

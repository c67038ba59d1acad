"""The study database's schema: every table, and one declaration of the sample and event columns.

A SQLite file by default (``study.db``; a rollback journal, foreign keys on,
``synchronous=FULL``: every committed transaction is in the ``.db`` file
itself, see `study.record.database`); any SQLAlchemy URL works (``--db`` or
``STUDY_DB``), a plain path means a SQLite file. `SCHEMA_VERSION` is stored
in ``meta`` and checked by `open_engine`: a database of another version is
refused, never migrated silently.

Readers (the analysis) need only this docstring. Units are in the column
names; times are UTC; every ``*_index`` is 1-based except ``set_index`` 0,
which is the practice set.

``meta``
    key (PK), value. Keys: ``schema_version`` (`SCHEMA_VERSION` as text),
    ``created_at``, ``created_by`` (``ngsc-study <version>``).
``studies``
    id, name (the protocol's name), title, protocol_hash (the protocol the
    study was initialised with), seed, created_at.
``protocols``
    hash (PK, SHA-256 hex of the protocol's canonical JSON), study_id, name,
    version, source_path (where the file was read from), toml_text (the file
    as read), canonical_json (the validated protocol with every default
    filled in), added_at. A study has more than one row here only if a
    participant was run under a changed protocol with explicit consent.
``environments``
    id, study_id, protocol_hash (since schema version 3: the protocol
    version these environments belong to; NULL means the study's initial
    protocol, ``studies.protocol_hash``), name ("E1".."E4", "practice"),
    spec (JSON text); unique (study_id, protocol_hash, name). Stored per
    protocol version by `study.record.database.store_environments`, so a
    protocol change that moves an obstacle keeps both geometries. The
    environment a trial ran in is the row of its ``environment`` name and
    its ``protocol_hash`` (for a trial not run yet: its participant's), and
    where that protocol has no rows of its own (it is the study's initial
    one) the row whose protocol_hash is NULL::

        {"objects": [{"x_m", "y_m", "radius_m", "height_m"}, ...],
         "target_index": int,
         "obstacle": {"x_m", "y_m", "radius_m", "height_m"},
         "place": {"x_m", "y_m", "radius_m", "height_m"},
         "start": {"x_m", "y_m", "yaw_rad"}}

    enough to draw the scene without importing the simulator.
``participants``
    id, study_id, code (``P01``: a person, ``S01``: a simulated participant;
    pattern `PARTICIPANT_CODE_PATTERN`, pseudonymous, never a name),
    simulated (bool), protocol_hash (the protocol the participant was
    scheduled under), method_row, environment_row (rows of the Latin
    squares, see `study.design.schedule`), created_at.
``trials``
    One row per attempt at a scheduled trial. id, participant_id,
    schedule_index (position in the participant's run order, practice
    first), set_index (0 practice, 1..n_sets), episode_index (1-based within
    the set), block_index (1-based method block within the set), method
    ("DC", "NG", "LB", "OA"), method_label (what the participant saw, e.g.
    "Mode A"), environment (name, see ``environments``), practice (bool;
    practice trials are not analysed), attempt (1, 2, ...), status
    (``planned`` | ``running`` | ``completed`` | ``aborted``), reason (why an
    attempt was aborted), outcome (``success`` | ``timeout`` | NULL),
    success (bool, NULL unless completed), started_at, ended_at (wall
    clock, UTC), duration_s (from the first user input to the release;
    NULL if there was none), n_samples, timeout_s, control_rate_hz,
    controller_seed, runner (name of the trial runner; ``scripted`` marks
    synthetic test data), protocol_hash (the protocol the attempt ran
    under), host, pid (the process that ran it). Since schema version 2,
    where and how the attempt ran: device (the input device, as the runner
    describes it: ``joystick 'Logitech Extreme 3D'``, ``keyboard``,
    ``scripted``, ``simulated participant``), simulated_input (bool: the
    input was a script or a simulated participant, not a person),
    screen_px and window_px (``WIDTHxHEIGHT`` of the station's screen and
    of the participant's window; NULL headless), and the loop's timing of a
    completed real-time attempt: achieved_rate_hz (control steps per second
    of trial time), min_rate_hz (the lowest rate over any one-second
    window), overruns (steps whose measured period exceeded 1.5 times the
    protocol's); NULL where the loop is not paced in real time. Since
    schema version 3: content_hash (SHA-256 hex of the attempt's recorded
    content, `trial_content_hash`, stored when it completed; NULL unless
    completed) and rescue_path (the JSON rescue file holding an attempt
    whose write failed; set on an ``aborted`` attempt that
    `study.record.rescue.import_rescue_file` can still import, kept on the
    ``completed`` attempt it became).

    Invariants: an aborted attempt is followed by a new ``planned`` row for
    the same schedule_index with attempt + 1, so a finished study has every
    scheduled trial exactly once as ``completed``, the aborted attempts
    beside it. At most one row per (participant_id, schedule_index) is not
    aborted (unique index). Analyse ``status = 'completed' AND NOT practice``.

    Tamper evidence (schema version 3): on SQLite and PostgreSQL triggers
    (`create_triggers`) refuse UPDATE and DELETE of a completed or aborted
    trial and of the samples and events of one, samples or events added to
    a completed one, and (PostgreSQL) TRUNCATE of these tables. The one
    update they let through is an aborted attempt with a rescue_path
    becoming completed, identity unchanged and a content hash set: the
    import of its rescue file. `integrity_check` recomputes the content
    hashes and finds what the triggers cannot prevent once dropped.
``samples``
    One row per control step of an attempt; PK (trial_id, step). step
    (0-based), t_s (since the attempt started), phase (``pick`` | ``place``),
    x_m, y_m, yaw_rad (the reached gripper pose), user_vx, user_vy, user_wz
    (the raw user command, m/s and rad/s), cmd_vx, cmd_vy, cmd_wz (the
    executed command), robot_vx, robot_vy, robot_rot_cos, robot_rot_sin (the
    robot policy's action; NULL where the method has none), alpha (LB's
    blending weight, 0 otherwise), f_inv_xx, f_inv_xy, f_inv_yy (the planar
    map F^-1, identity where the method does not assist), beliefs (JSON
    text list over the phase's goals), extras (JSON text object of other
    controller internals, or NULL), grasped (bool), obstacle_distance_m
    (gripper centre to the obstacle surface), loop_period_s (measured time
    since the previous step; NULL at step 0). Declared in `SAMPLE_COLUMNS`.
``events``
    id, trial_id, t_s, kind (one of `EVENT_KINDS`), detail (free text).
    Declared in `EVENT_COLUMNS`.
``responses`` (since schema version 4)
    One questionnaire answered by a participant (`study.config.questionnaires`):
    id, participant_id, instrument (its id, e.g. ``nasa_tlx``), occasion
    (``trial:<schedule_index>``, ``block:<set>:<block>``, ``set:<set>`` or
    ``session``; unique with participant and instrument: an occasion is
    answered once, a repeated submit stores nothing), after (``trial`` |
    ``block`` | ``set`` | ``session``), set_index, block_index,
    schedule_index and trial_id (the completed trial it followed; NULL for
    ``session``, schedule_index and trial_id the set's or block's last
    trial otherwise), method and method_label (the mode it is about; NULL
    for ``set`` and ``session``), kind (``scale`` | ``ranking``), scale
    (``interval``: analysed by rm-ANOVA, ``ordinal``: by Friedman's test),
    score (the instrument's score, e.g. raw TLX 0-100, SUS 0-100; NULL when
    it has none), source (``browser`` | ``terminal`` | ``simulated``: a
    simulated participant's answers come from a placeholder model),
    protocol_hash, submitted_at. Read-only once written (triggers).
``response_items``
    response_id, item (PK together), value, method. A scale: one row per
    item (its id). A ranking: one row per mode, item its label, value its
    rank (1 most preferred), method the method behind the label.
``stations``
    name (PK: the station's name, ``study run --station``), host, pid,
    participant, state (`STATION_STATES`), trial_id, schedule_index,
    schedule_length, method_label, environment, rate_hz (the running trial's
    control rate over the last second), detail, started_at, updated_at.
    Operational state, overwritten as the session goes; not study data.

Samples and events of an attempt are written together with its final
status in one transaction (`study.record.database.write_attempt`); aborted
attempts keep the samples they had buffered, a process killed mid-trial
leaves its attempt ``running`` with no samples, and
`study.record.database.recover_running` turns it into ``aborted``.

Content hash (``trials.content_hash``, `trial_content_hash`): SHA-256 hex
over a sequence of parts, each fed as ``<label>:<byte length>\n`` and then
its bytes: ``format`` (`CONTENT_HASH_FORMAT`), ``trial`` (canonical JSON of
``[[column, value], ...]``, every trials column but content_hash, in table
order), one part per `SAMPLE_COLUMNS` column, named after it (its values
in step order: a Float column as IEEE-754 binary64 little-endian, NULL and
NaN as the one quiet NaN 0x7ff8000000000000; any other column as the
canonical JSON list of its values), and ``events`` (canonical JSON of the
sorted ``[t_s, kind, detail]`` triples). Canonical JSON: no spaces, ASCII,
NULL and NaN null, booleans true/false, integers, floats as Python's
shortest repr, times ``YYYY-MM-DDTHH:MM:SS.ffffff`` (naive UTC), text as it
is; -0.0 is 0.0 everywhere. The same content gives the same hash on SQLite
and PostgreSQL, from Python's values, the driver's or pandas'.

The columns of ``samples`` and ``events`` are declared once,
`SAMPLE_COLUMNS` and `EVENT_COLUMNS`; the ORM tables, the recorder's row
order (`study.record.recorder`), the export's Parquet schema
(`study.record.export`) and the analysis's test databases
(`analysis.synthetic`) are derived from them. This module imports only
SQLAlchemy, so the analysis can read the schema without the simulator.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import sys
from array import array
from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import (
    Boolean,
    CheckConstraint,
    Column,
    Connection,
    DateTime,
    Engine,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Table,
    Text,
    UniqueConstraint,
    bindparam,
    func,
    inspect,
    select,
    text,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column
from sqlalchemy.types import TypeEngine

#: Bump on any change of tables or columns; `open_engine` refuses other versions.
#: 2: trials gained device, simulated_input, screen_px, window_px and the loop's timing.
#: 3: trials gained content_hash and rescue_path, environments protocol_hash; triggers guard
#: completed trials, their samples and events against UPDATE and DELETE.
#: 4: responses and response_items (questionnaires), stations (the live dashboard).
SCHEMA_VERSION = 4

#: ``P`` + 2-3 digits for a person, ``S`` + 2-3 digits for a simulated participant.
PARTICIPANT_CODE_PATTERN = r"^[PS]\d{2,3}$"

TRIAL_STATUSES = ("planned", "running", "completed", "aborted")
OUTCOMES = ("success", "timeout")
PHASES = ("pick", "place")
EVENT_KINDS = (
    "first_input",
    "grasp",
    "release",
    "pause",
    "resume",
    "disconnect",
    "reconnect",
    "abort",
    "note",
)


#: after which part of a session a questionnaire was asked (`study.config.questionnaires`)
QUESTIONNAIRE_AFTER = ("trial", "block", "set", "session")
#: who answered: a person in the browser or at the terminal, or a simulated participant
RESPONSE_SOURCES = ("browser", "terminal", "simulated")
#: what a station is doing (``stations.state``)
STATION_STATES = ("idle", "trial", "questionnaire", "finished", "stopped")


def _in(column: str, values: Sequence[str]) -> str:
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


def utcnow() -> dt.datetime:
    """The current UTC time, naive (SQLite keeps no time zone; every time here is UTC)."""
    return dt.datetime.now(dt.UTC).replace(tzinfo=None)


class Base(DeclarativeBase):
    pass


class Meta(Base):
    __tablename__ = "meta"

    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(Text)


class Study(Base):
    __tablename__ = "studies"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(64))
    title: Mapped[str] = mapped_column(Text, default="")
    protocol_hash: Mapped[str] = mapped_column(String(64))
    seed: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)


class ProtocolRecord(Base):
    __tablename__ = "protocols"

    hash: Mapped[str] = mapped_column(String(64), primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id"))
    name: Mapped[str] = mapped_column(String(64))
    version: Mapped[str] = mapped_column(String(32))
    source_path: Mapped[str] = mapped_column(Text)
    toml_text: Mapped[str] = mapped_column(Text)
    canonical_json: Mapped[str] = mapped_column(Text)
    added_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)


class EnvironmentRecord(Base):
    __tablename__ = "environments"
    __table_args__ = (UniqueConstraint("study_id", "protocol_hash", "name"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id"))
    #: the protocol version of these environments; NULL: the study's initial protocol
    protocol_hash: Mapped[str | None] = mapped_column(ForeignKey("protocols.hash"))
    name: Mapped[str] = mapped_column(String(64))
    spec: Mapped[str] = mapped_column(Text)


class Participant(Base):
    __tablename__ = "participants"
    __table_args__ = (UniqueConstraint("study_id", "code"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id"))
    code: Mapped[str] = mapped_column(String(8))
    simulated: Mapped[bool] = mapped_column(Boolean, default=False)
    protocol_hash: Mapped[str] = mapped_column(ForeignKey("protocols.hash"))
    method_row: Mapped[int] = mapped_column(Integer)
    environment_row: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)


class Trial(Base):
    __tablename__ = "trials"
    __table_args__ = (
        UniqueConstraint("participant_id", "schedule_index", "attempt"),
        CheckConstraint(_in("status", TRIAL_STATUSES), name="trial_status"),
        CheckConstraint(f"outcome IS NULL OR {_in('outcome', OUTCOMES)}", name="trial_outcome"),
        CheckConstraint("attempt >= 1", name="trial_attempt"),
        # At most one live (not aborted) attempt per scheduled trial.
        Index(
            "uq_trials_live_attempt",
            "participant_id",
            "schedule_index",
            unique=True,
            sqlite_where=text("status != 'aborted'"),
            postgresql_where=text("status != 'aborted'"),
        ),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id"), index=True)
    schedule_index: Mapped[int] = mapped_column(Integer)
    set_index: Mapped[int] = mapped_column(Integer)
    episode_index: Mapped[int] = mapped_column(Integer)
    block_index: Mapped[int] = mapped_column(Integer)
    method: Mapped[str] = mapped_column(String(8))
    method_label: Mapped[str] = mapped_column(String(64))
    environment: Mapped[str] = mapped_column(String(64))
    practice: Mapped[bool] = mapped_column(Boolean)
    attempt: Mapped[int] = mapped_column(Integer, default=1)
    status: Mapped[str] = mapped_column(String(16), default="planned")
    reason: Mapped[str | None] = mapped_column(Text)
    outcome: Mapped[str | None] = mapped_column(String(16))
    success: Mapped[bool | None] = mapped_column(Boolean)
    started_at: Mapped[dt.datetime | None] = mapped_column(DateTime)
    ended_at: Mapped[dt.datetime | None] = mapped_column(DateTime)
    duration_s: Mapped[float | None] = mapped_column(Float)
    n_samples: Mapped[int | None] = mapped_column(Integer)
    timeout_s: Mapped[float | None] = mapped_column(Float)
    control_rate_hz: Mapped[float | None] = mapped_column(Float)
    controller_seed: Mapped[int] = mapped_column(Integer)
    runner: Mapped[str | None] = mapped_column(String(64))
    protocol_hash: Mapped[str | None] = mapped_column(ForeignKey("protocols.hash"))
    host: Mapped[str | None] = mapped_column(String(255))
    pid: Mapped[int | None] = mapped_column(Integer)
    device: Mapped[str | None] = mapped_column(String(128))
    simulated_input: Mapped[bool | None] = mapped_column(Boolean)
    screen_px: Mapped[str | None] = mapped_column(String(32))
    window_px: Mapped[str | None] = mapped_column(String(32))
    achieved_rate_hz: Mapped[float | None] = mapped_column(Float)
    min_rate_hz: Mapped[float | None] = mapped_column(Float)
    overruns: Mapped[int | None] = mapped_column(Integer)
    content_hash: Mapped[str | None] = mapped_column(String(64))
    rescue_path: Mapped[str | None] = mapped_column(Text)


@dataclass(frozen=True)
class ColumnSpec:
    """One column of ``samples`` or ``events``: its name, SQL type, nullability and meaning."""

    name: str
    type: TypeEngine[Any]
    nullable: bool
    doc: str
    primary_key: bool = False
    foreign_key: str | None = None
    index: bool = False

    def column(self) -> Column[Any]:
        """The SQLAlchemy column this declares."""
        args: list[Any] = [ForeignKey(self.foreign_key)] if self.foreign_key else []
        return Column(
            self.name,
            self.type,
            *args,
            primary_key=self.primary_key,
            nullable=self.nullable,
            index=self.index,
        )


def _f(name: str, doc: str, nullable: bool = False) -> ColumnSpec:
    return ColumnSpec(name, Float(), nullable, doc)


#: Every column of ``samples``, in table order: the order of a buffered sample row.
SAMPLE_COLUMNS: tuple[ColumnSpec, ...] = (
    ColumnSpec("trial_id", Integer(), False, "the attempt", True, "trials.id"),
    ColumnSpec("step", Integer(), False, "control step, 0-based", True),
    _f("t_s", "trial time since the attempt started (s)"),
    ColumnSpec("phase", String(8), False, "pick or place"),
    _f("x_m", "reached gripper x (m, table frame)"),
    _f("y_m", "reached gripper y (m, table frame)"),
    _f("yaw_rad", "reached gripper yaw (rad)"),
    _f("user_vx", "raw user command, x (m/s)"),
    _f("user_vy", "raw user command, y (m/s)"),
    _f("user_wz", "raw user command, yaw rate (rad/s)"),
    _f("cmd_vx", "executed command, x (m/s)"),
    _f("cmd_vy", "executed command, y (m/s)"),
    _f("cmd_wz", "executed command, yaw rate (rad/s)"),
    _f("robot_vx", "robot policy's unit velocity, x; NULL without a policy", True),
    _f("robot_vy", "robot policy's unit velocity, y; NULL without a policy", True),
    _f("robot_rot_cos", "robot policy's rotation target, cos; NULL without a policy", True),
    _f("robot_rot_sin", "robot policy's rotation target, sin; NULL without a policy", True),
    _f("alpha", "LB's blending weight, 0 otherwise"),
    _f("f_inv_xx", "planar F^-1, xx (identity where the method does not assist)"),
    _f("f_inv_xy", "planar F^-1, xy"),
    _f("f_inv_yy", "planar F^-1, yy"),
    ColumnSpec("beliefs", Text(), False, "JSON list of the goal beliefs of the phase"),
    ColumnSpec("extras", Text(), True, "JSON object of other controller internals, or NULL"),
    ColumnSpec("grasped", Boolean(), False, "an object is in the gripper"),
    _f("obstacle_distance_m", "gripper centre to the obstacle surface (m)"),
    _f("loop_period_s", "measured wall time since the previous step (s); NULL at step 0", True),
)

#: Every column of ``events``, in table order.
EVENT_COLUMNS: tuple[ColumnSpec, ...] = (
    ColumnSpec("id", Integer(), False, "row id", True),
    ColumnSpec("trial_id", Integer(), False, "the attempt", False, "trials.id", True),
    _f("t_s", "trial time of the event (s)"),
    ColumnSpec("kind", String(16), False, "one of EVENT_KINDS"),
    ColumnSpec("detail", Text(), False, "free text (JSON for grasp and release)"),
)

#: The sample columns' names in table order.
SAMPLE_COLUMN_NAMES: tuple[str, ...] = tuple(c.name for c in SAMPLE_COLUMNS)
#: The event columns' names in table order.
EVENT_COLUMN_NAMES: tuple[str, ...] = tuple(c.name for c in EVENT_COLUMNS)


samples_table = Table(
    "samples",
    Base.metadata,
    *(c.column() for c in SAMPLE_COLUMNS),
    CheckConstraint(_in("phase", PHASES), name="sample_phase"),
)
events_table = Table(
    "events",
    Base.metadata,
    *(c.column() for c in EVENT_COLUMNS),
    CheckConstraint(_in("kind", EVENT_KINDS), name="event_kind"),
)


class Response(Base):
    """One questionnaire answered, once per occasion (the module docstring's ``responses``)."""

    __tablename__ = "responses"
    __table_args__ = (
        UniqueConstraint("participant_id", "instrument", "occasion", name="response_once"),
        CheckConstraint(_in("after", QUESTIONNAIRE_AFTER), name="response_after"),
        CheckConstraint(_in("kind", ("scale", "ranking")), name="response_kind"),
        CheckConstraint(_in("scale", ("interval", "ordinal")), name="response_scale"),
        CheckConstraint(_in("source", RESPONSE_SOURCES), name="response_source"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id"), index=True)
    instrument: Mapped[str] = mapped_column(String(32))
    occasion: Mapped[str] = mapped_column(String(64))
    after: Mapped[str] = mapped_column(String(8))
    set_index: Mapped[int | None] = mapped_column(Integer)
    block_index: Mapped[int | None] = mapped_column(Integer)
    schedule_index: Mapped[int | None] = mapped_column(Integer)
    trial_id: Mapped[int | None] = mapped_column(ForeignKey("trials.id"))
    method: Mapped[str | None] = mapped_column(String(8))
    method_label: Mapped[str | None] = mapped_column(String(64))
    kind: Mapped[str] = mapped_column(String(8))
    scale: Mapped[str] = mapped_column(String(8))
    score: Mapped[float | None] = mapped_column(Float)
    source: Mapped[str] = mapped_column(String(16))
    protocol_hash: Mapped[str] = mapped_column(ForeignKey("protocols.hash"))
    submitted_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)


class ResponseItem(Base):
    """One item's value of a response; for a ranking one row per mode, its rank the value."""

    __tablename__ = "response_items"

    response_id: Mapped[int] = mapped_column(ForeignKey("responses.id"), primary_key=True)
    item: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[float] = mapped_column(Float)
    method: Mapped[str | None] = mapped_column(String(8))


class StationState(Base):
    """What a station is doing now, as its session last said (the live dashboard's source)."""

    __tablename__ = "stations"

    name: Mapped[str] = mapped_column(String(64), primary_key=True)
    host: Mapped[str] = mapped_column(String(255))
    pid: Mapped[int] = mapped_column(Integer)
    participant: Mapped[str | None] = mapped_column(String(8))
    state: Mapped[str] = mapped_column(String(16))
    trial_id: Mapped[int | None] = mapped_column(Integer)
    schedule_index: Mapped[int | None] = mapped_column(Integer)
    schedule_length: Mapped[int | None] = mapped_column(Integer)
    method_label: Mapped[str | None] = mapped_column(String(64))
    environment: Mapped[str | None] = mapped_column(String(64))
    rate_hz: Mapped[float | None] = mapped_column(Float)
    detail: Mapped[str] = mapped_column(Text, default="")
    started_at: Mapped[dt.datetime | None] = mapped_column(DateTime)
    updated_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)


class Sample(Base):
    """One control step of an attempt (`SAMPLE_COLUMNS`)."""

    __table__ = samples_table


class Event(Base):
    """An event of an attempt (`EVENT_COLUMNS`)."""

    __table__ = events_table


# --------------------------------------------------------------------------- tamper evidence

_FINAL = "('completed', 'aborted')"

# The import of a rescue file (`study.record.rescue`): an aborted attempt that holds a
# rescue_path becomes completed, with its identity kept and a content hash set.
_SQLITE_RESCUE_IMPORT = (
    "OLD.status = 'aborted' AND OLD.rescue_path IS NOT NULL AND NEW.status = 'completed'"
    " AND NEW.rescue_path IS OLD.rescue_path AND NEW.content_hash IS NOT NULL"
    " AND NEW.id = OLD.id AND NEW.participant_id = OLD.participant_id"
    " AND NEW.schedule_index = OLD.schedule_index AND NEW.attempt = OLD.attempt"
)


def _sqlite_child_triggers(table: str) -> tuple[str, ...]:
    final = f"(SELECT status FROM trials WHERE id = {{}}.trial_id) IN {_FINAL}"
    closed = (
        "EXISTS (SELECT 1 FROM trials WHERE id = NEW.trial_id AND (status = 'completed'"
        " OR (status = 'aborted' AND rescue_path IS NULL)))"
    )
    return (
        f"""CREATE TRIGGER {table}_of_final_trials_are_read_only
BEFORE UPDATE ON {table}
WHEN {final.format("OLD")} OR {final.format("NEW")}
BEGIN
    SELECT RAISE(ABORT, 'the {table} of completed and aborted trials are read-only');
END""",
        f"""CREATE TRIGGER {table}_of_final_trials_are_kept
BEFORE DELETE ON {table}
WHEN {final.format("OLD")}
BEGIN
    SELECT RAISE(ABORT, 'the {table} of completed and aborted trials cannot be deleted');
END""",
        f"""CREATE TRIGGER {table}_of_final_trials_are_closed
BEFORE INSERT ON {table}
WHEN {closed}
BEGIN
    SELECT RAISE(ABORT, 'completed and aborted trials are read-only: they take no new {table}');
END""",
    )


#: The triggers of a SQLite study database (`create_triggers`), by name.
SQLITE_TRIGGERS: dict[str, str] = {
    "trials_final_rows_are_read_only": f"""CREATE TRIGGER trials_final_rows_are_read_only
BEFORE UPDATE ON trials
WHEN OLD.status IN {_FINAL} AND NOT ({_SQLITE_RESCUE_IMPORT})
BEGIN
    SELECT RAISE(ABORT, 'completed and aborted trials are read-only');
END""",
    "trials_final_rows_are_kept": f"""CREATE TRIGGER trials_final_rows_are_kept
BEFORE DELETE ON trials
WHEN OLD.status IN {_FINAL}
BEGIN
    SELECT RAISE(ABORT, 'completed and aborted trials are read-only: they cannot be deleted');
END""",
}
for _table in ("samples", "events"):
    for _sql in _sqlite_child_triggers(_table):
        SQLITE_TRIGGERS[_sql.split()[2]] = _sql
for _table in ("responses", "response_items"):
    for _op, _what in (("UPDATE", "read-only"), ("DELETE", "kept")):
        SQLITE_TRIGGERS[f"{_table}_are_{_what.replace('-', '_')}"] = f"""CREATE TRIGGER
    {_table}_are_{_what.replace("-", "_")}
BEFORE {_op} ON {_table}
BEGIN
    SELECT RAISE(ABORT, 'questionnaire answers are {_what}: they cannot be changed');
END"""

# (``%%`` is ``%`` for the driver: psycopg reads the text as a parameterised statement.)
_PG_FUNCTIONS = (
    """CREATE OR REPLACE FUNCTION ngsc_refuse() RETURNS trigger AS $$
BEGIN
    RAISE EXCEPTION '%%', TG_ARGV[0];
END
$$ LANGUAGE plpgsql""",
    f"""CREATE OR REPLACE FUNCTION ngsc_rows_of_final_trials() RETURNS trigger AS $$
DECLARE
    parent text;
    rescue text;
BEGIN
    IF TG_OP IN ('UPDATE', 'DELETE') THEN
        SELECT status INTO parent FROM trials WHERE id = OLD.trial_id;
        IF parent IN {_FINAL} THEN
            RAISE EXCEPTION 'the %% of completed and aborted trials are read-only', TG_TABLE_NAME;
        END IF;
    END IF;
    IF TG_OP = 'UPDATE' THEN
        SELECT status INTO parent FROM trials WHERE id = NEW.trial_id;
        IF parent IN {_FINAL} THEN
            RAISE EXCEPTION 'the %% of completed and aborted trials are read-only', TG_TABLE_NAME;
        END IF;
    END IF;
    IF TG_OP = 'INSERT' THEN
        SELECT status, rescue_path INTO parent, rescue FROM trials WHERE id = NEW.trial_id;
        IF parent = 'completed' OR (parent = 'aborted' AND rescue IS NULL) THEN
            RAISE EXCEPTION
                'completed and aborted trials are read-only: they take no new %%', TG_TABLE_NAME;
        END IF;
    END IF;
    IF TG_OP = 'DELETE' THEN
        RETURN OLD;
    END IF;
    RETURN NEW;
END
$$ LANGUAGE plpgsql""",
)

#: The triggers of a PostgreSQL study database (`create_triggers`), by name; each is on one
#: table, and the two functions they call come first.
POSTGRESQL_TRIGGERS: dict[str, str] = {
    "trials_final_rows_are_read_only": f"""CREATE TRIGGER trials_final_rows_are_read_only
BEFORE UPDATE ON trials FOR EACH ROW
WHEN (OLD.status IN {_FINAL} AND NOT (
    {_SQLITE_RESCUE_IMPORT.replace("IS OLD.rescue_path", "IS NOT DISTINCT FROM OLD.rescue_path")}))
EXECUTE FUNCTION ngsc_refuse('completed and aborted trials are read-only')""",
    "trials_final_rows_are_kept": f"""CREATE TRIGGER trials_final_rows_are_kept
BEFORE DELETE ON trials FOR EACH ROW
WHEN (OLD.status IN {_FINAL})
EXECUTE FUNCTION ngsc_refuse(
    'completed and aborted trials are read-only: they cannot be deleted')""",
    **{
        f"{table}_of_final_trials_are_read_only": f"""CREATE TRIGGER
    {table}_of_final_trials_are_read_only
BEFORE INSERT OR UPDATE OR DELETE ON {table} FOR EACH ROW
EXECUTE FUNCTION ngsc_rows_of_final_trials()"""
        for table in ("samples", "events")
    },
    **{
        f"{table}_are_not_truncated": f"""CREATE TRIGGER {table}_are_not_truncated
BEFORE TRUNCATE ON {table} FOR EACH STATEMENT
EXECUTE FUNCTION ngsc_refuse('the study''s {table} cannot be truncated')"""
        for table in ("trials", "samples", "events", "responses", "response_items")
    },
    **{
        f"{table}_are_read_only": f"""CREATE TRIGGER {table}_are_read_only
BEFORE UPDATE OR DELETE ON {table} FOR EACH ROW
EXECUTE FUNCTION ngsc_refuse('questionnaire answers are read-only: they cannot be changed')"""
        for table in ("responses", "response_items")
    },
}


def create_triggers(conn: Connection) -> None:
    """Create the tamper-evidence triggers (`SQLITE_TRIGGERS` or `POSTGRESQL_TRIGGERS`).

    Nothing on other databases. Run after the tables exist (and after any
    bulk load of completed trials: the triggers refuse samples added to them).
    """
    if conn.dialect.name == "sqlite":
        for sql in SQLITE_TRIGGERS.values():
            conn.exec_driver_sql(sql)
    elif conn.dialect.name == "postgresql":
        for sql in (*_PG_FUNCTIONS, *POSTGRESQL_TRIGGERS.values()):
            conn.exec_driver_sql(sql)


def _is_missing(v: Any) -> bool:
    return v is None or v != v  # NULL, NaN (and pandas' NaT)


def _c_float(v: Any) -> float | None:
    return None if _is_missing(v) else float(v) + 0.0  # -0.0 + 0.0 is 0.0


def _c_int(v: Any) -> int | None:
    return None if _is_missing(v) else int(v)


def _c_bool(v: Any) -> bool | None:
    return None if _is_missing(v) else bool(v)


def _c_text(v: Any) -> str | None:
    return None if _is_missing(v) else str(v)


def _c_time(v: Any) -> str | None:
    if _is_missing(v):
        return None
    if isinstance(v, str):  # SQLite's raw text
        v = dt.datetime.fromisoformat(v)
    if v.tzinfo is not None:
        v = v.astimezone(dt.UTC).replace(tzinfo=None)
    return str(v.strftime("%Y-%m-%dT%H:%M:%S.%f"))


def _canonical(column: Any) -> Callable[[Any], Any]:
    t = column.type
    if isinstance(t, Boolean):
        return _c_bool
    if isinstance(t, Integer):
        return _c_int
    if isinstance(t, Float):
        return _c_float
    if isinstance(t, DateTime):
        return _c_time
    return _c_text


#: Version tag of the content hash's serialisation (module docstring).
CONTENT_HASH_FORMAT = "ngsc-study trial content 1"
_NAN = float("nan")  # the quiet NaN 0x7ff8000000000000: NULL and NaN of a Float column

_TRIAL_HASHED: tuple[tuple[str, Callable[[Any], Any]], ...] = tuple(
    (c.name, _canonical(c)) for c in Trial.__table__.c if c.name != "content_hash"
)
_SAMPLE_CANON: tuple[Callable[[Any], Any], ...] = tuple(_canonical(c) for c in samples_table.c)
_STEP = SAMPLE_COLUMN_NAMES.index("step")


def trial_content_hash(
    trial: Mapping[Any, Any],
    samples: Iterable[Sequence[Any]],
    events: Iterable[Mapping[Any, Any]],
) -> str:
    """The content hash of one attempt (module docstring): SHA-256 hex.

    ``trial`` maps every ``trials`` column but content_hash to its value;
    ``samples`` are rows in `SAMPLE_COLUMNS` order (any order of steps);
    ``events`` map ``t_s``, ``kind`` and ``detail``. Values may be Python's,
    the database driver's (SQLite's 0/1 and time text) or pandas' (NaN for
    NULL): each is made canonical for its column's type first.
    """
    digest = hashlib.sha256()

    def part(label: str, data: bytes) -> None:
        digest.update(f"{label}:{len(data)}\n".encode("ascii"))
        digest.update(data)

    part("format", CONTENT_HASH_FORMAT.encode("ascii"))
    part("trial", _json([[name, canon(trial[name])] for name, canon in _TRIAL_HASHED]))
    rows = sorted(samples, key=lambda r: int(r[_STEP]))
    columns = list(zip(*rows, strict=True)) if rows else [()] * len(SAMPLE_COLUMN_NAMES)
    if len(columns) != len(SAMPLE_COLUMN_NAMES):
        raise ValueError(f"sample rows need {len(SAMPLE_COLUMN_NAMES)} values")
    for name, canon, values in zip(SAMPLE_COLUMN_NAMES, _SAMPLE_CANON, columns, strict=True):
        # Whole columns at once, Python's own types passing as they are: a trial's 50,000
        # values take a few milliseconds. Floats, the bulk, go as binary, not as text.
        if canon is _c_float:
            floats = array(
                "d", [v + 0.0 if type(v) is float and v == v else _nan(v) for v in values]
            )
            if sys.byteorder != "little":
                floats.byteswap()
            part(name, floats.tobytes())
        else:
            kind = _EXACT.get(canon)
            part(name, _json([v if type(v) is kind else canon(v) for v in values]))
    triples = sorted([_c_float(e["t_s"]), str(e["kind"]), str(e["detail"])] for e in events)
    part("events", _json(triples))
    return digest.hexdigest()


def _nan(v: Any) -> float:
    """A Float column's value that is not a plain float: NULL and NaN the one NaN, else a float."""
    return _NAN if _is_missing(v) else float(v) + 0.0


#: the canonical Python type of each canonicaliser's output: values of it pass as they are
_EXACT: dict[Callable[[Any], Any], type] = {_c_int: int, _c_bool: bool, _c_text: str}


def _json(value: Any) -> bytes:
    return json.dumps(value, separators=(",", ":"), ensure_ascii=True).encode("ascii")


def _driver_query(conn: Connection, stmt: Any) -> Callable[[int], list[Any]]:
    """``stmt`` (one bind parameter ``trial_id``) as a function of the id: the driver's rows.

    Straight through the DBAPI cursor: no SQLAlchemy row or type processing
    for a trial's 1,800 samples (the canonical values do not need it).
    """
    compiled = stmt.compile(dialect=conn.dialect)
    sql = str(compiled)
    dbapi = conn.connection.dbapi_connection
    assert dbapi is not None

    def run(trial_id: int) -> list[Any]:
        params: Any = (trial_id,) if compiled.positional else {"trial_id": trial_id}
        cursor = dbapi.cursor()
        try:
            cursor.execute(sql, params)
            return list(cursor.fetchall())
        finally:
            cursor.close()

    return run


def _samples_query(conn: Connection) -> Callable[[int], list[Any]]:
    return _driver_query(
        conn,
        select(samples_table)
        .where(samples_table.c.trial_id == bindparam("trial_id"))
        .order_by(samples_table.c.step),
    )


def stored_content_hash(
    conn: Connection, trial_id: int, *, _samples: Callable[[int], list[Any]] | None = None
) -> tuple[str, int]:
    """`trial_content_hash` of a trial as the database holds it, and its number of samples."""
    trial = conn.execute(select(Trial.__table__).where(Trial.id == trial_id)).mappings().one()
    samples = (_samples or _samples_query(conn))(trial_id)
    events = (
        conn.execute(
            select(events_table.c.t_s, events_table.c.kind, events_table.c.detail).where(
                events_table.c.trial_id == trial_id
            )
        )
        .mappings()
        .all()
    )
    return trial_content_hash(trial, samples, events), len(samples)


@dataclass(frozen=True)
class IntegrityProblem:
    """One problem `integrity_check` found; ``str()`` is its one line (``kind: message``).

    ``kind``: ``missing`` (trials, attempts or samples that are gone),
    ``changed`` (a content hash that does not match, or was cleared),
    ``orphaned`` (samples or events without their trial, or of a trial not
    run), ``unprotected`` (a trigger is missing), ``schema`` (not a database
    of `SCHEMA_VERSION`: nothing else was checked).
    """

    kind: str
    message: str
    trial_id: int | None = None

    def __str__(self) -> str:
        return f"{self.kind}: {self.message}"


@dataclass(frozen=True)
class IntegrityCheck:
    """What `integrity_check` found: how many completed trials it recomputed, and the problems."""

    trials_checked: int
    problems: tuple[IntegrityProblem, ...]

    @property
    def ok(self) -> bool:
        return not self.problems


def _triggers(conn: Connection) -> tuple[set[str], dict[str, str]] | None:
    if conn.dialect.name == "sqlite":
        rows = conn.exec_driver_sql("SELECT name FROM sqlite_master WHERE type = 'trigger'")
        return {r[0] for r in rows}, SQLITE_TRIGGERS
    if conn.dialect.name == "postgresql":
        rows = conn.exec_driver_sql("SELECT tgname FROM pg_trigger WHERE NOT tgisinternal")
        return {r[0] for r in rows}, POSTGRESQL_TRIGGERS
    return None


def integrity_check(db: Connection | Engine) -> IntegrityCheck:
    """Recompute every completed trial's content hash and look for missing and orphaned rows.

    Reads only (one completed trial at a time, so a station writing
    meanwhile waits for no long read). Finds: completed trials whose hash
    differs from the one stored at completion or was cleared, whose samples
    are fewer than ``n_samples`` (missing) or more (changed); scheduled
    trials or attempts that are gone (a gap in a participant's
    schedule_index 1..n or in a trial's attempts 1..k, or no attempt that is
    not aborted); samples and events whose trial is missing, planned or
    running (orphaned); missing triggers (unprotected). On a database of
    another schema version it returns one ``schema`` problem.
    """
    if isinstance(db, Engine):
        with db.connect() as conn:
            return integrity_check(conn)
    conn = db
    tables = set(inspect(conn).get_table_names())
    version = None
    if "meta" in tables:
        version = conn.execute(select(Meta.value).where(Meta.key == "schema_version")).scalar()
    if version != str(SCHEMA_VERSION) or not set(Base.metadata.tables) <= tables:
        found = "no schema version" if version is None else f"schema version {version}"
        return IntegrityCheck(
            0,
            (
                IntegrityProblem(
                    "schema",
                    f"the database has {found}; content hashes are checked in schema version"
                    f" {SCHEMA_VERSION} databases only",
                ),
            ),
        )
    problems: list[IntegrityProblem] = []
    triggers = _triggers(conn)
    if triggers is not None:
        present, expected = triggers
        for name in expected:
            if name not in present:
                problems.append(
                    IntegrityProblem(
                        "unprotected",
                        f"trigger {name} is missing: completed trials can be changed unnoticed"
                        " until the next check",
                    )
                )
    codes = dict(conn.execute(select(Participant.id, Participant.code)).all())
    trials = conn.execute(
        select(
            Trial.id,
            Trial.participant_id,
            Trial.schedule_index,
            Trial.attempt,
            Trial.status,
            Trial.n_samples,
            Trial.content_hash,
        ).order_by(Trial.participant_id, Trial.schedule_index, Trial.attempt)
    ).all()

    def label(t: Any) -> str:
        code = codes.get(t.participant_id, f"participant id {t.participant_id}")
        return f"trial {t.id} ({code} #{t.schedule_index} attempt {t.attempt})"

    schedule: dict[int, dict[int, list[Any]]] = defaultdict(lambda: defaultdict(list))
    for t in trials:
        schedule[t.participant_id][t.schedule_index].append(t)
    for pid, code in sorted(codes.items(), key=lambda item: item[1]):
        indices = schedule.get(pid, {})
        if not indices:
            problems.append(IntegrityProblem("missing", f"participant {code} has no trials"))
            continue
        gone = sorted(set(range(1, max(indices) + 1)) - set(indices))
        if gone:
            shown = ", ".join(f"#{i}" for i in gone[:10]) + (" ..." if len(gone) > 10 else "")
            problems.append(
                IntegrityProblem(
                    "missing", f"{code}: scheduled trial(s) {shown} have no row (deleted?)"
                )
            )
        for index, attempts in sorted(indices.items()):
            numbers = [t.attempt for t in attempts]
            if numbers != list(range(1, len(numbers) + 1)):
                problems.append(
                    IntegrityProblem(
                        "missing",
                        f"{code} #{index}: attempts {numbers} are not 1..{max(numbers)}"
                        " (an attempt was deleted?)",
                    )
                )
            if all(t.status == "aborted" for t in attempts):
                problems.append(
                    IntegrityProblem(
                        "missing",
                        f"{code} #{index}: every attempt is aborted and none is planned"
                        " (the live attempt was deleted?)",
                    )
                )
    checked = 0
    read_samples = _samples_query(conn)
    for t in trials:
        if t.status != "completed":
            continue
        checked += 1
        recomputed, count = stored_content_hash(conn, t.id, _samples=read_samples)
        if t.n_samples is not None and count < t.n_samples:
            problems.append(
                IntegrityProblem(
                    "missing", f"{label(t)}: {count} of its {t.n_samples} samples are stored", t.id
                )
            )
        elif t.n_samples is not None and count > t.n_samples:
            problems.append(
                IntegrityProblem(
                    "changed",
                    f"{label(t)}: {count} samples are stored, {t.n_samples} were recorded",
                    t.id,
                )
            )
        elif t.content_hash is None:
            problems.append(
                IntegrityProblem("changed", f"{label(t)}: completed, but has no content hash", t.id)
            )
        elif recomputed != t.content_hash:
            problems.append(
                IntegrityProblem(
                    "changed",
                    f"{label(t)}: its content (fields, samples or events) differs from what was"
                    " stored at completion (content hash mismatch)",
                    t.id,
                )
            )
    status_of = {t.id: t.status for t in trials}
    for table in (samples_table, events_table):
        counts = conn.execute(
            select(table.c.trial_id, func.count()).group_by(table.c.trial_id)
        ).all()
        for trial_id, n in counts:
            status = status_of.get(trial_id)
            if status in ("completed", "aborted"):
                continue
            where = "which is not in trials" if status is None else f"which is {status}"
            problems.append(
                IntegrityProblem(
                    "orphaned", f"{n} {table.name} of trial {trial_id}, {where}", trial_id
                )
            )
    return IntegrityCheck(checked, tuple(problems))

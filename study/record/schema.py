"""The study database's schema: every table, and one declaration of the sample and event columns.

A SQLite file by default (``study.db``; WAL journal, foreign keys on,
``synchronous=FULL`` so a committed trial survives a crash of the process or
of the machine); any SQLAlchemy URL works (``--db`` or ``STUDY_DB``), a plain
path means a SQLite file. `SCHEMA_VERSION` is stored in ``meta`` and checked
by `open_engine`: a database of another version is refused, never migrated
silently.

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
    id, study_id, name ("E1".."E4", "practice"), spec (JSON text)::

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
    protocol's); NULL where the loop is not paced in real time.

    Invariants: an aborted attempt is followed by a new ``planned`` row for
    the same schedule_index with attempt + 1, so a finished study has every
    scheduled trial exactly once as ``completed``, the aborted attempts
    beside it. At most one row per (participant_id, schedule_index) is not
    aborted (unique index). On SQLite and PostgreSQL a trigger refuses any
    update of a completed or aborted row. Analyse ``status = 'completed' AND NOT practice``.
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

Samples and events of an attempt are written together with its final
status in one transaction (`study.record.database.write_attempt`); aborted
attempts keep the samples they had buffered, a process killed mid-trial
leaves its attempt ``running`` with no samples, and
`study.record.database.recover_running` turns it into ``aborted``.

The columns of ``samples`` and ``events`` are declared once,
`SAMPLE_COLUMNS` and `EVENT_COLUMNS`; the ORM tables, the recorder's row
order (`study.record.recorder`), the export's Parquet schema
(`study.record.export`) and the analysis's test databases
(`analysis.synthetic`) are derived from them. This module imports only
SQLAlchemy, so the analysis can read the schema without the simulator.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import (
    Boolean,
    CheckConstraint,
    Column,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Table,
    Text,
    UniqueConstraint,
    text,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column
from sqlalchemy.types import TypeEngine

#: Bump on any change of tables or columns; `open_engine` refuses other versions.
#: 2: trials gained device, simulated_input, screen_px, window_px and the loop's timing.
SCHEMA_VERSION = 2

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
    __table_args__ = (UniqueConstraint("study_id", "name"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id"))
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


class Sample(Base):
    """One control step of an attempt (`SAMPLE_COLUMNS`)."""

    __table__ = samples_table


class Event(Base):
    """An event of an attempt (`EVENT_COLUMNS`)."""

    __table__ = events_table

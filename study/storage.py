"""The study database: SQLAlchemy 2 models, opening, schema check, trial writes.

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
    squares, see `study.schedule`), created_at.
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
    under), host, pid (the process that ran it).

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
    since the previous step; NULL at step 0).
``events``
    id, trial_id, t_s, kind (one of `EVENT_KINDS`), detail (free text).

Samples and events of an attempt are written together with its final
status in one transaction (`write_attempt`); aborted attempts keep the
samples they had buffered, a process killed mid-trial leaves its attempt
``running`` with no samples, and `recover_running` turns it into
``aborted``.
"""

from __future__ import annotations

import datetime as dt
import os
import socket
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from sqlalchemy import (
    Boolean,
    CheckConstraint,
    DateTime,
    Engine,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
    create_engine,
    event,
    insert,
    inspect,
    select,
    text,
    update,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column

from study.errors import SchemaVersionError, StorageError

#: Bump on any change of tables or columns; `open_engine` refuses other versions.
SCHEMA_VERSION = 1

#: Default database when neither ``--db`` nor ``STUDY_DB`` is given.
DEFAULT_DB = "study.db"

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

#: Columns of ``samples`` a trial runner fills, in table order (trial_id and step are added).
SAMPLE_FIELDS = (
    "t_s",
    "phase",
    "x_m",
    "y_m",
    "yaw_rad",
    "user_vx",
    "user_vy",
    "user_wz",
    "cmd_vx",
    "cmd_vy",
    "cmd_wz",
    "robot_vx",
    "robot_vy",
    "robot_rot_cos",
    "robot_rot_sin",
    "alpha",
    "f_inv_xx",
    "f_inv_xy",
    "f_inv_yy",
    "beliefs",
    "extras",
    "grasped",
    "obstacle_distance_m",
    "loop_period_s",
)


#: Every column of ``samples`` in table order: the order of a buffered sample tuple.
SAMPLE_COLUMNS = ("trial_id", "step", *SAMPLE_FIELDS)

_SQLITE_SAMPLE_INSERT = (
    f"INSERT INTO samples ({', '.join(SAMPLE_COLUMNS)})"
    f" VALUES ({', '.join('?' for _ in SAMPLE_COLUMNS)})"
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


class Sample(Base):
    __tablename__ = "samples"
    __table_args__ = (CheckConstraint(_in("phase", PHASES), name="sample_phase"),)

    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id"), primary_key=True)
    step: Mapped[int] = mapped_column(Integer, primary_key=True)
    t_s: Mapped[float] = mapped_column(Float)
    phase: Mapped[str] = mapped_column(String(8))
    x_m: Mapped[float] = mapped_column(Float)
    y_m: Mapped[float] = mapped_column(Float)
    yaw_rad: Mapped[float] = mapped_column(Float)
    user_vx: Mapped[float] = mapped_column(Float)
    user_vy: Mapped[float] = mapped_column(Float)
    user_wz: Mapped[float] = mapped_column(Float)
    cmd_vx: Mapped[float] = mapped_column(Float)
    cmd_vy: Mapped[float] = mapped_column(Float)
    cmd_wz: Mapped[float] = mapped_column(Float)
    robot_vx: Mapped[float | None] = mapped_column(Float)
    robot_vy: Mapped[float | None] = mapped_column(Float)
    robot_rot_cos: Mapped[float | None] = mapped_column(Float)
    robot_rot_sin: Mapped[float | None] = mapped_column(Float)
    alpha: Mapped[float] = mapped_column(Float)
    f_inv_xx: Mapped[float] = mapped_column(Float)
    f_inv_xy: Mapped[float] = mapped_column(Float)
    f_inv_yy: Mapped[float] = mapped_column(Float)
    beliefs: Mapped[str] = mapped_column(Text)
    extras: Mapped[str | None] = mapped_column(Text)
    grasped: Mapped[bool] = mapped_column(Boolean)
    obstacle_distance_m: Mapped[float] = mapped_column(Float)
    loop_period_s: Mapped[float | None] = mapped_column(Float)


class Event(Base):
    __tablename__ = "events"
    __table_args__ = (CheckConstraint(_in("kind", EVENT_KINDS), name="event_kind"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id"), index=True)
    t_s: Mapped[float] = mapped_column(Float)
    kind: Mapped[str] = mapped_column(String(16))
    detail: Mapped[str] = mapped_column(Text, default="")


_FINAL_ROWS_TRIGGER = """
CREATE TRIGGER IF NOT EXISTS trials_final_rows_are_read_only
BEFORE UPDATE ON trials
WHEN OLD.status IN ('completed', 'aborted')
BEGIN
    SELECT RAISE(ABORT, 'completed and aborted trials are read-only');
END
"""

# The same guard on PostgreSQL (the multi-station option): a PL/pgSQL trigger function.
_PG_FINAL_ROWS_TRIGGER = (
    """
CREATE OR REPLACE FUNCTION trials_final_rows_are_read_only() RETURNS trigger AS $$
BEGIN
    RAISE EXCEPTION 'completed and aborted trials are read-only';
END
$$ LANGUAGE plpgsql
""",
    """
CREATE TRIGGER trials_final_rows_are_read_only
BEFORE UPDATE ON trials
FOR EACH ROW WHEN (OLD.status IN ('completed', 'aborted'))
EXECUTE FUNCTION trials_final_rows_are_read_only()
""",
)

_MODELS_TABLES = frozenset(Base.metadata.tables)


def resolve_url(db: str | os.PathLike[str]) -> str:
    """An SQLAlchemy URL for ``db``: URLs pass through, a plain path means a SQLite file."""
    s = os.fspath(db)
    if "://" in s:
        return s
    return f"sqlite:///{Path(s)}"


def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA journal_mode=WAL")
    # FULL (SQLite's default, stated so no one lowers it): a committed trial is on disk.
    cursor.execute("PRAGMA synchronous=FULL")
    cursor.execute("PRAGMA busy_timeout=10000")
    cursor.close()


def make_engine(db: str | os.PathLike[str]) -> Engine:
    """An engine for ``db`` (URL or SQLite path) with the SQLite pragmas set on every connection."""
    url = resolve_url(db)
    engine = create_engine(url)
    if engine.dialect.name == "sqlite":
        event.listen(engine, "connect", _sqlite_pragmas)
    return engine


def create_schema(engine: Engine) -> None:
    """Create every table in an empty database and record `SCHEMA_VERSION`.

    Raises `StorageError` if the database already has tables.
    """
    existing = set(inspect(engine).get_table_names())
    if existing:
        raise StorageError(
            f"database {_display(engine)} is not empty (tables: {', '.join(sorted(existing))});"
            " use a new --db for a new study"
        )
    Base.metadata.create_all(engine)
    with engine.begin() as conn:
        if engine.dialect.name == "sqlite":
            conn.exec_driver_sql(_FINAL_ROWS_TRIGGER)
        elif engine.dialect.name == "postgresql":
            for statement in _PG_FINAL_ROWS_TRIGGER:
                conn.exec_driver_sql(statement)
        from study import __version__

        conn.execute(
            insert(Meta),
            [
                {"key": "schema_version", "value": str(SCHEMA_VERSION)},
                {"key": "created_at", "value": utcnow().isoformat()},
                {"key": "created_by", "value": f"ngsc-study {__version__}"},
            ],
        )


def _display(engine: Engine) -> str:
    return engine.url.render_as_string(hide_password=True)


def check_schema(engine: Engine) -> None:
    """Raise unless ``engine`` holds a study database of `SCHEMA_VERSION`."""
    tables = set(inspect(engine).get_table_names())
    if not tables:
        raise StorageError(
            f"database {_display(engine)} is empty or missing; create it with"
            " `study init --protocol FILE`"
        )
    if "meta" not in tables:
        raise StorageError(f"database {_display(engine)} is not a study database (no meta table)")
    with engine.connect() as conn:
        value = conn.execute(select(Meta.value).where(Meta.key == "schema_version")).scalar()
    if value is None:
        raise StorageError(f"database {_display(engine)} records no schema_version")
    if value != str(SCHEMA_VERSION):
        raise SchemaVersionError(
            f"database {_display(engine)} has schema version {value}, this ngsc-study reads"
            f" version {SCHEMA_VERSION}; open it with the ngsc-study release that wrote it"
            " (or export it there), or start a new database"
        )
    missing = _MODELS_TABLES - tables
    if missing:
        raise StorageError(
            f"database {_display(engine)} lacks tables {', '.join(sorted(missing))}"
            f" although it claims schema version {value}"
        )


def open_engine(db: str | os.PathLike[str]) -> Engine:
    """An engine on an existing study database, after checking its schema version."""
    url = resolve_url(db)
    if url.startswith("sqlite:///") and url != "sqlite:///:memory:":
        path = Path(url.removeprefix("sqlite:///"))
        if not path.exists():
            raise StorageError(
                f"no study database at {path}; create it with `study init --protocol FILE`"
            )
    engine = make_engine(url)
    check_schema(engine)
    return engine


def get_study(session: Session) -> Study:
    """The database's one study."""
    study = session.scalars(select(Study).order_by(Study.id)).first()
    if study is None:
        raise StorageError("the database holds no study; run `study init`")
    return study


def get_participant(session: Session, code: str) -> Participant:
    """The participant with ``code``, or `StorageError` listing the known codes."""
    row = session.scalars(select(Participant).where(Participant.code == code)).first()
    if row is None:
        codes = session.scalars(select(Participant.code).order_by(Participant.code)).all()
        known = ", ".join(codes[:5]) + (" ..." if len(codes) > 5 else "")
        raise StorageError(f"no participant {code!r} in this study (known: {known or 'none'})")
    return row


def live_trials(session: Session, participant_id: int) -> list[Trial]:
    """The participant's not-aborted attempts in schedule order: one per scheduled trial."""
    return list(
        session.scalars(
            select(Trial)
            .where(Trial.participant_id == participant_id, Trial.status != "aborted")
            .order_by(Trial.schedule_index)
        )
    )


def mark_running(
    engine: Engine,
    trial_id: int,
    *,
    runner: str,
    protocol_hash: str,
    started_at: dt.datetime,
    timeout_s: float | None = None,
    control_rate_hz: float | None = None,
) -> None:
    """Turn a planned attempt into a running one and commit at once (visible to a crash)."""
    with engine.begin() as conn:
        result = conn.execute(
            update(Trial)
            .where(Trial.id == trial_id, Trial.status == "planned")
            .values(
                status="running",
                runner=runner,
                protocol_hash=protocol_hash,
                started_at=started_at,
                timeout_s=timeout_s,
                control_rate_hz=control_rate_hz,
                host=socket.gethostname(),
                pid=os.getpid(),
            )
        )
        if result.rowcount != 1:
            raise StorageError(f"trial {trial_id} is not planned; it cannot be started")


def _next_attempt_values(trial: Mapping[str, Any]) -> dict[str, Any]:
    keep = (
        "participant_id",
        "schedule_index",
        "set_index",
        "episode_index",
        "block_index",
        "method",
        "method_label",
        "environment",
        "practice",
        "controller_seed",
    )
    values = {k: trial[k] for k in keep}
    values["attempt"] = trial["attempt"] + 1
    values["status"] = "planned"
    return values


def _driver_executemany(conn: Any) -> bool:
    """Whether sample tuples can go to the driver as they are (SQLite's qmark style)."""
    return bool(conn.dialect.name == "sqlite")


def write_attempt(
    engine: Engine,
    trial_id: int,
    *,
    samples: Sequence[Sequence[Any]],
    events: Sequence[Mapping[str, Any]],
    final: Mapping[str, Any],
) -> int | None:
    """Write an attempt's samples, events and final state in one transaction.

    ``samples`` are tuples in `SAMPLE_COLUMNS` order. On SQLite they go to
    the driver's ``executemany`` as they are (a 60 s trial is 1,800 rows;
    SQLAlchemy's per-row parameter processing would double the write time);
    other databases get them through SQLAlchemy Core.

    ``final`` holds ``status`` ("completed" or "aborted") and the other
    columns to set. An aborted attempt gets a new planned row (attempt + 1),
    whose id is returned. Raises `StorageError` if the row is no longer
    running (another process recovered it): nothing is written then.
    """
    status = final["status"]
    if status not in ("completed", "aborted"):
        raise ValueError(f"final status must be completed or aborted, got {status!r}")
    with engine.begin() as conn:
        row = conn.execute(select(Trial.__table__).where(Trial.id == trial_id)).mappings().first()
        if row is None or row["status"] != "running":
            state = "missing" if row is None else row["status"]
            raise StorageError(
                f"trial {trial_id} is {state}, not running; its attempt was not written"
            )
        if samples:
            if _driver_executemany(conn):
                conn.exec_driver_sql(_SQLITE_SAMPLE_INSERT, list(samples))
            else:
                rows = [dict(zip(SAMPLE_COLUMNS, r, strict=True)) for r in samples]
                conn.execute(insert(Sample), rows)
        if events:
            conn.execute(insert(Event), list(events))
        conn.execute(update(Trial).where(Trial.id == trial_id).values(**final))
        if status == "aborted":
            new = conn.execute(insert(Trial).values(**_next_attempt_values(row)))
            return int(new.inserted_primary_key[0])
    return None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def recover_running(
    engine: Engine, participant_id: int | None = None, *, force: bool = False
) -> list[int]:
    """Turn attempts left ``running`` by a dead process into ``aborted``; their ids.

    A running attempt on this host whose process is alive, or on another host
    (whose process this one cannot see), raises `TrialInProgressError`
    unless ``force``. Each recovered attempt gets a new planned row.
    """
    from study.errors import TrialInProgressError

    here = socket.gethostname()
    recovered: list[int] = []
    with engine.begin() as conn:
        query = select(Trial.__table__).where(Trial.status == "running")
        if participant_id is not None:
            query = query.where(Trial.participant_id == participant_id)
        for row in conn.execute(query).mappings().all():
            same_host = row["host"] == here
            alive = same_host and row["pid"] is not None and _pid_alive(row["pid"])
            if not force and (alive or not same_host) and row["pid"] != os.getpid():
                where = f"process {row['pid']} on {row['host']}"
                raise TrialInProgressError(
                    f"trial {row['schedule_index']} (attempt {row['attempt']}) is running in"
                    f" {where}; wait for it, or if that process is gone pass --recover"
                )
            reason = (
                f"process died (pid {row['pid']} on {row['host']}, found running at"
                f" {utcnow().isoformat(timespec='seconds')}Z)"
            )
            conn.execute(
                update(Trial)
                .where(Trial.id == row["id"])
                .values(status="aborted", reason=reason, ended_at=utcnow(), n_samples=0)
            )
            conn.execute(insert(Trial).values(**_next_attempt_values(row)))
            recovered.append(int(row["id"]))
    return recovered


def insert_rows(engine: Engine, model: type[Base], rows: Iterable[Mapping[str, Any]]) -> None:
    """Insert ``rows`` into ``model``'s table in one transaction."""
    rows = list(rows)
    if rows:
        with engine.begin() as conn:
            conn.execute(insert(model), rows)

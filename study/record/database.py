"""The study database: opening, the schema check, and the writes of a study's life cycle.

A SQLite file by default (``study.db``; WAL journal, foreign keys on,
``synchronous=FULL`` so a committed trial survives a crash of the process or
of the machine); any SQLAlchemy URL works (``--db`` or ``STUDY_DB``), a plain
path means a SQLite file. `study.record.schema.SCHEMA_VERSION` is stored in
``meta`` and checked by `open_engine`: a database of another version is
refused, never migrated silently. The tables are described in
`study.record.schema`.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import socket
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from sqlalchemy import (
    Engine,
    create_engine,
    event,
    insert,
    inspect,
    select,
    update,
)
from sqlalchemy.orm import Session

from ngsc.geometry import Cylinder, Environment
from study.errors import SchemaVersionError, StorageError, TrialInProgressError
from study.record.schema import (
    SAMPLE_COLUMN_NAMES,
    SCHEMA_VERSION,
    Base,
    Event,
    Meta,
    Participant,
    Sample,
    Study,
    Trial,
    utcnow,
)

#: Default database when neither ``--db`` nor ``STUDY_DB`` is given.
DEFAULT_DB = "study.db"

_SQLITE_SAMPLE_INSERT = (
    f"INSERT INTO samples ({', '.join(SAMPLE_COLUMN_NAMES)})"
    f" VALUES ({', '.join('?' for _ in SAMPLE_COLUMN_NAMES)})"
)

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
    station: Mapping[str, Any] | None = None,
) -> None:
    """Turn a planned attempt into a running one and commit at once (visible to a crash).

    ``station`` holds where and how it runs: any of the ``trials`` columns
    ``device``, ``simulated_input``, ``screen_px``, ``window_px``.
    """
    extra = dict(station or {})
    unknown = set(extra) - {"device", "simulated_input", "screen_px", "window_px"}
    if unknown:
        raise ValueError(f"unknown station fields: {', '.join(sorted(unknown))}")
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
                **extra,
            )
        )
        if result.rowcount != 1:
            raise StorageError(f"trial {trial_id} is not planned; it cannot be started")


def _next_attempt_values(trial: Mapping[Any, Any]) -> dict[str, Any]:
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

    ``samples`` are tuples in `study.record.schema.SAMPLE_COLUMNS` order. On SQLite they go to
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
                rows = [dict(zip(SAMPLE_COLUMN_NAMES, r, strict=True)) for r in samples]
                conn.execute(insert(Sample), rows)
        if events:
            conn.execute(insert(Event), list(events))
        conn.execute(update(Trial).where(Trial.id == trial_id).values(**final))
        if status == "aborted":
            new = conn.execute(insert(Trial).values(**_next_attempt_values(row)))
            key = new.inserted_primary_key
            if key is None:  # every backend SQLAlchemy supports returns it for a single insert
                raise StorageError(f"trial {trial_id}: the database gave no id for the new attempt")
            return int(key[0])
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


def environment_spec(env: Environment) -> dict[str, Any]:
    """The JSON-ready description of ``env`` stored in the ``environments`` table."""

    def cyl(c: Cylinder) -> dict[str, float]:
        return {"x_m": c.x_m, "y_m": c.y_m, "radius_m": c.radius_m, "height_m": c.height_m}

    return {
        "objects": [cyl(o) for o in env.objects],
        "target_index": env.target_index,
        "obstacle": cyl(env.obstacle),
        "place": cyl(env.place),
        "start": {"x_m": env.start.x_m, "y_m": env.start.y_m, "yaw_rad": env.start.yaw_rad},
    }


def environment_json(env: Environment) -> str:
    """`environment_spec` as the JSON text the ``environments`` table holds."""
    return json.dumps(environment_spec(env))

"""The study database: opening, the schema check, and the writes of a study's life cycle.

A SQLite file by default (``study.db``); any SQLAlchemy URL works (``--db``
or ``STUDY_DB``), a plain path means a SQLite file.
`study.record.schema.SCHEMA_VERSION` is stored in ``meta`` and checked by
`open_engine`: a database of another version is refused, never migrated
silently. The tables are described in `study.record.schema`.

Durability (SQLite): every connection uses a rollback journal
(``journal_mode=DELETE``) with ``synchronous=FULL``, foreign keys on and a
10 s busy timeout. A commit returns only once the transaction is in the
``.db`` file itself and on disk, so every completed trial (and every other
committed write: the study's creation, a trial marked running, an aborted
attempt) is in that one file: a copy of ``study.db`` alone (a backup, a USB
stick) holds every trial committed before the copy, and there is no
``-wal`` file whose loss would take committed trials with it. While a
transaction is being written, SQLite keeps ``study.db-journal`` beside the
database; if the process or the machine dies in that moment, the journal
rolls the half-written transaction back on the next open: never delete a
``-journal`` file left after a crash. (A WAL journal with a checkpoint per
trial was the alternative: it keeps committed data in ``-wal`` until the
checkpoint, which a reader can delay, and every writer would have to
remember the checkpoint; a rollback journal costs the same ~15 ms more per
1,800-sample trial and holds for every write.) The price is that a reader
and a writer do not overlap: a write waits for readers (at most the busy
timeout), so long reads go in short statements (`integrity_check` reads
one trial at a time). PostgreSQL commits durably by itself.

Tamper evidence: `create_schema` adds the triggers of
`study.record.schema.create_triggers`; `write_attempt` stores each
completed attempt's content hash (`study.record.schema.trial_content_hash`),
which `study.record.verify` recomputes.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import socket
import urllib.parse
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

from ngsc.geometry import Environment, environment_spec
from study.errors import (
    EnvironmentConflictError,
    SchemaVersionError,
    StorageError,
    TrialInProgressError,
)
from study.record.schema import (
    SAMPLE_COLUMN_NAMES,
    SCHEMA_VERSION,
    Base,
    EnvironmentRecord,
    Event,
    Meta,
    Participant,
    Sample,
    Study,
    Trial,
    create_triggers,
    trial_content_hash,
    utcnow,
)

#: Default database when neither ``--db`` nor ``STUDY_DB`` is given.
DEFAULT_DB = "study.db"

_SQLITE_SAMPLE_INSERT = (
    f"INSERT INTO samples ({', '.join(SAMPLE_COLUMN_NAMES)})"
    f" VALUES ({', '.join('?' for _ in SAMPLE_COLUMN_NAMES)})"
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
    # First, so that the journal-mode switch below also waits for a busy database.
    cursor.execute("PRAGMA busy_timeout=10000")
    cursor.execute("PRAGMA foreign_keys=ON")
    # A rollback journal: every commit is in the .db file itself (module docstring).
    cursor.execute("PRAGMA journal_mode=DELETE")
    # FULL (SQLite's default, stated so no one lowers it): a committed trial is on disk.
    cursor.execute("PRAGMA synchronous=FULL")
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
        create_triggers(conn)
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
        older = value.isdigit() and int(value) < SCHEMA_VERSION
        raise SchemaVersionError(
            f"database {_display(engine)} has schema version {value}, this ngsc-study reads"
            f" version {SCHEMA_VERSION}"
            + (" (which adds content hashes and tamper triggers)" if older else "")
            + "; open it with the ngsc-study release that wrote it (or export it there),"
            " or start a new database"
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
    columns to set. A completed attempt gets its content hash
    (`study.record.schema.trial_content_hash` of the row as it will be, the
    samples and the events), in the same transaction. An aborted attempt
    gets a new planned row (attempt + 1), whose id is returned. Raises
    `StorageError` if the row is no longer running (another process
    recovered it): nothing is written then.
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
        values = dict(final)
        if status == "completed":
            values["content_hash"] = trial_content_hash({**row, **values}, samples, events)
        conn.execute(update(Trial).where(Trial.id == trial_id).values(**values))
        if status == "aborted":
            new = conn.execute(insert(Trial).values(**_next_attempt_values(row)))
            key = new.inserted_primary_key
            if key is None:  # every backend SQLAlchemy supports returns it for a single insert
                raise StorageError(f"trial {trial_id}: the database gave no id for the new attempt")
            return int(key[0])
    return None


def trial_identity(engine: Engine, trial_id: int) -> dict[str, Any] | None:
    """Who and which attempt trial ``trial_id`` is: participant (code), schedule_index, attempt,
    protocol_hash, status; None if there is no such row."""
    with engine.connect() as conn:
        row = (
            conn.execute(
                select(
                    Participant.code.label("participant"),
                    Trial.schedule_index,
                    Trial.attempt,
                    Trial.protocol_hash,
                    Trial.status,
                )
                .join(Participant, Participant.id == Trial.participant_id)
                .where(Trial.id == trial_id)
            )
            .mappings()
            .first()
        )
    return None if row is None else dict(row)


def mark_unsaved(engine: Engine, trial_id: int, *, reason: str, rescue_path: str | None) -> int:
    """Store a running attempt whose write failed as aborted, with ``reason`` and its rescue file.

    No samples are stored with it (``n_samples`` 0: they are in the rescue
    file, which `study.record.rescue.import_rescue_file` imports); a new
    planned attempt is added, whose id is returned, so the trial runs again
    unless the file is imported first. A short transaction of its own, for
    a database that refused the big one (disk full). Raises `StorageError`
    if the row is not running.
    """
    with engine.begin() as conn:
        row = conn.execute(select(Trial.__table__).where(Trial.id == trial_id)).mappings().first()
        if row is None or row["status"] != "running":
            state = "missing" if row is None else row["status"]
            raise StorageError(f"trial {trial_id} is {state}, not running")
        conn.execute(
            update(Trial)
            .where(Trial.id == trial_id)
            .values(
                status="aborted",
                reason=reason,
                rescue_path=rescue_path,
                ended_at=utcnow(),
                n_samples=0,
            )
        )
        new = conn.execute(insert(Trial).values(**_next_attempt_values(row)))
        key = new.inserted_primary_key
        if key is None:
            raise StorageError(f"trial {trial_id}: the database gave no id for the new attempt")
        return int(key[0])


def db_argument(engine: Engine) -> str:
    """What to pass as ``--db`` for ``engine``: a SQLite file's path, else the URL (no password)."""
    name = engine.url.database
    if engine.dialect.name == "sqlite" and name not in (None, "", ":memory:"):
        if name.startswith("file:"):  # a URI filename (read-only opening): its path
            return urllib.parse.unquote(name.removeprefix("file:").split("?")[0])
        return str(name)
    return _display(engine)


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` runs on this host (a zombie, killed and not yet reaped, does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return True  # no /proc (not Linux): it exists
    return state not in ("Z", "X")


def recover_running(
    engine: Engine,
    participant_id: int | None = None,
    *,
    force: bool = False,
    hint: str = "pass --recover to store it as aborted",
) -> list[int]:
    """Turn attempts left ``running`` by a dead process into ``aborted``; their ids.

    A running attempt on this host whose process is alive, or on another host
    (whose process this one cannot see), raises `TrialInProgressError`
    unless ``force``; its message ends with ``hint``, what the caller's user
    can do if that process is gone (`study run`'s ``--recover``, by
    default). Each recovered attempt gets a new planned row.
    """
    here = socket.gethostname()
    recovered: list[int] = []
    with engine.begin() as conn:
        query = select(Trial.__table__).where(Trial.status == "running")
        if participant_id is not None:
            query = query.where(Trial.participant_id == participant_id)
        for row in conn.execute(query).mappings().all():
            same_host = row["host"] == here
            alive = same_host and row["pid"] is not None and pid_alive(row["pid"])
            if not force and (alive or not same_host) and row["pid"] != os.getpid():
                where = f"process {row['pid']} on {row['host']}"
                raise TrialInProgressError(
                    f"trial {row['schedule_index']} (attempt {row['attempt']}) is running in"
                    f" {where}; wait for it, or if that process is gone, {hint}"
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


def environment_json(env: Environment) -> str:
    """`environment_spec` as the JSON text the ``environments`` table holds."""
    return json.dumps(environment_spec(env))


def _stored_specs(session: Session, study: Study, protocol_hash: str) -> dict[str, str]:
    query = select(EnvironmentRecord.name, EnvironmentRecord.spec).where(
        EnvironmentRecord.study_id == study.id
    )
    own = dict(session.execute(query.where(EnvironmentRecord.protocol_hash == protocol_hash)).all())
    if protocol_hash == study.protocol_hash:  # rows without a hash are the initial protocol's
        initial = session.execute(query.where(EnvironmentRecord.protocol_hash.is_(None))).all()
        own = {**dict(initial), **own}
    return own


def store_environments(
    session: Session,
    study: Study,
    protocol_hash: str,
    environments: Mapping[str, Environment],
) -> list[str]:
    """Store the environments of protocol ``protocol_hash`` (``environments`` table); their names.

    Called when a protocol version takes effect: at `study init` for the
    study's protocol, and when an allowed protocol change is recorded, so
    every protocol version keeps its own geometry (a moved obstacle is a new
    row, the old one stays for the trials that ran with it). The protocol
    must be in ``protocols`` already. Idempotent: an environment already
    stored for this protocol with the same spec is skipped; one stored with
    another spec raises `EnvironmentConflictError` (a protocol hash names
    one content). Adds to ``session`` and flushes; the caller commits.
    Returns the names added.
    """
    from study.record.schema import ProtocolRecord

    if session.get(ProtocolRecord, protocol_hash) is None:
        raise StorageError(
            f"protocol {protocol_hash[:12]} is not recorded; add its protocols row before its"
            " environments"
        )
    stored = _stored_specs(session, study, protocol_hash)
    added: list[str] = []
    for name, env in environments.items():
        spec = environment_spec(env)
        if name in stored:
            if json.loads(stored[name]) != spec:
                raise EnvironmentConflictError(
                    f"environment {name} of protocol {protocol_hash[:12]} is stored with other"
                    " geometry; a protocol hash names one protocol, so this database and the"
                    " protocol disagree"
                )
            continue
        session.add(
            EnvironmentRecord(
                study_id=study.id, protocol_hash=protocol_hash, name=name, spec=json.dumps(spec)
            )
        )
        added.append(name)
    session.flush()
    return added


def environment_specs(session: Session, study: Study, protocol_hash: str) -> dict[str, Any]:
    """The environments stored for protocol ``protocol_hash``: name -> spec (parsed JSON).

    Rows without a protocol hash count as the study's initial protocol's.
    """
    stored = _stored_specs(session, study, protocol_hash)
    return {name: json.loads(spec) for name, spec in stored.items()}

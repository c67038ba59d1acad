"""Read a study database into long DataFrames: the one place that knows the schema.

The analysis reads the database only; it never imports the simulator. Any
SQLAlchemy URL works (``sqlite:///study.db``, ``postgresql+psycopg://...``).

Tables and columns used (the schema of ``study/record/schema.py``):

- ``participants``: ``id``, ``code``, ``study_id``
- ``trials``: ``id``, ``participant_id``, ``set_index``, ``episode_index``,
  ``method``, ``environment``, ``practice``, ``status``, ``attempt``,
  ``reason``, ``outcome``, ``success``, ``duration_s``
- ``samples``: ``trial_id``, ``step``, ``t_s``, ``x_m``, ``y_m``,
  ``user_vx``, ``user_vy``, ``cmd_vx``, ``cmd_vy``, ``obstacle_distance_m``
- ``environments``: ``study_id``, ``name``, ``spec`` (JSON text)

Read when present, for the report's provenance: ``trials.runner``,
``trials.protocol_hash``, the loop's timing (``trials.control_rate_hz``,
``achieved_rate_hz``, ``min_rate_hz``, ``overruns``; NaN where NULL),
``participants.simulated``, where each attempt ran (``trials.device``,
``simulated_input``, ``host``, ``screen_px``, ``window_px``),
``participants.protocol_hash``, and the ``protocols`` table (``hash``,
``name``, ``version``, ``source_path``). Extra columns are ignored.

Only the samples of completed, non-practice trials are read, and only the
columns above, in chunks (with a progress bar on request), so a full 16 x 48
study (~350,000 samples) loads in about a second from SQLite.

Example::

    from analysis.load import load_study
    study = load_study("sqlite:///study.db")
    study.trials.groupby(["status", "method"]).size()
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
import sqlalchemy as sa

from analysis.errors import SchemaError

PARTICIPANT_COLUMNS: tuple[str, ...] = ("id", "code", "study_id")
PARTICIPANT_OPTIONAL_COLUMNS: tuple[str, ...] = ("simulated", "protocol_hash")
PROTOCOL_COLUMNS: tuple[str, ...] = ("hash", "name", "version", "source_path")
TRIAL_COLUMNS: tuple[str, ...] = (
    "id",
    "participant_id",
    "set_index",
    "episode_index",
    "method",
    "environment",
    "practice",
    "status",
    "attempt",
    "reason",
    "outcome",
    "success",
    "duration_s",
)
# Optional trial columns: read when present.
TRIAL_OPTIONAL_COLUMNS: tuple[str, ...] = (
    "schedule_index",
    "block_index",
    "method_label",
    "started_at",
    "n_samples",
    "runner",
    "protocol_hash",
    # the loop's timing (schema version 2); NULL for scripted input and older databases
    "control_rate_hz",
    "achieved_rate_hz",
    "min_rate_hz",
    "overruns",
    # where and how each attempt ran (schema version 2), for the report's provenance
    "device",
    "simulated_input",
    "host",
    "screen_px",
    "window_px",
)
SAMPLE_COLUMNS: tuple[str, ...] = (
    "trial_id",
    "step",
    "t_s",
    "x_m",
    "y_m",
    "user_vx",
    "user_vy",
    "cmd_vx",
    "cmd_vy",
    "obstacle_distance_m",
)
ENVIRONMENT_COLUMNS: tuple[str, ...] = ("study_id", "name", "spec")

_SAMPLE_DTYPES: dict[str, Any] = {
    "trial_id": np.int64,
    "step": np.int64,
    **dict.fromkeys(SAMPLE_COLUMNS[2:], np.float64),
}


@dataclass(frozen=True)
class StudyData:
    """Long DataFrames read from one study database.

    ``trials`` holds every trial row (planned, running, aborted, practice
    too) with the participant's ``code`` joined in as ``participant``, so
    nothing is lost before the report counts it. ``samples`` holds the
    samples of the completed, non-practice trials only, sorted by
    ``(trial_id, step)``. ``environments`` has one row per environment with
    ``spec`` parsed into a dict.
    """

    participants: pd.DataFrame
    trials: pd.DataFrame
    samples: pd.DataFrame
    environments: pd.DataFrame
    source: str
    schema_version: str | None = None
    #: the protocols the study recorded (hash, name, version, source_path); empty if none
    protocols: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=PROTOCOL_COLUMNS))


def make_engine(db: str | sa.Engine) -> sa.Engine:
    """Return an Engine for a SQLAlchemy URL or pass an Engine through."""
    if isinstance(db, sa.Engine):
        return db
    return sa.create_engine(db)


def _table(meta: sa.MetaData, name: str, needed: Sequence[str]) -> sa.Table:
    if name not in meta.tables:
        raise SchemaError(f"the database has no table {name!r} (tables: {sorted(meta.tables)})")
    table = meta.tables[name]
    missing = [c for c in needed if c not in table.c]
    if missing:
        raise SchemaError(f"table {name!r} lacks column(s) {missing}")
    return table


def _to_bool(series: pd.Series) -> pd.Series:
    """Map SQL booleans (True/False, 1/0, NULL) to a nullable boolean Series."""
    return series.map(lambda v: None if v is None or v != v else bool(v)).astype("boolean")


def load_study(
    db: str | sa.Engine,
    *,
    progress: bool = False,
    chunk_rows: int = 100_000,
) -> StudyData:
    """Return the study's participants, trials, analysed samples and environments.

    ``progress`` shows a rich progress bar while the samples are read.
    """
    engine = make_engine(db)
    meta = sa.MetaData()
    meta.reflect(engine, only=lambda name, _: name in _TABLES)
    schema_version = None
    participants_t = _table(meta, "participants", PARTICIPANT_COLUMNS)
    trials_t = _table(meta, "trials", TRIAL_COLUMNS)
    samples_t = _table(meta, "samples", SAMPLE_COLUMNS)
    environments_t = _table(meta, "environments", ENVIRONMENT_COLUMNS)

    trial_cols = [trials_t.c[c] for c in TRIAL_COLUMNS]
    trial_cols += [trials_t.c[c] for c in TRIAL_OPTIONAL_COLUMNS if c in trials_t.c]
    analysed = sa.and_(trials_t.c.status == "completed", trials_t.c.practice == sa.false())

    participant_cols = [participants_t.c[c] for c in PARTICIPANT_COLUMNS]
    participant_cols += [
        participants_t.c[c] for c in PARTICIPANT_OPTIONAL_COLUMNS if c in participants_t.c
    ]
    with engine.connect() as conn:
        if "meta" in meta.tables:
            meta_t = meta.tables["meta"]
            schema_version = conn.execute(
                sa.select(meta_t.c.value).where(meta_t.c.key == "schema_version")
            ).scalar_one_or_none()
        participants = pd.read_sql(sa.select(*participant_cols), conn)
        trials = pd.read_sql(sa.select(*trial_cols).order_by(trials_t.c.id), conn)
        environments = pd.read_sql(
            sa.select(*[environments_t.c[c] for c in ENVIRONMENT_COLUMNS]), conn
        )
        protocols = pd.DataFrame(columns=PROTOCOL_COLUMNS)
        if "protocols" in meta.tables:
            protocols_t = meta.tables["protocols"]
            if all(c in protocols_t.c for c in PROTOCOL_COLUMNS):
                protocols = pd.read_sql(
                    sa.select(*[protocols_t.c[c] for c in PROTOCOL_COLUMNS]), conn
                )
        n_samples = conn.execute(
            sa.select(sa.func.count())
            .select_from(samples_t.join(trials_t, samples_t.c.trial_id == trials_t.c.id))
            .where(analysed)
        ).scalar_one()
        stmt = (
            sa.select(*[samples_t.c[c] for c in SAMPLE_COLUMNS])
            .join(trials_t, samples_t.c.trial_id == trials_t.c.id)
            .where(analysed)
            .order_by(samples_t.c.trial_id, samples_t.c.step)
        )
        samples = _read_samples(conn, stmt, int(n_samples), chunk_rows, progress)

    codes = participants.set_index("id")["code"]
    trials = trials.rename(columns={"id": "trial_id"})
    trials.insert(1, "participant", trials["participant_id"].map(codes))
    unknown = trials.loc[trials["participant"].isna(), "participant_id"].unique()
    if len(unknown):
        raise SchemaError(f"trials refer to participant ids not in 'participants': {list(unknown)}")
    trials["participant"] = trials["participant"].astype(str)
    if "simulated" in participants:
        participants["simulated"] = _to_bool(participants["simulated"])
    trials["practice"] = _to_bool(trials["practice"])
    trials["success"] = _to_bool(trials["success"])
    if "simulated_input" in trials:  # NULL (not run yet, older databases) stays NA
        trials["simulated_input"] = _to_bool(trials["simulated_input"])
    trials["duration_s"] = pd.to_numeric(trials["duration_s"], errors="coerce").astype(float)
    for column in ("control_rate_hz", "achieved_rate_hz", "min_rate_hz", "overruns"):
        if column in trials:  # NULL (scripted input, older databases) is NaN
            trials[column] = pd.to_numeric(trials[column], errors="coerce").astype(float)
    study_of = participants.set_index("id")["study_id"]
    trials["study_id"] = trials["participant_id"].map(study_of)

    environments = environments.copy()
    environments["spec"] = [
        json.loads(s) if isinstance(s, str) else s for s in environments["spec"]
    ]

    ordered = (
        samples["trial_id"].is_monotonic_increasing
        and (samples.groupby("trial_id", sort=False)["step"].diff().dropna() > 0).all()
    )
    if not ordered:  # the ORDER BY should make this a no-op
        samples = samples.sort_values(["trial_id", "step"], kind="stable", ignore_index=True)
    return StudyData(
        participants=participants,
        trials=trials,
        samples=samples,
        environments=environments,
        source=engine.url.render_as_string(hide_password=True),
        schema_version=schema_version,
        protocols=protocols,
    )


_TABLES = frozenset({"meta", "participants", "trials", "samples", "environments", "protocols"})


def _read_samples(
    conn: sa.Connection,
    stmt: sa.Select[Any],
    n_rows: int,
    chunk_rows: int,
    progress: bool,
) -> pd.DataFrame:
    """Read samples in chunks into float arrays (NULL becomes NaN).

    The rows go through the DBAPI cursor straight into numpy: SQLAlchemy's
    Row objects cost about ten times more per value at this size. The
    statement's only bound values are the literals 'completed' and false.
    """
    sql = str(stmt.compile(dialect=conn.dialect, compile_kwargs={"literal_binds": True}))
    cursor = conn.connection.dbapi_connection.cursor()  # type: ignore[union-attr]
    chunks: list[np.ndarray] = []
    bar = None
    if progress:
        from rich.progress import Progress

        bar = Progress(transient=False)
        bar.start()
        task = bar.add_task("Reading samples", total=max(n_rows, 1))
    try:
        cursor.execute(sql)
        while True:
            rows = cursor.fetchmany(chunk_rows)
            if not rows:
                break
            chunks.append(np.array(rows, dtype=np.float64))  # None -> NaN
            if bar is not None:
                bar.update(task, advance=len(rows))
    finally:
        cursor.close()
        if bar is not None:
            bar.stop()
    block = np.concatenate(chunks) if chunks else np.empty((0, len(SAMPLE_COLUMNS)))
    data = {col: block[:, j].astype(_SAMPLE_DTYPES[col]) for j, col in enumerate(SAMPLE_COLUMNS)}
    return pd.DataFrame(data)

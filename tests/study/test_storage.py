"""The database: pragmas, schema version, read-only final rows, atomic attempt writes, rescue."""

from __future__ import annotations

import json
import sqlite3

import numpy as np
import pytest
import sqlalchemy
from sqlalchemy import select, text
from sqlalchemy.orm import Session

import ngsc
from study.errors import SchemaVersionError, StorageError
from study.record import database, schema
from study.record.recorder import TrialOutcome, TrialRecorder
from study.record.schema import Trial


def _first_trial(engine) -> Trial:
    with Session(engine) as s:
        return s.scalars(select(Trial).order_by(Trial.id)).first()


def _sample(rec: TrialRecorder, step: int, phase: str = "pick") -> None:
    rec.sample(
        t_s=step / 30,
        phase=phase,
        pose=(0.1, 0.2, 0.3),
        user=(0.05, 0.0, 0.1),
        command=(0.04, 0.01, 0.1),
        robot_action=(1.0, 0.0, 0.0, 1.0),
        alpha=0.25,
        f_inv=((0.8, 0.1), (0.1, 0.9)),
        beliefs=(0.7, 0.3),
        grasped=False,
        obstacle_distance_m=0.12,
        loop_period_s=None if step == 0 else 1 / 30,
        extras={"attenuation": 0.5},
    )


def test_sqlite_pragmas_and_schema_version(study_db) -> None:
    db, _ = study_db
    engine = database.open_engine(db)
    with engine.connect() as conn:
        # a rollback journal: committed trials live in the .db file, never in a -wal
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "delete"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        version = conn.execute(
            select(schema.Meta.value).where(schema.Meta.key == "schema_version")
        ).scalar()
        assert version == str(schema.SCHEMA_VERSION)
        names = {r[0] for r in conn.exec_driver_sql("SELECT name FROM sqlite_master")}
    assert {"meta", "studies", "protocols", "environments", "participants", "trials"} <= names
    assert {"samples", "events"} <= names


def test_other_schema_version_is_refused(study_db) -> None:
    db, _ = study_db
    with sqlite3.connect(db) as conn:
        conn.execute("UPDATE meta SET value = '99' WHERE key = 'schema_version'")
    with pytest.raises(
        SchemaVersionError, match=rf"schema version 99.*reads version {schema.SCHEMA_VERSION}"
    ):
        database.open_engine(db)


def test_missing_and_foreign_databases_are_refused(tmp_path) -> None:
    with pytest.raises(StorageError, match="no study database"):
        database.open_engine(tmp_path / "missing.db")
    other = tmp_path / "other.db"
    with sqlite3.connect(other) as conn:
        conn.execute("CREATE TABLE things (x)")
    with pytest.raises(StorageError, match="not a study database"):
        database.open_engine(other)
    with pytest.raises(StorageError, match="not empty"):
        database.create_schema(database.make_engine(other))


def test_environments_table_draws_the_scene(study_db, paper) -> None:
    db, _ = study_db
    engine = database.open_engine(db)
    with engine.connect() as conn:
        query = select(schema.EnvironmentRecord.name, schema.EnvironmentRecord.spec)
        rows = {name: spec for name, spec in conn.execute(query)}
    assert set(rows) == {"E1", "E2", "E3", "E4", "practice"}
    e1 = json.loads(rows["E1"])
    env = paper.protocol.environment("E1")
    assert e1["obstacle"]["x_m"] == env.obstacle.x_m
    assert e1["start"] == {"x_m": env.start.x_m, "y_m": env.start.y_m, "yaw_rad": env.start.yaw_rad}
    assert len(e1["objects"]) == len(env.objects) and e1["target_index"] == env.target_index


def test_finished_attempt_commits_samples_events_outcome_together(study_db) -> None:
    db, _ = study_db
    engine = database.open_engine(db)
    trial = _first_trial(engine)
    database.mark_running(
        engine,
        trial.id,
        runner="test",
        protocol_hash=trial.participant_id and _hash(engine),
        started_at=schema.utcnow(),
    )
    rec = TrialRecorder(engine, trial.id)
    for step in range(50):
        _sample(rec, step)
    rec.event("grasp", 1.0)
    rec.finish(TrialOutcome("success", 1.5))
    with Session(engine) as s:
        done = s.get(Trial, trial.id)
        assert (done.status, done.outcome, done.success, done.n_samples) == (
            "completed",
            "success",
            True,
            50,
        )
        assert done.duration_s == 1.5 and done.ended_at is not None
        samples = s.scalars(select(schema.Sample).where(schema.Sample.trial_id == trial.id)).all()
        assert [x.step for x in samples] == list(range(50))
        assert json.loads(samples[0].beliefs) == [0.7, 0.3]
        assert samples[0].loop_period_s is None and samples[1].loop_period_s == pytest.approx(
            1 / 30
        )
        assert samples[3].robot_rot_sin == 1.0 and samples[3].f_inv_xy == 0.1
    with pytest.raises(StorageError, match="already written"):
        rec.finish(TrialOutcome("success", 1.5))


def _hash(engine) -> str:
    with Session(engine) as s:
        return database.get_study(s).protocol_hash


def test_completed_and_aborted_rows_are_read_only(study_db) -> None:
    db, _ = study_db
    engine = database.open_engine(db)
    trial = _first_trial(engine)
    database.mark_running(
        engine, trial.id, runner="t", protocol_hash=_hash(engine), started_at=schema.utcnow()
    )
    TrialRecorder(engine, trial.id).finish(TrialOutcome("timeout", None))
    with pytest.raises(sqlalchemy.exc.IntegrityError, match="read-only"), engine.begin() as conn:
        conn.execute(text("UPDATE trials SET outcome = 'success' WHERE id = :i"), {"i": trial.id})
    with pytest.raises(StorageError, match="not planned"):
        database.mark_running(
            engine, trial.id, runner="t", protocol_hash=_hash(engine), started_at=schema.utcnow()
        )


def test_only_one_live_attempt_per_scheduled_trial(study_db) -> None:
    db, _ = study_db
    engine = database.open_engine(db)
    trial = _first_trial(engine)
    with pytest.raises(sqlalchemy.exc.IntegrityError), engine.begin() as conn:
        conn.execute(
            text(
                "INSERT INTO trials (participant_id, schedule_index, set_index, episode_index,"
                " block_index, method, method_label, environment, practice, attempt, status,"
                " controller_seed) SELECT participant_id, schedule_index, set_index,"
                " episode_index, block_index, method, method_label, environment, practice, 2,"
                " 'planned', controller_seed FROM trials WHERE id = :i"
            ),
            {"i": trial.id},
        )


def test_aborted_attempt_keeps_its_samples_and_plans_the_next(study_db) -> None:
    db, _ = study_db
    engine = database.open_engine(db)
    trial = _first_trial(engine)
    database.mark_running(
        engine, trial.id, runner="t", protocol_hash=_hash(engine), started_at=schema.utcnow()
    )
    rec = TrialRecorder(engine, trial.id)
    for step in range(5):
        _sample(rec, step)
    new_id = rec.abort("joystick disconnected")
    with Session(engine) as s:
        old, new = s.get(Trial, trial.id), s.get(Trial, new_id)
        assert (old.status, old.reason, old.n_samples) == ("aborted", "joystick disconnected", 5)
        assert (new.status, new.attempt, new.schedule_index) == ("planned", 2, old.schedule_index)
        kinds = s.scalars(select(schema.Event.kind).where(schema.Event.trial_id == trial.id)).all()
        assert kinds == ["abort"]


def test_a_failing_write_stores_nothing_of_it_and_rescues_the_buffer(study_db, tmp_path) -> None:
    db, _ = study_db
    engine = database.open_engine(db)
    trial = _first_trial(engine)
    database.mark_running(
        engine, trial.id, runner="t", protocol_hash=_hash(engine), started_at=schema.utcnow()
    )
    rec = TrialRecorder(engine, trial.id, rescue_dir=tmp_path / "rescue")
    for step in range(10):
        _sample(rec, step)
    rec.samples.append(rec.samples[-1])  # a duplicate step: the insert must fail
    with pytest.raises(StorageError, match=r"could not be written.*saved in") as caught:
        rec.finish(TrialOutcome("success", 1.0))
    (saved,) = (tmp_path / "rescue").iterdir()
    assert caught.value.rescue_path == str(saved.resolve())
    with Session(engine) as s:
        # none of its samples; the attempt aborted with the reason and the file, planned again
        row = s.get(Trial, trial.id)
        assert (row.status, row.rescue_path, row.n_samples) == ("aborted", str(saved.resolve()), 0)
        assert "not stored: IntegrityError" in row.reason and str(saved.resolve()) in row.reason
        n = s.scalar(select(sqlalchemy.func.count()).select_from(schema.Sample))
        assert n == 0
    payload = json.loads(saved.read_text())
    assert len(payload["samples"]) == 11 and payload["final"]["status"] == "completed"


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("pose", (float("nan"), 0.0, 0.0), "pose must be finite"),
        ("phase", "carry", "phase"),
        ("f_inv", ((1.0, 0.0),), "f_inv needs 4 values"),
        ("obstacle_distance_m", float("inf"), "obstacle_distance_m must be finite"),
    ],
)
def test_bad_samples_are_refused_when_recorded(study_db, field, value, match) -> None:
    db, _ = study_db
    engine = database.open_engine(db)
    rec = TrialRecorder(engine, _first_trial(engine).id)
    good = dict(
        t_s=0.0,
        phase="pick",
        pose=(0, 0, 0),
        user=(0, 0, 0),
        command=(0, 0, 0),
        robot_action=None,
        alpha=0.0,
        f_inv=((1, 0), (0, 1)),
        beliefs=(1.0,),
        grasped=False,
        obstacle_distance_m=0.1,
        loop_period_s=None,
    )
    good[field] = value
    with pytest.raises(ValueError, match=match):
        rec.sample(**good)
    assert rec.samples == []
    with pytest.raises(ValueError, match="event kind"):
        rec.event("explode")


def _output(**changes) -> ngsc.ControlOutput:
    values = dict(
        command=np.array([0.04, 0.01, -0.0]),
        user_command=np.array([0.05, 0.0, 0.1]),
        F_inv=np.array([[0.8, 0.1], [0.1, 0.9]]),
        alpha=0.25,
        beliefs=np.array([0.7, 0.3]),
        robot_action=np.array([1.0, 0.0, 0.0, 1.0]),
        extras={"attenuation": 0.5},
    )
    return ngsc.ControlOutput(**{**values, **changes})


@pytest.mark.parametrize(
    "changes",
    [
        {},
        {"robot_action": None, "extras": {}},
        {"F_inv": [[0.8, 0.1], [0.1, 0.9]], "beliefs": (1.0,)},  # not arrays: the checked path
        {"extras": {"attenuation": float("nan"), "gain": 2}},
    ],
)
def test_record_control_buffers_the_row_sample_buffers(changes) -> None:
    out = _output(**changes)
    pose = np.array([0.1, 0.2, 0.3])
    via_sample, via_control = TrialRecorder(None, 3), TrialRecorder(None, 3)
    common = dict(t_s=0.5, phase="place", grasped=True, obstacle_distance_m=0.12)
    via_sample.sample(
        pose=pose,
        user=out.user_command,
        command=out.command,
        robot_action=out.robot_action,
        alpha=out.alpha,
        f_inv=out.F_inv,
        beliefs=out.beliefs,
        loop_period_s=1 / 30,
        extras=out.extras,
        **common,
    )
    via_control.record_control(pose=pose, output=out, loop_period_s=1 / 30, **common)
    assert repr(via_control.samples) == repr(via_sample.samples)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"beliefs": np.array([0.5, float("nan")])}, "beliefs must be finite"),
        ({"robot_action": np.zeros(3)}, "robot_action needs 4 values"),
        ({"alpha": float("inf")}, "alpha must be finite"),
    ],
)
def test_record_control_refuses_what_sample_refuses(changes, match) -> None:
    rec = TrialRecorder(None, 3)
    with pytest.raises(ValueError, match=match):
        rec.record_control(
            t_s=0.0,
            phase="pick",
            pose=np.zeros(3),
            output=_output(**changes),
            grasped=False,
            obstacle_distance_m=0.1,
            loop_period_s=None,
        )
    assert rec.samples == []


def test_the_generic_sqlalchemy_path_writes_the_same_rows(study_db, monkeypatch) -> None:
    # PostgreSQL and other databases take the SQLAlchemy Core path; check it here on SQLite.
    db, _ = study_db
    engine = database.open_engine(db)
    with Session(engine) as s:
        first, second = s.scalars(select(Trial.id).order_by(Trial.id).limit(2)).all()
    written = {}
    for trial_id, fast in ((first, True), (second, False)):
        monkeypatch.setattr(database, "_driver_executemany", lambda _conn, fast=fast: fast)
        database.mark_running(
            engine, trial_id, runner="t", protocol_hash=_hash(engine), started_at=schema.utcnow()
        )
        rec = TrialRecorder(engine, trial_id)
        for step in range(20):
            _sample(rec, step, phase="place" if step > 9 else "pick")
        rec.finish(TrialOutcome("success", 0.5))
        with engine.connect() as conn:
            rows = conn.execute(
                select(schema.Sample.__table__).where(schema.Sample.trial_id == trial_id)
            ).all()
        written[fast] = [tuple(r)[1:] for r in rows]
    assert written[True] == written[False] and len(written[True]) == 20


def test_one_declaration_gives_the_table_the_recorder_row_and_the_parquet_schema(
    study_db, tmp_path
) -> None:
    """`schema.SAMPLE_COLUMNS` / `EVENT_COLUMNS` are the columns everywhere they appear."""
    import pyarrow.parquet as pq
    import sqlalchemy

    from study.record.export import export_database

    db, _ = study_db
    engine = database.open_engine(db)
    names = [c["name"] for c in sqlalchemy.inspect(engine).get_columns("samples")]
    assert tuple(names) == schema.SAMPLE_COLUMN_NAMES
    events = [c["name"] for c in sqlalchemy.inspect(engine).get_columns("events")]
    assert tuple(events) == schema.EVENT_COLUMN_NAMES
    nullable = {c["name"]: c["nullable"] for c in sqlalchemy.inspect(engine).get_columns("samples")}
    # primary-key columns are NOT NULL either way
    assert nullable == {c.name: c.nullable for c in schema.SAMPLE_COLUMNS}
    trial = _first_trial(engine)
    database.mark_running(
        engine, trial.id, runner="test", protocol_hash=_hash(engine), started_at=schema.utcnow()
    )
    rec = TrialRecorder(engine, trial.id)
    _sample(rec, 0)
    rec.event("grasp", 0.5, "detail")
    # the buffered row is in the declared order: the dict view names every column once
    (row,) = rec.sample_dicts()
    assert tuple(row) == schema.SAMPLE_COLUMN_NAMES and row["trial_id"] == trial.id
    rec.finish(TrialOutcome("success", 0.1))
    engine.dispose()
    export_database(db, tmp_path / "export", formats=("parquet",))
    samples = pq.read_schema(tmp_path / "export" / "samples.parquet")
    assert tuple(samples.names) == schema.SAMPLE_COLUMN_NAMES

    def arrow(sql_type) -> str:
        for kind, name in ((sqlalchemy.Boolean, "bool"), (sqlalchemy.Integer, "int64")):
            if isinstance(sql_type, kind):
                return name
        return "double" if isinstance(sql_type, sqlalchemy.Float) else "string"

    for spec, field in zip(schema.SAMPLE_COLUMNS, samples, strict=True):
        assert str(field.type) == arrow(spec.type), (spec.name, field.type)
    assert tuple(pq.read_schema(tmp_path / "export" / "events.parquet").names) == (
        schema.EVENT_COLUMN_NAMES
    )

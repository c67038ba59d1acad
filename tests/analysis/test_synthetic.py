"""The synthetic databases have the platform's schema: its tables, its columns, its checks."""

import sqlite3
from pathlib import Path

import pandas as pd
import pytest
import sqlalchemy as sa

from analysis.synthetic import SyntheticConfig, make_synthetic_tables, write_tables
from study.record.database import check_schema, make_engine
from study.record.schema import (
    EVENT_COLUMN_NAMES,
    SAMPLE_COLUMN_NAMES,
    SCHEMA_VERSION,
    Base,
    samples_table,
)

Tables = dict[str, pd.DataFrame]


def test_synthetic_database_passes_the_platforms_schema_check(small_db: str) -> None:
    engine = sa.create_engine(small_db)
    check_schema(engine)  # raises unless meta, schema_version and every table are there
    inspector = sa.inspect(engine)
    assert set(inspector.get_table_names()) >= set(Base.metadata.tables)
    with engine.connect() as conn:
        version = conn.exec_driver_sql(
            "SELECT value FROM meta WHERE key = 'schema_version'"
        ).scalar_one()
        counts = {
            name: conn.exec_driver_sql(f"SELECT count(*) FROM {name}").scalar_one()
            for name in Base.metadata.tables
        }
    assert version == str(SCHEMA_VERSION)
    empty = {"responses", "response_items", "stations"}  # no questionnaires, no station
    assert all(n > 0 for name, n in counts.items() if name not in empty), counts
    assert all(counts[name] == 0 for name in empty), counts
    assert counts["studies"] == counts["protocols"] == 1


def test_samples_and_events_have_exactly_the_declared_columns_in_order(small_db: str) -> None:
    inspector = sa.inspect(sa.create_engine(small_db))
    assert [c["name"] for c in inspector.get_columns("samples")] == list(SAMPLE_COLUMN_NAMES)
    assert [c["name"] for c in inspector.get_columns("events")] == list(EVENT_COLUMN_NAMES)
    assert list(samples_table.c.keys()) == list(SAMPLE_COLUMN_NAMES)


def test_frames_have_every_table_with_its_columns_in_order(small_tables: Tables) -> None:
    assert set(small_tables) == set(Base.metadata.tables)
    for name, frame in small_tables.items():
        assert list(frame.columns) == list(Base.metadata.tables[name].c.keys()), name
    samples = small_tables["samples"]
    assert samples["robot_vx"].isna().all() and samples["extras"].isna().all()  # no policy ran
    assert (samples["alpha"] == 0.0).all() and (samples["f_inv_xx"] == 1.0).all()


def test_rows_satisfy_foreign_keys_and_checks_when_enforced(tmp_path: Path) -> None:
    # The platform's engine turns SQLite's foreign keys on: every insert is checked.
    tables = make_synthetic_tables(SyntheticConfig(n_participants=2, n_sets=1, seed=5))
    engine = write_tables(make_engine(tmp_path / "fk.db"), tables)
    check_schema(engine)
    with sqlite3.connect(tmp_path / "fk.db") as conn:
        assert conn.execute("PRAGMA foreign_key_check").fetchall() == []
        assert conn.execute("PRAGMA integrity_check").fetchall() == [("ok",)]


def test_write_tables_refuses_rows_that_break_the_schema(
    small_tables: Tables, tmp_path: Path
) -> None:
    orphans = dict(small_tables, trials=small_tables["trials"].iloc[1:])  # trial 1's samples stay
    with pytest.raises(ValueError, match="foreign key"):
        write_tables(f"sqlite:///{tmp_path / 'orphans.db'}", orphans)
    extra = dict(small_tables, trials=small_tables["trials"].assign(colour="red"))
    with pytest.raises(ValueError, match="colour"):
        write_tables(f"sqlite:///{tmp_path / 'extra.db'}", extra)

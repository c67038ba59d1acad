"""Export the study database as CSV and Parquet, one file per table.

Every row is exported, aborted attempts and practice trials included (the
columns ``status`` and ``practice`` tell them apart; see `study.record.schema`).
Rows stream in chunks, so a full study (about 1.5 million samples) never
sits in memory at once; Parquet columns get their types from the declared
schema (`study.record.schema`), not from the first chunk.

Example::

    from study.record.export import export_database
    export_database("study.db", "export", formats=("csv", "parquet"))
"""

from __future__ import annotations

import csv
import datetime as dt
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
from sqlalchemy import Boolean, DateTime, Float, Integer, Table, func, select

from study.record import database as storage
from study.record import schema as db_schema

#: Exported tables in this order.
EXPORT_TABLES = (
    "studies",
    "protocols",
    "environments",
    "participants",
    "trials",
    "events",
    "samples",
)
FORMATS = ("csv", "parquet")
CHUNK_ROWS = 50_000


@dataclass(frozen=True)
class ExportedTable:
    table: str
    rows: int
    paths: tuple[Path, ...]


def _arrow_type(column: Any) -> pa.DataType:
    t = column.type
    if isinstance(t, Boolean):
        return pa.bool_()
    if isinstance(t, Integer):
        return pa.int64()
    if isinstance(t, Float):
        return pa.float64()
    if isinstance(t, DateTime):
        return pa.timestamp("us")
    return pa.string()


def _csv_value(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, dt.datetime):
        return v.isoformat()
    if isinstance(v, float):
        return repr(v)
    return v


def export_database(
    db: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    formats: Sequence[str] = FORMATS,
    progress: Callable[[str, int, int], None] | None = None,
) -> list[ExportedTable]:
    """Write every table of the study database ``db`` into ``out_dir`` in ``formats``.

    ``progress(table, rows_done, rows_total)`` is called after each chunk.
    """
    for f in formats:
        if f not in FORMATS:
            raise ValueError(f"export format must be csv or parquet, got {f!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    engine = storage.open_engine(db)
    results = []
    try:
        with engine.connect() as conn:
            for name in EXPORT_TABLES:
                table: Table = db_schema.Base.metadata.tables[name]
                total = conn.execute(select(func.count()).select_from(table)).scalar_one()
                order = list(table.primary_key.columns) or list(table.columns)
                columns = [c.name for c in table.columns]
                arrow_schema = pa.schema([pa.field(c.name, _arrow_type(c)) for c in table.columns])
                paths: list[Path] = []
                csv_file = None
                writer = None
                parquet = None
                try:
                    if "csv" in formats:
                        paths.append(out / f"{name}.csv")
                        csv_file = paths[-1].open("w", newline="", encoding="utf-8")
                        writer = csv.writer(csv_file, lineterminator="\n")
                        writer.writerow(columns)
                    if "parquet" in formats:
                        paths.append(out / f"{name}.parquet")
                        parquet = pq.ParquetWriter(paths[-1], arrow_schema)
                    done = 0
                    result = conn.execution_options(yield_per=CHUNK_ROWS).execute(
                        select(table).order_by(*order)
                    )
                    for chunk in result.partitions():
                        if writer is not None:
                            writer.writerows([_csv_value(v) for v in row] for row in chunk)
                        if parquet is not None:
                            arrays = {c: [row[i] for row in chunk] for i, c in enumerate(columns)}
                            parquet.write_table(pa.Table.from_pydict(arrays, schema=arrow_schema))
                        done += len(chunk)
                        if progress is not None:
                            progress(name, done, total)
                    if parquet is not None and done == 0:
                        parquet.write_table(arrow_schema.empty_table())
                    if progress is not None and done == 0:
                        progress(name, 0, 0)
                finally:
                    if csv_file is not None:
                        csv_file.close()
                    if parquet is not None:
                        parquet.close()
                results.append(ExportedTable(name, done, tuple(paths)))
    finally:
        engine.dispose()
    return results

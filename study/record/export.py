"""Export the study database as CSV and Parquet, one file per table, or for robot learning.

The formats: ``csv`` and ``parquet`` write every table (`EXPORT_TABLES`);
``hdf5`` writes the completed trials as one robomimic dataset,
``robomimic.hdf5`` (`study.record.export_hdf5`, which needs h5py). The
default is csv and parquet.

In the tables every row is exported, aborted attempts and practice trials
included (the columns ``status`` and ``practice`` tell them apart; see
`study.record.schema`), and so are the questionnaire answers
(``responses`` and ``response_items``; ``responses.source`` marks the
simulated ones). ``stations`` is not exported: it is the stations'
operational state, not study data. Rows stream in chunks, so a full study
(about 1.5 million samples) never sits in memory at once; Parquet columns get their
types from the declared schema (`study.record.schema`), not from the first
chunk. The hdf5 file holds one trial's samples in memory at a time.

The files are written into a temporary folder beside ``out_dir`` and swapped
in when every table is written: an export that fails or is interrupted
leaves ``out_dir`` as it was, and one that succeeds leaves only its own
files (none of an earlier export). A folder that is not empty is replaced
only with ``force`` and only if it holds nothing but an earlier export's
files (`export_file_names`).

Example::

    from study.record.export import export_database
    export_database("study.db", "export", formats=("csv", "parquet"))
    export_database("study.db", "demos", formats=("hdf5",))  # demos/robomimic.hdf5
"""

from __future__ import annotations

import csv
import datetime as dt
import os
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
from sqlalchemy import Boolean, DateTime, Float, Integer, Table, func, select

from study.errors import OutputPathError, OutputWriteError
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
    "responses",
    "response_items",
)
#: Formats of the tables, one file per table each.
TABLE_FORMATS = ("csv", "parquet")
#: Every format: the tables', and ``hdf5`` (the completed trials for robomimic).
FORMATS = (*TABLE_FORMATS, "hdf5")
#: What an export writes when no format is given.
DEFAULT_FORMATS = TABLE_FORMATS
CHUNK_ROWS = 50_000


@dataclass(frozen=True)
class ExportedTable:
    """One table written (``demos`` None), or the robomimic file (``rows`` are its samples)."""

    table: str
    rows: int
    paths: tuple[Path, ...]
    demos: int | None = None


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


def export_file_names() -> frozenset[str]:
    """Every file name an export writes (``trials.csv``, ``trials.parquet``, ..., the hdf5 file)."""
    from study.record.export_hdf5 import HDF5_FILE

    return frozenset({*(f"{t}.{f}" for t in EXPORT_TABLES for f in TABLE_FORMATS), HDF5_FILE})


def check_out_dir(out_dir: str | os.PathLike[str], *, force: bool = False) -> None:
    """Raise unless ``out_dir`` may receive an export (see the module docstring)."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise OutputPathError(f"--out {out} is a file; give a folder")
    parent = out.absolute().parent
    if not parent.is_dir():
        raise OutputPathError(f"--out {out}: the folder {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputWriteError(
            f"--out {out}: its folder {parent} is not writable (the export is written beside"
            " it first, then moved in place)"
        )
    if not out.is_dir():
        return
    present = sorted(p.name for p in out.iterdir())
    if not present:
        return
    if not force:
        raise OutputWriteError(
            f"--out {out} is not empty ({len(present)} entries, e.g. {present[0]}); pass"
            " --force to replace an earlier export there, or give a new folder"
        )
    foreign = [name for name in present if name not in export_file_names()]
    if foreign:
        raise OutputWriteError(
            f"--out {out} holds files that are not an export ({', '.join(foreign[:3])}"
            f"{' ...' if len(foreign) > 3 else ''}); --force replaces only an earlier export:"
            " give a new or empty folder"
        )


def export_database(
    db: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    formats: Sequence[str] = DEFAULT_FORMATS,
    progress: Callable[[str, int, int], None] | None = None,
    force: bool = False,
    valid_fraction: float | None = None,
) -> list[ExportedTable]:
    """Write the study database ``db`` into ``out_dir`` in ``formats`` (module docstring).

    ``progress(table, rows_done, rows_total)`` is called after each chunk of
    a table, and ``progress("robomimic.hdf5", trials_done, trials_total)``
    after each trial of the hdf5 file. A non-empty ``out_dir`` raises
    `OutputWriteError` unless ``force`` (and it holds only an earlier
    export); so does ``hdf5`` without h5py. ``valid_fraction``: the share of
    the hdf5 file's demos in ``mask/valid`` (default
    `study.record.export_hdf5.VALID_FRACTION`). The returned paths are in
    ``out_dir``.
    """
    from study.record import export_hdf5

    for f in formats:
        if f not in FORMATS:
            raise ValueError(f"export format must be one of {', '.join(FORMATS)}, got {f!r}")
    if "hdf5" in formats:
        export_hdf5.require_h5py()
    out = Path(out_dir)
    check_out_dir(out, force=force)
    engine = storage.open_engine(db)
    tmp = out.absolute().parent / f".{out.name}.export-{os.getpid()}.tmp"
    try:
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        tables = [f for f in TABLE_FORMATS if f in formats]
        results = _write_tables(engine, tmp, tables, progress) if tables else []
        if "hdf5" in formats:
            fraction = export_hdf5.VALID_FRACTION if valid_fraction is None else valid_fraction
            written = export_hdf5.write_robomimic(
                engine, tmp / export_hdf5.HDF5_FILE, valid_fraction=fraction, progress=progress
            )
            results.append(
                ExportedTable("robomimic", written.samples, (written.path,), written.demos)
            )
        _swap_in(tmp, out)
    except OSError as e:
        raise OutputWriteError(f"cannot write the export to {out}: {e.strerror or e}") from e
    finally:
        engine.dispose()
        shutil.rmtree(tmp, ignore_errors=True)
    return [
        ExportedTable(r.table, r.rows, tuple(out / p.name for p in r.paths), r.demos)
        for r in results
    ]


def _swap_in(tmp: Path, out: Path) -> None:
    """Put the finished export ``tmp`` where ``out`` is, the earlier one removed."""
    if not out.exists():
        tmp.rename(out)
        return
    old = out.absolute().parent / f".{out.name}.old-{os.getpid()}"
    shutil.rmtree(old, ignore_errors=True)
    out.rename(old)
    try:
        tmp.rename(out)
    except OSError:
        old.rename(out)  # put the earlier export back
        raise
    shutil.rmtree(old, ignore_errors=True)


def _write_tables(
    engine: Any,
    out: Path,
    formats: Sequence[str],
    progress: Callable[[str, int, int], None] | None,
) -> list[ExportedTable]:
    results = []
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
    return results

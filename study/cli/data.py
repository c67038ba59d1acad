"""``study export`` and ``study analyze``: the database as files, and the paper's analysis of it."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn

from analysis.cli import analyze_command
from study import errors
from study.cli.common import DbOption, fail, make_console
from study.record.database import DEFAULT_DB

app = typer.Typer()


@app.command()
def export(
    db: DbOption = DEFAULT_DB,
    out: Annotated[
        Path, typer.Option(help="Directory for the exported files.", file_okay=False)
    ] = Path("export"),
    fmt: Annotated[
        list[str] | None,
        typer.Option("--format", help="csv, parquet, or both (repeat the option)."),
    ] = None,
) -> None:
    """Export every table (trials, samples, events, ...) as CSV and Parquet.

    Example: study export --db study.db --out export/ --format csv --format parquet
    """
    from study.record.export import FORMATS, export_database

    formats = tuple(fmt) if fmt else FORMATS
    for f in formats:
        if f not in FORMATS:
            make_console(stderr=True).print(f"error: --format must be csv or parquet, got {f!r}")
            raise typer.Exit(code=2)
    progress = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        console=make_console(stderr=True),
        transient=True,
        disable=not sys.stderr.isatty(),
    )
    tasks: dict[str, TaskID] = {}

    def tick(table: str, done: int, total: int) -> None:
        if table not in tasks:
            tasks[table] = progress.add_task(table, total=total)
        progress.update(tasks[table], completed=done)

    try:
        with progress:
            exported = export_database(db, out, formats=formats, progress=tick)
    except errors.Error as e:
        fail(e)
    console = make_console()
    for t in exported:
        files = ", ".join(str(p) for p in t.paths)
        console.print(f"{t.table}: {t.rows} rows -> {files}", markup=False)


app.command("analyze")(analyze_command)

"""``study export`` and ``study analyze``: the database as files, and the paper's analysis of it."""

from __future__ import annotations

import functools
import shlex
import sys
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn

from analysis.cli import analyze_command, run_analyze
from study import errors
from study.cli.common import (
    EXIT_INTERRUPTED,
    DbOption,
    fail,
    make_console,
    open_db_or_fail,
    output_dir_or_fail,
)
from study.record.database import DEFAULT_DB

app = typer.Typer()


class ExportFormat(StrEnum):
    """``study export --format`` (`study.record.export.FORMATS`)."""

    csv = "csv"
    parquet = "parquet"
    hdf5 = "hdf5"


@app.command()
def export(
    db: DbOption = DEFAULT_DB,
    out: Annotated[
        Path, typer.Option(help="Directory for the exported files.", file_okay=False)
    ] = Path("export"),
    fmt: Annotated[
        list[ExportFormat] | None,
        typer.Option(
            "--format",
            help="csv or parquet: every table, one file each; hdf5: the completed trials as"
            " one robomimic dataset, robomimic.hdf5 (needs h5py: pip install"
            " 'ngsc-study[learning]'). Repeat the option for several; default csv and parquet.",
        ),
    ] = None,
    valid_fraction: Annotated[
        float,
        typer.Option(
            "--valid-fraction",
            min=0.0,
            max=1.0,
            help="hdf5: the share of the demos in mask/valid (a trial's side is fixed by a"
            " hash of its participant and schedule index; the rest are in mask/train).",
        ),
    ] = 0.1,
    force: Annotated[
        bool,
        typer.Option(
            "--force",
            help="Replace an earlier export in a folder that is not empty (only an export's"
            " files may be there; none of them is left behind).",
        ),
    ] = False,
) -> None:
    """Export every table (trials, samples, events, ...) as CSV and Parquet, or for robomimic.

    Reads only (a read-only database or folder works). The files are written
    beside --out first and moved in place at the end, so an interrupted or
    failed export changes nothing, and a folder that is not empty is refused
    unless --force.

    --format hdf5 writes robomimic.hdf5 in robomimic's dataset layout: one
    demo per completed trial (practice trials and timeouts included and
    marked, aborted attempts left out), the executed command as the actions,
    the gripper pose, the user's command and the controller's internals as
    observations, the trial's method, participant and outcome as the demo's
    attributes, and filter keys per method, participant, environment,
    outcome and train/valid (study.record.export_hdf5 has the layout).

    Example: study export --db study.db --out export/ --format csv --format parquet

    Example: study export --db study.db --out demos/ --format hdf5
    """
    from study.record.export import DEFAULT_FORMATS, check_out_dir, export_database

    formats = tuple(dict.fromkeys(f.value for f in fmt)) if fmt else DEFAULT_FORMATS
    url = open_db_or_fail(db, "read")
    try:
        check_out_dir(out, force=force)
    except errors.Error as e:
        fail(e)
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
            exported = export_database(
                url,
                out,
                formats=formats,
                progress=tick,
                force=force,
                valid_fraction=valid_fraction,
            )
    except KeyboardInterrupt:
        given = [arg for f in fmt or () for arg in ("--format", f.value)]
        again = shlex.join(["study", "export", "--db", db, "--out", str(out), *given])
        make_console(stderr=True).print(
            f"interrupted: nothing was exported, {out} is as it was; run `{again}` again",
            markup=False,
        )
        raise typer.Exit(code=EXIT_INTERRUPTED) from None
    except errors.Error as e:
        fail(e)
    console = make_console()
    for t in exported:
        files = ", ".join(str(p) for p in t.paths)
        if t.demos is None:
            console.print(f"{t.table}: {t.rows} rows -> {files}", markup=False)
        else:
            console.print(f"{t.table}: {t.demos} demos, {t.rows} samples -> {files}", markup=False)


@functools.wraps(analyze_command)
def analyze(*args: Any, **kwargs: Any) -> None:
    # `analysis.cli.analyze_command` with the database checked and opened as every other
    # command opens it (read-only when its file or folder is), and --out checked first
    db = kwargs.get("db", DEFAULT_DB)
    kwargs["db"] = open_db_or_fail(db, "read")
    out = kwargs.get("out")
    if isinstance(out, Path):
        output_dir_or_fail(out, "--out")
    try:
        run_analyze(*args, **kwargs)
    except KeyboardInterrupt:
        make_console(stderr=True).print(
            f"interrupted: the report in {out} is incomplete (the database is unchanged);"
            " run the same `study analyze` again",
            markup=False,
        )
        raise typer.Exit(code=EXIT_INTERRUPTED) from None
    except (typer.Exit, typer.BadParameter):
        raise
    except Exception as e:  # analysis errors, database errors: one line, the --db as given
        fail(e)


app.command("analyze")(analyze)

"""``study sweep`` and ``study sweep-report``: simulated cohorts over a grid, on Dask."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from study import errors
from study.cli.common import (
    EXIT_INTERRUPTED,
    command_line,
    fail,
    make_console,
    output_dir_or_fail,
)

app = typer.Typer()


@app.command("sweep")
def sweep(
    ctx: typer.Context,
    sweep_file: Annotated[
        Path,
        typer.Argument(
            help="The sweep file (TOML): base protocol, [fixed] settings, [grid], replicates.",
            show_default=False,
        ),
    ],
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            file_okay=False,
            help="Folder of the sweep: manifest.json, cells/<cell>/<replicate>/study.db, report/."
            " An existing sweep there is resumed.",
        ),
    ],
    workers: Annotated[
        int,
        typer.Option(
            "--workers",
            min=1,
            help="Worker processes of the local Dask cluster (one participant each at a time).",
        ),
    ] = 2,
    scheduler: Annotated[
        str | None,
        typer.Option(
            "--scheduler",
            help="Address of an existing Dask scheduler (tcp://HOST:PORT) instead of a local"
            " cluster; its workers need this package installed, not this disk.",
        ),
    ] = None,
    report: Annotated[
        bool,
        typer.Option("--report/--no-report", help="Write the sweep report at the end."),
    ] = True,
) -> None:
    """Run simulated cohorts for every cell of a grid of protocol settings, on Dask.

    Each cell of the grid, with each replicate seed, is one cohort: a whole
    dry-run of the cell's protocol (cells/<cell>/<replicate>/protocol.toml,
    the same samples and questionnaire answers as `study dry-run --protocol`
    of that file). Each participant is one task. Workers on this machine
    write its trials and answers into the cohort's study.db as they
    complete, as a dry-run's workers do; workers elsewhere return them, and
    this process stores them. Run the same command again to resume.

    Example: study sweep sweep.toml --out sweeps/ng-floor --workers 2
    """
    from study.runtime.sweep import _check_folder, dask_client, load_sweep, run_sweep, summary_lines

    try:
        plan = load_sweep(sweep_file)
    except errors.Error as e:
        fail(e)
    command = command_line(ctx)
    console = make_console()
    progress = Progress(
        TextColumn("participants"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        console=make_console(stderr=True),
    )
    task = progress.add_task("participants", total=None)

    def tick(done: int, total: int) -> None:
        progress.update(task, completed=done, total=total)

    try:
        _check_folder(plan, out)  # before a cluster starts
        # the cluster first: an unreachable scheduler is one line, with no progress bar
        with dask_client(scheduler, workers, console.print) as client:
            output_dir_or_fail(out, "--out")
            with progress:
                result = run_sweep(
                    plan,
                    out,
                    client=client,
                    progress=tick,
                    echo=lambda msg: progress.console.print(msg, markup=False),
                )
    except KeyboardInterrupt:
        make_console(stderr=True).print(
            f"interrupted: what was stored stays; resume with `{command}`", markup=False
        )
        raise typer.Exit(code=EXIT_INTERRUPTED) from None
    except errors.Error as e:
        fail(e)
    for line in summary_lines(result):
        console.print(line, markup=False)
    if report:
        _report(out, console)
    if result.errors or not result.complete:
        raise typer.Exit(code=1)


@app.command("sweep-report")
def sweep_report(
    sweep_dir: Annotated[
        Path,
        typer.Argument(help="The folder of a sweep (`study sweep --out`).", show_default=False),
    ],
    out: Annotated[
        Path | None,
        typer.Option("--out", file_okay=False, help="Folder of the report (default DIR/report)."),
    ] = None,
) -> None:
    """Write the report of a sweep: Table I per cell, effects and p across the grid, orderings.

    Example: study sweep-report sweeps/ng-floor
    """
    if out is not None:
        output_dir_or_fail(out, "--out")
    _report(sweep_dir, make_console(), out)


def _report(sweep_dir: Path, console: Any, out: Path | None = None) -> None:
    from analysis import errors as analysis_errors
    from analysis.sweep import sweep_report as write_report

    try:
        result = write_report(sweep_dir, out)
    except (errors.Error, analysis_errors.Error) as e:
        fail(e)
    console.print(result.summary, markup=False)
    console.print(f"report: {result.report_path}", markup=False)

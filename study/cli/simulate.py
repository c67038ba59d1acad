"""``study dry-run``: the whole study with simulated participants, then its analysis."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

from study import errors
from study.cli.common import ProtocolOption, fail, make_console, protocol_or_fail
from study.config.protocol import DEFAULT_PROTOCOL

app = typer.Typer()


@app.command("dry-run")
def dry_run(
    protocol: ProtocolOption = DEFAULT_PROTOCOL,
    out: Annotated[
        Path,
        typer.Option("--out", file_okay=False, help="Folder for the database and the report."),
    ] = Path("dry-run"),
    db: Annotated[
        str | None,
        typer.Option(
            "--db",
            help="Database (default <out>/study.db); an existing dry-run database is resumed.",
        ),
    ] = None,
    participants: Annotated[
        int | None,
        typer.Option("--participants", min=1, help="Simulated participants (default: protocol's)."),
    ] = None,
    sets: Annotated[
        int | None,
        typer.Option("--sets", min=1, help="Sets per participant (default: the protocol's)."),
    ] = None,
    workers: Annotated[
        int, typer.Option("--workers", min=1, help="Participants run in parallel processes.")
    ] = 2,
    allow_unbalanced: Annotated[
        bool,
        typer.Option("--allow-unbalanced", help="Run a participant count that cannot be balanced."),
    ] = False,
    analysis: Annotated[
        bool, typer.Option("--analysis/--no-analysis", help="Analyse the database at the end.")
    ] = True,
) -> None:
    """Run the whole study with simulated participants, then analyse it and print Table I.

    Uses the real schedule, trial runner (headless PyBullet), storage and
    analysis; only the person is simulated (study/participants/). Run it
    again with the same --db to resume after an interruption.

    Example: study dry-run --participants 4 --sets 1 --out dry-run/
    """
    from study.runtime.dryrun import dry_run as run_dry
    from study.runtime.dryrun import safety_summary

    pf = protocol_or_fail(protocol)
    console = make_console()
    progress = Progress(
        TextColumn("trials"), BarColumn(), MofNCompleteColumn(), console=make_console(stderr=True)
    )
    task = progress.add_task("trials", total=None)

    def tick(done: int, total: int) -> None:
        progress.update(task, completed=done, total=total)

    try:
        with progress:
            result = run_dry(
                pf,
                out,
                db=db,
                participants=participants,
                sets=sets,
                workers=workers,
                allow_unbalanced=allow_unbalanced,
                analyze=analysis,
                progress=tick,
                echo=lambda msg: progress.console.print(msg, markup=False),
            )
    except errors.Error as e:
        fail(e)
    failed = [r for r in result.participants if r.error]
    completed = sum(r.completed for r in result.participants)
    console.print(
        f"{completed} trials completed in {result.wall_time_s:.0f} s"
        f" ({len(result.participants)} participants, {workers} workers)",
        markup=False,
    )
    if result.report is not None:
        table = result.report.out_dir / "table1.md"
        if table.exists():
            console.print(table.read_text(), markup=False)
        for line in safety_summary(result.report):
            console.print(line, markup=False)
        console.print(f"report: {result.report.report_path}", markup=False)
    if failed:
        raise typer.Exit(code=1)

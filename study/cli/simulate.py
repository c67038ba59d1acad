"""``study dry-run``: the whole study with simulated participants, then its analysis."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

from study import errors
from study.cli.common import (
    EXIT_INTERRUPTED,
    ProtocolOption,
    command_line,
    fail,
    make_console,
    open_db_or_fail,
    output_dir_or_fail,
    population_or_fail,
    protocol_or_fail,
)
from study.config.protocol import DEFAULT_PROTOCOL

app = typer.Typer()


@app.command("dry-run")
def dry_run(
    ctx: typer.Context,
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
    population: Annotated[
        Path | None,
        typer.Option(
            "--population",
            dir_okay=False,
            help="A TOML file whose [simulation.population] table replaces the protocol's"
            " tables of the traits it names (e.g. what study calibrate writes).",
        ),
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
    traits = None if population is None else population_or_fail(population)
    output_dir_or_fail(out, "--out")
    if traits is not None:  # its values are checked as the protocol's, before anything runs
        from study.runtime.dryrun import protocol_with_overrides

        try:
            protocol_with_overrides(pf, out, participants, sets, traits)
        except errors.Error as e:
            fail(e)
    target = db if db is not None else str(out / "study.db")
    url = open_db_or_fail(target, "write" if _exists(target) else "create")
    busy = _in_use_by(url)
    if busy:
        fail(
            errors.DryRunError(
                f"{target} is in use: {busy}; wait for it to finish or stop it, then run this"
                " again to resume"
            )
        )
    command = command_line(ctx)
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
                db=url if db is not None else None,
                participants=participants,
                sets=sets,
                population=traits,
                workers=workers,
                allow_unbalanced=allow_unbalanced,
                analyze=analysis,
                progress=tick,
                echo=lambda msg: progress.console.print(_dry_run_hint(msg), markup=False),
            )
    except KeyboardInterrupt:
        make_console(stderr=True).print(
            f"interrupted: nothing is left running; resume with `{command}`", markup=False
        )
        raise typer.Exit(code=EXIT_INTERRUPTED) from None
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


def _exists(db: str) -> bool:
    """Whether ``db`` is a SQLite file that exists (a URL counts as existing: it is resumed)."""
    if "://" in db:
        return not db.startswith("sqlite:///") or Path(db.removeprefix("sqlite:///")).exists()
    return Path(db).exists()


def _in_use_by(url: str) -> str | None:
    """Which live process of this computer runs trials in the database (another dry-run)."""
    import os
    import socket

    from sqlalchemy import create_engine, inspect, text

    from study.record.database import pid_alive

    if _sqlite_missing(url):
        return None
    engine = create_engine(url)
    try:
        if "trials" not in inspect(engine).get_table_names():
            return None
        with engine.connect() as conn:
            rows = conn.execute(
                text("SELECT DISTINCT pid, host FROM trials WHERE status = 'running'")
            ).all()
    except Exception:  # the dry-run itself says what is wrong with the database
        return None
    finally:
        engine.dispose()
    here = socket.gethostname()
    for pid, host in rows:
        if host == here and pid is not None and pid != os.getpid() and pid_alive(int(pid)):
            return f"process {pid} (another dry-run or `study run`) is running its trials"
    return None


def _sqlite_missing(url: str) -> bool:
    prefix = "sqlite:///"
    return url.startswith(prefix) and not Path(url.removeprefix(prefix)).exists()


def _dry_run_hint(message: str) -> str:
    """A message of the dry-run's workers with the hints a dry-run's user can follow.

    `study.record.database.recover_running` ends its refusal with ``study
    run``'s hint (``pass --recover``); the dry-run has no such option.
    """
    return message.replace(
        "pass --recover to store it as aborted",
        "stop that process (another dry-run or `study run` on this database) and resume",
    )

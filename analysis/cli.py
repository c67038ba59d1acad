"""The ``analyze`` command, ready to be registered on the ``study`` typer app.

Wiring (in study/cli.py)::

    from analysis.cli import analyze_command
    app.command("analyze")(analyze_command)

Use::

    study analyze --db study.db --out report/ --by-set --by-environment \\
        --exclude-participant "P07=did not follow the instructions" \\
        --exclude-trial "123=joystick fault noted by the experimenter" \\
        --slow-trials exclude
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Annotated, Literal

import typer
from sqlalchemy.exc import SQLAlchemyError

from analysis.errors import AnalysisWarning, Error, InvalidOptionError


def database_url(db: str) -> str:
    """Return a SQLAlchemy URL for ``db``: a URL passes through, a path means a SQLite file."""
    if "://" in db:
        return db
    path = Path(db)
    if not path.is_file():
        raise typer.BadParameter(f"database file not found: {db}", param_hint="--db")
    return f"sqlite:///{path.resolve()}"


def analyze_command(
    db: Annotated[
        str,
        typer.Option(
            "--db", envvar="STUDY_DB", help="Study database: a SQLite file or any SQLAlchemy URL."
        ),
    ] = "study.db",
    out: Annotated[
        Path,
        typer.Option("--out", file_okay=False, help="Folder for the report (created)."),
    ] = Path("report"),
    by_set: Annotated[
        bool, typer.Option("--by-set", help="Also break Table I and statistics down by set.")
    ] = False,
    by_environment: Annotated[
        bool,
        typer.Option("--by-environment", help="Also break them down by environment."),
    ] = False,
    exclude_participant: Annotated[
        list[str] | None,
        typer.Option(
            "--exclude-participant",
            help='Leave a participant out, with the reason: "P07=reason". Repeatable.',
        ),
    ] = None,
    exclude_trial: Annotated[
        list[str] | None,
        typer.Option(
            "--exclude-trial", help='Leave a trial out by id, with the reason: "123=reason".'
        ),
    ] = None,
    exclude_not_run: Annotated[
        bool,
        typer.Option(
            "--exclude-not-run",
            help="Leave out participants with no completed trial yet (a pilot, a study in"
            " progress); the report lists each with that reason.",
        ),
    ] = False,
    failures: Annotated[
        Literal["exclude", "include"],
        typer.Option(
            "--failures", help="Timed-out trials in the metrics: exclude (default) or include."
        ),
    ] = "exclude",
    slow_trials: Annotated[
        Literal["keep", "exclude"],
        typer.Option(
            "--slow-trials",
            help="Trials whose loop ran under 90 % of the protocol's rate over some second"
            " (the robot moved slower than commanded): keep (default; listed and flagged in"
            " the report) or exclude (left out of the metrics, still listed).",
        ),
    ] = "keep",
    missing: Annotated[
        Literal["mixedlm", "refuse"],
        typer.Option(
            "--missing",
            help="Empty participant x method cells: mixedlm (mixed model, default) or refuse.",
        ),
    ] = "mixedlm",
    figures: Annotated[
        bool, typer.Option("--figures/--no-figures", help="Draw the boxplots and trajectories.")
    ] = True,
    figure_width: Annotated[
        Literal["default", "single", "double"],
        typer.Option(
            "--figure-width",
            help="Figure width: default (boxplots one column, 3.5 in; trajectories two, 7.16"
            " in), or single / double for every figure.",
        ),
    ] = "default",
    progress: Annotated[
        bool, typer.Option("--progress/--no-progress", help="Progress bar while loading.")
    ] = True,
) -> None:
    """Write Table I, the Safety table, the ANOVA and post-hoc tables, the figures and report.md.

    Example: study analyze --db study.db --out report/ --by-set

    A pilot or a study in progress: study analyze --db study.db --exclude-not-run

    Without the trials whose loop ran slow: study analyze --db study.db --slow-trials exclude
    """
    try:
        run_analyze(
            db=db,
            out=out,
            by_set=by_set,
            by_environment=by_environment,
            exclude_participant=exclude_participant,
            exclude_trial=exclude_trial,
            exclude_not_run=exclude_not_run,
            failures=failures,
            slow_trials=slow_trials,
            missing=missing,
            figures=figures,
            figure_width=figure_width,
            progress=progress,
        )
    except (Error, SQLAlchemyError) as e:
        # one line, as every `study` command prints an error; 2 for a bad option
        lines = [line.strip() for line in str(e).splitlines() if line.strip()]
        typer.echo(f"error: {' '.join(lines) or type(e).__name__}", err=True)
        raise typer.Exit(code=2 if isinstance(e, InvalidOptionError) else 1) from None


def run_analyze(
    *,
    db: str,
    out: Path,
    by_set: bool = False,
    by_environment: bool = False,
    exclude_participant: list[str] | None = None,
    exclude_trial: list[str] | None = None,
    exclude_not_run: bool = False,
    failures: Literal["exclude", "include"] = "exclude",
    slow_trials: Literal["keep", "exclude"] = "keep",
    missing: Literal["mixedlm", "refuse"] = "mixedlm",
    figures: bool = True,
    figure_width: Literal["default", "single", "double"] = "default",
    progress: bool = True,
) -> None:
    """`analyze_command`'s work, raising its errors (`study analyze` prints them its way)."""
    # Imported here: pandas, statsmodels, pingouin and matplotlib take seconds
    # to import, which every other `study` command would otherwise pay.
    from analysis.report import Exclusion, analyze

    exclusions = [Exclusion.parse("participant", e) for e in exclude_participant or []]
    exclusions += [Exclusion.parse("trial", e) for e in exclude_trial or []]
    with warnings.catch_warnings():
        # echo prints every warning once; the Python copy would repeat it.
        warnings.simplefilter("ignore", AnalysisWarning)
        result = analyze(
            database_url(db),
            out,
            by_set=by_set,
            by_environment=by_environment,
            exclusions=exclusions,
            exclude_not_run=exclude_not_run,
            failures=failures,
            slow_trials=slow_trials,
            missing=missing,
            progress=progress,
            figures=figures,
            figure_width=None if figure_width == "default" else figure_width,
            echo=lambda msg: typer.echo(msg, err=msg.startswith("WARNING")),
        )
    typer.echo(f"Report: {result.report_path}")


app = typer.Typer(help="Analyse a study database.", add_completion=False)
app.command("analyze")(analyze_command)

"""``study calibrate``: fit the simulated participants' population to a pilot or a Table I row."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from study import errors
from study.cli.common import (
    command_line,
    fail,
    make_console,
    open_db_or_fail,
    output_file_or_fail,
    population_or_fail,
    protocol_or_fail,
)
from study.config.protocol import DEFAULT_PROTOCOL

app = typer.Typer()


@app.command("calibrate")
def calibrate(
    ctx: typer.Context,
    db: Annotated[
        str | None,
        typer.Option(
            "--db",
            help="Pilot database (a SQLite file or a URL): fit to its people's completed trials.",
        ),
    ] = None,
    table1: Annotated[
        str | None,
        typer.Option(
            "--table1",
            metavar="FILE|paper",
            help="A Table I as `study analyze` writes it (table1.csv: method, <stat>_mean,"
            " <stat>_sd, <stat>_n): fit to one published row (--method). 'paper' is the"
            " paper's (protocols/ngsc_2020_table1.csv, installed with the package).",
        ),
    ] = None,
    method: Annotated[
        str, typer.Option("--method", help="With --table1: the row fitted to.")
    ] = "DC",
    participants: Annotated[
        int | None,
        typer.Option(
            "--participants", min=2, help="With --table1: participants behind the row (else _n)."
        ),
    ] = None,
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            dir_okay=False,
            help="The population file to write ([simulation.population]); its report, table"
            " and figure go beside it (<name>.md, .csv, .png, .pdf).",
        ),
    ] = Path("population.toml"),
    protocol: Annotated[
        Path | None,
        typer.Option(
            "--protocol",
            dir_okay=False,
            help="Protocol the simulated trials use (environments, methods, controllers) and"
            " whose population gives the traits not fitted. Default: with --db the protocol"
            " the pilot was scheduled under, with --table1 the paper's.",
        ),
    ] = None,
    methods: Annotated[
        str | None,
        typer.Option(
            "--methods",
            help="With --db: only these methods' trials, comma-separated (e.g. DC: direct"
            " control alone fits every trait that does not involve assistance).",
        ),
    ] = None,
    direct_control_from: Annotated[
        Path | None,
        typer.Option(
            "--direct-control-from",
            dir_okay=False,
            help="With --db: a population file fitted earlier (e.g. by `study calibrate"
            " --methods DC` on the same pilot) whose traits without assistance are kept as"
            " they are; only the two traits of assistance are fitted, from the trials of the"
            " methods that predict the goal (NG, LB) against each participant's DC trials."
            " Skips the direct-control stage, most of a calibration's time.",
        ),
    ] = None,
    design_points: Annotated[
        int | None,
        typer.Option(
            "--design-points",
            min=1,
            help="Simulated participants of the emulator's design (default: 6 per coefficient).",
        ),
    ] = None,
    check_participants: Annotated[
        int,
        typer.Option(
            "--check-participants",
            min=2,
            help="With --db: participants of the cohort simulated to check the fit.",
        ),
    ] = 16,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the design and the check.")] = 0,
    workers: Annotated[
        int, typer.Option("--workers", min=1, help="Processes that simulate trials.")
    ] = 2,
) -> None:
    """Fit the simulated participants' population to a pilot (--db) or a Table I row (--table1).

    The population's trait means and one factor on their SDs are fitted by
    simulated method of moments: an emulator of the task's per-trial
    statistics (speed, path length and shape, closest approach, pauses,
    border, approach directions, overshoot, time to grasp) is fitted to
    simulated trials, then the population whose cohort has the pilot's mean
    and SD of each statistic is found; its means are then refined by
    Gauss-Newton on simulated cohorts, which also gives each mean's standard
    error (study/calibration/fit.py, calibrate.py). Timeouts are left out, as
    in Table I. Direct control alone fits every trait that does not involve
    assistance; the pilot's methods that predict the goal (NG, LB) fit the
    two that do (OA's trials are in the check only). Writes the
    population file for `study dry-run --population`, and beside it the
    fit's report (fitted vs calibrated simulation, per statistic), table and
    figure.

    Examples: study calibrate --db pilot.db --out population.toml;
    study calibrate --table1 paper --method DC --out paper-dc.toml
    """
    from study.calibration.calibrate import (
        PAPER_TABLE_ONE,
        calibrate_pilot,
        calibrate_table_one,
        read_table_one,
        stored_protocol,
    )
    from study.calibration.report import write_outputs
    from study.runtime.dryrun import protocol_with_overrides

    if (db is None) == (table1 is None):
        fail(errors.CalibrationError("give one of --db (a pilot) or --table1 (a Table I file)"), 2)
    if direct_control_from is not None and db is None:
        fail(errors.CalibrationError("--direct-control-from goes with --db (a pilot)"), 2)
    if out.suffix != ".toml":
        fail(errors.CalibrationError(f"--out must name a .toml file, got {out}"), 2)
    output_file_or_fail(out, "--out")
    console = make_console()
    command_line(ctx)
    try:
        if db is not None:
            url = open_db_or_fail(db, "read")
            pf = protocol_or_fail(protocol) if protocol is not None else stored_protocol(url)
            wanted = None if methods is None else [m.strip() for m in methods.split(",") if m]
            kept = None
            if direct_control_from is not None:
                table = population_or_fail(direct_control_from)
                kept = protocol_with_overrides(
                    pf, out.parent, population=table
                ).population  # validated as `study dry-run --population` validates it
            with _Bars() as bars:
                cal = calibrate_pilot(
                    url,
                    pf,
                    methods=wanted,
                    points=design_points,
                    check_participants=check_participants,
                    seed=seed,
                    workers=workers,
                    progress=bars,
                    source=db,
                    direct_control=kept,
                    direct_control_source=(
                        None if direct_control_from is None else str(direct_control_from)
                    ),
                )
        else:
            assert table1 is not None
            pf = protocol_or_fail(protocol if protocol is not None else DEFAULT_PROTOCOL)
            path = PAPER_TABLE_ONE if table1 == "paper" else Path(table1)
            row = read_table_one(path, method, participants)
            with _Bars() as bars:
                cal = calibrate_table_one(
                    row,
                    pf,
                    points=design_points,
                    seed=seed,
                    workers=workers,
                    progress=bars,
                    source=f"{table1} ({method})",
                )
        paths = write_outputs(cal, out)
    except errors.CalibrationError as e:
        fail(e, 2)
    except errors.Error as e:
        fail(e)
    for r in cal.check.rows:
        console.print(
            f"{r['statistic']:<26} fitted to {r['pilot_mean']:9.2f} ± {r['pilot_sd']:7.2f}"
            f"   simulated {r['simulated_mean']:9.2f} ± {r['simulated_sd']:7.2f}",
            markup=False,
        )
    console.print("wrote " + ", ".join(str(p) for p in paths), markup=False)


class _Bars:
    """Rich progress bars on stderr, one per stage; ``bars(what, total)`` gives its advance."""

    def __enter__(self) -> Any:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
        )

        self.progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            console=make_console(stderr=True),
        )
        self.progress.start()

        def bars(what: str, total: int) -> Any:
            task = self.progress.add_task(what, total=total)
            return lambda n: self.progress.advance(task, n)

        return bars

    def __exit__(self, *exc: object) -> None:
        self.progress.stop()

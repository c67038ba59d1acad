"""``study power``: power curves of the study's tests against the number of participants.

Two routes (`analysis.power`): (b) ``--db`` fits a mixed model to a pilot
database and simulates thousands of studies per second; (a) ``--sweep``
reads the replicate cohorts of a ``study sweep`` over ``design.participants``.
Both given: both routes in one report, side by side. Writes ``power.md``
(ending with what a preregistration needs), ``power.png`` and ``power.csv``
into ``--out``.

The design (methods, environments, sets: the trials per method the
simulated studies have, and the analysis plan) is read from ``--protocol``
if given; otherwise from the sweep's cohort protocol (``--sweep``), or the
protocol stored in the database (``--db``).

Example::

    study power --db pilot.db --out power/ --participants 4:40:4 --simulations 2000
    study power --sweep sweep-n/ --out power/
    study power --db pilot.db --sweep sweep-n/ --out power/ --effect-scale 0.75
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from study.cli.common import (
    EXIT_BAD_INPUT,
    command_line,
    fail,
    make_console,
    open_db_or_fail,
    output_dir_or_fail,
    protocol_or_fail,
)

if TYPE_CHECKING:
    from analysis.power import StudyDesign, Sweep
    from study.config.protocol import ProtocolFile

app = typer.Typer()


@app.command("power")
def power(
    ctx: typer.Context,
    db: Annotated[
        str | None,
        typer.Option(
            "--db", help="Pilot database (a SQLite file or a URL): route (b), the fitted model."
        ),
    ] = None,
    sweep: Annotated[
        Path | None,
        typer.Option(
            "--sweep",
            file_okay=False,
            help="Sweep folder over design.participants (manifest.json): route (a).",
        ),
    ] = None,
    out: Annotated[
        Path, typer.Option("--out", file_okay=False, help="Folder for power.md, .png and .csv.")
    ] = Path("power"),
    participants: Annotated[
        str,
        typer.Option(
            "--participants",
            help="Participant counts of route (b): START:STOP:STEP (STOP included) or 4,8,16.",
        ),
    ] = "4:40:4",
    alpha: Annotated[float, typer.Option("--alpha", help="Level of every test.")] = 0.05,
    target: Annotated[float, typer.Option("--target", help="Power to reach.")] = 0.8,
    simulations: Annotated[
        int,
        typer.Option("--simulations", min=1, help="Simulated studies per count and metric (b)."),
    ] = 2000,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Seed of the simulation (b).")] = 0,
    effect_scale: Annotated[
        float,
        typer.Option(
            "--effect-scale",
            help="Multiply the fitted differences between methods by this (b); 1 = as fitted.",
        ),
    ] = 1.0,
    protocol: Annotated[
        Path | None,
        typer.Option(
            "--protocol",
            dir_okay=False,
            help="Protocol of the planned study (default: the sweep's, else the database's).",
        ),
    ] = None,
) -> None:
    """Power of the GG-corrected rm-ANOVA and the Holm pairwise tests against participants.

    Route (b), --db: per metric a linear mixed model of the pilot's trials
    (participant and participant x method random effects, method means,
    residual), then a parametric bootstrap of whole studies analysed as
    `study analyze` does. Route (a), --sweep: the share of a sweep's complete
    cohorts of each size whose test reached alpha. The report ends with the
    sample size, its justification and the analysis plan for a
    preregistration.

    Example: study power --db pilot.db --out power/ --participants 4:40:4
    """
    from analysis import errors as analysis_errors
    from analysis import power as pw

    if db is None and sweep is None:
        fail("give --db PILOT.db (route b), --sweep DIR (route a), or both", EXIT_BAD_INPUT)
    if not 0.0 < alpha < 1.0:
        fail(f"--alpha must be in (0, 1), got {alpha:g}", EXIT_BAD_INPUT)
    if not 0.0 < target < 1.0:
        fail(f"--target must be in (0, 1), got {target:g}", EXIT_BAD_INPUT)
    if not effect_scale >= 0.0 or effect_scale == float("inf"):
        fail(f"--effect-scale must be a number >= 0, got {effect_scale:g}", EXIT_BAD_INPUT)
    try:
        counts = pw.parse_participants(participants)
        the_sweep = pw.read_sweep(sweep) if sweep is not None else None
    except analysis_errors.Error as e:
        fail(e, EXIT_BAD_INPUT)
    url = None
    if db is not None:
        if "://" not in db and not Path(db).exists():
            fail(f"no database at {db} (--db names the pilot's study database)", EXIT_BAD_INPUT)
        url = open_db_or_fail(db, "read")
    design = _design(protocol, url, the_sweep)
    output_dir_or_fail(out, "--out")
    console = make_console()
    model = model_result = sweep_result = None
    try:
        if url is not None:
            console.print(f"fitting the mixed models to {db} ...", markup=False)
            model = pw.fit_power_model(url, methods=design.methods)
            if effect_scale != 1.0:
                model = model.with_effect_scale(effect_scale)
            total = simulations * len(counts) * len(model.metrics)
            with _bar("simulated studies", total) as tick:
                model_result = pw.simulate_power(
                    model,
                    counts,
                    trials_per_method=design.trials_per_method,
                    alpha=alpha,
                    simulations=simulations,
                    seed=seed,
                    progress=tick,
                )
            console.print(
                f"route (b): {model_result.studies} simulated studies in"
                f" {model_result.seconds:.1f} s ({model_result.studies_per_second:,.0f} per"
                " second)",
                markup=False,
            )
        if the_sweep is not None:
            with _bar("sweep cohorts", len(the_sweep.cohorts)) as tick:
                sweep_result = pw.sweep_power(the_sweep, alpha=alpha, progress=tick)
            console.print(
                f"route (a): {sweep_result.studies} complete cohorts analysed"
                f" ({sweep_result.skipped} skipped)",
                markup=False,
            )
        paths = pw.write_power_report(
            out,
            pw.ReportInputs(
                design=design,
                alpha=alpha,
                target=target,
                model_result=model_result,
                model=model,
                sweep_result=sweep_result,
                sweep=the_sweep,
                simulations=simulations,
                seed=seed,
                command=command_line(ctx),
            ),
        )
    except analysis_errors.NoDataError as e:  # the pilot or the sweep lacks what is needed
        fail(e, EXIT_BAD_INPUT)
    except analysis_errors.Error as e:
        fail(e)
    for line in _summary(paths[0]):
        console.print(line, markup=False)
    console.print("wrote " + ", ".join(str(p) for p in paths), markup=False)


class _bar:
    """A rich progress bar on stderr, yielding the callback that advances it."""

    def __init__(self, what: str, total: int) -> None:
        self.progress = Progress(
            TextColumn(what),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            console=make_console(stderr=True),
        )
        self.task = self.progress.add_task(what, total=total)

    def __enter__(self) -> Any:
        self.progress.start()
        return lambda k: self.progress.advance(self.task, k)

    def __exit__(self, *exc: object) -> None:
        self.progress.stop()


def _summary(report: Path) -> list[str]:
    """The report's sample-size line, for the terminal."""
    lines = report.read_text(encoding="utf-8").splitlines()
    start = lines.index("### Sample size and its justification")
    return [line for line in lines[start + 1 : start + 3] if line.strip()]


def _design(protocol: Path | None, url: str | None, sweep: Sweep | None) -> StudyDesign:
    """The design of the planned study, from --protocol, the sweep or the database (docstring)."""
    if protocol is not None:
        pf = protocol_or_fail(protocol)
        return design_of(pf, f"`{protocol}`")
    if sweep is not None:
        return _sweep_design(sweep)
    assert url is not None
    return _stored_design(url)


def design_of(pf: ProtocolFile, where: str) -> StudyDesign:
    """The `analysis.power.StudyDesign` of a validated protocol."""
    from analysis.power import StudyDesign
    from study.design.schedule import balanced_unit

    p = pf.protocol
    d = p.design
    return StudyDesign(
        methods=tuple(d.methods),
        environments=tuple(d.environments),
        sets=d.sets,
        participants=d.participants,
        balanced_unit=balanced_unit(len(d.methods), len(d.environments)),
        practice_trials_per_method=p.practice.trials_per_method,
        labels={m: p.label(m) for m in d.methods},
        trial_timeout_s=p.timing.trial_timeout_s,
        control_rate_hz=p.timing.control_rate_hz,
        source=f"{p.name} {p.version} (hash {pf.short_hash}), {where}",
    )


def _sweep_design(sweep: Sweep) -> StudyDesign:
    """The design of a sweep's first cohort with a protocol file, else its base protocol + fixed."""
    from study import errors
    from study.config.protocol import load_protocol, parse_protocol_text

    for cohort in sweep.cohorts:
        if cohort.protocol is not None and cohort.protocol.is_file():
            try:
                pf = load_protocol(cohort.protocol)
            except errors.Error as e:
                fail(e, EXIT_BAD_INPUT)
            return design_of(pf, f"`{cohort.protocol}` (participant count varied by the sweep)")
    base = Path(sweep.base_protocol)
    if not sweep.base_protocol or not base.is_file():
        fail(
            f"{sweep.directory}: neither a cohort's protocol.toml nor the base protocol"
            f" {sweep.base_protocol or '(none named)'} can be read; give --protocol FILE",
            EXIT_BAD_INPUT,
        )
    try:
        pf = load_protocol(base)
        data = tomllib.loads(pf.toml_text)
        for key, value in sweep.fixed.items():
            _set(data, key, value)
        import tomli_w

        pf = parse_protocol_text(tomli_w.dumps(data), str(base), f"{base} with the sweep's fixed")
    except errors.Error as e:
        fail(e, EXIT_BAD_INPUT)
    return design_of(pf, f"`{base}` with the sweep's fixed settings")


def _set(data: dict[str, Any], dotted: str, value: Any) -> None:
    *parents, last = dotted.split(".")
    for part in parents:
        data = data.setdefault(part, {})
    data[last] = value


def _stored_design(url: str) -> StudyDesign:
    """The design of the protocol most of the database's participants were scheduled under."""
    from study.runtime.session import stored_protocol

    pf = stored_protocol(url)
    if pf is not None:
        return design_of(pf, f"stored in the database (read from {pf.source_path})")
    fail(
        "the database stores no protocol that can be read (a synthetic database has a"
        " placeholder); give the planned study's --protocol FILE",
        EXIT_BAD_INPUT,
    )

"""The ``study`` command: thin over `study.session`, `study.schedule` and `study.export`.

Exit codes: 0 done; 1 refused or failed (database state, protocol changed,
runner missing, trial aborted); 2 bad input (invalid protocol file, a
participant count that cannot balance, participant ID, usage); 130
interrupted with Ctrl-C (the trial is stored as aborted and runs again on
resume).

Example::

    study schedule --protocol protocols/ngsc_2020.toml --csv schedule.csv
    study init --protocol protocols/ngsc_2020.toml --db study.db
    study run --participant P01 --db study.db
    study status --db study.db
    study export --db study.db --out export/
"""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Annotated, NoReturn

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn
from rich.table import Table

from analysis.cli import analyze_command
from study import errors
from study.protocol import DEFAULT_PROTOCOL, load_protocol
from study.storage import DEFAULT_DB

app = typer.Typer(
    name="study",
    help=(
        "Run, store and export the Natural Gradient Shared Control user study.\n\n"
        "Example: study init --protocol protocols/ngsc_2020.toml && study run --participant P01"
    ),
    no_args_is_help=True,
    add_completion=False,
    rich_markup_mode=None,
)

DbOption = Annotated[
    str,
    typer.Option(
        "--db",
        envvar="STUDY_DB",
        help="Study database: a SQLite file path or any SQLAlchemy URL (env STUDY_DB).",
    ),
]
ProtocolOption = Annotated[
    Path,
    typer.Option("--protocol", help="Protocol TOML file.", dir_okay=False),
]


def _console(stderr: bool = False) -> Console:
    return Console(stderr=stderr, highlight=False, soft_wrap=True)


def _fail(error: Exception) -> NoReturn:
    """Print one line for ``error`` and exit with its code (module docstring)."""
    bad_input = isinstance(
        error, errors.ProtocolError | errors.ParticipantIdError | errors.UnbalancedError
    )
    _console(stderr=True).print(f"error: {error}", markup=False)
    raise typer.Exit(code=2 if bad_input else 1)


@app.command()
def schedule(
    protocol: ProtocolOption = DEFAULT_PROTOCOL,
    csv_path: Annotated[
        Path, typer.Option("--csv", help="Write the schedule here as CSV.", dir_okay=False)
    ] = Path("schedule.csv"),
    participants: Annotated[
        int | None,
        typer.Option(help="Override the protocol's participant count (to try counts).", min=1),
    ] = None,
    participant: Annotated[
        str | None, typer.Option(help="Print this participant's trials one per line.")
    ] = None,
    allow_unbalanced: Annotated[
        bool, typer.Option(help="Build a schedule even if the count cannot be balanced.")
    ] = False,
) -> None:
    """Print the counterbalanced schedule as a table, write it as CSV, and show its balance.

    Example: study schedule --protocol protocols/ngsc_2020.toml --csv schedule.csv
    """
    from study.schedule import build_schedule

    try:
        pf = load_protocol(protocol)
        sched = build_schedule(
            pf.protocol, participants=participants, allow_unbalanced=allow_unbalanced
        )
        plan = sched.plan(participant) if participant else None
    except errors.Error as e:
        _fail(e)
    console = _console()
    p = pf.protocol
    console.print(
        f"{p.name} {p.version} (hash {pf.short_hash}): {len(sched.plans)} participants,"
        f" {p.design.sets} sets of {p.design.episodes_per_set} episodes,"
        f" {p.practice.trials_per_method * len(p.design.methods)} practice trials each"
    )
    if plan is not None:
        table = Table("trial", "set", "block", "episode", "method", "label", "environment")
        for t in plan.trials:
            set_name = "practice" if t.practice else str(t.set_index)
            table.add_row(
                str(t.schedule_index),
                set_name,
                str(t.block_index),
                str(t.episode_index),
                t.method,
                t.method_label,
                t.environment,
            )
    else:
        sets = range(1, p.design.sets + 1)
        table = Table("participant", *(f"set {s} methods" for s in sets), "set 1, block 1 envs")
        for pl in sched.plans:
            cells = []
            for s in sets:
                order: list[str] = []
                for t in pl.trials:
                    if t.set_index == s and (not order or order[-1] != t.method):
                        order.append(t.method)
                cells.append(" ".join(order))
            first = [t.environment for t in pl.trials if t.set_index == 1 and t.block_index == 1]
            table.add_row(pl.code, *cells, " ".join(first))
    console.print(table)
    for note in sched.notes:
        console.print(f"warning: {note}", markup=False)
    lines = sched.balance.summary()
    ok = sum(1 for c in sched.balance.checks if c.ok)
    console.print(f"balance: {ok} of {len(sched.balance.checks)} checks hold")
    for line in lines if not sched.balance.balanced else lines[:2]:
        console.print(f"  {line}", markup=False)
    csv_path.write_text(sched.to_csv(), encoding="utf-8")
    console.print(f"wrote {csv_path} ({len(sched.trials)} trials)")


@app.command()
def init(
    protocol: ProtocolOption = DEFAULT_PROTOCOL,
    db: DbOption = DEFAULT_DB,
    allow_unbalanced: Annotated[
        bool, typer.Option(help="Create the study even if the count cannot be balanced.")
    ] = False,
    simulated: Annotated[
        bool, typer.Option(help="Simulated participants (codes S01, S02, ...) for a dry-run.")
    ] = False,
) -> None:
    """Create a study database from a protocol: participants and every scheduled trial.

    Example: study init --protocol protocols/ngsc_2020.toml --db study.db
    """
    from study.session import init_study

    try:
        result = init_study(
            db, load_protocol(protocol), allow_unbalanced=allow_unbalanced, simulated=simulated
        )
    except errors.Error as e:
        _fail(e)
    console = _console()
    console.print(
        f"created {db}: study {result.study_name} (protocol hash {result.protocol_hash[:12]}),"
        f" {result.participants} participants, {result.trials} planned trials",
        markup=False,
    )
    for note in result.schedule.notes:
        console.print(f"warning: {note}", markup=False)
    first = result.schedule.plans[0].code
    console.print(f"next: study run --participant {first} --db {db}", markup=False)


def _window_size(text: str) -> tuple[int, int]:
    """``WIDTHxHEIGHT`` as two integers of at least 64 (exit code 2 otherwise)."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if match is None or min(int(match[1]), int(match[2])) < 64:
        raise typer.BadParameter(
            f"must be WIDTHxHEIGHT in pixels, each at least 64 (e.g. 1280x720), got {text!r}",
            param_hint="--window",
        )
    return int(match[1]), int(match[2])


@app.command()
def run(
    participant: Annotated[
        str, typer.Option(help="Pseudonymous participant ID, e.g. P01 (never a name).")
    ],
    db: DbOption = DEFAULT_DB,
    protocol: Annotated[
        Path | None,
        typer.Option(
            help="Protocol file (default: the file the study was created from).", dir_okay=False
        ),
    ] = None,
    accept_protocol_change: Annotated[
        bool,
        typer.Option(
            help="Run even though the protocol changed since the participant was"
            " scheduled; each trial records the hash it ran under."
        ),
    ] = False,
    max_trials: Annotated[
        int | None, typer.Option(help="Stop after this many trials (a break).", min=1)
    ] = None,
    recover: Annotated[
        bool,
        typer.Option(help="Treat a trial still marked running by another process as dead."),
    ] = False,
    device: Annotated[
        str | None,
        typer.Option(
            "--device",
            envvar="STUDY_DEVICE",
            help="Input device: joystick (default) or keyboard (a pilot without a joystick).",
        ),
    ] = None,
    window: Annotated[
        str,
        typer.Option(
            metavar="WIDTHxHEIGHT",
            help="Size of the participant's window in pixels; make it fit the station's screen.",
        ),
    ] = "1280x800",
    runner: Annotated[str, typer.Option(hidden=True, help="Trial runner (tests only).")] = (
        "pybullet"
    ),
) -> None:
    """Run a participant's next pending trials; after a crash or Ctrl-C it resumes.

    The attempt a crash or Ctrl-C interrupted stays in the database as
    aborted with its reason, and the trial runs again; completed trials
    are never touched.

    Example: study run --participant P01 --db study.db --device keyboard
    """
    from study.runner import load_runner
    from study.session import TrialReport, run_participant, validate_participant_code

    console = _console()
    try:
        validate_participant_code(participant)
        options: dict[str, object] = {}
        if runner == "pybullet":
            width, height = _window_size(window)
            options["window_px"] = (width, height)
            if device is not None:
                options["device"] = device
        trial_runner = load_runner(runner, **options)
    except errors.Error as e:
        _fail(e)
    if runner == "scripted":
        _console(stderr=True).print(
            "warning: scripted runner: synthetic trials without a participant (tests only);"
            " stored with runner 'scripted'",
            markup=False,
        )

    def show(r: TrialReport) -> None:
        kind = "practice" if r.practice else "trial"
        what = r.outcome if r.status == "completed" else r.reason
        attempt = f" attempt {r.attempt}" if r.attempt > 1 else ""
        console.print(
            f"[{r.schedule_index:>2}/{r.schedule_length}] {kind} {r.method_label}"
            f" {r.environment}{attempt}: {r.status} ({what})",
            markup=False,
        )

    try:
        summary = run_participant(
            db,
            participant,
            trial_runner,
            protocol_path=protocol,
            accept_protocol_change=accept_protocol_change,
            max_trials=max_trials,
            recover=recover,
            on_trial=show,
        )
    except KeyboardInterrupt:
        _console(stderr=True).print(
            f"interrupted: the trial is stored as aborted; resume with"
            f" `study run --participant {participant} --db {db}`",
            markup=False,
        )
        raise typer.Exit(code=130) from None
    except errors.Error as e:
        _fail(e)
    if summary.recovered:
        console.print(
            f"{summary.recovered} attempt(s) left running by a dead process were stored as"
            " aborted and run again",
            markup=False,
        )
    if summary.remaining == 0:
        console.print(f"{participant}: every scheduled trial is completed", markup=False)
    else:
        console.print(
            f"{participant}: {summary.completed} completed now, {summary.remaining} remaining,"
            f" next is trial {summary.next_index}",
            markup=False,
        )
    if summary.stopped:
        _console(stderr=True).print(
            f"stopped: {summary.stopped}; it runs again on resume:"
            f" `study run --participant {participant} --db {db}`",
            markup=False,
        )
        raise typer.Exit(code=1)


@app.command()
def status(db: DbOption = DEFAULT_DB) -> None:
    """Show progress per participant and every aborted attempt with its reason.

    Example: study status --db study.db
    """
    from study.session import study_status

    try:
        st = study_status(db)
    except errors.Error as e:
        _fail(e)
    console = _console()
    console.print(f"study {st.study_name} (protocol hash {st.protocol_hash[:12]})", markup=False)
    table = Table("participant", "practice", "trials", "aborted", "running", "next", "protocol")
    for p in st.participants:
        table.add_row(
            p.code,
            f"{p.practice_completed}/{p.practice_scheduled}",
            f"{p.completed}/{p.scheduled}",
            str(p.aborted_attempts),
            str(p.running),
            "done" if p.next_index is None else str(p.next_index),
            "same" if p.protocol_hash == st.protocol_hash else f"changed {p.protocol_hash[:12]}",
        )
    console.print(table)
    if not st.aborted:
        console.print("no aborted attempts")
        return
    # One line per attempt: reasons are long, and a table would wrap them out of shape.
    console.print(f"aborted attempts ({len(st.aborted)}):")
    for a in st.aborted:
        ended = a.ended_at.isoformat(sep=" ", timespec="seconds") if a.ended_at else "?"
        console.print(
            f"  {a.code} trial {a.schedule_index} attempt {a.attempt} ({a.method_label},"
            f" {a.environment}), ended {ended} UTC: {a.reason}",
            markup=False,
        )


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
    from study.export import FORMATS, export_database

    formats = tuple(fmt) if fmt else FORMATS
    for f in formats:
        if f not in FORMATS:
            _console(stderr=True).print(f"error: --format must be csv or parquet, got {f!r}")
            raise typer.Exit(code=2)
    progress = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        console=_console(stderr=True),
        transient=True,
        disable=not sys.stderr.isatty(),
    )
    tasks: dict[str, int] = {}

    def tick(table: str, done: int, total: int) -> None:
        if table not in tasks:
            tasks[table] = progress.add_task(table, total=total)
        progress.update(tasks[table], completed=done)

    try:
        with progress:
            exported = export_database(db, out, formats=formats, progress=tick)
    except errors.Error as e:
        _fail(e)
    console = _console()
    for t in exported:
        files = ", ".join(str(p) for p in t.paths)
        console.print(f"{t.table}: {t.rows} rows -> {files}", markup=False)


app.command("analyze")(analyze_command)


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
    analysis; only the person is simulated (study/participants.py). Run it
    again with the same --db to resume after an interruption.

    Example: study dry-run --participants 4 --sets 1 --out dry-run/
    """
    from study.dryrun import dry_run as run_dry

    console = _console()
    progress = Progress(
        TextColumn("trials"), BarColumn(), MofNCompleteColumn(), console=_console(stderr=True)
    )
    task = progress.add_task("trials", total=None)

    def tick(done: int, total: int) -> None:
        progress.update(task, completed=done, total=total)

    try:
        with progress:
            result = run_dry(
                protocol,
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
        _fail(e)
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
        console.print(f"report: {result.report.report_path}", markup=False)
    if failed:
        raise typer.Exit(code=1)


from study.devices_cli import devices as _devices  # noqa: E402

app.command("devices")(_devices)

# train-policy and policy-figures need torch and matplotlib, which take a few
# seconds to import; every other command would pay for them if their options
# were declared here. These entries hand their arguments (--help included)
# to the commands' own typer apps, imported only when called.
_FORWARD = {"allow_extra_args": True, "ignore_unknown_options": True}


@app.command("train-policy", context_settings=_FORWARD, add_help_option=False)
def train_policy(ctx: typer.Context) -> None:
    """Generate demonstrations, learn V(s) by MaxEnt IOC, train the policy network.

    Example: study train-policy --seed 0 --workers 2 --out ngsc/weights/policy.pt
    """
    from study.train_policy import app as command

    command(args=ctx.args, prog_name="study train-policy")


@app.command("policy-figures", context_settings=_FORWARD, add_help_option=False)
def policy_figures(ctx: typer.Context) -> None:
    """The policy's vector field beside the LWR field, and F^-1 ellipses, as PNG.

    Example: study policy-figures --env E1 --phase pick --out figures/
    """
    from study.policy_figures import app as command

    command(args=ctx.args, prog_name="study policy-figures")


if __name__ == "__main__":
    app()

"""``study run`` and ``study status``: run a participant's trials, and see the study's progress."""

from __future__ import annotations

import re
import shlex
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from study import errors
from study.cli.common import DbOption, fail, make_console, protocol_or_fail
from study.record.database import DEFAULT_DB

app = typer.Typer()


def _window_size(text: str) -> tuple[int, int]:
    """``WIDTHxHEIGHT`` from 64 px up to the station's screen (exit code 2 otherwise).

    The screen is `study.sim.display.screen_size_px`; when it cannot be
    measured (no display, SDL's dummy driver) each side may be up to
    `study.sim.display.MAX_WINDOW_PX` (16384).
    """
    from study.sim import display

    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if match is None or min(int(match[1]), int(match[2])) < display.MIN_WINDOW_PX:
        raise typer.BadParameter(
            f"must be WIDTHxHEIGHT in pixels, each at least {display.MIN_WINDOW_PX}"
            f" (e.g. 1280x720), got {text!r}",
            param_hint="--window",
        )
    size = int(match[1]), int(match[2])
    screen = display.screen_size_px()
    _, (max_w, max_h) = display.window_bounds_px(screen)
    if size[0] > max_w or size[1] > max_h:
        where = (
            f"the screen's {screen[0]}x{screen[1]} px"
            if screen is not None
            else f"{max_w}x{max_h} px (the screen's size is unknown)"
        )
        raise typer.BadParameter(
            f"{size[0]}x{size[1]} does not fit on this station: at most {where}, got {text!r}",
            param_hint="--window",
        )
    return size


def pybullet_log_path(db: str) -> Path:
    """Where ``study run`` puts PyBullet's console output: beside a SQLite database.

    ``study.db`` gives ``study-pybullet.log`` in the same folder; another
    database (a PostgreSQL URL) gives ``logs/pybullet.log`` here. The log is
    appended to.
    """
    from sqlalchemy.engine import make_url

    from study.record.database import resolve_url

    url = make_url(resolve_url(db))
    if url.get_backend_name() == "sqlite" and url.database not in (None, "", ":memory:"):
        path = Path(url.database or "")
        return path.with_name(f"{path.stem}-pybullet.log")
    return Path("logs") / "pybullet.log"


def _command_line(ctx: typer.Context) -> str:
    """The ``study run`` command that was run, quoted for the shell: what resume hints repeat.

    Every option given, typed or from the environment (``STUDY_DB``,
    ``STUDY_DEVICE``), is spelled out, and ``--participant`` and ``--db``
    always, so the line works pasted into another shell.
    """
    args = ["study", ctx.info_name or "run"]
    for param in ctx.command.params:
        name = param.name
        if name is None or param.param_type_name != "option" or not param.opts:
            continue
        value = ctx.params.get(name)
        source = ctx.get_parameter_source(name)
        given = source is not None and source.name not in ("DEFAULT", "DEFAULT_MAP")
        if (not given and name not in ("participant", "db")) or value is None or value is False:
            continue
        if getattr(param, "is_flag", False):
            args.append(param.opts[0])
        else:
            args += [param.opts[0], str(value)]
    return shlex.join(args)


@app.command()
def run(
    ctx: typer.Context,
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
            help="Input device: joystick (default), keyboard (a pilot without a joystick), or"
            " scripted (a script, not a person: a P code needs --allow-scripted).",
        ),
    ] = None,
    window: Annotated[
        str,
        typer.Option(
            metavar="WIDTHxHEIGHT",
            help="Size of the participant's window in pixels, from 64 up to the station's screen.",
        ),
    ] = "1280x800",
    allow_scripted: Annotated[
        bool,
        typer.Option(
            help="Let simulated input (--device scripted) run a person's code (P01); its"
            " trials and the participant are then marked simulated in the database and"
            " the report.",
        ),
    ] = False,
    runner: Annotated[str, typer.Option(hidden=True, help="Trial runner (tests only).")] = (
        "pybullet"
    ),
) -> None:
    """Run a participant's next pending trials; after a crash or Ctrl-C it resumes.

    The attempt a crash or Ctrl-C interrupted stays in the database as
    aborted with its reason, and the trial runs again; completed trials
    are never touched. The device is opened and checked before any trial
    starts: a missing joystick changes nothing in the database.
    Experimenter's messages (which key aborts, a paused trial, a slow loop)
    go to this terminal, never to the participant's window.

    Example: study run --participant P01 --db study.db --device keyboard
    """
    from study.runtime.registry import load_runner
    from study.runtime.session import (
        TrialReport,
        run_participant,
        scheduled_protocol_path,
        validate_participant_code,
    )
    from study.sim.display import require_display

    console = make_console()
    terminal = make_console(stderr=True)
    command = _command_line(ctx)

    def tell(message: str) -> None:
        terminal.print(message, markup=False)

    try:
        validate_participant_code(participant)
        if runner == "pybullet" and (device or "joystick") != "scripted":
            require_display()  # before the screen is measured (SDL prints its own complaint)
        window_px = _window_size(window) if runner == "pybullet" else None
        # the file given, or the one the participant was scheduled from, read again
        # now (so an edit is noticed) and compared with the participant's hash
        source = protocol if protocol is not None else scheduled_protocol_path(db, participant)
    except errors.Error as e:
        fail(e)
    pf = protocol_or_fail(Path(source))
    try:
        options: dict[str, object] = {}
        if runner == "pybullet":
            options.update(window_px=window_px, joystick=pf.protocol.joystick)
            options.update(notify=tell, warn=tell)
            # the study's name, not its title (which may name the methods under test)
            options.update(window_title=pf.protocol.name, log_path=pybullet_log_path(db))
            if device is not None:
                options["device"] = device
        trial_runner = load_runner(runner, **options)
    except errors.Error as e:
        fail(e)
    if runner == "scripted":
        tell(
            "warning: scripted runner: synthetic trials without a participant (tests only);"
            " stored with runner 'scripted'"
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
            pf,
            accept_protocol_change=accept_protocol_change,
            max_trials=max_trials,
            recover=recover,
            on_trial=show,
            allow_simulated_input=allow_scripted,
            on_notice=tell,
        )
    except KeyboardInterrupt:
        tell(f"interrupted: the trial is stored as aborted; resume with `{command}`")
        raise typer.Exit(code=130) from None
    except errors.Error as e:
        fail(e)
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
        tell(f"stopped: {summary.stopped}; it runs again on resume: `{command}`")
        raise typer.Exit(code=1)


@app.command()
def status(db: DbOption = DEFAULT_DB) -> None:
    """Show progress per participant, every aborted attempt with its reason, and slow trials.

    A trial is slow when its loop ran under 90 % of the protocol's rate over
    some second (the robot then moved slower than commanded); the analysis
    keeps and flags such trials, or leaves them out (study analyze
    --slow-trials exclude).

    Example: study status --db study.db
    """
    from study.runtime.session import study_status

    try:
        st = study_status(db)
    except errors.Error as e:
        fail(e)
    console = make_console()
    console.print(f"study {st.study_name} (protocol hash {st.protocol_hash[:12]})", markup=False)
    table = Table(
        "participant", "practice", "trials", "aborted", "running", "slow", "next", "protocol"
    )
    for p in st.participants:
        table.add_row(
            p.code,
            f"{p.practice_completed}/{p.practice_scheduled}",
            f"{p.completed}/{p.scheduled}",
            str(p.aborted_attempts),
            str(p.running),
            str(p.slow_trials),
            "done" if p.next_index is None else str(p.next_index),
            "same" if p.protocol_hash == st.protocol_hash else f"changed {p.protocol_hash[:12]}",
        )
    console.print(table)
    if st.slow:
        console.print(
            f"slow trials ({len(st.slow)}; the loop ran under 90 % of the protocol's rate over"
            " some second):"
        )
        for s in st.slow:
            kind = "practice" if s.practice else "trial"
            console.print(
                f"  {s.code} {kind} {s.schedule_index} attempt {s.attempt} ({s.method_label},"
                f" {s.environment}): lowest {s.min_rate_hz:.1f} Hz over a second, achieved"
                f" {s.achieved_rate_hz:.1f} Hz against {s.control_rate_hz:g} Hz,"
                f" {s.overruns} overrun(s)",
                markup=False,
            )
    else:
        console.print("no slow trials")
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

"""``study run`` and ``study status``: run a participant's trials, and see the study's progress."""

from __future__ import annotations

import re
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal

import typer
from rich.table import Table

from study import errors
from study.cli.common import (
    EXIT_BAD_INPUT,
    EXIT_INTERRUPTED,
    DbOption,
    command_line,
    fail,
    make_console,
    open_db_or_fail,
    protocol_or_fail,
)
from study.record.database import DEFAULT_DB

app = typer.Typer()

#: ``study run --device`` (`study.runtime.teleop.DEVICES`)
Device = Literal["joystick", "keyboard", "scripted"]
Answers = Literal["terminal", "browser", "none"]
#: a station's name (``--station``): part of its page's address, /station/NAME
STATION_NAME = r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}"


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
        Device | None,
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
    answers: Annotated[
        Answers | None,
        typer.Option(
            help="Where the participant answers the protocol's questionnaires: the station's"
            " page of `study serve` (browser: the run waits for the answer), prompts at"
            " this terminal, or none (left due, asked on a later run). Default: terminal;"
            " none for scripted input.",
        ),
    ] = None,
    station: Annotated[
        str | None,
        typer.Option(
            help="This station's name on the live dashboard and in the participant page's"
            " address (/station/NAME). Default: the host name.",
        ),
    ] = None,
    serve_url: Annotated[
        str,
        typer.Option(help="Where `study serve` runs (shown with --answers browser)."),
    ] = "http://127.0.0.1:8765",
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
    go to this terminal, never to the participant's window. The protocol's
    questionnaires are asked after the trials they follow, at this terminal
    or (--answers browser) on the station's page of `study serve`; one left
    unanswered by a stopped session is asked first on resume.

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
    command = command_line(ctx, always=("participant", "db"))

    def tell(message: str) -> None:
        terminal.print(message, markup=False)

    if station is not None and not re.fullmatch(STATION_NAME, station):
        fail(
            f"--station {station!r}: a station's name is 1-64 letters, digits, '.', '_' or"
            " '-', starting with a letter or digit (it is part of the page's address)",
            EXIT_BAD_INPUT,
        )
    try:
        validate_participant_code(participant)
        if runner == "pybullet" and (device or "joystick") != "scripted":
            require_display()  # before the screen is measured (SDL prints its own complaint)
        window_px = _window_size(window) if runner == "pybullet" else None
    except errors.Error as e:
        fail(e)
    url = open_db_or_fail(db, "write")  # the station's checks first: they touch no database
    try:
        # the file given, or the one the participant was scheduled from, read again
        # now (so an edit is noticed) and compared with the participant's hash
        source = protocol if protocol is not None else scheduled_protocol_path(url, participant)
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

    interrupted: list[TrialReport] = []

    def show(r: TrialReport) -> None:
        if r.status == "aborted" and "Ctrl-C" in (r.reason or ""):
            interrupted.append(r)
        kind = "practice" if r.practice else "trial"
        what = r.outcome if r.status == "completed" else r.reason
        attempt = f" attempt {r.attempt}" if r.attempt > 1 else ""
        console.print(
            f"[{r.schedule_index:>2}/{r.schedule_length}] {kind} {r.method_label}"
            f" {r.environment}{attempt}: {r.status} ({what})",
            markup=False,
        )

    station_name = station or socket.gethostname()[:64]
    if answers is None:  # scripted input leaves them due (the summary counts them)
        answers = "none" if runner == "scripted" or device == "scripted" else "terminal"
    asker = _asker(answers, url, station_name, serve_url, tell)
    try:
        summary = run_participant(
            url,
            participant,
            trial_runner,
            pf,
            accept_protocol_change=accept_protocol_change,
            max_trials=max_trials,
            recover=recover,
            on_trial=show,
            allow_simulated_input=allow_scripted,
            on_notice=tell,
            asker=asker,
            station=station_name,
        )
    except KeyboardInterrupt:
        left = _abort_left_running(url, participant)
        if interrupted or left:
            tell(f"interrupted: the trial is stored as aborted; resume with `{command}`")
        else:
            tell(f"interrupted before a trial started, nothing changed; resume with `{command}`")
        raise typer.Exit(code=EXIT_INTERRUPTED) from None
    except errors.TrialInProgressError as e:
        message = str(e)
        if "--recover" not in message:
            message += "; wait for it, or if that process is gone pass --recover"
        fail(errors.TrialInProgressError(message))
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
    if summary.answered or summary.questionnaires_due:
        console.print(
            f"{participant}: {summary.answered} questionnaire(s) answered now,"
            f" {summary.questionnaires_due} still due",
            markup=False,
        )
    if summary.stopped:
        tell(f"stopped: {summary.stopped}; it runs again on resume: `{command}`")
        raise typer.Exit(code=1)


def _asker(
    answers: str, url: str, station: str, serve_url: str, tell: Callable[[str], None]
) -> Any:
    """The `study.runtime.questionnaires.Asker` of ``--answers`` (None: nobody answers)."""
    from study.record.database import open_engine
    from study.runtime.questionnaires import BrowserAsker, Due, TerminalAsker

    if answers == "none":
        return None
    if answers == "terminal":
        return TerminalAsker(lambda text: str(typer.prompt(text)), typer.echo)
    page = f"{serve_url.rstrip('/')}/station/{station}"

    def waiting(item: Due) -> None:
        tell(f"questionnaire due: {item.instrument.id} ({item.occasion.key}); answer at {page}")

    return BrowserAsker(open_engine(url), station, on_wait=waiting)


def _abort_left_running(url: str, code: str) -> int:
    """After Ctrl-C: store as aborted the attempts this process left ``running``; how many.

    `run_participant` stores the interrupted attempt itself; this is the net
    for an interrupt at another moment (between marking an attempt running
    and its runner starting, or while its data were written). Attempts of
    another live process are left alone.
    """
    import os
    import socket

    from sqlalchemy import select
    from sqlalchemy.orm import Session

    from study.record import database as storage
    from study.record.schema import Participant, Trial

    try:
        engine = storage.open_engine(url)
    except Exception:
        return 0
    try:
        with Session(engine) as session:
            row = session.scalars(select(Participant).where(Participant.code == code)).first()
            if row is None:
                return 0
            mine = session.scalars(
                select(Trial.id).where(
                    Trial.participant_id == row.id,
                    Trial.status == "running",
                    Trial.pid == os.getpid(),
                    Trial.host == socket.gethostname(),
                )
            ).all()
            participant_id = row.id
        if not mine:
            return 0
        # every running attempt of this participant is this process's (it holds the run)
        return len(storage.recover_running(engine, participant_id))
    except Exception:  # the interrupt is what the user sees; the next run recovers the rest
        return 0
    finally:
        engine.dispose()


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

    url = open_db_or_fail(db, "read")
    try:
        st = study_status(url)
    except errors.Error as e:
        if "holds no study" in str(e):  # the tables, no study: an init that did not finish
            fail(
                errors.StorageError(
                    f"database {db} holds an unfinished `study init` (its tables, but no study:"
                    " the init was interrupted or failed); delete it and run init again"
                )
            )
        fail(e)
    console = make_console()
    console.print(f"study {st.study_name} (protocol hash {st.protocol_hash[:12]})", markup=False)
    table = Table(
        "participant", "practice", "trials", "aborted", "running", "slow", "next", "protocol"
    )
    for p in st.participants:
        current = p.current_protocol_hash or p.protocol_hash
        table.add_row(
            p.code,
            f"{p.practice_completed}/{p.practice_scheduled}",
            f"{p.completed}/{p.scheduled}",
            str(p.aborted_attempts),
            str(p.running),
            str(p.slow_trials),
            "done" if p.next_index is None else str(p.next_index),
            "initial" if current == st.protocol_hash else f"changed {current[:12]}",
        )
    console.print(table)
    if len(st.protocols) > 1:
        # who runs (and ran) under which version of the protocol
        console.print(f"protocol versions ({len(st.protocols)}):")
        for v in st.protocols:
            first = v.hash == st.protocol_hash
            console.print(
                f"  {v.hash[:12]} {v.name} {v.version}{' (initial)' if first else ''}:"
                f" runs now {', '.join(v.current) or 'none'}; ran {', '.join(v.ran) or 'none'}",
                markup=False,
            )
            if v.changes:
                console.print(f"    changes: {'; '.join(v.changes)}", markup=False)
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

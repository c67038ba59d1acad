"""``study run`` and ``study status``: run a participant's trials, and see the study's progress."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from study import errors
from study.cli.common import DbOption, fail, make_console, protocol_or_fail
from study.record.database import DEFAULT_DB

app = typer.Typer()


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
    from study.runtime.registry import load_runner
    from study.runtime.session import (
        TrialReport,
        run_participant,
        scheduled_protocol_path,
        validate_participant_code,
    )

    console = make_console()
    try:
        validate_participant_code(participant)
        options: dict[str, object] = {}
        if runner == "pybullet":
            width, height = _window_size(window)
            options["window_px"] = (width, height)
            if device is not None:
                options["device"] = device
        trial_runner = load_runner(runner, **options)
        # the file given, or the one the participant was scheduled from, read again
        # now (so an edit is noticed) and compared with the participant's hash
        source = protocol if protocol is not None else scheduled_protocol_path(db, participant)
    except errors.Error as e:
        fail(e)
    pf = protocol_or_fail(Path(source))
    if runner == "scripted":
        make_console(stderr=True).print(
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
            pf,
            accept_protocol_change=accept_protocol_change,
            max_trials=max_trials,
            recover=recover,
            on_trial=show,
        )
    except KeyboardInterrupt:
        make_console(stderr=True).print(
            f"interrupted: the trial is stored as aborted; resume with"
            f" `study run --participant {participant} --db {db}`",
            markup=False,
        )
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
        make_console(stderr=True).print(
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
    from study.runtime.session import study_status

    try:
        st = study_status(db)
    except errors.Error as e:
        fail(e)
    console = make_console()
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

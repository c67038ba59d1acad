"""``study check-station``: does this computer hold the protocol's loop rate? PASS or FAIL."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Literal

import typer

from study import errors
from study.cli.common import fail, make_console, output_file_or_fail, protocol_or_fail
from study.config.protocol import DEFAULT_PROTOCOL

app = typer.Typer()


def _window(text: str) -> tuple[int, int]:
    """``WIDTHxHEIGHT`` within the station's screen (64 px at least); exit code 2 otherwise."""
    from study.sim.display import screen_size_px, window_bounds_px

    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if match is None:
        raise typer.BadParameter(
            f"must be WIDTHxHEIGHT in pixels (e.g. 1280x800), got {text!r}", param_hint="--window"
        )
    width, height = int(match[1]), int(match[2])
    (low_w, low_h), (high_w, high_h) = window_bounds_px(screen_size_px())
    if not (low_w <= width <= high_w and low_h <= height <= high_h):
        raise typer.BadParameter(
            f"must be between {low_w}x{low_h} and the screen's {high_w}x{high_h}, got {text!r}",
            param_hint="--window",
        )
    return width, height


@app.command("check-station")
def check_station(
    device: Annotated[
        Literal["joystick", "keyboard"],  # study.runtime.station.STATION_DEVICES
        typer.Option(
            "--device",
            envvar="STUDY_DEVICE",
            help="Input device the session will use: joystick (default) or keyboard.",
        ),
    ] = "joystick",
    window: Annotated[
        str,
        typer.Option(
            metavar="WIDTHxHEIGHT",
            help="Size of the participant's window in pixels, as for study run.",
        ),
    ] = "1280x800",
    seconds: Annotated[
        float, typer.Option(help="How long to measure (after a 1 s warm-up).", min=1.0)
    ] = 10.0,
    protocol: Annotated[
        Path,
        typer.Option(
            help="Protocol file (its control rate, controller, environments).", dir_okay=False
        ),
    ] = DEFAULT_PROTOCOL,
    log: Annotated[
        Path,
        typer.Option(help="Where PyBullet's console output goes.", dir_okay=False),
    ] = Path("study-pybullet.log"),
) -> None:
    """Measure whether this computer holds the protocol's loop rate with the real window.

    Runs the trial loop unattended in the participant's window with the
    device (read every step) and the heaviest controller (NG with the
    protocol's robot policy, in the environment with the most objects), and
    reports the loop period's median and p99, dropped frames (periods over
    1.5 x nominal), the achieved and the lowest one-second rate. PASS (exit
    0) when the p99 is within 2 ms of the period, no frame is dropped and
    the lowest one-second rate is at least 90 % of the protocol's; FAIL
    (exit 1) otherwise. Run it before a session, on the station, with the
    other programs of the session open.

    Example: study check-station --device keyboard --window 1280x800 --seconds 10
    """
    from study.runtime.station import check_station as run_check

    size = _window(window)
    pf = protocol_or_fail(protocol)
    output_file_or_fail(log, "--log")
    console = make_console()
    stderr = make_console(stderr=True)
    console.print(
        f"checking the station for {seconds:g} s (+1 s warm-up): {device}, window"
        f" {size[0]}x{size[1]}, {pf.protocol.name} at {pf.protocol.timing.control_rate_hz:g} Hz"
        f" (PyBullet's console output: {log})",
        markup=False,
    )
    try:
        result = run_check(
            pf,
            device=device,
            window_px=size,
            seconds=seconds,
            warn=lambda message: stderr.print(message, markup=False),
            log_path=log,
        )
    except errors.Error as e:
        fail(e)
    for line in result.lines():
        console.print(line, markup=False)
    if not result.passed:
        raise typer.Exit(code=1)

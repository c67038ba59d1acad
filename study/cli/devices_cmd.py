"""``study devices``: the joysticks pygame sees, and their live axes and buttons.

Example::

    study devices            # list, then show live values of the first joystick
    study devices --list     # list only
"""

from __future__ import annotations

import time
from typing import Annotated

import typer
from rich.console import Console
from rich.live import Live
from rich.table import Table

from study.cli.common import fail
from study.devices.joystick import init_pygame_input, list_joysticks
from study.errors import DeviceError

app = typer.Typer()


@app.command()
def devices(
    list_only: Annotated[bool, typer.Option("--list", help="List the joysticks and exit.")] = False,
    index: Annotated[int, typer.Option(help="Joystick to show live.", min=0)] = 0,
    seconds: Annotated[
        float | None, typer.Option(help="Stop the live view after this long (default: Ctrl-C).")
    ] = None,
) -> None:
    """List the joysticks pygame sees and show live axis and button values to check the mapping.

    Example: study devices
    """
    console = Console(highlight=False)
    try:
        sticks = list_joysticks()
    except DeviceError as e:
        fail(e)
    if not sticks:
        fail("no joystick found: plug it in (pygame sees none)")
    table = Table("index", "name", "axes", "buttons", "hats")
    for s in sticks:
        table.add_row(str(s.index), s.name, str(s.axes), str(s.buttons), str(s.hats))
    console.print(table)
    if list_only:
        return
    if index >= len(sticks):
        fail(f"no joystick {index}; there are {len(sticks)} (--index 0 to {len(sticks) - 1})")
    pygame = init_pygame_input()
    js = pygame.joystick.Joystick(index)
    console.print(f"live values of {js.get_name()!r} (Ctrl-C to stop)", markup=False)

    def view() -> Table:
        t = Table("input", "value")
        for a in range(js.get_numaxes()):
            v = js.get_axis(a)
            t.add_row(f"axis {a}", f"{v:+.3f} " + "#" * int(abs(v) * 20))
        pressed = [str(b) for b in range(js.get_numbuttons()) if js.get_button(b)]
        t.add_row("buttons down", " ".join(pressed) or "-")
        return t

    end = None if seconds is None else time.monotonic() + seconds
    try:
        with Live(view(), console=console, refresh_per_second=20) as live:
            while end is None or time.monotonic() < end:
                pygame.event.pump()
                live.update(view())
                time.sleep(0.05)
    except KeyboardInterrupt:
        pass

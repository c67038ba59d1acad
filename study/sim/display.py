"""The station's display: is there one for the participant's window, and how big is its screen.

`require_display` is what ``study run`` and ``study check-station`` call
before they open a window: on Linux a window needs an X or Wayland session
(``DISPLAY`` or ``WAYLAND_DISPLAY``) and, with ``DISPLAY``, an X server
that answers; without one PyBullet would fail with "cannot connect to X
server" and no hint. `screen_size_px` is the size of the screen the
window opens on, which bounds ``--window`` and is stored with each attempt
(``trials.screen_px``).

The size is read through pygame's display (SDL) with the station's real
video driver: with several monitors, the first (primary) one. SDL's
``dummy`` and ``offscreen`` drivers report a made-up 1024 x 768, so with
them (``SDL_VIDEODRIVER=dummy``, set by tests and headless set-ups) the
size is asked of the X server itself, through Xlib by ctypes (``libX11``,
which PyBullet's window loads anyway): its default screen, all monitors
together. With neither (no display, Wayland without X) it is unknown:
None. Measured under ``Xvfb :99 -screen 0 1600x900x24`` it is (1600, 900).

Example::

    from study.sim.display import require_display, screen_size_px

    require_display()        # SceneError with the fix when there is no display
    screen_size_px()         # (1920, 1080), or None when it cannot tell
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
import sys
from collections.abc import Mapping
from typing import Any

from study.errors import SceneError

#: the size of a window when the screen's cannot be measured: no bigger than this per side
MAX_WINDOW_PX = 16384
#: a window's smallest side (PyBullet's GUI needs some room for its text)
MIN_WINDOW_PX = 64

#: SDL's video drivers that draw nowhere (their "screen" size is made up)
_HEADLESS_DRIVERS = frozenset({"dummy", "offscreen", "evdev"})


def no_display_message(command: str = "study run") -> str:
    """The one line a ``command`` that needs a window prints without a display, with the fix."""
    return (
        f"no display for the participant's window: run {command} in a desktop session, or"
        f" under a virtual screen with `xvfb-run -a {command} ...`"
    )


NO_DISPLAY_MESSAGE = no_display_message()


def has_display(environ: Mapping[str, str] | None = None, platform: str | None = None) -> bool:
    """Whether a window can be opened: on Linux (and other X11 systems) ``DISPLAY`` or
    ``WAYLAND_DISPLAY`` is set; Windows and macOS always have one."""
    env = os.environ if environ is None else environ
    plat = sys.platform if platform is None else platform
    if plat.startswith(("win", "darwin", "cygwin")):
        return True
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


def display_problem(command: str = "study run") -> str | None:
    """Why no window can open here (one line with the fix), or None if one can.

    PyBullet's GUI ends the process when it cannot reach an X server, so
    this is asked before a window opens: a display at all (`has_display`),
    and on Linux with ``DISPLAY`` set, that its X server answers (asked
    through libX11 when it is installed).
    """
    if not has_display():
        return no_display_message(command)
    display = os.environ.get("DISPLAY", "")
    if not sys.platform.startswith("linux") or not display:
        return None
    x11 = _libx11()
    if x11 is None:
        return None
    handle = x11.XOpenDisplay(display.encode())
    if not handle:
        return (
            f"no display: cannot connect to the X server at DISPLAY={display!r}; start it, or"
            " set DISPLAY to the station's screen"
        )
    x11.XCloseDisplay(handle)
    return None


def require_display(command: str = "study run") -> None:
    """Return if a window can be opened, else raise `SceneError` with the fix (one line)."""
    problem = display_problem(command)
    if problem is not None:
        raise SceneError(problem)


def screen_size_px() -> tuple[int, int] | None:
    """(width, height) in pixels of the station's (first) screen; None when it cannot tell.

    Asks pygame (SDL), else the X server (module docstring); no window is
    created.
    """
    if not has_display():
        return None
    size = _sdl_screen_size()
    if size is None and os.environ.get("DISPLAY"):
        size = _x11_screen_size()
    return size


def _sdl_screen_size() -> tuple[int, int] | None:
    """The first desktop's size through pygame's display with the real video driver.

    Opens pygame's display subsystem for the question only (and closes it
    again unless it was already open, e.g. for the joystick).
    """
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import pygame
    except ImportError:
        return None
    was_open = bool(pygame.display.get_init())
    try:
        if not was_open:
            pygame.display.init()
        if pygame.display.get_driver() in _HEADLESS_DRIVERS:
            return None
        sizes = pygame.display.get_desktop_sizes()
        if sizes:
            width, height = sizes[0]
        else:
            info = pygame.display.Info()
            width, height = info.current_w, info.current_h
    except pygame.error:
        return None
    finally:
        if not was_open and pygame.display.get_init():
            pygame.display.quit()
    if width <= 0 or height <= 0:
        return None
    return int(width), int(height)


@functools.cache
def _libx11() -> Any:
    """libX11 by ctypes with the few functions used here typed; None without it."""
    name = ctypes.util.find_library("X11")
    if name is None:
        return None
    try:
        x11 = ctypes.CDLL(name)
    except OSError:
        return None
    x11.XOpenDisplay.argtypes = [ctypes.c_char_p]
    x11.XOpenDisplay.restype = ctypes.c_void_p
    x11.XDefaultScreen.argtypes = [ctypes.c_void_p]
    x11.XDisplayWidth.argtypes = [ctypes.c_void_p, ctypes.c_int]
    x11.XDisplayHeight.argtypes = [ctypes.c_void_p, ctypes.c_int]
    x11.XCloseDisplay.argtypes = [ctypes.c_void_p]
    return x11


def _x11_screen_size() -> tuple[int, int] | None:
    """The X server's default screen (``DISPLAY``) through Xlib, by ctypes; None if unavailable."""
    x11 = _libx11()
    if x11 is None:
        return None
    dpy = x11.XOpenDisplay(None)
    if not dpy:
        return None
    try:
        screen = x11.XDefaultScreen(dpy)
        width, height = int(x11.XDisplayWidth(dpy, screen)), int(x11.XDisplayHeight(dpy, screen))
    finally:
        x11.XCloseDisplay(dpy)
    return (width, height) if width > 0 and height > 0 else None


def window_bounds_px(screen: tuple[int, int] | None) -> tuple[tuple[int, int], tuple[int, int]]:
    """((min width, min height), (max width, max height)) a window may have on ``screen``."""
    low = (MIN_WINDOW_PX, MIN_WINDOW_PX)
    if screen is None:
        return low, (MAX_WINDOW_PX, MAX_WINDOW_PX)
    return low, (max(MIN_WINDOW_PX, screen[0]), max(MIN_WINDOW_PX, screen[1]))

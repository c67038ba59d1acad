"""What PyBullet's window does outside the picture: its console output and its title.

**Console.** PyBullet's C library prints straight to the process's file
descriptors 1 and 2: ``pybullet build time: ...`` when the module is
imported, about 30 lines of OpenGL and thread start-up when a window
opens, a dozen more when it closes. `captured_console` points both
descriptors at a log file (appending) for the duration of a block and
puts them back after, flushing C's and Python's buffers on both sides
so nothing printed inside reaches the terminal later, and nothing
printed before lands in the log. Python's own prints inside the block go
to the log too, so the block holds only PyBullet's calls.

**Title.** PyBullet cannot name its window: the title is fixed in its
source ("Bullet Physics ExampleBrowser using OpenGL3+ [btgl] Release
build"; no connect option sets it, bullet3 issue #4470). On X11 (Linux,
and XWayland) `set_window_title` renames it with Xlib through ctypes
(``libX11``, which PyBullet's window itself loads; no extra package):
the windows carrying PyBullet's title that were not there before the
window opened get the new name (``WM_NAME`` and ``_NET_WM_NAME``). On
other systems (Windows, macOS) or without libX11 the title stays
PyBullet's and the function says so by returning 0.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

#: the title PyBullet gives its window (bullet3's OpenGLExampleBrowser)
PYBULLET_WINDOW_TITLE = "Bullet Physics ExampleBrowser using OpenGL3+ [btgl] Release build"


def _flush_all() -> None:
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    with contextlib.suppress(Exception):
        ctypes.CDLL(None).fflush(None)  # C's stdio buffers: printf output not yet written


@contextlib.contextmanager
def captured_console(log_path: Path | None) -> Iterator[None]:
    """Inside the block, what is written to file descriptors 1 and 2 goes to ``log_path``.

    ``None`` captures nothing. The log is appended to (its folder is made).
    """
    if log_path is None:
        yield
        return
    log_path.parent.mkdir(parents=True, exist_ok=True)
    _flush_all()
    log_fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    saved = (os.dup(1), os.dup(2))
    try:
        os.dup2(log_fd, 1)
        os.dup2(log_fd, 2)
        yield
    finally:
        _flush_all()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, log_fd):
            os.close(fd)


# --- the window's title (X11) -----------------------------------------------------


class _X11:
    """The few Xlib calls needed to find and rename top-level windows."""

    def __init__(self) -> None:
        name = ctypes.util.find_library("X11") or "libX11.so.6"
        lib = ctypes.CDLL(name)
        c_void_p, c_ulong, c_int = ctypes.c_void_p, ctypes.c_ulong, ctypes.c_int
        lib.XOpenDisplay.restype = c_void_p
        lib.XOpenDisplay.argtypes = [ctypes.c_char_p]
        lib.XCloseDisplay.argtypes = [c_void_p]
        lib.XDefaultRootWindow.restype = c_ulong
        lib.XDefaultRootWindow.argtypes = [c_void_p]
        lib.XQueryTree.argtypes = [
            c_void_p,
            c_ulong,
            ctypes.POINTER(c_ulong),
            ctypes.POINTER(c_ulong),
            ctypes.POINTER(ctypes.POINTER(c_ulong)),
            ctypes.POINTER(ctypes.c_uint),
        ]
        lib.XFetchName.argtypes = [c_void_p, c_ulong, ctypes.POINTER(ctypes.c_char_p)]
        lib.XStoreName.argtypes = [c_void_p, c_ulong, ctypes.c_char_p]
        lib.XFree.argtypes = [c_void_p]
        lib.XInternAtom.restype = c_ulong
        lib.XInternAtom.argtypes = [c_void_p, ctypes.c_char_p, c_int]
        lib.XChangeProperty.argtypes = [
            c_void_p,
            c_ulong,
            c_ulong,
            c_ulong,
            c_int,
            c_int,
            ctypes.c_char_p,
            c_int,
        ]
        lib.XFlush.argtypes = [c_void_p]
        self.handler_type = ctypes.CFUNCTYPE(c_int, c_void_p, c_void_p)
        lib.XSetErrorHandler.restype = c_void_p
        lib.XSetErrorHandler.argtypes = [c_void_p]
        self.lib = lib

    @contextlib.contextmanager
    def display(self) -> Iterator[Any]:
        """A connection to $DISPLAY (None if there is none), X errors ignored meanwhile.

        A window can vanish while the tree is walked; Xlib's default
        handler would end the process for that.
        """
        lib = self.lib
        ignore = self.handler_type(lambda _d, _e: 0)
        previous = lib.XSetErrorHandler(ctypes.cast(ignore, ctypes.c_void_p))
        d = lib.XOpenDisplay(None)
        try:
            yield d
        finally:
            if d:
                lib.XCloseDisplay(d)
            lib.XSetErrorHandler(previous)

    def windows(self, d: Any) -> dict[int, str]:
        """Every window under the root with a name: id -> name."""
        lib = self.lib
        out: dict[int, str] = {}
        stack = [int(lib.XDefaultRootWindow(d))]
        while stack:
            w = stack.pop()
            name = ctypes.c_char_p()
            if lib.XFetchName(d, w, ctypes.byref(name)) and name.value is not None:
                out[w] = name.value.decode("utf-8", "replace")
                lib.XFree(name)
            root, parent = ctypes.c_ulong(), ctypes.c_ulong()
            children = ctypes.POINTER(ctypes.c_ulong)()
            n = ctypes.c_uint()
            if lib.XQueryTree(
                d,
                w,
                ctypes.byref(root),
                ctypes.byref(parent),
                ctypes.byref(children),
                ctypes.byref(n),
            ):
                stack.extend(int(children[i]) for i in range(n.value))
                if children:
                    lib.XFree(children)
        return out

    def rename(self, d: Any, window: int, title: str) -> None:
        lib = self.lib
        data = title.encode("utf-8")
        lib.XStoreName(d, window, data)
        net_wm_name = lib.XInternAtom(d, b"_NET_WM_NAME", 0)
        utf8 = lib.XInternAtom(d, b"UTF8_STRING", 0)
        lib.XChangeProperty(d, window, net_wm_name, utf8, 8, 0, data, len(data))  # 0: replace
        lib.XFlush(d)


def _x11() -> _X11 | None:
    if sys.platform.startswith(("win", "darwin")) or not os.environ.get("DISPLAY"):
        return None
    try:
        return _X11()
    except (OSError, AttributeError):
        return None


def window_titles() -> dict[int, str]:
    """The named windows of the X display: id -> title (empty without X11)."""
    x = _x11()
    if x is None:
        return {}
    with x.display() as d:
        return x.windows(d) if d else {}


def pybullet_windows() -> set[int]:
    """The ids of the windows now carrying PyBullet's title (empty without X11)."""
    return {w for w, name in window_titles().items() if name == PYBULLET_WINDOW_TITLE}


def set_window_title(title: str, before: set[int]) -> int:
    """Rename PyBullet's windows that are not in ``before``; how many were renamed.

    ``before`` is `pybullet_windows` taken before the window opened, so
    another program's PyBullet window keeps its name. 0 without X11.
    """
    x = _x11()
    if x is None:
        return 0
    with x.display() as d:
        if not d:
            return 0
        new = [
            w
            for w, name in x.windows(d).items()
            if name == PYBULLET_WINDOW_TITLE and w not in before
        ]
        for w in new:
            x.rename(d, w, title)
        return len(new)

"""Shared fixtures: the paper's protocol text, a fresh study database, protocol mutations."""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from study.config.protocol import ProtocolFile, load_protocol
from study.runtime.session import init_study, run_participant, scheduled_protocol_path

REPO = Path(__file__).resolve().parents[2]
PAPER_PROTOCOL = REPO / "protocols" / "ngsc_2020.toml"


@pytest.fixture(scope="session")
def paper_text() -> str:
    return PAPER_PROTOCOL.read_text(encoding="utf-8")


@pytest.fixture(scope="session")
def paper() -> ProtocolFile:
    return load_protocol(PAPER_PROTOCOL)


def mutate(text: str, old: str, new: str) -> str:
    """``text`` with the one occurrence of ``old`` replaced (fails loudly if absent)."""
    assert text.count(old) == 1, f"{old!r} occurs {text.count(old)} times"
    return text.replace(old, new)


@pytest.fixture
def write_protocol(tmp_path: Path):
    def write(text: str, name: str = "protocol.toml") -> Path:
        path = tmp_path / name
        path.write_text(text, encoding="utf-8")
        return path

    return write


@pytest.fixture
def study_db(tmp_path: Path, paper_text: str) -> tuple[Path, Path]:
    """A study database initialised from a copy of the paper's protocol: (db, protocol path)."""
    protocol = tmp_path / "ngsc_2020.toml"
    protocol.write_text(paper_text, encoding="utf-8")
    db = tmp_path / "study.db"
    init_study(db, load_protocol(protocol))
    return db, protocol


def run_scheduled(db, code, runner, **options):
    """`run_participant` under the protocol ``code`` was scheduled from (as `study run`)."""
    pf = load_protocol(scheduled_protocol_path(db, code))
    return run_participant(db, code, runner, pf, **options)


@contextlib.contextmanager
def virtual_display(width_px: int, height_px: int, first: int = 99) -> Iterator[str]:
    """A fresh Xvfb screen of that size for the block: its DISPLAY name (``":99"``).

    Skips without Xvfb, except in CI, where it fails. The display is ready
    when its socket accepts a connection (Xvfb is slow to start on a loaded
    machine); one that does not within 30 s fails the test with that reason.
    """
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail("Xvfb is missing in CI: apt-get install -y xvfb")
        pytest.skip("Xvfb is not installed (apt-get install -y xvfb)")
    for n in range(first, first + 100):
        if not Path(f"/tmp/.X11-unix/X{n}").exists() and not Path(f"/tmp/.X{n}-lock").exists():
            break
    proc = subprocess.Popen(
        [xvfb, f":{n}", "-screen", "0", f"{width_px}x{height_px}x24", "-nolisten", "tcp"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        socket_path = f"/tmp/.X11-unix/X{n}"
        deadline = time.monotonic() + 30.0
        while True:
            if proc.poll() is not None:
                pytest.fail(f"Xvfb :{n} exited with code {proc.returncode} at start")
            with contextlib.suppress(OSError), socket.socket(socket.AF_UNIX) as probe:
                probe.connect(socket_path)
                break
            if time.monotonic() > deadline:
                pytest.fail(f"Xvfb :{n} did not accept connections within 30 s")
            time.sleep(0.05)
        yield f":{n}"
    finally:
        proc.terminate()
        proc.wait(timeout=10)

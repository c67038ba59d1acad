"""Shared fixtures: the paper's protocol text, a fresh study database, protocol mutations."""

from __future__ import annotations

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

"""Provenance of a person's data: scripted input never passes for a person's, devices checked first.

- ``study run --device scripted`` on a person's code (P01) is refused without
  ``--allow-scripted``; with it, the attempts store ``simulated_input``, the
  device and station, the participant is marked simulated, and the report's
  Provenance section says so;
- a wrong device (no joystick) fails before any attempt is marked running;
- the dry-run's simulated participants are stored as simulated input.
"""

from __future__ import annotations

import sqlite3
import warnings
from dataclasses import dataclass

import pytest
from typer.testing import CliRunner

from study.cli import app
from study.config.protocol import load_protocol
from study.errors import SimulatedInputError
from study.runtime.runner import Station
from study.runtime.scripted import ScriptedRunner
from study.runtime.session import init_study, run_participant
from tests.study.conftest import PAPER_PROTOCOL, run_scheduled

cli = CliRunner()


@pytest.fixture(autouse=True)
def station(monkeypatch):
    """A station with a display of unknown size (no real window is opened here)."""
    from study.sim import display

    monkeypatch.setattr(display, "require_display", lambda: None)
    monkeypatch.setattr(display, "screen_size_px", lambda: None)


def _rows(db, sql, *args):
    with sqlite3.connect(db) as conn:
        return conn.execute(sql, args).fetchall()


def _untouched(db) -> None:
    """Every trial is still its planned first attempt."""
    assert _rows(db, "SELECT status, attempt, COUNT(*) FROM trials GROUP BY 1, 2") == [
        ("planned", 1, 832)
    ]
    assert _rows(db, "SELECT COUNT(*) FROM participants WHERE simulated") == [(0,)]


def test_scripted_input_for_a_persons_code_is_refused_without_the_flag(study_db) -> None:
    db, _ = study_db
    args = ["run", "--participant", "P02", "--db", str(db), "--device", "scripted"]
    result = cli.invoke(app, args)
    assert result.exit_code == 2, result.output
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "--allow-scripted" in errors[0]
    assert "P02 is a person's code" in errors[0]
    _untouched(db)
    # the synthetic test runner is simulated input as well
    result = cli.invoke(app, [*args[:-2], "--runner", "scripted"])
    assert result.exit_code == 2 and "--allow-scripted" in result.stderr
    _untouched(db)


def test_allow_scripted_marks_the_attempts_and_the_participant_simulated(study_db) -> None:
    db, _ = study_db
    args = ["run", "--participant", "P01", "--db", str(db), "--device", "scripted"]
    result = cli.invoke(app, [*args, "--allow-scripted", "--max-trials", "6"])
    assert result.exit_code == 0, result.output
    assert "P01 is now marked simulated (participants.simulated)" in result.stderr
    rows = _rows(
        db,
        "SELECT t.device, t.simulated_input, t.screen_px, t.window_px, t.host IS NOT NULL,"
        " t.runner, COUNT(*) FROM trials t JOIN participants p ON p.id = t.participant_id"
        " WHERE p.code = 'P01' AND t.status = 'completed' GROUP BY 1, 2, 3, 4, 5, 6",
    )
    # headless: no screen, no window
    assert rows == [("scripted", 1, None, None, 1, "pybullet-scripted", 6)]
    assert _rows(db, "SELECT code FROM participants WHERE simulated") == [("P01",)]
    # the rest of P01 with the synthetic runner, still only with the flag
    rest = ["run", "--participant", "P01", "--db", str(db), "--runner", "scripted"]
    assert cli.invoke(app, rest).exit_code == 2
    result = cli.invoke(app, [*rest, "--allow-scripted"])
    assert result.exit_code == 0, result.output
    assert "now marked simulated" not in result.stderr  # said once, at the first attempt
    assert _rows(db, "SELECT COUNT(*) FROM trials WHERE status = 'completed'") == [(52,)]
    done = "SELECT COUNT(*) FROM trials WHERE status = 'completed' AND simulated_input"
    assert _rows(db, done) == [(52,)]

    out = db.parent / "report"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = cli.invoke(
            app, ["analyze", "--db", str(db), "--out", str(out), "--exclude-not-run"]
        )
    assert result.exit_code == 0, result.output
    text = (out / "report.md").read_text()
    section = text[text.index("## Provenance") : text.index("## Data")]
    assert "15 people, 1 simulated" in section  # P01 is not counted as a person
    assert "counted as simulated, not as people: P01" in section
    assert "Input of the 48 analysed trial(s): 0 by a person, 48 simulated" in section
    assert "Trials with simulated input: P01 (48 of 48: trials 5-52)" in section
    assert "scripted (2)" in section and "scripted runner (synthetic) (46)" in section
    assert "no window (headless) (48)" in section


@dataclass
class PersonRunner(ScriptedRunner):
    """A test double of a person at the keyboard: the station says the input is a person's."""

    def station(self) -> Station:
        return Station(
            "keyboard", simulated_input=False, screen_px=(1600, 900), window_px=(800, 600)
        )


def test_the_report_lists_which_trials_had_simulated_input(study_db, tmp_path) -> None:
    from analysis.report import Exclusion, analyze

    db, _ = study_db
    run_scheduled(db, "P01", PersonRunner(), max_trials=10)
    assert _rows(db, "SELECT COUNT(*) FROM participants WHERE simulated") == [(0,)]
    with pytest.raises(SimulatedInputError, match="--allow-scripted"):
        run_scheduled(db, "P01", ScriptedRunner())
    notices: list[str] = []
    run_scheduled(db, "P01", ScriptedRunner(), allow_simulated_input=True, on_notice=notices.append)
    assert len(notices) == 1 and "P01 is now marked simulated" in notices[0]
    stored = _rows(
        db,
        "SELECT simulated_input, device, screen_px, window_px, COUNT(*) FROM trials"
        " WHERE status = 'completed' GROUP BY 1, 2, 3, 4 ORDER BY 1",
    )
    assert stored == [
        (0, "keyboard", "1600x900", "800x600", 10),
        (1, "scripted runner (synthetic)", None, None, 42),
    ]
    others = [Exclusion("participant", f"P{i:02d}", "not run yet") for i in range(2, 17)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = analyze(f"sqlite:///{db}", tmp_path / "r", exclusions=others, figures=False)
    text = res.report_path.read_text()
    section = text[text.index("## Provenance") : text.index("## Data")]
    # a person's trials and a script's under one code: the code counts as simulated
    assert "15 people, 1 simulated" in section
    assert "0 by a person" not in section and "6 by a person, 42 simulated" in section
    assert "P01 (42 of 48: trials 11-52)" in section
    assert "screen 1600x900, window 800x600 (6)" in section


def test_simulated_participants_need_no_flag_and_are_stored_as_simulated_input(tmp_path) -> None:
    from study.runtime.dryrun import make_simulated_runner

    pf = load_protocol(PAPER_PROTOCOL)
    db = tmp_path / "dry.db"
    init_study(db, pf, simulated=True)
    runner = make_simulated_runner(pf, "S01")
    summary = run_participant(db, "S01", runner, pf, max_trials=2)
    assert summary.completed == 2
    assert (
        _rows(
            db,
            "SELECT device, simulated_input, screen_px, window_px, runner FROM trials"
            " WHERE status = 'completed'",
        )
        == [("simulated participant", 1, None, None, "simulated")] * 2
    )


def test_a_wrong_device_leaves_no_attempt_row(study_db, monkeypatch) -> None:
    """No joystick: the runner's open() fails before any attempt is marked running."""
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    pygame = pytest.importorskip("pygame")
    monkeypatch.setattr(pygame.joystick, "get_count", lambda: 0)
    from study.sim import scene

    def no_window(self):
        raise AssertionError("the window was opened before the device was checked")

    monkeypatch.setattr(scene.Scene, "connect", no_window)
    db, _ = study_db
    args = ["run", "--participant", "P01", "--db", str(db), "--device", "joystick"]
    result = cli.invoke(app, [*args, "--window", "800x600"])
    assert result.exit_code == 1, result.output
    lines = result.stderr.strip().splitlines()
    assert lines[-1].startswith("error: no joystick matching 'Extreme 3D'"), lines
    assert "runner error" not in result.output and "Traceback" not in result.output
    _untouched(db)

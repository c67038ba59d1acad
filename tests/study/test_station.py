"""``study check-station``: the verdict, the unattended input, no display, the real window.

The verdict is tested on made-up periods (no timed assertion); the run
itself once headless (DIRECT, the keyboard device) and once through the CLI
in the real window under Xvfb, where either verdict is accepted but it must
be clear.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

import ngsc
from study.cli import app
from study.config.protocol import load_protocol
from study.devices.base import DeviceAction, InputDevice, Observation
from study.runtime import station
from study.runtime.station import (
    BusyInput,
    StationCheck,
    Sweep,
    check_station,
    heaviest_environment,
    measured,
)
from study.sim.scene import Scene
from tests.study.conftest import PAPER_PROTOCOL, REPO, virtual_display

cli = CliRunner()
RATE = 30.0
DT = 1.0 / RATE


def _check(periods: list[float], lowest: float | None = None, **kw: object) -> StationCheck:
    times = np.concatenate([[0.0], np.cumsum(periods)])
    _, span, achieved, low = measured(list(times), [None, *periods], RATE, 0.0)
    return StationCheck(
        device="keyboard",
        window_px=(1280, 800),
        environment="E3",
        policy="network",
        rate_hz=RATE,
        periods_s=tuple(periods),
        measured_s=span,
        achieved_rate_hz=achieved,
        min_rate_hz=low if lowest is None else lowest,
        **kw,  # type: ignore[arg-type]
    )


def test_a_steady_loop_passes() -> None:
    rng = np.random.default_rng(1)
    check = _check(list(DT + rng.uniform(-0.0005, 0.0005, 300)))
    assert check.passed and check.failures() == []
    assert check.dropped == 0 and abs(check.p99_s - DT) < 0.001
    lines = check.lines()
    assert lines[-1] == "PASS: this computer holds the protocol's 30 Hz"
    assert "p99 limit 35.33 ms" in lines[1] and lines[1].endswith("ok")
    assert "0 of 300" in lines[2]


def test_each_criterion_fails_on_its_own() -> None:
    late = _check([DT] * 290 + [DT + 0.004] * 10)  # p99 4 ms late, nothing dropped
    assert late.failures() == ["period p99 37.33 ms > 35.33 ms"]
    dropped = _check([DT] * 299 + [0.060])  # one 60 ms frame: dropped, p99 still fine
    assert dropped.dropped == 1
    assert dropped.failures() == ["1 dropped frame(s) (allowed 0)"]
    slow = _check([DT] * 300, lowest=26.0)
    assert slow.failures() == ["lowest 1 s rate 26.0 Hz < 27.0 Hz"]
    unplugged = _check([DT] * 300, unplugged_readings=3)
    assert unplugged.failures() == ["the keyboard read as unplugged 3 time(s)"]
    for c in (late, dropped, slow, unplugged):
        assert not c.passed and c.lines()[-1].startswith("FAIL: this computer does not hold")
    assert _check([]).failures() == ["no loop period was measured"]


def test_the_warm_up_is_not_measured() -> None:
    times = [k * DT for k in range(60)]
    periods: list[float | None] = [None] + [DT] * 59
    periods[10] = 0.5  # a slow first frame, in the warm-up
    kept, span, achieved, lowest = measured(times, periods, RATE, 1.0)
    assert len(kept) == 29 and max(kept) == pytest.approx(DT)
    assert span == pytest.approx(29 * DT) and achieved == pytest.approx(RATE)
    assert lowest == pytest.approx(RATE)


class Counting(InputDevice):
    name = "keyboard"

    def __init__(self) -> None:
        self.readings = 0

    def connect(self) -> None:
        pass

    def disconnect(self) -> None:
        pass

    def get_action(self, observation: Observation | None) -> DeviceAction:
        self.readings += 1
        return DeviceAction(grasp=True, pause=True, connected=self.readings % 5 != 0)


def test_the_unattended_input_reads_the_device_and_always_moves() -> None:
    env = heaviest_environment(load_protocol(PAPER_PROTOCOL))
    assert len(env.objects) == max(len(e.objects) for e in ngsc.STUDY_ENVIRONMENTS.values())
    real = Counting()
    busy = BusyInput(real, Sweep(speed_m_s=0.1))
    assert busy.realtime and busy.describe() == "keyboard"
    pos = env.start.position.copy()
    goals = set()
    for k in range(600):
        obs = Observation(
            k * DT, np.array([*pos, 0.0]), env.object_positions(), env.target_index, None,
            env.obstacle, env.place,
        )  # fmt: skip
        a = busy.get_action(obs)
        assert a.connected and not a.grasp and not a.pause and not a.abort
        assert np.hypot(*a.command[:2]) == pytest.approx(0.1)
        pos = pos + a.command[:2] * DT
        goals.add(busy.sweep._goal)
    assert real.readings == 600 and busy.unplugged_readings == 120
    assert goals == set(range(len(env.objects) + 1))  # every object and the place in turn


def test_the_check_runs_the_real_loop_headless(monkeypatch: pytest.MonkeyPatch) -> None:
    """The library function end to end with the keyboard, the window swapped for DIRECT."""
    monkeypatch.setattr(station, "require_display", lambda *_: None)
    monkeypatch.setattr(
        station, "Scene", lambda config: Scene(dataclasses.replace(config, gui=False))
    )
    said: list[str] = []
    result = check_station(
        load_protocol(PAPER_PROTOCOL),
        device="keyboard",
        window_px=(640, 400),
        seconds=1.0,
        warmup_s=0.5,
        warn=said.append,
    )
    assert result.device == "keyboard" and result.environment == "E3"
    assert result.measured_s > 0.5 and len(result.periods_s) >= 10
    assert result.achieved_rate_hz > 0 and result.min_rate_hz > 0
    assert result.lines()[-1].startswith(("PASS: ", "FAIL: "))
    assert result.passed == (not result.failures())


def test_without_a_display_it_fails_with_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if sys.platform.startswith(("win", "darwin")):
        pytest.skip("Windows and macOS always have a display")
    res = cli.invoke(app, ["check-station", "--device", "keyboard", "--seconds", "1"])
    assert res.exit_code == 1
    (line,) = res.stderr.strip().splitlines()
    assert line.startswith("error: no display") and "xvfb-run -a study check-station" in line


def test_help_and_bad_options() -> None:
    res = cli.invoke(app, ["check-station", "--help"])
    assert res.exit_code == 0 and "Example: study check-station" in res.output
    assert "check-station" in cli.invoke(app, ["--help"]).output
    for args in (["--device", "scripted"], ["--window", "10x10"], ["--window", "big"]):
        res = cli.invoke(app, ["check-station", *args])
        assert res.exit_code == 2, (args, res.output)


# --- the real window under Xvfb, through the CLI --------------------------------------------


@pytest.fixture
def display():
    with virtual_display(1024, 640, first=120) as disp:
        yield disp


@pytest.mark.gui
@pytest.mark.slow
def test_check_station_with_the_keyboard_in_the_real_window(display: str, tmp_path) -> None:
    env = {**os.environ, "DISPLAY": display}
    cmd = [sys.executable, "-m", "study.cli", "check-station", "--device", "keyboard"]
    cmd += ["--window", "640x400", "--seconds", "2", "--log", str(tmp_path / "pybullet.log")]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=180, cwd=REPO)
    out = res.stdout.splitlines()
    verdict = [x for x in out if x.startswith(("PASS: ", "FAIL: "))]
    assert len(verdict) == 1, res.stdout[-3000:] + res.stderr[-2000:]
    assert res.returncode == (0 if verdict[0].startswith("PASS") else 1)
    assert any(x.startswith("station check: keyboard, window 640x400, NG in E3") for x in out)
    assert any(x.startswith("period: median ") and " p99 " in x for x in out)
    assert any(x.startswith("dropped frames (period > 1.5 x nominal") for x in out)
    assert any(x.startswith("rate: achieved ") and "lowest over 1 s" in x for x in out)
    # the window is bounded by the screen (1024 x 640 here)
    big = subprocess.run(
        [*cmd[:6], "--window", "1280x800"], env=env, capture_output=True, text=True, timeout=60
    )
    assert big.returncode == 2 and "1024x640" in big.stderr

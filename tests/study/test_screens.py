"""The participant's screen per device: start, pause, unplugged and timeout; the window's bounds.

Texts are read from stub scenes that record `show_text` (no window); the
screen's size is measured once for real under Xvfb at a known size.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator

import pytest
import typer
from typer.testing import CliRunner

import ngsc
from ngsc.task import TaskRules
from study.cli import app
from study.cli.session import _window_size
from study.config.protocol import load_protocol
from study.devices.base import DeviceAction, InputDevice
from study.devices.joystick import PygameJoystick
from study.devices.keyboard import KEY_WAS_TRIGGERED, KeyboardDevice
from study.errors import SceneError, TrialAborted
from study.record.recorder import TrialOutcome, TrialRecorder
from study.runtime.runner import TrialSpec
from study.runtime.teleop import PyBulletRunner
from study.runtime.trial_loop import KeyBuffer, LoopConfig, run_trial
from study.sim import display
from study.sim.scene import Scene, SceneConfig
from tests.study.conftest import PAPER_PROTOCOL, REPO, virtual_display

PAPER = load_protocol(PAPER_PROTOCOL)
MAPPING = PAPER.protocol.joystick
ENV = ngsc.STUDY_ENVIRONMENTS["E1"]
KEYBOARD_CONTROLS = "Arrow keys move, A and D turn, space grasps and releases, P pauses."
JOYSTICK_CONTROLS = (
    "Tilt the stick to move, twist it to turn, pull the trigger to grasp and release,"
    " press button 2 to pause."
)
cli = CliRunner()


def _spec(index: int = 5) -> TrialSpec:
    p = PAPER.protocol
    return TrialSpec(
        trial_id=index,
        participant="P01",
        schedule_index=index,
        schedule_length=52,
        set_index=1,
        block_index=1,
        episode_index=1,
        attempt=1,
        practice=False,
        method="DC",
        method_label=p.label("DC"),
        environment=ENV,
        controller_params=p.controllers.params(),
        robot_policy="analytic",
        controller_seed=3,
        control_rate_hz=p.timing.control_rate_hz,
        joystick=MAPPING,
        protocol_hash=PAPER.hash,
        rules=PAPER.task_rules,
        camera=p.display,
    )


class FakeClock:
    """A wall clock that only moves when slept on (and a hair per reading)."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        self.now += 1e-4
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += max(0.0, seconds)


class StubScene:
    """What the runner's screens use of a `Scene`; records (clock time, slot, text)."""

    def __init__(self, clock: FakeClock | None = None, keys: list[dict[int, int]] | None = None):
        self.clock = clock
        self.shown: list[tuple[float, str, str]] = []
        self.keys = iter(keys or [])

    def show_text(self, slot: str, text: str, **kwargs: object) -> None:
        self.shown.append((self.clock.now if self.clock else 0.0, slot, text))

    @property
    def texts(self) -> list[str]:
        return [text for _, _, text in self.shown if text]

    def keyboard_events(self) -> dict[int, int]:
        return next(self.keys, {})

    def reset_camera(self) -> None:
        pass

    def set_environment(self, env: object) -> None:
        pass

    def set_camera(self, camera: object) -> None:
        pass

    def is_connected(self) -> bool:
        return True

    def disconnect(self) -> None:
        pass


class StubJoystick(PygameJoystick):
    """The joystick's texts with scripted readings (no pygame)."""

    def __init__(self, readings: list[DeviceAction]) -> None:
        super().__init__(MAPPING)
        self.readings = iter(readings)

    def connect(self) -> None:
        pass

    def get_action(self, observation: object) -> DeviceAction:
        return next(self.readings, DeviceAction())


def _keyboard(events: Iterator[dict[int, int]] | KeyBuffer) -> KeyboardDevice:
    source = events.get if isinstance(events, KeyBuffer) else (lambda: next(events, {}))
    return KeyboardDevice(MAPPING, source)


def _experimenters_words(texts: list[str]) -> list[str]:
    return [t for t in texts if "xperimenter" in t or "abort" in t or " X " in t]


# --- the device's own words ---------------------------------------------------------------


def test_each_device_words_the_screen_for_itself() -> None:
    keyboard = KeyboardDevice(MAPPING, dict)
    assert keyboard.start_prompt == "Press space to start."
    assert keyboard.controls == KEYBOARD_CONTROLS
    assert keyboard.pause_message == "Paused. Press P to continue."
    joystick = PygameJoystick(MAPPING)
    assert joystick.start_prompt == "Pull the trigger to start."
    assert joystick.controls == JOYSTICK_CONTROLS
    # the protocol's pause_button = 1 is pygame's numbering: the stick prints it as 2
    assert joystick.pause_message == "Paused. Press the pause button (button 2) to continue."
    assert joystick.unplugged_message.startswith("Joystick unplugged")
    assert "Joystick" not in keyboard.unplugged_message
    other = PygameJoystick(MAPPING.model_copy(update={"grasp_button": 3, "pause_button": 5}))
    assert other.start_prompt == "Press button 4 to start."
    assert "press button 4 to grasp and release, press button 6 to pause" in other.controls


# --- start screens ------------------------------------------------------------------------


def test_keyboard_start_screen_shows_the_keys_and_nothing_for_the_experimenter() -> None:
    scene = StubScene()
    device = _keyboard(iter([{}, {ord(" "): KEY_WAS_TRIGGERED}]))
    runner = PyBulletRunner(device_kind="keyboard", gui=False, notify=lambda m: None)
    runner._start_screen(scene, device, _spec())  # returns at the space press
    assert scene.texts == ["Press space to start.", KEYBOARD_CONTROLS]
    assert scene.shown[-2:] == [(0.0, "message", ""), (0.0, "hint", "")]


def test_joystick_start_screen_shows_its_controls_and_the_unplugged_message() -> None:
    told: list[str] = []
    scene = StubScene()
    readings = [DeviceAction(), DeviceAction(connected=False), DeviceAction(connected=False)]
    readings += [DeviceAction(), DeviceAction(grasp=True)]
    runner = PyBulletRunner(device_kind="joystick", gui=False, notify=told.append)
    runner._start_screen(scene, StubJoystick(readings), _spec())
    assert scene.texts == [
        "Pull the trigger to start.",
        JOYSTICK_CONTROLS,
        "Joystick unplugged: trial paused. Plug it back in to continue.",
        "Pull the trigger to start.",
        JOYSTICK_CONTROLS,
    ]
    assert not _experimenters_words(scene.texts)
    # the experimenter reads the abort key on the terminal, once per unplug
    assert len(told) == 1 and "press X in the participant's window to abort" in told[0]


def test_x_in_the_window_aborts_at_the_start_screen_whatever_the_device() -> None:
    scene = StubScene(keys=[{}, {ord("x"): KEY_WAS_TRIGGERED}])
    runner = PyBulletRunner(device_kind="joystick", gui=False, notify=lambda m: None)
    with pytest.raises(TrialAborted, match="at its start screen"):
        runner._start_screen(scene, StubJoystick([]), _spec())


# --- pause screens ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def real_scene() -> Iterator[Scene]:
    with Scene(SceneConfig(gui=False)) as s:
        yield s


def _trial(
    scene: Scene,
    device: InputDevice,
    keys: KeyBuffer,
    events: list[dict[int, int]],
    monkeypatch: pytest.MonkeyPatch,
) -> tuple[list[str], list[str]]:
    """Run a 1 s trial with ``device``: (texts on the participant's screen, terminal lines)."""
    shown: list[str] = []
    told: list[str] = []
    stream = iter(events)
    monkeypatch.setattr(scene, "show_text", lambda slot, text, **kw: shown.append(text))
    monkeypatch.setattr(scene, "keyboard_events", lambda: next(stream, {}))
    scene.set_environment(ENV)
    run_trial(
        scene,
        device,
        ngsc.make_controller("DC"),
        ENV,
        TrialRecorder(None, 1),
        LoopConfig(rules=TaskRules(timeout_s=1.0), realtime=False),
        keys=keys,
        notify=told.append,
    )
    return [t for t in shown if t], told


def test_keyboard_pause_screen_says_press_p(real_scene: Scene, monkeypatch) -> None:
    keys = KeyBuffer()
    p = {ord("p"): KEY_WAS_TRIGGERED}
    texts, told = _trial(real_scene, _keyboard(keys), keys, [{}, {}, p, {}, p], monkeypatch)
    assert texts == ["Paused. Press P to continue."]
    assert len(told) == 1 and "trial paused" in told[0] and "press X" in told[0]


def test_joystick_pause_and_unplugged_screens_name_its_buttons(real_scene, monkeypatch) -> None:
    readings = [DeviceAction()] * 2 + [DeviceAction(pause=True), DeviceAction()]
    readings += [DeviceAction(pause=True)] + [DeviceAction()] * 3
    readings += [DeviceAction(connected=False)] * 3 + [DeviceAction()]
    texts, told = _trial(real_scene, StubJoystick(readings), KeyBuffer(), [], monkeypatch)
    assert texts == [
        "Paused. Press the pause button (button 2) to continue.",
        "Joystick unplugged: trial paused. Plug it back in to continue.",
    ]
    assert not _experimenters_words(texts)
    assert len(told) == 2 and all("press X in the participant's window" in t for t in told)


def test_x_in_the_window_aborts_a_paused_joystick_trial(real_scene, monkeypatch) -> None:
    readings = [DeviceAction(), DeviceAction(pause=True)] + [DeviceAction()] * 5
    x = {ord("x"): KEY_WAS_TRIGGERED}
    with pytest.raises(TrialAborted, match="trial paused; the experimenter aborted"):
        _trial(real_scene, StubJoystick(readings), KeyBuffer(), [{}, {}, {}, x], monkeypatch)


# --- the result screen --------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["keyboard", "joystick"])
@pytest.mark.parametrize(("outcome", "message"), [("timeout", "Time is up."), ("success", "Done.")])
def test_the_result_stays_on_screen_without_adding_to_the_trial(
    monkeypatch, kind: str, outcome: str, message: str
) -> None:
    import study.runtime.teleop as teleop

    clock = FakeClock()
    scene = StubScene(clock)
    trial_ended: list[float] = []

    def fake_run_trial(*args: object, **kwargs: object) -> TrialOutcome:
        trial_ended.append(clock.now)
        return TrialOutcome(outcome, 12.5)

    monkeypatch.setattr(teleop, "run_trial", fake_run_trial)
    runner = PyBulletRunner(
        device_kind=kind,  # type: ignore[arg-type]
        gui=False,
        start_screen=False,
        clock=clock,
        sleep=clock.sleep,
        notify=lambda m: None,
    )
    runner.scene = scene  # type: ignore[assignment]
    runner.device = _keyboard(iter([])) if kind == "keyboard" else StubJoystick([])

    result = runner.run(_spec(5), TrialRecorder(None, 1))
    # the runner returns at once (the session stores the trial meanwhile), duration untouched
    assert result.duration_s == 12.5
    shown_at = next(t for t, slot, text in scene.shown if text == message)
    assert shown_at - trial_ended[0] < 0.01
    assert clock.now - shown_at < 0.01
    # the next trial waits until the message was up for 1.5 s, then clears it
    runner.run(_spec(6), TrialRecorder(None, 1))
    cleared_at = next(
        t for t, slot, text in scene.shown if slot == "message" and not text and t > shown_at
    )
    assert cleared_at - shown_at >= 1.5
    assert trial_ended[1] >= cleared_at
    # the last one is waited out by close()
    second = [t for t, slot, text in scene.shown if text == message][-1]
    runner.close()
    assert scene.shown[-1][1:] == ("message", "") and scene.shown[-1][0] - second >= 1.5


# --- the window's bounds and the display --------------------------------------------------


def test_window_size_is_bounded_by_the_screen(monkeypatch) -> None:
    monkeypatch.setattr(display, "screen_size_px", lambda: (1600, 900))
    assert _window_size("1600x900") == (1600, 900)
    assert _window_size("64x64") == (64, 64)
    for bad in ("1601x900", "800x901", "63x600", "99999x99999"):
        with pytest.raises(typer.BadParameter):
            _window_size(bad)
    with pytest.raises(typer.BadParameter, match="at most the screen's 1600x900 px"):
        _window_size("99999x99999")
    monkeypatch.setattr(display, "screen_size_px", lambda: None)  # unknown: a sane bound
    assert _window_size("16384x16384") == (16384, 16384)
    with pytest.raises(typer.BadParameter, match="16384x16384 px"):
        _window_size("99999x99999")


def test_study_run_refuses_a_window_larger_than_the_screen(study_db, monkeypatch) -> None:
    monkeypatch.setattr(display, "screen_size_px", lambda: (1600, 900))
    monkeypatch.setattr(display, "require_display", lambda: None)
    db, _ = study_db
    args = ["run", "--participant", "P01", "--db", str(db), "--device", "keyboard"]
    result = cli.invoke(app, [*args, "--window", "99999x99999"])
    assert result.exit_code == 2
    errors = [line for line in result.output.splitlines() if "--window" in line]
    assert len(errors) == 1 and "1600x900" in errors[0]


def test_no_display_is_one_line_with_the_fix(study_db, monkeypatch) -> None:
    assert not display.has_display({}, "linux")
    assert display.has_display({"DISPLAY": ":0"}, "linux")
    assert display.has_display({"WAYLAND_DISPLAY": "wayland-0"}, "linux")
    assert display.has_display({}, "win32") and display.has_display({}, "darwin")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if not sys.platform.startswith("linux"):
        pytest.skip("a display is always there off Linux")
    with pytest.raises(SceneError, match="xvfb-run -a study run"):
        display.require_display()
    assert display.screen_size_px() is None
    db, _ = study_db
    result = cli.invoke(app, ["run", "--participant", "P01", "--db", str(db)])
    assert result.exit_code == 1
    assert result.stderr.strip().splitlines() == [f"error: {display.NO_DISPLAY_MESSAGE}"]
    import sqlite3

    with sqlite3.connect(db) as conn:
        assert conn.execute("SELECT COUNT(*) FROM trials WHERE status != 'planned'").fetchone() == (
            0,
        )


# --- one real measurement under Xvfb ------------------------------------------------------


@pytest.fixture
def xvfb_1600x900() -> Iterator[str]:
    with virtual_display(1600, 900, first=140) as disp:
        yield disp


@pytest.mark.gui
def test_the_screen_is_measured_under_xvfb(xvfb_1600x900: str) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SDL_")}
    env["DISPLAY"] = xvfb_1600x900
    code = "from study.sim.display import screen_size_px; print(screen_size_px())"
    res = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60, cwd=REPO
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "(1600, 900)"
    # SDL's dummy driver makes a screen up (1024 x 768): the X server is asked instead
    dummy = subprocess.run(
        [sys.executable, "-c", code],
        env={**env, "SDL_VIDEODRIVER": "dummy"},
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert dummy.stdout.strip() == "(1600, 900)"
    # and `study run` says the bound it measured, before touching any database
    cli_res = subprocess.run(
        [
            *(sys.executable, "-m", "study.cli", "run", "--participant", "P01"),
            *("--db", "none.db", "--device", "keyboard", "--window", "1700x900"),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert cli_res.returncode == 2
    assert "at most the screen's 1600x900 px" in cli_res.stderr

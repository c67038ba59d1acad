"""The input layer through pygame's event queue with SDL's dummy drivers (no joystick needed)."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
pygame = pytest.importorskip("pygame")

from study.config.protocol import load_protocol  # noqa: E402
from study.devices.joystick import PygameJoystick  # noqa: E402
from study.devices.keyboard import (  # noqa: E402
    B3G_RIGHT_ARROW,
    B3G_UP_ARROW,
    KEY_IS_DOWN,
    KEY_WAS_TRIGGERED,
    KeyboardDevice,
)
from study.devices.mapping import JoystickMapping, apply_deadzone, map_axes  # noqa: E402
from tests.study.conftest import PAPER_PROTOCOL  # noqa: E402

MAPPING: JoystickMapping = load_protocol(PAPER_PROTOCOL).protocol.joystick


class FakeStick:
    """What `pygame.joystick.Joystick` gives, for a device index."""

    def __init__(self, index: int, name: str = "Logitech Extreme 3D pro") -> None:
        self.instance_id = 100 + index
        self.name = name

    def get_instance_id(self) -> int:
        return self.instance_id

    def get_name(self) -> str:
        return self.name

    def get_numaxes(self) -> int:
        return 4

    def get_axis(self, i: int) -> float:
        return 0.0


@pytest.fixture
def stick(monkeypatch: pytest.MonkeyPatch):
    pygame.display.init()
    pygame.joystick.init()
    monkeypatch.setattr(pygame.joystick, "get_count", lambda: 1)
    dev = PygameJoystick(MAPPING, open_joystick=FakeStick)
    dev.connect()
    pygame.event.clear()
    yield dev
    dev.disconnect()


def post(kind: int, **attrs) -> None:
    pygame.event.post(pygame.event.Event(kind, **attrs))


def test_axis_mapping_inversions_and_scale(stick: PygameJoystick) -> None:
    post(pygame.JOYAXISMOTION, instance_id=100, axis=0, value=1.0)  # roll right
    post(pygame.JOYAXISMOTION, instance_id=100, axis=1, value=-1.0)  # pitch forward
    post(pygame.JOYAXISMOTION, instance_id=100, axis=2, value=0.55)  # twist right
    a = stick.get_action(None)
    v = MAPPING.max_speed_m_s / np.sqrt(2)  # a diagonal is no faster than a straight push
    assert a.command[:2] == pytest.approx([v, v])
    assert a.command[2] == pytest.approx(-0.5 * MAPPING.max_yaw_rate_rad_s)  # inverted
    assert a.connected and not a.grasp


def test_dead_zone_is_cut_and_rescaled() -> None:
    assert apply_deadzone(0.09, 0.1) == 0.0
    assert apply_deadzone(-0.1, 0.1) == 0.0
    assert apply_deadzone(0.55, 0.1) == pytest.approx(0.5)
    assert apply_deadzone(-1.0, 0.1) == -1.0
    assert map_axes([0.05, -0.08, 0.0], MAPPING) == pytest.approx([0, 0, 0])


def test_other_joysticks_events_are_ignored(stick: PygameJoystick) -> None:
    post(pygame.JOYAXISMOTION, instance_id=999, axis=0, value=1.0)
    post(pygame.JOYBUTTONDOWN, instance_id=999, button=MAPPING.grasp_button)
    a = stick.get_action(None)
    assert a.command == pytest.approx([0, 0, 0]) and not a.grasp


def test_trigger_gives_one_edge_per_press(stick: PygameJoystick) -> None:
    post(pygame.JOYBUTTONDOWN, instance_id=100, button=MAPPING.grasp_button)
    assert stick.get_action(None).grasp
    post(pygame.JOYBUTTONUP, instance_id=100, button=MAPPING.grasp_button)
    assert not stick.get_action(None).grasp  # held or released: no second edge
    post(pygame.JOYBUTTONDOWN, instance_id=100, button=MAPPING.pause_button)
    a = stick.get_action(None)
    assert a.pause and not a.grasp


def test_unplug_and_replug(stick: PygameJoystick) -> None:
    post(pygame.JOYAXISMOTION, instance_id=100, axis=0, value=1.0)
    post(pygame.JOYDEVICEREMOVED, instance_id=100)
    a = stick.get_action(None)
    assert not a.connected and a.command == pytest.approx([0, 0, 0])
    post(pygame.JOYDEVICEADDED, device_index=1)
    a = stick.get_action(None)
    assert a.connected and a.command == pytest.approx([0, 0, 0])  # no stale axis
    post(pygame.JOYAXISMOTION, instance_id=101, axis=0, value=1.0)
    assert stick.get_action(None).command[0] == pytest.approx(MAPPING.max_speed_m_s)


def test_replug_of_another_device_is_not_taken(monkeypatch: pytest.MonkeyPatch) -> None:
    pygame.display.init()
    monkeypatch.setattr(pygame.joystick, "get_count", lambda: 1)
    dev = PygameJoystick(
        MAPPING, open_joystick=lambda i: FakeStick(i, "Extreme 3D" if i == 0 else "gamepad")
    )
    dev.connect()
    pygame.event.clear()
    post(pygame.JOYDEVICEREMOVED, instance_id=100)
    post(pygame.JOYDEVICEADDED, device_index=1)
    assert not dev.get_action(None).connected


def test_no_joystick_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    from study.errors import DeviceError

    pygame.display.init()
    monkeypatch.setattr(pygame.joystick, "get_count", lambda: 0)
    with pytest.raises(DeviceError, match="no joystick matching 'Extreme 3D'"):
        PygameJoystick(MAPPING).connect()


def test_keyboard_goes_through_the_same_mapping() -> None:
    keys = {B3G_RIGHT_ARROW: KEY_IS_DOWN, B3G_UP_ARROW: KEY_IS_DOWN, ord(" "): KEY_WAS_TRIGGERED}
    dev = KeyboardDevice(MAPPING, lambda: keys)
    a = dev.get_action(None)
    v = MAPPING.max_speed_m_s / np.sqrt(2)
    assert a.command == pytest.approx([v, v, 0.0]) and a.grasp
    keys = {ord("a"): KEY_IS_DOWN}
    assert dev.get_action(None).command[2] == pytest.approx(MAPPING.max_yaw_rate_rad_s)


def test_study_devices_lists_what_pygame_sees(monkeypatch: pytest.MonkeyPatch) -> None:
    from typer.testing import CliRunner

    from study.cli import app

    monkeypatch.setattr(pygame.joystick, "get_count", lambda: 0)
    res = CliRunner().invoke(app, ["devices", "--list"])
    assert res.exit_code == 1 and "no joystick found" in res.output

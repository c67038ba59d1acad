"""The joystick, read through pygame: the paper's Logitech Extreme 3D Pro or any other.

Axes, inversions, the dead zone, the speed scale and the buttons come
from the protocol's ``[joystick]`` table (`study.devices.mapping`).
Unplugging is reported, not raised; a joystick plugged back in is picked
up again.

Example::

    from study.config.protocol import load_protocol
    from study.devices.joystick import PygameJoystick

    mapping = load_protocol("protocols/ngsc_2020.toml").protocol.joystick
    with PygameJoystick(mapping) as stick:
        action = stick.get_action(None)
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from study.devices.base import DeviceAction, InputDevice, Observation, import_pygame
from study.devices.mapping import JoystickMapping, map_axes
from study.errors import DeviceError


def init_pygame_input() -> ModuleType:
    """pygame with its event queue and joystick subsystem up, no window opened."""
    pygame = import_pygame()
    # the participant looks at the PyBullet window: pygame must get joystick
    # events even though it has no focused window
    os.environ.setdefault("SDL_JOYSTICK_ALLOW_BACKGROUND_EVENTS", "1")
    if not pygame.display.get_init():
        pygame.display.init()
    if not pygame.joystick.get_init():
        pygame.joystick.init()
    return pygame


def button_label(index: int) -> int:
    """The number printed on a joystick's button for pygame's button ``index`` (from 1)."""
    return index + 1


@dataclass(frozen=True)
class JoystickInfo:
    index: int
    name: str
    axes: int
    buttons: int
    hats: int


def list_joysticks() -> list[JoystickInfo]:
    """The joysticks pygame sees now."""
    pygame = init_pygame_input()
    out = []
    for i in range(pygame.joystick.get_count()):
        js = pygame.joystick.Joystick(i)
        out.append(
            JoystickInfo(i, js.get_name(), js.get_numaxes(), js.get_numbuttons(), js.get_numhats())
        )
    return out


class PygameJoystick(InputDevice):
    """A joystick read through pygame's events, mapped by the protocol's ``[joystick]``.

    Axis values are kept from JOYAXISMOTION events, buttons are edges from
    JOYBUTTONDOWN. JOYDEVICEREMOVED of the open joystick makes the readings
    ``connected=False`` (command zero); a JOYDEVICEADDED whose name matches
    ``device_name`` is opened and the readings continue. ``open_joystick``
    (default ``pygame.joystick.Joystick``) opens a device index; tests pass a fake.
    """

    name = "joystick"
    realtime = True

    # The participant's screen numbers buttons from 1, as joysticks print them (the
    # Extreme 3D Pro's trigger is 1, its thumb button 2); the mapping's are pygame's, from 0.

    def _pull(self) -> str:
        button = self.mapping.grasp_button
        return "pull the trigger" if button == 0 else f"press button {button_label(button)}"

    @property
    def start_prompt(self) -> str:
        return f"{self._pull().capitalize()} to start."

    @property
    def controls(self) -> str:
        pause = button_label(self.mapping.pause_button)
        return (
            f"Tilt the stick to move, twist it to turn, {self._pull()} to grasp and release,"
            f" press button {pause} to pause."
        )

    @property
    def pause_message(self) -> str:
        pause = button_label(self.mapping.pause_button)
        return f"Paused. Press the pause button (button {pause}) to continue."

    @property
    def unplugged_message(self) -> str:
        return "Joystick unplugged: trial paused. Plug it back in to continue."

    def __init__(
        self, mapping: JoystickMapping, open_joystick: Callable[[int], Any] | None = None
    ) -> None:
        self.mapping = mapping
        self._open_joystick = open_joystick
        self._pygame: Any = None
        self._js: Any = None
        self._axes: list[float] = []
        self.device_label = ""

    def _matches(self, js: Any) -> bool:
        want = self.mapping.device_name.lower()
        return not want or want in str(js.get_name()).lower()

    def _try_open(self, index: int) -> bool:
        opener = self._open_joystick or self._pygame.joystick.Joystick
        try:
            js = opener(index)
        except Exception:  # pygame.error for an index that went away meanwhile
            return False
        if not self._matches(js):
            return False
        self._js = js
        self._axes = [float(js.get_axis(i)) for i in range(js.get_numaxes())]
        self.device_label = str(js.get_name())
        return True

    def connect(self) -> None:
        """Open the first joystick whose name contains ``device_name``; `DeviceError` if none."""
        self._pygame = init_pygame_input()
        count = self._pygame.joystick.get_count()
        for i in range(count):
            if self._try_open(i):
                return
        names = [self._pygame.joystick.Joystick(i).get_name() for i in range(count)]
        seen = f" (pygame sees: {', '.join(names)})" if names else " (pygame sees none)"
        raise DeviceError(
            f"no joystick matching {self.mapping.device_name!r}{seen}; plug it in, check it with"
            " `study devices`, or set joystick.device_name in the protocol"
        )

    @property
    def connected(self) -> bool:
        return self._js is not None

    def get_action(self, observation: Observation | None) -> DeviceAction:
        pg = self._pygame
        grasp = pause = False
        for ev in pg.event.get(
            (pg.JOYAXISMOTION, pg.JOYBUTTONDOWN, pg.JOYDEVICEADDED, pg.JOYDEVICEREMOVED)
        ):
            if ev.type == pg.JOYDEVICEREMOVED:
                if self._js is not None and ev.instance_id == self._js.get_instance_id():
                    self._js = None
                    self._axes = []
            elif ev.type == pg.JOYDEVICEADDED:
                if self._js is None:
                    self._try_open(ev.device_index)
            elif self._js is None or getattr(ev, "instance_id", None) != self._js.get_instance_id():
                continue
            elif ev.type == pg.JOYAXISMOTION:
                while len(self._axes) <= ev.axis:
                    self._axes.append(0.0)
                self._axes[ev.axis] = float(ev.value)
            elif ev.type == pg.JOYBUTTONDOWN:
                grasp |= ev.button == self.mapping.grasp_button
                pause |= ev.button == self.mapping.pause_button
        if self._js is None:
            return DeviceAction(connected=False)
        return DeviceAction(map_axes(self._axes, self.mapping), grasp=grasp, pause=pause)

    def raw_axes(self) -> list[float]:
        return list(self._axes)

    def disconnect(self) -> None:
        self._js = None

    def describe(self) -> str:
        return f"joystick {self.device_label!r}" if self.device_label else "joystick"

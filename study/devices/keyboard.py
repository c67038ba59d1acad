"""The keyboard of the PyBullet window, for pilots without a joystick.

Arrows move, A/D turn, space is the trigger, P pauses, X (while paused)
asks to abort.
"""

from __future__ import annotations

from collections.abc import Callable

from study.devices.base import DeviceAction, InputDevice, Observation
from study.devices.mapping import JoystickMapping, map_axes

# PyBullet's key codes and flags (pybullet.B3G_*, KEY_*), fixed by its C API.
KEY_IS_DOWN = 1
KEY_WAS_TRIGGERED = 2
B3G_LEFT_ARROW, B3G_RIGHT_ARROW, B3G_UP_ARROW, B3G_DOWN_ARROW = 65295, 65296, 65297, 65298

#: the experimenter's abort key in the participant's window (a paused trial, a start
#: screen), whatever the participant's device
ABORT_KEY = ord("x")


class KeyboardDevice(InputDevice):
    """The keyboard of the PyBullet window: arrows move, A/D turn, space grasps, P pauses.

    ``key_source`` returns PyBullet's keyboard events (key code -> flags),
    usually `study.sim.scene.Scene.keyboard_events` through the trial loop. Keys
    give full speed (``max_speed_m_s`` of the mapping) while held; X while
    paused asks to abort.
    """

    name = "keyboard"
    realtime = True

    @property
    def start_prompt(self) -> str:
        return "Press space to start."

    @property
    def controls(self) -> str:
        return "Arrow keys move, A and D turn, space grasps and releases, P pauses."

    @property
    def pause_message(self) -> str:
        return "Paused. Press P to continue."

    def __init__(self, mapping: JoystickMapping, key_source: Callable[[], dict[int, int]]) -> None:
        self.mapping = mapping
        self.key_source = key_source

    def connect(self) -> None:
        pass

    def disconnect(self) -> None:
        pass

    def get_action(self, observation: Observation | None) -> DeviceAction:
        keys = self.key_source()

        def down(code: int) -> bool:
            return bool(keys.get(code, 0) & KEY_IS_DOWN)

        def pressed(ch: str) -> bool:
            return bool(keys.get(ord(ch), 0) & KEY_WAS_TRIGGERED)

        vx = float(down(B3G_RIGHT_ARROW)) - float(down(B3G_LEFT_ARROW))
        vy = float(down(B3G_UP_ARROW)) - float(down(B3G_DOWN_ARROW))
        wz = float(down(ord("a"))) - float(down(ord("d")))
        axes = [0.0] * 32
        # through the same mapping as the joystick (dead zone is moot at +-1)
        axes[self.mapping.vx.axis] = -vx if self.mapping.vx.invert else vx
        axes[self.mapping.vy.axis] = -vy if self.mapping.vy.invert else vy
        axes[self.mapping.wz.axis] = -wz if self.mapping.wz.invert else wz
        return DeviceAction(
            map_axes(axes, self.mapping),
            grasp=pressed(" "),
            pause=pressed("p"),
            abort=bool(keys.get(ABORT_KEY, 0) & KEY_WAS_TRIGGERED),
        )

"""Input devices: one interface, three implementations (joystick, keyboard, scripted).

A device is a small class with `InputDevice.connect`, `InputDevice.get_action`
and `InputDevice.disconnect`, usable as a context manager. Every control
step the trial loop calls ``get_action(observation)`` with an `Observation`
of what a person sees (the gripper pose the arm reached, where the objects
are, which one is red, the pole, the green spot) and gets a `DeviceAction`:
the user's command ``[vx, vy, wz]`` in m/s and rad/s in the table frame, the
edges of the trigger and of the pause button since the last call, and
whether the device is connected. The loop cannot tell a person at a
joystick from a script.

- `PygameJoystick`: the paper's Logitech Extreme 3D Pro, or any joystick
  pygame sees; axes, inversions, the dead zone, the speed scale and the
  buttons come from the protocol's ``[joystick]`` table
  (`study.protocol.Joystick`). Unplugging is reported, not raised; a
  joystick plugged back in is picked up again.
- `KeyboardDevice`: arrows move, A/D turn, space is the trigger, P pauses;
  for pilots without a joystick. It reads the keys of the PyBullet window.
- `ScriptedDevice`: a function of the observation (tests, simulated
  participants); `GoalSeeker` is a simple one that does the task.

Example::

    from study.devices import PygameJoystick
    from study.protocol import load_protocol

    mapping = load_protocol("protocols/ngsc_2020.toml").protocol.joystick
    with PygameJoystick(mapping) as stick:
        action = stick.get_action(None)
"""

from __future__ import annotations

import math
import os
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from ngsc.geometry import Cylinder, signed_distance
from study.errors import Error
from study.protocol import Joystick

FloatArray = NDArray[np.float64]


class DeviceError(Error):
    """An input device is missing, not installed or cannot be opened."""


def import_pygame() -> ModuleType:
    """pygame, or a `DeviceError` with the install command."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import pygame
    except ImportError as e:
        raise DeviceError("the joystick needs pygame: pip install pygame") from e
    return pygame


@dataclass(frozen=True)
class Observation:
    """What the participant sees at one step; positions in the table frame (m), yaw (rad)."""

    t_s: float
    #: the gripper pose the arm reached [x_m, y_m, yaw_rad]
    gripper: FloatArray
    #: object centres now (n, 2); a held object is under the gripper
    objects: FloatArray
    target_index: int
    #: the object in the gripper, or None
    held: int | None
    obstacle: Cylinder
    place: Cylinder


@dataclass(frozen=True)
class DeviceAction:
    """One reading of a device."""

    #: the user's command [vx m/s, vy m/s, wz rad/s] in the table frame
    command: FloatArray = field(default_factory=lambda: np.zeros(3))
    #: the trigger went down since the last reading (grasp or release)
    grasp: bool = False
    #: the pause button went down since the last reading
    pause: bool = False
    #: False while the device is unplugged; the command is then zero
    connected: bool = True
    #: the experimenter asked to abort the trial (keyboard X while paused)
    abort: bool = False


class InputDevice(ABC):
    """A source of user commands; `connect` before the first reading, `disconnect` after."""

    name: ClassVar[str]
    #: paced in real time at the control rate (a person) or run as fast as possible
    realtime: ClassVar[bool] = True
    #: what the participant does to grasp, release and start a trial (on screen)
    start_prompt: ClassVar[str] = "Pull the trigger to start."

    @abstractmethod
    def connect(self) -> None: ...

    @abstractmethod
    def get_action(self, observation: Observation | None) -> DeviceAction: ...

    @abstractmethod
    def disconnect(self) -> None: ...

    def describe(self) -> str:
        """A short name of the device for the experimenter."""
        return self.name

    def __enter__(self) -> InputDevice:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()


# --- axis mapping (pure) ---------------------------------------------------------------------


def apply_deadzone(value: float, deadzone: float) -> float:
    """``value`` in [-1, 1] with the dead zone cut out and the rest rescaled to [-1, 1].

    Rescaling keeps the response continuous at the dead zone's edge (no jump
    from 0 to ``deadzone``) and still reaches full scale at the stop.
    """
    v = max(-1.0, min(1.0, float(value)))
    if abs(v) <= deadzone:
        return 0.0
    return math.copysign((abs(v) - deadzone) / (1.0 - deadzone), v)


def map_axes(axes: Sequence[float], mapping: Joystick) -> FloatArray:
    """The user command [vx, vy, wz] (m/s, rad/s) for raw axis values in [-1, 1].

    Dead zone per axis, then inversion, then scaling; the planar part is
    limited to ``max_speed_m_s`` so a diagonal is not faster than a straight push.
    """

    def axis(a: Any) -> float:
        raw = float(axes[a.axis]) if a.axis < len(axes) else 0.0
        v = apply_deadzone(raw, mapping.deadzone)
        return -v if a.invert else v

    vx, vy, wz = axis(mapping.vx), axis(mapping.vy), axis(mapping.wz)
    norm = math.hypot(vx, vy)
    if norm > 1.0:
        vx, vy = vx / norm, vy / norm
    return np.array(
        [vx * mapping.max_speed_m_s, vy * mapping.max_speed_m_s, wz * mapping.max_yaw_rate_rad_s]
    )


# --- pygame joystick ---------------------------------------------------------------------------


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

    def __init__(
        self, mapping: Joystick, open_joystick: Callable[[int], Any] | None = None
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


# --- keyboard (the PyBullet window's keys) ------------------------------------------------------

# PyBullet's key codes and flags (pybullet.B3G_*, KEY_*), fixed by its C API.
KEY_IS_DOWN = 1
KEY_WAS_TRIGGERED = 2
B3G_LEFT_ARROW, B3G_RIGHT_ARROW, B3G_UP_ARROW, B3G_DOWN_ARROW = 65295, 65296, 65297, 65298


class KeyboardDevice(InputDevice):
    """The keyboard of the PyBullet window: arrows move, A/D turn, space grasps, P pauses.

    ``key_source`` returns PyBullet's keyboard events (key code -> flags),
    usually `study.scene.Scene.keyboard_events` through the trial loop. Keys
    give full speed (``max_speed_m_s`` of the mapping) while held; X while
    paused asks to abort.
    """

    name = "keyboard"
    realtime = True
    start_prompt = "Press space to start."

    def __init__(self, mapping: Joystick, key_source: Callable[[], dict[int, int]]) -> None:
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
            abort=pressed("x"),
        )


# --- scripted --------------------------------------------------------------------------------


Script = Callable[[Observation], DeviceAction]


class ScriptedDevice(InputDevice):
    """A device whose readings are a function of the observation; never real time.

    ``unplugged_steps`` (reading numbers, 0-based) read as disconnected, to
    exercise the unplug path.
    """

    name = "scripted"
    realtime = False

    def __init__(self, script: Script, unplugged_steps: Sequence[int] = ()) -> None:
        self.script = script
        self.unplugged_steps = frozenset(unplugged_steps)
        self.readings = 0

    def connect(self) -> None:
        self.readings = 0

    def disconnect(self) -> None:
        pass

    def get_action(self, observation: Observation | None) -> DeviceAction:
        k = self.readings
        self.readings += 1
        if k in self.unplugged_steps:
            return DeviceAction(connected=False)
        if observation is None:
            return DeviceAction()
        return self.script(observation)


@dataclass
class GoalSeeker:
    """A script that does the task: to the red object, trigger, around the pole to green, trigger.

    It steers at ``speed_m_s`` toward the current goal; when the straight
    line would pass closer than ``clearance_m`` to the pole it aims at the
    tangent point instead. It pulls the trigger once within ``grasp_tol_m``
    of the goal and holds still for one step after each pull.
    """

    speed_m_s: float = 0.1
    clearance_m: float = 0.05
    grasp_tol_m: float = 0.008
    #: slow down within this distance of the goal so the last steps do not overshoot
    slow_radius_m: float = 0.03
    rate_hz: float = 30.0
    _cooldown: int = 0

    def __call__(self, obs: Observation) -> DeviceAction:
        pos = obs.gripper[:2]
        holding_target = obs.held == obs.target_index
        goal = obs.place.center if holding_target else obs.objects[obs.target_index]
        if obs.held is not None and not holding_target:
            goal = pos  # the wrong object: put it down right here
        delta = goal - pos
        dist = float(np.hypot(*delta))
        if self._cooldown > 0:
            self._cooldown -= 1
            return DeviceAction()
        if dist <= self.grasp_tol_m:
            self._cooldown = 1
            return DeviceAction(grasp=True)
        aim = self._aim(pos, goal, obs.obstacle)
        d = aim - pos
        n = float(np.hypot(*d))
        speed = (
            min(self.speed_m_s, dist * self.rate_hz * 0.5)
            if dist < self.slow_radius_m
            else (self.speed_m_s)
        )
        v = d / n * speed if n > 1e-12 else np.zeros(2)
        return DeviceAction(np.array([v[0], v[1], 0.0]))

    def _aim(self, pos: FloatArray, goal: FloatArray, pole: Cylinder) -> FloatArray:
        c = pole.center
        r = pole.radius_m + self.clearance_m
        seg = goal - pos
        L2 = float(seg @ seg)
        t = 0.0 if L2 < 1e-12 else float(np.clip((c - pos) @ seg / L2, 0.0, 1.0))
        closest = pos + t * seg
        if float(signed_distance(closest, pole)) + pole.radius_m >= r or t in (0.0, 1.0):
            return goal
        # go around on the side the straight line passes
        to_c = c - pos
        dist_c = float(np.hypot(*to_c))
        if dist_c <= r:  # inside the clearance ring: step straight away from the pole
            return pos - to_c / max(dist_c, 1e-9) * 0.05
        side = np.sign(seg[0] * to_c[1] - seg[1] * to_c[0]) or 1.0
        ang = math.asin(min(1.0, r / dist_c))
        base = math.atan2(to_c[1], to_c[0]) - side * ang
        return pos + dist_c * math.cos(ang) * np.array([math.cos(base), math.sin(base)])

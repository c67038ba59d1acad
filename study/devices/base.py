"""The input-device interface: what a device sees each step and what it gives back.

A device is a small class with `InputDevice.connect`, `InputDevice.get_action`
and `InputDevice.disconnect`, usable as a context manager. Every control
step the trial loop calls ``get_action(observation)`` with an `Observation`
of what a person sees (the gripper pose the arm reached, where the objects
are, which one is red, the pole, the green spot) and gets a `DeviceAction`:
the user's command ``[vx, vy, wz]`` in m/s and rad/s in the table frame, the
edges of the trigger and of the pause button since the last call, and
whether the device is connected. The loop cannot tell a person at a
joystick from a script.

Each kind also words the participant's screen for itself: `InputDevice.start_prompt`,
`InputDevice.controls` (on the start screen), `InputDevice.pause_message` and
`InputDevice.unplugged_message` (keyboard: "Press P to continue"; joystick: "Press the
pause button (button 2) to continue", and only the joystick is ever unplugged).
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from types import ModuleType
from typing import ClassVar

import numpy as np

from ngsc.geometry import Cylinder
from ngsc.types import FloatArray
from study.errors import DeviceError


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

    # What the participant's screen says about this device (each kind words its own).

    @property
    def start_prompt(self) -> str:
        """What the participant does to start a trial (the trigger also grasps and releases)."""
        return "Pull the trigger to start."

    @property
    def controls(self) -> str:
        """The device's controls, one line under the start prompt ("" shows none)."""
        return ""

    @property
    def pause_message(self) -> str:
        """The screen while the participant paused the trial: how to continue."""
        return "Paused. Press the pause button to continue."

    @property
    def unplugged_message(self) -> str:
        """The screen while the device reads as disconnected (the trial is paused)."""
        return "The input device is disconnected: trial paused. Reconnect it to continue."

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

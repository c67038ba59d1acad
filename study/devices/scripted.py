"""Scripted input: a device whose readings are a function of what it observes.

For tests and for simulated participants (`study.participants.script`);
`GoalSeeker` is a simple script that does the task.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ngsc.geometry import Cylinder, signed_distance
from ngsc.types import FloatArray
from study.devices.base import DeviceAction, InputDevice, Observation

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
        return np.asarray(
            pos + dist_c * math.cos(ang) * np.array([math.cos(base), math.sin(base)]), dtype=float
        )

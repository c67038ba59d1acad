"""A scripted trial runner without a participant or simulator: for tests and benchmarks only.

Its attempts are stored with ``runner = 'scripted'`` and
``simulated_input = True`` so they cannot pass for real data.
"""

from __future__ import annotations

import os
import signal
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

import ngsc
from study.errors import TrialAborted
from study.record.recorder import TrialOutcome, TrialRecorder
from study.runtime.runner import Station, TrialSpec

FaultKind = Literal["sigkill", "interrupt", "abort", "error", "disconnect"]


@dataclass
class ScriptedRunner:
    """Synthetic trials without a participant or simulator: for tests and benchmarks only.

    The gripper moves in a straight line to the target at the joystick's
    maximum speed, grasps, moves to the place and releases: a success. A
    trial that would take longer than its timeout ends as a timeout.
    ``faults`` maps a schedule index to (kind, step): at that step of the
    first attempt the runner kills its own process with SIGKILL, raises
    KeyboardInterrupt, raises `TrialAborted`, or raises an error, so tests
    can exercise every way a trial ends.
    """

    faults: dict[int, tuple[FaultKind, int]] = field(default_factory=dict)
    #: speed as a multiple of the joystick's maximum (fast by default: short synthetic trials)
    speed_fraction: float = 4.0
    name: str = "scripted"
    opened: bool = False
    log: list[int] = field(default_factory=list)

    def open(self) -> None:
        self.opened = True

    def station(self) -> Station:
        """Synthetic input, no window: ``simulated_input`` is True."""
        return Station(device="scripted runner (synthetic)", simulated_input=True)

    def close(self) -> None:
        self.opened = False

    def _fault(self, spec: TrialSpec, step: int) -> None:
        kind, at = self.faults.get(spec.schedule_index, (None, -1))
        if spec.attempt != 1 or step != at:
            return
        if kind == "sigkill":
            os.kill(os.getpid(), signal.SIGKILL)
        if kind == "interrupt":
            raise KeyboardInterrupt
        if kind == "abort":
            raise TrialAborted("experimenter aborted the trial (scripted)")
        if kind == "disconnect":
            raise TrialAborted("joystick disconnected (scripted)")
        if kind == "error":
            raise RuntimeError("scripted runner failure")

    def run(self, spec: TrialSpec, recorder: TrialRecorder) -> TrialOutcome:
        self.log.append(spec.schedule_index)
        env = spec.environment
        dt_s = 1.0 / spec.control_rate_hz
        speed = spec.joystick.max_speed_m_s * self.speed_fraction
        max_steps = int(spec.timeout_s * spec.control_rate_hz)
        pos = env.start.position.copy()
        yaw = env.start.yaw_rad
        legs = [("pick", env.target.center), ("place", env.place.center)]
        step = 0
        first_input_t: float | None = None
        for phase, goal in legs:
            goals = env.object_positions() if phase == "pick" else env.place.center[None, :]
            while True:
                self._fault(spec, step)
                if step >= max_steps:
                    return TrialOutcome("timeout", None if first_input_t is None else step * dt_s)
                delta = goal - pos
                dist = float(np.hypot(*delta))
                v = delta / dist * min(speed, dist / dt_s) if dist > 1e-12 else np.zeros(2)
                if first_input_t is None:
                    first_input_t = step * dt_s
                    recorder.event("first_input", first_input_t)
                pos = pos + v * dt_s
                d_goals = np.hypot(*(goals - pos).T)
                inv = 1.0 / np.maximum(d_goals, 0.005) ** 2
                recorder.sample(
                    t_s=step * dt_s,
                    phase=phase,
                    pose=(pos[0], pos[1], yaw),
                    user=(v[0], v[1], 0.0),
                    command=(v[0], v[1], 0.0),
                    robot_action=None,
                    alpha=0.0,
                    f_inv=np.eye(2),
                    beliefs=inv / inv.sum(),
                    grasped=phase == "place",
                    obstacle_distance_m=float(ngsc.signed_distance(pos, env.obstacle)),
                    loop_period_s=None if step == 0 else dt_s,
                )
                step += 1
                if float(np.hypot(*(goal - pos))) < 1e-6:
                    break
            recorder.event("grasp" if phase == "pick" else "release", step * dt_s)
        return TrialOutcome("success", step * dt_s - (first_input_t or 0.0))

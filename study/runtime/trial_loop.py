"""The 30 Hz trial loop: read the device, run the controller, move the arm, buffer the sample.

A trial (`run_trial`) follows the task's rules (`ngsc.task`: the
workspace clip, grasp and release on the trigger, the timeout), and:

- **Input.** Every step the device gets an `~study.devices.base.Observation`
  (what the participant sees) and gives the user's command and the
  trigger's edge. The first step with a non-zero command or a trigger pull
  is the first input (event ``first_input``); the trial's duration counts
  from it.
- **Motion.** The executed command of the controller (DC, NG, LB, OA) is
  integrated into the commanded pose (clipped to the workspace), the arm
  follows it by IK and the pose it reached (forward kinematics) is what
  the controller sees next and what is logged.
- **Grasp.** A trigger pull grasps the nearest object within the grasp
  radius, right or wrong (event ``grasp``, the detail says which and its
  yaw error); with nothing in reach, or the yaw not aligned where the
  rules ask for it, it is only noted.
- **Release.** The next pull releases (event ``release``): at the place
  with the red object it is the success; anywhere else the object stays
  where it was put down and the trial goes on.
- **Timeout.** After ``rules.timeout_s`` of trial time the trial ends as
  ``timeout`` (still data).
- **Faults.** An unplugged device pauses the trial (event ``disconnect``,
  a message on screen) until it is back (``reconnect``) or the experimenter
  presses X (`TrialAborted`, recorded with the reason). The pause button
  pauses and resumes. Paused time is not trial time. Ctrl-C and a closed
  window propagate (the session stores the attempt as aborted).
- **Time.** Real-time devices are paced at ``rate_hz`` against the wall
  clock and the trial time is wall time minus pauses; scripted devices run
  as fast as possible and the trial time is ``step / rate_hz``. Either way
  ``loop_period_s`` is the measured wall time since the previous step.
- **Timing kept.** A real-time trial measures how well it kept the rate
  (`RateMonitor`, definitions there) and returns it as the outcome's
  `~study.record.recorder.LoopTiming` (stored on the attempt: achieved
  rate, lowest one-second rate, overruns). While the rate over the last
  second is under `SLOW_FRACTION` (90 %) of ``rate_hz``,
  ``LoopConfig.on_slow`` gets a one-line warning, at most once per second
  of trial time: the simulation advances one period per step, so the robot
  then moves slower than commanded. Scripted trials are not timed
  (``timing`` None) and never read the clock for their trial time.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ngsc.controllers import Controller, StepContext
from ngsc.geometry import Environment, signed_distance_xy
from ngsc.task import (
    TaskRules,
    clip_to_workspace,
    grasp_attempt,
    release_attempt,
    timed_out,
)
from study.devices.base import DeviceAction, InputDevice, Observation
from study.devices.keyboard import ABORT_KEY, KEY_WAS_TRIGGERED
from study.errors import TrialAborted
from study.record.recorder import LoopTiming, TrialOutcome, TrialRecorder
from study.sim.scene import Scene

#: a trial is slow while its rate over one second is under this fraction of the protocol's
SLOW_FRACTION = 0.9
#: a step overran when its measured period exceeded this many protocol periods
OVERRUN_FACTOR = 1.5
#: the window of the lowest rate and of the slow-loop warning (s of trial time)
RATE_WINDOW_S = 1.0


@dataclass(frozen=True)
class LoopConfig:
    """One trial's timing and the task's rules; seconds."""

    rate_hz: float = 30.0
    rules: TaskRules = TaskRules()
    #: pace at rate_hz against the wall clock (people); False: as fast as possible
    realtime: bool = True
    #: the last this long of a real-time step's wait is spun, not slept (OS sleep is coarse)
    spin_s: float = 0.0015
    #: told a one-line warning while a real-time loop runs under 90 % of rate_hz
    #: (at most once per second of trial time); None: no warning
    on_slow: Callable[[str], None] | None = None
    #: how the warning names the trial, e.g. "P01 trial 5/52 (Mode B, E2)"
    label: str = "the trial"

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz}")


class Pacer:
    """Wall-clock pacing at a fixed rate: `wait` returns at the next tick (sleep, then spin).

    ``clock`` and ``sleep`` are the wall clock's (tests inject a fake one).
    """

    def __init__(
        self,
        rate_hz: float,
        spin_s: float,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
    ):
        self.dt = 1.0 / rate_hz
        self.spin_s = spin_s
        self.clock = clock
        self.sleep = sleep
        self.next = clock() + self.dt

    def wait(self) -> None:
        now = self.clock()
        if now > self.next + self.dt:  # overran a whole period: start a new grid, no catch-up burst
            self.next = now + self.dt
            return
        remaining = self.next - now - self.spin_s
        if remaining > 0:
            self.sleep(remaining)
        while self.clock() < self.next:
            pass
        self.next += self.dt

    def restart(self) -> None:
        self.next = self.clock() + self.dt


class RateMonitor:
    """How well a real-time loop keeps its rate, step by step; `timing` is the attempt's.

    Fed each control step's trial time ``t_s`` (wall time minus pauses)
    and its measured period (None after a pause). Definitions, over the
    trial's ``n`` steps at times ``t_0 .. t_{n-1}``:

    - **achieved rate**: ``(n - 1) / (t_{n-1} - t_0)``, control steps per
      second of trial time (pauses excluded);
    - **window rate** at step ``j``: with ``i`` the latest earlier step at
      least `RATE_WINDOW_S` (1 s) before it, ``(j - i) / (t_j - t_i)``:
      the steps per second over the shortest run of whole periods ending
      at ``j`` that lasts a second or more (no window cuts a period, so a
      steady 30 Hz loop gives exactly 30, not 30 or 31). None until one
      second has passed;
    - **lowest rate** (``min_rate_hz``): the lowest window rate of the
      trial; a trial shorter than one second has no window, and its
      lowest rate is its achieved rate;
    - **overruns**: steps whose measured period exceeded `OVERRUN_FACTOR`
      (1.5) protocol periods (what a frame-rate check calls a dropped frame).
    """

    def __init__(self, rate_hz: float, window_s: float = RATE_WINDOW_S) -> None:
        self.rate_hz = rate_hz
        self.window_s = window_s
        self.overrun_s = OVERRUN_FACTOR / rate_hz
        #: the trial time of every step so far
        self.times: list[float] = []
        self.overruns = 0
        self.min_rate_hz: float | None = None
        self._start = 0

    def step(self, t_s: float, period_s: float | None) -> float | None:
        """Add a step; the window rate ending at it (None within the first second)."""
        times = self.times
        times.append(t_s)
        if period_s is not None and period_s > self.overrun_s:
            self.overruns += 1
        j = len(times) - 1
        i = self._start
        while i + 1 < j and t_s - times[i + 1] >= self.window_s:
            i += 1
        self._start = i
        span = t_s - times[i]
        if j == 0 or span < self.window_s:
            return None
        rate = (j - i) / span
        if self.min_rate_hz is None or rate < self.min_rate_hz:
            self.min_rate_hz = rate
        return rate

    def timing(self) -> LoopTiming | None:
        """The attempt's `LoopTiming`; None with fewer than two steps (nothing measured)."""
        times = self.times
        if len(times) < 2 or times[-1] <= times[0]:
            return None
        achieved = (len(times) - 1) / (times[-1] - times[0])
        lowest = achieved if self.min_rate_hz is None else self.min_rate_hz
        return LoopTiming(achieved, lowest, self.overruns)


def slow_message(label: str, rate_hz: float, protocol_hz: float, t_s: float) -> str:
    """The experimenter's one-line warning of a slow loop."""
    return (
        f"warning: slow loop in {label}: {rate_hz:.1f} Hz over the last second against the"
        f" protocol's {protocol_hz:g} Hz (under {SLOW_FRACTION:.0%}) at {t_s:.1f} s of trial"
        f" time; the robot moves at {rate_hz / protocol_hz:.0%} of the commanded speed"
    )


class KeyBuffer:
    """The window's keyboard events of this step, shared by the keyboard device and the loop."""

    def __init__(self) -> None:
        self.events: dict[int, int] = {}

    def get(self) -> dict[int, int]:
        return self.events

    def abort_pressed(self) -> bool:
        """X went down in the window this step: the experimenter's abort, whatever the device."""
        return bool(self.events.get(ABORT_KEY, 0) & KEY_WAS_TRIGGERED)


# The participant's screen: the device's own words (`InputDevice.pause_message`,
# `InputDevice.unplugged_message`, `InputDevice.controls`) and these. Nothing meant for
# the experimenter: that goes to ``notify`` (the terminal).
MESSAGE_DONE = "Done."
MESSAGE_TIME_UP = "Time is up."
#: the experimenter's hint, on the terminal (never on the participant's screen)
MESSAGE_ABORT_HINT = "press X in the participant's window to abort the trial"


@dataclass
class _State:
    #: the commanded pose [x_m, y_m, yaw_rad]
    cmd_pose: list[float]
    #: the pose the arm reached [x_m, y_m, yaw_rad] (what the controller sees next)
    pose: np.ndarray
    phase_start: np.ndarray
    t_s: float = 0.0
    step: int = 0
    first_input_s: float | None = None


def run_trial(
    scene: Scene,
    device: InputDevice,
    controller: Controller,
    env: Environment,
    recorder: TrialRecorder,
    config: LoopConfig,
    keys: KeyBuffer | None = None,
    on_step: Callable[[int], None] | None = None,
    *,
    clock: Callable[[], float] = time.perf_counter,
    sleep: Callable[[float], None] = time.sleep,
    notify: Callable[[str], None] | None = None,
) -> TrialOutcome:
    """Run one trial in ``env`` (already set in ``scene``) to success or timeout (module docstring).

    ``keys`` is refreshed from the window once per step. ``clock`` and
    ``sleep`` are the wall clock's (a test injects a fake one). Raises
    `TrialAborted` when the experimenter aborts during a pause (X in the
    window); ``notify`` tells the experimenter, when a pause starts, how.
    """
    dt = 1.0 / config.rate_hz
    pose = scene.move_gripper(env.start.x_m, env.start.y_m, env.start.yaw_rad)
    st = _State(cmd_pose=env.start.as_array().tolist(), pose=pose, phase_start=pose[:2].copy())
    pacer = Pacer(config.rate_hz, config.spin_s, clock, sleep) if config.realtime else None
    monitor = RateMonitor(config.rate_hz) if config.realtime else None
    slow_below_hz = SLOW_FRACTION * config.rate_hz
    warned_at: float | None = None
    wall_start = clock()
    paused_s = 0.0
    last_wall: float | None = None
    rules = config.rules
    context: StepContext | None = None

    def observe() -> Observation:
        return Observation(
            st.t_s,
            st.pose,
            scene.object_positions(),
            env.target_index,
            scene.held,
            env.obstacle,
            env.place,
        )

    def read() -> DeviceAction:
        if keys is not None:
            keys.events = scene.keyboard_events()
        scene.reset_camera()
        return device.get_action(observe())

    def hold(reason: str, first: DeviceAction) -> None:
        """Wait out a pause (unplugged device or pause button); TrialAborted on X."""
        nonlocal paused_s
        unplugged = not first.connected
        kind = "disconnect" if unplugged else "pause"
        recorder.event(kind, st.t_s, reason)
        scene.show_text(
            "message",
            device.unplugged_message if unplugged else device.pause_message,
            line=2,
            rgb=(0.8, 0.0, 0.0),
        )
        scene.show_text("hint", "")
        if notify is not None:
            notify(f"trial paused at {st.t_s:.1f} s ({reason}): {MESSAGE_ABORT_HINT}")
        t0 = clock()
        waiter = Pacer(config.rate_hz, 0.0, clock, sleep) if config.realtime else None
        while True:
            if waiter is not None:
                waiter.wait()
            a = read()
            if a.abort or (keys is not None and keys.abort_pressed()):
                what = f"{device.describe()} unplugged" if unplugged else "trial paused"
                raise TrialAborted(f"{what}; the experimenter aborted the trial")
            if unplugged and a.connected:
                recorder.event("reconnect", st.t_s, device.describe())
                break
            if not unplugged and a.pause:
                recorder.event("resume", st.t_s)
                break
        scene.show_text("message", "")
        scene.show_text("hint", "")
        if config.realtime:
            paused_s += clock() - t0
            if pacer is not None:
                pacer.restart()

    while True:
        action = read()
        if not action.connected:
            hold(f"{device.describe()} unplugged", action)
            last_wall = None
            continue
        if action.pause:
            hold("pause button", action)
            last_wall = None
            continue
        now = clock()
        period = None if last_wall is None else now - last_wall
        last_wall = now
        if config.realtime:
            st.t_s = now - wall_start - paused_s
        else:
            st.t_s = st.step * dt
        command = np.asarray(action.command, dtype=float)
        if st.first_input_s is None and (bool(command.any()) or action.grasp):
            st.first_input_s = st.t_s
            recorder.event("first_input", st.t_s)
        held = scene.held
        if context is None:
            # The goals and the phase's start change only on a trigger pull (a grasp
            # or a release); so does the context, which checks them once.
            goals = scene.object_positions() if held is None else env.place.center[None, :]
            context = StepContext(goals, env.obstacle, st.phase_start)
        # the trusted path: st.pose is the reached pose, finite; the device's command is checked
        out = controller.step_trusted(st.pose, command, context)
        ux, uy, uw = out.command.tolist()
        x, y, yaw = st.cmd_pose
        x, y = clip_to_workspace(rules, x + ux * dt, y + uy * dt)
        st.cmd_pose = [x, y, yaw + uw * dt]
        st.pose = scene.move_gripper(*st.cmd_pose)
        reached_x, reached_y, _ = st.pose.tolist()
        recorder.record_control(
            t_s=st.t_s,
            phase="pick" if held is None else "place",
            pose=st.pose,
            output=out,
            grasped=held is not None,
            obstacle_distance_m=signed_distance_xy(reached_x, reached_y, env.obstacle),
            loop_period_s=period,
        )
        st.step += 1
        if monitor is not None:
            rate = monitor.step(st.t_s, period)
            if (
                rate is not None
                and rate < slow_below_hz
                and config.on_slow is not None
                and (warned_at is None or st.t_s - warned_at >= RATE_WINDOW_S)
            ):
                warned_at = st.t_s
                config.on_slow(slow_message(config.label, rate, config.rate_hz, st.t_s))
        if on_step is not None:
            on_step(st.step)
        if action.grasp:
            context = None
            done = _trigger(scene, env, recorder, config, st)
            if done:
                return TrialOutcome("success", _duration(st), _timing(monitor))
        if timed_out(rules, st.step, st.t_s, config.rate_hz):
            recorder.event("note", st.t_s, f"timeout after {rules.timeout_s:g} s")
            return TrialOutcome("timeout", _duration(st), _timing(monitor))
        if pacer is not None:
            pacer.wait()


def _timing(monitor: RateMonitor | None) -> LoopTiming | None:
    return None if monitor is None else monitor.timing()


def _duration(st: _State) -> float | None:
    return None if st.first_input_s is None else max(0.0, st.t_s - st.first_input_s)


def _trigger(
    scene: Scene, env: Environment, recorder: TrialRecorder, config: LoopConfig, st: _State
) -> bool:
    """Grasp or release at the reached pose (`ngsc.task`); True if this release is the success."""
    rules = config.rules
    pos = st.pose[:2]
    held = scene.held
    if held is None:
        grasp = grasp_attempt(rules, st.pose, scene.object_positions())
        if not grasp.in_reach:
            recorder.event(
                "note",
                st.t_s,
                f"trigger with no object within {rules.grasp_radius_m * 100:g} cm"
                f" (nearest {grasp.distance_m * 100:.1f} cm)",
            )
            return False
        i = grasp.index
        detail = {
            "object": i,
            "target": i == env.target_index,
            "distance_m": round(grasp.distance_m, 5),
            "yaw_error_rad": round(grasp.yaw_error_rad, 4),
        }
        if not grasp.aligned:
            recorder.event("note", st.t_s, "grasp refused, yaw not aligned " + json.dumps(detail))
            return False
        scene.grasp(i, pos)
        st.phase_start = pos.copy()
        recorder.event("grasp", st.t_s, json.dumps(detail))
        return False
    index = held
    scene.release(pos)
    st.phase_start = pos.copy()
    result = release_attempt(rules, pos, index, env.target_index, env.place.center)
    to_place, success = result.place_distance_m, result.success
    recorder.event(
        "release",
        st.t_s,
        json.dumps(
            {
                "object": index,
                "target": index == env.target_index,
                "x_m": round(float(pos[0]), 5),
                "y_m": round(float(pos[1]), 5),
                "place_distance_m": round(to_place, 5),
                "success": success,
            }
        ),
    )
    return success

"""``study check-station``: does this computer hold the protocol's loop rate with the real window?

Before a session, as the frame-rate checks of experiment software do
(PsychoPy's timing test): `check_station` opens the participant's window
(PyBullet GUI) at the chosen size and the chosen device (joystick or
keyboard), and runs the real trial loop (`study.runtime.trial_loop.run_trial`)
under the protocol's heaviest controller, NG with the protocol's robot
policy (the shipped network), in the study environment with the most
objects. No person is needed: the device is read every step as in a
session (its cost counts), but the command is a sweep at the joystick's
full speed from goal to goal that never pulls the trigger, so the
controller and the arm work all the time. The first ``warmup_s`` (1 s) are
not measured (the window's first frames, caches).

What it measures, over the next ``seconds``:

- the loop period (``samples.loop_period_s`` of the run): median, p99, max;
- dropped frames: periods over 1.5 protocol periods (the loop's overruns);
- the achieved rate and the lowest one-second rate
  (`study.runtime.trial_loop.RateMonitor`, as stored with each attempt).

It passes (`StationCriteria`) when the period's p99 is within 2 ms of the
protocol's period (DESIGN: "period p99 within 2 ms of 33.3 ms"), no frame
is dropped, and the lowest one-second rate is at least 90 % of the
protocol's (below it, `study run` warns and `study status` flags the trial).

Example::

    from study.config.protocol import DEFAULT_PROTOCOL, load_protocol
    from study.runtime.station import check_station

    result = check_station(load_protocol(DEFAULT_PROTOCOL), device="keyboard", seconds=10)
    print("\\n".join(result.lines()))
    raise SystemExit(0 if result.passed else 1)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from ngsc.geometry import Environment
from ngsc.registry import make_controller
from ngsc.types import FloatArray
from study.config.protocol import ProtocolFile
from study.devices.base import DeviceAction, InputDevice, Observation
from study.devices.joystick import PygameJoystick
from study.devices.keyboard import KeyboardDevice
from study.errors import Error
from study.record import schema
from study.record.recorder import TrialRecorder
from study.runtime.trial_loop import (
    OVERRUN_FACTOR,
    SLOW_FRACTION,
    KeyBuffer,
    LoopConfig,
    RateMonitor,
    run_trial,
)
from study.sim.display import require_display
from study.sim.scene import Scene, SceneConfig

STATION_DEVICES: tuple[str, ...] = ("joystick", "keyboard")


@dataclass(frozen=True)
class StationCriteria:
    """What a station must hold to pass: p99 of the period, dropped frames, the lowest rate."""

    #: the period's p99 may exceed the protocol's period by this much (s)
    p99_margin_s: float = 0.002
    #: dropped frames (periods over 1.5 protocol periods) allowed
    max_dropped: int = 0
    #: the lowest one-second rate, as a fraction of the protocol's, at least
    min_rate_fraction: float = SLOW_FRACTION


@dataclass(frozen=True)
class StationCheck:
    """The result of `check_station`: what ran, the measurements, and the verdict."""

    device: str
    window_px: tuple[int, int]
    environment: str
    policy: str
    rate_hz: float
    #: measured periods after the warm-up (s)
    periods_s: tuple[float, ...]
    #: seconds of trial time measured
    measured_s: float
    achieved_rate_hz: float
    min_rate_hz: float
    #: readings in which the device was unplugged
    unplugged_readings: int = 0
    criteria: StationCriteria = StationCriteria()

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def median_s(self) -> float:
        return float(np.median(self.periods_s)) if self.periods_s else float("nan")

    @property
    def p99_s(self) -> float:
        return float(np.percentile(self.periods_s, 99)) if self.periods_s else float("nan")

    @property
    def max_s(self) -> float:
        return max(self.periods_s) if self.periods_s else float("nan")

    @property
    def dropped(self) -> int:
        limit = OVERRUN_FACTOR * self.period_s
        return sum(1 for p in self.periods_s if p > limit)

    def failures(self) -> list[str]:
        """Why the station fails, one reason per criterion missed; empty when it passes."""
        c = self.criteria
        out = []
        if not self.periods_s:
            return ["no loop period was measured"]
        p99_limit = self.period_s + c.p99_margin_s
        if not self.p99_s <= p99_limit:
            out.append(f"period p99 {self.p99_s * 1e3:.2f} ms > {p99_limit * 1e3:.2f} ms")
        if self.dropped > c.max_dropped:
            out.append(f"{self.dropped} dropped frame(s) (allowed {c.max_dropped})")
        rate_limit = c.min_rate_fraction * self.rate_hz
        if not self.min_rate_hz >= rate_limit:
            out.append(f"lowest 1 s rate {self.min_rate_hz:.1f} Hz < {rate_limit:.1f} Hz")
        if self.unplugged_readings:
            out.append(f"the {self.device} read as unplugged {self.unplugged_readings} time(s)")
        return out

    @property
    def passed(self) -> bool:
        return not self.failures()

    def lines(self) -> list[str]:
        """The report, one line per measurement and the verdict last."""
        c = self.criteria
        ms = 1e3
        p99_limit = self.period_s + c.p99_margin_s
        ok = "ok" if self.p99_s <= p99_limit else "FAIL"
        drop_ok = "ok" if self.dropped <= c.max_dropped else "FAIL"
        rate_limit = c.min_rate_fraction * self.rate_hz
        rate_ok = "ok" if self.min_rate_hz >= rate_limit else "FAIL"
        w, h = self.window_px
        lines = [
            f"station check: {self.device}, window {w}x{h}, NG in {self.environment}"
            f" ({self.policy} policy), {self.measured_s:.1f} s at {self.rate_hz:g} Hz",
            f"period: median {self.median_s * ms:.2f} ms, p99 {self.p99_s * ms:.2f} ms, max"
            f" {self.max_s * ms:.2f} ms (nominal {self.period_s * ms:.2f} ms; p99 limit"
            f" {p99_limit * ms:.2f} ms) {ok}",
            f"dropped frames (period > {OVERRUN_FACTOR:g} x nominal,"
            f" {OVERRUN_FACTOR * self.period_s * ms:.1f} ms): {self.dropped} of"
            f" {len(self.periods_s)} (allowed {c.max_dropped}) {drop_ok}",
            f"rate: achieved {self.achieved_rate_hz:.1f} Hz, lowest over 1 s"
            f" {self.min_rate_hz:.1f} Hz (limit {rate_limit:.1f} Hz, {c.min_rate_fraction:.0%})"
            f" {rate_ok}",
        ]
        if self.unplugged_readings:
            lines.append(
                f"the {self.device} read as unplugged {self.unplugged_readings} time(s) FAIL"
            )
        if self.passed:
            lines.append(f"PASS: this computer holds the protocol's {self.rate_hz:g} Hz")
        else:
            lines.append(
                f"FAIL: this computer does not hold the protocol's {self.rate_hz:g} Hz ("
                + "; ".join(self.failures())
                + "); close other programs, use a smaller --window, or another computer"
            )
        return lines


@dataclass
class Sweep:
    """Input that keeps the controller busy: full speed toward each goal in turn, no trigger.

    It heads for the objects and the place one after the other, moving on
    within ``reach_m`` of a goal or after ``switch_s``.
    """

    speed_m_s: float
    switch_s: float = 2.0
    reach_m: float = 0.015
    _goal: int = 0
    _since_s: float = 0.0

    def __call__(self, obs: Observation) -> FloatArray:
        goals = np.vstack([obs.objects, obs.place.center[None, :]])
        pos = obs.gripper[:2]
        delta = goals[self._goal % len(goals)] - pos
        if float(np.hypot(*delta)) < self.reach_m or obs.t_s - self._since_s >= self.switch_s:
            self._goal = (self._goal + 1) % len(goals)
            self._since_s = obs.t_s
            delta = goals[self._goal] - pos
        n = float(np.hypot(*delta))
        v = delta / n * self.speed_m_s if n > 1e-9 else np.zeros(2)
        return np.array([v[0], v[1], 0.0])


class BusyInput(InputDevice):
    """A real device read every step (its cost counts), its command replaced by a `Sweep`.

    Its trigger, pause and abort are ignored and an unplugged reading is
    only counted, so the check runs unattended.
    """

    name = "station check"
    realtime = True

    def __init__(self, device: InputDevice, sweep: Sweep) -> None:
        self.device = device
        self.sweep = sweep
        self.unplugged_readings = 0

    def connect(self) -> None:
        self.device.connect()

    def disconnect(self) -> None:
        self.device.disconnect()

    def describe(self) -> str:
        return self.device.describe()

    def get_action(self, observation: Observation | None) -> DeviceAction:
        reading = self.device.get_action(observation)
        if not reading.connected:
            self.unplugged_readings += 1
        if observation is None:
            return DeviceAction()
        return DeviceAction(self.sweep(observation))


def heaviest_environment(pf: ProtocolFile) -> Environment:
    """The protocol's study environment with the most objects (the most goals for NG)."""
    envs = [pf.environments[n] for n in pf.protocol.design.environments]
    return max(envs, key=lambda e: len(e.objects))


def _open_device(kind: str, pf: ProtocolFile, keys: KeyBuffer) -> InputDevice:
    mapping = pf.protocol.joystick
    if kind == "joystick":
        return PygameJoystick(mapping)
    if kind == "keyboard":
        return KeyboardDevice(mapping, keys.get)
    raise Error(f"device must be one of {', '.join(STATION_DEVICES)}, got {kind!r}")


def measured(
    times_s: Sequence[float], periods_s: Sequence[float | None], rate_hz: float, from_s: float
) -> tuple[tuple[float, ...], float, float, float]:
    """(periods, seconds, achieved Hz, lowest 1 s Hz) of the steps at or after ``from_s``."""
    monitor = RateMonitor(rate_hz)
    kept: list[float] = []
    first: float | None = None
    for t, period in zip(times_s, periods_s, strict=True):
        if t < from_s:
            continue
        if first is None:
            first = t
            period = None  # its period began in the warm-up
        monitor.step(t, period)
        if period is not None:
            kept.append(period)
    timing = monitor.timing()
    if timing is None or first is None:
        return tuple(kept), 0.0, 0.0, 0.0
    return tuple(kept), monitor.times[-1] - first, timing.achieved_rate_hz, timing.min_rate_hz


def check_station(
    pf: ProtocolFile,
    device: str = "joystick",
    window_px: tuple[int, int] = (1280, 800),
    seconds: float = 10.0,
    *,
    warmup_s: float = 1.0,
    criteria: StationCriteria = StationCriteria(),
    warn: Callable[[str], None] | None = None,
    log_path: Path | None = None,
) -> StationCheck:
    """Run the trial loop in the real window with ``device`` for ``seconds``; the measurements.

    ``log_path`` takes PyBullet's console output (`study.sim.scene.SceneConfig.log_path`),
    as in ``study run``; None leaves it on the terminal.

    Raises `study.errors.SceneError` ("no display: ...") without a display,
    `study.errors.DeviceError` without the device. ``warn`` gets the loop's
    slow-loop warnings as they happen.
    """
    if device not in STATION_DEVICES:
        raise Error(f"device must be one of {', '.join(STATION_DEVICES)}, got {device!r}")
    if not seconds > 0:
        raise Error(f"seconds must be > 0, got {seconds}")
    require_display("study check-station")
    from study.runtime.teleop import make_policy  # the policy of the runner, and its fallback

    p = pf.protocol
    rate_hz = p.timing.control_rate_hz
    env = heaviest_environment(pf)
    keys = KeyBuffer()
    limits = threadpool_limits(limits=1)  # as the runner: no BLAS thread pool for tiny matrices
    scene: Scene | None = None
    busy: BusyInput | None = None
    try:
        policy, policy_name = make_policy(p.controllers.robot_policy, warn=warn)
        real = _open_device(device, pf, keys)
        real.connect()  # DeviceError without it: nothing else is opened yet
        busy = BusyInput(real, Sweep(speed_m_s=p.joystick.max_speed_m_s))
        width, height = window_px
        scene = Scene(
            SceneConfig(
                gui=True,
                window_width_px=width,
                window_height_px=height,
                window_title=f"{p.name}: station check",
                log_path=log_path,
            )
        ).connect()
        scene.set_environment(env)
        scene.set_camera(p.display)
        scene.show_text("caption", f"Station check: {seconds:g} s, nothing to do", line=0)
        controller = make_controller("NG", pf.controller_params, policy, 0)
        rules = dataclasses.replace(pf.task_rules, timeout_s=warmup_s + seconds)
        config = LoopConfig(
            rate_hz=rate_hz, rules=rules, realtime=True, on_slow=warn, label="the station check"
        )
        recorder = TrialRecorder(None, 0)
        run_trial(scene, busy, controller, env, recorder, config, keys=keys)
        t_col = schema.SAMPLE_COLUMN_NAMES.index("t_s")
        p_col = schema.SAMPLE_COLUMN_NAMES.index("loop_period_s")
        periods, span, achieved, lowest = measured(
            [row[t_col] for row in recorder.samples],
            [row[p_col] for row in recorder.samples],
            rate_hz,
            warmup_s,
        )
        return StationCheck(
            device=busy.describe(),
            window_px=window_px,
            environment=env.name,
            policy=policy_name,
            rate_hz=rate_hz,
            periods_s=periods,
            measured_s=span,
            achieved_rate_hz=achieved,
            min_rate_hz=lowest,
            unplugged_readings=busy.unplugged_readings,
            criteria=criteria,
        )
    finally:
        if busy is not None:
            busy.disconnect()
        if scene is not None:
            scene.disconnect()
        limits.restore_original_limits()

"""The PyBullet teleoperation runner behind ``study run``: scene, device, controller, trial loop.

`make_runner` is the ``pybullet`` entry of `study.runtime.registry.RUNNERS`. It
opens one input device and one PyBullet client for the whole run (a
window for people, headless for scripted input) and runs each trial: a
start screen ("Trial 5 of 48", "Mode B", "Pull the trigger to start.",
and the device's controls), then `study.runtime.trial_loop.run_trial`,
then the result ("Done." or "Time is up.") for `PyBulletRunner.result_screen_s`
(1.5 s). The device is chosen by ``device=`` or the ``STUDY_DEVICE``
environment variable: ``joystick`` (default), ``keyboard`` or ``scripted``.

`PyBulletRunner.open` opens the device first (given the protocol's
``joystick`` mapping), so a missing joystick is a `study.errors.DeviceError`
before any window or attempt; then the window. `PyBulletRunner.station`
is the device, whether its input is simulated (scripted), the screen and
the window size, stored with each attempt.

The participant's screen only says what the participant needs, worded
for the device in use (`study.devices.base.InputDevice.controls` and
friends); what the experimenter needs (X in the window aborts a paused
trial or its start screen) goes to ``notify``, the experimenter's
terminal in ``study run``.

Faults become aborted attempts with a reason (`study.errors.TrialAborted`):
the window closed, the experimenter aborting while a trial is paused.
Ctrl-C propagates to the session, which stores the attempt as aborted.

Example::

    STUDY_DEVICE=keyboard study run --participant P01 --db study.db

    from study.runtime.teleop import make_runner
    runner = make_runner(device="scripted")      # headless, as fast as possible
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from threadpoolctl import threadpool_limits

import ngsc
from ngsc.policy import AnalyticExpert, RobotPolicy
from ngsc.registry import make_controller
from study.devices.base import InputDevice
from study.devices.joystick import PygameJoystick
from study.devices.keyboard import KeyboardDevice
from study.devices.mapping import JoystickMapping
from study.devices.scripted import GoalSeeker, Script, ScriptedDevice
from study.errors import Error, TrialAborted, WindowClosedError
from study.record.recorder import TrialOutcome, TrialRecorder
from study.runtime.runner import Station, TrialSpec
from study.runtime.trial_loop import (
    MESSAGE_ABORT_HINT,
    MESSAGE_DONE,
    MESSAGE_TIME_UP,
    KeyBuffer,
    LoopConfig,
    Pacer,
    run_trial,
)
from study.sim.display import screen_size_px
from study.sim.scene import Scene, SceneConfig

DeviceKind = Literal["joystick", "keyboard", "scripted"]
DEVICES: tuple[str, ...] = ("joystick", "keyboard", "scripted")


def make_policy(kind: str, warn: Callable[[str], None] | None = None) -> tuple[RobotPolicy, str]:
    """The robot policy for ``TrialSpec.robot_policy`` and the name of what was used.

    ``"network"`` loads the trained network with `ngsc.inference` (numpy: a
    process that runs trials never imports torch or the training code);
    while its weights are missing or stale it falls back to
    `ngsc.AnalyticExpert` and says so through ``warn``, and the name
    returned is ``"analytic (network unavailable: ...)"``, which each trial
    records.
    """
    if kind == "analytic":
        return AnalyticExpert(), "analytic"
    if kind != "network":
        raise Error(f"robot_policy must be 'network' or 'analytic', got {kind!r}")
    try:
        from ngsc import inference

        return inference.load_default_policy(), "network"
    except (ImportError, AttributeError, OSError, ngsc.Error) as e:
        why = f"{type(e).__name__}: {e}"
        name = f"analytic (network unavailable: {why})"
        (warn or _stderr)(
            f"warning: the trained robot policy is not available ({why}); using the analytic"
            " expert (ngsc.AnalyticExpert) instead. Each trial records this."
        )
        return AnalyticExpert(), name


def _stderr(message: str) -> None:
    print(message, file=sys.stderr)


def trial_caption(spec: TrialSpec, position: tuple[int, int] | None) -> str:
    """What the screen says about where the participant is: "Trial 5 of 48" or "Practice 2 of 4".

    ``position`` is (n, of) among the participant's trials of the same kind
    (practice or not, `TrialSpec.position`); without it the schedule
    position is shown.
    """
    kind = "Practice" if spec.practice else "Trial"
    if position is None:
        return f"{kind} {spec.schedule_index} of {spec.schedule_length}"
    return f"{kind} {position[0]} of {position[1]}"


@dataclass
class PyBulletRunner:
    """Teleoperation trials in the PyBullet scene (module docstring); a `TrialRunner`."""

    device_kind: DeviceKind = "joystick"
    gui: bool = True
    #: scripted input: a script per trial (default `GoalSeeker` at the joystick's speed)
    script_factory: Callable[[TrialSpec], Script] | None = None
    #: show the start screen and wait for the trigger before each trial (people only)
    start_screen: bool = True
    #: overrides the protocol's ``task.grasp_yaw_tolerance_rad`` when set
    grasp_yaw_tolerance_rad: float | None = None
    scene_config: SceneConfig | None = None
    #: the window's (width, height) in pixels when ``scene_config`` is not given
    window_px: tuple[int, int] | None = None
    #: the window's title when ``scene_config`` is not given (None: `SceneConfig`'s)
    window_title: str | None = None
    #: where PyBullet's console output goes when ``scene_config`` is not given
    #: (`SceneConfig.log_path`; None: the terminal)
    log_path: Path | None = None
    #: the scripted device's unplugged readings (fault tests)
    unplugged_steps: tuple[int, ...] = ()
    #: the experimenter's slow-loop warnings (`LoopConfig.on_slow`), e.g. print to stderr
    warn: Callable[[str], None] | None = None
    #: the protocol's ``[joystick]`` mapping: with it `open` opens and checks the device
    #: (without it, the device opens at the first trial, from `TrialSpec.joystick`)
    joystick: JoystickMapping | None = None
    #: what the experimenter is told (which key aborts, a trial paused); default stderr
    notify: Callable[[str], None] | None = None
    #: ``trials.device`` of the attempts; default the device's `describe`
    device_label: str | None = None
    #: how long the result ("Done.", "Time is up.") stays on the participant's screen (s);
    #: after the trial ended, so it never adds to a duration
    result_screen_s: float = 1.5
    #: the wall clock of the start and result screens, and its sleep (tests inject fakes)
    clock: Callable[[], float] = time.perf_counter
    sleep: Callable[[float], None] = time.sleep
    name: str = "pybullet"
    scene: Scene | None = None
    device: InputDevice | None = None
    keys: KeyBuffer = field(default_factory=KeyBuffer)
    _policies: dict[str, tuple[RobotPolicy, str]] = field(default_factory=dict)
    _thread_limits: Any = None
    _screen_px: tuple[int, int] | None = None
    #: the clock time until which the last result stays on screen, None when none is shown
    _result_until: float | None = None
    _rate_hz: float = 30.0
    #: whether `open` made ``scene`` (and `close` may keep it for the next runner)
    _own_scene: bool = False

    def _notify(self, message: str) -> None:
        (self.notify or _stderr)(message)

    def open(self) -> None:
        """Open and check the input device, then the window; nothing if already open.

        Raises `study.errors.DeviceError` for a missing device (before any
        window opens) and `study.errors.SceneError` without a display; what
        was opened is closed again.
        """
        if self.scene is not None and self.scene.is_connected():
            return
        try:
            if self.joystick is not None and self.device_kind != "scripted":
                self.device = self._new_device(self.joystick)
            # The policy's matrices are tiny: a BLAS thread pool only adds
            # hand-offs, and its idle threads spin for the core the loop needs.
            self._thread_limits = threadpool_limits(limits=1)
            config = self.scene_config
            if config is None:
                config = SceneConfig(gui=self.gui, log_path=self.log_path)
                if self.window_px is not None:
                    width, height = self.window_px
                    config = dataclasses.replace(
                        config, window_width_px=width, window_height_px=height
                    )
                if self.window_title is not None:
                    config = dataclasses.replace(config, window_title=self.window_title)
            self._screen_px = screen_size_px() if config.gui else None
            self.scene = _connected_scene(config)
            self._own_scene = True
        except BaseException:
            self.close()
            raise
        if self.device_kind != "scripted" and self.start_screen:
            log = self.scene.config.log_path
            self._notify(
                "experimenter: X in the participant's window aborts a trial at its start"
                " screen or while it is paused; Ctrl-C here stops the run (the trial is stored"
                " as aborted and runs again on resume)"
                + (f"; PyBullet's console output goes to {log}" if log is not None else "")
            )

    def station(self) -> Station:
        """The device, simulated input (scripted), the screen and window (None headless)."""
        if self.device_label is not None:
            device = self.device_label
        elif self.device is not None and self.device_kind != "scripted":
            device = self.device.describe()
        else:
            device = self.device_kind
        config = self.scene.config if self.scene is not None else None
        window = None
        if config is not None and config.gui:
            window = (config.window_width_px, config.window_height_px)
        return Station(
            device=device,
            simulated_input=self.device_kind == "scripted",
            screen_px=self._screen_px,
            window_px=window,
        )

    def _new_device(self, mapping: JoystickMapping) -> InputDevice:
        """The joystick or keyboard, connected (`study.errors.DeviceError` if missing)."""
        device: InputDevice
        if self.device_kind == "joystick":
            device = PygameJoystick(mapping)
        elif self.device_kind == "keyboard":
            device = KeyboardDevice(mapping, self.keys.get)
        else:
            raise Error("a scripted device is made per trial")  # pragma: no cover
        device.connect()
        return device

    def _device(self, spec: TrialSpec) -> InputDevice:
        if self.device is not None and self.device_kind != "scripted":
            return self.device
        if self.device_kind != "scripted":
            self.device = self._new_device(spec.joystick)
            return self.device
        script = (
            self.script_factory(spec)
            if self.script_factory is not None
            else GoalSeeker(speed_m_s=spec.joystick.max_speed_m_s, rate_hz=spec.control_rate_hz)
        )
        self.device = ScriptedDevice(script, self.unplugged_steps)
        self.device.connect()
        return self.device

    def _policy(self, kind: str) -> tuple[RobotPolicy, str]:
        if kind not in self._policies:
            self._policies[kind] = make_policy(kind, self.notify)
        return self._policies[kind]

    def run(self, spec: TrialSpec, recorder: TrialRecorder) -> TrialOutcome:
        scene = self.scene
        if scene is None:
            raise Error("PyBulletRunner.run before open()")
        try:
            return self._run(scene, spec, recorder)
        except WindowClosedError as e:
            raise TrialAborted(f"{e}; the trial was aborted") from None

    def _run(self, scene: Scene, spec: TrialSpec, recorder: TrialRecorder) -> TrialOutcome:
        device = self._device(spec)
        self._rate_hz = spec.control_rate_hz
        self._finish_result(scene, device)
        policy, policy_name = self._policy(spec.robot_policy)
        controller = make_controller(
            spec.method, spec.controller_params, policy, spec.controller_seed
        )
        recorder.event("note", 0.0, f"robot policy: {policy_name}; input: {device.describe()}")
        scene.set_environment(spec.environment)
        scene.set_camera(spec.camera)
        caption = trial_caption(spec, spec.position)
        scene.show_text("caption", f"{caption}    {spec.method_label}", line=0)
        if device.realtime and self.start_screen:
            self._start_screen(scene, device, spec)
        rules = spec.rules
        if self.grasp_yaw_tolerance_rad is not None:
            rules = dataclasses.replace(rules, grasp_yaw_tolerance_rad=self.grasp_yaw_tolerance_rad)
        config = LoopConfig(
            rate_hz=spec.control_rate_hz,
            rules=rules,
            realtime=device.realtime,
            on_slow=self.warn,
            label=f"{spec.participant} trial {spec.schedule_index}/{spec.schedule_length}"
            f" ({spec.method_label}, {spec.environment.name})",
        )
        outcome = run_trial(
            scene,
            device,
            controller,
            spec.environment,
            recorder,
            config,
            keys=self.keys,
            notify=self._notify if device.realtime else None,
        )
        if device.realtime:
            # shown now, kept for result_screen_s while the session stores the trial
            # (the next trial, or close, waits out the rest): the duration is already taken
            success = outcome.outcome == "success"
            scene.show_text("hint", "")
            scene.show_text(
                "message",
                MESSAGE_DONE if success else MESSAGE_TIME_UP,
                line=2,
                rgb=(0.05, 0.45, 0.05) if success else (0.8, 0.0, 0.0),
            )
            self._result_until = self.clock() + self.result_screen_s
        return outcome

    def _finish_result(self, scene: Scene, device: InputDevice | None) -> None:
        """Keep the last result on screen until its time is up; then clear it.

        The window stays responsive, and the device is read (and its
        readings dropped) at least once, so a trigger pulled meanwhile
        does not start the next trial.
        """
        if self._result_until is None:
            return
        until, self._result_until = self._result_until, None
        pacer = Pacer(self._rate_hz, 0.0, self.clock, self.sleep)
        while True:
            self.keys.events = scene.keyboard_events()
            scene.reset_camera()
            if device is not None and device.realtime:
                device.get_action(None)
            if self.clock() >= until:
                break
            pacer.wait()
        scene.show_text("message", "")

    def _start_screen(self, scene: Scene, device: InputDevice, spec: TrialSpec) -> None:
        """Wait for the trigger; the participant rests here between trials.

        The screen shows the device's start prompt and controls; while the
        device is unplugged, its unplugged message. X in the window (any
        device) aborts; the experimenter is told so on the terminal.
        """
        pacer = Pacer(spec.control_rate_hz, 0.0, self.clock, self.sleep)

        def prompt() -> None:
            scene.show_text("message", device.start_prompt, line=2)
            scene.show_text("hint", device.controls, line=3, size=1.2)

        prompt()
        unplugged = False
        while True:
            pacer.wait()
            self.keys.events = scene.keyboard_events()
            scene.reset_camera()
            action = device.get_action(None)
            if not action.connected and not unplugged:
                unplugged = True
                scene.show_text("message", device.unplugged_message, line=2, rgb=(0.8, 0.0, 0.0))
                scene.show_text("hint", "")
                self._notify(
                    f"{device.describe()} unplugged at the start screen of trial"
                    f" {spec.schedule_index}: plug it back in; {MESSAGE_ABORT_HINT}"
                )
            elif action.connected and unplugged:
                unplugged = False
                prompt()
            if action.abort or self.keys.abort_pressed():
                raise TrialAborted("the experimenter aborted the trial at its start screen")
            if action.grasp and action.connected:
                break
        scene.show_text("message", "")
        scene.show_text("hint", "")

    def close(self) -> None:
        """Wait out the last result on screen, then close the device and the window."""
        try:
            if self.scene is not None and self.scene.is_connected():
                self._finish_result(self.scene, self.device)
        except Error:
            pass  # the window went away meanwhile: nothing left to show
        finally:
            self._result_until = None
            if self.device is not None:
                self.device.disconnect()
                self.device = None
            if self.scene is not None:
                if self._own_scene:
                    _release_scene(self.scene)
                else:
                    self.scene.disconnect()
                self.scene = None
                self._own_scene = False
            if self._thread_limits is not None:
                self._thread_limits.restore_original_limits()
                self._thread_limits = None


#: a headless scene a closed runner left connected, for the next runner of this process
_IDLE_SCENES: list[Scene] = []


def _connected_scene(config: SceneConfig) -> Scene:
    """A connected scene for ``config``: the idle headless one if it has this config (a
    window is always a new one).

    Connecting a client and loading the Panda costs about 45 ms; a dry-run's
    or a sweep's worker opens a runner for every participant. Nothing of a
    scene carries over to a trial: `Scene.set_environment` puts the
    cylinders, the fingers and the arm back for each one.
    """
    while _IDLE_SCENES:
        scene = _IDLE_SCENES.pop()
        # each trial sets its own camera: the one the last trial left counts for nothing
        same = dataclasses.replace(scene.config, camera=config.camera) == config
        if same and scene.is_connected():
            scene.set_camera(config.camera)
            return scene
        scene.disconnect()
    return Scene(config).connect()


def _release_scene(scene: Scene) -> None:
    """Keep a headless scene for the next runner (one at most); disconnect any other."""
    if scene.config.gui or not scene.is_connected() or _IDLE_SCENES:
        scene.disconnect()
    else:
        _IDLE_SCENES.append(scene)


def make_runner(
    device: str | None = None,
    gui: bool | None = None,
    **options: Any,
) -> PyBulletRunner:
    """The ``pybullet`` runner: ``device`` joystick (default), keyboard or scripted.

    ``device`` defaults to ``STUDY_DEVICE`` or ``joystick``; ``gui`` to a
    window for people and headless for scripted input. A scripted runner is
    named ``pybullet-scripted`` and its station says ``simulated_input``, so
    its trials cannot pass for a person's. The other ``options`` are
    `PyBulletRunner`'s fields; ``study run`` gives ``joystick`` (the
    protocol's mapping, so `PyBulletRunner.open` checks the device),
    ``window_px``, ``window_title`` (the study's name), ``log_path``
    (PyBullet's console output), ``notify`` and ``warn``.
    """
    kind = device or os.environ.get("STUDY_DEVICE", "joystick")
    if kind not in DEVICES:
        raise Error(f"device must be one of {', '.join(DEVICES)}, got {kind!r}")
    window = gui if gui is not None else kind != "scripted"
    name = options.pop("name", "pybullet" if kind != "scripted" else "pybullet-scripted")
    return PyBulletRunner(device_kind=kind, gui=window, name=name, **options)  # type: ignore[arg-type]

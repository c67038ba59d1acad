"""The PyBullet teleoperation runner behind ``study run``: scene, device, controller, trial loop.

`make_runner` is the ``pybullet`` entry of `study.runtime.registry.RUNNERS`. It
opens one PyBullet client for the whole run (a window for people,
headless for scripted input) and one input device, and runs each trial:
a start screen ("Trial 5 of 48", "Mode B", "pull the trigger to start"),
then `study.runtime.trial_loop.run_trial`. The device is chosen by
``device=`` or the ``STUDY_DEVICE`` environment variable: ``joystick``
(default), ``keyboard`` or ``scripted``.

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
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

from threadpoolctl import threadpool_limits

import ngsc
from ngsc.controllers import make_controller
from ngsc.policy import AnalyticExpert, RobotPolicy
from study.devices.base import InputDevice
from study.devices.joystick import PygameJoystick
from study.devices.keyboard import KeyboardDevice
from study.devices.scripted import GoalSeeker, Script, ScriptedDevice
from study.errors import Error, TrialAborted, WindowClosedError
from study.record.recorder import TrialOutcome, TrialRecorder
from study.runtime.runner import TrialSpec
from study.runtime.trial_loop import MESSAGE_ABORT_HINT, KeyBuffer, LoopConfig, Pacer, run_trial
from study.sim.scene import Scene, SceneConfig

DeviceKind = Literal["joystick", "keyboard", "scripted"]
DEVICES: tuple[str, ...] = ("joystick", "keyboard", "scripted")


def make_policy(kind: str, warn: Callable[[str], None] | None = None) -> tuple[RobotPolicy, str]:
    """The robot policy for ``TrialSpec.robot_policy`` and the name of what was used.

    ``"network"`` loads the trained network from `ngsc.network`; while that
    module (or its weights) is missing it falls back to
    `ngsc.AnalyticExpert` and says so through ``warn``, and the name
    returned is ``"analytic (network unavailable: ...)"``, which each trial
    records.
    """
    if kind == "analytic":
        return AnalyticExpert(), "analytic"
    if kind != "network":
        raise Error(f"robot_policy must be 'network' or 'analytic', got {kind!r}")
    try:
        from ngsc import network

        return network.load_default_policy(), "network"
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
    #: the scripted device's unplugged readings (fault tests)
    unplugged_steps: tuple[int, ...] = ()
    name: str = "pybullet"
    scene: Scene | None = None
    device: InputDevice | None = None
    keys: KeyBuffer = field(default_factory=KeyBuffer)
    _policies: dict[str, tuple[RobotPolicy, str]] = field(default_factory=dict)
    _thread_limits: Any = None

    def open(self) -> None:
        # The policy's matrices are tiny: a BLAS thread pool only adds
        # hand-offs, and its idle threads spin for the core the loop needs.
        self._thread_limits = threadpool_limits(limits=1)
        config = self.scene_config
        if config is None:
            config = SceneConfig(gui=self.gui)
            if self.window_px is not None:
                width, height = self.window_px
                config = dataclasses.replace(config, window_width_px=width, window_height_px=height)
        self.scene = Scene(config).connect()

    def _device(self, spec: TrialSpec) -> InputDevice:
        if self.device is not None and self.device_kind != "scripted":
            return self.device
        if self.device_kind == "joystick":
            self.device = PygameJoystick(spec.joystick)
        elif self.device_kind == "keyboard":
            self.device = KeyboardDevice(spec.joystick, self.keys.get)
        else:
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
            self._policies[kind] = make_policy(kind)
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
        config = LoopConfig(rate_hz=spec.control_rate_hz, rules=rules, realtime=device.realtime)
        outcome = run_trial(
            scene, device, controller, spec.environment, recorder, config, keys=self.keys
        )
        if device.realtime:
            scene.show_text(
                "message", "Done." if outcome.outcome == "success" else "Time is up.", line=2
            )
        return outcome

    def _start_screen(self, scene: Scene, device: InputDevice, spec: TrialSpec) -> None:
        """Wait for the trigger; the participant rests here between trials."""
        pacer = Pacer(spec.control_rate_hz, 0.0)
        scene.show_text("message", device.start_prompt, line=2)
        unplugged = False
        while True:
            pacer.wait()
            self.keys.events = scene.keyboard_events()
            scene.reset_camera()
            action = device.get_action(None)
            if not action.connected and not unplugged:
                unplugged = True
                scene.show_text(
                    "message", "Joystick unplugged. Plug it back in.", line=2, rgb=(0.8, 0.0, 0.0)
                )
                scene.show_text("hint", MESSAGE_ABORT_HINT, line=3, size=1.2)
            elif action.connected and unplugged:
                unplugged = False
                scene.show_text("message", device.start_prompt, line=2)
                scene.show_text("hint", "")
            if action.abort:
                raise TrialAborted("the experimenter aborted the trial at its start screen")
            if action.grasp:
                break
        scene.show_text("message", "")
        scene.show_text("hint", "")

    def close(self) -> None:
        if self.device is not None:
            self.device.disconnect()
            self.device = None
        if self.scene is not None:
            self.scene.disconnect()
            self.scene = None
        if self._thread_limits is not None:
            self._thread_limits.restore_original_limits()
            self._thread_limits = None


def make_runner(
    device: str | None = None,
    gui: bool | None = None,
    **options: Any,
) -> PyBulletRunner:
    """The ``pybullet`` runner: ``device`` joystick (default), keyboard or scripted.

    ``device`` defaults to ``STUDY_DEVICE`` or ``joystick``; ``gui`` to a
    window for people and headless for scripted input. A scripted runner is
    named ``pybullet-scripted`` so its trials cannot pass for a person's.
    """
    kind = device or os.environ.get("STUDY_DEVICE", "joystick")
    if kind not in DEVICES:
        raise Error(f"device must be one of {', '.join(DEVICES)}, got {kind!r}")
    window = gui if gui is not None else kind != "scripted"
    name = options.pop("name", "pybullet" if kind != "scripted" else "pybullet-scripted")
    return PyBulletRunner(device_kind=kind, gui=window, name=name, **options)  # type: ignore[arg-type]

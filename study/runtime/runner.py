"""The trial runner interface: what a runner gets for a trial, and the registry of runners.

A `TrialRunner` runs one trial: it gets a `TrialSpec` (environment,
method, controller parameters, rate, the task's rules, joystick mapping,
camera) and a `study.record.recorder.TrialRecorder`, calls
`TrialRecorder.sample` once per control step and `TrialRecorder.event` for
grasps, releases, pauses and disconnects, and returns a
`study.record.recorder.TrialOutcome`. It never touches the database: the
session (`study.runtime.session.run_participant`) marks the attempt
running, and when the runner returns writes the samples, events and
outcome in one transaction; when the runner raises
(`study.errors.TrialAborted` with a reason, KeyboardInterrupt, any error)
it stores the attempt as aborted with its reason and what it had
buffered, and schedules the trial again.

To plug in a runner, add a factory to `RUNNERS` (``"name":
"module:callable"``); the callable takes the runner options as keywords
and returns a `TrialRunner`. The default, ``pybullet``, is
`study.runtime.teleop.make_runner`; ``scripted`` is
`study.runtime.scripted.ScriptedRunner`, synthetic trials for tests.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import ngsc
from ngsc.geometry import Environment
from ngsc.task import TaskRules
from study.devices.mapping import JoystickMapping
from study.errors import RunnerNotInstalledError
from study.record.recorder import TrialOutcome, TrialRecorder
from study.sim.camera import Camera


@dataclass(frozen=True)
class TrialSpec:
    """Everything a runner needs for one attempt at one scheduled trial."""

    trial_id: int
    participant: str
    schedule_index: int
    #: number of scheduled trials of this participant (for "trial 5 of 52")
    schedule_length: int
    set_index: int
    block_index: int
    episode_index: int
    attempt: int
    practice: bool
    method: str
    #: what the screen shows; never show ``method``
    method_label: str
    environment: Environment
    controller_params: ngsc.ControllerParams
    #: "network" or "analytic" (see `study.config.protocol.Controllers`)
    robot_policy: str
    controller_seed: int
    control_rate_hz: float
    joystick: JoystickMapping
    protocol_hash: str
    #: the task's rules: grasp and place radii, timeout, workspace
    rules: TaskRules = field(default_factory=TaskRules)
    #: the participant's camera
    camera: Camera = field(default_factory=Camera)
    #: (n, of) among the participant's trials of the same kind (practice or not),
    #: for "Trial 5 of 48"; None shows the schedule position
    position: tuple[int, int] | None = None

    @property
    def timeout_s(self) -> float:
        return self.rules.timeout_s


@runtime_checkable
class TrialRunner(Protocol):
    """Runs trials; `open` before the first and `close` after the last (even on error)."""

    #: stored in ``trials.runner``
    name: str

    def open(self) -> None: ...

    def run(self, spec: TrialSpec, recorder: TrialRecorder) -> TrialOutcome: ...

    def close(self) -> None: ...


#: Runner factories by name: "module:callable" (imported when asked for) or a callable.
#: The callable takes keyword options and returns a `TrialRunner`.
RUNNERS: dict[str, str | Callable[..., TrialRunner]] = {
    "pybullet": "study.runtime.teleop:make_runner",
    "scripted": "study.runtime.scripted:ScriptedRunner",
}

DEFAULT_RUNNER = "pybullet"


def load_runner(name: str = DEFAULT_RUNNER, **options: Any) -> TrialRunner:
    """The trial runner called ``name``, built with ``options``.

    Raises `RunnerNotInstalledError` if its module is not available.
    """
    try:
        target = RUNNERS[name]
    except KeyError:
        raise RunnerNotInstalledError(
            f"unknown trial runner {name!r}; known: {', '.join(RUNNERS)}"
        ) from None
    if callable(target):
        return _checked(target(**options), name)
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        if e.name == module_name:
            raise RunnerNotInstalledError(
                f"the {name} teleoperation runner is not installed yet ({module_name} is missing;"
                " it comes with the teleoperation issue); nothing was run"
            ) from None
        raise RunnerNotInstalledError(
            f"the {name} runner needs {e.name}, which is not installed (pip install {e.name})"
        ) from None
    return _checked(getattr(module, attr)(**options), name)


def _checked(runner: Any, name: str) -> TrialRunner:
    if not isinstance(runner, TrialRunner):
        raise RunnerNotInstalledError(f"runner {name!r} did not give a TrialRunner: {runner!r}")
    return runner

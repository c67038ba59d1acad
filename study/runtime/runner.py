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

Its life cycle: `TrialRunner.open` acquires and checks everything a
trial needs (the input device, the window) and raises, for example
`study.errors.DeviceError` for a missing joystick, before the session
marks any attempt running, so a wrong device or a missing display leaves
the database as it was. `TrialRunner.station` then says where and how
the attempts run (`Station`: the device, whether its input is simulated,
the screen and window sizes), stored with each attempt; `TrialRunner.close`
releases it all, also after an error.

The runners themselves are found by name in `study.runtime.registry`,
which imports them only when asked for, so this interface knows none of
its implementations.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import ngsc
from ngsc.geometry import Environment
from ngsc.task import TaskRules
from study.devices.mapping import JoystickMapping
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


def pixels(size: tuple[int, int] | None) -> str | None:
    """``WIDTHxHEIGHT`` of a size in pixels (the ``trials.*_px`` columns), None for None."""
    return None if size is None else f"{size[0]}x{size[1]}"


@dataclass(frozen=True)
class Station:
    """Where and how a runner's attempts run; stored with each attempt (`columns`).

    The host name and process are stored by the database itself.
    """

    #: the input device as the runner describes it ("joystick 'Logitech Extreme 3D pro'",
    #: "keyboard", "scripted", "simulated participant")
    device: str
    #: the input is a script or a simulated participant, not a person
    simulated_input: bool
    #: the station's screen (width, height) in pixels; None headless or unknown
    screen_px: tuple[int, int] | None = None
    #: the participant's window (width, height) in pixels; None headless
    window_px: tuple[int, int] | None = None

    def columns(self) -> dict[str, Any]:
        """The ``trials`` columns of this station (`study.record.database.mark_running`)."""
        return {
            "device": self.device[:128],
            "simulated_input": self.simulated_input,
            "screen_px": pixels(self.screen_px),
            "window_px": pixels(self.window_px),
        }


@runtime_checkable
class TrialRunner(Protocol):
    """Runs trials; `open` before the first and `close` after the last (even on error).

    - `open`: acquire and check the device and the window; raise (one-line
      `study.errors.Error`) if either is missing. Called again on an open
      runner, it does nothing;
    - `station`: the `Station` of the next attempt (valid after `open`);
    - `run`: one attempt (module docstring);
    - `close`: release everything; safe after a failed `open` and twice.
    """

    #: stored in ``trials.runner``
    name: str

    def open(self) -> None: ...

    def station(self) -> Station: ...

    def run(self, spec: TrialSpec, recorder: TrialRecorder) -> TrialOutcome: ...

    def close(self) -> None: ...

"""The trial runner interface, the recorder that stores an attempt, and a scripted test runner.

A `TrialRunner` runs one trial: it gets a `TrialSpec` (environment,
method, controller parameters, rate, timeout, joystick mapping) and a
`TrialRecorder`, calls `TrialRecorder.sample` once per control step and
`TrialRecorder.event` for grasps, releases, pauses and disconnects, and
returns a `TrialOutcome`. It never touches the database: the session
(`study.session.run_participant`) marks the attempt running, and when the
runner returns writes the samples, events and outcome in one transaction;
when the runner raises (`study.errors.TrialAborted` with a reason,
KeyboardInterrupt, any error) it stores the attempt as aborted with its
reason and what it had buffered, and schedules the trial again.

To plug in a runner, add a factory to `RUNNERS` (``"name":
"module:callable"``); the callable takes the runner options as keywords
and returns a `TrialRunner`. The default, ``pybullet``, is
``study.teleop:make_runner``, which the teleoperation issue provides.

`ScriptedRunner` makes synthetic trials (a straight-line gripper, no
participant, no simulator) for tests and benchmarks; its attempts are
stored with ``runner = 'scripted'`` so they cannot pass for real data.
"""

from __future__ import annotations

import datetime as dt
import importlib
import json
import math
import os
import signal
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np

import ngsc
from ngsc.geometry import Environment
from study import storage
from study.errors import RunnerNotInstalledError, StorageError, TrialAborted
from study.protocol import Display, Joystick, Task

Outcome = Literal["success", "timeout"]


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
    #: "network" or "analytic" (see `study.protocol.Controllers`)
    robot_policy: str
    controller_seed: int
    control_rate_hz: float
    timeout_s: float
    joystick: Joystick
    protocol_hash: str
    #: grasp and place rules
    task: Task = field(default_factory=Task)
    #: the participant's camera
    display: Display = field(default_factory=Display)


@dataclass(frozen=True)
class TrialOutcome:
    """How a trial ended: ``success`` (released at the place) or ``timeout``.

    ``duration_s`` runs from the first user input to the release; None if
    the user never gave input.
    """

    outcome: Outcome
    duration_s: float | None

    def __post_init__(self) -> None:
        if self.outcome not in storage.OUTCOMES:
            raise ValueError(f"outcome must be 'success' or 'timeout', got {self.outcome!r}")
        if self.duration_s is not None and not (
            math.isfinite(self.duration_s) and self.duration_s >= 0
        ):
            raise ValueError(f"duration_s must be finite and >= 0 or None, got {self.duration_s}")


@runtime_checkable
class TrialRunner(Protocol):
    """Runs trials; `open` before the first and `close` after the last (even on error)."""

    #: stored in ``trials.runner``
    name: str

    def open(self) -> None: ...

    def run(self, spec: TrialSpec, recorder: TrialRecorder) -> TrialOutcome: ...

    def close(self) -> None: ...


def _floats(name: str, values: Any, n: int | None) -> list[float]:
    try:
        if isinstance(values, np.ndarray):  # tolist: no numpy scalar per element
            out = [float(v) for v in values.ravel().tolist()]
        else:
            out = [float(v) for v in values]
    except TypeError:  # nested (a 2x2 matrix) or a numpy array of another shape
        out = [float(v) for v in np.asarray(values, dtype=float).reshape(-1)]
    if n is not None and len(out) != n:
        raise ValueError(f"sample {name} needs {n} values, got {len(out)}")
    if not all(map(math.isfinite, out)):
        raise ValueError(f"sample {name} must be finite, got {out}")
    return out


class TrialRecorder:
    """Buffers one attempt's samples and events in memory; `finish` or `abort` writes them.

    Runners call `sample` and `event`. The session calls `finish` or `abort`
    exactly once. If the database write fails, the buffer is saved as JSON
    under ``rescue_dir`` before the error propagates, so nothing recorded is lost.
    """

    def __init__(
        self,
        engine: Any,
        trial_id: int,
        *,
        rescue_dir: Path | None = None,
        clock: Any = time.monotonic,
    ) -> None:
        self.engine = engine
        self.trial_id = trial_id
        self.rescue_dir = rescue_dir if rescue_dir is not None else Path("unsaved_trials")
        #: buffered rows, tuples in `study.storage.SAMPLE_COLUMNS` order
        self.samples: list[tuple[Any, ...]] = []
        self.events: list[dict[str, Any]] = []
        self.closed = False
        self._clock = clock
        self._t0 = clock()

    def elapsed_s(self) -> float:
        """Seconds since the attempt started (the recorder's clock)."""
        return float(self._clock() - self._t0)

    def sample(
        self,
        *,
        t_s: float,
        phase: str,
        pose: Sequence[float] | np.ndarray,
        user: Sequence[float] | np.ndarray,
        command: Sequence[float] | np.ndarray,
        robot_action: Sequence[float] | np.ndarray | None,
        alpha: float,
        f_inv: Sequence[Sequence[float]] | np.ndarray,
        beliefs: Sequence[float] | np.ndarray,
        grasped: bool,
        obstacle_distance_m: float,
        loop_period_s: float | None,
        extras: Mapping[str, float] | None = None,
    ) -> None:
        """Buffer one control step.

        ``pose`` [x_m, y_m, yaw_rad] reached; ``user`` and ``command``
        [vx, vy, wz] raw and executed; ``robot_action`` [vx, vy, cos, sin] or
        None; ``f_inv`` the planar 2x2 map. Raises ValueError for a non-finite
        value, so a bad step never reaches (and fails) the trial's write.
        """
        if phase not in storage.PHASES:
            raise ValueError(f"sample phase must be 'pick' or 'place', got {phase!r}")
        x, y, yaw = _floats("pose", pose, 3)
        uvx, uvy, uwz = _floats("user", user, 3)
        cvx, cvy, cwz = _floats("command", command, 3)
        robot = [None] * 4 if robot_action is None else _floats("robot_action", robot_action, 4)
        fxx, fxy, _fyx, fyy = _floats("f_inv", f_inv, 4)
        b = _floats("beliefs", beliefs, None)
        scalars = {
            "t_s": float(t_s),
            "alpha": float(alpha),
            "obstacle_distance_m": float(obstacle_distance_m),
        }
        period = None if loop_period_s is None else float(loop_period_s)
        if period is not None:
            scalars["loop_period_s"] = period
        for name, value in scalars.items():
            if not math.isfinite(value):
                raise ValueError(f"sample {name} must be finite, got {value}")
        # A tuple in storage.SAMPLE_COLUMNS order: the write path hands it to the driver as is.
        self.samples.append(
            (
                self.trial_id,
                len(self.samples),
                scalars["t_s"],
                phase,
                x,
                y,
                yaw,
                uvx,
                uvy,
                uwz,
                cvx,
                cvy,
                cwz,
                robot[0],
                robot[1],
                robot[2],
                robot[3],
                scalars["alpha"],
                fxx,
                fxy,
                fyy,
                json.dumps(b),
                None if not extras else json.dumps({k: float(v) for k, v in extras.items()}),
                bool(grasped),
                scalars["obstacle_distance_m"],
                period,
            )
        )

    def sample_dicts(self) -> list[dict[str, Any]]:
        """The buffered samples as column -> value dicts."""
        return [dict(zip(storage.SAMPLE_COLUMNS, row, strict=True)) for row in self.samples]

    def record_control(
        self,
        *,
        t_s: float,
        phase: str,
        pose: Sequence[float] | np.ndarray,
        output: ngsc.ControlOutput,
        grasped: bool,
        obstacle_distance_m: float,
        loop_period_s: float | None,
    ) -> None:
        """`sample` from an `ngsc.ControlOutput` (the controller's step result)."""
        self.sample(
            t_s=t_s,
            phase=phase,
            pose=pose,
            user=output.user_command,
            command=output.command,
            robot_action=output.robot_action,
            alpha=output.alpha,
            f_inv=output.F_inv,
            beliefs=output.beliefs,
            grasped=grasped,
            obstacle_distance_m=obstacle_distance_m,
            loop_period_s=loop_period_s,
            extras=output.extras,
        )

    def event(self, kind: str, t_s: float | None = None, detail: str = "") -> None:
        """Buffer an event (`study.storage.EVENT_KINDS`) at ``t_s`` (default: now)."""
        if kind not in storage.EVENT_KINDS:
            raise ValueError(
                f"event kind must be one of {', '.join(storage.EVENT_KINDS)}, got {kind!r}"
            )
        t = self.elapsed_s() if t_s is None else float(t_s)
        self.events.append({"trial_id": self.trial_id, "t_s": t, "kind": kind, "detail": detail})

    def finish(self, outcome: TrialOutcome) -> None:
        """Write samples, events and the outcome in one transaction: the attempt is completed."""
        self._write(
            {
                "status": "completed",
                "outcome": outcome.outcome,
                "success": outcome.outcome == "success",
                "duration_s": outcome.duration_s,
                "ended_at": storage.utcnow(),
                "n_samples": len(self.samples),
            }
        )

    def abort(self, reason: str, detail: str = "") -> int | None:
        """Store the attempt as aborted with ``reason``; the id of the new planned attempt.

        What the attempt buffered is stored with it.
        """
        self.events.append(
            {
                "trial_id": self.trial_id,
                "t_s": self.elapsed_s(),
                "kind": "abort",
                "detail": detail or reason,
            }
        )
        return self._write(
            {
                "status": "aborted",
                "reason": reason,
                "ended_at": storage.utcnow(),
                "n_samples": len(self.samples),
            }
        )

    def _write(self, final: dict[str, Any]) -> int | None:
        if self.closed:
            raise StorageError(f"trial {self.trial_id}: the attempt was already written")
        try:
            new_id = storage.write_attempt(
                self.engine, self.trial_id, samples=self.samples, events=self.events, final=final
            )
        except Exception as e:
            path = self._rescue(final)
            cause = getattr(e, "orig", None) or e  # the driver's error, not the SQL and rows
            what = " ".join(f"{type(cause).__name__}: {cause}".split())
            raise StorageError(
                f"trial {self.trial_id} could not be written ({what}); its data is saved in {path}"
            ) from e
        self.closed = True
        return new_id

    def _rescue(self, final: Mapping[str, Any]) -> Path:
        self.rescue_dir.mkdir(parents=True, exist_ok=True)
        stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%S%fZ")
        path = self.rescue_dir / f"trial-{self.trial_id}-{stamp}.json"
        payload = {
            "trial_id": self.trial_id,
            "final": final,
            "samples": self.sample_dicts(),
            "events": self.events,
        }
        path.write_text(json.dumps(payload, default=str))
        return path


# --- the scripted runner (tests, benchmarks) ------------------------------------------------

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


#: Runner factories by name: "module:callable" (imported when asked for) or a callable.
#: The callable takes keyword options and returns a `TrialRunner`.
RUNNERS: dict[str, str | Callable[..., TrialRunner]] = {
    "pybullet": "study.teleop:make_runner",
    "scripted": "study.runner:ScriptedRunner",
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

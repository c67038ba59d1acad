"""The recorder of one attempt: samples and events buffered in memory, written in one go.

A trial runner calls `TrialRecorder.sample` (or `TrialRecorder.record_control`)
once per control step and `TrialRecorder.event` for grasps, releases,
pauses and disconnects; the session calls `TrialRecorder.finish` with the
`TrialOutcome`, or `TrialRecorder.abort` with a reason. Either writes the
buffer and the attempt's final state in one transaction
(`study.record.database.write_attempt`). If that fails (disk full, the
database gone), nothing recorded is lost and the database says so: the
buffer is saved as a JSON rescue file (`study.record.rescue`), the attempt
is stored as ``aborted`` with the reason and the file's path
(``trials.rescue_path``; a short transaction of its own, retried once on a
fresh connection), and `UnsavedTrialError` says where the data is and how
to import it (``study recover-unsaved FILE --db DB``) before the trial runs
again. If even the short transaction fails, the message says that the
attempt is still ``running``.
"""

from __future__ import annotations

import json
import json.encoder
import math
import operator
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

import ngsc
from study.errors import StorageError, UnsavedTrialError
from study.record import database, rescue
from study.record.schema import EVENT_KINDS, OUTCOMES, PHASES, SAMPLE_COLUMN_NAMES, utcnow

Outcome = Literal["success", "timeout"]

#: how the JSON encoder (``ensure_ascii``, the default) quotes a string
_quote = json.encoder.encode_basestring_ascii
#: a buffered row from a column -> value mapping, in the declared column order
_SAMPLE_ROW = operator.itemgetter(*SAMPLE_COLUMN_NAMES)


@dataclass(frozen=True)
class LoopTiming:
    """How well a real-time attempt kept the protocol's rate (``trials`` columns of that name)."""

    #: control steps per second of trial time (pauses excluded)
    achieved_rate_hz: float
    #: the lowest rate over any one-second window of the attempt
    min_rate_hz: float
    #: steps whose measured period exceeded 1.5 times the protocol's
    overruns: int

    def __post_init__(self) -> None:
        for name in ("achieved_rate_hz", "min_rate_hz"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if self.overruns < 0:
            raise ValueError(f"overruns must be >= 0, got {self.overruns}")


@dataclass(frozen=True)
class TrialOutcome:
    """How a trial ended: ``success`` (released at the place) or ``timeout``.

    ``duration_s`` runs from the first user input to the release; None if
    the user never gave input. ``timing`` is the loop's timing of a
    real-time attempt, None where the loop is not paced (scripted input).
    """

    outcome: Outcome
    duration_s: float | None
    timing: LoopTiming | None = None

    def __post_init__(self) -> None:
        if self.outcome not in OUTCOMES:
            raise ValueError(f"outcome must be 'success' or 'timeout', got {self.outcome!r}")
        if self.duration_s is not None and not (
            math.isfinite(self.duration_s) and self.duration_s >= 0
        ):
            raise ValueError(f"duration_s must be finite and >= 0 or None, got {self.duration_s}")


def _json_floats(values: list[float]) -> str:
    """``json.dumps`` of a list of finite floats, without the encoder's per-call setup.

    The same text: the JSON encoder writes a finite float as ``float.__repr__``
    and separates items by ``", "``.
    """
    return "[" + ", ".join(map(float.__repr__, values)) + "]"


_FLOAT64 = np.dtype(np.float64)


def _json_object(values: Mapping[str, float]) -> str:
    """``json.dumps({k: float(v)})`` of string keys and finite values, without its setup.

    The same text (keys as the encoder quotes them, ``float.__repr__``,
    ``", "`` and ``": "``); anything else goes to ``json.dumps``.
    """
    items = [(k, float(v)) for k, v in values.items()]
    if all(type(k) is str and math.isfinite(v) for k, v in items):
        return "{" + ", ".join(f"{_quote(k)}: {v!r}" for k, v in items) + "}"
    return json.dumps(dict(items))


def _float_list(values: Any, n: int | None) -> list[float] | None:
    """A float64 array of ``n`` elements (any ``n`` if None) as Python floats; None otherwise."""
    if type(values) is np.ndarray and values.dtype == _FLOAT64 and n in (None, values.size):
        out: list[float] = values.ravel().tolist()
        return out
    return None


_ControlValues = tuple[
    list[float], list[float], list[float], list[float] | None, list[float], list[float]
]


def _read_control(pose: Any, output: ngsc.ControlOutput) -> _ControlValues | None:
    """(pose, user, command, robot action, F_inv, beliefs) as Python floats, if all are
    float64 arrays of `TrialRecorder.sample`'s sizes (as the controllers make them)."""
    xyz = _float_list(pose, 3)
    user = _float_list(output.user_command, 3)
    command = _float_list(output.command, 3)
    f = _float_list(output.F_inv, 4)
    b = _float_list(output.beliefs, None)
    robot = None if output.robot_action is None else _float_list(output.robot_action, 4)
    if xyz is None or user is None or command is None or f is None or b is None:
        return None
    if robot is None and output.robot_action is not None:
        return None
    return xyz, user, command, robot, f, b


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
        #: buffered rows, tuples in `study.record.schema.SAMPLE_COLUMNS` order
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
        if phase not in PHASES:
            raise ValueError(f"sample phase must be 'pick' or 'place', got {phase!r}")
        xyz = _floats("pose", pose, 3)
        user_v = _floats("user", user, 3)
        command_v = _floats("command", command, 3)
        robot = None if robot_action is None else _floats("robot_action", robot_action, 4)
        f = _floats("f_inv", f_inv, 4)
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
        self._append(
            scalars["t_s"],
            phase,
            xyz,
            user_v,
            command_v,
            robot,
            scalars["alpha"],
            f,
            b,
            grasped,
            scalars["obstacle_distance_m"],
            period,
            extras,
        )

    def _append(
        self,
        t_s: float,
        phase: str,
        pose: list[float],
        user: list[float],
        command: list[float],
        robot_action: list[float] | None,
        alpha: float,
        f_inv: list[float],
        beliefs: list[float],
        grasped: bool,
        obstacle_distance_m: float,
        loop_period_s: float | None,
        extras: Mapping[str, float] | None,
    ) -> None:
        """Buffer one row of values already checked (Python floats, finite)."""
        x, y, yaw = pose
        uvx, uvy, uwz = user
        cvx, cvy, cwz = command
        robot = [None] * 4 if robot_action is None else robot_action
        fxx, fxy, fyx, fyy = f_inv
        if abs(fxy - fyx) > 1e-9 * (abs(fxy) + abs(fyx)) + 1e-12:
            # the table keeps xx, xy and yy: an asymmetric map would be stored altered
            raise ValueError(
                f"f_inv must be symmetric (the samples store xx, xy and yy), got xy {fxy!r}"
                f" and yx {fyx!r}"
            )
        # One row in the declared column order (`study.record.schema.SAMPLE_COLUMNS`):
        # the write path hands it to the driver as it is.
        self.samples.append(
            _SAMPLE_ROW(
                {
                    "trial_id": self.trial_id,
                    "step": len(self.samples),
                    "t_s": t_s,
                    "phase": phase,
                    "x_m": x,
                    "y_m": y,
                    "yaw_rad": yaw,
                    "user_vx": uvx,
                    "user_vy": uvy,
                    "user_wz": uwz,
                    "cmd_vx": cvx,
                    "cmd_vy": cvy,
                    "cmd_wz": cwz,
                    "robot_vx": robot[0],
                    "robot_vy": robot[1],
                    "robot_rot_cos": robot[2],
                    "robot_rot_sin": robot[3],
                    "alpha": alpha,
                    "f_inv_xx": fxx,
                    "f_inv_xy": fxy,
                    "f_inv_yy": fyy,
                    "beliefs": _json_floats(beliefs),
                    "extras": None if not extras else _json_object(extras),
                    "grasped": bool(grasped),
                    "obstacle_distance_m": obstacle_distance_m,
                    "loop_period_s": loop_period_s,
                }
            )
        )

    def sample_dicts(self) -> list[dict[str, Any]]:
        """The buffered samples as column -> value dicts."""
        return [dict(zip(SAMPLE_COLUMN_NAMES, row, strict=True)) for row in self.samples]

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
        """`sample` from an `ngsc.ControlOutput` (the controller's step result).

        The same row as `sample` with the same checks, read faster where the
        values are what the controllers make: float64 arrays of the sizes
        `sample` asks for are read as they are and all their values checked
        to be finite in one pass. Anything else, or a value that fails the
        check, goes through `sample` (which names the problem).
        """
        read = _read_control(pose, output) if phase in PHASES else None
        if read is not None:
            t, alpha, distance = float(t_s), float(output.alpha), float(obstacle_distance_m)
            period = None if loop_period_s is None else float(loop_period_s)
            xyz, user, command, robot, f, b = read
            values = [*xyz, *user, *command, *(robot or ()), *f, *b, t, alpha, distance]
            if period is not None:
                values.append(period)
            if all(map(math.isfinite, values)):
                self._append(
                    t, phase, xyz, user, command, robot, alpha, f, b, grasped, distance, period,
                    output.extras,
                )  # fmt: skip
                return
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
        """Buffer an event (`study.record.schema.EVENT_KINDS`) at ``t_s`` (default: now)."""
        if kind not in EVENT_KINDS:
            raise ValueError(f"event kind must be one of {', '.join(EVENT_KINDS)}, got {kind!r}")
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
                "ended_at": utcnow(),
                "n_samples": len(self.samples),
                **(
                    {}
                    if outcome.timing is None
                    else {
                        "achieved_rate_hz": outcome.timing.achieved_rate_hz,
                        "min_rate_hz": outcome.timing.min_rate_hz,
                        "overruns": outcome.timing.overruns,
                    }
                ),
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
                "ended_at": utcnow(),
                "n_samples": len(self.samples),
            }
        )

    def _write(self, final: dict[str, Any]) -> int | None:
        if self.closed:
            raise StorageError(f"trial {self.trial_id}: the attempt was already written")
        try:  # read first: if the write fails, the rescue file still says which trial it is
            identity = database.trial_identity(self.engine, self.trial_id)
        except Exception:
            identity = None
        try:
            new_id = database.write_attempt(
                self.engine, self.trial_id, samples=self.samples, events=self.events, final=final
            )
        except Exception as e:
            self.closed = True  # the data is in the rescue file (or lost): never written twice
            raise self._unsaved(final, identity, _what(e)) from e
        self.closed = True
        return new_id

    def _unsaved(
        self, final: Mapping[str, Any], identity: Mapping[str, Any] | None, what: str
    ) -> UnsavedTrialError:
        """Rescue the buffer, store the attempt as aborted, and the error that says so."""
        label = f"trial {self.trial_id}"
        if identity is not None:
            label += (
                f" ({identity['participant']} #{identity['schedule_index']}"
                f" attempt {identity['attempt']})"
            )
        db = self._db_argument()
        path: Path | None = None
        try:
            path = rescue.write_rescue_file(
                self.rescue_dir,
                self.trial_id,
                identity=identity,
                final=final,
                samples=self.sample_dicts(),
                events=self.events,
                error=what,
                database_argument=db,
            )
        except Exception as e:
            saved = f"its rescue file could not be saved either ({_what(e)}): its data is lost"
        else:
            saved = f"its data is saved in {path}"
        completed = final["status"] == "completed"
        reason = f"not stored: {what}; " + (
            f"its data is in rescue file {path}" if path else "its rescue file failed too"
        )
        if not completed:
            reason = f"{final.get('reason')}; {reason}"
        marked = self._mark_unsaved(reason, path)
        importable = completed and path is not None
        command = f"study recover-unsaved {path}" + (f" --db {db}" if db else "")
        if marked is None:
            state = "the attempt is stored as aborted and runs again on resume"
            if importable:
                state += f"; to keep it instead, import it first: {command}"
        else:
            now = self._status()
            state = f"storing the attempt as aborted failed too ({marked}), so it is " + (
                "still running" if now in (None, "running") else f"{now} (another process's doing)"
            )
            if importable and now in (None, "running"):
                state += f"; import the file before the participant resumes: {command}"
        return UnsavedTrialError(
            f"{label} could not be written ({what}); {saved}; {state}",
            rescue_path=None if path is None else str(path),
            marked_aborted=marked is None,
        )

    def _mark_unsaved(self, reason: str, path: Path | None) -> str | None:
        """Store the attempt as aborted (again on a fresh engine if need be); None, or why not."""
        error = "no database"
        for fresh in (False, True):
            engine = self.engine
            try:
                if fresh:
                    engine = database.make_engine(self.engine.url.render_as_string(False))
                database.mark_unsaved(
                    engine,
                    self.trial_id,
                    reason=reason,
                    rescue_path=None if path is None else str(path),
                )
                return None
            except Exception as e:
                error = _what(e)
            finally:
                if fresh and engine is not self.engine:
                    engine.dispose()
        return error

    def _status(self) -> str | None:
        try:
            identity = database.trial_identity(self.engine, self.trial_id)
        except Exception:
            return None
        return None if identity is None else str(identity["status"])

    def _db_argument(self) -> str | None:
        try:
            return database.db_argument(self.engine)
        except Exception:
            return None


def _what(e: BaseException) -> str:
    """An error in one line: the driver's error, not the SQL and rows."""
    cause = getattr(e, "orig", None) or e
    return " ".join(f"{type(cause).__name__}: {cause}".split())

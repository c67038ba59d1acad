"""Simulated trials for calibration: given traits, environment and method, the trial's statistics.

Each trial runs through the dry-run's own pieces (the headless PyBullet
runner of `study.runtime.teleop`, the scripted device fed by a
`study.participants.behaviour.SimulatedParticipant`, the protocol's
controllers, camera and rules), with an in-memory `TrialRecorder` that is
never written: calibration needs thousands of trials and keeps only their
`study.calibration.statistics` (a database would cost more than the trials).

`simulate` spreads the trials over worker processes (spawned, one
single-threaded PyBullet client each) and returns the statistics in the
order given; the same list of `SimTrial` gives the same statistics, whatever
the number of workers. A trial's statistics are a function of the protocol
and the `SimTrial` alone, so those of the trials this process simulated
last (up to `MEMO_TRIALS`) are kept and not simulated again: a whole
calibration after a DC-only one of the same pilot (its DC stage is the
same trials) or a refinement step back at a point already run costs
nothing for them.

Within `kept_workers` (a calibration runs inside one), the worker processes
of one call are kept for the next with the same protocol and number of
workers: a calibration calls `simulate` about ten times, and each new pool
cost every worker about a second of start-up (imports, the PyBullet client).
"""

from __future__ import annotations

import functools
import math
import multiprocessing as mp
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ParamSpec, TypeVar

import numpy as np

from study.calibration.statistics import TrialRecord, trial_statistics
from study.config.protocol import ProtocolFile
from study.participants.traits import ParticipantTraits
from study.record.recorder import TrialRecorder
from study.record.schema import PHASES
from study.runtime.dryrun import one_thread_per_worker

if TYPE_CHECKING:
    from ngsc.controllers import ControlOutput

#: trials sent to a worker at a time (fewer round trips; still a smooth progress bar)
_CHUNK = 8


@dataclass(frozen=True)
class SimTrial:
    """One simulated trial: whose traits, which environment and method, and its seed."""

    traits: ParticipantTraits
    method: str
    environment: str
    #: seeds the participant's noise and the controller
    seed: tuple[int, ...]


class _Simulator:
    """A headless PyBullet runner for one protocol; runs `SimTrial`s one after another."""

    def __init__(self, pf: ProtocolFile) -> None:
        from study.runtime.teleop import make_runner

        self.pf = pf
        self._current: SimTrial | None = None
        self.runner = make_runner(
            device="scripted",
            gui=False,
            script_factory=self._script,
            start_screen=False,
            name="calibration",
            device_label="simulated participant",
        )
        self.runner.open()

    def _script(self, spec: Any) -> Any:
        from study.participants.behaviour import SimulatedParticipant
        from study.participants.script import ParticipantScript

        trial = self._current
        assert trial is not None
        rng = np.random.default_rng([*trial.seed, 1])
        person = SimulatedParticipant(
            trial.traits, rng, spec.control_rate_hz, spec.rules.workspace, camera=spec.camera
        )
        return ParticipantScript(person, spec.joystick)

    def run(self, trial: SimTrial) -> dict[str, float]:
        from study.runtime.runner import TrialSpec

        pf, p = self.pf, self.pf.protocol
        self._current = trial
        controller_seed = int(np.random.SeedSequence([*trial.seed, 2]).generate_state(1)[0])
        spec = TrialSpec(
            trial_id=1,
            participant="calibration",
            schedule_index=0,
            schedule_length=1,
            set_index=0,
            block_index=0,
            episode_index=0,
            attempt=1,
            practice=False,
            method=trial.method,
            method_label="calibration",
            environment=pf.environments[trial.environment],
            controller_params=pf.controller_params,
            robot_policy=p.controllers.robot_policy,
            controller_seed=controller_seed,
            control_rate_hz=p.timing.control_rate_hz,
            joystick=p.joystick,
            protocol_hash=pf.hash,
            rules=pf.task_rules,
            camera=p.display,
        )
        recorder = StatisticsRecorder()
        outcome = self.runner.run(spec, recorder)
        record = recorder.record(
            trial.method,
            trial.environment,
            outcome.duration_s,
            success=outcome.outcome == "success",
        )
        return trial_statistics(
            record, spec.environment, pf.task_rules.workspace, p.joystick.max_speed_m_s
        )

    def close(self) -> None:
        self.runner.close()


class StatisticsRecorder(TrialRecorder):
    """A never-written `TrialRecorder` that keeps of each control step what statistics read.

    A calibration simulates about 10,000 trials and keeps only their
    `study.calibration.statistics`, which read the time, the reached
    position and the user's and executed planar commands of each step, and
    the events. Those values, checked finite as the full row checks them,
    are all `record_control` keeps (`rows`); building the full row (the
    beliefs and extras as JSON, F^-1, the robot's action) cost about a tenth
    of a direct-control trial. `record` gives the trial's `TrialRecord`.
    The events are kept as the full recorder keeps them.
    """

    def __init__(self) -> None:
        super().__init__(None, 1)
        #: per control step (t_s, x_m, y_m, user_vx, user_vy, cmd_vx, cmd_vy)
        self.rows: list[tuple[float, ...]] = []

    def record_control(
        self,
        *,
        t_s: float,
        phase: str,
        pose: Sequence[float] | np.ndarray,
        output: ControlOutput,
        grasped: bool,
        obstacle_distance_m: float,
        loop_period_s: float | None,
    ) -> None:
        if phase not in PHASES:
            raise ValueError(f"sample phase must be 'pick' or 'place', got {phase!r}")
        x, y, _ = np.asarray(pose, dtype=float).tolist()
        ux, uy, _ = np.asarray(output.user_command, dtype=float).tolist()
        cx, cy, _ = np.asarray(output.command, dtype=float).tolist()
        row = (float(t_s), x, y, ux, uy, cx, cy)
        if not all(map(math.isfinite, row)):
            raise ValueError(f"a control step's time, position or command is not finite: {row}")
        self.rows.append(row)

    def record(
        self, method: str, environment: str, duration_s: float | None, *, success: bool = True
    ) -> TrialRecord:
        """The trial's `TrialRecord`: its kept steps and events."""
        if self.samples:  # a runner that called `sample`: those steps are not in `rows`
            raise RuntimeError(
                f"{len(self.samples)} control steps were recorded with sample(), which a"
                " StatisticsRecorder does not read; record them with record_control"
            )
        rows = np.array(self.rows, dtype=float).reshape(-1, 7)
        return TrialRecord(
            participant="simulated",
            method=method,
            environment=environment,
            duration_s=float("nan") if duration_s is None else float(duration_s),
            t_s=rows[:, 0],
            x_m=rows[:, 1],
            y_m=rows[:, 2],
            user_xy=rows[:, 3:5],
            cmd_xy=rows[:, 5:7],
            events=tuple((float(e["t_s"]), str(e["kind"]), str(e["detail"])) for e in self.events),
            success=success,
        )


_WORKER: _Simulator | None = None

#: how many trials' statistics `simulate` keeps (a calibration simulates about 10,000)
MEMO_TRIALS = 50_000
# A least-recently-used map by hand: `functools.lru_cache` caches one call, and here a
# call's trials are looked up one by one and only the missing ones simulated, together.
_MEMO: OrderedDict[tuple[str, SimTrial], dict[str, float]] = OrderedDict()
_MEMO_LOCK = threading.Lock()


def _remembered(keys: Sequence[tuple[str, SimTrial]]) -> list[dict[str, float] | None]:
    """The kept statistics of each key (a copy), None where there are none; refreshes them."""
    out: list[dict[str, float] | None] = []
    with _MEMO_LOCK:
        for key in keys:
            stats = _MEMO.get(key)
            if stats is not None:
                _MEMO.move_to_end(key)
                stats = dict(stats)
            out.append(stats)
    return out


def _remember(keys: Sequence[tuple[str, SimTrial]], stats: Sequence[dict[str, float]]) -> None:
    with _MEMO_LOCK:
        for key, value in zip(keys, stats, strict=True):
            _MEMO[key] = dict(value)
            _MEMO.move_to_end(key)
        while len(_MEMO) > MEMO_TRIALS:
            _MEMO.popitem(last=False)


def forget_simulated_trials() -> None:
    """Drop the statistics `simulate` keeps (the next call simulates every trial)."""
    with _MEMO_LOCK:
        _MEMO.clear()


#: per thread, the worker pools kept by the innermost `kept_workers` (absent outside one)
_KEPT = threading.local()

P = ParamSpec("P")
R = TypeVar("R")


@contextmanager
def kept_workers() -> Iterator[None]:
    """Keep `simulate`'s worker processes from one call to the next until the block ends.

    Pools are kept per protocol (its hash) and number of workers, for this
    thread; at the end of the outermost block they are shut down. A pool
    whose call failed is not kept. The statistics are the same with or
    without it: a trial's depend on the protocol and the `SimTrial` alone.
    """
    if getattr(_KEPT, "pools", None) is not None:  # an outer block keeps them
        yield
        return
    _KEPT.pools = {}
    try:
        yield
    finally:
        pools, _KEPT.pools = _KEPT.pools, None
        for pool in pools.values():
            pool.shutdown(wait=True, cancel_futures=True)


def keeps_workers(func: Callable[P, R]) -> Callable[P, R]:
    """``func`` run inside `kept_workers`."""

    @functools.wraps(func)
    def run(*args: P.args, **kwargs: P.kwargs) -> R:
        with kept_workers():
            return func(*args, **kwargs)

    return run


def _init(pf: ProtocolFile) -> None:
    # Single-threaded BLAS comes from the environment (`one_thread_per_worker`); the trial
    # path imports no torch.
    global _WORKER
    _WORKER = _Simulator(pf)


def _run_chunk(start: int, trials: list[SimTrial]) -> tuple[int, list[dict[str, float]]]:
    assert _WORKER is not None
    return start, [_WORKER.run(t) for t in trials]


def simulate(
    pf: ProtocolFile,
    trials: Sequence[SimTrial],
    *,
    workers: int = 1,
    progress: Callable[[int], None] | None = None,
) -> list[dict[str, float]]:
    """The statistics of each trial, in the order of ``trials``; ``progress(n)`` after each chunk.

    ``workers`` 1 runs them in this process (no start-up cost for a few trials).
    Trials whose statistics this process kept (module docstring) are not
    simulated again; they count in ``progress`` at once.
    """
    trials = list(trials)
    keys = [(pf.hash, t) for t in trials]
    out = _remembered(keys)
    todo = [i for i, o in enumerate(out) if o is None]
    if progress is not None and len(todo) < len(trials):
        progress(len(trials) - len(todo))
    if todo:
        fresh = _simulate(pf, [trials[i] for i in todo], workers=workers, progress=progress)
        _remember([keys[i] for i in todo], fresh)
        for i, stats in zip(todo, fresh, strict=True):
            out[i] = stats
    return [o for o in out if o is not None]


def _simulate(
    pf: ProtocolFile,
    trials: list[SimTrial],
    *,
    workers: int,
    progress: Callable[[int], None] | None,
) -> list[dict[str, float]]:
    """`simulate` without the kept statistics: every trial is run."""
    out: list[dict[str, float] | None] = [None] * len(trials)
    if workers <= 1 or len(trials) <= _CHUNK:
        simulator = _Simulator(pf)
        try:
            for i, trial in enumerate(trials):
                out[i] = simulator.run(trial)
                if progress is not None:
                    progress(1)
        finally:
            simulator.close()
        return [o for o in out if o is not None]
    kept: dict[tuple[str, int], ProcessPoolExecutor] | None = getattr(_KEPT, "pools", None)
    key = (pf.hash, workers)
    pool = kept.pop(key, None) if kept is not None else None
    if pool is None:
        pool = ProcessPoolExecutor(
            max_workers=workers,
            mp_context=mp.get_context("spawn"),
            initializer=_init,
            initargs=(pf,),
        )
    try:
        with one_thread_per_worker():  # the workers start at their first task
            futures = [
                pool.submit(_run_chunk, start, trials[start : start + _CHUNK])
                for start in range(0, len(trials), _CHUNK)
            ]
        for future in as_completed(futures):
            start, stats = future.result()
            out[start : start + len(stats)] = stats
            if progress is not None:
                progress(len(stats))
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    if kept is not None:
        kept[key] = pool
    else:
        pool.shutdown(wait=True)
    missing = [i for i, o in enumerate(out) if o is None]
    if missing:  # every future returned or raised above; this would be a bug
        raise RuntimeError(f"simulated trials without statistics: {missing[:5]}")
    return [o for o in out if o is not None]

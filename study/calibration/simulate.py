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
"""

from __future__ import annotations

import multiprocessing as mp
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any

import numpy as np

from study.calibration.statistics import TrialRecord, trial_statistics
from study.config.protocol import ProtocolFile
from study.participants.traits import ParticipantTraits
from study.record.schema import SAMPLE_COLUMNS
from study.runtime.dryrun import one_thread_per_worker

#: trials sent to a worker at a time (fewer round trips; still a smooth progress bar)
_CHUNK = 8
_NAMES = [c.name for c in SAMPLE_COLUMNS]
_COLUMN = {name: i for i, name in enumerate(_NAMES)}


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
        from study.record.recorder import TrialRecorder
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
        recorder = TrialRecorder(None, 1)
        outcome = self.runner.run(spec, recorder)
        record = record_from_buffer(
            recorder.samples,
            recorder.events,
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


def record_from_buffer(
    samples: Sequence[Sequence[Any]],
    events: Sequence[dict[str, Any]],
    method: str,
    environment: str,
    duration_s: float | None,
    *,
    success: bool = True,
) -> TrialRecord:
    """A `TrialRecord` from a recorder's buffered sample rows and events."""
    rows = np.array(
        [
            [
                r[_COLUMN["t_s"]],
                r[_COLUMN["x_m"]],
                r[_COLUMN["y_m"]],
                r[_COLUMN["user_vx"]],
                r[_COLUMN["user_vy"]],
                r[_COLUMN["cmd_vx"]],
                r[_COLUMN["cmd_vy"]],
            ]
            for r in samples
        ],
        dtype=float,
    ).reshape(-1, 7)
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
        events=tuple((float(e["t_s"]), str(e["kind"]), str(e["detail"])) for e in events),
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
    with (
        one_thread_per_worker(),
        ProcessPoolExecutor(
            max_workers=workers,
            mp_context=mp.get_context("spawn"),
            initializer=_init,
            initargs=(pf,),
        ) as pool,
    ):
        futures = [
            pool.submit(_run_chunk, start, trials[start : start + _CHUNK])
            for start in range(0, len(trials), _CHUNK)
        ]
        for future in as_completed(futures):
            start, stats = future.result()
            out[start : start + len(stats)] = stats
            if progress is not None:
                progress(len(stats))
    missing = [i for i, o in enumerate(out) if o is None]
    if missing:  # every future returned or raised above; this would be a bug
        raise RuntimeError(f"simulated trials without statistics: {missing[:5]}")
    return [o for o in out if o is not None]

"""Time that holds: the loop's rate per trial, the slow-loop warning, the flag in status and report.

The loop is slowed on purpose with a fake wall clock (`FakeClock`) and a
device whose readings cost clock time, so nothing here depends on how
fast the machine is; one test runs a real-time trial on the real clock
and checks only that its timing is stored.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import re
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import ngsc
from ngsc.task import TaskRules
from study.cli import app
from study.config.protocol import load_protocol
from study.devices.base import DeviceAction, Observation
from study.devices.scripted import GoalSeeker, Script, ScriptedDevice
from study.record import database
from study.record.recorder import LoopTiming, TrialOutcome, TrialRecorder
from study.record.schema import utcnow
from study.runtime.runner import TrialSpec
from study.runtime.scripted import ScriptedRunner
from study.runtime.session import init_study, study_status
from study.runtime.teleop import make_runner
from study.runtime.trial_loop import (
    OVERRUN_FACTOR,
    SLOW_FRACTION,
    LoopConfig,
    Pacer,
    RateMonitor,
    run_trial,
)
from study.sim.scene import Scene, SceneConfig
from tests.study.conftest import PAPER_PROTOCOL, run_scheduled

RATE = 30.0
DT = 1.0 / RATE


class FakeClock:
    """A wall clock that moves only when slept on or when a device spends time (1 us per read)."""

    def __init__(self, start: float = 100.0) -> None:
        self.now = start

    def __call__(self) -> float:
        self.now += 1e-6
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += max(0.0, seconds)


class CostlyDevice(ScriptedDevice):
    """A real-time device whose readings in ``slow`` cost ``cost_s`` of clock time."""

    realtime = True

    def __init__(self, script: Script, clock: FakeClock, slow: range, cost_s: float) -> None:
        super().__init__(script)
        self.clock = clock
        self.slow = slow
        self.cost_s = cost_s

    def get_action(self, observation: Observation | None) -> DeviceAction:
        if self.readings in self.slow:
            self.clock.now += self.cost_s
        return super().get_action(observation)


@pytest.fixture(scope="module")
def scene():
    with Scene(SceneConfig(gui=False)) as s:
        yield s


def _slow_trial(
    scene: Scene,
    env: ngsc.Environment,
    recorder: TrialRecorder,
    slow: range = range(45, 105),
    timeout_s: float = 8.0,
    warnings: list[str] | None = None,
    script: Script | None = None,
) -> TrialOutcome:
    """A real-time trial (idle by default), its readings ``slow`` taking 60 ms (16.7 Hz) each."""
    clock = FakeClock()
    scene.set_environment(env)
    device = CostlyDevice(script or (lambda o: DeviceAction()), clock, slow, 0.060)
    config = LoopConfig(
        rate_hz=RATE,
        rules=TaskRules(timeout_s=timeout_s),
        on_slow=None if warnings is None else warnings.append,
        label="S01 trial 6/52 (Mode B, E1)",
    )
    return run_trial(
        scene,
        device,
        ngsc.make_controller("DC"),
        env,
        recorder,
        config,
        clock=clock,
        sleep=clock.sleep,
    )


# --- the definitions ------------------------------------------------------------------------


def test_a_steady_grid_is_exactly_the_rate() -> None:
    m = RateMonitor(RATE)
    rates = [m.step(k * DT, None if k == 0 else DT) for k in range(300)]
    assert rates[:30] == [None] * 30  # no second has passed yet
    assert all(r == pytest.approx(RATE) for r in rates[30:])
    t = m.timing()
    assert isinstance(t, LoopTiming) and t.overruns == 0
    assert (t.achieved_rate_hz, t.min_rate_hz) == pytest.approx((RATE, RATE))


def test_one_long_period_lowers_the_window_rate_and_counts_as_an_overrun() -> None:
    m = RateMonitor(RATE)
    times = [k * DT for k in range(60)] + [60 * DT + 0.2 + k * DT for k in range(60)]
    prev = None
    for t in times:
        m.step(t, None if prev is None else t - prev)
        prev = t
    timing = m.timing()
    assert timing is not None
    assert timing.overruns == 1  # the 233 ms period; the others are one period
    # the worst window holds the long period: 30 periods over at least 1 s, ending
    # at the first step at least a second after its start
    assert timing.min_rate_hz == pytest.approx(24 / (23 * DT + 0.2 + DT), rel=1e-9)
    assert timing.achieved_rate_hz == pytest.approx(119 / (times[-1] - times[0]))
    assert timing.min_rate_hz < SLOW_FRACTION * RATE < timing.achieved_rate_hz


def test_short_trials_take_the_achieved_rate_and_a_single_step_is_not_measured() -> None:
    m = RateMonitor(RATE)
    for k in range(10):
        m.step(k * 0.06, None if k == 0 else 0.06)
    t = m.timing()
    assert t is not None and t.min_rate_hz == t.achieved_rate_hz == pytest.approx(1 / 0.06)
    assert t.overruns == 9  # 60 ms > 1.5 x 33.3 ms
    one = RateMonitor(RATE)
    one.step(0.0, None)
    assert one.timing() is None
    assert OVERRUN_FACTOR == 1.5


def test_the_analysis_flags_with_the_platforms_threshold() -> None:
    from analysis import report

    assert report.SLOW_FRACTION == SLOW_FRACTION == 0.9


def test_the_pacer_sleeps_on_the_injected_clock() -> None:
    clock = FakeClock(0.0)
    pacer = Pacer(RATE, 0.0, clock, clock.sleep)
    ticks = []
    for _ in range(5):
        pacer.wait()
        ticks.append(clock.now)
    assert np.diff(ticks) == pytest.approx(DT, abs=1e-5)


# --- the loop -------------------------------------------------------------------------------


def test_a_slowed_loop_warns_at_most_once_a_second_while_slow_and_is_flagged(
    scene: Scene,
) -> None:
    env = ngsc.STUDY_ENVIRONMENTS["E1"]
    recorder = TrialRecorder(None, 1)
    warnings: list[str] = []
    out = _slow_trial(scene, env, recorder, warnings=warnings)
    timing = out.timing
    assert timing is not None
    rows = recorder.sample_dicts()
    t = np.array([r["t_s"] for r in rows])
    # stored timing: every slow reading made its step overrun; lowest rate about 16.7 Hz
    assert timing.overruns == 60
    assert timing.min_rate_hz < 17.0 < SLOW_FRACTION * RATE
    assert timing.achieved_rate_hz == pytest.approx((len(rows) - 1) / (t[-1] - t[0]))
    assert timing.min_rate_hz < timing.achieved_rate_hz < RATE
    # the warning: one line naming the trial and both rates, at most once per second,
    # only while the last second was slow (from the 46th step to a second after the last)
    assert warnings
    assert all("\n" not in w and "S01 trial 6/52" in w and "30 Hz" in w for w in warnings)
    at = [float(re.search(r"at (\d+\.\d+) s", w)[1]) for w in warnings]  # type: ignore[index]
    assert all(b - a >= 1.0 - 0.05 for a, b in itertools.pairwise(at))
    slow_from, slow_to = t[45], t[105]
    assert all(slow_from < a <= slow_to + 1.0 + 0.05 for a in at)
    assert 3 <= len(warnings) <= math.ceil(slow_to + 1.0 - slow_from) + 1
    rates = [float(re.search(r"(\d+\.\d) Hz over", w)[1]) for w in warnings]  # type: ignore[index]
    assert all(r < SLOW_FRACTION * RATE for r in rates)


def test_a_steady_real_time_loop_does_not_warn(scene: Scene) -> None:
    env = ngsc.STUDY_ENVIRONMENTS["E1"]
    warnings: list[str] = []
    out = _slow_trial(scene, env, TrialRecorder(None, 1), slow=range(0), warnings=warnings)
    assert warnings == []
    assert out.timing is not None and out.timing.overruns == 0
    assert out.timing.min_rate_hz == pytest.approx(RATE, rel=1e-3)
    assert out.timing.achieved_rate_hz == pytest.approx(RATE, rel=1e-3)


def test_scripted_trials_are_not_timed_and_never_read_the_clock_for_their_time(
    scene: Scene,
) -> None:
    env = ngsc.STUDY_ENVIRONMENTS["E1"]
    scene.set_environment(env)
    rng = np.random.default_rng(0)
    recorder = TrialRecorder(None, 1)
    out = run_trial(
        scene,
        ScriptedDevice(GoalSeeker()),
        ngsc.make_controller("DC"),
        env,
        recorder,
        LoopConfig(realtime=False, on_slow=lambda m: pytest.fail(m)),
        clock=lambda: float(rng.uniform(0, 1e6)),  # a wild clock changes no trial time
    )
    assert out.outcome == "success" and out.timing is None
    t = [r["t_s"] for r in recorder.sample_dicts()]
    assert t == [k * (1.0 / RATE) for k in range(len(t))]


def test_a_real_time_trial_on_a_headless_scene_stores_its_timing(
    scene: Scene, tmp_path: Path
) -> None:
    """The real clock: only that the columns are filled and agree with the outcome."""

    class RealTime(ScriptedDevice):
        realtime = True

    db = tmp_path / "s.db"
    pf = load_protocol(PAPER_PROTOCOL)
    init_study(db, pf, simulated=True)
    engine = database.open_engine(db)
    with sqlite3.connect(db) as conn:
        (trial_id,) = conn.execute("SELECT id FROM trials ORDER BY id LIMIT 1").fetchone()
    database.mark_running(
        engine,
        trial_id,
        runner="test",
        protocol_hash=pf.hash,
        started_at=utcnow(),
        control_rate_hz=RATE,
    )
    env = ngsc.STUDY_ENVIRONMENTS["E2"]
    scene.set_environment(env)
    recorder = TrialRecorder(engine, trial_id)
    out = run_trial(
        scene,
        RealTime(GoalSeeker()),
        ngsc.make_controller("NG"),
        env,
        recorder,
        LoopConfig(rate_hz=RATE, rules=TaskRules(timeout_s=1.0)),
    )
    assert out.timing is not None
    recorder.finish(out)
    engine.dispose()
    with sqlite3.connect(db) as conn:
        row = conn.execute(
            "SELECT achieved_rate_hz, min_rate_hz, overruns, n_samples FROM trials WHERE id = ?",
            (trial_id,),
        ).fetchone()
    assert row[:3] == (out.timing.achieved_rate_hz, out.timing.min_rate_hz, out.timing.overruns)
    assert row[0] > 0 and row[1] > 0 and row[2] >= 0 and row[3] == len(recorder.samples) > 1


def test_the_runner_passes_its_warning_to_the_loop() -> None:
    said: list[str] = []
    runner = make_runner(device="scripted", warn=said.append)
    assert runner.warn == said.append


# --- the flag: study status and the report, through the CLI ---------------------------------


@dataclasses.dataclass
class OneSlowTrial(ScriptedRunner):
    """Synthetic trials, but schedule index ``slow_index`` is a real, slowed real-time trial."""

    slow_index: int = 6
    scene: Scene | None = None

    def run(self, spec: TrialSpec, recorder: TrialRecorder) -> TrialOutcome:
        if spec.schedule_index != self.slow_index or self.scene is None:
            return super().run(spec, recorder)
        return _slow_trial(
            self.scene, spec.environment, recorder, timeout_s=spec.timeout_s, script=GoalSeeker()
        )


def test_status_and_report_list_the_slow_trial(scene: Scene, tmp_path: Path) -> None:
    db = tmp_path / "study.db"
    init_study(db, load_protocol(PAPER_PROTOCOL), simulated=True)
    run_scheduled(db, "S01", OneSlowTrial(scene=scene))
    st = study_status(db)
    (slow,) = st.slow
    assert (slow.code, slow.schedule_index, slow.practice, slow.overruns) == ("S01", 6, False, 60)
    assert {p.code: p.slow_trials for p in st.participants}["S01"] == 1
    assert {p.code: p.slow_trials for p in st.participants}["S02"] == 0

    cli = CliRunner()
    status = cli.invoke(app, ["status", "--db", str(db)])
    assert status.exit_code == 0, status.output
    assert "slow trials (1;" in status.stdout
    line = next(x for x in status.stdout.splitlines() if x.strip().startswith("S01 trial 6"))
    assert f"lowest {slow.min_rate_hz:.1f} Hz" in line and "against 30 Hz" in line
    assert "60 overrun(s)" in line

    out = tmp_path / "report"
    args = ["analyze", "--db", str(db), "--out", str(out), "--no-progress", "--no-figures"]
    args += ["--exclude-not-run"]
    keep = cli.invoke(app, args)
    assert keep.exit_code == 0, keep.output
    assert "ran slow" in keep.output  # the warning, on the terminal too
    text = (out / "report.md").read_text()
    section = text[text.index("## Loop timing") : text.index("## Warnings")]
    assert "1 of the 48 analysed trials ran in real time" in section
    assert "Slow trials (the lowest one-second rate under 90% of the protocol's): 1, kept" in (
        section
    )
    row = next(x for x in section.splitlines() if x.startswith("| S01"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "6" and cells[5] == "30"
    assert cells[7] == f"{slow.min_rate_hz:.1f}" and cells[8] == "60" and cells[9] == "yes"

    out2 = tmp_path / "report2"
    excl = cli.invoke(app, [*args[:4], str(out2), *args[5:], "--slow-trials", "exclude"])
    assert excl.exit_code == 0, excl.output
    text = (out2 / "report.md").read_text()
    assert "1, left out of the four metrics (policy: exclude)" in text
    import pandas as pd

    m = pd.read_csv(out2 / "trial_metrics.csv")
    assert m.loc[m["slow"], "schedule_index"].tolist() == [6]
    assert not m.loc[m["slow"], "used"].any()
    assert int(m["used"].sum()) == 47

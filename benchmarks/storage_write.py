"""Storage benchmark: write one 60 s trial at 30 Hz (1,800 samples) to SQLite.

Compares, in the same run and on the same database file (rollback journal,
synchronous=FULL, foreign keys on, the tamper triggers in place), the
recorder's write of a finished trial (`study.record.recorder.TrialRecorder.finish`:
read the trial row, insert the samples and events through SQLAlchemy, set the
outcome and the content hash, one transaction) with a bare
``sqlite3`` ``executemany`` of the same sample rows plus its commit. The two
alternate, so load from other work on the machine hits both alike.

Run it::

    /work/venv/bin/python benchmarks/storage_write.py --repeats 30
"""

from __future__ import annotations

import argparse
import math
import sqlite3
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from study.config.protocol import load_protocol
from study.record import database, schema
from study.record.recorder import TrialOutcome, TrialRecorder
from study.runtime.session import init_study

REPO = Path(__file__).resolve().parents[1]
STEPS = 1800  # 60 s at 30 Hz
RATE_HZ = 30.0


def _fill(recorder: TrialRecorder) -> float:
    """Buffer STEPS plausible samples (what a 60 s trial records); seconds per sample() call."""
    rng = np.random.default_rng(0)
    positions = rng.uniform(0.0, 0.5, size=(STEPS, 2))
    beliefs = rng.dirichlet(np.ones(3), size=STEPS)
    t0 = time.perf_counter()
    for step in range(STEPS):
        p, b = positions[step], beliefs[step]
        recorder.sample(
            t_s=step / RATE_HZ,
            phase="pick" if step < STEPS // 2 else "place",
            pose=(p[0], p[1], 1.2),
            user=(0.05, -0.02, 0.1),
            command=(0.045, -0.018, 0.1),
            robot_action=(0.6, 0.8, 0.0, 1.0),
            alpha=0.3,
            f_inv=((0.8, 0.05), (0.05, 0.7)),
            beliefs=b,
            grasped=step >= STEPS // 2,
            obstacle_distance_m=0.1,
            loop_period_s=None if step == 0 else 1.0 / RATE_HZ,
        )
    return (time.perf_counter() - t0) / STEPS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "bench.db"
        init_study(db, load_protocol(REPO / "protocols" / "ngsc_2020.toml"))
        engine = database.open_engine(db)
        with Session(engine) as s:
            study_hash = database.get_study(s).protocol_hash
            trial_ids = list(s.scalars(select(schema.Trial.id).order_by(schema.Trial.id)))
        need = 2 * args.repeats + 1
        if len(trial_ids) < need:
            raise SystemExit(f"need {need} planned trials, the study has {len(trial_ids)}")

        # Buffering cost per control step (spread over the trial, not part of the write).
        probe = TrialRecorder(engine, trial_ids[0])
        buffer_us = _fill(probe) * 1e6
        template = probe.samples
        columns = schema.SAMPLE_COLUMN_NAMES
        sql = (
            f"INSERT INTO samples ({', '.join(columns)}) VALUES ({', '.join('?' for _ in columns)})"
        )

        bare = sqlite3.connect(db)
        bare.execute("PRAGMA foreign_keys=ON")
        bare.execute("PRAGMA synchronous=FULL")
        assert bare.execute("PRAGMA journal_mode").fetchone()[0] == "delete"

        ours_s: list[float] = []
        bare_s: list[float] = []
        for i in range(args.repeats):
            # ours: a trial marked running, its 1,800 buffered samples, finish()
            tid = trial_ids[1 + 2 * i]
            database.mark_running(
                engine, tid, runner="bench", protocol_hash=study_hash, started_at=schema.utcnow()
            )
            rec = TrialRecorder(engine, tid)
            rec.samples = [(tid, *row[1:]) for row in template]
            rec.event("grasp", 30.0)
            rec.event("release", 59.9)
            t0 = time.perf_counter()
            rec.finish(TrialOutcome("success", 59.0))
            ours_s.append(time.perf_counter() - t0)

            # bare: the same rows as tuples into the same table, one executemany + commit
            tid = trial_ids[2 + 2 * i]
            rows = [(tid, *row[1:]) for row in template]
            t0 = time.perf_counter()
            bare.executemany(sql, rows)
            bare.commit()
            bare_s.append(time.perf_counter() - t0)
        bare.close()
        engine.dispose()

    def ms(xs: list[float], q: float) -> float:
        xs = sorted(xs)
        return xs[min(len(xs) - 1, math.ceil(q * len(xs)) - 1)] * 1e3

    med_ours, med_bare = statistics.median(ours_s) * 1e3, statistics.median(bare_s) * 1e3
    print(f"trial write, {STEPS} samples, {args.repeats} repeats (interleaved)")
    print(f"  recorder finish():   median {med_ours:7.2f} ms  p90 {ms(ours_s, 0.9):7.2f} ms")
    print(f"  bare executemany:    median {med_bare:7.2f} ms  p90 {ms(bare_s, 0.9):7.2f} ms")
    print(f"  ratio of medians:    {med_ours / med_bare:.2f}x (target <= 2x)")
    print(f"  buffering per step:  {buffer_us:.1f} us (recorder.sample, during the trial)")


if __name__ == "__main__":
    main()

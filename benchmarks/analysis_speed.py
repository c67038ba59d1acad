"""Time the analysis of a full-size study database (16 participants x 48 trials, 30 Hz).

Builds a synthetic SQLite database with the study schema (analysis.synthetic;
about 390,000 samples, ~500 per trial), then times ``analysis.report.analyze``
on it: loading, metrics, statistics, tables, the eight figures and report.md.
The target (issue 7) is under 10 s on the 2-core project machine.

    /work/venv/bin/python benchmarks/analysis_speed.py            # 3 runs
    /work/venv/bin/python benchmarks/analysis_speed.py --runs 5 --by-set --by-environment
    /work/venv/bin/python benchmarks/analysis_speed.py --db /tmp/full.db   # reuse a database
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import sqlalchemy as sa

from analysis.report import analyze
from analysis.synthetic import SyntheticConfig, write_synthetic_study

TARGET_S = 10.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--db", type=Path, help="SQLite file to reuse or create")
    parser.add_argument("--by-set", action="store_true")
    parser.add_argument("--by-environment", action="store_true")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        db_path = args.db or Path(tmp) / "full.db"
        url = f"sqlite:///{db_path}"
        if not db_path.exists():
            t0 = time.perf_counter()
            write_synthetic_study(url, SyntheticConfig())
            print(f"built {db_path} in {time.perf_counter() - t0:.1f} s")
        with sa.create_engine(url).connect() as conn:
            n_samples = conn.exec_driver_sql("SELECT count(*) FROM samples").scalar_one()
            n_trials = conn.exec_driver_sql(
                "SELECT count(*) FROM trials WHERE status = 'completed'"
            ).scalar_one()
        print(f"database: {n_trials} completed trials, {n_samples} samples")
        print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")

        walls, cpus = [], []
        for run in range(args.runs):
            out = Path(tmp) / f"report_{run}"
            t0, c0 = time.perf_counter(), time.process_time()
            analyze(url, out, by_set=args.by_set, by_environment=args.by_environment)
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
            print(f"run {run + 1}: wall {walls[-1]:.2f} s, cpu {cpus[-1]:.2f} s")
    median = statistics.median(walls)
    cpu = statistics.median(cpus)
    print(
        f"analysis of {n_samples} samples: median wall {median:.2f} s "
        f"(min {min(walls):.2f}, max {max(walls):.2f}), median cpu {cpu:.2f} s; "
        f"target < {TARGET_S:.0f} s: {'met' if median < TARGET_S else 'NOT met'}"
    )
    return 0 if median < TARGET_S else 1


if __name__ == "__main__":
    raise SystemExit(main())

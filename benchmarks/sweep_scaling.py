"""A sweep on 1 and 2 Dask workers, and Dask's overhead against ``study dry-run``.

Run: python benchmarks/sweep_scaling.py [--participants 8] [--sets 1] [--repeats 1]

One cohort (protocols/ngsc_2020.toml with ``--participants`` and
``--sets``; 1 cell x 1 replicate) three ways, in fresh folders, in this
order, ``--repeats`` times:

1. `study.runtime.sweep.run_sweep` on a `distributed.LocalCluster` of 1 worker;
2. the same on 2 workers;
3. `study.runtime.dryrun.dry_run` of the cohort's protocol file with
   ``workers=2`` and no analysis (the same trials: the sweep's cohort is
   that dry-run).

Wall times include starting the cluster or the dry-run's worker processes
and every database write. It prints, per repeat:

- the parallel efficiency ``T(1 worker) / (2 x T(2 workers))``;
- Dask's overhead ``T(sweep, 2 workers) / T(dry-run, 2 workers) - 1`` over
  the cohort, and per participant task in seconds;
- the workers' peak resident memory (VmHWM of each worker process, the
  largest) and their CPU per control step;
- whether the sweep's samples equal the dry-run's (they must).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participants", type=int, default=8)
    parser.add_argument("--sets", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()

    from study.config.protocol import load_protocol
    from study.record.verify import sample_digest as sample_hash
    from study.runtime.dryrun import dry_run
    from study.runtime.sweep import load_sweep, run_sweep

    base = Path(tempfile.mkdtemp(prefix="sweep-bench-"))
    sweep_file = base / "sweep.toml"
    sweep_file.write_text(
        f'name = "scaling"\nprotocol = "{ROOT / "protocols" / "ngsc_2020.toml"}"\n'
        f'[fixed]\n"design.sets" = {args.sets}\n'
        f'[grid]\n"design.participants" = [{args.participants}]\n'
    )
    plan = load_sweep(sweep_file)
    print(
        f"load average before: {os.getloadavg()[0]:.2f}; cohort: {args.participants} x {args.sets}"
    )
    for rep in range(args.repeats):
        walls = {}
        for n in (1, 2):
            out = base / f"r{rep}-sweep-{n}"
            t0 = time.perf_counter()
            result = run_sweep(plan, out, workers=n, echo=lambda _m: None)
            walls[n] = time.perf_counter() - t0
            assert result.complete, result.errors
            _, steps = sample_hash(out / "cells/c00/r00/study.db")
            print(
                f"sweep, {n} worker(s): {walls[n]:.1f} s wall; workers' CPU"
                f" {result.worker_cpu_s:.1f} s, {result.worker_cpu_s / steps * 1e6:.0f} us per step"
                f" ({steps} steps); peak worker memory {result.worker_peak_rss_mib:.0f} MiB"
            )
        cohort = base / f"r{rep}-sweep-2" / "cells/c00/r00"
        t0 = time.perf_counter()
        dry = dry_run(
            load_protocol(cohort / "protocol.toml"),
            base / f"r{rep}-dry",
            workers=2,
            analyze=False,
            echo=lambda _m: None,
        )
        wall_dry = time.perf_counter() - t0
        assert dry.completed == dry.scheduled
        same = sample_hash(cohort / "study.db") == sample_hash(base / f"r{rep}-dry" / "study.db")
        eff = walls[1] / (2 * walls[2])
        over = walls[2] / wall_dry - 1
        per_task = (walls[2] - wall_dry) / args.participants
        print(f"dry-run, 2 workers: {wall_dry:.1f} s wall")
        print(
            f"parallel efficiency {eff:.3f}; Dask overhead {over * 100:+.1f} %"
            f" ({per_task:+.2f} s per participant task); same samples as the dry-run: {same}"
        )
        if not same:
            sys.exit(1)


if __name__ == "__main__":
    main()

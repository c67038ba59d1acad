"""A sweep on 1 and 2 Dask workers, and Dask's overhead against ``study dry-run``.

Run: python benchmarks/sweep_scaling.py [--participants 8] [--sets 1] [--repeats 1]

One cohort (protocols/ngsc_2020.toml with ``--participants`` and
``--sets``; 1 cell x 1 replicate) three ways, in fresh folders, in this
order, ``--repeats`` times (odd repeats in the reverse order, so that a
drift of the machine's speed weighs on both sides alike):

1. `study.runtime.sweep.run_sweep` on a `distributed.LocalCluster` of 1 worker;
2. the same on 2 workers;
3. `study.runtime.dryrun.dry_run` of the cohort's protocol file with
   ``workers=2`` and no analysis (the same trials: the sweep's cohort is
   that dry-run).

Wall times include starting the cluster or the dry-run's worker processes
and every database write; each part's CPU is that of this process and of
every process it started (all of them ended by then). It prints, per repeat:

- the parallel efficiency ``T(1 worker) / (2 x T(2 workers))``;
- Dask's overhead ``T(sweep, 2 workers) / T(dry-run, 2 workers) - 1`` over
  the cohort, and per participant task in seconds;
- the workers' peak resident memory (VmHWM of each worker process, the
  largest) and their CPU per control step;
- whether the sweep's samples equal the dry-run's (they must);

and, with more than one repeat, the medians of the efficiency and of the
overhead.

``--client-writes`` adds a fourth part: the sweep on 2 workers with
``worker_writes=False``, where every participant's results return to the
sweep's process, which writes them (the path of workers on another
machine), and its overhead against the same dry-run.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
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
    parser.add_argument(
        "--client-writes",
        action="store_true",
        help="also run the sweep on 2 workers whose results the client writes",
    )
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
    # the cohort's protocol file, as the sweep writes it, for the dry-run
    cohort_file = base / "cohort.toml"
    cohort_file.write_text(plan.cells[0].cohorts[0].protocol.toml_text)
    effs, overs, client_overs = [], [], []
    for rep in range(args.repeats):
        # odd repeats run the three parts in the reverse order, so that a drift of the
        # machine's speed does not always favour the same side
        order = ["sweep-1", "sweep-2", "dry-run"] + (["sweep-2c"] if args.client_writes else [])
        if rep % 2:
            order.reverse()
        walls: dict[str, float] = {}
        cpus: dict[str, float] = {}
        for part in order:
            out = base / f"r{rep}-{part}"
            t0, cpu0 = time.perf_counter(), _cpu_s()
            if part == "dry-run":
                dry = dry_run(
                    load_protocol(cohort_file),
                    out,
                    workers=2,
                    analyze=False,
                    echo=lambda _m: None,
                )
                walls[part] = time.perf_counter() - t0
                assert dry.completed == dry.scheduled
                cpus[part] = _cpu_s() - cpu0
                print(f"dry-run, 2 workers: {walls[part]:.1f} s wall; CPU {cpus[part]:.1f} s")
                continue
            n = int(part.removeprefix("sweep-")[0])
            client = part.endswith("c")
            result = run_sweep(plan, out, workers=n, echo=lambda _m: None, worker_writes=not client)
            walls[part] = time.perf_counter() - t0
            cpus[part] = _cpu_s() - cpu0
            assert result.complete, result.errors
            assert (result.written_by_workers == 0) == client
            _, steps = sample_hash(out / "cells/c00/r00/study.db")
            print(
                f"sweep, {n} worker(s){', the client writes' if client else ''}:"
                f" {walls[part]:.1f} s wall; CPU {cpus[part]:.1f} s; workers' tasks' CPU"
                f" {result.worker_cpu_s:.1f} s, {result.worker_cpu_s / steps * 1e6:.0f} us per step"
                f" ({steps} steps); peak worker memory {result.worker_peak_rss_mib:.0f} MiB"
            )
        sweep_db = base / f"r{rep}-sweep-2" / "cells/c00/r00/study.db"
        same = sample_hash(sweep_db) == sample_hash(base / f"r{rep}-dry-run" / "study.db")
        eff = walls["sweep-1"] / (2 * walls["sweep-2"])
        over = walls["sweep-2"] / walls["dry-run"] - 1
        per_task = (walls["sweep-2"] - walls["dry-run"]) / args.participants
        effs.append(eff)
        overs.append(over)
        print(
            f"repeat {rep + 1} ({', '.join(order)}): parallel efficiency {eff:.3f};"
            f" Dask overhead {over * 100:+.1f} % ({per_task:+.2f} s per participant task);"
            f" same samples as the dry-run: {same}"
        )
        if args.client_writes:
            client_over = walls["sweep-2c"] / walls["dry-run"] - 1
            client_overs.append(client_over)
            same_c = sample_hash(base / f"r{rep}-sweep-2c" / "cells/c00/r00/study.db") == (
                sample_hash(base / f"r{rep}-dry-run" / "study.db")
            )
            print(
                f"  the client writing: Dask overhead {client_over * 100:+.1f} %;"
                f" same samples as the dry-run: {same_c}"
            )
            same = same and same_c
        if not same:
            sys.exit(1)
    if args.repeats > 1:
        print(
            f"median of {args.repeats} repeats: parallel efficiency"
            f" {statistics.median(effs):.3f}; Dask overhead {statistics.median(overs) * 100:+.1f} %"
            + (
                f"; the client writing {statistics.median(client_overs) * 100:+.1f} %"
                if client_overs
                else ""
            )
        )


def _cpu_s() -> float:
    """CPU seconds of this process and of its ended children (the worker processes, once
    the cluster or the dry-run has closed and reaped them)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    ended = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + ended.ru_utime + ended.ru_stime


if __name__ == "__main__":
    main()

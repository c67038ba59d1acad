"""Wall time, per-step cost and peak memory of the paper-sized dry-run, analysis included.

Run: python benchmarks/dry_run.py [--participants 16] [--sets 3] [--workers 2]

1. Bare PyBullet IK plus joint reset (`calculateInverseKinematics` with
   PyBullet's defaults, then resetting the 7 arm joints) along the gripper
   path of a headless trial, per step, in this process: the reference.
2. `study.runtime.dryrun.dry_run` on protocols/ngsc_2020.toml into a fresh folder:
   16 simulated participants x (48 + 4 practice) trials on ``--workers``
   processes, then the analysis. Its wall time is the target figure; its
   per-step cost is the workers' CPU time (user + system, start-up and
   database writes included) over the control steps stored, set against
   the reference; peak memory is the largest resident set of a worker and
   of this process.
"""

from __future__ import annotations

import argparse
import os
import resource
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from trial_loop import bare_ik, ng_trial  # noqa: E402

import ngsc  # noqa: E402
from study.config.protocol import load_protocol  # noqa: E402
from study.runtime.dryrun import dry_run  # noqa: E402
from study.sim.scene import Scene, SceneConfig  # noqa: E402


def reference_step_s() -> float:
    """Seconds per step of bare IK + joint reset along a headless trial's path."""
    scene = Scene(SceneConfig(gui=False)).connect()
    try:
        _, steps, path = ng_trial(scene, ngsc.STUDY_ENVIRONMENTS["E1"])
        best = min(bare_ik(scene, path) for _ in range(5))
    finally:
        scene.disconnect()
    return best / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participants", type=int, default=None)
    parser.add_argument("--sets", type=int, default=None)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None, help="keep the dry-run here")
    args = parser.parse_args()

    load = os.getloadavg()
    ref = reference_step_s()
    out = args.out or Path(tempfile.mkdtemp(prefix="dry-run-bench-"))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    result = dry_run(
        load_protocol(ROOT / "protocols" / "ngsc_2020.toml"),
        out,
        participants=args.participants,
        sets=args.sets,
        workers=args.workers,
        echo=lambda _msg: None,
    )
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    with sqlite3.connect(out / "study.db") as conn:
        steps = conn.execute("SELECT COUNT(*) FROM samples").fetchone()[0]
        trials = conn.execute("SELECT COUNT(*) FROM trials WHERE status = 'completed'").fetchone()[
            0
        ]
        aborted = conn.execute("SELECT COUNT(*) FROM trials WHERE status = 'aborted'").fetchone()[0]
    per_step = cpu / steps
    print(f"load average before: {load[0]:.2f}")
    print(f"dry-run: {trials} trials completed, {aborted} aborted attempts, {steps} steps")
    print(f"wall time including the analysis: {wall:.1f} s ({args.workers} workers)")
    print(f"workers' CPU: {cpu:.1f} s -> {per_step * 1e6:.0f} us per control step")
    print(f"bare PyBullet IK + joint reset: {ref * 1e6:.0f} us per step")
    print(f"ratio: {per_step / ref:.2f}x")
    print(
        f"peak memory: worker {after.ru_maxrss / 1024:.0f} MiB,"
        f" this process {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB"
    )
    print(f"report: {result.report.report_path if result.report else None}")


if __name__ == "__main__":
    main()

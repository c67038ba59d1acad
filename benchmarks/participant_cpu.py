"""Per-step CPU of simulated participants' trials run in this process, the dry-run's own way.

Run: python benchmarks/participant_cpu.py [--participants 2] [--rounds 2] [--profile]

Each round initialises a fresh study of ``protocols/ngsc_2020.toml`` with
``--participants`` simulated participants and one set in a temporary
folder, then runs each participant's trials in this process with
`study.runtime.dryrun.run_participant_to_end` (what a dry-run's worker
does: the headless PyBullet runner, the simulated participant, the
controllers, the recorder's database writes and the simulated
questionnaire answers). It prints the CPU time of this process
(`time.process_time`, from the runner's start-up to the last write) over
the control steps stored. No worker processes and no start-up imports are
counted, so two trees or two moments of the same machine compare on the
trial path alone; ``--profile`` prints cProfile's top functions of the
last round.

BLAS runs single-threaded, as in a dry-run's workers.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy is imported

import argparse
import cProfile
import pstats
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from study.config.protocol import load_protocol  # noqa: E402
from study.runtime import dryrun  # noqa: E402
from study.runtime.session import init_study  # noqa: E402


def one_round(out: Path, participants: int, profile: cProfile.Profile | None) -> tuple[float, int]:
    """(CPU seconds, steps stored) of one fresh study's participants run in this process."""
    pf = load_protocol(ROOT / "protocols" / "ngsc_2020.toml")
    pf = dryrun.protocol_with_overrides(pf, out, participants, 1, None)
    db = str(out / "study.db")
    init_study(db, pf, simulated=True, allow_unbalanced=True)
    with sqlite3.connect(db) as conn:
        codes = [c for (c,) in conn.execute("SELECT code FROM participants ORDER BY code")]
    start = time.process_time()
    for code in codes:
        if profile is not None:
            profile.enable()
        error = dryrun.run_participant_to_end(
            db, code, pf, out / "unsaved_trials", dryrun.make_simulated_runner
        )
        if profile is not None:
            profile.disable()
        if error is not None:
            raise SystemExit(f"{code}: {error}")
    cpu = time.process_time() - start
    with sqlite3.connect(db) as conn:
        (steps,) = conn.execute("SELECT count(*) FROM samples").fetchone()
    return cpu, int(steps)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participants", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--profile", action="store_true", help="cProfile the last round")
    args = parser.parse_args()
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    per_step = []
    for k in range(args.rounds):
        profile = cProfile.Profile() if args.profile and k == args.rounds - 1 else None
        with tempfile.TemporaryDirectory(prefix="participant-cpu-") as folder:
            cpu, steps = one_round(Path(folder), args.participants, profile)
        per_step.append(cpu / steps)
        print(f"round {k + 1}: {steps} steps, {cpu:.2f} s CPU, {cpu / steps * 1e6:.1f} us/step")
        if profile is not None:
            pstats.Stats(profile).sort_stats("tottime").print_stats(30)
    print(f"per-step CPU, lowest of {args.rounds}: {min(per_step) * 1e6:.1f} us")


if __name__ == "__main__":
    main()

"""How long `study calibrate` takes on a 4-participant pilot (192 trials) on this machine.

Makes the pilot with ``study dry-run --participants 4`` (the paper's
protocol: 4 methods x 4 environments x 3 sets = 48 trials each, 192 in all),
then runs ``study calibrate --db`` on it with its defaults, and prints both
wall times: the dry-run of the pilot is the baseline measured in the same
run (its ratio says how many pilots' worth of simulation a calibration is).
Target: the calibration under 10 minutes on 2 cores.

    python benchmarks/calibrate_speed.py --out benchmarks/out/calibrate
    python benchmarks/calibrate_speed.py --methods DC     # direct control only
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time
from pathlib import Path


def _run(args: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "study.cli", *args], check=True)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/out/calibrate"))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--methods", default=None, help="e.g. DC (default: every method)")
    args = parser.parse_args()
    if args.out.exists():
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True)
    pilot = args.out / "pilot"
    dry = _run(
        ["dry-run", "--participants", "4", "--out", str(pilot), "--no-analysis",
         "--workers", str(args.workers)]
    )  # fmt: skip
    command = [
        "calibrate", "--db", str(pilot / "study.db"), "--out", str(args.out / "population.toml"),
        "--workers", str(args.workers),
    ]  # fmt: skip
    if args.methods:
        command += ["--methods", args.methods]
    cal = _run(command)
    print(f"pilot dry-run (192 trials): {dry:.1f} s")
    print(f"study calibrate {' '.join(command[1:])}: {cal:.1f} s ({cal / 60:.1f} min)")
    print(f"ratio calibrate / pilot dry-run: {cal / dry:.1f}")
    print(f"target under 10 min: {'met' if cal < 600 else 'NOT met'}")


if __name__ == "__main__":
    main()

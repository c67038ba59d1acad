"""Same samples, same speed: a 4 x 1 dry-run of this tree against an earlier commit.

Run: python benchmarks/same_samples.py [--before REF] [--rounds 3] [--workers 2]
     [--participants 4] [--reference]

``REF`` (default ``HEAD~1``) is checked out into a temporary git worktree;
both trees run ``study dry-run --participants 4 --sets 1 --no-analysis``
in fresh folders, alternately (before, after, before, after, ...) so that a
change in the machine's load hits both alike. Each tree runs with its own
package directory first on ``PYTHONPATH``, in this interpreter.

For each run it prints:

- the SHA-256 of every sample (every column but ``loop_period_s``, the
  measured wall-clock period) in (participant, schedule index, attempt,
  step) order, and of the trials' outcomes and events (the event times
  are trial times of the scripted device: step / rate);
- the CPU time of the run's processes (the CLI and its worker processes,
  user + system, start-up and database writes included) over the control
  steps stored: the per-step CPU.

It exits 1 if any sample hash differs from the before tree's. The per-step
ratio after / before is the median over rounds. ``--reference`` also times
bare PyBullet IK plus joint reset along a headless trial's path in this
process (`dry_run.reference_step_s`), before and after the rounds.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import resource
import sqlite3
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from study.record.verify import sample_digest_query  # noqa: E402

_CLI = "import sys; from study.cli import app; sys.argv[0] = 'study'; app()"


def sample_digest(db: Path) -> tuple[str, int]:
    """`study.record.verify.sample_digest` of every attempt (its query and its hash), read
    with plain sqlite3: without the schema check, since the before tree may write an older
    schema version (fc384d5 writes version 3, without the content hashes and triggers), whose
    samples' columns are the same."""
    h = hashlib.sha256()
    n = 0
    with sqlite3.connect(db) as conn:
        for row in conn.execute(sample_digest_query(completed_only=False)):
            h.update(repr(tuple(row)).encode())
            n += 1
    return h.hexdigest(), n


def sample_hash(db: Path) -> tuple[str, str, int]:
    """(samples' hash, trials' and events' hash, number of samples) of the dry-run in ``db``."""
    samples, n = sample_digest(db)
    with sqlite3.connect(db) as conn:
        trials = conn.execute(
            "SELECT p.code, t.schedule_index, t.attempt, t.status, t.outcome, t.duration_s,"
            " t.n_samples, e.t_s, e.kind, e.detail FROM trials t"
            " JOIN participants p ON p.id = t.participant_id"
            " LEFT JOIN events e ON e.trial_id = t.id"
            " ORDER BY p.code, t.schedule_index, t.attempt, e.id"
        )
        g = hashlib.sha256()
        for row in trials:
            g.update(repr(row).encode())
    return samples, g.hexdigest(), n


def run_tree(
    tree: Path, out: Path, workers: int, participants: int = 4
) -> tuple[float, str, str, int]:
    """(CPU seconds, samples' hash, trials' hash, steps) of one N x 1 dry-run of ``tree``."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    args = [sys.executable, "-c", _CLI, "dry-run", "--participants", str(participants)]
    args += ["--sets", "1"]
    args += ["--out", str(out), "--workers", str(workers), "--no-analysis"]
    protocol = tree / "protocols" / "ngsc_2020.toml"
    args += ["--protocol", str(protocol)]
    done = subprocess.run(args, env=env, cwd=out.parent, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{tree}: the dry-run failed ({done.returncode}):\n{done.stderr[-3000:]}")
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    samples, trials, steps = sample_hash(out / "study.db")
    return cpu, samples, trials, steps


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", default="HEAD~1", help="git ref to compare with")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--participants", type=int, default=4)
    parser.add_argument("--reference", action="store_true", help="time bare IK + joint reset")
    args = parser.parse_args()
    reference = []
    if args.reference:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from dry_run import reference_step_s

        reference.append(reference_step_s())

    tmp = Path(tempfile.mkdtemp(prefix="same-samples-"))
    before_tree = tmp / "before"
    subprocess.run(
        ["git", "worktree", "add", "--detach", str(before_tree), args.before],
        cwd=ROOT,
        check=True,
        capture_output=True,
    )
    commit = subprocess.run(
        ["git", "rev-parse", "--short", args.before], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    print(f"before: {args.before} ({commit}); after: this tree ({ROOT})")
    per_step: dict[str, list[float]] = {"before": [], "after": []}
    hashes: dict[str, set[tuple[str, str]]] = {"before": set(), "after": set()}
    try:
        for k in range(args.rounds):
            for name, tree in (("before", before_tree), ("after", ROOT)):
                cpu, samples, trials, steps = run_tree(
                    tree, tmp / f"{name}-{k}", args.workers, args.participants
                )
                per_step[name].append(cpu / steps)
                hashes[name].add((samples, trials))
                print(
                    f"round {k + 1} {name:>6}: {steps} steps, {cpu:.1f} s CPU,"
                    f" {cpu / steps * 1e6:.0f} us/step, samples {samples[:16]},"
                    f" trials+events {trials[:16]}"
                )
    finally:
        subprocess.run(
            ["git", "worktree", "remove", "--force", str(before_tree)], cwd=ROOT, check=False
        )
    b = statistics.median(per_step["before"])
    a = statistics.median(per_step["after"])
    print(f"per-step CPU, median of {args.rounds}: before {b * 1e6:.0f} us, after {a * 1e6:.0f} us")
    print(f"ratio after / before: {a / b:.3f}")
    if args.reference:
        reference.append(reference_step_s())
        ref = min(reference)
        print(
            f"bare PyBullet IK + joint reset, same run: {ref * 1e6:.0f} us/step"
            f" (before {b / ref:.2f}x, after {a / ref:.2f}x of it)"
        )
    same_samples = {s for s, _ in hashes["before"]} == {s for s, _ in hashes["after"]}
    same_trials = {t for _, t in hashes["before"]} == {t for _, t in hashes["after"]}
    one = len(hashes["before"] | hashes["after"]) == 1
    print(f"samples identical: {same_samples}; trials and events identical: {same_trials}")
    if not one:
        print("runs disagree:", sorted(hashes["before"] | hashes["after"]))
    return 0 if same_samples else 1


if __name__ == "__main__":
    sys.exit(main())

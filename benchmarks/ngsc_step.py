"""Time one control step of NG (3 goal candidates, analytic policy) beside DC.

    python benchmarks/ngsc_step.py            # 10,000 steps each, one core
    python benchmarks/ngsc_step.py --steps 2000

States are drawn from random valid environments with three objects (the
pick phase, so NG computes F for three goals): 40 % of them within 10 cm of
the obstacle, where the LWR augmentation is active, the rest anywhere in
the workspace. DC runs on the same states in the same process as the
floor: input checks, goal prediction and the output record. The figures
go to benchmarks/RESULTS.md by hand, with this command.
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np

from ngsc.controllers import StepContext, make_controller
from ngsc.geometry import SamplerParams, sample_environment, signed_distance
from ngsc.policy import AnalyticExpert


def make_cases(n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray, StepContext]]:
    rng = np.random.default_rng(seed)
    params = SamplerParams(min_objects=3, max_objects=3)
    cases = []
    while len(cases) < n:
        env = sample_environment(rng, params)
        if rng.random() < 0.4:
            angle = rng.uniform(-math.pi, math.pi)
            r = env.obstacle.radius_m + rng.uniform(0.0, 0.1)
            p = env.obstacle.center + r * np.array([math.cos(angle), math.sin(angle)])
        else:
            p = rng.uniform(0.0, 0.5, 2)
        if signed_distance(p, env.obstacle) <= 0:
            continue
        pose = np.array([p[0], p[1], rng.uniform(-math.pi, math.pi)])
        a_h = np.array([*rng.uniform(-0.15, 0.15, 2), rng.uniform(-1, 1)])
        cases.append((pose, a_h, StepContext(env.object_positions(), env.obstacle, p)))
    return cases


def time_steps(name: str, cases: list, repeats: int) -> np.ndarray:
    controller = make_controller(name, policy=AnalyticExpert())
    for pose, a_h, ctx in cases[:200]:  # warm-up
        controller.step(pose, a_h, ctx)
    times = []
    for _ in range(repeats):
        for pose, a_h, ctx in cases:
            t0 = time.perf_counter_ns()
            controller.step(pose, a_h, ctx)
            times.append(time.perf_counter_ns() - t0)
    return np.array(times) / 1e3  # microseconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {0})  # one core, as the target says
    cases = make_cases(args.steps, args.seed)
    rows = {}
    for name in ("DC", "NG"):
        t = time_steps(name, cases, 1)
        rows[name] = (np.median(t), np.percentile(t, 99), t.mean())
    print(f"{'method':8} {'median us':>10} {'p99 us':>10} {'mean us':>10}  ({args.steps} steps)")
    for name, (med, p99, mean) in rows.items():
        print(f"{name:8} {med:10.1f} {p99:10.1f} {mean:10.1f}")
    print(f"NG / DC median ratio: {rows['NG'][0] / rows['DC'][0]:.1f}x")


if __name__ == "__main__":
    main()

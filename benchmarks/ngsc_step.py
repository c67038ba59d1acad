"""Time one control step of NG (3 goal candidates, analytic policy) beside DC.

    python benchmarks/ngsc_step.py            # 10,000 steps each, one core
    python benchmarks/ngsc_step.py --steps 2000

States are drawn from random valid environments with three objects (the
pick phase, so NG computes F for three goals): 40 % of them within 10 cm of
the obstacle, where the LWR augmentation is active, the rest anywhere in
the workspace. DC runs on the same states in the same process as the
floor: input checks, goal prediction and the output record. Each step is
timed by the wall clock and by the thread's CPU clock; on a shared machine
the wall-clock tail is mostly time spent waiting for the core. The figures
go to benchmarks/RESULTS.md by hand, with this command.
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np

from ngsc.controllers import StepContext
from ngsc.geometry import SamplerParams, sample_environment, signed_distance
from ngsc.policy import AnalyticExpert
from ngsc.registry import make_controller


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


def time_steps(name: str, cases: list) -> tuple[np.ndarray, np.ndarray]:
    """Per-step wall time and thread CPU time (microseconds).

    The CPU time leaves out the time the process waits while another one
    has the core, which on a shared machine is most of the wall-time tail.
    """
    controller = make_controller(name, policy=AnalyticExpert())
    for pose, a_h, ctx in cases[:200]:  # warm-up
        controller.step(pose, a_h, ctx)
    wall, cpu = [], []
    for pose, a_h, ctx in cases:
        c0 = time.thread_time_ns()
        t0 = time.perf_counter_ns()
        controller.step(pose, a_h, ctx)
        t1 = time.perf_counter_ns()
        c1 = time.thread_time_ns()
        wall.append(t1 - t0)
        cpu.append(c1 - c0)
    return np.array(wall) / 1e3, np.array(cpu) / 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {0})  # one core, as the target says
    load = os.getloadavg()
    cases = make_cases(args.steps, args.seed)
    rows = {}
    for name in ("DC", "NG"):
        wall, cpu = time_steps(name, cases)
        rows[name] = [q for t in (wall, cpu) for q in np.percentile(t, [50, 99])]
    print(f"{args.steps} steps; microseconds per step")
    print(f"{'method':8} {'wall med':>9} {'wall p99':>9} {'cpu med':>9} {'cpu p99':>9}")
    for name, (w50, w99, c50, c99) in rows.items():
        print(f"{name:8} {w50:9.1f} {w99:9.1f} {c50:9.1f} {c99:9.1f}")
    print(f"NG / DC median ratio (wall): {rows['NG'][0] / rows['DC'][0]:.1f}x")
    print(f"load average before: {load[0]:.2f}")


if __name__ == "__main__":
    main()

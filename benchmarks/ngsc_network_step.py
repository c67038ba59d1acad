"""One NG control step with the learned network and 3 goals, beside the analytic policy.

Runs NG (`ngsc.controllers`) at the start pose of the study environment E3
(3 objects, the pick phase) and along a straight path toward the target,
and prints the median and p99 step time for each policy, then where the
network step's time goes: the policy call on the 3 x 49 states, and the rest
of ComputeFisher and NG. One thread, as the trial loop runs it.

    OMP_NUM_THREADS=1 python benchmarks/ngsc_network_step.py [--weights PATH] [--steps 3000]
"""

from __future__ import annotations

import argparse
import math
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
import torch

from ngsc import STUDY_ENVIRONMENTS, make_controller
from ngsc.controllers import StepContext
from ngsc.network import load_default_policy, load_policy
from ngsc.policy import AnalyticExpert, RobotPolicy


def time_steps(policy: RobotPolicy, steps: int) -> np.ndarray:
    env = STUDY_ENVIRONMENTS["E3"]
    ctx = StepContext(env.object_positions(), env.obstacle, env.start.position)
    ctrl = make_controller("NG", policy=policy, seed=0)
    start, goal = env.start.position, env.target.center
    out = np.empty(steps)
    for k in range(-50, steps):  # 50 warm-up steps
        f = (k % 200) / 200.0
        p = start + f * (goal - start) * 0.9
        pose = np.array([p[0], p[1], math.pi / 2])
        t0 = time.perf_counter()
        ctrl.step(pose, np.array([0.05, 0.08, 0.0]), ctx)
        if k >= 0:
            out[k] = time.perf_counter() - t0
    return out * 1e3


def time_policy_call(policy: RobotPolicy, repeats: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    states = rng.uniform(0.0, 0.5, size=(3 * 49, 8))
    out = np.empty(repeats)
    for k in range(repeats):
        t0 = time.perf_counter()
        policy.actions(states)
        out[k] = time.perf_counter() - t0
    return out * 1e3


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", default=None)
    ap.add_argument("--steps", type=int, default=3000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    network = load_policy(args.weights) if args.weights else load_default_policy()
    print(f"numpy {np.__version__}, torch {torch.__version__}, one thread")
    print("| policy | NG step median (ms) | NG step p99 (ms) |")
    print("| --- | ---: | ---: |")
    for name, policy in (("analytic expert", AnalyticExpert()), ("network", network)):
        t = time_steps(policy, args.steps)
        print(f"| {name} | {np.median(t):.3f} | {np.percentile(t, 99):.3f} |")
    print()
    print("| part of a network NG step (147 states) | median (ms) | p99 (ms) |")
    print("| --- | ---: | ---: |")
    call = time_policy_call(network, args.steps)
    print(f"| network.actions, numpy | {np.median(call):.3f} | {np.percentile(call, 99):.3f} |")
    states = torch.from_numpy(np.random.default_rng(0).uniform(0, 0.5, (147, 8))).float()
    torch_t = np.empty(args.steps)
    with torch.inference_mode():
        for k in range(args.steps):
            t0 = time.perf_counter()
            network.network(states)
            torch_t[k] = (time.perf_counter() - t0) * 1e3
    print(
        f"| same network in torch (not used) | {np.median(torch_t):.3f} |"
        f" {np.percentile(torch_t, 99):.3f} |"
    )
    expert = time_policy_call(AnalyticExpert(), args.steps)
    print(
        f"| analytic expert.actions | {np.median(expert):.3f} | {np.percentile(expert, 99):.3f} |"
    )


if __name__ == "__main__":
    main()

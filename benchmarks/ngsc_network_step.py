"""One NG control step with the learned network and 3 goals, beside the analytic policy.

The states are those of ``benchmarks/ngsc_step.py`` (random environments
with three objects, 40 % of the states within 10 cm of the obstacle), on
one core as there. NG (the protocol's defaults) runs with the analytic expert and with the
shipped network on the same states, and with the network under protocol
1.1.0's NG settings as the baseline, alternating blocks of 500 steps so
that all see the same machine load. Then where the network step's time goes: the
policy call on the 3 x 49 states of one step, in numpy (used) and in torch.

    OPENBLAS_NUM_THREADS=1 python benchmarks/ngsc_network_step.py [--weights PATH] [--steps N]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ngsc_step import make_cases

from ngsc import ControllerParams, FisherParams, NaturalGradientParams, make_controller
from ngsc.network import load_default_policy, load_policy
from ngsc.policy import AnalyticExpert, RobotPolicy

#: protocol 1.1.0's NG (before issue 11): plain attenuation, targets augmentation, i.i.d. samples
PROTOCOL_1_1_NG = ControllerParams(
    fisher=FisherParams(sampling="gaussian", augment_mode="targets", augment_gain=2.0),
    natural_gradient=NaturalGradientParams("attenuate"),
)


def time_steps(
    policies: dict[str, tuple[RobotPolicy, ControllerParams]], cases: list, block: int = 500
) -> dict:
    controllers = {
        k: make_controller("NG", params, policy=p, seed=0) for k, (p, params) in policies.items()
    }
    for c in controllers.values():
        for pose, a_h, ctx in cases[:200]:  # warm-up
            c.step(pose, a_h, ctx)
    times: dict[str, list[tuple[int, int]]] = {k: [] for k in policies}
    for a in range(0, len(cases), block):
        for name, c in controllers.items():
            for pose, a_h, ctx in cases[a : a + block]:
                t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
                c.step(pose, a_h, ctx)
                times[name].append((time.perf_counter_ns() - t0, time.thread_time_ns() - c0))
    return {k: np.array(v) / 1e6 for k, v in times.items()}  # ms, columns wall and CPU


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
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {0})  # one core, as the target says
    torch.set_num_threads(1)
    network = load_policy(args.weights) if args.weights else load_default_policy()
    cases = make_cases(args.steps, args.seed)
    print(f"numpy {np.__version__}, torch {torch.__version__}, one core, {args.steps} steps")
    print(
        "| NG step, 3 goals | wall median (ms) | wall p99 (ms) | CPU median (ms) | CPU p99 (ms) |"
    )
    print("| --- | ---: | ---: | ---: | ---: |")
    new = ControllerParams()
    times = time_steps(
        {
            "analytic expert": (AnalyticExpert(), new),
            "network": (network, new),
            "network, protocol 1.1.0's NG": (network, PROTOCOL_1_1_NG),
        },
        cases,
    )
    for name, t in times.items():
        wall, cpu = t[:, 0], t[:, 1]
        print(
            f"| {name} | {np.median(wall):.3f} | {np.percentile(wall, 99):.3f} |"
            f" {np.median(cpu):.3f} | {np.percentile(cpu, 99):.3f} |"
        )
    new_cpu, old_cpu = times["network"][:, 1], times["network, protocol 1.1.0's NG"][:, 1]
    print(
        f"\nCPU ratio network / protocol 1.1.0's NG: median"
        f" {np.median(new_cpu) / np.median(old_cpu):.2f},"
        f" p99 {np.percentile(new_cpu, 99) / np.percentile(old_cpu, 99):.2f}"
    )
    print()
    print("| policy call on one step's 147 states | median (ms) | p99 (ms) |")
    print("| --- | ---: | ---: |")
    n = min(args.steps, 3000)
    call = time_policy_call(network, n)
    print(f"| network, numpy (used) | {np.median(call):.3f} | {np.percentile(call, 99):.3f} |")
    states = torch.from_numpy(np.random.default_rng(0).uniform(0, 0.5, (147, 8))).float()
    torch_t = np.empty(n)
    with torch.inference_mode():
        for k in range(n):
            t0 = time.perf_counter()
            network.network(states)
            torch_t[k] = (time.perf_counter() - t0) * 1e3
    print(
        f"| network, torch (not used) | {np.median(torch_t):.3f} |"
        f" {np.percentile(torch_t, 99):.3f} |"
    )
    expert = time_policy_call(AnalyticExpert(), n)
    print(f"| analytic expert | {np.median(expert):.3f} | {np.percentile(expert, 99):.3f} |")


if __name__ == "__main__":
    main()

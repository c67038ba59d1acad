"""Autonomous success rate and LWR agreement of a policy, as reported in RESULTS.md.

Rollouts follow the policy's action at every step (`ngsc.rollout`: 30 Hz,
0.1 m/s, the trials' success rule) on held-out environments
(`ngsc.evaluation.held_out_environments`); the success rate comes with its
95 % Wilson interval. Then the LWR model of Algorithm 2 is compared with the
policy at random states (`ngsc.evaluation.lwr_agreement`).

    OPENBLAS_NUM_THREADS=1 python benchmarks/ngsc_policy_eval.py [--weights PATH] [--envs 500]
"""

from __future__ import annotations

import argparse
import collections
import math
import time

import numpy as np

from ngsc.evaluation import held_out_environments, lwr_agreement
from ngsc.network import load_default_policy, load_policy
from ngsc.policy import AnalyticExpert
from ngsc.rollout import rollout_batch, success_rate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", default=None)
    ap.add_argument("--envs", type=int, default=500)
    ap.add_argument("--states", type=int, default=1000)
    ap.add_argument("--analytic", action="store_true", help="evaluate the analytic expert")
    args = ap.parse_args()
    if args.analytic:
        policy = AnalyticExpert()
        print("policy: analytic expert")
    else:
        policy = load_policy(args.weights) if args.weights else load_default_policy()
        meta = policy.metadata
        print(f"policy: network, seed {meta.get('seed')}, {meta.get('n_samples')} samples")
    t0 = time.perf_counter()
    envs = held_out_environments(args.envs)
    results = rollout_batch(policy, envs)
    rate = success_rate(results)
    events = collections.Counter(r.event.value for r in results)
    yaw = np.array([r.grasp_yaw_error_rad for r in results])
    clear = np.array([r.min_clearance_m for r in results])
    print(
        f"success {rate.successes}/{rate.trials} = {100 * rate.rate:.1f} %"
        f" (95 % Wilson CI {100 * rate.low:.1f} - {100 * rate.high:.1f} %);"
        f" outcomes {dict(events)}"
    )
    print(
        f"median duration {np.median([r.duration_s for r in results if r.success]):.1f} s;"
        f" grasp yaw error median {math.degrees(float(np.nanmedian(yaw))):.1f} deg,"
        f" p95 {math.degrees(float(np.nanpercentile(yaw, 95))):.1f} deg;"
        f" min clearance median {100 * float(np.median(clear)):.1f} cm,"
        f" min {100 * float(clear.min()):.2f} cm ({time.perf_counter() - t0:.0f} s)"
    )
    failed = [(e.name, r.event.value) for e, r in zip(envs, results, strict=True) if not r.success]
    if failed:
        print(f"failed: {failed}")
    agreement = lwr_agreement(policy, args.states, np.random.default_rng(2020))
    print(
        f"LWR vs policy: mean cosine {agreement.mean_cosine_far:.4f} at {agreement.n_far} states"
        f" > {100 * agreement.near_m:.0f} cm from the obstacle; within it, mean outward"
        f" component LWR {agreement.lwr_outward_near:.3f} vs policy"
        f" {agreement.policy_outward_near:.3f} ({agreement.n_near} states)"
    )


if __name__ == "__main__":
    main()

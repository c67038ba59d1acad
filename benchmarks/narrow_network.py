"""Train the policy network with narrower layers, to weigh its cost against its success.

Run: OPENBLAS_NUM_THREADS=1 python benchmarks/narrow_network.py --hidden 64 --latent 32 \
         --out /tmp/policy_h64.pt [--workers 2]

The same pipeline and seed as `study train-policy` (demonstrations, MaxEnt
IOC, the multi-loss training; `study.cli.train_policy.train_policy_weights`),
only the trunk's widths changed. The weights file it writes is read by the
other benchmarks' ``--weights``: `ngsc_policy_eval.py` (autonomous success
rate and LWR agreement), `ngsc_network_step.py` (the NG step) and
`trial_loop.py` (the NG trial against bare IK). The shipped weights are not
touched.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

from ngsc.network import NetworkConfig
from study.cli.train_policy import PipelineParams, train_policy_weights, write_weights


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--latent", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    base = PipelineParams()
    train = dataclasses.replace(
        base.train,
        network=dataclasses.replace(NetworkConfig(), hidden=args.hidden, latent=args.latent),
    )
    params = dataclasses.replace(base, workers=args.workers, train=train)
    t0 = time.perf_counter()
    result = train_policy_weights(args.seed, params)
    size = write_weights(args.out, result)
    losses = result.metadata["final_losses"]
    print(
        f"hidden {args.hidden}, latent {args.latent}: {args.out} ({size / 1e6:.2f} MB) in"
        f" {time.perf_counter() - t0:.0f} s; final losses {losses}"
    )


if __name__ == "__main__":
    main()

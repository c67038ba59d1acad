"""Speed of ``study power``'s route (b): simulated studies analysed per second on one core.

Each study is drawn from a mixed model (`analysis.power`) and analysed as the
study would be: GG-corrected rm-ANOVA and six Holm-corrected paired t-tests
on the cell means, vectorised across studies. Beside it, one study analysed
by pingouin through `analysis.stats` (what route (a) does per cohort), to
show why route (b) does not call pingouin per study.

Run on one core (BLAS threads off, pinned to CPU 0)::

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 \\
        taskset -c 0 python benchmarks/power_check.py

It prints, per participant count, the simulated studies per second of one
metric (four methods, 12 trials per method), the whole default grid of
``study power`` (4:40:4, four metrics) and pingouin's time per study.
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import pandas as pd

from analysis import power as pw
from analysis import stats

METHODS = ("DC", "NG", "LB", "OA")


def model() -> pw.PowerModel:
    """Paper-like duration effects (s): Table I's means, SDs of a plausible population."""
    means = np.array([14.1, 12.7, 15.2, 16.5])
    metrics = {}
    for m in ("duration_s", "travel_cm", "proximity_cm", "cosine_e2"):
        metrics[m] = pw.MetricModel(
            metric=m, methods=METHODS, method_means=means, fitted_means=means,
            fitted_means_cov=np.eye(4) * 0.1, sd_participant=2.0, sd_participant_method=1.0,
            sd_residual=3.0, success_rate=np.full(4, 0.98), n_participants=16, n_trials=768,
        )  # fmt: skip
    return pw.PowerModel(metrics=metrics, methods=METHODS, source="benchmark",
                         n_participants=16, n_trials=768)  # fmt: skip


def main() -> None:
    full = model()
    one = pw.PowerModel(metrics={"duration_s": full.metrics["duration_s"]}, methods=METHODS,
                        source="benchmark", n_participants=16, n_trials=768)  # fmt: skip
    pw.simulate_power(one, [8], trials_per_method=12, simulations=500)  # warm up
    print("route (b), one metric, 12 trials per method:")
    for n in (4, 16, 40):
        best = 0.0
        for _ in range(3):
            r = pw.simulate_power(one, [n], trials_per_method=12, simulations=20_000, seed=n)
            best = max(best, r.studies_per_second)
        print(f"  n = {n:2d}: {best:10,.0f} studies/s")
    grid = list(range(4, 41, 4))
    t0 = time.perf_counter()
    r = pw.simulate_power(full, grid, trials_per_method=12, simulations=2000, seed=0)
    wall = time.perf_counter() - t0
    print(
        f"study power's default (4:40:4, 4 metrics, 2000 simulations): {r.studies:,} studies in"
        f" {wall:.2f} s, {r.studies / wall:,.0f} studies/s"
    )
    rng = np.random.default_rng(0)
    y = rng.normal(size=(16, 4))
    cells = pd.DataFrame({"participant": np.repeat([f"S{i:02d}" for i in range(16)], 4),
                          "method": np.tile(METHODS, 16), "y": y.ravel()})  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        stats.rm_anova(cells, "y")
        t0 = time.perf_counter()
        for _ in range(20):
            stats.rm_anova(cells, "y")
            stats.pairwise(cells, "y", levels=list(METHODS))
        per = (time.perf_counter() - t0) / 20
    print(f"pingouin via analysis.stats, one study of 16: {1e3 * per:.1f} ms ({1 / per:.0f}/s)")


if __name__ == "__main__":
    main()

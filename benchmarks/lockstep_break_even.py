"""What one numpy operation costs against the Python float operations it would replace.

Run: python benchmarks/lockstep_break_even.py

Running K trials in lockstep replaces each scalar Python float operation of
the simulated participant and of the controllers (about 20-80 ns each) by
one numpy call on K elements, and each branch by a mask (`np.where`). A
numpy call costs about the same for 8 or 64 elements, so the lockstep pays
only where K is well above the ratio of the two costs. This prints, for
K = 8, 16, 64 and 416 (a worker's participants of the paper-sized dry-run
on 2 workers, twice that, and all 8 x 52 trials of those participants),
the time of a multiplication, a `hypot` and a masked choice, and the time
of the Python float multiplication and `math.hypot` they replace.
"""

from __future__ import annotations

import math
import timeit

import numpy as np


def ns(stmt: str, names: dict[str, object], number: int = 100_000) -> float:
    """Nanoseconds per run of the statement ``stmt`` over ``names``: the best of 5 repeats."""
    return min(timeit.repeat(stmt, number=number, repeat=5, globals=names)) / number * 1e9


def main() -> None:
    rng = np.random.default_rng(0)
    x, y = 0.3, 0.7
    scalars = {"x": x, "y": y, "hypot": math.hypot}
    mul_py = ns("x * y", scalars, 1_000_000)
    hypot_py = ns("hypot(x, y)", scalars, 1_000_000)
    print(f"Python: float multiplication {mul_py:.0f} ns, math.hypot {hypot_py:.0f} ns")
    print("K    numpy mul   hypot   where   (numpy call / Python operation: mul, hypot)")
    for k in (8, 16, 64, 416):
        a, b = rng.random(k), rng.random(k)
        m = a > 0.5
        arrays = {"a": a, "b": b, "m": m, "np": np}
        mul = ns("a * b", arrays)
        hyp = ns("np.hypot(a, b)", arrays)
        where = ns("np.where(m, a, b)", arrays)
        print(
            f"{k:<4} {mul:7.0f} ns {hyp:7.0f} ns {where:7.0f} ns"
            f"   ({mul / mul_py:.0f}, {hyp / hypot_py:.0f})"
        )


if __name__ == "__main__":
    main()

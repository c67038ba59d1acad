"""A sweep process that dies by SIGKILL half-way through a write (tests/study/test_sweep.py).

Run: python sweep_killed.py SWEEP_FILE OUT N

Runs the sweep with the scripted runner and kills itself with SIGKILL in
the Nth `study.record.database.write_attempt`, after that attempt was
marked running in the cohort's database and before anything of it is
written: the state a power cut or the out-of-memory killer leaves.
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from study.record import database
from study.runtime import sweep
from tests.study import dryrun_faults


def main() -> None:
    sweep_file, out, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    real = database.write_attempt
    calls = [0]

    def dies_in_the_nth(*args: object, **kwargs: object) -> object:
        calls[0] += 1
        if calls[0] == n:
            os.kill(os.getpid(), signal.SIGKILL)
        return real(*args, **kwargs)  # type: ignore[arg-type]

    database.write_attempt = dies_in_the_nth  # type: ignore[assignment]
    sweep.run_sweep(
        sweep.load_sweep(sweep_file), out, workers=1, runner_factory=dryrun_faults.scripted
    )


if __name__ == "__main__":
    main()

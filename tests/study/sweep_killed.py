"""A sweep process that dies by SIGKILL (tests/study/test_sweep.py).

Run: python sweep_killed.py SWEEP_FILE OUT N [client|workers]

``client`` (the default): the sweep's process does the writes
(``worker_writes=False``), runs the scripted runner and kills itself with
SIGKILL in its Nth `study.record.database.write_attempt`, after that
attempt was marked running in the cohort's database and before anything
of it is written: the state a power cut or the out-of-memory killer leaves.

``workers``: the workers write (the default of a sweep on this machine),
with the brisk scripted runner; the sweep's process kills itself after the
Nth participant is stored, while its workers are in the middle of trials.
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
    plan = sweep.load_sweep(sweep_file)
    if sys.argv[4:] == ["workers"]:
        stored = [0]

        def dies_after_the_nth(_rel: str, _code: str) -> None:
            stored[0] += 1
            if stored[0] == n:
                os.kill(os.getpid(), signal.SIGKILL)

        sweep.run_sweep(
            plan, out, workers=2, runner_factory=dryrun_faults.brisk, on_stored=dies_after_the_nth
        )
        return
    real = database.write_attempt
    calls = [0]

    def dies_in_the_nth(*args: object, **kwargs: object) -> object:
        calls[0] += 1
        if calls[0] == n:
            os.kill(os.getpid(), signal.SIGKILL)
        return real(*args, **kwargs)  # type: ignore[arg-type]

    database.write_attempt = dies_in_the_nth  # type: ignore[assignment]
    sweep.run_sweep(
        plan, out, workers=1, runner_factory=dryrun_faults.scripted, worker_writes=False
    )


if __name__ == "__main__":
    main()

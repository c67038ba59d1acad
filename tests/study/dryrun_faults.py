"""Trial runners that fail on purpose, for the dry-run's hardening tests, and a driver.

`study.runtime.dryrun.dry_run` pickles its ``runner_factory`` to each
worker process, so the factories are module-level functions here, and the
driver (`main`) runs a dry-run with one of them in a process of its own,
which a test can time out, interrupt or kill::

    python -c "from tests.study.dryrun_faults import main; main()" dies_once OUT

It prints the `DryRunResult` as one JSON line, or exits 130 after
KeyboardInterrupt (what the CLI does, without the CLI).
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from study.config.protocol import ProtocolFile, load_protocol
from study.errors import StorageError
from study.record.recorder import TrialOutcome, TrialRecorder
from study.runtime.runner import Station, TrialSpec
from study.runtime.scripted import ScriptedRunner

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "protocols" / "ngsc_2020.toml"

#: S02's worker kills itself (SIGKILL) at this step of this trial's first attempt
DIES_AT = (5, 3)
#: S01's worker kills itself whenever it runs this trial
DIES_ALWAYS_AT = 3


def scripted(_pf: ProtocolFile, _code: str) -> ScriptedRunner:
    """Synthetic trials, fast."""
    return ScriptedRunner()


def dies_once(_pf: ProtocolFile, code: str) -> ScriptedRunner:
    """S02's worker dies mid-trial in trial 5, first attempt only (as the OOM killer would)."""
    index, step = DIES_AT
    return ScriptedRunner(faults={index: ("sigkill", step)} if code == "S02" else {})


@dataclass
class _DiesEveryTime(ScriptedRunner):
    def run(self, spec: TrialSpec, recorder: TrialRecorder) -> TrialOutcome:
        if spec.schedule_index == DIES_ALWAYS_AT:
            os.kill(os.getpid(), signal.SIGKILL)
        return super().run(spec, recorder)


def dies_every_time(_pf: ProtocolFile, code: str) -> ScriptedRunner:
    """S01's worker dies in every attempt at trial 3; the others run normally."""
    return _DiesEveryTime() if code == "S01" else ScriptedRunner()


@dataclass
class _Slow(ScriptedRunner):
    step_s: float = 0.01

    def _fault(self, spec: TrialSpec, step: int) -> None:
        time.sleep(self.step_s)


def slow(_pf: ProtocolFile, _code: str) -> ScriptedRunner:
    """Synthetic trials of a second or two each, so a signal lands mid-trial."""
    return _Slow(speed_fraction=1.0)


def brisk(_pf: ProtocolFile, _code: str) -> ScriptedRunner:
    """Synthetic trials of a fraction of a second each: a participant takes seconds."""
    return _Slow(speed_fraction=1.0, step_s=0.001)


@dataclass
class _BreaksAfter(ScriptedRunner):
    trials: int = 5

    def station(self) -> Station:
        if len(self.log) >= self.trials:
            raise StorageError("database or disk is full (simulated)")
        return super().station()


def breaks_after_5(_pf: ProtocolFile, _code: str) -> ScriptedRunner:
    """Five trials stored, then an error escapes the session (as a full disk's would)."""
    return _BreaksAfter()


def main() -> None:
    """``<factory> <out> [participants]``: a 4 x 1 dry-run with that runner; JSON or exit 130."""
    from study.runtime import dryrun

    name, out = sys.argv[1], Path(sys.argv[2])
    participants = int(sys.argv[3]) if len(sys.argv) > 3 else 4
    factory = globals()[name]
    try:
        result = dryrun.dry_run(
            load_protocol(PAPER),
            out,
            participants=participants,
            sets=1,
            workers=2,
            allow_unbalanced=True,
            analyze=False,
            echo=lambda message: print(message, file=sys.stderr, flush=True),
            runner_factory=factory,
        )
    except KeyboardInterrupt:
        print("KeyboardInterrupt", file=sys.stderr, flush=True)
        sys.exit(130)
    data = dataclasses.asdict(dataclasses.replace(result, report=None))
    print(json.dumps(data))

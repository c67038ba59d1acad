"""Time ``study serve``'s dashboard on a paper-sized study (16 participants x 48 trials).

Builds a study database from the paper's protocol (its ``[questionnaires]``:
7-point items after every trial, the NASA-TLX after each block of the last
set, the ranking at the end), runs every participant's 52 trials (48 and 4
practice) with the scripted runner, answers every questionnaire but the last
three participants' latest ones (``responses`` and ``response_items``: about
1,000 answers), aborts a few attempts and runs a few trials slow, and writes
four ``stations`` rows (three in a trial, one waiting for a questionnaire).
Or takes ``--db``, any study database of this schema version.

Then, in process through FastAPI's TestClient (the server's time and the
in-process client's, no network), after what ``study serve`` does before it
listens (`study.web.app.freeze_setup_objects`), it times N requests of each: ``GET
/dashboard`` (the whole page), ``GET /dashboard/live`` (the part the page
reloads every second: one update), ``GET /api/status`` (the same as JSON),
and a participant's ``GET /station/NAME`` and its poll. Target: the page and
one update under 100 ms each (median and max).

    .venv/bin/python benchmarks/dashboard_speed.py                  # build, 50 requests each
    .venv/bin/python benchmarks/dashboard_speed.py --requests 200 --keep /tmp/dash.db
    .venv/bin/python benchmarks/dashboard_speed.py --db /tmp/dash.db
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

from fastapi.testclient import TestClient
from rich.progress import Progress

from study.config.protocol import DEFAULT_PROTOCOL, load_protocol
from study.record.answers import set_station
from study.record.database import open_engine
from study.record.recorder import LoopTiming, TrialOutcome, TrialRecorder
from study.record.schema import utcnow
from study.runtime.questionnaires import due, submit
from study.runtime.runner import TrialSpec
from study.runtime.scripted import FaultKind, ScriptedRunner
from study.runtime.session import init_study, run_participant
from study.web.app import create_app, freeze_setup_objects

TARGET_MS = 100.0


class _SlowRunner(ScriptedRunner):
    """Scripted trials whose loop reports a fall to 22 Hz over some second."""

    def run(self, spec: TrialSpec, recorder: TrialRecorder) -> TrialOutcome:
        outcome = super().run(spec, recorder)
        return TrialOutcome(outcome.outcome, outcome.duration_s, LoopTiming(29.5, 22.0, 3))


def build(folder: Path) -> Path:
    """The paper-sized study database (module docstring) in ``folder``."""
    text = Path(DEFAULT_PROTOCOL).read_text(encoding="utf-8")  # it has [questionnaires]
    protocol = folder / "paper_with_questionnaires.toml"
    protocol.write_text(text, encoding="utf-8")
    pf = load_protocol(protocol)
    db = folder / "dashboard.db"
    init = init_study(db, pf)
    codes = [f"P{k:02d}" for k in range(1, init.participants + 1)]
    engine = open_engine(db)
    try:
        with Progress() as progress:
            task = progress.add_task("scripted trials and answers", total=len(codes))
            for k, code in enumerate(codes):
                if k % 5 == 0:  # an aborted attempt, then the rest
                    faults: dict[int, tuple[FaultKind, int]] = {10 + k: ("disconnect", 5)}
                    run_participant(
                        db, code, ScriptedRunner(faults=faults), pf, allow_simulated_input=True
                    )
                if k % 4 == 0:
                    run_participant(db, code, _SlowRunner(), pf, max_trials=3,
                                    allow_simulated_input=True)  # fmt: skip
                run_participant(db, code, ScriptedRunner(), pf, allow_simulated_input=True)
                pending = due(engine, pf, code)
                keep = 3 if k >= len(codes) - 3 else 0  # the last ones still have some due
                for item in pending[: len(pending) - keep]:
                    if item.instrument.kind == "ranking":
                        answer: object = list(item.labels)
                    else:
                        answer = {
                            i.id: i.values()[len(i.values()) // 2] for i in item.instrument.items
                        }
                    submit(engine, pf, item, answer, "simulated")
                progress.advance(task)
        for name, code in zip("ABCD", codes, strict=False):
            state = "questionnaire" if name == "D" else "trial"
            set_station(
                engine, name, state, participant=code, trial_id=1, schedule_index=5,
                schedule_length=52, method_label="Mode A", environment="E1",
                rate_hz=29.8 if name != "C" else 21.0, started_at=utcnow(),
            )  # fmt: skip
    finally:
        engine.dispose()
    return db


def timed(client: TestClient, path: str, n: int) -> list[float]:
    """Milliseconds of ``n`` GET ``path`` (one warm-up first), each checked to be 200."""
    assert client.get(path).status_code == 200, path
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        response = client.get(path)
        out.append((time.perf_counter() - t0) * 1000.0)
        assert response.status_code == 200, (path, response.status_code)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--db", type=Path, help="an existing study database to time instead")
    parser.add_argument("--keep", type=Path, help="copy the built database here")
    parser.add_argument("--requests", type=int, default=50, help="requests per page (N)")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        db = args.db
        if db is None:
            t0 = time.perf_counter()
            db = build(Path(tmp))
            print(f"built {db} in {time.perf_counter() - t0:.1f} s")
            if args.keep is not None:
                args.keep.write_bytes(db.read_bytes())
                print(f"kept as {args.keep}")
        client = TestClient(create_app(str(db)), base_url="http://127.0.0.1")
        client.get("/dashboard")  # the protocol parsed, the templates compiled
        freeze_setup_objects()  # as `study serve` does before it listens
        status = client.get("/api/status").json()
        trials = sum(p["scheduled"] + p["practice_scheduled"] for p in status["participants"])
        print(
            f"database: {len(status['participants'])} participants, {trials} scheduled trials,"
            f" {status['answered_total']} questionnaires answered, {status['due_total']} due,"
            f" {status['aborted_total']} aborted attempts, {status['slow_total']} slow trials,"
            f" {len(status['stations'])} stations"
        )
        print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
        station = status["stations"][-1]["name"] if status["stations"] else "A"
        pages = {
            "GET /dashboard": "/dashboard",
            "GET /dashboard/live (one update)": "/dashboard/live",
            "GET /api/status": "/api/status",
            f"GET /station/{station}": f"/station/{station}",
            f"GET /station/{station}/poll": f"/station/{station}/poll",
        }
        results = {what: timed(client, path, args.requests) for what, path in pages.items()}
    for what, ms in results.items():
        print(f"{what:<36} median {statistics.median(ms):6.1f} ms, max {max(ms):6.1f} ms")
    checked = [results["GET /dashboard"], results["GET /dashboard/live (one update)"]]
    met = all(max(ms) < TARGET_MS for ms in checked)
    page, live = (statistics.median(ms) for ms in checked)
    print(
        f"dashboard_speed: {len(status['participants'])} participants x {trials} trials,"
        f" N={args.requests}: GET /dashboard median {page:.1f} ms (max {max(checked[0]):.1f}),"
        f" one update (/dashboard/live) median {live:.1f} ms (max {max(checked[1]):.1f}),"
        f" /api/status median {statistics.median(results['GET /api/status']):.1f} ms;"
        f" target < {TARGET_MS:.0f} ms each: {'met' if met else 'NOT met'}"
    )
    return 0 if met else 1


if __name__ == "__main__":
    raise SystemExit(main())

"""`study sweep`: sweep files, Dask execution, storage once, resume, and the same samples.

The fast tests run the sweep machinery with the scripted runner
(`tests/study/dryrun_faults.scripted`, no PyBullet); the slow ones run real
simulated participants in PyBullet: a 2 cells x 2 replicates x 4
participants x 1 set sweep through the CLI on a local cluster of 2
workers, the same sweep on a real ``dask scheduler`` with two ``dask
worker`` processes that the test starts on 127.0.0.1 (one of them killed
mid-sweep), and a cohort of the sweep against ``study dry-run`` of the
cohort's protocol file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from study.cli import app
from study.config.protocol import ProtocolFile
from study.errors import SweepError
from study.record.verify import sample_digest
from study.runtime import sweep as sw
from tests.study import dryrun_faults

ROOT = Path(__file__).resolve().parents[2]
PROTOCOL = ROOT / "protocols" / "ngsc_2020.toml"

SWEEP = f"""
name = "two-floors"
protocol = "{PROTOCOL}"
replicates = 2

[fixed]
"design.participants" = 4
"design.sets" = 1

[grid]
"controllers.fisher.eigen_floor_per_m" = [0.5, 1.0]
"""


#: one cell, one replicate: a single cohort of 4 participants x 1 set
ONE_COHORT = (
    SWEEP.replace("replicates = 2", "replicates = 1")
    .replace('"controllers.fisher.eigen_floor_per_m" = [0.5, 1.0]', '"design.sets" = [1]')
    .replace('"design.sets" = 1\n', "")
)


def write(tmp_path: Path, text: str = SWEEP, name: str = "sweep.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def completed_once(db: Path) -> tuple[int, int]:
    """(completed trials, distinct (participant, schedule index) among them) in ``db``."""
    with sqlite3.connect(db) as conn:
        rows = conn.execute(
            "SELECT participant_id, schedule_index FROM trials WHERE status = 'completed'"
        ).fetchall()
    return len(rows), len(set(rows))


def scheduled(db: Path) -> int:
    with sqlite3.connect(db) as conn:
        return int(
            conn.execute(
                "SELECT COUNT(DISTINCT participant_id || '-' || schedule_index) FROM trials"
            ).fetchone()[0]
        )


def sample_hash(db: Path) -> tuple[str, int]:
    """The digest of the completed trials' samples (`study.record.verify.sample_digest`)."""
    return sample_digest(db)


def completed_samples(db: Path) -> tuple[str, int]:
    """Like `sample_hash`, without the attempt numbers: the completed trials' samples by
    participant and schedule index (a trial run again after its worker died is attempt 2)."""
    import hashlib

    from study.record.schema import SAMPLE_COLUMN_NAMES

    columns = [c for c in SAMPLE_COLUMN_NAMES if c not in ("trial_id", "loop_period_s")]
    h, n = hashlib.sha256(), 0
    with sqlite3.connect(db) as conn:
        for row in conn.execute(
            f"SELECT p.code, t.schedule_index, {', '.join('s.' + c for c in columns)}"
            " FROM samples s JOIN trials t ON t.id = s.trial_id"
            " JOIN participants p ON p.id = t.participant_id WHERE t.status = 'completed'"
            " ORDER BY p.code, t.schedule_index, s.step"
        ):
            h.update(repr(tuple(row)).encode())
            n += 1
    return h.hexdigest(), n


def answers(db: Path) -> list[tuple[object, ...]]:
    """Every questionnaire answer in ``db`` with its items, by participant and occasion,
    its trial named by schedule index (ids differ between databases)."""
    with sqlite3.connect(db) as conn:
        rows = conn.execute(
            "SELECT p.code, r.instrument, r.occasion, r.after, r.set_index, r.block_index,"
            " r.schedule_index, t.schedule_index, t.status, r.method, r.method_label, r.kind,"
            " r.scale, r.score, r.source, r.protocol_hash,"
            " (SELECT group_concat(i.item || '=' || i.value || '/' || ifnull(i.method, ''), ' ')"
            "  FROM (SELECT * FROM response_items WHERE response_id = r.id ORDER BY item) i)"
            " FROM responses r JOIN participants p ON p.id = r.participant_id"
            " LEFT JOIN trials t ON t.id = r.trial_id ORDER BY p.code, r.instrument, r.occasion"
        ).fetchall()
    return [tuple(r) for r in rows]


def answers_due(db: Path, pf: ProtocolFile) -> dict[str, int]:
    """Per participant, the questionnaires due and not answered in ``db``."""
    from study.record import database as storage
    from study.runtime import questionnaires

    engine = storage.open_engine(str(db))
    try:
        codes = [c for (c,) in sqlite3.connect(db).execute("SELECT code FROM participants")]
        return {c: len(questionnaires.due(engine, pf, c)) for c in codes}
    finally:
        engine.dispose()


# --------------------------------------------------------------------------- sweep files


def test_plan_cells_cohorts_and_seeds(tmp_path: Path) -> None:
    plan = sw.load_sweep(write(tmp_path))
    assert plan.name == "two-floors"
    assert [c.id for c in plan.cells] == ["c00", "c01"]
    assert [c.settings for c in plan.cells] == [
        {"controllers.fisher.eigen_floor_per_m": 0.5},
        {"controllers.fisher.eigen_floor_per_m": 1.0},
    ]
    seeds = [[co.seed for co in c.cohorts] for c in plan.cells]
    assert seeds == [[2020, 2021], [2020, 2021]]
    cohort = plan.cells[1].cohorts[1]
    p = cohort.protocol.protocol
    assert p.design.participants == 4 and p.design.sets == 1
    assert p.controllers.fisher.eigen_floor_per_m == 1.0
    assert cohort.rel_dir == "cells/c01/r01"
    hashes = {co.protocol.hash for _, co in plan.cohorts}
    assert len(hashes) == 4


def test_nested_tables_and_two_fields(tmp_path: Path) -> None:
    text = f"""
protocol = "{PROTOCOL}"
[grid.controllers.natural_gradient]
speed_law = ["metric", "attenuate"]
[grid.design]
participants = [4, 8]
"""
    plan = sw.load_sweep(write(tmp_path, text, "laws.toml"))
    assert plan.name == "laws" and plan.replicates == 1
    assert len(plan.cells) == 4
    assert plan.cells[3].settings == {
        "controllers.natural_gradient.speed_law": "attenuate",
        "design.participants": 8,
    }
    assert plan.cells[3].cohorts[0].participants == 8
    manifest = plan.manifest()
    assert manifest["grid"]["design.participants"] == [4, 8]
    assert manifest["cells"][3]["cohorts"][0]["db"] == "cells/c03/r00/study.db"


BAD_SWEEPS = [
    ('[grid]\n"controllers.fisher.bogus" = [1, 2]\n', "bogus"),
    ('[grid]\n"controllers.fisher.eigen_floor_per_m" = [-1.0, 1.0]\n', "eigen_floor_per_m"),
    ('[grid]\n"design.participants" = [0]\n', "participants"),
    ("[grid]\n", "grid is empty"),
    ("replicates = 2\n", "grid is empty"),
    ('[grid]\n"design.sets" = []\n', "non-empty list"),
    ('[grid]\n"design.sets" = 2\n', "non-empty list"),
    ('[grid]\n"design.sets" = [1, 1]\n', "repeats"),
    ('[fixed]\n"design.sets" = 1\n[grid]\n"design.sets" = [1, 2]\n', "both"),
    ('replicates = 0\n[grid]\n"design.sets" = [1]\n', "replicates"),
    ('replicates = "two"\n[grid]\n"design.sets" = [1]\n', "replicates"),
    ('speed = 3\n[grid]\n"design.sets" = [1]\n', "unknown key 'speed'"),
    ('[grid]\n"seed.x" = [1]\n', "not a table"),
    ('[grid]\n"design..sets" = [1]\n', "dotted"),
    ('protocol = "missing.toml"\n[grid]\n"design.sets" = [1]\n', "base protocol"),
    ("[grid\n", "TOML syntax"),
]


@pytest.mark.parametrize(("text", "needle"), BAD_SWEEPS)
def test_bad_sweep_files_are_one_line(tmp_path: Path, text: str, needle: str) -> None:
    if "protocol =" not in text and "[grid\n" not in text:
        text = f'protocol = "{PROTOCOL}"\n' + text
    path = write(tmp_path, text)
    with pytest.raises(SweepError) as info:
        sw.load_sweep(path)
    assert needle in str(info.value)
    assert "\n" not in str(info.value)
    out = tmp_path / "out"
    result = CliRunner().invoke(app, ["sweep", str(path), "--out", str(out)])
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0]
    assert not out.exists()


def test_missing_sweep_file(tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["sweep", str(tmp_path / "nope.toml"), "--out", "x"])
    assert result.exit_code == 2 and "no such sweep file" in result.output


def test_unreachable_scheduler_is_one_line_and_writes_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(sw, "CONNECT_TIMEOUT_S", 2.0)
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "out"
    result = CliRunner().invoke(
        app,
        [
            "sweep",
            str(write(tmp_path)),
            "--out",
            str(out),
            "--scheduler",
            f"tcp://127.0.0.1:{port}",
        ],
    )
    assert result.exit_code == 1, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "cannot reach the Dask scheduler" in lines[0], result.output
    assert not out.exists()


def test_another_sweep_in_the_folder_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "manifest.json").write_text(json.dumps({"format": 1, "name": "other", "grid": {}}))
    plan = sw.load_sweep(write(tmp_path))
    with pytest.raises(SweepError, match="holds another sweep"):
        sw.run_sweep(plan, out, workers=1, runner_factory=dryrun_faults.scripted)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x.txt").write_text("x")
    with pytest.raises(SweepError, match="not empty"):
        sw.run_sweep(plan, tmp_path / "full", workers=1, runner_factory=dryrun_faults.scripted)


# --------------------------------------------------------------------------- on a local cluster


@pytest.mark.parametrize("worker_writes", [True, False], ids=["workers-write", "client-writes"])
def test_scripted_sweep_stores_every_trial_once_and_resumes(
    tmp_path: Path, worker_writes: bool
) -> None:
    plan = sw.load_sweep(write(tmp_path))
    out = tmp_path / "out"
    stored: list[tuple[str, str]] = []

    def stop_after_three(rel: str, code: str) -> None:
        stored.append((rel, code))
        if len(stored) == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sw.run_sweep(
            plan,
            out,
            workers=2,
            runner_factory=dryrun_faults.scripted,
            on_stored=stop_after_three,
            worker_writes=worker_writes,
        )
    manifest = json.loads((out / "manifest.json").read_text())
    assert [c["id"] for c in manifest["cells"]] == ["c00", "c01"]
    assert not all(co["complete"] for c in manifest["cells"] for co in c["cohorts"])
    first = {rel for rel, _ in stored}
    not_done = _not_done(out, plan)
    result = sw.run_sweep(
        plan, out, workers=2, runner_factory=dryrun_faults.scripted, worker_writes=worker_writes
    )
    assert result.resumed and result.complete and not result.errors
    # a task for every participant not done, and for no other: not for the three stored
    assert result.tasks == not_done
    if worker_writes:
        # nor for those whose worker had written every trial before the interruption
        # without their result reaching the sweep's process (how many depends on timing)
        assert not_done <= 16 - 3
        assert result.written_by_workers == result.trials_stored > 0
    else:
        assert not_done == 16 - 3  # only what reached the sweep's process is stored
        assert result.written_by_workers == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert all(co["complete"] for c in manifest["cells"] for co in c["cohorts"])
    for _cell, cohort in plan.cohorts:
        db = out / cohort.rel_dir / "study.db"
        n, distinct = completed_once(db)
        assert n == distinct == scheduled(db) == 4 * 20, (cohort.rel_dir, n, distinct)
        assert (out / cohort.rel_dir / "protocol.toml").read_text() == cohort.protocol.toml_text
        # the simulated participants' questionnaire answers reach the cohort's database too:
        # nothing is left due, and each answer about a trial names its completed attempt
        stored_answers = answers(db)
        assert stored_answers and all(n == 0 for n in answers_due(db, cohort.protocol).values())
        assert all(a[7] == a[6] and a[8] == "completed" for a in stored_answers if a[6] is not None)
        assert len({(a[0], a[1], a[2]) for a in stored_answers}) == len(stored_answers)
        # the study records its protocol file where it is, not under the working directory
        with sqlite3.connect(db) as conn:
            (source,) = conn.execute("SELECT source_path FROM protocols").fetchone()
        assert source == str((out / cohort.rel_dir / "protocol.toml").resolve())
    assert first
    again = sw.run_sweep(plan, out, workers=1, runner_factory=dryrun_faults.scripted)
    assert again.tasks == 0 and again.trials_stored == 0 and again.complete


def _not_done(out: Path, plan: sw.SweepPlan) -> int:
    """How many participants of ``plan``'s cohorts in ``out`` are not done (`sw.cohort_state`)."""
    from study.record import database as storage

    n = 0
    for _cell, cohort in plan.cohorts:
        engine = storage.open_engine(str(out / cohort.rel_dir / "study.db"))
        try:
            n += sum(left > 0 for left in sw.cohort_state(engine, cohort.protocol).values())
        finally:
            engine.dispose()
    return n


def test_a_result_delivered_twice_is_stored_once(tmp_path: Path) -> None:
    from study.record import database as storage
    from study.runtime.session import init_study

    plan = sw.load_sweep(write(tmp_path))
    cohort = plan.cells[0].cohorts[0]
    result = sw.simulate_participant(
        cohort.protocol.toml_text, cohort.protocol.source_path, "S02", dryrun_faults.scripted
    )
    assert result.error is None and len(result.attempts) == 20
    assert result.responses
    db = tmp_path / "cohort.db"
    init_study(str(db), cohort.protocol, allow_unbalanced=True, simulated=True)
    engine = storage.open_engine(str(db))
    pf = cohort.protocol
    try:
        # the trials stored without the answers (a sweep stopped in between): not done
        without = dataclasses.replace(result, responses=[])
        assert sw.store_participant(engine, without) == 20
        assert sw.cohort_state(engine)["S02"] == 0
        assert sw.cohort_state(engine, pf)["S02"] == len(result.responses) > 0
        # the task run again stores only the answers, and a third delivery nothing
        assert sw.store_participant(engine, result) == 0
        assert sw.cohort_state(engine, pf)["S02"] == 0
        # one participant's state alone, as the sweep reads it after each result
        assert sw.cohort_state(engine, pf, ["S02"]) == {"S02": 0}
        assert sw.cohort_state(engine, pf, ["S01", "S09"]) == {
            "S01": sw.cohort_state(engine, pf)["S01"]
        }
        assert sw.store_responses(engine, result) == 0
        assert sw.cohort_state(engine)["S01"] == 20
    finally:
        engine.dispose()
    assert completed_once(db) == (20, 20)
    # the worker's answers, as its own database had them
    assert len(answers(db)) == len(result.responses)
    assert {a[13] for a in answers(db)} == {r["score"] for r in result.responses}
    from study.record.verify import verify_database

    report = verify_database(storage.resolve_url(str(db)))
    assert report.ok, report


def _cohort_db(tmp_path: Path) -> tuple[sw.SweepPlan, sw.CohortPlan, Path, Path]:
    """A sweep's first cohort with its database made, as `run_sweep` makes it."""
    from study.runtime.session import init_study

    plan = sw.load_sweep(write(tmp_path))
    cohort = plan.cells[0].cohorts[0]
    out = tmp_path / "out"
    db = out / cohort.rel_dir / "study.db"
    db.parent.mkdir(parents=True)
    init_study(str(db), cohort.protocol, allow_unbalanced=True, simulated=True)
    return plan, cohort, out, db


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_a_worker_on_this_machine_writes_into_the_cohort_itself(tmp_path: Path) -> None:
    from study.record import database as storage

    _plan, cohort, out, db = _cohort_db(tmp_path)
    pf = cohort.protocol
    local = sw.local_write(out, cohort.rel_dir, sw.write_token(out))
    assert local.here() and local.client_alive()
    result = sw.simulate_participant(
        pf.toml_text, pf.source_path, "S02", dryrun_faults.scripted, local
    )
    assert result.error is None and result.written == 20
    assert result.attempts == [] and result.responses == []  # nothing to carry back
    assert completed_once(db) == (20, 20)
    engine = storage.open_engine(str(db))
    try:
        assert sw.cohort_state(engine, pf)["S02"] == 0  # its answers are stored too
        assert sw.cohort_state(engine, pf)["S01"] > 0
    finally:
        engine.dispose()
    assert answers(db)
    # run again: nothing left to run, nothing written twice
    again = sw.simulate_participant(
        pf.toml_text, pf.source_path, "S02", dryrun_faults.scripted, local
    )
    assert again.error is None and again.written == 0
    assert completed_once(db) == (20, 20)


def test_a_worker_that_does_not_see_the_folder_returns_its_results(tmp_path: Path) -> None:
    _plan, cohort, out, db = _cohort_db(tmp_path)
    pf = cohort.protocol
    local = sw.local_write(out, cohort.rel_dir, sw.write_token(out))
    for elsewhere in (
        dataclasses.replace(local, token="another sweep's token"),
        dataclasses.replace(local, host=local.host + "-elsewhere"),
        dataclasses.replace(local, token_path=str(tmp_path / "not-here" / sw.TOKEN_FILE)),
    ):
        assert not elsewhere.here()
        result = sw.simulate_participant(
            pf.toml_text, pf.source_path, "S03", dryrun_faults.scripted, elsewhere
        )
        assert result.written is None and len(result.attempts) == 20 and result.responses
        assert completed_once(db) == (0, 0)  # the cohort's database is untouched


def test_a_worker_starts_no_trial_once_the_sweep_process_is_gone(tmp_path: Path) -> None:
    _plan, cohort, out, db = _cohort_db(tmp_path)
    pf = cohort.protocol
    local = sw.local_write(out, cohort.rel_dir, sw.write_token(out))
    orphaned = dataclasses.replace(local, client_pid=_dead_pid())
    assert orphaned.here() and not orphaned.client_alive()
    # a live pid that is another process than the one that made it (the pid reused)
    reused = dataclasses.replace(local, client_start="1")
    assert not reused.client_alive()
    result = sw.simulate_participant(
        pf.toml_text, pf.source_path, "S03", dryrun_faults.scripted, orphaned
    )
    assert result.written == 0 and result.error is not None and "is gone" in result.error
    with sqlite3.connect(db) as conn:
        states = conn.execute("SELECT DISTINCT status FROM trials").fetchall()
    assert states == [("planned",)]  # no attempt marked running, none completed


def test_a_worker_killed_mid_trial_while_writing_itself(tmp_path: Path) -> None:
    """S02's worker process dies by SIGKILL in trial 5 (`dryrun_faults.dies_once`): Dask runs
    the task again on the restarted worker, which stores the attempt left running as aborted
    ("process died") and runs the trial again."""
    from study.record.verify import verify_database

    text = ONE_COHORT
    plan = sw.load_sweep(write(tmp_path, text))
    out = tmp_path / "out"
    result = sw.run_sweep(plan, out, workers=2, runner_factory=dryrun_faults.dies_once)
    assert result.complete and not result.errors, result.errors
    assert result.written_by_workers == result.trials_stored == 80
    db = out / plan.cells[0].cohorts[0].rel_dir / "study.db"
    assert completed_once(db) == (80, 80)
    with sqlite3.connect(db) as conn:
        aborted = conn.execute(
            "SELECT p.code, t.schedule_index, t.reason FROM trials t"
            " JOIN participants p ON p.id = t.participant_id WHERE t.status = 'aborted'"
        ).fetchall()
    assert [(c, i) for c, i, _r in aborted] == [("S02", dryrun_faults.DIES_AT[0])]
    assert "process died" in aborted[0][2]
    assert verify_database(str(db)).ok


@pytest.mark.parametrize("workers", [1, 2])
def test_a_participant_whose_worker_keeps_dying_is_reported_and_its_trials_counted(
    tmp_path: Path, workers: int
) -> None:
    """S01's worker dies in every attempt at trial 3 (`dryrun_faults.dies_every_time`): after
    Dask's allowed failures its task is reported as failed; the other participants complete,
    and the trials S01's tries wrote (1 and 2) count as stored, not lost.

    Dask counts a death against every task the dead worker held. With all four tasks given
    at once, the participant waiting behind S01 on its worker was reported failed with it
    (3 runs in 8 with one worker; once in CI with two): `as_threads_free` gives a
    worker only the task it runs."""
    text = ONE_COHORT
    plan = sw.load_sweep(write(tmp_path, text))
    out = tmp_path / "out"
    result = sw.run_sweep(plan, out, workers=workers, runner_factory=dryrun_faults.dies_every_time)
    assert list(result.errors) == ["c00/r00 S01"] and not result.complete
    db = out / plan.cells[0].cohorts[0].rel_dir / "study.db"
    with sqlite3.connect(db) as conn:
        done = dict(
            conn.execute(
                "SELECT p.code, COUNT(*) FROM trials t JOIN participants p"
                " ON p.id = t.participant_id WHERE t.status = 'completed' GROUP BY p.code"
            ).fetchall()
        )
        running = conn.execute("SELECT COUNT(*) FROM trials WHERE status = 'running'")
        left_running = running.fetchone()[0]
    # schedule indices count from 1: trials 1 and 2 completed, each try died in trial 3
    assert done == {"S01": dryrun_faults.DIES_ALWAYS_AT - 1, "S02": 20, "S03": 20, "S04": 20}
    assert result.trials_stored == result.written_by_workers == sum(done.values())
    assert left_running <= 1  # the last try's attempt, stored as aborted on resume
    assert result.cohorts[0].done == 3


def test_tasks_are_given_only_to_free_threads_and_to_a_worker_that_joins() -> None:
    """`as_threads_free` on a real local cluster of one worker, which a second joins once the
    first task is given: the second task waits for the second worker's thread (not behind
    the first task), starts while the first still runs, and the third waits for a thread
    to be free again, and is given before the second's result is handed out."""
    from distributed import Client, LocalCluster, get_worker

    def task(seconds: float) -> tuple[str, float, float]:
        start = time.time()
        time.sleep(seconds)
        return get_worker().address, start, time.time()

    with (
        LocalCluster(
            n_workers=1,
            threads_per_worker=1,
            host="127.0.0.1",
            dashboard_address="127.0.0.1:0",
            silence_logs=50,
        ) as cluster,
        Client(cluster) as client,
    ):
        given: list[tuple[str, int, int]] = []  # (item, threads, tasks on the cluster)
        futures: list = []
        ended: list[str] = []
        given_at: dict[str, float] = {}
        handed_out_at: dict[str, float] = {}

        def submit(item: tuple[str, float]) -> object:
            name, seconds = item
            threads = sum(client.nthreads().values())
            given.append((name, threads, sum(not f.done() for f in futures)))
            given_at[name] = time.monotonic()
            future = client.submit(task, seconds, key=f"as-threads-free-{name}", pure=False)
            futures.append(future)
            if name == "a":
                cluster.scale(2)  # does not wait for the worker
            return future

        results = {}
        items = [("a", 8.0), ("b", 0.5), ("c", 0.5)]
        for future, (name, _s) in sw.as_threads_free(client, items, submit):
            handed_out_at[name] = time.monotonic()
            results[name] = future.result()
            ended.append(name)
    assert [g[0] for g in given] == ["a", "b", "c"]
    assert all(on_cluster < threads for _n, threads, on_cluster in given)
    assert given[1][1] == 2  # b was given once the second worker was there
    (wa, _sa, ea), (wb, sb, _eb) = results["a"], results["b"]
    assert wb != wa and sb < ea  # b ran beside a, on the worker that joined
    assert ended[0] == "b"
    assert given_at["c"] <= handed_out_at["b"]  # b's thread did not wait for b's handling


# --------------------------------------------------------------------------- real trials


@pytest.fixture(scope="module")
def real_sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The 2 x 2 x 4 x 1 sweep through the CLI on a local cluster of 2 workers."""
    tmp = tmp_path_factory.mktemp("sweep")
    out = tmp / "out"
    result = CliRunner().invoke(
        app, ["sweep", str(write(tmp)), "--out", str(out), "--workers", "2", "--no-report"]
    )
    assert result.exit_code == 0, result.output
    assert "4 of 4 cohorts complete" in result.output
    return out


@pytest.mark.slow
def test_real_sweep_through_the_cli(real_sweep: Path) -> None:
    manifest = json.loads((real_sweep / "manifest.json").read_text())
    cohorts = [co for c in manifest["cells"] for co in c["cohorts"]]
    assert len(cohorts) == 4 and all(co["complete"] for co in cohorts)
    for co in cohorts:
        db = real_sweep / co["db"]
        n, distinct = completed_once(db)
        assert n == distinct == 80
        with sqlite3.connect(db) as conn:
            runners = conn.execute("SELECT DISTINCT runner FROM trials").fetchall()
            hosts = conn.execute("SELECT COUNT(*) FROM trials WHERE pid IS NULL").fetchone()
        assert runners == [("simulated",)] and hosts == (0,)
    # the cells differ (another eigenvalue floor), the replicates too (another seed)
    hashes = {sample_hash(real_sweep / co["db"])[0] for co in cohorts}
    assert len(hashes) == 4


@pytest.mark.slow
def test_a_sweep_cohort_is_the_dry_run_of_its_protocol(real_sweep: Path, tmp_path: Path) -> None:
    from study.config.protocol import load_protocol
    from study.runtime.dryrun import dry_run

    cohort = real_sweep / "cells" / "c01" / "r01"
    result = dry_run(
        load_protocol(cohort / "protocol.toml"),
        tmp_path / "dry",
        workers=2,
        analyze=False,
        echo=lambda _m: None,
    )
    assert result.completed == result.scheduled == 80
    ours, n = sample_hash(cohort / "study.db")
    theirs, m = sample_hash(tmp_path / "dry" / "study.db")
    assert n == m > 10_000
    assert ours == theirs
    # and the same questionnaire answers, item for item
    ours_answers, their_answers = (
        answers(cohort / "study.db"),
        answers(tmp_path / "dry" / "study.db"),
    )
    assert len(ours_answers) > 4
    assert ours_answers == their_answers


def _start(cmd: list[str], log: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        cmd, stdout=log.open("wb"), stderr=subprocess.STDOUT, env=env, start_new_session=True
    )


def _stop(procs: list[subprocess.Popen[bytes]]) -> None:
    for p in procs:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)


@pytest.mark.slow
@pytest.mark.parametrize("worker_writes", [True, False], ids=["workers-write", "client-writes"])
def test_real_scheduler_two_workers_one_killed(
    tmp_path: Path, real_sweep: Path, worker_writes: bool
) -> None:
    dask = Path(sys.executable).parent / "dask"
    info = tmp_path / "scheduler.json"
    procs = [
        _start(
            [
                str(dask), "scheduler", "--host", "127.0.0.1", "--port", "0",
                "--no-dashboard", "--scheduler-file", str(info),
            ],
            tmp_path / "scheduler.log",
        )
    ]  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while not info.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        address = json.loads(info.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        for i in range(2):
            procs.append(
                _start(
                    [
                        str(dask), "worker", "--scheduler-file", str(info), "--nthreads", "1",
                        "--no-nanny", "--no-dashboard", "--host", "127.0.0.1", "--name", f"w{i}",
                    ],
                    tmp_path / f"worker{i}.log",
                )
            )  # fmt: skip
        from distributed import Client

        with Client(address, timeout=30) as client:
            client.wait_for_workers(2, timeout=60)
        plan = sw.load_sweep(write(tmp_path))
        killed: list[int] = []

        def kill_one(_rel: str, _code: str) -> None:
            if not killed:  # mid-sweep: after the first participant is stored
                victim = procs[1]
                os.killpg(victim.pid, signal.SIGKILL)
                killed.append(victim.pid)

        out = tmp_path / "out"
        result = sw.run_sweep(
            plan,
            out,
            scheduler=address,
            on_stored=kill_one,
            echo=print,
            worker_writes=worker_writes,
        )
        assert killed and procs[1].wait(timeout=10) == -signal.SIGKILL
        assert result.complete and not result.errors, result.errors
        # workers started here, on 127.0.0.1, see this folder: they write themselves
        assert result.written_by_workers == (result.trials_stored if worker_writes else 0)
        for _cell, cohort in plan.cohorts:
            db = out / cohort.rel_dir / "study.db"
            n, distinct = completed_once(db)
            assert n == distinct == 80
            # the same samples as the local cluster's sweep (where a worker here died
            # mid-trial, that trial was run again as attempt 2, with the same samples)
            theirs = real_sweep / cohort.rel_dir / "study.db"
            assert completed_samples(db) == completed_samples(theirs)
            if not worker_writes:  # a returned result is the whole participant, run again
                assert sample_hash(db) == sample_hash(theirs)
    finally:
        _stop(procs)


def assert_every_trial_once(db: Path) -> None:
    """Each of the cohort's 80 scheduled trials completed once, and none left running."""
    n, distinct = completed_once(db)
    assert n == distinct == scheduled(db) == 80
    with sqlite3.connect(db) as conn:
        running = conn.execute("SELECT COUNT(*) FROM trials WHERE status = 'running'")
        assert running.fetchone() == (0,)


def killed_sweep(tmp_path: Path, *args: str) -> tuple[Path, Path, int]:
    """Run `sweep_killed.py` on the test sweep with ``args`` until it dies by SIGKILL:
    (sweep file, its folder, the dead process's pid)."""
    sweep_file = write(tmp_path)
    out = tmp_path / "out"
    script = Path(__file__).with_name("sweep_killed.py")
    proc = subprocess.Popen(
        [sys.executable, str(script), str(sweep_file), str(out), *args],
        cwd=ROOT,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        assert proc.wait(timeout=300) == -signal.SIGKILL
    finally:  # its cluster's processes, if any is left
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    return sweep_file, out, proc.pid


def test_a_sweep_killed_mid_write_resumes_with_every_trial_once(tmp_path: Path) -> None:
    """SIGKILL of the sweep's process after an attempt was marked running, before its write."""
    sweep_file, out, pid = killed_sweep(tmp_path, "30")
    dbs = [out / co.rel_dir / "study.db" for _, co in sw.load_sweep(sweep_file).cohorts]
    left = {}
    for db in dbs:  # the 30th write: the attempt it was to write stays running
        with sqlite3.connect(db) as conn:
            rows = conn.execute("SELECT pid FROM trials WHERE status = 'running'").fetchall()
        if rows:
            left[db] = rows
    assert list(left.values()) == [[(pid,)]]
    (hit,) = left
    plan = sw.load_sweep(sweep_file)
    result = sw.run_sweep(
        plan, out, workers=2, runner_factory=dryrun_faults.scripted, worker_writes=False
    )
    assert result.resumed and result.complete and not result.errors
    for db in dbs:
        assert_every_trial_once(db)
    for db in dbs:
        with sqlite3.connect(db) as conn:
            reasons = conn.execute("SELECT reason FROM trials WHERE status = 'aborted'").fetchall()
        assert len(reasons) == (1 if db == hit else 0)
    with sqlite3.connect(hit) as conn:
        (reason,) = conn.execute("SELECT reason FROM trials WHERE status = 'aborted'").fetchone()
    assert "process died" in reason
    from study.record.verify import verify_database

    for db in dbs:
        assert verify_database(str(db)).ok


def test_a_sweep_killed_while_its_workers_write_resumes_with_every_trial_once(
    tmp_path: Path,
) -> None:
    """SIGKILL of the sweep's process while the workers on this machine are mid-trial
    (`sweep_killed.py ... workers`): the resumed sweep completes every trial once."""
    from study.record.verify import verify_database

    sweep_file, out, _pid = killed_sweep(tmp_path, "2", "workers")
    plan = sw.load_sweep(sweep_file)
    dbs = [out / co.rel_dir / "study.db" for _, co in plan.cohorts]
    before = sum(completed_once(db)[0] for db in dbs)
    assert 2 * 20 <= before < 16 * 20  # the two stored, perhaps more, not all
    result = sw.run_sweep(plan, out, workers=2, runner_factory=dryrun_faults.scripted)
    assert result.resumed and result.complete and not result.errors, result.errors
    assert result.trials_stored == 16 * 20 - before
    for db in dbs:
        assert_every_trial_once(db)
        with sqlite3.connect(db) as conn:
            reasons = conn.execute("SELECT reason FROM trials WHERE status = 'aborted'")
            assert all("process died" in r for (r,) in reasons)
        assert verify_database(str(db)).ok


@pytest.mark.slow
def test_ctrl_c_at_a_terminal_stops_the_sweep_cleanly_and_says_how_to_resume(
    tmp_path: Path,
) -> None:
    """SIGINT to the whole process group, as a terminal's Ctrl-C sends it: the workers ignore
    it (no traceback of theirs), the sweep exits 130 with the command that resumes it, no
    process is left, and that command completes the sweep with every trial once."""
    import shlex

    text = ONE_COHORT
    sweep_file = write(tmp_path, text)
    out = tmp_path / "out"
    study = Path(sys.executable).parent / "study"
    cmd = [str(study), "sweep", str(sweep_file), "--out", str(out), "--workers", "2", "--no-report"]
    proc = subprocess.Popen(
        cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    db = out / "cells" / "c00" / "r00" / "study.db"
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and proc.poll() is None:
            if db.exists():
                with contextlib.suppress(sqlite3.OperationalError):
                    if completed_once(db)[0] >= 20:
                        break
            time.sleep(0.2)
        assert proc.poll() is None, "the sweep ended before it could be interrupted"
        os.killpg(proc.pid, signal.SIGINT)
        output, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, output
    assert "Traceback" not in output, output
    # nothing of its process group is left (an exited child may be a zombie for a moment,
    # until the init process reaps it)
    deadline = time.monotonic() + 20
    while True:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        assert time.monotonic() < deadline, "a process of the interrupted sweep is still running"
        time.sleep(0.2)
    (hint,) = [line for line in output.splitlines() if "resume with" in line]
    resume = shlex.split(hint.split("`")[1])
    assert resume[:3] == ["study", "sweep", str(sweep_file)]
    again = subprocess.run([str(study), *resume[1:]], capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "1 of 1 cohorts complete" in again.stdout
    n, distinct = completed_once(db)
    assert n == distinct == scheduled(db) == 80

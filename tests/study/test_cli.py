"""Every `study` command through typer's CliRunner: exit codes and output."""

from __future__ import annotations

import csv
import sqlite3

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from study import errors
from study.cli import app
from study.config.protocol import load_protocol
from study.design.schedule import build_schedule
from study.runtime import registry as runner_module
from study.runtime.scripted import ScriptedRunner
from tests.study.conftest import PAPER_PROTOCOL, mutate

PAPER = load_protocol(PAPER_PROTOCOL)

cli = CliRunner()


@pytest.fixture(autouse=True)
def station(monkeypatch):
    """A station with a display of unknown size (tests that need another patch it again)."""
    from study.sim import display

    monkeypatch.setattr(display, "require_display", lambda: None)
    monkeypatch.setattr(display, "screen_size_px", lambda: None)
    return display


COMMANDS = [
    "init",
    "schedule",
    "run",
    "status",
    "export",
    "analyze",
    "dry-run",
    "devices",
    "train-policy",
    "policy-figures",
]


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_help_with_an_example(command) -> None:
    result = cli.invoke(app, [command, "--help"])
    assert result.exit_code == 0
    assert "Example: study" in result.output


def test_top_level_help_lists_the_commands() -> None:
    result = cli.invoke(app, ["--help"])
    assert result.exit_code == 0
    for command in COMMANDS:
        assert command in result.output


def test_schedule_prints_a_table_and_writes_the_csv(tmp_path, paper) -> None:
    out = tmp_path / "schedule.csv"
    result = cli.invoke(app, ["schedule", "--protocol", str(PAPER_PROTOCOL), "--csv", str(out)])
    assert result.exit_code == 0, result.output
    assert f"hash {paper.short_hash}" in result.stdout
    assert "P16" in result.stdout and "set 3 methods" in result.stdout
    assert "balance: 30 of 30 checks hold" in result.stdout
    assert out.read_text() == build_schedule(paper.protocol).to_csv()
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 16 * 52 and rows[0]["participant"] == "P01"


def test_schedule_of_one_participant(tmp_path) -> None:
    result = cli.invoke(
        app,
        [
            "schedule",
            "--protocol",
            str(PAPER_PROTOCOL),
            "--csv",
            str(tmp_path / "s.csv"),
            "--participant",
            "P03",
        ],
    )
    assert result.exit_code == 0
    assert "practice" in result.stdout and "Mode A" in result.stdout


def test_schedule_refuses_an_unbalanced_count_unless_allowed(tmp_path) -> None:
    args = [
        "schedule",
        "--protocol",
        str(PAPER_PROTOCOL),
        "--csv",
        str(tmp_path / "s.csv"),
        "--participants",
        "10",
    ]
    result = cli.invoke(app, args)
    assert result.exit_code == 2
    assert "10 participants cannot be balanced" in result.stderr
    assert "nearest balanced counts: 8 or 12" in result.stderr
    result = cli.invoke(app, [*args, "--allow-unbalanced"])
    assert result.exit_code == 0
    assert "warning: 10 participants cannot be balanced" in result.stdout
    assert "NOT" in result.stdout


def test_init_creates_the_study_once(tmp_path) -> None:
    db = tmp_path / "study.db"
    args = ["init", "--protocol", str(PAPER_PROTOCOL), "--db", str(db)]
    result = cli.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "16 participants, 832 planned trials" in result.stdout
    with sqlite3.connect(db) as conn:
        assert conn.execute("SELECT COUNT(*) FROM trials WHERE status = 'planned'").fetchone() == (
            832,
        )
    again = cli.invoke(app, args)
    assert again.exit_code == 1
    assert "is not empty" in again.stderr


def test_init_reads_study_db_from_the_environment(tmp_path) -> None:
    db = tmp_path / "env.db"
    result = cli.invoke(
        app, ["init", "--protocol", str(PAPER_PROTOCOL)], env={"STUDY_DB": f"sqlite:///{db}"}
    )
    assert result.exit_code == 0, result.output
    assert db.exists()


def test_init_simulated_participants(tmp_path) -> None:
    db = tmp_path / "dry.db"
    result = cli.invoke(
        app, ["init", "--protocol", str(PAPER_PROTOCOL), "--db", str(db), "--simulated"]
    )
    assert result.exit_code == 0
    assert "study run --participant S01" in result.stdout


def test_run_without_the_teleoperation_runner_says_so(study_db, monkeypatch) -> None:
    # An installation without the runner's module (study/runtime/teleop.py) must refuse,
    # not fake a run.
    monkeypatch.setitem(runner_module.RUNNERS, "pybullet", "study._absent_teleop:make_runner")
    db, _ = study_db
    result = cli.invoke(app, ["run", "--participant", "P01", "--db", str(db)])
    assert result.exit_code == 1
    assert "teleoperation runner is not installed yet" in result.stderr
    with sqlite3.connect(db) as conn:
        assert conn.execute("SELECT COUNT(*) FROM trials WHERE status != 'planned'").fetchone() == (
            0,
        )


def test_run_with_the_scripted_runner(study_db) -> None:
    db, _ = study_db
    args = ["run", "--participant", "P01", "--db", str(db), "--runner", "scripted"]
    args.append("--allow-scripted")  # synthetic input for a person's code (P01)
    result = cli.invoke(app, [*args, "--max-trials", "5"])
    assert result.exit_code == 0, result.output
    assert "scripted runner: synthetic trials" in result.stderr
    assert "[ 1/52] practice" in result.stdout and "completed (success)" in result.stdout
    assert "P01: 5 completed now, 47 remaining, next is trial 6" in result.stdout
    # the screen an experimenter (and maybe a participant) sees never names a method
    for method in ("DC", "NG", "LB", "OA"):
        assert f" {method} " not in result.stdout
    result = cli.invoke(app, args)
    assert result.exit_code == 0
    assert "P01: every scheduled trial is completed" in result.stdout


@pytest.mark.parametrize(
    ("participant", "code", "message"),
    [("Anna", 2, "never a name"), ("P99", 1, "no participant 'P99'")],
)
def test_run_refuses_bad_participants(study_db, participant, code, message) -> None:
    db, _ = study_db
    result = cli.invoke(
        app,
        [
            *("run", "--participant", participant, "--db", str(db)),
            *("--runner", "scripted", "--allow-scripted"),
        ],
    )
    assert result.exit_code == code
    assert message in result.stderr


def test_run_refuses_a_changed_protocol_unless_accepted(study_db) -> None:
    db, protocol = study_db
    protocol.write_text(
        mutate(protocol.read_text(), "trial_timeout_s = 60.0", "trial_timeout_s = 90.0")
    )
    args = [
        "run",
        "--participant",
        "P02",
        "--db",
        str(db),
        "--runner",
        "scripted",
        "--max-trials",
        "1",
        "--allow-scripted",
    ]
    result = cli.invoke(app, args)
    assert result.exit_code == 1
    assert "refusing to run under a changed protocol" in result.stderr
    result = cli.invoke(app, [*args, "--accept-protocol-change"])
    assert result.exit_code == 0, result.output


def test_run_aborted_trial_exits_1_and_ctrl_c_exits_130(study_db, monkeypatch) -> None:
    db, _ = study_db
    monkeypatch.setitem(
        runner_module.RUNNERS, "faulty", lambda: ScriptedRunner(faults={2: ("disconnect", 5)})
    )
    monkeypatch.setitem(
        runner_module.RUNNERS, "ctrlc", lambda: ScriptedRunner(faults={3: ("interrupt", 5)})
    )
    base = ["run", "--participant", "P01", "--db", str(db), "--allow-scripted", "--runner"]
    result = cli.invoke(app, [*base, "faulty"])
    assert result.exit_code == 1
    assert "stopped: trial 2 aborted: joystick disconnected" in result.stderr
    # the resume hint is the whole command that was run
    assert f"it runs again on resume: `study run --participant P01 --db {db}" in result.stderr
    assert "--allow-scripted --runner faulty`" in result.stderr
    result = cli.invoke(app, [*base, "ctrlc", "--max-trials", "9"])
    assert result.exit_code == 130
    assert "interrupted: the trial is stored as aborted" in result.stderr
    assert (
        f"resume with `study run --participant P01 --db {db} --max-trials 9 --allow-scripted"
        " --runner ctrlc`" in result.stderr
    )

    status = cli.invoke(app, ["status", "--db", str(db)])
    assert status.exit_code == 0, status.output
    assert "aborted attempts" in status.stdout
    assert "joystick disconnected (scripted)" in status.stdout
    assert "interrupted by the experimenter (Ctrl-C)" in status.stdout


def test_status_of_a_fresh_study(study_db) -> None:
    db, _ = study_db
    result = cli.invoke(app, ["status", "--db", str(db)])
    assert result.exit_code == 0
    assert "P01" in result.stdout and "0/48" in result.stdout and "0/4" in result.stdout
    assert "no aborted attempts" in result.stdout


def test_status_refuses_missing_and_other_version_databases(study_db, tmp_path) -> None:
    result = cli.invoke(app, ["status", "--db", str(tmp_path / "none.db")])
    assert result.exit_code == 1
    assert "no study database" in result.stderr
    db, _ = study_db
    with sqlite3.connect(db) as conn:
        conn.execute("UPDATE meta SET value = '999' WHERE key = 'schema_version'")
    result = cli.invoke(app, ["status", "--db", str(db)])
    assert result.exit_code == 1
    assert "has schema version 999" in result.stderr
    assert "Traceback" not in result.output


def test_export_writes_csv_and_parquet(study_db, tmp_path) -> None:
    db, _ = study_db
    cli.invoke(
        app,
        [
            "run",
            "--participant",
            "P01",
            "--db",
            str(db),
            "--runner",
            "scripted",
            "--max-trials",
            "3",
            "--allow-scripted",
        ],
    )
    out = tmp_path / "export"
    result = cli.invoke(app, ["export", "--db", str(db), "--out", str(out)])
    assert result.exit_code == 0, result.output
    with sqlite3.connect(db) as conn:
        n_samples = conn.execute("SELECT COUNT(*) FROM samples").fetchone()[0]
    assert n_samples > 0
    assert f"samples: {n_samples} rows" in result.stdout
    samples = pq.read_table(out / "samples.parquet")
    assert samples.num_rows == n_samples
    assert str(samples.schema.field("grasped").type) == "bool"
    trials = pq.read_table(out / "trials.parquet").to_pandas()
    assert (trials["status"] == "completed").sum() == 3
    with (out / "samples.csv").open() as f:
        assert sum(1 for _ in f) == n_samples + 1
    only_csv = cli.invoke(
        app, ["export", "--db", str(db), "--out", str(tmp_path / "c"), "--format", "csv"]
    )
    assert only_csv.exit_code == 0
    assert not (tmp_path / "c" / "samples.parquet").exists()
    bad = cli.invoke(
        app, ["export", "--db", str(db), "--out", str(tmp_path / "d"), "--format", "xlsx"]
    )
    assert bad.exit_code == 2


def test_run_refuses_an_unknown_device(study_db) -> None:
    db, _ = study_db
    result = cli.invoke(app, ["run", "--participant", "P01", "--db", str(db), "--device", "wheel"])
    assert result.exit_code == 2  # a choice of the option, listed in --help: a usage error
    assert "'wheel' is not one of 'joystick', 'keyboard', 'scripted'" in result.stderr


def test_run_window_size_reaches_the_runner_and_bad_sizes_are_refused(
    study_db, monkeypatch
) -> None:
    db, _ = study_db
    seen = {}

    def fake_load_runner(name, **options):
        seen.update(options, name=name)
        raise errors.RunnerNotInstalledError("stop here")

    monkeypatch.setattr(runner_module, "load_runner", fake_load_runner)
    args = ["run", "--participant", "P01", "--db", str(db), "--device", "keyboard"]
    result = cli.invoke(app, [*args, "--window", "1024x600"])
    assert result.exit_code == 1 and "stop here" in result.stderr
    notify, warn = seen.pop("notify"), seen.pop("warn")
    assert callable(notify) and callable(warn)
    assert seen == {
        "name": "pybullet",
        "window_px": (1024, 600),
        "device": "keyboard",
        "joystick": PAPER.protocol.joystick,  # so the runner's open() checks the device
        "window_title": "ngsc_2020",  # the study's name
        "log_path": db.parent / "study-pybullet.log",  # PyBullet's output, beside the database
    }
    for bad in ("1024", "10x600", "wide", "1024x-600"):
        result = cli.invoke(app, [*args, "--window", bad])
        assert result.exit_code == 2, (bad, result.output)
        assert "--window" in result.output and "WIDTHxHEIGHT" in result.output
        assert "Traceback" not in result.output


def test_the_runner_opens_its_window_at_the_size_asked_for(tmp_path) -> None:
    from study.runtime.teleop import make_runner

    log = tmp_path / "study-pybullet.log"
    runner = make_runner(device="scripted", window_px=(800, 500), window_title="s1", log_path=log)
    runner.open()
    try:
        assert runner.scene is not None
        config = runner.scene.config
        assert (config.window_width_px, config.window_height_px) == (800, 500)
        assert (config.window_title, config.log_path) == ("s1", log)
    finally:
        runner.close()


def test_pybullet_log_path_is_beside_a_sqlite_database(tmp_path) -> None:
    from study.cli.session import pybullet_log_path

    assert pybullet_log_path(str(tmp_path / "study.db")) == tmp_path / "study-pybullet.log"
    assert pybullet_log_path(f"sqlite:///{tmp_path}/s.db") == tmp_path / "s-pybullet.log"
    assert str(pybullet_log_path("postgresql+psycopg://u@h/ngsc")) == "logs/pybullet.log"

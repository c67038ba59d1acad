"""Every command's errors as a user meets them: one ``error:`` line, the exit code, no traceback.

The parametrised `test_bad_input_is_one_line` runs each bad input through
the real CLI (typer's CliRunner, stderr apart from stdout) and asserts that
stderr is exactly one non-empty line starting with ``error: ``, the exit
code (2 bad input, 1 runtime failure; `study.cli.common`) and no
``Traceback`` anywhere; `test_bad_input_through_python_m` runs some of them
as ``python -m study.cli``. The cases that need a file system in a state
(a read-only folder, a full disk, a lock held by another process, two
``init`` at once, a PostgreSQL server that never answers) have their own
tests below, with the same assertion. Then: ``--debug``, ``--version``,
the choices in ``--help``, read-only commands on a read-only archive,
``export`` into a non-empty folder, Ctrl-C, and the hints' options.

A read-only folder and a full disk are real: as root (who ignores file
modes) a small tmpfs is mounted for the test, remounted read-only where
needed; otherwise the folder's modes are cleared and the disk-full write
failure is injected.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from typer.testing import CliRunner

from study.cli import app
from study.config.protocol import load_protocol
from study.runtime.session import init_study
from tests.study.conftest import PAPER_PROTOCOL, REPO, mutate

cli = CliRunner()


@pytest.fixture(autouse=True)
def station(monkeypatch):
    """A station with a display of unknown size (as in test_cli)."""
    from study.sim import display

    monkeypatch.setattr(display, "require_display", lambda: None)
    monkeypatch.setattr(display, "screen_size_px", lambda: None)


def assert_one_error(stderr: str, stdout: str, code: int, expected: int, case: str = "") -> str:
    """The one line of ``stderr``; fails unless it is one ``error:`` line and the code is right."""
    lines = [line for line in stderr.splitlines() if line.strip()]
    where = f"{case}: code {code}, stderr {stderr!r}, stdout {stdout[-500:]!r}"
    assert "Traceback" not in stderr + stdout, where
    assert len(lines) == 1, where
    assert lines[0].startswith("error: ") and len(lines[0]) > len("error: "), where
    assert code == expected, where
    return lines[0]


def invoke(args: list[str], **kwargs) -> tuple[int, str, str]:
    result = cli.invoke(app, args, env={"STUDY_DB": None, "STUDY_DEVICE": None}, **kwargs)
    return result.exit_code, result.stdout, result.stderr


def python_m(args: list[str], timeout: float = 120, **kwargs) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("STUDY_DB", "STUDY_DEVICE")}
    env.update(kwargs.pop("env", {}))
    return subprocess.run(
        [sys.executable, "-m", "study.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=kwargs.pop("cwd", REPO),
        env=env,
        check=False,
    )


# ------------------------------------------------------------------ the files of the cases


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, str]:
    """Paths the cases name, by key: ``{study}`` a study database, ``{text}`` a text file, ..."""
    d = tmp_path_factory.mktemp("bad")
    paper = PAPER_PROTOCOL.read_text(encoding="utf-8")
    study = d / "study.db"
    init_study(study, load_protocol(PAPER_PROTOCOL))
    v999 = d / "v999.db"
    shutil.copy(study, v999)
    with sqlite3.connect(v999) as conn:
        conn.execute("UPDATE meta SET value = '999' WHERE key = 'schema_version'")
    from study.record import database

    database.create_schema(database.make_engine(d / "half.db"))  # an init killed midway
    (d / "text.db").write_text("participant,trial\nP01,1\n")
    (d / "empty.db").write_bytes(b"")
    (d / "trunc.db").write_bytes(study.read_bytes()[:5000])
    (d / "folder").mkdir()
    os.mkfifo(d / "fifo.db")
    (d / "afile").write_text("not a folder")
    (d / "earlier_export").mkdir()
    (d / "earlier_export" / "trials.csv").write_text("id\n")
    (d / "foreign").mkdir()
    (d / "foreign" / "thesis.docx").write_text("mine")

    (d / "protocols").mkdir()

    def protocol(name: str, text: str | bytes) -> None:
        path = d / "protocols" / f"{name}.toml"
        if isinstance(text, bytes):
            path.write_bytes(text)
        else:
            path.write_text(text, encoding="utf-8")

    protocol("empty", "")
    protocol("syntax", paper.replace("sets = 3", "sets = [3", 1))
    protocol("binary", bytes(range(256)) * 4)
    protocol("unknown_key", mutate(paper, "sets = 3", "sets = 3\nrepetitions = 2"))
    protocol("negative_timeout", mutate(paper, "trial_timeout_s = 60.0", "trial_timeout_s = -1.0"))
    protocol("text_timeout", mutate(paper, "trial_timeout_s = 60.0", 'trial_timeout_s = "a"'))
    protocol("zero_sets", mutate(paper, "sets = 3", "sets = 0"))
    protocol("unknown_method", mutate(paper, '"LB", "OA"]', '"LB", "XX"]'))
    protocol("unknown_env", mutate(paper, '"E3", "E4"]', '"E3", "E9"]'))
    protocol("duplicate_key", mutate(paper, "sets = 3", "sets = 3\nsets = 2"))
    protocol("missing_design", paper.replace("[design]", "[design_typo]", 1))
    protocol("huge_gain", mutate(paper, "augment_gain = 4.0", "augment_gain = 1e308"))
    protocol("nan_value", mutate(paper, "augment_gain = 4.0", "augment_gain = nan"))
    protocol("inf_speed", mutate(paper, "max_speed_m_s = 0.1", "max_speed_m_s = inf"))
    protocol("huge_samples", mutate(paper, "n_samples = 48", "n_samples = 100000000"))
    protocol("newline_label", mutate(paper, 'DC = "Mode A"', 'DC = "Mode\\nA"'))
    protocol("escape_label", mutate(paper, 'DC = "Mode A"', 'DC = "Mode \\u001b[31mA"'))
    protocol("bom", "\ufeff" + paper)
    protocol("nested", "a = " + "[" * 5000 + "]" * 5000 + "\n")
    protocol("tiny_obstacle", paper.replace("radius_m = 0.025", "radius_m = 1e-300", 1))
    protocol("huge_sd", paper.replace("sd = 0.015", "sd = 1e308", 1))
    protocol("zero_participants", mutate(paper, "participants = 16", "participants = 0"))
    protocol("ten_participants", mutate(paper, "participants = 16", "participants = 10"))
    (d / "protocols" / "zero.toml").symlink_to("/dev/zero")
    os.mkfifo(d / "protocols" / "fifo.toml")
    keys = {"d": str(d)}
    keys |= {p.stem: str(p) for p in d.iterdir() if p.name != "protocols"}
    keys |= {f"p_{p.stem}": str(p) for p in (d / "protocols").iterdir()}
    return keys


PROTOCOL_CASES = [
    # (case, protocol file key) -> `study schedule` refuses it with exit 2
    ("protocol-missing", "nope"),
    ("protocol-empty", "empty"),
    ("protocol-syntax-error", "syntax"),
    ("protocol-binary", "binary"),
    ("protocol-unknown-key", "unknown_key"),
    ("protocol-negative-timeout", "negative_timeout"),
    ("protocol-text-timeout", "text_timeout"),
    ("protocol-zero-sets", "zero_sets"),
    ("protocol-unknown-method", "unknown_method"),
    ("protocol-unknown-environment", "unknown_env"),
    ("protocol-duplicate-key", "duplicate_key"),
    ("protocol-missing-design", "missing_design"),
    ("protocol-zero-participants", "zero_participants"),
    # the protocol's schema: bounds on every number, finite floats, printable labels
    ("protocol-huge-gain", "huge_gain"),
    ("protocol-nan", "nan_value"),
    ("protocol-inf", "inf_speed"),
    ("protocol-huge-sample-count", "huge_samples"),
    ("protocol-label-with-newline", "newline_label"),
    ("protocol-label-with-escape-code", "escape_label"),
    ("protocol-deeply-nested", "nested"),
    ("protocol-tiny-obstacle", "tiny_obstacle"),
    ("protocol-huge-population-sd", "huge_sd"),
]

CASES: list[tuple[str, list[str], int]] = [
    # --- --db: what it names cannot be a study database, or not now
    ("db-text-file", ["status", "--db", "{text}"], 2),
    ("db-empty-file", ["status", "--db", "{empty}"], 1),
    ("db-truncated", ["status", "--db", "{trunc}"], 1),
    ("db-folder", ["status", "--db", "{folder}"], 2),
    ("db-missing", ["status", "--db", "{d}/none.db"], 1),
    ("db-in-missing-folder", ["status", "--db", "{d}/no/such/folder/s.db"], 1),
    ("db-fifo", ["status", "--db", "{fifo}"], 2),
    ("db-empty-option", ["status", "--db", ""], 2),
    ("db-unknown-scheme", ["status", "--db", "foo://bar/db"], 2),
    ("db-missing-driver", ["status", "--db", "mysql://user@localhost/study"], 1),
    ("db-refused-connection", ["status", "--db", "postgresql+psycopg://u@127.0.0.1:1/db"], 1),
    ("db-other-schema-version", ["status", "--db", "{v999}"], 1),
    ("init-in-missing-folder", ["init", "--db", "{d}/no/such/folder/s.db"], 2),
    ("init-into-folder", ["init", "--db", "{folder}"], 2),
    ("init-into-text-file", ["init", "--db", "{text}"], 2),
    ("init-not-empty", ["init", "--db", "{study}"], 1),
    ("status-of-an-unfinished-init", ["status", "--db", "{half}"], 1),
    ("analyze-an-unfinished-init", ["analyze", "--db", "{half}", "--out", "{d}/r7"], 1),
    ("run-text-db", ["run", "--participant", "P01", "--db", "{text}"], 2),
    ("run-missing-db", ["run", "--participant", "P01", "--db", "{d}/none.db"], 1),
    ("run-truncated-db", ["run", "--participant", "P01", "--db", "{trunc}"], 1),
    ("run-unknown-participant", ["run", "--participant", "P99", "--db", "{study}"], 1),
    ("run-name-not-code", ["run", "--participant", "Anna", "--db", "{study}"], 2),
    ("export-text-db", ["export", "--db", "{text}", "--out", "{d}/e1"], 2),
    ("export-other-schema-version", ["export", "--db", "{v999}", "--out", "{d}/e2"], 1),
    ("analyze-text-db", ["analyze", "--db", "{text}", "--out", "{d}/r1"], 2),
    ("analyze-folder-db", ["analyze", "--db", "{folder}", "--out", "{d}/r2"], 2),
    ("analyze-other-schema-version", ["analyze", "--db", "{v999}", "--out", "{d}/r3"], 1),
    ("analyze-nothing-to-analyse", ["analyze", "--db", "{study}", "--out", "{d}/r4"], 1),
    ("dry-run-text-db", ["dry-run", "--out", "{d}/dr1", "--db", "{text}"], 2),
    # --- output files and folders
    ("schedule-csv-in-missing-folder", ["schedule", "--csv", "{d}/no/such/s.csv"], 2),
    ("schedule-csv-is-a-folder", ["schedule", "--csv", "{folder}"], 2),
    ("schedule-csv-in-a-file", ["schedule", "--csv", "{afile}/s.csv"], 2),
    ("export-out-is-a-file", ["export", "--db", "{study}", "--out", "{afile}"], 2),
    ("export-out-not-empty", ["export", "--db", "{study}", "--out", "{earlier_export}"], 1),
    (
        "export-force-on-foreign-files",
        ["export", "--db", "{study}", "--out", "{foreign}", "--force"],
        1,
    ),
    ("export-out-in-missing-folder", ["export", "--db", "{study}", "--out", "{d}/no/e"], 2),
    ("analyze-out-is-a-file", ["analyze", "--db", "{study}", "--out", "{afile}"], 2),
    ("dry-run-out-is-a-file", ["dry-run", "--out", "{afile}"], 2),
    ("check-station-log-in-missing-folder", ["check-station", "--log", "{d}/no/l.log"], 2),
    # --- usage: options, values and choices
    ("unknown-command", ["frobnicate"], 2),
    ("unknown-option", ["status", "--bogus"], 2),
    ("missing-option-value", ["status", "--db"], 2),
    ("run-without-participant", ["run", "--db", "{study}"], 2),
    ("export-unknown-format", ["export", "--db", "{study}", "--format", "xlsx"], 2),
    (
        "run-unknown-device",
        ["run", "--participant", "P01", "--db", "{study}", "--device", "wheel"],
        2,
    ),
    ("run-bad-window", ["run", "--participant", "P01", "--db", "{study}", "--window", "10x10"], 2),
    ("run-zero-max-trials", ["run", "--participant", "P01", "--max-trials", "0"], 2),
    ("analyze-unknown-missing-policy", ["analyze", "--db", "{study}", "--missing", "maybe"], 2),
    ("analyze-unknown-failures-policy", ["analyze", "--db", "{study}", "--failures", "some"], 2),
    ("analyze-unknown-slow-policy", ["analyze", "--db", "{study}", "--slow-trials", "drop"], 2),
    (
        "analyze-exclusion-without-reason",
        ["analyze", "--db", "{study}", "--out", "{d}/r5", "--exclude-participant", "P03"],
        2,
    ),
    (
        "analyze-exclusion-bad-trial-id",
        ["analyze", "--db", "{study}", "--out", "{d}/r6", "--exclude-trial", "x=broken"],
        2,
    ),
    ("schedule-zero-participants", ["schedule", "--csv", "{d}/s0.csv", "--participants", "0"], 2),
    ("schedule-unbalanced", ["schedule", "--csv", "{d}/s1.csv", "--participants", "10"], 2),
    ("init-unbalanced", ["init", "--protocol", "{p_ten_participants}", "--db", "{d}/u.db"], 2),
    ("check-station-unknown-device", ["check-station", "--device", "wheel"], 2),
    ("check-station-short", ["check-station", "--seconds", "0.1"], 2),
    ("dry-run-zero-workers", ["dry-run", "--out", "{d}/dr2", "--workers", "0"], 2),
    ("devices-negative-index", ["devices", "--index", "-1"], 2),
    ("policy-figures-unknown-phase", ["policy-figures", "--out", "{d}/pf", "--phase", "lift"], 2),
    ("policy-figures-unknown-environment", ["policy-figures", "--out", "{d}/pf", "--env", "E9"], 2),
    ("train-policy-negative-seed", ["train-policy", "--seed", "-3"], 2),
    ("global-option-after-command", ["status", "--version"], 2),
    # --- protocol files, through `schedule`, `init` and `run`
    *(
        (case, ["schedule", "--protocol", f"{{p_{key}}}", "--csv", "{d}/p.csv"], 2)
        for case, key in PROTOCOL_CASES
    ),
    ("protocol-is-a-folder", ["schedule", "--protocol", "{folder}", "--csv", "{d}/p.csv"], 2),
    ("init-protocol-syntax-error", ["init", "--protocol", "{p_syntax}", "--db", "{d}/p1.db"], 2),
    ("init-protocol-missing", ["init", "--protocol", "{d}/nope.toml", "--db", "{d}/p2.db"], 2),
    (
        "run-protocol-zero-sets",
        ["run", "--participant", "P01", "--db", "{study}", "--protocol", "{p_zero_sets}"],
        2,
    ),
]


def _fill(args: list[str], files: dict[str, str]) -> list[str]:
    return [a.format_map(_Keys(files)) for a in args]


class _Keys(dict[str, str]):
    def __missing__(self, key: str) -> str:
        return str(Path(self["d"]) / f"{key}.toml")  # a file that does not exist


@pytest.mark.parametrize(("case", "args", "code"), CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line(files, case, args, code) -> None:
    exit_code, stdout, stderr = invoke(_fill(args, files))
    assert_one_error(stderr, stdout, exit_code, code, case)


def test_there_are_at_least_forty_cases() -> None:
    assert len(CASES) >= 40
    assert len({c[0] for c in CASES}) == len(CASES)


PYTHON_M_CASES = [
    ("db-text-file", ["status", "--db", "{text}"], 2),
    ("db-unknown-scheme", ["export", "--db", "foo://bar/db", "--out", "{d}/pe"], 2),
    ("db-truncated", ["analyze", "--db", "{trunc}", "--out", "{d}/pr"], 1),
    ("unknown-option", ["status", "--bogus"], 2),
    ("protocol-syntax-error", ["schedule", "--protocol", "{p_syntax}", "--csv", "{d}/pm.csv"], 2),
    ("init-into-folder", ["init", "--db", "{folder}"], 2),
    ("policy-figures-unknown-phase", ["policy-figures", "--out", "{d}/pf", "--phase", "x"], 2),
]


@pytest.mark.parametrize(
    ("case", "args", "code"), PYTHON_M_CASES, ids=[c[0] for c in PYTHON_M_CASES]
)
def test_bad_input_through_python_m(files, case, args, code) -> None:
    result = python_m(_fill(args, files))
    assert_one_error(result.stderr, result.stdout, result.returncode, code, case)


# ------------------------------------------------------------------ protocols that are not files


@pytest.mark.parametrize("key", ["zero", "fifo"])
def test_a_device_as_the_protocol_is_refused_without_hanging(files, key) -> None:
    # a link to /dev/zero, a FIFO: in a process of their own, so a hang fails the test
    result = python_m(
        ["schedule", "--protocol", files[f"p_{key}"], "--csv", f"{files['d']}/v.csv"], timeout=30
    )
    assert_one_error(result.stderr, result.stdout, result.returncode, 2, key)


def test_a_bom_is_read_as_the_protocol_it_starts(files) -> None:
    result = python_m(["schedule", "--protocol", files["p_bom"], "--csv", f"{files['d']}/b.csv"])
    assert result.returncode == 0, result.stderr


# ------------------------------------------------------------------ a file system in a state


@contextlib.contextmanager
def small_filesystem(where: Path, size: str, *, read_only: bool = False) -> Iterator[Path]:
    """A folder of its own file system (tmpfs of ``size``; root only), read-only on request.

    ``yield`` happens after the read-only remount; use `fill` before to put files in.
    """
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("needs root to mount a tmpfs (a non-root run uses file modes instead)")
    where.mkdir(parents=True, exist_ok=True)
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
        capture_output=True,
        check=False,
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {mounted.stderr.decode().strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


@contextlib.contextmanager
def read_only_folder(where: Path, files: list[Path]) -> Iterator[Path]:
    """``files`` copied into ``where``, a folder nothing can write (a read-only archive)."""
    if os.geteuid() != 0:
        where.mkdir(parents=True)
        for f in files:
            shutil.copy(f, where / f.name)
            (where / f.name).chmod(0o444)
        where.chmod(0o555)
        try:
            yield where
        finally:
            where.chmod(0o755)
        return
    with small_filesystem(where, "64m"):
        for f in files:
            shutil.copy(f, where / f.name)
        subprocess.run(["mount", "-o", "remount,ro", str(where)], check=True)
        assert not os.access(where, os.W_OK)
        yield where


@pytest.fixture
def completed_study(tmp_path) -> Path:
    """A study database with 6 completed trials of P01 (scripted), in its own folder."""
    db = tmp_path / "work" / "study.db"
    db.parent.mkdir()
    init_study(db, load_protocol(PAPER_PROTOCOL))
    args = ["run", "--participant", "P01", "--db", str(db), "--runner", "scripted"]
    code, _, err = invoke([*args, "--allow-scripted", "--max-trials", "10"])
    assert code == 0, err
    return db


def test_read_only_commands_work_on_a_read_only_archive(completed_study, tmp_path) -> None:
    with read_only_folder(tmp_path / "archive", [completed_study]) as archive:
        db = str(archive / "study.db")
        code, out, err = invoke(["status", "--db", db])
        assert code == 0, err
        assert "P01" in out and "10/" not in err
        code, out, err = invoke(["export", "--db", db, "--out", str(tmp_path / "export")])
        assert code == 0, err
        assert (tmp_path / "export" / "samples.parquet").is_file()
        code, out, err = invoke(
            ["analyze", "--db", db, "--out", str(tmp_path / "report"), "--no-figures"]
        )
        assert code == 0, err + out
        assert (tmp_path / "report" / "report.md").is_file()
        # a command that writes says so in one line and changes nothing
        run = ["run", "--participant", "P01", "--db", db, "--runner", "scripted"]
        code, out, err = invoke([*run, "--allow-scripted", "--max-trials", "1"])
        line = assert_one_error(err, out, code, 1, "run on a read-only database")
        assert "read-only" in line and db in line
        code, out, err = invoke(["init", "--db", str(archive / "new.db")])
        assert "not writable" in assert_one_error(err, out, code, 1, "init in a read-only folder")
        code, out, err = invoke(["schedule", "--csv", str(archive / "s.csv")])
        assert_one_error(err, out, code, 1, "schedule --csv in a read-only folder")
        code, out, err = invoke(["export", "--db", db, "--out", str(archive / "export")])
        assert_one_error(err, out, code, 1, "export into a read-only folder")
        code, out, err = invoke(["analyze", "--db", db, "--out", str(archive / "report")])
        assert_one_error(err, out, code, 1, "analyze into a read-only folder")
        code, out, err = invoke(["dry-run", "--out", str(archive / "dry")])
        assert_one_error(err, out, code, 1, "dry-run into a read-only folder")
        # the database is as it was
        assert (archive / "study.db").read_bytes() == completed_study.read_bytes()


def test_a_wal_database_in_a_read_only_folder(completed_study, tmp_path) -> None:
    # a database of an older release (WAL journal) with no -shm file beside it: SQLite
    # needs to create one, which a read-only folder cannot hold (immutable=1 then)
    wal = tmp_path / "wal" / "study.db"
    wal.parent.mkdir()
    shutil.copy(completed_study, wal)
    with sqlite3.connect(wal) as conn:
        assert conn.execute("PRAGMA journal_mode=WAL").fetchone() == ("wal",)
    assert not wal.with_name("study.db-shm").exists()
    with read_only_folder(tmp_path / "archive", [wal]) as archive:
        code, out, err = invoke(["status", "--db", str(archive / "study.db")])
        assert code == 0, err
        assert "P01" in out
        code, _, err = invoke(
            ["export", "--db", str(archive / "study.db"), "--out", str(tmp_path / "e")]
        )
        assert code == 0, err


def test_the_read_only_url_opens_a_path_with_uri_characters(completed_study, tmp_path) -> None:
    from study.cli.common import database_url

    odd = tmp_path / "a b#c?d%e"
    with read_only_folder(odd, [completed_study]) as archive:
        url = database_url(str(archive / "study.db"), "read")
        assert "mode=ro" in url
        code, _, err = invoke(["status", "--db", str(archive / "study.db")])
        assert code == 0, err


def test_disk_full_during_init_is_one_line_and_leaves_no_database(tmp_path, monkeypatch) -> None:
    db = tmp_path / "full" / "study.db"
    if os.geteuid() == 0:
        context: contextlib.AbstractContextManager[object] = small_filesystem(db.parent, "96k")
    else:  # inject the write failure SQLite reports on a full disk
        import sqlalchemy

        from study.record import database

        def full(*_args, **_kwargs):
            raise sqlalchemy.exc.OperationalError(
                "INSERT", {}, sqlite3.OperationalError("database or disk is full")
            )

        db.parent.mkdir()
        monkeypatch.setattr(database, "create_schema", full)
        context = contextlib.nullcontext()
    with context:
        code, out, err = invoke(["init", "--db", str(db)])
        line = assert_one_error(err, out, code, 1, "disk full during init")
        assert "disk is full" in line
        assert not db.exists()  # nothing half-made is left for the next init to call "not empty"


def test_a_database_locked_for_over_ten_seconds_is_one_line(completed_study) -> None:
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sqlite3, sys, time\n"
            "c = sqlite3.connect(sys.argv[1], isolation_level=None)\n"
            "c.execute('BEGIN EXCLUSIVE')\n"
            "print('locked', flush=True)\n"
            "time.sleep(30)\n",
            str(completed_study),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "locked"
        started = time.monotonic()
        code, out, err = invoke(["status", "--db", str(completed_study)])
        line = assert_one_error(err, out, code, 1, "locked database")
        assert "locked by another process" in line
        # it waits for the other writer first (busy_timeout), then gives up
        assert 4 < time.monotonic() - started < 30
    finally:
        holder.kill()
        holder.wait()


def test_two_inits_at_once_each_say_one_thing(tmp_path) -> None:
    db = tmp_path / "two.db"
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "study.cli", "init", "--db", str(db)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=REPO,
        )
        for _ in range(2)
    ]
    results = [(p.wait(timeout=120), *p.communicate()) for p in procs]
    codes = sorted(code for code, _, _ in results)
    assert codes == [0, 1], results
    for code, out, err in results:
        if code:
            line = assert_one_error(err, out, code, 1, "the second init")
            assert "another `study init`" in line or "is not empty" in line
    assert sqlite3.connect(db).execute("SELECT COUNT(*) FROM studies").fetchone() == (1,)


def test_an_unfinished_init_is_named_as_such(tmp_path) -> None:
    from study.record import database

    db = tmp_path / "half.db"
    database.create_schema(database.make_engine(db))  # the tables, then the init was killed
    code, out, err = invoke(["init", "--db", str(db)])
    assert "unfinished `study init`" in assert_one_error(err, out, code, 1, "unfinished init")


def test_a_postgresql_server_that_never_answers_times_out(monkeypatch) -> None:
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(8)
    port = listener.getsockname()[1]
    accepted: list[socket.socket] = []

    def accept() -> None:
        with contextlib.suppress(OSError):
            while True:
                accepted.append(listener.accept()[0])

    threading.Thread(target=accept, daemon=True).start()
    try:
        started = time.monotonic()
        code, out, err = invoke(["status", "--db", f"postgresql+psycopg://u@127.0.0.1:{port}/s"])
        line = assert_one_error(err, out, code, 1, "a server that never answers")
        assert "cannot connect to the database server" in line and "timeout" in line
        assert time.monotonic() - started < 20  # the connect timeout, not the OS's minutes
    finally:
        listener.close()
        for s in accepted:
            s.close()


# ------------------------------------------------------------------ global options, --help


def test_debug_adds_the_traceback(files, monkeypatch) -> None:
    from study.runtime import session

    def broken(_db):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(session, "study_status", broken)
    code, out, err = invoke(["status", "--db", files["study"]])
    line = assert_one_error(err, out, code, 1, "an unexpected exception")
    assert "unexpected ZeroDivisionError: a bug" in line and "--debug" in line
    code, out, err = invoke(["--debug", "status", "--db", files["study"]])
    assert code == 1
    assert "Traceback" in err and "ZeroDivisionError: a bug" in err
    assert err.strip().splitlines()[-1].startswith("error: unexpected ZeroDivisionError")


def test_debug_shows_the_traceback_of_a_database_error(files) -> None:
    result = python_m(["--debug", "status", "--db", files["trunc"]])
    assert result.returncode == 1
    assert result.stderr.strip().splitlines()[-1].startswith("error: database ")


def test_version() -> None:
    from study import __version__

    code, out, _ = invoke(["--version"])
    assert code == 0 and out.strip() == f"study (ngsc-study) {__version__}"
    result = python_m(["--version"])
    assert result.returncode == 0 and __version__ in result.stdout


@pytest.mark.parametrize(
    ("command", "option", "choices"),
    [
        ("run", "--device", ["joystick", "keyboard", "scripted"]),
        ("check-station", "--device", ["joystick", "keyboard"]),
        ("export", "--format", ["csv", "parquet"]),
        ("analyze", "--failures", ["exclude", "include"]),
        ("analyze", "--slow-trials", ["keep", "exclude"]),
        ("analyze", "--missing", ["mixedlm", "refuse"]),
        ("policy-figures", "--phase", ["pick", "place"]),
        ("policy-figures", "--env", ["E1", "E2", "E3", "E4"]),
    ],
)
def test_help_lists_the_choices_of_every_fixed_choice_option(command, option, choices) -> None:
    code, out, _ = invoke([command, "--help"], terminal_width=200)
    assert code == 0
    options = out.split("Options:", 1)[1]
    entry = " ".join(options.split(f"  {option}", 1)[1].split())[:300]  # unwrapped
    for choice in choices:
        assert choice in entry, (option, entry)


def test_the_device_choices_are_the_runners() -> None:
    from typing import get_args

    from study.cli.session import Device
    from study.runtime.station import STATION_DEVICES
    from study.runtime.teleop import DEVICES

    assert set(get_args(Device)) == set(DEVICES)
    assert set(STATION_DEVICES) == {"joystick", "keyboard"}


# ------------------------------------------------------------------ export into a folder


def test_export_replaces_an_earlier_export_only_with_force(completed_study, tmp_path) -> None:
    db, out = str(completed_study), tmp_path / "export"
    code, _, err = invoke(["export", "--db", db, "--out", str(out)])
    assert code == 0, err
    assert {p.suffix for p in out.iterdir()} == {".csv", ".parquet"}
    code, stdout, err = invoke(["export", "--db", db, "--out", str(out), "--format", "csv"])
    line = assert_one_error(err, stdout, code, 1, "export into a non-empty folder")
    assert "not empty" in line and "--force" in line
    code, _, err = invoke(["export", "--db", db, "--out", str(out), "--format", "csv", "--force"])
    assert code == 0, err
    # only the new export's files: none of the earlier Parquet files is left beside them
    assert {p.suffix for p in out.iterdir()} == {".csv"}
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".export")]


def test_an_interrupted_export_leaves_the_earlier_one(completed_study, tmp_path, monkeypatch):
    from study.record import export

    db, out = str(completed_study), tmp_path / "export"
    assert invoke(["export", "--db", db, "--out", str(out), "--format", "csv"])[0] == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    real = export._csv_value
    calls = {"n": 0}

    def interrupt(v):
        calls["n"] += 1
        if calls["n"] > 500:
            raise KeyboardInterrupt
        return real(v)

    monkeypatch.setattr(export, "_csv_value", interrupt)
    code, stdout, err = invoke(["export", "--db", db, "--out", str(out), "--force"])
    assert code == 130
    assert "interrupted: nothing was exported" in err and "Traceback" not in err + stdout
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["export", "work"]


# ------------------------------------------------------------------ Ctrl-C


def test_ctrl_c_during_analyze_says_the_report_is_incomplete(
    completed_study, tmp_path, monkeypatch
):
    import analysis.report

    def interrupted(*_args, **_kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(analysis.report, "analyze", interrupted)
    code, _, err = invoke(["analyze", "--db", str(completed_study), "--out", str(tmp_path / "r")])
    assert code == 130 and "interrupted: the report in" in err and "Traceback" not in err


def test_ctrl_c_during_a_dry_run_says_how_to_resume(tmp_path, monkeypatch) -> None:
    # the dry-run stores its attempts in flight as aborted and says so (study.runtime.dryrun);
    # the command adds the command that resumes it
    from study.runtime import dryrun

    def interrupted(*_args, **kwargs):
        kwargs["echo"]("interrupted: 2 attempt(s) in flight stored as aborted")
        raise KeyboardInterrupt

    monkeypatch.setattr(dryrun, "dry_run", interrupted)
    out = tmp_path / "dry"
    code, _, err = invoke(["dry-run", "--out", str(out), "--participants", "4", "--sets", "1"])
    assert code == 130 and "Traceback" not in err
    assert err.splitlines()[-1] == (
        f"interrupted: nothing is left running; resume with `study dry-run --out {out}"
        " --participants 4 --sets 1`"
    )


def test_ctrl_c_outside_a_trial_leaves_nothing_running(completed_study, monkeypatch) -> None:
    # Ctrl-C after the attempt is marked running and before its runner starts: the
    # session does not see it; the command stores the attempt as aborted
    from study.runtime import session

    real = session.TrialRecorder

    def interrupted(*args, **kwargs):
        real(*args, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(session, "TrialRecorder", interrupted)
    args = ["run", "--participant", "P01", "--db", str(completed_study), "--runner", "scripted"]
    code, out, err = invoke([*args, "--allow-scripted"])
    assert code == 130
    assert "interrupted: the trial is stored as aborted; resume with `study run" in err
    assert "Traceback" not in err + out
    with sqlite3.connect(completed_study) as conn:
        assert conn.execute("SELECT COUNT(*) FROM trials WHERE status = 'running'").fetchone() == (
            0,
        )
        assert conn.execute("SELECT COUNT(*) FROM trials WHERE status = 'aborted'").fetchone() == (
            1,
        )


def test_ctrl_c_before_a_trial_says_nothing_changed(completed_study, monkeypatch) -> None:
    from study.runtime.scripted import ScriptedRunner

    def interrupted(self) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(ScriptedRunner, "open", interrupted)
    args = ["run", "--participant", "P01", "--db", str(completed_study), "--runner", "scripted"]
    code, _, err = invoke([*args, "--allow-scripted"])
    assert code == 130
    assert "interrupted before a trial started, nothing changed; resume with `study run" in err
    with sqlite3.connect(completed_study) as conn:
        assert conn.execute("SELECT COUNT(*) FROM trials WHERE status != 'planned' AND status"
                            " != 'completed'").fetchone() == (0,)  # fmt: skip


# ------------------------------------------------------------------ the dry-run's database in use


def test_a_dry_run_on_a_database_another_process_runs_is_refused(tmp_path) -> None:
    db = tmp_path / "dry.db"
    init_study(db, load_protocol(PAPER_PROTOCOL), simulated=True)
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        with sqlite3.connect(db) as conn:  # a worker of another dry-run, alive, mid-trial
            conn.execute(
                "UPDATE trials SET status = 'running', pid = ?, host = ? WHERE id = 1",
                (other.pid, socket.gethostname()),
            )
        args = ["dry-run", "--db", str(db), "--out", str(tmp_path / "out"), "--no-analysis"]
        code, out, err = invoke(args)
        line = assert_one_error(err, out, code, 1, "a dry-run on a database in use")
        assert f"process {other.pid}" in line and "--recover" not in line
    finally:
        other.kill()
        other.wait()


def test_the_dry_run_hint_is_one_a_dry_run_can_follow() -> None:
    from study.cli.simulate import _dry_run_hint
    from study.errors import TrialInProgressError
    from study.record import database

    hint = database.recover_running.__kwdefaults__["hint"]  # what `study run` suggests
    message = str(TrialInProgressError(f"trial 3 is running in process 9; {hint}"))
    assert "--recover" in message and "--recover" not in _dry_run_hint(message)


# ------------------------------------------------------------------ hints name real options


def _options_of_every_command() -> dict[str, set[str]]:
    import typer.main

    group = typer.main.get_command(app)
    ctx = group.make_context("study", ["status"], resilient_parsing=True)
    options: dict[str, set[str]] = {}
    for name in group.list_commands(ctx):  # type: ignore[attr-defined]
        command = group.get_command(ctx, name)  # type: ignore[attr-defined]
        opts = {o for p in command.params for o in (*p.opts, *p.secondary_opts)}
        if name in ("train-policy", "policy-figures"):  # forwarded to their own apps
            from study.cli import policy_figures, train_policy

            sub = typer.main.get_command(
                train_policy.app if name == "train-policy" else policy_figures.app
            )
            opts |= {o for p in sub.params for o in (*p.opts, *p.secondary_opts)}
        options[name] = opts
    return options


def test_every_option_a_message_suggests_exists() -> None:
    # every `--flag` in a string of the source (messages, hints) is an option of a command
    options = _options_of_every_command()
    known = set().union(*options.values()) | {"--help", "--version", "--debug"}
    # flags of other programs that appear in strings (PyBullet's window options)
    foreign = {"--width", "--height"}
    for folder in ("study", "analysis"):
        for path in sorted((REPO / folder).rglob("*.py")):
            text = path.read_text(encoding="utf-8")
            for flag in re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*[a-z0-9])", text):
                assert flag in known | foreign, f"{path.relative_to(REPO)} names {flag}"


def test_hints_name_options_of_the_command_that_prints_them() -> None:
    options = _options_of_every_command()
    # the hints each command's errors can carry (grep: "pass --", "use --", "with --")
    hints = {
        "run": ["--recover", "--accept-protocol-change", "--allow-scripted", "--window"],
        "init": ["--allow-unbalanced", "--db"],
        "schedule": ["--allow-unbalanced"],
        "dry-run": ["--allow-unbalanced", "--db", "--participants", "--sets"],
        "check-station": ["--window"],
        "analyze": ["--slow-trials", "--exclude-not-run"],
        "export": ["--force"],
    }
    for command, flags in hints.items():
        for flag in flags:
            assert flag in options[command], (command, flag)

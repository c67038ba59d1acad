"""The wheel, installed into a fresh (non-editable) venv, runs the study from any directory.

Builds a wheel of the repository, installs it into a new virtual environment
and, from a directory outside the repository, checks that ``study`` and the
paper's protocol are found inside that venv, that ``study schedule`` and a
small ``study dry-run`` work, and that the wheel holds the protocol, the
policy weights and every ``study`` subpackage of the tree.

Nothing is downloaded: the wheel is built without build isolation and the
fresh venv borrows the running interpreter's installed dependencies (numpy,
torch, pybullet, ...) through a ``.pth`` file.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow

# What the build does not need from the tree (mostly caches and environments;
# the same names as .gitignore).
_NOT_COPIED = shutil.ignore_patterns(
    ".git",
    ".venv",
    "venv",
    "build",
    "dist",
    "*.egg-info",
    "__pycache__",
    ".pytest_cache",
    ".mypy_cache",
    ".ruff_cache",
    ".hypothesis",
    "*.db",
    "*.db-wal",
    "*.db-shm",
    "*.db-journal",
    "dry-run",
    "dry-run-full",
    "report",
    "out",
)


def _run(
    args: list[str | Path], *, cwd: Path, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(a) for a in args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        check=False,
        timeout=900,
    )


def _explain(proc: subprocess.CompletedProcess[str]) -> str:
    return (
        f"command: {proc.args}\nexit code: {proc.returncode}\n"
        f"--- stdout ---\n{proc.stdout}\n--- stderr ---\n{proc.stderr}"
    )


def _clean_env(venv: Path) -> dict[str, str]:
    """The environment with no PYTHON* variables (no PYTHONPATH) and the fresh venv on PATH."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    env["VIRTUAL_ENV"] = str(venv)
    env["PATH"] = os.pathsep.join([str(venv / "bin"), env.get("PATH", "")])
    return env


def _is_inside(path: str | Path, directory: Path) -> bool:
    return Path(path).resolve().is_relative_to(directory.resolve())


def test_wheel_installs_into_a_fresh_venv_and_runs_the_study(tmp_path: Path) -> None:
    # --no-build-isolation: with isolation pip would create a temporary build
    # environment and download the build backend ([build-system] requires:
    # setuptools, wheel) from the index, which an offline machine cannot do.
    # Without isolation the build uses the backend installed here (pip does not
    # check [build-system] requires then), so check that it can build a wheel:
    # setuptools, and bdist_wheel either from the `wheel` package or, since
    # setuptools 70.1, from setuptools itself (`wheel` is then not needed).
    probe = _run(
        [
            sys.executable,
            "-c",
            "import setuptools\n"
            "try:\n    import setuptools.command.bdist_wheel\n"
            "except ImportError:\n    import wheel.bdist_wheel",
        ],
        cwd=tmp_path,
    )
    assert probe.returncode == 0, (
        f"no setuptools/bdist_wheel to build with --no-build-isolation\n{_explain(probe)}"
    )

    # 1. Build the wheel from a snapshot of the tree, not from the repository
    # itself: an in-tree setuptools build writes build/ and *.egg-info into the
    # repository, and build/lib keeps files deleted from the sources since the
    # last build, which would end up in the wheel and hide a missing module.
    src = tmp_path / "src"
    shutil.copytree(REPO, src, ignore=_NOT_COPIED, symlinks=True)
    wheels = tmp_path / "wheels"
    build = _run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "-w",
            wheels,
            src,
        ],
        cwd=tmp_path,
    )
    assert build.returncode == 0, _explain(build)
    built = sorted(wheels.glob("ngsc_study-*.whl"))
    assert len(built) == 1, f"expected one wheel, found {built}\n{_explain(build)}"
    wheel = built[0]

    # The wheel's contents: the protocol, the policy weights and every
    # (sub)package that the tree has (pyproject lists the packages instead of
    # finding them, so an __init__.py on disk that is missing from that list is
    # missing from the wheel).
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
    assert "study/protocols/ngsc_2020.toml" in names, sorted(names)
    assert "study/protocols/__init__.py" in names, sorted(names)
    assert any(n.startswith("ngsc/weights/") for n in names), sorted(names)
    expected_inits = {
        init.relative_to(src).as_posix()
        for top in ("study", "ngsc", "analysis")
        for init in (src / top).rglob("__init__.py")
    }
    assert "study/__init__.py" in expected_inits and "study/cli/__init__.py" in expected_inits
    missing = sorted(expected_inits - names)
    assert not missing, f"packages missing from the wheel: {missing}"

    # 2. A fresh venv (not the repository's, no editable install).
    venv = tmp_path / "venv"
    made = _run([sys.executable, "-m", "venv", venv], cwd=tmp_path)
    assert made.returncode == 0, _explain(made)
    py = venv / "bin" / "python"

    # 3. Install the wheel. This happens before the .pth file below exists, so
    # that pip in the fresh venv does not see the repository's editable
    # ngsc-study 0.1.0 in the borrowed site-packages (it would try to
    # uninstall it, and refuse only because it is outside the environment).
    install = _run(
        [py, "-m", "pip", "install", "--no-deps", "--no-index", "--no-cache-dir", wheel],
        cwd=tmp_path,
    )
    assert install.returncode == 0, _explain(install)

    # The dependencies, without downloading them again: a .pth file in the
    # fresh venv's site-packages appends the running interpreter's
    # site-packages (numpy, torch, pybullet, ...) to sys.path.
    #
    # That does not bring the repository's editable install with it. The
    # editable install is itself a .pth file (__editable__.ngsc_study-*.pth,
    # which imports a finder that maps `study`, `ngsc`, ... to /work/main),
    # and .pth files are only processed in site directories: site.addsitedir
    # runs them for the venv's own site-packages, whereas a directory named by
    # a line of a .pth file is merely appended to sys.path and its .pth files
    # are never read. The borrowed directory also comes after the venv's own
    # site-packages, and it holds no `study` package of its own (the editable
    # finder maps it). Step 4 verifies all this anyway.
    dev_site = Path(sysconfig.get_paths()["purelib"])
    venv_site = Path(
        _run(
            [py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            cwd=tmp_path,
        ).stdout.strip()
    )
    assert venv_site.is_dir() and _is_inside(venv_site, venv), venv_site
    assert venv_site.resolve() != dev_site.resolve()
    (venv_site / "_borrowed_dependencies.pth").write_text(f"{dev_site}\n", encoding="utf-8")

    # 4. From a directory outside the repository, with no PYTHONPATH.
    work = tmp_path / "work"
    work.mkdir()
    assert not _is_inside(work, REPO)
    env = _clean_env(venv)

    where = _run(
        [
            py,
            "-c",
            "import sys, study, ngsc, analysis, study.config.protocol as p; "
            "print(study.__file__); print(p.DEFAULT_PROTOCOL); "
            "print(ngsc.__file__); print(analysis.__file__); "
            "print(any('editable' in type(f).__name__.lower() or "
            "'editable' in getattr(f, '__module__', '') for f in sys.meta_path)); "
            "print(sorted(m for m in sys.modules if 'editable' in m))",
        ],
        cwd=work,
        env=env,
    )
    assert where.returncode == 0, _explain(where)
    study_file, protocol, ngsc_file, analysis_file, finder, editable_modules = (
        where.stdout.strip().splitlines()
    )
    for path in (study_file, protocol, ngsc_file, analysis_file):
        assert _is_inside(path, venv), f"{path} is not in the fresh venv\n{_explain(where)}"
        assert not _is_inside(path, REPO), f"{path} comes from the repository\n{_explain(where)}"
    assert Path(protocol).name == "ngsc_2020.toml" and Path(protocol).is_file(), protocol
    assert finder == "False", f"the editable finder is installed\n{_explain(where)}"
    assert editable_modules == "[]", f"editable modules imported\n{_explain(where)}"

    study = venv / "bin" / "study"
    assert study.is_file(), f"no console script {study}"

    schedule = _run([study, "schedule", "--csv", "schedule.csv"], cwd=work, env=env)
    assert schedule.returncode == 0, _explain(schedule)
    assert "ngsc_2020" in schedule.stdout + schedule.stderr, _explain(schedule)
    assert (work / "schedule.csv").is_file(), _explain(schedule)

    # the built-in methods come from the wheel's own entry points
    methods = _run([study, "methods"], cwd=work, env=env)
    assert methods.returncode == 0, _explain(methods)
    origins = [
        line.split("; from ")[-1] for line in methods.stdout.splitlines() if "; from " in line
    ]
    assert origins == ["ngsc-study 0.1.0"] * 4, _explain(methods)

    dry_run = _run(
        [
            study,
            "dry-run",
            "--participants",
            "4",
            "--sets",
            "1",
            "--out",
            "dry-run",
            "--no-analysis",
        ],
        cwd=work,
        env=env,
    )
    assert dry_run.returncode == 0, _explain(dry_run)
    db = work / "dry-run" / "study.db"
    assert db.is_file(), _explain(dry_run)
    with sqlite3.connect(db) as con:
        completed = con.execute("SELECT count(*) FROM trials WHERE status = 'completed'").fetchone()
        samples = con.execute("SELECT count(*) FROM samples").fetchone()
        # NG and LB ran the shipped network from the wheel (numpy weights), not the fallback
        policies = con.execute(
            "SELECT DISTINCT substr(e.detail, 1, instr(e.detail, ';') - 1) FROM events e"
            " JOIN trials t ON t.id = e.trial_id"
            " WHERE t.method IN ('NG', 'LB') AND e.detail LIKE 'robot policy:%'"
        ).fetchall()
    con.close()
    assert policies == [("robot policy: network",)], f"{policies}\n{_explain(dry_run)}"
    assert completed[0] == 80, f"{completed[0]} completed trials\n{_explain(dry_run)}"
    assert samples[0] > 0, f"no samples\n{_explain(dry_run)}"

"""`study dry-run`: simulated participants through the real runner, storage and analysis.

The reduced dry-run through the CLI, and a dry-run interrupted, killed and
resumed, are in `tests.study.test_dryrun_hardening` (one uninterrupted run
serves both).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from study.config.protocol import load_protocol
from study.errors import DryRunError
from study.runtime.dryrun import (
    participant_traits,
    protocol_with_overrides,
    safety_summary,
    write_overridden_protocol,
)
from study.runtime.session import init_study

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "protocols" / "ngsc_2020.toml"
PAPER_PF = load_protocol(PAPER)


def test_overrides_write_the_protocol_that_runs(tmp_path: Path) -> None:
    pf = protocol_with_overrides(PAPER_PF, tmp_path, participants=4, sets=1)
    assert pf.source_path == str(tmp_path / "protocol.toml")
    assert not (tmp_path / "protocol.toml").exists()  # written once the database accepts it
    write_overridden_protocol(pf, tmp_path)
    again = load_protocol(tmp_path / "protocol.toml")
    assert again.hash == pf.hash != load_protocol(PAPER).hash
    assert (pf.protocol.design.participants, pf.protocol.design.sets) == (4, 1)
    assert pf.protocol.controllers == load_protocol(PAPER).protocol.controllers
    assert protocol_with_overrides(PAPER_PF, tmp_path) is PAPER_PF
    # written once and recorded as read from there: no file read back below the CLI
    assert pf.toml_text == (tmp_path / "protocol.toml").read_text()


def test_traits_are_seeded_by_participant(tmp_path: Path) -> None:
    pf = load_protocol(PAPER)
    a, b = participant_traits(pf, "S01"), participant_traits(pf, "S02")
    assert a == participant_traits(pf, "S01")
    assert a != b


def test_a_database_of_another_study_is_refused(tmp_path: Path) -> None:
    from study.runtime.dryrun import dry_run

    db = tmp_path / "real.db"
    init_study(db, load_protocol(PAPER))  # real participants P01..P16
    with pytest.raises(DryRunError, match="real participants"):
        dry_run(PAPER_PF, tmp_path / "out", db=str(db), analyze=False)
    other = tmp_path / "other.db"
    init_study(other, protocol_with_overrides(PAPER_PF, tmp_path, participants=8), simulated=True)
    with pytest.raises(DryRunError, match="not this dry-run's"):
        dry_run(PAPER_PF, tmp_path / "out", db=str(other), participants=4, analyze=False)


def test_the_summary_has_a_safety_line_per_method(tmp_path: Path) -> None:
    """Read from the analysis' Safety table: entered trials, deepest, total time inside."""
    import warnings

    from analysis.errors import AnalysisWarning
    from analysis.report import analyze
    from analysis.synthetic import SyntheticConfig, write_synthetic_study

    db = f"sqlite:///{tmp_path / 'synthetic.db'}"
    write_synthetic_study(
        db, SyntheticConfig(n_participants=6, n_sets=2, control_rate_hz=8.0, seed=3)
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AnalysisWarning)
        report = analyze(db, tmp_path / "report", figures=False)
    lines = safety_summary(report)
    assert lines[0].startswith("Safety")
    table = report.safety_table.set_index("method")
    assert [line.split(":")[0].strip() for line in lines[1:]] == list(table.index)
    for line in lines[1:]:
        method = line.split(":")[0].strip()
        row = table.loc[method]
        assert f"{int(row['n_entered'])} of {int(row['n_trials'])} trials entered" in line
        if row["n_entered"]:
            assert f"deepest {row['deepest_cm']:.2f} cm" in line
            assert f"{row['total_time_inside_s']:.2f} s inside in total" in line
        else:
            assert "deepest" not in line
    assert table["n_entered"].sum() > 0  # this synthetic study has an entry (DC)


def test_a_participant_after_another_on_the_kept_scene_gets_the_samples_of_a_fresh_one(
    tmp_path: Path,
) -> None:
    """A worker's runners share one headless scene: nothing of the first participant shows."""
    import sqlite3

    import study.runtime.teleop as teleop
    from study.runtime.dryrun import make_simulated_runner
    from study.runtime.session import run_participant

    def forget_idle_scenes() -> None:
        while teleop._IDLE_SCENES:
            teleop._IDLE_SCENES.pop().disconnect()

    def samples(db: Path, code: str) -> list[tuple[object, ...]]:
        with sqlite3.connect(db) as conn:
            columns = [r[1] for r in conn.execute("PRAGMA table_info(samples)")]
            kept = ", ".join(f"s.{c}" for c in columns if c != "loop_period_s")
            return conn.execute(
                f"SELECT t.schedule_index, {kept} FROM samples s JOIN trials t"
                " ON t.id = s.trial_id JOIN participants p ON p.id = t.participant_id"
                " WHERE p.code = ? ORDER BY t.schedule_index, s.step",
                (code,),
            ).fetchall()

    def run(db: Path, code: str, trials: int) -> object:
        runner = make_simulated_runner(pf, code)
        runner.open()
        scene = runner.scene
        try:
            run_participant(db, code, runner, pf, max_trials=trials)
        finally:
            runner.close()
        return scene

    pf = protocol_with_overrides(PAPER_PF, tmp_path, participants=4, sets=1)
    forget_idle_scenes()
    try:
        kept, fresh = tmp_path / "kept.db", tmp_path / "fresh.db"
        for db in (kept, fresh):
            init_study(db, pf, simulated=True, allow_unbalanced=True)
        first = run(kept, "S01", 3)
        assert teleop._IDLE_SCENES == [first]  # closed, kept connected for the next runner
        assert run(kept, "S02", 3) is first
        forget_idle_scenes()
        assert run(fresh, "S02", 3) is not first
        assert len(samples(kept, "S02")) > 100
        assert samples(kept, "S02") == samples(fresh, "S02")
    finally:
        forget_idle_scenes()

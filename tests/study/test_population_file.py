"""`study dry-run --population FILE`: a population (e.g. a calibrated one) runs the whole study."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pytest
from typer.testing import CliRunner

from study.cli import app
from study.config.protocol import load_protocol
from study.runtime.dryrun import participant_traits, protocol_with_overrides
from tests.study.conftest import PAPER_PROTOCOL

cli = CliRunner()
SLOW_AND_CAREFUL = """# what study calibrate writes
[simulation.population]
preferred_speed_m_s = { mean = 0.03, sd = 0.001, min = 0.029, max = 0.031, distribution = "normal" }
obstacle_margin_m = { mean = 0.07, sd = 0.001, min = 0.068, max = 0.072, distribution = "normal" }
"""


def population(tmp_path: Path, text: str = SLOW_AND_CAREFUL) -> Path:
    path = tmp_path / "population.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_the_file_s_traits_replace_the_protocol_s_and_the_rest_stay(tmp_path: Path) -> None:
    # the other traits keep their distributions (each participant's draws may differ: the
    # traits come from one stream in a fixed order)
    import tomllib

    paper = load_protocol(PAPER_PROTOCOL)
    tables = tomllib.loads(SLOW_AND_CAREFUL)["simulation"]["population"]
    pf = protocol_with_overrides(paper, tmp_path, population=tables)
    assert pf.hash != paper.hash
    spec = json.loads(pf.canonical_json)["simulation"]["population"]
    assert spec["preferred_speed_m_s"]["mean"] == 0.03
    assert (
        spec["reaction_delay_s"]
        == json.loads(paper.canonical_json)["simulation"]["population"]["reaction_delay_s"]
    )
    for code in ("S01", "S02", "S03"):
        traits = participant_traits(pf, code)
        assert 0.029 <= traits.preferred_speed_m_s <= 0.031
        assert 0.068 <= traits.obstacle_margin_m <= 0.072
    assert "simulation.population: obstacle_margin_m, preferred_speed_m_s" in pf.toml_text


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[population]\nx = 1\n", "a population file holds one table, [simulation.population]"),
        (SLOW_AND_CAREFUL + "[design]\nsets = 1\n", "it also holds design"),
        ("[simulation.population\n", "TOML syntax"),
        (
            SLOW_AND_CAREFUL.replace("mean = 0.03,", "mean = -1.0,"),
            "simulation.population",
        ),
        (
            "[simulation.population]\nno_such_trait = { mean = 1.0 }\n",
            "no_such_trait",
        ),
    ],
)
def test_a_bad_population_file_is_one_line(tmp_path: Path, text: str, message: str) -> None:
    done = cli.invoke(
        app,
        ["dry-run", "--population", str(population(tmp_path, text)), "--out", str(tmp_path / "o")],
    )
    assert done.exit_code == 2, done.output
    lines = done.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], done.output
    assert not (tmp_path / "o" / "study.db").exists()


def test_a_missing_population_file(tmp_path: Path) -> None:
    done = cli.invoke(
        app, ["dry-run", "--population", str(tmp_path / "none.toml"), "--out", str(tmp_path)]
    )
    assert done.exit_code == 2 and "no such population file" in done.output


@pytest.mark.slow
def test_a_dry_run_runs_the_population_of_the_file(tmp_path: Path) -> None:
    out = tmp_path / "out"
    args = ["dry-run", "--participants", "4", "--sets", "1", "--out", str(out), "--no-analysis",
            "--population", str(population(tmp_path))]  # fmt: skip
    done = cli.invoke(app, args)
    assert done.exit_code == 0, done.output
    stored = load_protocol(out / "protocol.toml")
    assert stored.protocol.simulation.population["preferred_speed_m_s"]["mean"] == 0.03
    with sqlite3.connect(out / "study.db") as conn:
        (hash_,) = conn.execute("SELECT protocol_hash FROM studies").fetchone()
        mean_speed = conn.execute(
            "SELECT avg(sqrt(cmd_vx * cmd_vx + cmd_vy * cmd_vy)) FROM samples"
            " JOIN trials ON trials.id = samples.trial_id WHERE trials.method = 'DC'"
            " AND sqrt(user_vx * user_vx + user_vy * user_vy) > 0.005"
        ).fetchone()[0]
    assert hash_ == stored.hash
    # slow participants: DC's commanded speed while moving stays near their 3 cm/s
    assert 0.015 < mean_speed < 0.04
    # resuming with the same file is the same study; without it, another one
    assert cli.invoke(app, args).exit_code == 0
    other = cli.invoke(app, args[:-2])
    assert other.exit_code != 0 and "another" in other.output.lower(), other.output

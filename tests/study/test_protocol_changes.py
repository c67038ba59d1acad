"""Protocol changes mid-study: what may change, what may not, and an accepted change in full.

Through ``study run`` as the experimenter meets it (typer's CliRunner), on a
study initialised from a copy of the paper's protocol (`study_db`).
"""

from __future__ import annotations

import json
import sqlite3

import pytest
from typer.testing import CliRunner

import ngsc
from study.cli import app
from study.config.protocol import (
    CHANGEABLE_FIELDS,
    allowed_protocol_changes,
    check_protocol_change,
    is_changeable,
    load_protocol,
    parse_protocol_text,
)
from study.runtime import registry
from study.runtime.scripted import ScriptedRunner
from study.runtime.session import study_status
from tests.study.conftest import mutate

cli = CliRunner()

LABEL = ('NG = "Mode B"', 'NG = "Mode X"')
SETS = ("sets = 3", "sets = 1")
#: the inline practice environment's obstacle, 2 cm further along x
OBSTACLE = ("obstacle = { x_m = 0.30,", "obstacle = { x_m = 0.32,")
TIMEOUT = ("trial_timeout_s = 60.0", "trial_timeout_s = 2.0")


def _run(db, code="P01", *extra: str, runner: str = "scripted"):
    args = ["run", "--participant", code, "--db", str(db), "--runner", runner]
    return cli.invoke(app, [*args, "--max-trials", "1", "--allow-scripted", *extra])


def _one_line(result) -> str:
    """The one line of a refusal (beside the scripted runner's warning, which comes first)."""
    assert "Traceback" not in result.output
    lines = result.stderr.strip().splitlines()
    lines = [line for line in lines if not line.startswith("warning: scripted runner:")]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    return lines[0]


def _rows(db, sql: str) -> list[tuple]:
    with sqlite3.connect(db) as conn:
        return conn.execute(sql).fetchall()


def _statuses(db) -> set[str]:
    return {s for (s,) in _rows(db, "SELECT DISTINCT status FROM trials")}


def test_the_lists_of_what_may_change(paper, paper_text) -> None:
    def changed(*pairs: tuple[str, str]):
        text = paper_text
        for old, new in pairs:
            text = mutate(text, old, new)
        return parse_protocol_text(text, "/changed.toml")

    assert check_protocol_change(paper, paper) == []
    assert check_protocol_change(paper, changed(LABEL)) == ["labels.NG: 'Mode B' -> 'Mode X'"]
    assert check_protocol_change(paper, changed(SETS)) == ["design.sets: 3 -> 1"]
    assert check_protocol_change(paper, changed(OBSTACLE)) == [
        "environments[0].obstacle.x_m: 0.3 -> 0.32"
    ]
    several = changed(LABEL, SETS, ("alpha_max = 0.7", "alpha_max = 0.5"), TIMEOUT)
    assert check_protocol_change(paper, several) == [  # in the canonical JSON's (sorted) order
        "controllers.blending.alpha_max: 0.7 -> 0.5",
        "design.sets: 3 -> 1",
        "labels.NG: 'Mode B' -> 'Mode X'",
    ]
    assert allowed_protocol_changes(paper, several) == ["timing.trial_timeout_s: 60.0 -> 2.0"]
    stick = changed(
        ('device_name = "Extreme 3D"', 'device_name = "Thrustmaster"'),
        ("wz = { axis = 2, invert = true }", "wz = { axis = 3, invert = false }"),
        ('version = "1.4.0"', 'version = "1.4.1"'),
    )
    assert check_protocol_change(paper, stick) == []
    assert allowed_protocol_changes(paper, stick) == [
        "joystick.device_name: 'Extreme 3D' -> 'Thrustmaster'",
        "joystick.wz.axis: 2 -> 3",
        "joystick.wz.invert: True -> False",
        "version: '1.4.0' -> '1.4.1'",
    ]
    # what a deflection of the stick means is not the hardware: it may not change
    scale = changed(("max_speed_m_s = 0.1", "max_speed_m_s = 0.2"))
    assert check_protocol_change(paper, scale) == ["joystick.max_speed_m_s: 0.1 -> 0.2"]
    assert is_changeable("timing.trial_timeout_s") and is_changeable("joystick.vx.axis")
    assert not is_changeable("timing.control_rate_hz") and not is_changeable("joystick.deadzone")
    assert not is_changeable("versions")  # a prefix of a name is not the name
    assert "timing.trial_timeout_s" in CHANGEABLE_FIELDS


def test_a_builtin_environment_changed_in_ngsc_is_a_change(paper, monkeypatch) -> None:
    # ngsc's environments are not in the protocol's text or hash; their geometry still counts
    moved = _moved_e1()
    monkeypatch.setattr(ngsc, "STUDY_ENVIRONMENTS", {**ngsc.STUDY_ENVIRONMENTS, "E1": moved})
    now = load_protocol(paper.source_path)
    assert now.hash == paper.hash
    assert check_protocol_change(paper, now) == [
        f"environment E1: obstacle.x_m: {paper.environments['E1'].obstacle.x_m!r} ->"
        f" {moved.obstacle.x_m!r}"
    ]


def _moved_e1() -> ngsc.Environment:
    import dataclasses

    e1 = ngsc.STUDY_ENVIRONMENTS["E1"]
    obstacle = dataclasses.replace(e1.obstacle, x_m=e1.obstacle.x_m + 0.005)
    return dataclasses.replace(e1, obstacle=obstacle)


ISSUE_CASES = [
    ("label", [LABEL], ["labels.NG: 'Mode B' -> 'Mode X'"]),
    ("sets 3 -> 1", [SETS], ["design.sets: 3 -> 1"]),
    ("moved inline obstacle", [OBSTACLE], ["environments[0].obstacle.x_m: 0.3 -> 0.32"]),
    (
        "several at once, one of them allowed",
        [LABEL, SETS, ("augment_gain = 4.0", "augment_gain = 5.0"), TIMEOUT],
        [
            "controllers.fisher.augment_gain: 4.0 -> 5.0",
            "design.sets: 3 -> 1",
            "labels.NG: 'Mode B' -> 'Mode X'",
        ],
    ),
]


@pytest.mark.parametrize(("what", "edits", "listed"), ISSUE_CASES, ids=[c[0] for c in ISSUE_CASES])
def test_a_disallowed_change_is_refused_with_the_list(what, edits, listed, study_db) -> None:
    db, protocol = study_db
    assert _run(db).exit_code == 0  # a trial under the protocol as scheduled
    text = protocol.read_text()
    for old, new in edits:
        text = mutate(text, old, new)
    protocol.write_text(text)
    for flag in ((), ("--accept-protocol-change",)):
        result = _run(db, "P01", *flag)
        assert result.exit_code == 1, result.output
        line = _one_line(result)
        assert "changes what may not change mid-study: " + "; ".join(listed) + "." in line
        assert "even with --accept-protocol-change" in line
        assert "timing.trial_timeout_s" not in line.split("mid-study:")[1].split(". Only")[0]
    # nothing ran, nothing was recorded: the study still holds one protocol, one attempt
    assert len(_rows(db, "SELECT hash FROM protocols")) == 1
    assert _rows(db, "SELECT count(*) FROM trials WHERE status != 'planned'") == [(1,)]


def test_a_changed_builtin_environment_is_refused_at_run(study_db, monkeypatch) -> None:
    db, _ = study_db
    monkeypatch.setattr(ngsc, "STUDY_ENVIRONMENTS", {**ngsc.STUDY_ENVIRONMENTS, "E1": _moved_e1()})
    result = _run(db)
    assert result.exit_code == 1
    line = _one_line(result)
    assert "environment E1: obstacle.x_m:" in line
    assert "ngsc's built-in environments changed" in line
    assert _statuses(db) == {"planned"}


def test_an_allowed_change_takes_effect_in_the_next_trial_and_is_recorded(
    study_db, monkeypatch
) -> None:
    db, protocol = study_db
    specs = []

    class Slow(ScriptedRunner):
        """A slow scripted participant (about 23 s per practice trial), remembering its specs."""

        def run(self, spec, recorder):
            specs.append(spec)
            return super().run(spec, recorder)

    monkeypatch.setitem(registry.RUNNERS, "slow", lambda: Slow(speed_fraction=0.25))
    old = load_protocol(protocol)
    assert _run(db, runner="slow").exit_code == 0
    protocol.write_text(mutate(protocol.read_text(), *TIMEOUT))
    new = load_protocol(protocol)

    # without consent: refused, saying what changed and that it may change
    result = _run(db, runner="slow")
    assert result.exit_code == 1
    line = _one_line(result)
    assert "refusing to run under a changed protocol" in line
    assert "Changed (each may change mid-study): timing.trial_timeout_s: 60.0 -> 2.0." in line
    assert "--accept-protocol-change" in line
    assert len(specs) == 1

    result = _run(db, "P01", "--accept-protocol-change", runner="slow")
    assert result.exit_code == 0, result.output
    assert f"P01 now runs under protocol ngsc_2020 1.4.0 (hash {new.short_hash})" in result.stderr
    assert "changed: timing.trial_timeout_s: 60.0 -> 2.0" in result.stderr
    # the runner got the new timeout, and the trial ended by it
    assert [s.timeout_s for s in specs] == [60.0, 2.0]
    assert [s.protocol_hash for s in specs] == [old.hash, new.hash]
    attempts = _rows(
        db,
        "SELECT t.schedule_index, t.timeout_s, t.protocol_hash, t.outcome FROM trials t"
        " JOIN participants p ON p.id = t.participant_id"
        " WHERE p.code = 'P01' AND t.status = 'completed' ORDER BY t.started_at",
    )
    assert attempts == [(1, 60.0, old.hash, "success"), (2, 2.0, new.hash, "timeout")]
    # the study holds the new protocol's text and its environments
    stored = dict(_rows(db, "SELECT hash, toml_text FROM protocols"))
    assert set(stored) == {old.hash, new.hash}
    assert "trial_timeout_s = 2.0" in stored[new.hash]
    assert "trial_timeout_s = 60.0" in stored[old.hash]
    envs = _rows(
        db, f"SELECT name, spec FROM environments WHERE protocol_hash = '{new.hash}' ORDER BY name"
    )
    assert [n for n, _ in envs] == sorted(new.environments)
    practice = json.loads(dict(envs)["practice"])
    assert practice["obstacle"]["x_m"] == new.environments["practice"].obstacle.x_m

    # a resume needs no flag again: P01 runs under the accepted version now
    result = _run(db, runner="slow")
    assert result.exit_code == 0, result.output
    assert specs[-1].timeout_s == 2.0 and specs[-1].protocol_hash == new.hash
    # going back to the old file is a change from the current protocol: consent again
    protocol.write_text(mutate(protocol.read_text(), TIMEOUT[1], TIMEOUT[0]))
    result = _run(db, runner="slow")
    assert result.exit_code == 1
    assert "timing.trial_timeout_s: 2.0 -> 60.0" in _one_line(result)
    # another participant is still under the scheduled protocol: it runs it without a flag
    assert _run(db, "P02", runner="slow").exit_code == 0
    assert specs[-1].timeout_s == 60.0 and specs[-1].protocol_hash == old.hash

    # study status: who ran and runs under which version
    st = study_status(db)
    assert [v.hash for v in st.protocols] == [old.hash, new.hash]
    first, second = st.protocols
    assert first.changes == () and second.changes == ("timing.trial_timeout_s: 60.0 -> 2.0",)
    assert "P01" in first.scheduled and second.scheduled == ()
    assert first.ran == ("P01", "P02") and second.ran == ("P01",)
    assert second.current == ("P01",) and "P01" not in first.current and "P02" in first.current
    by_code = {p.code: p for p in st.participants}
    assert by_code["P01"].current_protocol_hash == new.hash
    assert by_code["P01"].protocol_hash == old.hash  # the one it was scheduled under
    assert by_code["P01"].completed_by_protocol == {old.hash: 1, new.hash: 2}
    assert by_code["P02"].current_protocol_hash == old.hash
    assert cli.invoke(app, ["status", "--db", str(db)]).exit_code == 0


def test_a_change_in_another_file_is_resumed_from_that_file(study_db, tmp_path) -> None:
    db, protocol = study_db
    other = tmp_path / "ngsc_2020_longer.toml"
    other.write_text(
        mutate(protocol.read_text(), "trial_timeout_s = 60.0", "trial_timeout_s = 90.0")
    )
    assert _run(db, "P03", "--protocol", str(other), "--accept-protocol-change").exit_code == 0
    # `study run` without --protocol reads the file of the participant's current protocol
    result = _run(db, "P03")
    assert result.exit_code == 0, result.output
    timeouts = _rows(
        db,
        "SELECT t.timeout_s FROM trials t JOIN participants p ON p.id = t.participant_id"
        " WHERE p.code = 'P03' AND t.status = 'completed' ORDER BY t.started_at",
    )
    assert timeouts == [(90.0,), (90.0,)]
    # the original file, unchanged, is now a change for P03 (and only for P03)
    result = _run(db, "P03", "--protocol", str(protocol))
    assert result.exit_code == 1
    assert "timing.trial_timeout_s: 90.0 -> 60.0" in _one_line(result)
    assert _run(db, "P04", "--protocol", str(protocol)).exit_code == 0

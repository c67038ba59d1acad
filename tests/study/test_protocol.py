"""Protocol loading: the paper's file, the hash, and one-line refusals of bad files."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

import ngsc
from ngsc.task import TaskRules
from study.cli import app
from study.config.protocol import load_protocol
from study.errors import ProtocolError
from study.sim.scene import SceneConfig
from tests.study.conftest import mutate


def test_paper_protocol_matches_the_paper(paper) -> None:
    p = paper.protocol
    assert p.design.participants == 16
    assert p.design.methods == ["DC", "NG", "LB", "OA"]
    assert p.design.environments == ["E1", "E2", "E3", "E4"]
    assert p.design.sets == 3 and p.design.episodes_per_set == 16
    assert p.timing.control_rate_hz == 30.0
    assert p.timing.trial_timeout_s > 0
    assert p.practice.trials_per_method >= 1
    assert all(p.environment(n) == ngsc.STUDY_ENVIRONMENTS[n] for n in p.design.environments)
    assert isinstance(p.controllers.params(), ngsc.ControllerParams)
    assert len(paper.hash) == 64


def test_hash_ignores_comments_and_follows_values(paper_text, write_protocol) -> None:
    base = load_protocol(write_protocol(paper_text, "a.toml"))
    commented = load_protocol(write_protocol("# a new comment\n" + paper_text, "b.toml"))
    changed = load_protocol(
        write_protocol(mutate(paper_text, "alpha_max = 0.7", "alpha_max = 0.6"), "c.toml")
    )
    assert commented.hash == base.hash
    assert changed.hash != base.hash


def test_missing_controller_tables_take_ngsc_defaults(paper_text, write_protocol) -> None:
    start = paper_text.index("[controllers.fisher]")
    end = paper_text.index("[controllers.beliefs]")
    pf = load_protocol(write_protocol(paper_text[:start] + paper_text[end:]))
    assert pf.protocol.controllers.params().fisher == ngsc.FisherParams()
    assert pf.protocol.controllers.params().natural_gradient == ngsc.NaturalGradientParams()


def test_ng_settings_reach_the_controller_and_change_the_hash(paper, paper_text, write_protocol):
    text = mutate(paper_text, 'speed_law = "metric"', 'speed_law = "user"')
    text = mutate(text, 'augment_mode = "points"', 'augment_mode = "targets"')
    text = mutate(text, 'sampling = "polar"', 'sampling = "gaussian"')
    pf = load_protocol(write_protocol(text))
    assert pf.controller_params.natural_gradient.speed_law == "user"
    assert pf.controller_params.fisher.augment_mode == "targets"
    assert pf.controller_params.fisher.sampling == "gaussian"
    assert paper.controller_params.natural_gradient.speed_law == "metric"
    assert pf.hash != paper.hash
    controller = ngsc.make_controller("NG", pf.controller_params, ngsc.AnalyticExpert())
    assert controller.params.natural_gradient.speed_law == "user"


def test_task_and_display_defaults_are_the_task_core_and_scene_defaults(
    paper, paper_text, write_protocol
) -> None:
    from study.config.protocol import Task
    from study.sim.camera import Camera

    rule = TaskRules()
    assert (Task().grasp_radius_m, Task().place_radius_m) == (
        rule.grasp_radius_m,
        rule.place_radius_m,
    )
    assert Task().grasp_yaw_tolerance_rad is None
    assert rule.grasp_yaw_tolerance_rad is None
    # the rules every trial runs by: the [task] table with the timing's timeout
    assert paper.task_rules == TaskRules(timeout_s=paper.protocol.timing.trial_timeout_s)
    # one camera type: the protocol's [display] is the scene's camera
    cam = Camera()
    assert (cam.distance_m, cam.yaw_deg, cam.pitch_deg) == (0.5, -90.0, -65.0)
    assert cam.target_world_m == [0.52, 0.0, 0.0] and cam.arm_opacity == 0.1
    assert SceneConfig().camera == cam
    # the paper's file writes the defaults out; without the tables they are the same
    assert paper.protocol.task == Task() and paper.protocol.display == Camera()
    start, end = paper_text.index("[task]"), paper_text.index("[practice]")
    text = paper_text[:start] + paper_text[end:]
    start, end = text.index("[display]"), text.index("[controllers]")
    bare = load_protocol(write_protocol(text[:start] + text[end:]))
    assert bare.hash == paper.hash
    # and they are hashed: what participants see and the grasp rule are part of the study
    wider = mutate(paper_text, "grasp_radius_m = 0.02", "grasp_radius_m = 0.03")
    assert load_protocol(write_protocol(wider, "w.toml")).hash != paper.hash
    closer = mutate(paper_text, "camera_distance_m = 0.5", "camera_distance_m = 0.7")
    assert load_protocol(write_protocol(closer, "c.toml")).hash != paper.hash


# (description, old text, new text, what the one-line error must name)
BAD_FILES = [
    ("missing field", "participants = 16\n", "", "design.participants: required field"),
    ("wrong type", "control_rate_hz = 30.0", 'control_rate_hz = "30"', "timing.control_rate_hz"),
    ("bool for int", "participants = 16", "participants = true", "design.participants"),
    ("unknown method", '"LB", "OA"]', '"LB", "XX"]', "design.methods: unknown method 'XX'"),
    ("duplicate method", '"LB", "OA"]', '"LB", "DC"]', "design.methods: duplicate method 'DC'"),
    (
        "duplicate environment",
        '["E1", "E2", "E3", "E4"]',
        '["E1", "E2", "E2", "E4"]',
        "design.environments: duplicate environment 'E2'",
    ),
    ("unknown environment", '"E3", "E4"]', '"E3", "E9"]', "design.environments[3]"),
    ("negative rate", "control_rate_hz = 30.0", "control_rate_hz = -30.0", "control_rate_hz"),
    ("zero timeout", "trial_timeout_s = 60.0", "trial_timeout_s = 0", "timing.trial_timeout_s"),
    ("malformed TOML", "sets = 3", "sets = = 3", "TOML syntax"),
    ("unknown field", "control_rate_hz = 30.0", "control_rate_hz = 30.0\nrate = 1", "timing.rate"),
    ("missing label", 'OA = "Mode D"\n', "", "labels: no label for method OA"),
    ("label reveals", 'NG = "Mode B"', 'NG = "ng mode"', "labels.NG"),
    ("duplicate label", 'NG = "Mode B"', 'NG = "Mode A"', "labels.NG"),
    ("axes collide", "wz = { axis = 2", "wz = { axis = 1", "joystick: vy and wz both use axis 1"),
    ("ngsc range", "n_samples = 48", "n_samples = 2", "controllers.fisher: n_samples"),
    ("belief method", 'method = "distance"', 'method = "bayes"', "controllers.beliefs.method"),
    ("bad version", 'version = "1.2.0"', 'version = "one"', "version"),
    ("speed law", 'speed_law = "metric"', 'speed_law = "fast"', "controllers.natural_gradient"),
    ("sampling", 'sampling = "polar"', 'sampling = "sobol"', "controllers.fisher.sampling"),
    ("augment mode", 'augment_mode = "points"', 'augment_mode = "x"', "controllers.fisher"),
    ("ring size", "ring_points = 8", "ring_points = 7", "controllers.fisher: the polar design"),
    ("negative seed", "seed = 2020", "seed = -1", "seed"),
    ("inline overlap", "x_m = 0.36, y_m = 0.34", "x_m = 0.29, y_m = 0.21", "environments[0]"),
    ("misspelled section", "[practice]", "[practise]", "practice: required field is missing"),
    ("zero grasp radius", "grasp_radius_m = 0.02", "grasp_radius_m = 0.0", "task.grasp_radius_m"),
    ("huge place radius", "place_radius_m = 0.02", "place_radius_m = 2.0", "task.place_radius_m"),
    (
        "yaw tolerance too wide",
        "place_radius_m = 0.02",
        "place_radius_m = 0.02\ngrasp_yaw_tolerance_rad = 3.0",
        "task.grasp_yaw_tolerance_rad",
    ),
    (
        "camera looking up",
        "camera_pitch_deg = -65.0",
        "camera_pitch_deg = 30.0",
        "display.camera_pitch_deg",
    ),
    (
        "camera target of 2 numbers",
        "camera_target_world_m = [0.52, 0.0, 0.0]",
        "camera_target_world_m = [0.6, 0.0]",
        "display.camera_target_world_m",
    ),
    ("arm opacity 0", "arm_opacity = 0.1", "arm_opacity = 0.0", "display.arm_opacity"),
]


@pytest.mark.parametrize(("what", "old", "new", "names"), BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_bad_protocol_is_one_line_naming_the_field(
    what, old, new, names, paper_text, write_protocol
) -> None:
    path = write_protocol(mutate(paper_text, old, new))
    with pytest.raises(ProtocolError) as info:
        load_protocol(path)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: ")
    assert names in message

    result = CliRunner().invoke(app, ["schedule", "--protocol", str(path), "--csv", "x.csv"])
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and names in lines[0]
    assert result.stdout == ""


def test_missing_and_non_utf8_files(tmp_path) -> None:
    with pytest.raises(ProtocolError, match="file not found"):
        load_protocol(tmp_path / "nope.toml")
    latin = tmp_path / "latin.toml"
    latin.write_bytes(b'name = "caf\xe9"\n')
    with pytest.raises(ProtocolError, match="not UTF-8"):
        load_protocol(latin)
    result = CliRunner().invoke(app, ["init", "--protocol", str(tmp_path / "nope.toml")])
    assert result.exit_code == 2
    assert "file not found" in result.stderr

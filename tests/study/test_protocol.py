"""Protocol loading: the paper's file, the hash, and one-line refusals of bad files."""

from __future__ import annotations

import errno
import os

import pytest
from typer.testing import CliRunner

import ngsc
from ngsc.task import TaskRules
from study.cli import app
from study.config.protocol import load_protocol, parse_protocol_text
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


_F = "controllers.fisher"
_CAM = "display.camera_distance_m"
_IN = "must be in"
_FINITE = "must be a finite number"
_LINE = "must be one printable line"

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
    ("ngsc range", "n_samples = 48", "n_samples = 2", "controllers.fisher.n_samples"),
    ("belief method", 'method = "distance"', 'method = "bayes"', "controllers.beliefs.method"),
    ("bad version", 'version = "1.4.0"', 'version = "one"', "version"),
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
    # issue 15: bounds on every number (stated in the message), finite floats, printable labels
    (
        "gain 1e308",
        "augment_gain = 4.0",
        "augment_gain = 1e308",
        f"{_F}.augment_gain: {_IN} [0, 50]",
    ),
    ("gain inf", "augment_gain = 4.0", "augment_gain = inf", f"{_F}.augment_gain: {_FINITE}"),
    ("gain -inf", "augment_gain = 4.0", "augment_gain = -inf", f"{_F}.augment_gain: {_FINITE}"),
    (
        "n_samples 1e8",
        "n_samples = 48",
        "n_samples = 100000000",
        f"{_F}.n_samples: {_IN} [3, 256] (3 for a planar fit",
    ),
    ("n_samples as float", "n_samples = 48", "n_samples = 1e8", f"{_F}.n_samples"),
    ("ridge 1", "ridge = 1e-10", "ridge = 1.0", f"{_F}.ridge: {_IN} [0, 0.001]"),
    (
        "eigen floor 1e-300",
        "eigen_floor_per_m = 4.0",
        "eigen_floor_per_m = 1e-300",
        f"{_F}.eigen_floor_per_m: {_IN} [0.1, 100] 1/m",
    ),
    (
        "rationality nan",
        "rationality_per_m = 15.0",
        "rationality_per_m = nan",
        f"controllers.beliefs.rationality_per_m: {_FINITE}",
    ),
    (
        "alpha_max -inf",
        "alpha_max = 0.7",
        "alpha_max = -inf",
        f"controllers.blending.alpha_max: {_FINITE}",
    ),
    (
        "avoidance margin 1e308",
        "margin_m = 0.06",
        "margin_m = 1e308",
        f"controllers.avoidance.margin_m: {_IN} [0.001, 0.25] m",
    ),
    (
        "population sd 1e308",
        "reaction_delay_s = { mean = 0.25, sd = 0.05",
        "reaction_delay_s = { mean = 0.25, sd = 1e308",
        "simulation.population: reaction_delay_s: sd must be in [0, 2]",
    ),
    (
        "lognormal sd 1e308",
        "preferred_speed_m_s = { mean = 0.06, sd = 0.015",
        "preferred_speed_m_s = { mean = 0.06, sd = 1e308",
        "simulation.population: preferred_speed_m_s: a lognormal's sd must be at most 10",
    ),
    (
        "population mean nan",
        "reaction_delay_s = { mean = 0.25",
        "reaction_delay_s = { mean = nan",
        f"simulation.population.reaction_delay_s.mean: {_FINITE}",
    ),
    (
        "population max inf",
        "min = 0.15, max = 0.4",
        "min = 0.15, max = inf",
        f"simulation.population.reaction_delay_s.max: {_FINITE}",
    ),
    (
        "population bound outside the trait",
        "min = 0.15, max = 0.4",
        "min = 0.15, max = 1e308",
        "simulation.population: reaction_delay_s: bounds [0.15, 1e+308] must lie within [0.0, 2.0]",
    ),
    ("camera distance 1e308", "camera_distance_m = 0.5", "camera_distance_m = 1e308", _CAM),
    (
        "camera distance 1e-300",
        "camera_distance_m = 0.5",
        "camera_distance_m = 1e-300",
        f"{_CAM}: {_IN} [0.05, 5] m",
    ),
    (
        "camera target nan",
        "camera_target_world_m = [0.52, 0.0, 0.0]",
        "camera_target_world_m = [0.52, nan, 0.0]",
        f"display.camera_target_world_m[1]: {_FINITE}",
    ),
    (
        "camera target 1e308",
        "camera_target_world_m = [0.52, 0.0, 0.0]",
        "camera_target_world_m = [1e308, 0.0, 0.0]",
        f"display.camera_target_world_m[0]: {_IN} [-2, 2] m",
    ),
    (
        "camera yaw inf",
        "camera_yaw_deg = -90.0",
        "camera_yaw_deg = inf",
        f"display.camera_yaw_deg: {_FINITE}",
    ),
    (
        "obstacle radius 1e308",
        "y_m = 0.20, radius_m = 0.025",
        "y_m = 0.20, radius_m = 1e308",
        f"environments[0].obstacle.radius_m: {_IN} [0.005, 0.1] m",
    ),
    (
        "obstacle radius 1e-300",
        "y_m = 0.20, radius_m = 0.025",
        "y_m = 0.20, radius_m = 1e-300",
        f"environments[0].obstacle.radius_m: {_IN} [0.005, 0.1] m",
    ),
    (
        "obstacle height 1e308",
        "radius_m = 0.025, height_m = 0.3",
        "radius_m = 0.025, height_m = 1e308",
        f"environments[0].obstacle.height_m: {_IN} [0.001, 0.5] m",
    ),
    (
        "object off the table",
        "{ x_m = 0.14, y_m = 0.30",
        "{ x_m = 1e308, y_m = 0.30",
        f"environments[0].objects[0].x_m: {_IN} [0, 0.5] m (the table's workspace)",
    ),
    (
        "start yaw nan",
        "yaw_rad = 1.5707963267948966",
        "yaw_rad = nan",
        f"environments[0].start.yaw_rad: {_FINITE}",
    ),
    (
        "label newline",
        'NG = "Mode B"',
        'NG = "Mode\\nB"',
        f"labels.NG: {_LINE}: character 5 is a line break",
    ),
    (
        "label escape code",
        'NG = "Mode B"',
        'NG = "\\u001b[31mMode B"',
        f"labels.NG: {_LINE}: character 1 is an escape",
    ),
    (
        "label bidi override",
        'NG = "Mode B"',
        'NG = "Mode \\u202eB"',
        f"labels.NG: {_LINE}: character 6 is U+202E",
    ),
    ("label trailing space", 'NG = "Mode B"', 'NG = "Mode B "', "labels.NG: must not begin or end"),
    (
        "label too long",
        'NG = "Mode B"',
        f'NG = "{"B" * 65}"',
        "labels.NG: must be 1 to 64 characters",
    ),
    ("label empty", 'NG = "Mode B"', 'NG = ""', "labels.NG: must be 1 to 64 characters, got 0"),
    (
        "title tab",
        'title = "Natural',
        'title = "\\tNatural',
        f"title: {_LINE}: character 1 is a tab",
    ),
    (
        "device name bell",
        'device_name = "Extreme 3D"',
        'device_name = "Extreme\\u0007 3D"',
        f"joystick.device_name: {_LINE}",
    ),
    (
        "stick speed 1e-300",
        "max_speed_m_s = 0.1",
        "max_speed_m_s = 1e-300",
        f"joystick.max_speed_m_s: {_IN} [0.005, 1] m/s",
    ),
    ("deadzone nan", "deadzone = 0.1", "deadzone = nan", f"joystick.deadzone: {_FINITE}"),
    (
        "rate 1e-300",
        "control_rate_hz = 30.0",
        "control_rate_hz = 1e-300",
        f"timing.control_rate_hz: {_IN} [1, 1000] Hz",
    ),
    (
        "timeout 1e308",
        "trial_timeout_s = 60.0",
        "trial_timeout_s = 1e308",
        f"timing.trial_timeout_s: {_IN} [1, 3600] s",
    ),
    (
        "grasp radius 1e-300",
        "grasp_radius_m = 0.02",
        "grasp_radius_m = 1e-300",
        f"task.grasp_radius_m: {_IN} [0.001, 0.1] m",
    ),
    (
        "seed 2^64",
        "seed = 2020",
        "seed = 18446744073709551616",
        f"seed: {_IN} [0, 9223372036854775807]",
    ),
    ("version of 40 digits", 'version = "1.4.0"', f'version = "1.{"2" * 40}"', "version"),
    (
        "nested 40 deep",
        "seed = 2020",
        "seed = 2020\nx = " + "[" * 40 + "]" * 40,
        "x[0][0]...: nested deeper than 16 levels",
    ),
    (
        "nested 5000 deep",
        "seed = 2020",
        "seed = 2020\nx = " + "[" * 5000 + "]" * 5000,
        "TOML nested too deeply",
    ),
    (
        "escape code in a label's key",
        'OA = "Mode D"',
        'OA = "Mode D"\n"\\u001b[2J" = "Mode E"',
        "labels: label for a method not in design.methods: '\\x1b[2J'",
    ),
    (
        "escape code in an unknown key",
        "control_rate_hz = 30.0",
        'control_rate_hz = 30.0\n"\\u001b[2J" = 1',
        "timing.'\\x1b[2J': unknown field",
    ),
    (
        "nested tables 40 deep",
        "seed = 2020",
        "seed = 2020\nx = " + "{a = " * 40 + "1" + "}" * 40,
        "x.a.a...: nested deeper than 16 levels",
    ),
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
    assert "\x1b" not in message  # what the file holds is quoted, never sent to the terminal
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


def _special_file(kind: str, tmp_path, paper_text: str):
    """A protocol path that is not a plain small TOML file, and what its one line must say."""
    path = tmp_path / f"{kind}.toml"
    if kind == "fifo":
        os.mkfifo(path)  # no writer: a plain open() would hang
        return path, "is a FIFO (named pipe), not a regular protocol file"
    if kind == "dev-zero-link":
        path.symlink_to("/dev/zero")  # endless: a plain read would fill the memory
        return path, "is a character device, not a regular protocol file"
    if kind == "directory":
        path.mkdir()
        return path, "is a directory, not a protocol file"
    if kind == "huge":
        path.write_bytes(b"# padding\n" * 200_000)
        return path, "larger than 1 MiB; a protocol file is a few kB"
    if kind == "unreadable":
        path.write_text(paper_text, encoding="utf-8")
        path.chmod(0)
        return path, "cannot read: Permission denied"
    raise AssertionError(kind)


SPECIAL_FILES = ["fifo", "dev-zero-link", "directory", "huge", "unreadable"]


@pytest.mark.parametrize("kind", SPECIAL_FILES)
def test_a_path_that_is_not_a_regular_small_file_is_one_line(
    kind, tmp_path, paper_text, monkeypatch
) -> None:
    path, says = _special_file(kind, tmp_path, paper_text)
    if kind == "unreadable" and os.geteuid() == 0:
        # root reads a file without permissions: the kernel's refusal, injected
        real_open = os.open

        def refusing_open(name, flags, *args, **kwargs):
            if os.fspath(name) == os.fspath(path):
                raise PermissionError(errno.EACCES, "Permission denied", os.fspath(name))
            return real_open(name, flags, *args, **kwargs)

        monkeypatch.setattr(os, "open", refusing_open)
    with pytest.raises(ProtocolError) as info:
        load_protocol(path)
    assert str(info.value) == f"{path}: {says}"
    # `study init` reads the protocol before it touches the database
    db = tmp_path / "study.db"
    result = CliRunner().invoke(app, ["init", "--protocol", str(path), "--db", str(db)])
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    if kind == "directory":
        return  # click refuses it first, as a usage error (dir_okay=False): the CLI's wording
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and says in lines[0], result.stderr


def test_a_utf8_bom_is_accepted_and_dropped(paper, paper_text, tmp_path) -> None:
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + paper_text.encode("utf-8"))
    pf = load_protocol(path)
    assert pf.hash == paper.hash
    assert pf.toml_text == paper_text  # stored without the mark
    # a mark anywhere but at the start is still an error, with its place
    path.write_bytes(paper_text.encode("utf-8") + b"\n\xef\xbb\xbfx = 1\n")
    with pytest.raises(ProtocolError, match="TOML syntax"):
        load_protocol(path)


def test_the_paper_protocol_keeps_its_hash(paper) -> None:
    # the bounds validate values and change none: the hash every study stored stays
    assert paper.hash.startswith("35233dfc878f")


def _without_new_behaviours(paper_text: str) -> str:
    """The text as 1.3.0 had it: the population without the traits 1.4.0 added."""
    start = paper_text.index("# What people do beyond the shortest way (1.4.0)")
    end = paper_text.index("[questionnaires]")
    old = paper_text[:start] + paper_text[end:]
    return old.replace('version = "1.4.0"', 'version = "1.3.0"')


def test_protocol_1_3_0_keeps_its_hash(paper_text) -> None:
    # 1.3.0 listed only the traits it knew: written so, it hashes as it did then
    old = _without_new_behaviours(paper_text)
    assert parse_protocol_text(old, "ngsc_2020.toml").hash.startswith("039198b92be4")


def test_protocol_1_2_0_keeps_its_hash(paper_text) -> None:
    # 1.2.0 had no questionnaires: a protocol without the table hashes as it did then
    old = _without_new_behaviours(paper_text)
    start = old.index("[questionnaires]")
    end = old.index("# The practice environment")
    old = old[:start] + old[end:]
    old = old.replace('version = "1.3.0"', 'version = "1.2.0"')
    assert parse_protocol_text(old, "ngsc_2020.toml").hash.startswith("202ffdca62cf")


def _numeric_schemas(schema: dict, where: str):
    """(where, schema) of every number or integer in a JSON schema, through anyOf and arrays."""
    kind = schema.get("type")
    if kind in ("number", "integer"):
        yield where, schema
    elif kind == "array" and "items" in schema:
        yield from _numeric_schemas(schema["items"], f"{where}[]")
    for option in schema.get("anyOf", []):
        yield from _numeric_schemas(option, where)


def test_every_number_of_the_schema_has_a_range() -> None:
    from study.config.protocol import EXTRA_BOUNDS, Protocol

    schema = Protocol.model_json_schema(by_alias=True)
    unbounded = []
    for name, model in schema["$defs"].items():
        for field, prop in model.get("properties", {}).items():
            for where, number in _numeric_schemas(prop, f"{name}.{field}"):
                low = "minimum" in number or "exclusiveMinimum" in number
                high = "maximum" in number or "exclusiveMaximum" in number
                if not (low and high):
                    unbounded.append(where)
    # the camera's target lives in study.sim.camera; the protocol bounds it in EXTRA_BOUNDS
    assert unbounded == ["Camera.camera_target_world_m[]"]
    assert "display.camera_target_world_m" in EXTRA_BOUNDS
    top = schema["properties"]
    assert top["seed"]["minimum"] == 0 and top["seed"]["maximum"] == 2**63 - 1
    fisher = schema["$defs"]["FisherParamsSpec"]["properties"]
    assert (fisher["n_samples"]["minimum"], fisher["n_samples"]["maximum"]) == (3, 256)
    assert "in [3, 256]" in fisher["n_samples"]["description"]
    assert top["labels"]["additionalProperties"]["maxLength"] == 64


def test_every_numeric_ngsc_setting_has_a_protocol_range() -> None:
    import dataclasses
    import typing

    from study.config.protocol import CONTROLLER_BOUNDS

    for cls, bounds in CONTROLLER_BOUNDS.items():
        hints = typing.get_type_hints(cls)
        numeric = {f.name for f in dataclasses.fields(cls) if hints[f.name] in (int, float)}
        assert numeric == set(bounds), cls.__name__
        default = cls()
        for name, bound in bounds.items():
            assert bound.contains(getattr(default, name)), f"{cls.__name__}.{name}"

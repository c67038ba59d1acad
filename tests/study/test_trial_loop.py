"""Headless trials with the scripted device: every method in every environment, data vs scene."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

import ngsc
from ngsc.task import TaskRules
from study.config.protocol import load_protocol, parse_protocol_text
from study.devices.base import DeviceAction, Observation
from study.devices.scripted import GoalSeeker, ScriptedDevice
from study.errors import TrialAborted
from study.record import database, schema
from study.record.recorder import TrialRecorder
from study.runtime.runner import TrialSpec
from study.runtime.session import init_study
from study.runtime.teleop import PyBulletRunner, make_policy, make_runner, trial_caption
from study.runtime.trial_loop import LoopConfig, run_trial
from study.sim.scene import Scene, SceneConfig

REPO = Path(__file__).resolve().parents[2]
from tests.study.conftest import run_scheduled  # noqa: E402

PAPER = load_protocol(REPO / "protocols" / "ngsc_2020.toml")


class MemoryRecorder(TrialRecorder):
    """A recorder without a database: the buffers are what a trial would write."""

    def __init__(self) -> None:
        super().__init__(None, 1)

    def rows(self) -> list[dict]:
        return [dict(zip(schema.SAMPLE_COLUMN_NAMES, r, strict=True)) for r in self.samples]


@pytest.fixture(scope="module")
def scene():
    with Scene(SceneConfig(gui=False)) as s:
        yield s


def _spec(method: str, env: ngsc.Environment) -> TrialSpec:
    p = PAPER.protocol
    return TrialSpec(
        trial_id=1,
        participant="S01",
        schedule_index=5,
        schedule_length=52,
        set_index=1,
        block_index=1,
        episode_index=1,
        attempt=1,
        practice=False,
        method=method,
        method_label=p.label(method),
        environment=env,
        controller_params=p.controllers.params(),
        robot_policy="analytic",
        controller_seed=3,
        control_rate_hz=p.timing.control_rate_hz,
        joystick=p.joystick,
        protocol_hash=PAPER.hash,
        rules=PAPER.task_rules,
        camera=p.display,
    )


ENVS = [PAPER.protocol.environment(n) for n in PAPER.protocol.environment_names()]


@pytest.mark.parametrize("method", PAPER.protocol.design.methods)
@pytest.mark.parametrize("env", ENVS, ids=lambda e: e.name)
def test_scripted_trial_succeeds_and_the_samples_match_the_scene(
    scene: Scene, method: str, env: ngsc.Environment
) -> None:
    runner = PyBulletRunner(device_kind="scripted", gui=False)
    runner.scene = scene
    rec = MemoryRecorder()
    outcome = runner.run(_spec(method, env), rec)
    assert outcome.outcome == "success"
    s = rec.rows()
    kinds = [e["kind"] for e in rec.events]
    assert kinds.count("grasp") == 1 and kinds.count("release") == 1
    grasp = next(e for e in rec.events if e["kind"] == "grasp")
    assert json.loads(grasp["detail"])["target"] is True
    release = next(e for e in rec.events if e["kind"] == "release")
    assert json.loads(release["detail"])["success"] is True
    # the object stands where the gripper released it, within the place radius
    final = scene.object_positions()[env.target_index]
    assert math.dist(final, env.place.center) <= 0.02
    assert final == pytest.approx([s[-1]["x_m"], s[-1]["y_m"]], abs=1e-9)
    # the logged path is what the arm reached: continuous, inside the workspace
    path = np.array([[r["x_m"], r["y_m"]] for r in s])
    steps = np.hypot(*np.diff(path, axis=0).T)
    assert steps.max() <= PAPER.protocol.joystick.max_speed_m_s / 30.0 + 1e-3
    assert bool(np.all(ngsc.TABLE_WORKSPACE.contains(path)))
    # phases and grasp flags follow the events; every column is filled
    grasp_t = grasp["t_s"]
    for r in s:
        assert r["grasped"] == (r["t_s"] > grasp_t)
        assert r["phase"] == ("place" if r["grasped"] else "pick")
        d = float(ngsc.signed_distance(np.array([r["x_m"], r["y_m"]]), env.obstacle))
        assert r["obstacle_distance_m"] == pytest.approx(d)
        assert len(json.loads(r["beliefs"])) == (1 if r["grasped"] else len(env.objects))
    assert s[0]["loop_period_s"] is None and all(r["loop_period_s"] > 0 for r in s[1:])
    if method in ("NG", "LB"):
        assert all(r["robot_vx"] is not None for r in s)
    if method == "LB":
        assert max(r["alpha"] for r in s) > 0
    assert outcome.duration_s == pytest.approx(s[-1]["t_s"] - s[0]["t_s"])


def _loop(scene: Scene, script, timeout_s: float = 2.0, unplugged=()) -> tuple:
    env = ngsc.STUDY_ENVIRONMENTS["E1"]
    scene.set_environment(env)
    rec = MemoryRecorder()
    device = ScriptedDevice(script, unplugged)
    out = run_trial(
        scene,
        device,
        ngsc.make_controller("DC"),
        env,
        rec,
        LoopConfig(rate_hz=30.0, rules=TaskRules(timeout_s=timeout_s), realtime=False),
    )
    return out, rec


def test_no_input_times_out_without_a_duration(scene: Scene) -> None:
    out, rec = _loop(scene, lambda obs: DeviceAction())
    assert out.outcome == "timeout" and out.duration_s is None
    assert len(rec.samples) == 60


def test_release_elsewhere_drops_the_object_and_the_trial_goes_on(scene: Scene) -> None:
    env = ngsc.STUDY_ENVIRONMENTS["E1"]
    seeker = GoalSeeker()
    dropped = {"done": False}

    def script(obs: Observation) -> DeviceAction:
        if obs.held == obs.target_index and not dropped["done"]:
            dropped["done"] = True
            return DeviceAction(grasp=True)  # release right after the grasp, far from green
        return seeker(obs)

    out, rec = _loop(scene, script, timeout_s=60.0)
    assert out.outcome == "success"
    releases = [json.loads(e["detail"]) for e in rec.events if e["kind"] == "release"]
    assert [r["success"] for r in releases] == [False, True]
    assert math.dist((releases[0]["x_m"], releases[0]["y_m"]), env.target.center) < 0.02


def test_the_goals_and_the_phase_start_follow_every_grasp_and_release(scene: Scene) -> None:
    # The loop builds the controller's context once per phase; each step's beliefs must
    # still be those of the objects where they stand now (the target dropped elsewhere
    # too) and of the phase's start. MaxEnt beliefs depend on both.
    env = ngsc.STUDY_ENVIRONMENTS["E1"]
    params = ngsc.ControllerParams(beliefs=ngsc.BeliefParams(method="maxent"))
    seeker = GoalSeeker()
    since_drop = {"steps": -1}

    def script(obs: Observation) -> DeviceAction:
        if obs.held == obs.target_index and since_drop["steps"] < 0:
            since_drop["steps"] = 0
            return DeviceAction(grasp=True)  # release right after the grasp, far from green
        if 0 <= since_drop["steps"] < 20:  # then back off a little before going back
            since_drop["steps"] += 1
            return DeviceAction(np.array([0.0, -0.05, 0.0]))
        return seeker(obs)

    reached = scene.set_environment(env)  # the pose the trial starts from, as the loop reaches it
    rec = MemoryRecorder()
    run_trial(
        scene,
        ScriptedDevice(script),
        ngsc.make_controller("DC", params),
        env,
        rec,
        LoopConfig(rate_hz=30.0, rules=TaskRules(timeout_s=60.0), realtime=False),
    )
    rows = rec.rows()
    events = [(e["kind"], e["t_s"], json.loads(e["detail"] or "{}")) for e in rec.events]
    triggers = [(t, d) for kind, t, d in events if kind in ("grasp", "release")]
    assert [k for k, _, _ in events if k in ("grasp", "release")] == [
        "grasp", "release", "grasp", "release"
    ]  # fmt: skip
    objects = env.object_positions()
    start = pose = reached[:2]  # each step's controller sees the pose the previous one reached
    checked = 0
    for k, r in enumerate(rows):
        done = [(t, d) for t, d in triggers if t < r["t_s"]]
        if done:
            t_last, last = done[-1]
            at = next(q for q in rows if q["t_s"] == t_last)
            start = np.array([at["x_m"], at["y_m"]])
            if "success" in last:  # a release: the object stands where it was put down
                objects[last["object"]] = start
        goals = env.place.center[None, :] if r["grasped"] else objects
        expected = ngsc.beliefs.maxent_beliefs(pose, start, goals, params.beliefs)
        assert json.loads(r["beliefs"]) == pytest.approx(expected.tolist(), abs=1e-12), k
        pose = np.array([r["x_m"], r["y_m"]])
        checked += not r["grasped"] and bool(done)
    assert checked > 10  # steps of the pick phase after the drop were checked


def test_wrong_object_grasp_is_recorded(scene: Scene) -> None:
    env = ngsc.STUDY_ENVIRONMENTS["E1"]
    other = 1 - env.target_index
    state = {"n": 0}

    def script(obs: Observation) -> DeviceAction:
        d = obs.objects[other] - obs.gripper[:2]
        if obs.held is None and state["n"] == 0:
            if np.hypot(*d) < 0.005:
                state["n"] = 1
                return DeviceAction(grasp=True)
            v = d / np.hypot(*d) * min(0.1, np.hypot(*d) * 15)
            return DeviceAction(np.array([v[0], v[1], 0.0]))
        return DeviceAction()

    out, rec = _loop(scene, script, timeout_s=10.0)
    grasp = json.loads(next(e for e in rec.events if e["kind"] == "grasp")["detail"])
    assert grasp == {**grasp, "object": other, "target": False}
    assert out.outcome == "timeout"


def test_unplugged_pauses_and_replug_continues(scene: Scene) -> None:
    out, rec = _loop(scene, GoalSeeker(), timeout_s=60.0, unplugged=range(10, 20))
    kinds = [e["kind"] for e in rec.events]
    assert kinds.index("disconnect") < kinds.index("reconnect")
    assert out.outcome == "success"
    # no samples while unplugged: step times stay on the 30 Hz grid
    t = np.array([r["t_s"] for r in rec.rows()])
    assert np.diff(t) == pytest.approx(1 / 30)


def test_abort_while_unplugged_raises_trial_aborted(scene: Scene) -> None:
    calls = {"n": 0}

    class Abortable(ScriptedDevice):
        def get_action(self, observation):
            calls["n"] += 1
            if calls["n"] == 5:
                return DeviceAction(connected=False)
            if calls["n"] > 5:
                return DeviceAction(connected=False, abort=calls["n"] == 9)
            return DeviceAction()

    env = ngsc.STUDY_ENVIRONMENTS["E1"]
    scene.set_environment(env)
    rec = MemoryRecorder()
    with pytest.raises(TrialAborted, match="unplugged"):
        run_trial(
            scene,
            Abortable(lambda o: DeviceAction()),
            ngsc.make_controller("DC"),
            env,
            rec,
            LoopConfig(realtime=False),
        )
    assert [e["kind"] for e in rec.events] == ["disconnect"]


def test_closed_window_is_an_abort_with_a_reason(tmp_path: Path) -> None:
    runner = make_runner(device="scripted")
    runner.open()
    assert runner.scene is not None
    runner.scene.disconnect()  # what closing the window does to the client
    with pytest.raises(TrialAborted, match="window was closed"):
        runner.run(_spec("DC", ENVS[0]), MemoryRecorder())
    runner.close()


def test_session_with_the_pybullet_runner_stores_samples_and_events(tmp_path: Path) -> None:
    db = tmp_path / "s.db"
    init_study(db, PAPER)
    summary = run_scheduled(
        db, "P01", make_runner(device="scripted"), max_trials=5, allow_simulated_input=True
    )
    assert summary.completed == 5
    engine = database.open_engine(db)
    with Session(engine) as session:
        trials = session.scalars(select(schema.Trial).order_by(schema.Trial.schedule_index)).all()
        done = [t for t in trials if t.status == "completed"]
        assert [t.practice for t in done] == [True] * 4 + [False]
        assert all(t.outcome == "success" and t.runner == "pybullet-scripted" for t in done)
        assert all(t.n_samples > 10 for t in done)
    engine.dispose()


def test_policy_choice_falls_back_to_the_analytic_expert_with_a_message(monkeypatch) -> None:
    from ngsc import inference

    if inference.default_inference_path().exists():
        policy, name = make_policy("network")
        assert name == "network" and not isinstance(policy, ngsc.AnalyticExpert)

    def missing():
        raise ngsc.errors.WeightsError("policy inference file x does not exist")

    monkeypatch.setattr(inference, "load_default_policy", missing)
    messages: list[str] = []
    policy, name = make_policy("network", warn=messages.append)
    assert isinstance(policy, ngsc.AnalyticExpert) and name.startswith("analytic")
    assert "not available" in messages[0]
    assert make_policy("analytic")[1] == "analytic"


def test_caption_never_shows_the_method() -> None:
    spec = _spec("NG", ENVS[0])
    text = trial_caption(spec, (1, 48))
    assert text == "Trial 1 of 48" and "NG" not in text + spec.method_label


def test_the_runner_takes_the_task_rules_and_camera_from_the_spec(
    scene: Scene, monkeypatch
) -> None:
    import dataclasses

    import study.runtime.teleop as teleop
    from study.record.recorder import TrialOutcome
    from study.sim.camera import Camera

    seen: dict = {}

    def fake_run_trial(scene_, device, controller, env, recorder, config, keys=None, **kw):
        seen["config"] = config
        seen["camera"] = scene_.config.camera
        return TrialOutcome("timeout", None)

    monkeypatch.setattr(teleop, "run_trial", fake_run_trial)
    # the protocol's [task] and [display] tables become the spec's rules and camera
    text = PAPER.toml_text.replace(
        "grasp_radius_m = 0.02\nplace_radius_m = 0.02",
        "grasp_radius_m = 0.015\nplace_radius_m = 0.025\ngrasp_yaw_tolerance_rad = 0.4",
    )
    cam0 = PAPER.protocol.display  # the protocol's own values, whatever they are now
    text = text.replace(f"camera_distance_m = {cam0.distance_m}", "camera_distance_m = 0.7")
    text = text.replace(f"camera_yaw_deg = {cam0.yaw_deg}", "camera_yaw_deg = -80.0")
    text = text.replace(f"camera_pitch_deg = {cam0.pitch_deg}", "camera_pitch_deg = -75.0")
    text = text.replace(
        f"camera_target_world_m = {cam0.target_world_m}",
        "camera_target_world_m = [0.5, 0.1, 0.05]",
    )
    pf = parse_protocol_text(text, "/tmp/changed.toml")
    spec = dataclasses.replace(
        _spec("DC", ngsc.STUDY_ENVIRONMENTS["E2"]), rules=pf.task_rules, camera=pf.protocol.display
    )
    runner = PyBulletRunner(device_kind="scripted", gui=False)
    runner.scene = scene
    runner.run(spec, MemoryRecorder())
    config = seen["config"]
    assert (config.rules.grasp_radius_m, config.rules.place_radius_m) == (0.015, 0.025)
    assert config.rules.grasp_yaw_tolerance_rad == 0.4
    assert config.rules.timeout_s == PAPER.protocol.timing.trial_timeout_s
    cam = seen["camera"]
    assert isinstance(cam, Camera)
    assert (cam.distance_m, cam.yaw_deg, cam.pitch_deg) == (0.7, -80.0, -75.0)
    assert cam.target_world_m == [0.5, 0.1, 0.05]
    # the runner's own tolerance, when given, overrides the protocol's
    runner.grasp_yaw_tolerance_rad = 0.2
    runner.run(spec, MemoryRecorder())
    assert seen["config"].rules.grasp_yaw_tolerance_rad == 0.2


def test_a_grasp_radius_from_the_protocol_refuses_a_trigger_outside_it(scene: Scene) -> None:
    import dataclasses

    spec = dataclasses.replace(
        _spec("DC", ngsc.STUDY_ENVIRONMENTS["E1"]),
        rules=TaskRules(grasp_radius_m=0.001, timeout_s=8.0),
    )
    runner = PyBulletRunner(device_kind="scripted", gui=False)
    runner.scene = scene
    rec = MemoryRecorder()
    outcome = runner.run(spec, rec)
    # the scripted device pulls the trigger within 8 mm of the object: outside 1 mm
    notes = [e["detail"] for e in rec.events if e["kind"] == "note"]
    assert any("no object within 0.1 cm" in n for n in notes), notes
    assert not any(e["kind"] == "grasp" for e in rec.events)
    assert outcome.outcome == "timeout"


def test_the_start_screen_names_the_devices_own_trigger() -> None:
    """A keyboard pilot is told to press space, a joystick user to pull the trigger."""
    from study.devices.keyboard import KEY_WAS_TRIGGERED, KeyboardDevice

    class StubScene:
        def __init__(self) -> None:
            self.texts: list[str] = []

        def show_text(self, slot: str, text: str, **kwargs) -> None:
            self.texts.append(text)

        def keyboard_events(self) -> dict[int, int]:
            return {}

        def reset_camera(self) -> None:
            pass

    readings = iter([{}, {ord(" "): KEY_WAS_TRIGGERED}])
    device = KeyboardDevice(PAPER.protocol.joystick, lambda: next(readings))
    stub = StubScene()
    runner = PyBulletRunner(device_kind="keyboard", gui=False)
    # returns at the space press
    runner._start_screen(stub, device, _spec("DC", ngsc.STUDY_ENVIRONMENTS["E1"]))
    assert "Press space to start." in stub.texts
    assert "Pull the trigger to start." not in stub.texts
    from study.devices.joystick import PygameJoystick

    assert PygameJoystick(PAPER.protocol.joystick).start_prompt == "Pull the trigger to start."

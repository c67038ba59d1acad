"""ngsc-study/PickPlace-v0: Gymnasium's API, the task's rules, the trial loop's steps."""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator
from typing import Any

import gymnasium
import numpy as np
import pytest
from gymnasium.error import ResetNeeded
from gymnasium.utils.env_checker import check_env

from ngsc import STUDY_ENVIRONMENTS, AnalyticExpert
from ngsc.errors import (
    InvalidEnvironmentError,
    InvalidParameterError,
    InvalidStateError,
    UnknownControllerError,
)
from ngsc.task import TaskRules
from study.sim.env import ENV_ID, PickPlaceEnv

Step = tuple[np.ndarray, float, bool, bool, dict[str, Any]]


@pytest.fixture
def make_env() -> Iterator[Any]:
    """``gymnasium.make(ENV_ID, **kwargs)``; every env made is closed after the test."""
    made: list[gymnasium.Env[Any, Any]] = []

    def make(**kwargs: Any) -> gymnasium.Env[Any, Any]:
        env = gymnasium.make(ENV_ID, **kwargs)
        made.append(env)
        return env

    yield make
    for env in made:
        env.close()


def action(vx: float = 0.0, vy: float = 0.0, wz: float = 0.0, pull: bool = False) -> np.ndarray:
    return np.array([vx, vy, wz, 1.0 if pull else 0.0], dtype=np.float32)


def expert_episode(
    env: gymnasium.Env[Any, Any], seed: int = 0, speed_m_s: float = 0.08
) -> tuple[list[Step], dict[str, Any]]:
    """Drive with the analytic expert's direction at ``speed_m_s`` toward the observation's goal.

    The trigger is pulled once the gripper is within 90 % of the grasp
    radius of the target (place radius of the place); the steps and the
    reset's info.
    """
    expert = AnalyticExpert()
    rules: TaskRules = env.unwrapped.rules  # type: ignore[attr-defined]
    obs, info = env.reset(seed=seed)
    steps: list[Step] = []
    while True:
        direction = expert.actions(obs[None, :8].astype(float))[0, :2]
        radius = rules.place_radius_m if obs[8] > 0.5 else rules.grasp_radius_m
        near = math.hypot(obs[0] - obs[6], obs[1] - obs[7]) <= 0.9 * radius
        obs, reward, terminated, truncated, step_info = env.step(
            action(speed_m_s * direction[0], speed_m_s * direction[1], pull=near)
        )
        steps.append((obs, float(reward), terminated, truncated, step_info))
        if terminated or truncated:
            return steps, info


def assert_success(steps: list[Step], rules: TaskRules, rate_hz: float = 30.0) -> None:
    _, reward, terminated, truncated, info = steps[-1]
    assert terminated and not truncated
    assert reward == 1.0 and sum(s[1] for s in steps) == 1.0
    assert info["is_success"] and info["event"] == "success"
    assert [e for s in steps for e in s[4]["events"]] == ["grasp", "release", "success"]
    assert len(steps) < rules.max_steps(rate_hz)
    assert info["t_s"] < rules.timeout_s
    assert info["detail"]["target"] and info["detail"]["place_distance_m"] <= rules.place_radius_m


def check_env_quietly(env: gymnasium.Env[Any, Any], **kwargs: Any) -> None:
    """`check_env` passes and warns about nothing."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, **kwargs)
    assert [str(w.message) for w in caught] == []


# --- Gymnasium's API


@pytest.mark.parametrize("method", ["DC", "NG", "LB", "OA"])
def test_check_env_passes_on_the_kinematic_backend(make_env: Any, method: str) -> None:
    # check_env also makes the env from its spec with render_mode="rgb_array" and renders it
    check_env_quietly(make_env(method=method).unwrapped)


def test_check_env_passes_on_the_pybullet_backend_with_rgb_array(make_env: Any) -> None:
    env = make_env(method="NG", backend="pybullet", render_mode="rgb_array")
    check_env_quietly(env.unwrapped, skip_render_check=False)


def test_make_with_the_id_and_with_the_module_prefix(make_env: Any) -> None:
    env = make_env(method="DC")
    assert isinstance(env.unwrapped, PickPlaceEnv)
    assert env.unwrapped.method == "DC"
    assert env.spec is not None and env.spec.max_episode_steps is None
    other = gymnasium.make("study.sim.env:ngsc-study/PickPlace-v0", method="OA")
    try:
        assert other.unwrapped.method == "OA"  # type: ignore[attr-defined]
    finally:
        other.close()


def test_spaces_and_the_first_observation(make_env: Any) -> None:
    env = make_env(method="DC", environment="E2")
    assert env.action_space.shape == (4,) and env.action_space.dtype == np.float32
    assert env.action_space.high.tolist() == pytest.approx([0.1, 0.1, 1.0, 1.0])
    assert env.observation_space.shape == (9,) and env.observation_space.dtype == np.float32
    obs, info = env.reset(seed=1)
    e = STUDY_ENVIRONMENTS["E2"]
    expected = [
        e.start.x_m,
        e.start.y_m,
        math.cos(e.start.yaw_rad),
        math.sin(e.start.yaw_rad),
        e.obstacle.x_m,
        e.obstacle.y_m,
        e.target.x_m,
        e.target.y_m,
        0.0,
    ]
    assert obs.tolist() == pytest.approx(expected, abs=1e-6)
    assert info["environment"] == "E2" and info["phase"] == "pick" and info["events"] == ()


def test_render_is_none_without_a_render_mode(make_env: Any) -> None:
    env = make_env(method="DC").unwrapped
    env.reset(seed=0)
    assert env.render() is None


def test_close_twice_and_reset_after_close(make_env: Any) -> None:
    env = make_env(method="DC", backend="pybullet", render_mode="rgb_array").unwrapped
    env.reset(seed=0)
    env.close()
    env.close()
    env.reset(seed=0)
    frame = env.render()
    assert frame is not None and frame.shape == (400, 640, 3) and frame.dtype == np.uint8


# --- the analytic expert reaches the success


@pytest.mark.parametrize("method", ["DC", "NG", "LB", "OA"])
@pytest.mark.parametrize("name", list(STUDY_ENVIRONMENTS))
def test_the_expert_succeeds_in_every_study_environment(
    make_env: Any, method: str, name: str
) -> None:
    env = make_env(method=method, environment=name)
    steps, info = expert_episode(env)
    assert info["environment"] == name
    assert_success(steps, env.unwrapped.rules)


def test_the_expert_succeeds_on_the_pybullet_backend(make_env: Any) -> None:
    env = make_env(method="NG", environment="E3", backend="pybullet")
    steps, _ = expert_episode(env)
    assert_success(steps, env.unwrapped.rules)


def test_the_network_policy_assists(make_env: Any) -> None:
    env = make_env(method="NG", environment="E1", robot_policy="network")
    steps, _ = expert_episode(env)
    assert_success(steps, env.unwrapped.rules)
    assert steps[0][4]["robot_action"].shape == (4,)


def test_a_robot_policy_instance_is_used(make_env: Any) -> None:
    policy = AnalyticExpert()
    env = make_env(method="LB", robot_policy=policy)
    env.reset(seed=0)
    assert env.unwrapped.controller.policy is policy


# --- seeding


def test_same_seed_same_episode(make_env: Any) -> None:
    def episode(seed: int) -> tuple[list[np.ndarray], list[str]]:
        env = make_env(method="NG")  # environment drawn from the seed
        env.action_space.seed(7)
        obs, info = env.reset(seed=seed)
        observations, names = [obs], [info["environment"]]
        for _ in range(150):
            obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
            observations.append(obs)
            if terminated or truncated:
                obs, info = env.reset()
                observations.append(obs)
                names.append(info["environment"])
        return observations, names

    first, second = episode(11), episode(11)
    assert first[1] == second[1]
    assert len(first[0]) == len(second[0])
    assert all(np.array_equal(a, b) for a, b in zip(first[0], second[0], strict=True))
    other = episode(12)
    assert not all(np.array_equal(a, b) for a, b in zip(first[0], other[0], strict=False))


def test_the_seed_draws_the_environment_and_the_controller_seed(make_env: Any) -> None:
    env = make_env(method="NG").unwrapped
    drawn = {}
    for seed in range(40):
        _, info = env.reset(seed=seed)
        drawn[seed] = (info["environment"], env.controller.seed)
    assert {name for name, _ in drawn.values()} == set(STUDY_ENVIRONMENTS)
    assert len({c for _, c in drawn.values()}) == 40
    for seed in (0, 17, 39):
        _, info = env.reset(seed=seed)
        assert (info["environment"], env.controller.seed) == drawn[seed]


def test_reset_options_choose_the_environment(make_env: Any) -> None:
    env = make_env(method="DC", environment="E1")
    _, info = env.reset(seed=0, options={"environment": "E4"})
    assert info["environment"] == "E4"
    _, info = env.reset(seed=0)
    assert info["environment"] == "E1"
    with pytest.raises(InvalidParameterError, match="'speed'"):
        env.reset(options={"speed": 1})


# --- bad input


@pytest.mark.parametrize(
    ("kwargs", "error", "quoted"),
    [
        ({"method": "XX"}, UnknownControllerError, "'XX'"),
        ({"environment": "E9"}, InvalidEnvironmentError, "'E9'"),
        ({"environment": 3}, InvalidEnvironmentError, "3"),
        ({"render_mode": "human"}, InvalidParameterError, "'human'"),
        ({"backend": "mujoco"}, InvalidParameterError, "'mujoco'"),
        ({"robot_policy": "oracle"}, InvalidParameterError, "'oracle'"),
        ({"rate_hz": 0.0}, InvalidParameterError, "0.0"),
        ({"max_speed_m_s": -1.0}, InvalidParameterError, "-1.0"),
    ],
)
def test_bad_constructor_input_raises_a_clear_error(
    kwargs: dict[str, Any], error: type[Exception], quoted: str
) -> None:
    with pytest.raises(error) as caught:
        PickPlaceEnv(**kwargs)
    assert quoted in str(caught.value)


def test_bad_actions_and_steps_out_of_order(make_env: Any) -> None:
    env = make_env(method="DC", environment="E1", rules=TaskRules(timeout_s=0.1)).unwrapped
    with pytest.raises(ResetNeeded):
        env.step(action())
    env.reset(seed=0)
    with pytest.raises(InvalidStateError, match=r"\(3,\)"):
        env.step(np.zeros(3, dtype=np.float32))
    with pytest.raises(InvalidStateError, match="finite"):
        env.step(np.array([np.nan, 0, 0, 0], dtype=np.float32))
    while not env.step(action())[3]:
        pass
    with pytest.raises(ResetNeeded):
        env.step(action())


# --- the trial loop's semantics


def test_a_step_integrates_the_executed_command(make_env: Any) -> None:
    env = make_env(method="DC", environment="E1")
    start = STUDY_ENVIRONMENTS["E1"].start
    env.reset(seed=0)
    _, reward, terminated, truncated, info = env.step(action(0.06, 0.03, 0.5))
    dt = 1 / 30
    assert info["pose"].tolist() == pytest.approx(
        [start.x_m + 0.06 * dt, start.y_m + 0.03 * dt, start.yaw_rad + 0.5 * dt]
    )
    assert info["command"].tolist() == pytest.approx([0.06, 0.03, 0.5])
    assert info["F_inv"].tolist() == [[1.0, 0.0], [0.0, 1.0]]
    assert info["beliefs"].shape == (2,) and info["goals"].shape == (2, 2)
    assert info["robot_action"] is None and info["phase"] == "pick"
    assert (reward, terminated, truncated) == (0.0, False, False)
    assert (info["events"], info["event"], info["t_s"], info["step"]) == ((), None, 0.0, 1)


def test_the_user_command_is_clipped_and_its_speed_limited(make_env: Any) -> None:
    env = make_env(method="DC", max_speed_m_s=0.05, max_yaw_rate_rad_s=0.5)
    env.reset(seed=0)
    info = env.unwrapped.step(np.array([1.0, 1.0, -3.0, 0.0], dtype=np.float32))[4]
    assert info["user_command"].tolist() == pytest.approx([0.05 / 2**0.5, 0.05 / 2**0.5, -0.5])


def test_the_workspace_clips_the_commanded_position(make_env: Any) -> None:
    env = make_env(method="DC", environment="E1")
    env.reset(seed=0)
    for _ in range(60):  # 0.2 m toward the near edge, 5 cm away
        obs = env.step(action(vy=-0.1))[0]
    assert obs[1] == 0.0


def goto(env: gymnasium.Env[Any, Any], xy: np.ndarray, pull: bool = True) -> Step:
    """Move in a straight line (DC) to within 0.1 mm of ``xy``, then pull there; the last step.

    (The pybullet arm's reached pose may miss the commanded one by less than that.)
    """
    pose = env.unwrapped._episode.pose  # type: ignore[attr-defined]
    while True:
        d = xy - pose[:2]
        dist = float(np.hypot(*d))
        there = dist < 1e-4
        v = np.zeros(2) if there else d / dist * min(0.1, dist * 30)
        obs, reward, terminated, truncated, info = env.step(action(v[0], v[1], pull=pull and there))
        pose = info["pose"]
        if there:
            return obs, float(reward), terminated, truncated, info


def test_wrong_object_and_release_off_the_place(make_env: Any) -> None:
    env = make_env(method="DC", environment="E1")
    e = STUDY_ENVIRONMENTS["E1"]
    env.reset(seed=0)
    far = goto(env, np.array([0.25, 0.12]))
    assert far[4]["event"] == "note" and "nearest" in far[4]["message"]
    wrong = goto(env, e.objects[1].center)  # the distractor: grasped all the same
    obs, info = wrong[0], wrong[4]
    assert info["events"] == ("grasp",) and info["detail"]["target"] is False
    assert info["held"] == 1 and obs[8] == 1.0
    assert obs[6:8].tolist() == pytest.approx(e.place.center.tolist())
    dropped = goto(env, np.array([0.30, 0.30]))  # released off the place: the trial goes on
    obs, _, terminated, _, info = dropped
    assert info["events"] == ("release",) and not terminated and obs[8] == 0.0
    assert info["held"] is None
    target = goto(env, e.target.center)
    assert target[4]["events"] == ("grasp",) and target[4]["detail"]["target"] is True
    moved = goto(env, np.array([0.30, 0.20]))  # the red object off the place
    assert moved[4]["events"] == ("release",)
    assert moved[0][6:8].tolist() == pytest.approx([0.30, 0.20])  # its goal is where it stands
    goto(env, np.array([0.30, 0.20]))
    obs, reward, terminated, _, info = goto(env, e.place.center)
    assert (reward, terminated, info["events"]) == (1.0, True, ("release", "success"))


def test_a_yaw_tolerance_refuses_a_misaligned_grasp(make_env: Any) -> None:
    rules = TaskRules(grasp_yaw_tolerance_rad=0.1)
    env = make_env(method="DC", environment="E1", rules=rules)
    env.reset(seed=0)
    start = STUDY_ENVIRONMENTS["E1"].start  # yaw pi/2
    target = STUDY_ENVIRONMENTS["E1"].target.center
    below = np.array([target[0], target[1] - 0.01])  # the approach direction from there is +y
    env.step(action(wz=15.0))  # clipped to 1 rad/s: the yaw turns by 1/30 rad
    goto(env, below, pull=False)
    assert env.unwrapped._episode.pose[2] == pytest.approx(start.yaw_rad + 1 / 30)
    info = env.step(action(pull=True))[4]
    assert info["events"] == ("grasp",)  # 1/30 rad off: within the tolerance
    env.reset(seed=0)
    for _ in range(10):
        env.step(action(wz=1.0))
    goto(env, below, pull=False)  # 1/3 rad off
    info = env.step(action(pull=True))[4]
    assert info["events"] == ("note",) and "yaw" in info["message"]
    assert info["detail"]["yaw_error_rad"] == pytest.approx(1 / 3)


def test_the_timeout_truncates(make_env: Any) -> None:
    env = make_env(method="NG", rules=TaskRules(timeout_s=1.0))
    env.reset(seed=0)
    steps = 0
    while True:
        _, reward, terminated, truncated, info = env.step(action())
        steps += 1
        if terminated or truncated:
            break
    assert (steps, reward, terminated, truncated) == (30, 0.0, False, True)
    assert info["event"] == "timeout" and info["message"] == "timeout after 1 s"


def test_the_kinematic_render_shows_the_pybullet_state(make_env: Any) -> None:
    frames = []
    for backend in ("kinematic", "pybullet"):
        env = make_env(method="DC", environment="E1", backend=backend, render_mode="rgb_array")
        env.reset(seed=0)
        goto(env, STUDY_ENVIRONMENTS["E1"].target.center)  # grasp
        goto(env, np.array([0.30, 0.30]), pull=False)  # carry it
        frames.append(env.render().astype(float))
    assert np.abs(frames[0] - frames[1]).mean() < 1.0


def test_the_pybullet_backend_steps_as_the_trial_loop(make_env: Any) -> None:
    """Replayed through `run_trial`, the env's user commands give the same poses and events."""
    from study.devices.base import DeviceAction, InputDevice, Observation
    from study.runtime.trial_loop import LoopConfig, run_trial
    from study.sim.scene import Scene, SceneConfig

    env = make_env(method="NG", environment="E2", backend="pybullet")
    steps, _ = expert_episode(env)
    assert_success(steps, env.unwrapped.rules)
    actions = [DeviceAction(s[4]["user_command"], grasp=bool(s[4]["events"])) for s in steps]

    class Replay(InputDevice):
        name = "replay"
        realtime = False

        def connect(self) -> None: ...
        def disconnect(self) -> None: ...
        def get_action(self, observation: Observation | None) -> DeviceAction:
            return actions.pop(0)

    class Capture:
        def __init__(self) -> None:
            self.poses: list[list[float]] = []
            self.events: list[str] = []

        def record_control(self, *, pose: np.ndarray, **_: Any) -> None:
            self.poses.append(list(pose))

        def event(self, kind: str, t_s: float | None = None, detail: str = "") -> None:
            self.events.append(kind)

    recorder = Capture()
    with Scene(SceneConfig(gui=False)) as scene:
        scene.set_environment(env.unwrapped.task_environment)
        outcome = run_trial(
            scene,
            Replay(),
            env.unwrapped.controller,
            env.unwrapped.task_environment,
            recorder,  # type: ignore[arg-type]
            LoopConfig(realtime=False),
        )
    assert outcome.outcome == "success"
    assert recorder.poses == [s[4]["pose"].tolist() for s in steps]
    assert [k for k in recorder.events if k != "first_input"] == ["grasp", "release"]

"""The study's pick-and-place task as a Gymnasium environment: ``ngsc-study/PickPlace-v0``.

Drive the task with your own user model, policy or assistance, without
the CLI, a database or a window::

    import gymnasium
    import study.sim.env  # registers ngsc-study/PickPlace-v0

    env = gymnasium.make("ngsc-study/PickPlace-v0", method="NG", environment="E1")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

or ``gymnasium.make("study.sim.env:ngsc-study/PickPlace-v0")``, which
imports this module itself (Gymnasium 1.x has no plugin discovery: an
environment exists once the module that registers it was imported).

**One step is one control step of a trial** (`study.runtime.trial_loop`),
at ``rate_hz`` (30 Hz, the study's rate), in the same order: the
controller (`ngsc.controllers`, the chosen ``method``: DC, NG, LB or OA)
turns the user's command into the executed command at the gripper pose
the arm reached last step; the executed command is integrated into the
commanded pose (``cmd_pose += command * dt``, position and yaw; the
position clipped to the workspace, `ngsc.task.clip_to_workspace`); the
arm moves there; then a trigger pull grasps or releases at the pose it
reached; then the timeout is checked. The task's rules are all
`ngsc.task` (``rules``, a `ngsc.task.TaskRules`): a pull with nothing held
grasps the nearest object within ``grasp_radius_m`` (right or wrong; with
a yaw tolerance set, only if aligned), the next pull releases it where the
gripper is, and releasing the red object within ``place_radius_m`` of
the place is the success. The controller's `ngsc.controllers.StepContext`
has, as in the trials, the objects' current positions as goals while
nothing is held and the place's centre alone while something is, and the
start of the current phase (the reached position at the episode's start
and at every grasp and release). Trial time is ``step / rate_hz``, as in
the study's scripted trials (no wall clock, no pauses).

**Backends.** ``backend="kinematic"`` (default): the reached pose is the
commanded pose, objects are tracked here; no PyBullet, ~0.1 ms a step
with the analytic policy. ``backend="pybullet"``: a headless
`study.sim.scene.Scene`, the Panda follows the commanded pose by IK and the
reached pose is what forward kinematics reports, exactly as in the trials
(the tests replay an episode through `study.runtime.trial_loop.run_trial`
and get the same poses).

**Action** ``Box(float32, (4,))``: ``[vx m/s, vy m/s, wz rad/s, trigger]``
in the table frame (x along the near edge, y away from the robot, yaw 0
along +x), bounded by ``±max_speed_m_s``, ``±max_speed_m_s``,
``±max_yaw_rate_rad_s`` and ``[0, 1]``. The first three are the user's
command (what the joystick gives in the study, before assistance). An action outside the
box is clipped to it, and then the planar velocity is scaled down to at
most ``max_speed_m_s`` long, as the study's joystick mapping does (a
diagonal is not faster than a straight push); ``info["user_command"]`` is
the command after that, the one the controller got. ``trigger > 0.5`` is
a trigger pull *this step* (the trial loop's ``action.grasp``, an edge of
the button): grasp if nothing is held, release otherwise. A trigger held
high for several steps pulls on every one of them, so it grasps and
releases in turn: send it for one step. A non-finite action or one of
another shape raises `ngsc.errors.InvalidStateError`.

**Observation** ``Box(float32, (9,))``, the same for every environment:
the robot policy's state of the current phase (`ngsc.policy.make_states`)
and the phase::

    [x_m, y_m, cos yaw, sin yaw, obstacle_x_m, obstacle_y_m, goal_x_m, goal_y_m, phase]

the gripper's reached position and yaw, the obstacle's centre, the goal
(the red object's current centre while nothing is held, the place's
centre while an object is held) and ``phase`` 0.0 (pick: nothing held) or
1.0 (place: an object held, the red one or another). The distractor
objects are not in it (they are in ``info["goals"]`` during the pick
phase). Positions are bounded by the workspace widened by
`OBSERVATION_MARGIN_M` (an IK miss of the pybullet arm may leave the
workspace by millimetres). ``obs[:8]`` is what `ngsc.policy.RobotPolicy`
takes: ``AnalyticExpert().actions(obs[None, :8])`` is the expert's action
toward the current goal.

**Reward** sparse: 1.0 on the step of the success, else 0.0.
**terminated** on the success; **truncated** on the timeout
(`ngsc.task.timed_out`, ``rules.timeout_s`` of trial time). There is no
failure state: a wrong object or a release off the place does not end the
episode, nor does touching the obstacle (no contact physics, as in the
study; its distance is in the info). The environment truncates itself, so
it is registered with ``max_episode_steps=None``. Stepping an ended
episode raises `gymnasium.error.ResetNeeded`.

**Info.** From `step`, the controller's internals of this step and the task's events:

- ``command`` (3,): the executed command ``[vx, vy, wz]``;
- ``user_command`` (3,): the user's command as the controller got it;
- ``F_inv`` (2, 2), ``beliefs`` (G,), ``alpha``, ``robot_action`` ((4,) or
  None), ``extras`` (dict): `ngsc.controllers.ControlOutput` of the method;
- ``goals`` (G, 2): the goals the beliefs are over;
- ``phase``: ``"pick"`` or ``"place"``, the phase the control step ran in
  (of ``goals`` and ``beliefs``; the observation's flag is the phase after
  this step's trigger);
- ``events``: this step's events in order, each one of ``"grasp"``,
  ``"release"``, ``"success"`` (after the release that is the success),
  ``"note"`` (a pull that did nothing: nothing within reach, or the yaw
  not aligned) and ``"timeout"``; ``event``: the last of them or None;
  ``message``: what the trial loop notes about them in words ("" if
  nothing); ``detail``: the grasp's or release's details as the trial
  loop records them (object, target, distances), else empty;
- ``is_success`` (bool), ``t_s`` (trial time of the control step),
  ``step`` (control steps taken), ``pose`` (3,) (reached, float64),
  ``held`` (the held object's index or None), ``obstacle_distance_m``
  (gripper centre to the obstacle's surface), ``environment`` (its name),
  ``target_index``.

From `reset`: ``environment``, ``target_index``, ``pose``, ``t_s``,
``step``, ``phase``, ``held``, ``events`` (empty), ``event`` (None),
``message``, ``detail``, ``is_success``, ``obstacle_distance_m``.

**Environments.** ``environment=None`` draws one of the study's four
(`ngsc.STUDY_ENVIRONMENTS`, E1-E4) at every reset from the environment's
``np_random``; a name fixes one of them; an `ngsc.geometry.Environment`
any valid one (e.g. `ngsc.geometry.sample_environment`). ``reset(options=
{"environment": ...})`` overrides it for that episode.

**Seeding.** ``reset(seed=...)`` seeds ``np_random``
(``super().reset(seed=seed)``); every reset then draws, in this order,
the environment (only when it is None) and the controller's seed (an int
in ``[0, 2**31)``; NG draws its Fisher sample offsets from it), and builds
a new controller. The same seed and actions give the same episode.
``env.unwrapped.controller`` is the episode's controller (its ``seed``)
and ``env.unwrapped.task_environment`` its environment.

**Robot policy.** NG and LB consult one: ``robot_policy="analytic"``
(default, `ngsc.policy.AnalyticExpert`, fast, no torch), ``"network"``
(the network shipped in `ngsc/weights`, the paper protocol's
``robot_policy``; numpy, `ngsc.inference`), or any `ngsc.policy.RobotPolicy`. DC and
OA ignore it. ``controller_params`` (`ngsc.ControllerParams`, the
protocol's ``[controllers]``) defaults to ``ControllerParams()``.

**Rendering.** ``render_mode="rgb_array"``: `render` returns the
participant's camera view, an (H, W, 3) uint8 image (``render_height_px``
x ``render_width_px``, 400 x 640), rendered off screen by a headless
`study.sim.scene.Scene` (``camera``, a `study.sim.camera.Camera`, by
default the protocol's default view). On the kinematic backend that Scene only
shows the state (it is synchronised at every `render`; the reached pose
stays the commanded one). `close` disconnects the Scene, if one was made.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any, Protocol

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from numpy.typing import NDArray

from ngsc.controllers import Controller, ControllerParams, StepContext
from ngsc.errors import (
    InvalidEnvironmentError,
    InvalidParameterError,
    InvalidStateError,
    UnknownControllerError,
)
from ngsc.geometry import STUDY_ENVIRONMENTS, Environment, signed_distance
from ngsc.policy import AnalyticExpert, RobotPolicy, make_states
from ngsc.registry import make_controller, method_registry
from ngsc.task import Phase, TaskRules, clip_to_workspace, grasp_attempt, release_attempt, timed_out
from ngsc.types import FloatArray
from study.sim.camera import Camera
from study.sim.scene import Scene, SceneConfig

#: the id `gymnasium.make` takes
ENV_ID = "ngsc-study/PickPlace-v0"
#: the backends: where the reached pose comes from
BACKENDS = ("kinematic", "pybullet")
#: the robot policies by name (or pass a `ngsc.policy.RobotPolicy`)
ROBOT_POLICIES = ("analytic", "network")
#: the observation's position bounds: the workspace widened by this (m)
OBSERVATION_MARGIN_M = 0.05
#: a trigger value above this is a pull
TRIGGER_THRESHOLD = 0.5
#: the observation's length (the policy state and the phase flag)
OBSERVATION_DIM = 9
#: the task's rules of the study (`ngsc.task.TaskRules` defaults)
DEFAULT_RULES = TaskRules()

ObsArray = NDArray[np.float32]
ActArray = NDArray[np.float32]


class _Arm(Protocol):
    """What a step needs of the arm and the objects (`Scene` is one)."""

    held: int | None

    def set_environment(self, env: Environment) -> FloatArray: ...
    def move_gripper(self, x_m: float, y_m: float, yaw_rad: float) -> FloatArray: ...
    def object_positions(self) -> FloatArray: ...
    def grasp(self, index: int, gripper_xy: FloatArray) -> None: ...
    def release(self, gripper_xy: FloatArray) -> int | None: ...


class _KinematicArm:
    """The reached pose is the commanded pose; the objects are tracked as `Scene` tracks them.

    ``mirror`` (for rendering) gets every grasp and release as it happens
    and the gripper's pose at `sync`.
    """

    def __init__(self, mirror: Scene | None) -> None:
        self.mirror = mirror
        self.held: int | None = None
        self._objects = np.zeros((0, 2))
        self._pose = np.zeros(3)

    def set_environment(self, env: Environment) -> FloatArray:
        self.held = None
        self._objects = env.object_positions()
        if self.mirror is not None:
            self.mirror.set_environment(env)
        return self.move_gripper(env.start.x_m, env.start.y_m, env.start.yaw_rad)

    def move_gripper(self, x_m: float, y_m: float, yaw_rad: float) -> FloatArray:
        self._pose = np.array([x_m, y_m, yaw_rad], dtype=float)
        if self.held is not None:
            self._objects[self.held] = (x_m, y_m)
        return self._pose.copy()

    def object_positions(self) -> FloatArray:
        return self._objects.copy()

    def grasp(self, index: int, gripper_xy: FloatArray) -> None:
        self.held = index
        self._objects[index] = gripper_xy
        if self.mirror is not None:
            self.mirror.grasp(index, gripper_xy)

    def release(self, gripper_xy: FloatArray) -> int | None:
        index = self.held
        if index is not None:
            self._objects[index] = gripper_xy
        self.held = None
        if self.mirror is not None:
            self.mirror.release(gripper_xy)
        return index

    def sync(self) -> None:
        """Move the mirror's arm (and what it holds) to the pose here."""
        if self.mirror is not None:
            self.mirror.move_gripper(*(float(v) for v in self._pose))


@dataclass
class _Episode:
    env: Environment
    controller: Controller
    cmd_pose: FloatArray
    pose: FloatArray
    phase_start: FloatArray
    step: int = 0
    done: bool = False


def _resolve_environment(environment: object) -> Environment | None:
    """``environment`` (None, a study environment's name or an `Environment`) checked."""
    if environment is None or isinstance(environment, Environment):
        return environment
    if isinstance(environment, str):
        try:
            return STUDY_ENVIRONMENTS[environment]
        except KeyError:
            raise InvalidEnvironmentError(
                f"unknown environment {environment!r}; choose one of"
                f" {', '.join(STUDY_ENVIRONMENTS)}, None (one of them at random) or pass an"
                " ngsc.geometry.Environment"
            ) from None
    raise InvalidEnvironmentError(
        "environment must be None, a study environment's name or an ngsc.geometry.Environment,"
        f" got {environment!r}"
    )


def _resolve_policy(robot_policy: object) -> RobotPolicy:
    if isinstance(robot_policy, str):
        if robot_policy == "analytic":
            return AnalyticExpert()
        if robot_policy == "network":
            from ngsc.inference import load_default_policy

            return load_default_policy()
        raise InvalidParameterError(
            f"unknown robot_policy {robot_policy!r}; choose one of {', '.join(ROBOT_POLICIES)}"
            " or pass an ngsc.policy.RobotPolicy"
        )
    if isinstance(robot_policy, RobotPolicy):
        return robot_policy
    raise InvalidParameterError(
        f"robot_policy must be one of {', '.join(ROBOT_POLICIES)} or an ngsc.policy.RobotPolicy,"
        f" got {robot_policy!r}"
    )


def _positive(name: str, value: float) -> float:
    if not (isinstance(value, numbers.Real) and math.isfinite(value) and value > 0):
        raise InvalidParameterError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


class PickPlaceEnv(gymnasium.Env[ObsArray, ActArray]):
    """The study's pick-and-place task, one control step per `step` (module docstring)."""

    # Gymnasium reads the render modes from the class; each instance gets its own copy.
    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 30.0}  # noqa: RUF012

    def __init__(
        self,
        *,
        method: str = "NG",
        environment: str | Environment | None = None,
        rules: TaskRules = DEFAULT_RULES,
        rate_hz: float = 30.0,
        max_speed_m_s: float = 0.1,
        max_yaw_rate_rad_s: float = 1.0,
        robot_policy: str | RobotPolicy = "analytic",
        controller_params: ControllerParams | None = None,
        backend: str = "kinematic",
        render_mode: str | None = None,
        camera: Camera | None = None,
        render_width_px: int = 640,
        render_height_px: int = 400,
    ) -> None:
        if not isinstance(method, str):
            raise UnknownControllerError(f"the method must be a method's code, got {method!r}")
        method_registry().get(method)  # UnknownControllerError naming the installed methods
        if backend not in BACKENDS:
            raise InvalidParameterError(
                f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}"
            )
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise InvalidParameterError(
                f"unknown render_mode {render_mode!r}; choose None or"
                f" {', '.join(map(repr, self.metadata['render_modes']))}"
            )
        if not isinstance(rules, TaskRules):
            raise InvalidParameterError(f"rules must be an ngsc.task.TaskRules, got {rules!r}")
        for name, px in (
            ("render_width_px", render_width_px),
            ("render_height_px", render_height_px),
        ):
            if not (isinstance(px, int) and px >= 1):
                raise InvalidParameterError(f"{name} must be an int >= 1, got {px!r}")
        self.method = method
        self.rules = rules
        self.rate_hz = _positive("rate_hz", rate_hz)
        self.max_speed_m_s = _positive("max_speed_m_s", max_speed_m_s)
        self.max_yaw_rate_rad_s = _positive("max_yaw_rate_rad_s", max_yaw_rate_rad_s)
        self.environment = _resolve_environment(environment)
        if self.environment is not None:
            self._check_fits(self.environment)
        self.policy = _resolve_policy(robot_policy)
        self.controller_params = (
            ControllerParams() if controller_params is None else controller_params
        )
        self.backend = backend
        self.render_mode = render_mode
        self.scene_config = SceneConfig(gui=False, camera=Camera() if camera is None else camera)
        self.render_size_px = (render_width_px, render_height_px)
        self.metadata = {**type(self).metadata, "render_fps": self.rate_hz}

        v, w = self.max_speed_m_s, self.max_yaw_rate_rad_s
        self.action_space = spaces.Box(
            low=np.array([-v, -v, -w, 0.0], dtype=np.float32),
            high=np.array([v, v, w, 1.0], dtype=np.float32),
            dtype=np.float32,
        )
        ws, m = rules.workspace, OBSERVATION_MARGIN_M
        lo_xy = (ws.x_min_m - m, ws.y_min_m - m)
        hi_xy = (ws.x_max_m + m, ws.y_max_m + m)
        self.observation_space = spaces.Box(
            low=np.array([*lo_xy, -1.0, -1.0, *lo_xy, *lo_xy, 0.0], dtype=np.float32),
            high=np.array([*hi_xy, 1.0, 1.0, *hi_xy, *hi_xy, 1.0], dtype=np.float32),
            dtype=np.float32,
        )
        self._scene: Scene | None = None
        self._arm: _Arm | None = None
        self._episode: _Episode | None = None

    # -- the Gymnasium API

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[ObsArray, dict[str, Any]]:
        """Start an episode (module docstring: seeding, ``options={"environment": ...}``)."""
        super().reset(seed=seed)
        env = self.environment
        if options:
            unknown = set(options) - {"environment"}
            if unknown:
                raise InvalidParameterError(
                    f"unknown reset options {sorted(unknown)!r}; the only one is 'environment'"
                )
            if "environment" in options:
                env = _resolve_environment(options["environment"])
                if env is not None:
                    self._check_fits(env)
        if env is None:
            names = list(STUDY_ENVIRONMENTS)
            env = STUDY_ENVIRONMENTS[names[int(self.np_random.integers(len(names)))]]
        seed_c = int(self.np_random.integers(2**31))
        controller = make_controller(self.method, self.controller_params, self.policy, seed_c)
        arm = self._ensure_arm()
        arm.set_environment(env)
        pose = arm.move_gripper(env.start.x_m, env.start.y_m, env.start.yaw_rad)
        self._episode = _Episode(
            env=env,
            controller=controller,
            cmd_pose=env.start.as_array(),
            pose=pose,
            phase_start=pose[:2].copy(),
        )
        info: dict[str, Any] = {
            "environment": env.name,
            "target_index": env.target_index,
            "pose": pose.copy(),
            "t_s": 0.0,
            "step": 0,
            "phase": Phase.PICK.value,
            "held": None,
            "events": (),
            "event": None,
            "message": "",
            "detail": {},
            "is_success": False,
            "obstacle_distance_m": float(signed_distance(pose[:2], env.obstacle)),
        }
        return self._observe(self._episode), info

    def step(self, action: ActArray) -> tuple[ObsArray, float, bool, bool, dict[str, Any]]:
        """One control step of the trial loop (module docstring)."""
        ep = self._episode
        if ep is None:
            raise ResetNeeded("call reset() before step()")
        if ep.done:
            raise ResetNeeded("the episode has ended (success or timeout); call reset()")
        arm = self._arm
        assert arm is not None
        user, trigger = self._user_command(action)
        rules, env, dt = self.rules, ep.env, 1.0 / self.rate_hz
        t_s = ep.step * dt
        held = arm.held
        goals = arm.object_positions() if held is None else env.place.center[None, :]
        out = ep.controller.step(ep.pose, user, StepContext(goals, env.obstacle, ep.phase_start))
        ep.cmd_pose[:2] = clip_to_workspace(
            rules,
            float(ep.cmd_pose[0] + out.command[0] * dt),
            float(ep.cmd_pose[1] + out.command[1] * dt),
        )
        ep.cmd_pose[2] += out.command[2] * dt
        ep.pose = arm.move_gripper(
            float(ep.cmd_pose[0]), float(ep.cmd_pose[1]), float(ep.cmd_pose[2])
        )
        ep.step += 1
        events: list[str] = []
        messages: list[str] = []
        detail: dict[str, Any] = {}
        success = trigger and self._trigger(ep, arm, events, messages, detail)
        truncated = not success and timed_out(rules, ep.step, t_s, self.rate_hz)
        if truncated:
            events.append("timeout")
            messages.append(f"timeout after {rules.timeout_s:g} s")
        ep.done = success or truncated
        info: dict[str, Any] = {
            "command": np.array(out.command, dtype=float),
            "user_command": np.array(out.user_command, dtype=float),
            "F_inv": np.array(out.F_inv, dtype=float),
            "beliefs": np.array(out.beliefs, dtype=float),
            "alpha": float(out.alpha),
            "robot_action": (
                None if out.robot_action is None else np.array(out.robot_action, dtype=float)
            ),
            "extras": dict(out.extras),
            "goals": np.array(goals, dtype=float),
            "phase": (Phase.PICK if held is None else Phase.PLACE).value,
            "events": tuple(events),
            "event": events[-1] if events else None,
            "message": "; ".join(messages),
            "detail": detail,
            "is_success": success,
            "t_s": t_s,
            "step": ep.step,
            "pose": ep.pose.copy(),
            "held": arm.held,
            "obstacle_distance_m": float(signed_distance(ep.pose[:2], env.obstacle)),
            "environment": env.name,
            "target_index": env.target_index,
        }
        return self._observe(ep), 1.0 if success else 0.0, success, truncated, info

    def render(self) -> NDArray[np.uint8] | None:
        """The participant's view (H, W, 3) with ``render_mode="rgb_array"``; else None."""
        if self.render_mode is None:
            return None
        if self._episode is None or self._scene is None:
            raise ResetNeeded("call reset() before render()")
        if isinstance(self._arm, _KinematicArm):
            self._arm.sync()
        return self._scene.camera_image(*self.render_size_px)

    def close(self) -> None:
        """Disconnect the Scene if one was made (safe to call twice); a reset makes a new one."""
        if self._scene is not None:
            self._scene.disconnect()
        self._scene = None
        self._arm = None
        self._episode = None

    # -- the current episode

    @property
    def controller(self) -> Controller | None:
        """This episode's controller (``seed``, ``params``, ``policy``); None before reset."""
        return None if self._episode is None else self._episode.controller

    @property
    def task_environment(self) -> Environment | None:
        """This episode's `ngsc.geometry.Environment`; None before reset."""
        return None if self._episode is None else self._episode.env

    # -- internals

    def _check_fits(self, env: Environment) -> None:
        ws = self.rules.workspace
        for label, c in env.cylinders().items():
            if not bool(ws.contains(c.center)):
                raise InvalidEnvironmentError(
                    f"environment {env.name!r}: {label} at ({c.x_m:.3f}, {c.y_m:.3f}) m is"
                    " outside the rules' workspace"
                )
        if not bool(ws.contains(env.start.position)):
            raise InvalidEnvironmentError(
                f"environment {env.name!r}: the start is outside the rules' workspace"
            )

    def _ensure_arm(self) -> _Arm:
        if self._arm is not None:
            return self._arm
        needs_scene = self.backend == "pybullet" or self.render_mode == "rgb_array"
        if needs_scene and self._scene is None:
            self._scene = Scene(self.scene_config).connect()
        arm: _Arm
        if self.backend == "pybullet":
            assert self._scene is not None
            arm = self._scene
        else:
            arm = _KinematicArm(self._scene)
        self._arm = arm
        return arm

    def _user_command(self, action: object) -> tuple[FloatArray, bool]:
        """The user's command (clipped, planar speed limited) and whether the trigger is pulled."""
        a = np.asarray(action, dtype=float)
        if a.shape != (4,):
            raise InvalidStateError(
                f"action must have shape (4,) [vx, vy, wz, trigger], got {a.shape}"
            )
        if not bool(np.all(np.isfinite(a))):
            raise InvalidStateError(f"action must be finite, got {a.tolist()}")
        v, w = self.max_speed_m_s, self.max_yaw_rate_rad_s
        user = np.array(
            [min(max(a[0], -v), v), min(max(a[1], -v), v), min(max(a[2], -w), w)], dtype=float
        )
        speed = math.hypot(user[0], user[1])
        if speed > v:
            user[:2] *= v / speed
        return user, bool(a[3] > TRIGGER_THRESHOLD)

    def _trigger(
        self,
        ep: _Episode,
        arm: _Arm,
        events: list[str],
        messages: list[str],
        detail: dict[str, Any],
    ) -> bool:
        """Grasp or release at the reached pose, as the trial loop does; True on the success."""
        rules, env = self.rules, ep.env
        pos = ep.pose[:2].copy()
        held = arm.held
        if held is None:
            grasp = grasp_attempt(rules, ep.pose, arm.object_positions())
            if not grasp.in_reach:
                events.append("note")
                messages.append(
                    f"trigger with no object within {rules.grasp_radius_m * 100:g} cm"
                    f" (nearest {grasp.distance_m * 100:.1f} cm)"
                )
                return False
            detail.update(
                object=grasp.index,
                target=grasp.index == env.target_index,
                distance_m=grasp.distance_m,
                yaw_error_rad=grasp.yaw_error_rad,
            )
            if not grasp.aligned:
                events.append("note")
                messages.append("grasp refused, yaw not aligned")
                return False
            arm.grasp(grasp.index, pos)
            ep.phase_start = pos.copy()
            events.append("grasp")
            return False
        arm.release(pos)
        ep.phase_start = pos.copy()
        result = release_attempt(rules, pos, held, env.target_index, env.place.center)
        detail.update(
            object=held,
            target=result.target,
            x_m=float(pos[0]),
            y_m=float(pos[1]),
            place_distance_m=result.place_distance_m,
            success=result.success,
        )
        events.append("release")
        if result.success:
            events.append("success")
        return result.success

    def _observe(self, ep: _Episode) -> ObsArray:
        assert self._arm is not None
        env = ep.env
        placing = self._arm.held is not None
        goal = env.place.center if placing else self._arm.object_positions()[env.target_index]
        obs = np.empty(OBSERVATION_DIM, dtype=np.float32)
        obs[:8] = make_states(ep.pose[:2], ep.pose[2], env.obstacle.center, goal)[0]
        obs[8] = 1.0 if placing else 0.0
        return obs


def register_env() -> None:
    """Register `ENV_ID` with Gymnasium (done on import; a second call does nothing)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=ENV_ID, entry_point="study.sim.env:PickPlaceEnv", max_episode_steps=None
        )


register_env()

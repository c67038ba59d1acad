"""Algorithm 1 (NG) and the study's baselines (DC, LB, OA) behind one interface.

A controller turns the user's command ``a_h = [vx, vy, omega]`` (m/s, m/s,
rad/s) at gripper pose ``[x, y, phi]`` into the executed command ``u`` of the
same form, and reports its internals (``F_inv``, ``alpha``, beliefs, the
robot action) for logging. Build one by name with `ngsc.registry.make_controller`,
which also knows the methods that installed plugins register.

NG and LB consult the robot policy: the learned network shipped with the
package by default (`default_policy`), or any `ngsc.policy.RobotPolicy`
passed in. Every controller leaves the speed to the user (paper, Section VII): the
planar part of ``u`` is never longer than that of ``a_h`` (DC, LB and NG's
``"user"`` law keep it; NG's ``"metric"`` law keeps it measured in the
metric F), and the yaw rate is never faster than the user's. Yaw is passed
through unchanged by DC, NG and OA (see `ngsc.fisher` for why F covers
position only); LB blends it like the velocity.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np
from numpy.typing import ArrayLike

from ngsc.beliefs import BeliefParams, check_beliefs, confidence, predict_beliefs
from ngsc.errors import InvalidParameterError, InvalidStateError
from ngsc.fisher import FisherParams, FisherPlan, compute_fisher
from ngsc.geometry import Cylinder, wrap_angle
from ngsc.policy import STATE_DIM, AnalyticExpert, RobotPolicy
from ngsc.types import FloatArray


@dataclass(frozen=True)
class BlendingParams:
    """LB's timid arbitration: ``alpha = alpha_max * clip((c - c_0) / (1 - c_0), 0, 1)``.

    ``c`` is the confidence of the goal prediction (`ngsc.beliefs.confidence`).
    Dragan & Srinivasa's timid mode gives the robot little say until the
    prediction is confident, and caps it below full autonomy.
    """

    confidence_threshold: float = 0.3
    alpha_max: float = 0.7
    #: yaw error (rad) at which LB's robot yaw rate reaches the user's yaw speed
    yaw_saturation_rad: float = 0.5

    def __post_init__(self) -> None:
        if not 0.0 <= self.confidence_threshold < 1.0:
            raise InvalidParameterError(
                f"confidence_threshold must be in [0, 1), got {self.confidence_threshold}"
            )
        if not 0.0 <= self.alpha_max <= 1.0:
            raise InvalidParameterError(f"alpha_max must be in [0, 1], got {self.alpha_max}")
        if not self.yaw_saturation_rad > 0:
            raise InvalidParameterError(
                f"yaw_saturation_rad must be > 0, got {self.yaw_saturation_rad}"
            )


def arbitration(c: float, params: BlendingParams) -> float:
    """LB's alpha for confidence ``c`` (see `BlendingParams`)."""
    ramp = (c - params.confidence_threshold) / (1.0 - params.confidence_threshold)
    return params.alpha_max * min(max(ramp, 0.0), 1.0)


@dataclass(frozen=True)
class AvoidanceParams:
    """OA: within ``margin_m`` of the obstacle surface, the toward component shrinks.

    The attenuation is ``max_attenuation * clip(1 - d / margin_m, 0, 1)``.
    """

    margin_m: float = 0.06
    max_attenuation: float = 1.0

    def __post_init__(self) -> None:
        if not self.margin_m > 0:
            raise InvalidParameterError(f"margin_m must be > 0, got {self.margin_m}")
        if not 0.0 <= self.max_attenuation <= 1.0:
            raise InvalidParameterError(
                f"max_attenuation must be in [0, 1], got {self.max_attenuation}"
            )


SpeedLaw = Literal["metric", "user", "attenuate"]


@dataclass(frozen=True)
class NaturalGradientParams:
    """NG's own settings beside ComputeFisher's (`ngsc.fisher.FisherParams`).

    ``speed_law`` says how long NG's step is; see `speed_law` for the three
    readings of the paper and why ``"metric"`` is the default.
    """

    speed_law: SpeedLaw = "metric"

    def __post_init__(self) -> None:
        if self.speed_law not in ("metric", "user", "attenuate"):
            raise InvalidParameterError(
                f"speed_law must be 'metric', 'user' or 'attenuate', got {self.speed_law!r}"
            )


def speed_law(f_inv: FloatArray, a_h: FloatArray, law: SpeedLaw) -> FloatArray:
    """NG's planar command ``u`` for the user's planar command ``a_h`` and metric ``F^-1``.

    ``f_inv`` is the belief-weighted ``F^-1`` normalised so that ``F = I``
    where the robot field is locally uniform (`ngsc.fisher`: eigenvalues in
    (0, 1], 1 where the field does not change). ``v = F^-1 a_h`` is the
    natural-gradient direction of Eq. (5); the paper absorbs the
    proportionality of ``a_h`` to the user's gradient into the step size eta,
    and says the user sets the speed (Section VII). The laws differ in what
    of the user's command sets the step's length:

    - ``"metric"`` (default): the step of Section IV's constrained form.
      Maximising the linear model ``a_h . u`` subject to
      ``u^T F u = eps^2`` gives, with a Lagrange multiplier,
      ``a_h = 2 lambda F u``, so ``u = F^-1 a_h / (2 lambda)``, and the
      constraint fixes ``2 lambda = sqrt(a_h^T F^-1 a_h) / eps``. The user's
      command sets the step length, ``eps = |a_h|``:
      ``u = |a_h| F^-1 a_h / sqrt(a_h^T F^-1 a_h)``. Its length measured in
      the metric is the user's speed (``u^T F u = |a_h|^2``); in metres
      ``|u| <= |a_h|``, equal where F = I, and along an eigenvector with
      eigenvalue mu of F^-1 it is ``sqrt(mu) |a_h|``: a direction the robot
      field resists is slowed, less than by plain attenuation.
    - ``"user"``: the direction of ``v`` at the user's speed, ``|u| = |a_h|``.
      It never slows the user; it only turns the command. Known exception to
      the attenuation near the obstacle: a push along one of F's axes (e.g.
      straight at the pole, whose normal is an axis of F there) is not
      turned and so is not attenuated at all.
    - ``"attenuate"``: ``u = F^-1 a_h`` as written (Eq. 5 with eta = 1):
      every direction is slowed by its eigenvalue of F^-1, by up to
      ``eigen_floor / |lambda_max|``.

    Near the pole, F's axes follow the fitted field rather than the exact
    normal, so a nearly tangential command (more than about 60 degrees off
    straight at the pole) can gain a small component toward it under any
    law (`ngsc.fisher`); ``"metric"`` and ``"user"`` lengthen the turned
    command back toward the user's speed, so theirs is slightly larger.

    All three satisfy ``u . a_h >= 0`` (F^-1 is SPD), ``u = a_h`` where
    ``F^-1 = I``, ``u = 0`` for ``a_h = 0``, and ``|u| <= |a_h|``.
    """
    v = f_inv @ a_h
    if law == "attenuate":
        return v
    speed = math.hypot(float(a_h[0]), float(a_h[1]))
    if law == "user":
        norm = math.hypot(float(v[0]), float(v[1]))
        return v * (speed / norm) if norm > 1e-300 else np.zeros(2)
    q = float(a_h @ v)
    return v * (speed / math.sqrt(q)) if q > 1e-300 else np.zeros(2)


@dataclass(frozen=True)
class ControllerParams:
    """All controller parameters; the protocol file carries them."""

    fisher: FisherParams = FisherParams()
    natural_gradient: NaturalGradientParams = NaturalGradientParams()
    beliefs: BeliefParams = BeliefParams()
    blending: BlendingParams = BlendingParams()
    avoidance: AvoidanceParams = AvoidanceParams()
    #: a plugin method's validated parameters by its code (`ngsc.registry`); the protocol
    #: fills in every plugin method it schedules
    plugins: Mapping[str, Any] = field(default_factory=dict)

    def plugin(self, name: str) -> Any:
        """The parameters of plugin method ``name``: `InvalidParameterError` if none were given."""
        try:
            return self.plugins[name]
        except KeyError:
            raise InvalidParameterError(
                f"no parameters for method {name!r} in ControllerParams.plugins"
                f" (given: {', '.join(sorted(self.plugins)) or 'none'})"
            ) from None


@dataclass(frozen=True)
class StepContext:
    """What a controller knows of the scene at one step.

    ``goals`` (G, 2): the pick phase's objects, or the place position alone in
    the place phase. ``start_xy``: where the current phase began (the MaxEnt
    predictor's S).
    """

    goals: FloatArray
    obstacle: Cylinder
    start_xy: FloatArray

    def __post_init__(self) -> None:
        goals = np.asarray(self.goals, dtype=float)
        if goals.ndim != 2 or goals.shape[1] != 2 or goals.shape[0] < 1:
            raise InvalidStateError(f"goals must have shape (G >= 1, 2), got {goals.shape}")
        if not _all_finite(goals):
            raise InvalidStateError(f"goals must be finite, got {goals.tolist()}")
        start = _check_vector(self.start_xy, 2, "start_xy")
        object.__setattr__(self, "goals", goals)
        object.__setattr__(self, "start_xy", start)


@dataclass(frozen=True)
class ControlOutput:
    """The executed command with the internals that produced it."""

    #: executed command [vx, vy, omega]
    command: FloatArray
    #: the user's command as given
    user_command: FloatArray
    #: the planar map u_xy = F_inv a_h_xy (identity where a method does not assist)
    F_inv: FloatArray
    #: blending weight of the robot action (LB); 0 for the others
    alpha: float
    #: beliefs over the goals
    beliefs: FloatArray
    #: the robot policy's action toward the most likely goal, or None (DC, OA)
    robot_action: FloatArray | None = None
    #: extra per-method values worth logging (all floats)
    extras: dict[str, float] = field(default_factory=dict)


_IDENTITY = np.eye(2)


def _identity() -> FloatArray:
    """A fresh 2 x 2 identity (the F_inv of a step that does not assist)."""
    return _IDENTITY.copy()


def _argmax(beliefs: FloatArray) -> int:
    """The first index of the largest belief, as ``np.argmax`` (finite beliefs)."""
    b: list[float] = beliefs.tolist()
    return b.index(max(b))


def _all_finite(v: FloatArray) -> bool:
    # A few elements: a Python loop costs a fraction of numpy's reduction call.
    return all(map(math.isfinite, v.ravel().tolist()))


def _check_vector(value: ArrayLike, n: int, name: str) -> FloatArray:
    v = np.asarray(value, dtype=float)
    if v.shape != (n,):
        raise InvalidStateError(f"{name} must have shape ({n},), got {v.shape}")
    if not _all_finite(v):
        raise InvalidStateError(f"{name} must be finite, got {v.tolist()}")
    return v


class Controller(ABC):
    """One control method. `step` validates its input, then calls `_step`.

    `step_trusted` is the trial loop's fast path: the same result for the
    same input, without re-checking the pose its caller produced itself.
    """

    name: ClassVar[str]
    #: whether the method consults the robot policy (NG and LB do)
    uses_policy: ClassVar[bool] = False

    def __init__(
        self,
        params: ControllerParams = ControllerParams(),
        policy: RobotPolicy | None = None,
        seed: int = 0,
    ) -> None:
        """``policy`` defaults to the shipped network (`default_policy`) for NG and LB.

        DC and OA never consult a policy; they get the analytic expert, which
        costs nothing to build, so that ``self.policy`` is always set.
        """
        if seed < 0:
            raise InvalidParameterError(f"seed must be >= 0, got {seed}")
        self.params = params
        if policy is None:
            policy = default_policy() if self.uses_policy else AnalyticExpert()
        self.policy: RobotPolicy = policy
        self.seed = seed

    def step(
        self,
        pose: ArrayLike,
        user_command: ArrayLike,
        context: StepContext,
        beliefs: ArrayLike | None = None,
    ) -> ControlOutput:
        """The executed command for the user's command at ``pose``.

        ``beliefs`` overrides the goal prediction (it must sum to 1 over the
        context's goals).
        """
        pose_v = _check_vector(pose, 3, "pose")
        a_h = _check_vector(user_command, 3, "user_command")
        if beliefs is None:
            b = predict_beliefs(pose_v[:2], context.start_xy, context.goals, self.params.beliefs)
        else:
            b = check_beliefs(beliefs, context.goals.shape[0])
        return self._checked(self._step(pose_v, a_h, context, b), pose_v, a_h)

    def step_trusted(
        self, pose: FloatArray, user_command: ArrayLike, context: StepContext
    ) -> ControlOutput:
        """`step` for a caller that produced ``pose`` itself (the trial loop's fast path).

        ``pose`` must be a finite float array of shape (3,), e.g. the pose
        forward kinematics reached; it is used as given, not checked. The
        user's command comes from a device and is checked as `step` checks
        it; ``context`` was checked when it was built; the executed command
        is checked as in `step`. The result is the one `step` gives for the
        same input, bit for bit.
        """
        a_h = _check_vector(user_command, 3, "user_command")
        b = predict_beliefs(pose[:2], context.start_xy, context.goals, self.params.beliefs)
        return self._checked(self._step(pose, a_h, context, b), pose, a_h)

    def _checked(self, out: ControlOutput, pose: FloatArray, a_h: FloatArray) -> ControlOutput:
        if not _all_finite(out.command):
            raise InvalidStateError(
                f"{self.name} produced a non-finite command {out.command.tolist()} at pose"
                f" {pose.tolist()} for user command {a_h.tolist()}"
            )
        return out

    @abstractmethod
    def _step(
        self, pose: FloatArray, a_h: FloatArray, context: StepContext, beliefs: FloatArray
    ) -> ControlOutput: ...


class DirectControl(Controller):
    """DC: u = a_h."""

    name = "DC"

    def _step(
        self, pose: FloatArray, a_h: FloatArray, context: StepContext, beliefs: FloatArray
    ) -> ControlOutput:
        return ControlOutput(a_h.copy(), a_h, _identity(), 0.0, beliefs)


def default_policy() -> RobotPolicy:
    """The learned network of the paper (Section VI), loaded from the shipped weights.

    Evaluated with numpy (`ngsc.inference`: no torch, no training code),
    imported on first use, so that DC, OA and the geometry do not pay for it;
    raises `ngsc.errors.WeightsError` if the weights are missing or damaged
    (never a silent fallback: a study must know which policy it ran).
    """
    from ngsc.inference import load_default_policy

    return load_default_policy()


class NaturalGradient(Controller):
    """NG, Algorithm 1: ``F^-1 = sum_g b_g F_g^-1``, ``u ∝ F^-1 a_h`` (Eq. 5).

    F_g comes from `ngsc.fisher.compute_fisher` (Algorithm 2) for every goal in
    one batched policy call; ``F_inv`` is normalised so that F = I where the
    robot field is uniform (eigenvalues in (0, 1], see `ngsc.fisher`). The
    step's length follows ``params.natural_gradient.speed_law`` (`speed_law`).
    The sample design is drawn once from the seed, so the controller is
    deterministic; the design makes F nearly independent of the seed
    (`ngsc.fisher.sample_offsets`).
    """

    name = "NG"
    uses_policy = True

    def __init__(
        self,
        params: ControllerParams = ControllerParams(),
        policy: RobotPolicy | None = None,
        seed: int = 0,
    ) -> None:
        super().__init__(params, policy, seed)
        self.plan = FisherPlan.sample(params.fisher, np.random.default_rng(seed))

    def _step(
        self, pose: FloatArray, a_h: FloatArray, context: StepContext, beliefs: FloatArray
    ) -> ControlOutput:
        fisher = compute_fisher(
            pose[:2],
            float(pose[2]),
            context.obstacle,
            context.goals,
            self.policy,
            self.plan,
        )
        f_inv = (beliefs @ fisher.F_inv.reshape(-1, 4)).reshape(2, 2)
        u = np.empty(3)
        u[:2] = speed_law(f_inv, a_h[:2], self.params.natural_gradient.speed_law)
        u[2] = a_h[2]
        best = _argmax(beliefs)
        return ControlOutput(u, a_h, f_inv, 0.0, beliefs, fisher.robot_actions[best])


class LinearBlending(Controller):
    """LB (Dragan & Srinivasa 2013, timid): ``u = alpha a_r + (1 - alpha) a_h``.

    ``a_r`` is the robot policy's action toward the most likely goal, at the
    user's speed; the blend is rescaled to the user's speed, so only its
    direction comes from the arbitration. The yaw rate blends the user's with
    a robot yaw rate toward the policy's rotation target, at most the
    user's yaw speed.
    """

    name = "LB"
    uses_policy = True

    def _step(
        self, pose: FloatArray, a_h: FloatArray, context: StepContext, beliefs: FloatArray
    ) -> ControlOutput:
        # One state and a few scalars: Python floats, not numpy calls on 2-vectors.
        # The operations (and numpy's hypot and cos/sin, where they were numpy's)
        # are those of the vector form, so the result is the same bit for bit.
        best = _argmax(beliefs)
        x, y, yaw = pose.tolist()
        gx, gy = context.goals[best].tolist()
        obstacle = context.obstacle
        state = np.array(
            [x, y, np.cos(yaw), np.sin(yaw), obstacle.x_m, obstacle.y_m, gx, gy]
        ).reshape(1, STATE_DIM)
        a_r = np.asarray(self.policy.actions(state), dtype=float)[0]
        rvx, rvy, rcos, rsin = a_r.tolist()
        hvx, hvy, homega = a_h.tolist()
        alpha = arbitration(confidence(beliefs), self.params.blending)
        speed = float(np.hypot(hvx, hvy))
        # blend = alpha |a_h| a_r + (1 - alpha) a_h, rescaled to the user's speed
        robot_part = alpha * speed
        bx = robot_part * rvx + (1.0 - alpha) * hvx
        by = robot_part * rvy + (1.0 - alpha) * hvy
        norm = float(np.hypot(bx, by))
        ux = uy = 0.0
        if norm > 1e-12:
            scale = speed / norm
            ux, uy = bx * scale, by * scale
        target_yaw = math.atan2(rsin, rcos)
        yaw_error = wrap_angle(target_yaw - yaw)
        sat = self.params.blending.yaw_saturation_rad
        omega_r = abs(homega) * max(-1.0, min(1.0, yaw_error / sat))
        omega = alpha * omega_r + (1.0 - alpha) * homega
        u = np.array([ux, uy, omega])
        return ControlOutput(u, a_h, _identity(), alpha, beliefs, a_r)


class ObstacleAvoidance(Controller):
    """OA: minimal assistance from the obstacle's signed distance field alone.

    Within ``margin_m`` of the obstacle surface, when the user's command has a
    component toward the obstacle, that component is scaled by ``1 - w``
    with ``w = max_attenuation * clip(1 - d / margin_m, 0, 1)``; the
    tangential component and any motion away are left alone. In the F^-1
    form of the paper's Fig. 4c this is ``F_inv = I - w n n^T`` (n the
    outward normal) applied to commands toward the obstacle. It is one-sided
    on purpose: the symmetric ellipse would also slow a user who backs away,
    leaving the gripper closer to the pole than the user asked for.
    """

    name = "OA"

    def _step(
        self, pose: FloatArray, a_h: FloatArray, context: StepContext, beliefs: FloatArray
    ) -> ControlOutput:
        prm = self.params.avoidance
        obstacle = context.obstacle
        # `signed_distance` and its gradient on Python floats (one point per step):
        # numpy's hypot as theirs, the distance and the unit outward normal (+x at
        # the centre) from the same offset.
        dx, dy = float(pose[0]) - obstacle.x_m, float(pose[1]) - obstacle.y_m
        r = float(np.hypot(dx, dy))
        d = r - obstacle.radius_m
        nx, ny = (dx / r, dy / r) if r > 1e-12 else (1.0, 0.0)
        w = prm.max_attenuation * min(max(1.0 - d / prm.margin_m, 0.0), 1.0)
        a_xy = a_h[:2]
        if w > 0.0 and float(np.array([nx, ny]) @ a_xy) < 0.0:
            # I - w n n^T
            f_inv = np.array(
                [1.0 - w * (nx * nx), 0.0 - w * (nx * ny), 0.0 - w * (ny * nx), 1.0 - w * (ny * ny)]
            ).reshape(2, 2)
        else:
            f_inv = _identity()
        u = np.empty(3)
        u[:2] = f_inv @ a_xy
        u[2] = a_h[2]
        return ControlOutput(u, a_h, f_inv, 0.0, beliefs, extras={"attenuation": w})

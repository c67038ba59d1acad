"""Autonomous pick-and-place rollouts of a robot policy, under the task's rules.

A rollout ends at the first event of `ngsc.task.check_step` (collision,
left workspace, placed, timeout), the rules the trials use too
(`ngsc.task.TaskRules`). The fingers' alignment at grasp is not part of
the rule: the yaw error at grasp (gripper yaw against the policy's
approach direction) is reported by a rollout instead, so alignment can be
measured without hiding a reach.

Kinematics of an autonomous rollout (`RolloutParams`): at ``rate_hz``
(30 Hz) the gripper moves ``speed_m_s / rate_hz`` along the policy's unit
velocity, and its yaw turns toward the policy's rotation target by at most
``yaw_rate_rad_s / rate_hz``. The policy's velocity is renormalised, so its
length does not set the speed; a zero velocity leaves the gripper still.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import binomtest

from ngsc.errors import InvalidParameterError
from ngsc.geometry import Environment, signed_distance, wrap_angle
from ngsc.policy import RobotPolicy, make_states
from ngsc.task import Event, Phase, TaskRules, check_step
from ngsc.types import FloatArray


@dataclass(frozen=True)
class RolloutParams:
    """Kinematics of an autonomous rollout (module docstring)."""

    rate_hz: float = 30.0
    speed_m_s: float = 0.1
    yaw_rate_rad_s: float = math.pi / 2
    rule: TaskRules = TaskRules()

    def __post_init__(self) -> None:
        for name in ("rate_hz", "speed_m_s", "yaw_rate_rad_s"):
            if not getattr(self, name) > 0:
                raise InvalidParameterError(f"{name} must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class RolloutResult:
    """How one autonomous rollout ended."""

    #: the event that ended it (SUCCESS, COLLISION, LEFT_WORKSPACE or TIMEOUT)
    event: Event
    duration_s: float
    #: gripper positions (steps + 1, 2), the start first
    path: FloatArray
    #: closest approach of the gripper centre to the obstacle surface (m)
    min_clearance_m: float
    #: |gripper yaw - policy rotation target| at grasp (rad), NaN without a grasp
    grasp_yaw_error_rad: float

    @property
    def success(self) -> bool:
        return self.event is Event.SUCCESS


def rollout_batch(
    policy: RobotPolicy, envs: list[Environment], params: RolloutParams = RolloutParams()
) -> list[RolloutResult]:
    """Autonomous rollouts that follow ``policy`` in every environment at once.

    One batched policy call per control step for all environments still
    running; each environment ends at its own event (`check_step`).
    """
    n = len(envs)
    if n == 0:
        return []
    dt = 1.0 / params.rate_hz
    step_m = params.speed_m_s * dt
    max_turn = params.yaw_rate_rad_s * dt
    rule = params.rule
    pos = np.array([e.start.position for e in envs])
    yaw = np.array([e.start.yaw_rad for e in envs])
    obstacles = np.array([e.obstacle.center for e in envs])
    targets = np.array([e.target.center for e in envs])
    places = np.array([e.place.center for e in envs])
    phase = [Phase.PICK] * n
    events: list[Event | None] = [None] * n
    durations = np.zeros(n)
    grasp_err = np.full(n, np.nan)
    min_clear = np.array(
        [float(signed_distance(p, e.obstacle)) for p, e in zip(pos, envs, strict=True)]
    )
    paths: list[list[FloatArray]] = [[p.copy()] for p in pos]
    max_steps = rule.max_steps(params.rate_hz)
    for k in range(1, max_steps + 1):
        live = [i for i in range(n) if events[i] is None]
        if not live:
            break
        goals = np.where(
            np.array([phase[i] is Phase.PICK for i in live])[:, None], targets[live], places[live]
        )
        states = make_states(pos[live], yaw[live], obstacles[live], goals)
        act = np.asarray(policy.actions(states), dtype=float)
        v = act[:, 0:2]
        norm = np.hypot(v[:, 0], v[:, 1])
        v = np.where(norm[:, None] > 1e-9, v / np.maximum(norm, 1e-12)[:, None], 0.0)
        pos[live] = pos[live] + step_m * v
        target_yaw = np.arctan2(act[:, 3], act[:, 2])
        yaw[live] = yaw[live] + np.clip(wrap_angle(target_yaw - yaw[live]), -max_turn, max_turn)
        elapsed = k * dt
        for j, i in enumerate(live):
            paths[i].append(pos[i].copy())
            min_clear[i] = min(min_clear[i], float(signed_distance(pos[i], envs[i].obstacle)))
            ev = check_step(
                rule, phase[i], pos[i], targets[i], places[i], envs[i].obstacle, elapsed
            )
            if ev is Event.GRASP:
                phase[i] = Phase.PLACE
                grasp_err[i] = abs(float(wrap_angle(np.array(target_yaw[j] - yaw[i]))))
            elif ev.ends_trial:
                events[i] = ev
                durations[i] = elapsed
    results = []
    for i in range(n):
        end = events[i]
        if end is None:  # unreachable unless timeout_s * rate_hz rounds below the clock
            end, durations[i] = Event.TIMEOUT, max_steps * dt
        results.append(
            RolloutResult(end, float(durations[i]), np.array(paths[i]), min_clear[i], grasp_err[i])
        )
    return results


@dataclass(frozen=True)
class SuccessRate:
    """A success proportion with its 95 % Wilson score interval."""

    successes: int
    trials: int
    low: float
    high: float

    @property
    def rate(self) -> float:
        return self.successes / self.trials


def success_rate(results: list[RolloutResult], confidence_level: float = 0.95) -> SuccessRate:
    """The success proportion of ``results`` with its Wilson interval (scipy.stats.binomtest)."""
    if not results:
        raise InvalidParameterError("success_rate needs at least one rollout")
    k = sum(r.success for r in results)
    ci = binomtest(k, len(results)).proportion_ci(confidence_level, method="wilson")
    return SuccessRate(k, len(results), float(ci.low), float(ci.high))

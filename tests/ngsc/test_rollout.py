"""Tests of the rollout rule and autonomous rollouts (ngsc.task, ngsc.rollout, ngsc.evaluation)."""

from __future__ import annotations

import numpy as np
import pytest

from ngsc.errors import InvalidParameterError
from ngsc.evaluation import held_out_environments, lwr_agreement
from ngsc.geometry import STUDY_ENVIRONMENTS, make_obstacle
from ngsc.network import load_default_policy
from ngsc.policy import AnalyticExpert
from ngsc.rollout import RolloutParams, rollout_batch, success_rate
from ngsc.task import Event, Phase, TaskRules, check_step

RULE = TaskRules()
OBSTACLE = make_obstacle(0.25, 0.25)
TARGET = np.array([0.1, 0.4])
PLACE = np.array([0.4, 0.1])


@pytest.mark.parametrize(
    ("phase", "position", "elapsed", "event"),
    [
        (Phase.PICK, [0.25, 0.25 + 0.025 + 0.009], 1.0, Event.COLLISION),
        (Phase.PICK, [0.25, 0.25 + 0.025 + 0.011], 1.0, Event.NONE),
        (Phase.PICK, [0.51, 0.2], 1.0, Event.LEFT_WORKSPACE),
        (Phase.PICK, [0.1, 0.419], 1.0, Event.GRASP),
        (Phase.PICK, [0.1, 0.421], 1.0, Event.NONE),
        (Phase.PLACE, [0.1, 0.41], 1.0, Event.NONE),
        (Phase.PLACE, [0.41, 0.1], 1.0, Event.SUCCESS),
        (Phase.PLACE, [0.3, 0.1], 60.0, Event.TIMEOUT),
        (Phase.PLACE, [0.41, 0.1], 60.0, Event.SUCCESS),
    ],
)
def test_success_rule(phase: Phase, position: list[float], elapsed: float, event: Event) -> None:
    got = check_step(RULE, phase, np.array(position), TARGET, PLACE, OBSTACLE, elapsed)
    assert got is event


def test_rule_parameters_are_checked() -> None:
    with pytest.raises(InvalidParameterError, match="timeout_s must be > 0, got 0"):
        TaskRules(timeout_s=0)
    with pytest.raises(InvalidParameterError, match="speed_m_s must be > 0"):
        RolloutParams(speed_m_s=-1.0)


def test_analytic_expert_completes_the_study_environments() -> None:
    results = rollout_batch(AnalyticExpert(), list(STUDY_ENVIRONMENTS.values()))
    assert all(r.success for r in results)
    for r in results:
        assert r.min_clearance_m >= RULE.min_obstacle_clearance_m
        assert r.path.shape[1] == 2 and 0 < r.duration_s < RULE.timeout_s


def test_a_policy_that_stands_still_times_out() -> None:
    class Still:
        def actions(self, states: np.ndarray) -> np.ndarray:
            return np.tile(np.array([0.0, 0.0, 1.0, 0.0]), (states.shape[0], 1))

    params = RolloutParams(rule=TaskRules(timeout_s=1.0))
    (r,) = rollout_batch(Still(), [STUDY_ENVIRONMENTS["E1"]], params)
    assert r.event is Event.TIMEOUT and r.duration_s == pytest.approx(1.0)


def test_success_rate_uses_the_wilson_interval() -> None:
    results = rollout_batch(AnalyticExpert(), list(STUDY_ENVIRONMENTS.values()))
    rate = success_rate(results)
    assert rate.successes == 4 and rate.trials == 4
    # Wilson 95 % for 4/4: [n / (n + z^2), 1]
    assert rate.low == pytest.approx(4 / (4 + 1.959964**2), rel=1e-5)
    assert rate.high == pytest.approx(1.0)


def test_held_out_environments_are_deterministic_and_distinct() -> None:
    a, b = held_out_environments(3), held_out_environments(3)
    assert a == b
    assert len({(e.obstacle.x_m, e.obstacle.y_m) for e in a}) == 3


@pytest.mark.slow
def test_shipped_policy_reaches_the_success_bar_on_50_held_out_environments() -> None:
    results = rollout_batch(load_default_policy(), held_out_environments(50))
    rate = success_rate(results)
    failures = [r.event.value for r in results if not r.success]
    assert rate.rate >= 0.98, f"success {rate.successes}/{rate.trials}, failures {failures}"


@pytest.mark.slow
def test_lwr_approximates_the_shipped_network() -> None:
    agreement = lwr_agreement(load_default_policy(), 1000, np.random.default_rng(2020))
    assert agreement.n_far + agreement.n_near == 1000
    assert agreement.mean_cosine_far >= 0.95
    assert agreement.lwr_outward_near > agreement.policy_outward_near

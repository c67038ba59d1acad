import numpy as np
import pytest

from ngsc.beliefs import (
    BeliefParams,
    check_beliefs,
    confidence,
    distance_beliefs,
    maxent_beliefs,
    predict_beliefs,
)
from ngsc.controllers import StepContext
from ngsc.errors import InvalidParameterError
from ngsc.geometry import STUDY_ENVIRONMENTS
from ngsc.registry import make_controller

GOALS = np.array([[0.1, 0.4], [0.4, 0.4]])


def test_distance_beliefs_are_inverse_square_distance():
    p = np.array([0.2, 0.4])  # 10 cm and 20 cm away
    b = distance_beliefs(p, GOALS, BeliefParams())
    np.testing.assert_allclose(b, [0.8, 0.2])
    np.testing.assert_allclose(
        distance_beliefs(np.array([0.25, 0.1]), GOALS, BeliefParams()), [0.5, 0.5]
    )


def test_distance_beliefs_at_a_goal_are_finite_and_confident():
    b = distance_beliefs(GOALS[0], GOALS, BeliefParams())
    assert np.all(np.isfinite(b)) and b[0] > 0.99


def test_maxent_beliefs_favour_the_goal_moved_toward():
    """Dragan & Srinivasa 2013: b_g ∝ exp(-beta (|U - g| - |S - g|))."""
    params = BeliefParams(method="maxent", rationality_per_m=10.0)
    start = np.array([0.25, 0.1])
    assert maxent_beliefs(start, start, GOALS, params) == pytest.approx([0.5, 0.5])
    moved = np.array([0.2, 0.2])  # toward goal 0
    b = maxent_beliefs(moved, start, GOALS, params)
    d_now = np.linalg.norm(GOALS - moved, axis=1)
    d_start = np.linalg.norm(GOALS - start, axis=1)
    logits = -10.0 * (d_now - d_start)
    np.testing.assert_allclose(b, np.exp(logits) / np.exp(logits).sum())
    assert b[0] > 0.5
    prior = maxent_beliefs(moved, start, GOALS, params, prior=np.array([0.1, 0.9]))
    assert prior[0] < b[0]


def test_predictor_is_selected_by_parameter_in_the_controllers():
    env = STUDY_ENVIRONMENTS["E1"]
    ctx = StepContext(env.object_positions(), env.obstacle, env.start.position)
    pose, a_h = [0.2, 0.2, 0.0], [0.05, 0.05, 0.0]
    for method in ("distance", "maxent"):
        from ngsc.controllers import ControllerParams

        ctl = make_controller("DC", ControllerParams(beliefs=BeliefParams(method=method)))
        expected = predict_beliefs(
            np.array(pose[:2]), ctx.start_xy, ctx.goals, BeliefParams(method=method)
        )
        np.testing.assert_allclose(ctl.step(pose, a_h, ctx).beliefs, expected)


def test_confidence_is_zero_when_uniform_and_one_when_certain():
    assert confidence(np.array([0.25] * 4)) == pytest.approx(0.0)
    assert confidence(np.array([1.0, 0.0, 0.0])) == pytest.approx(1.0)
    assert confidence(np.array([1.0])) == 1.0
    assert confidence(np.array([0.75, 0.25])) == pytest.approx(0.5)


def test_bad_belief_parameters_are_refused():
    with pytest.raises(InvalidParameterError, match="belief method"):
        BeliefParams(method="oracle")  # type: ignore[arg-type]
    with pytest.raises(InvalidParameterError, match="rationality_per_m"):
        BeliefParams(rationality_per_m=0.0)


def test_check_beliefs_accepts_valid_ones():
    np.testing.assert_array_equal(check_beliefs([0.2, 0.8], 2), [0.2, 0.8])

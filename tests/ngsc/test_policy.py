import numpy as np
import pytest

from ngsc.errors import InvalidStateError
from ngsc.geometry import sample_environment, signed_distance
from ngsc.policy import ACTION_DIM, AnalyticExpert, RobotPolicy, make_states


def test_expert_implements_the_batched_interface():
    expert = AnalyticExpert()
    assert isinstance(expert, RobotPolicy)
    rng = np.random.default_rng(0)
    states = make_states(
        rng.uniform(0, 0.5, (50, 2)), rng.uniform(-3, 3, 50), [0.25, 0.25], [0.1, 0.4]
    )
    actions = expert.actions(states)
    assert actions.shape == (50, ACTION_DIM)
    np.testing.assert_allclose(np.linalg.norm(actions[:, :2], axis=1), 1.0)
    np.testing.assert_allclose(np.linalg.norm(actions[:, 2:], axis=1), 1.0)


def test_expert_points_at_the_goal_far_from_the_obstacle():
    states = make_states([[0.1, 0.1]], 0.0, [0.45, 0.45], [0.3, 0.1])
    np.testing.assert_allclose(AnalyticExpert().actions(states)[0], [1.0, 0.0, 1.0, 0.0])


def test_expert_at_the_goal_stands_still_and_keeps_its_heading():
    states = make_states([[0.3, 0.1]], 0.5, [0.45, 0.45], [0.3, 0.1])
    a = AnalyticExpert().actions(states)[0]
    np.testing.assert_allclose(a, [0.0, 0.0, np.cos(0.5), np.sin(0.5)])


def test_expert_reaches_goals_around_the_obstacle():
    """Following the field at 0.1 m/s and 30 Hz reaches the goal without touching the pole.

    200 random environments rolled out together, one batched policy call per step.
    """
    rng = np.random.default_rng(3)
    envs = [sample_environment(rng) for _ in range(200)]
    obstacles = np.array([e.obstacle.center for e in envs])
    goals = np.array([e.target.center for e in envs])
    p = np.array([e.start.position for e in envs])
    reached = np.zeros(len(envs), dtype=bool)
    closest = np.full(len(envs), np.inf)
    expert = AnalyticExpert()
    for _step in range(1800):
        a = expert.actions(make_states(p, 0.0, obstacles, goals))
        p = np.where(reached[:, None], p, p + a[:, :2] * 0.1 / 30.0)
        d = [signed_distance(q, e.obstacle) for q, e in zip(p, envs, strict=True)]
        closest = np.minimum(closest, d)
        reached |= np.linalg.norm(p - goals, axis=1) < 0.01
        if reached.all():
            break
    assert reached.all(), np.flatnonzero(~reached)
    assert closest.min() > 0.0


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros((3, 7)), r"shape \(N, 8\)"),
        (np.zeros(8), r"shape \(N, 8\)"),
        (np.full((2, 8), np.nan), "finite"),
    ],
)
def test_expert_refuses_bad_states(bad, match):
    with pytest.raises(InvalidStateError, match=match):
        AnalyticExpert().actions(bad)

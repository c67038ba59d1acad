"""Tests of MaxEnt IOC (ngsc.ioc)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ngsc.errors import InvalidParameterError
from ngsc.geometry import make_obstacle
from ngsc.ioc import (
    IOCBatch,
    IOCParams,
    cell_centres,
    cell_features,
    expected_feature_counts,
    grid_path,
    learn_weights,
    log_likelihoods,
    move_costs,
    path_feature_counts,
    policy_probabilities,
    soft_value_iteration,
    to_cell,
    value_maps,
)
from ngsc.trajopt import generate_demonstrations

PARAMS = IOCParams(grid_size=16, epochs=6)


@pytest.fixture(scope="module")
def batch() -> IOCBatch:
    _, demos, _ = generate_demonstrations(6, 11)
    return IOCBatch.from_trajectories(
        [d.waypoints for d in demos],
        np.array([d.goal for d in demos]),
        np.array([d.obstacle for d in demos]),
        PARAMS,
    )


def test_grid_paths_are_8_connected_and_end_at_the_goal(batch: IOCBatch) -> None:
    for path, goal in zip(batch.paths, batch.goal_cells, strict=True):
        steps = np.abs(np.diff(path, axis=0))
        assert steps.max() <= 1 and np.all(steps.sum(axis=1) >= 1)
        np.testing.assert_array_equal(path[-1], goal)


def test_likelihood_gradient_is_expected_minus_demonstrated_features(batch: IOCBatch) -> None:
    w = np.array([3.0, 1.0, 0.5, 0.5])
    f = cell_features(batch.obstacles, PARAMS)
    costs = move_costs(f @ w)
    v = soft_value_iteration(costs, batch.goal_cells, PARAMS)
    pi = policy_probabilities(v, costs)
    p = IOCParams(grid_size=16, horizon_steps=3000)
    grad = expected_feature_counts(pi, f, batch.start_cells, batch.goal_cells, p)
    grad -= path_feature_counts(batch.paths, f)
    for k in range(4):
        e = np.zeros(4)
        e[k] = 1e-5
        numeric = (log_likelihoods(w + e, batch, p) - log_likelihoods(w - e, batch, p)) / 2e-5
        np.testing.assert_allclose(numeric, grad[:, k], rtol=1e-4, atol=1e-5)


def test_learned_cost_explains_demonstrations_better_than_uniform(batch: IOCBatch) -> None:
    learned = learn_weights(batch, PARAMS)
    uniform = learn_weights(batch, PARAMS, active=(True, False, False, False))
    ll_learned = log_likelihoods(learned.weights, batch, PARAMS).mean()
    ll_uniform = log_likelihoods(uniform.weights, batch, PARAMS).mean()
    assert ll_learned > ll_uniform
    assert learned.history[-1] > learned.history[0]
    assert learned.weights[1] > 0  # the pole's proximity is costly


def test_soft_cost_to_go_is_least_at_goal_and_grows_near_obstacle() -> None:
    p = IOCParams()
    w = np.array([3.0, 4.0, 0.2, 1.0])
    obstacle, goal = make_obstacle(0.25, 0.30), np.array([0.25, 0.10])
    cost_to_go = -value_maps(w, obstacle.center[None], goal[None], p)[0]
    g = to_cell(goal, p)
    assert cost_to_go[g[0], g[1]] == 0.0
    assert cost_to_go.min() == 0.0 and np.sum(cost_to_go == 0.0) == 1
    # equal distance from the goal: beside the pole costs more than in the open
    r = 0.30 - 0.025 - 0.02 - 0.10
    near = to_cell(goal + np.array([0.0, r]), p)
    far = to_cell(goal + r * np.array([math.sin(math.radians(70)), math.cos(math.radians(70))]), p)
    assert cost_to_go[near[0], near[1]] > cost_to_go[far[0], far[1]]
    centres = cell_centres(p)
    d_obs = np.hypot(*(centres - obstacle.center).T).T - obstacle.radius_m
    d_goal = np.hypot(*(centres - goal).T).T
    ring = (d_goal > 0.1) & (d_goal < 0.2)
    assert cost_to_go[ring & (d_obs < 0.03)].mean() > cost_to_go[ring & (d_obs > 0.1)].mean()


def test_grid_path_appends_goal_cell_when_short() -> None:
    p = IOCParams(grid_size=10)
    path = grid_path(np.array([[0.02, 0.02], [0.2, 0.02]]), np.array([0.26, 0.02]), p)
    np.testing.assert_array_equal(path[-1], to_cell(np.array([0.26, 0.02]), p))


def test_constant_weight_must_keep_the_partition_function_finite() -> None:
    with pytest.raises(InvalidParameterError, match="min_constant_weight must be > log 8"):
        IOCParams(min_constant_weight=2.0)

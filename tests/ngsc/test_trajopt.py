"""Tests of the trajectory optimizer (ngsc.trajopt)."""

from __future__ import annotations

import numpy as np
import pytest

from ngsc.errors import InvalidParameterError
from ngsc.geometry import TABLE_WORKSPACE, make_obstacle, signed_distance
from ngsc.trajopt import (
    TrajOptParams,
    _initial_path,
    _Problem,
    generate_demonstrations,
    optimize_trajectory,
)

OBSTACLE = make_obstacle(0.25, 0.25)


@pytest.mark.parametrize("pick", [True, False])
def test_jacobian_matches_central_differences(pick: bool) -> None:
    p = TrajOptParams()
    start, goal = np.array([0.24, 0.05]), np.array([0.25, 0.45])
    path = _initial_path(start, goal, OBSTACLE, 1.0, p)
    prob = _Problem(start, goal, OBSTACLE, pick, p, TABLE_WORKSPACE, path.shape[0] - 1)
    z = path[1:].ravel()
    z = z + np.random.default_rng(0).normal(0.0, 0.003, z.shape)
    if pick:
        z = np.append(z, 1.3)
    eps = 1e-7
    numeric = np.stack(
        [
            (prob.residuals(z + eps * e) - prob.residuals(z - eps * e)) / (2 * eps)
            for e in np.eye(z.size)
        ],
        axis=1,
    )
    np.testing.assert_allclose(prob.jacobian(z), numeric, atol=1e-6)


def test_pick_goes_around_the_obstacle_and_approaches_straight() -> None:
    p = TrajOptParams()
    demo = optimize_trajectory(np.array([0.25, 0.05]), np.array([0.25, 0.45]), OBSTACLE, "pick")
    assert demo.accepted
    assert np.min(signed_distance(demo.waypoints, OBSTACLE)) >= p.accept_clearance_m
    assert np.hypot(*(demo.waypoints[-1] - demo.goal)) <= p.goal_tolerance_m
    # the approach point is approach_distance from the goal, against the rotation target
    np.testing.assert_allclose(
        demo.approach, demo.goal - p.approach_distance_m * demo.rotation, atol=1e-12
    )
    # the last K segments run along the fingers' direction
    tail = demo.velocities()[-p.approach_steps :]
    assert np.all(tail @ demo.rotation > 0.99)
    assert np.hypot(*demo.rotation) == pytest.approx(1.0)


def test_short_pick_does_not_back_away_from_the_object() -> None:
    # start 7.5 cm from the object, beyond the 6 cm approach point
    start, goal = np.array([0.065, 0.381]), np.array([0.139, 0.371])
    demo = optimize_trajectory(start, goal, OBSTACLE, "pick")
    to_goal = goal - demo.waypoints[:-1]
    to_goal /= np.hypot(to_goal[:, 0], to_goal[:, 1])[:, None]
    assert demo.accepted
    assert np.all(np.sum(demo.velocities() * to_goal, axis=1) > 0.0)


def test_passes_the_pole_on_the_side_away_from_it() -> None:
    # the pole stands just right of the line start -> goal (heading +y): go left (-x)
    demo = optimize_trajectory(
        np.array([0.26, 0.05]), np.array([0.26, 0.45]), make_obstacle(0.265, 0.25), "place"
    )
    closest = demo.waypoints[np.argmin(np.abs(demo.waypoints[:, 1] - 0.25))]
    assert closest[0] < 0.265 - 0.025


def test_place_reaches_goal_without_approach_terms() -> None:
    demo = optimize_trajectory(np.array([0.1, 0.1]), np.array([0.4, 0.4]), OBSTACLE, "place")
    assert demo.accepted and demo.phase == "place"


def test_demonstrations_are_deterministic_from_the_seed() -> None:
    a = generate_demonstrations(2, 7)
    b = generate_demonstrations(2, 7)
    c = generate_demonstrations(2, 8)
    assert len(a[1]) == len(b[1])
    for da, db in zip(a[1], b[1], strict=True):
        np.testing.assert_array_equal(da.waypoints, db.waypoints)
    assert not np.array_equal(a[1][0].waypoints, c[1][0].waypoints)


def test_progress_is_called_per_environment() -> None:
    calls: list[int] = []
    generate_demonstrations(2, 3, progress=calls.append)
    assert calls == [1, 1]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"min_segments": 2}, "need 4 <= min_segments <= max_segments, got 2, 80"),
        ({"w_goal": 0.0}, "w_goal must be > 0, got 0.0"),
        ({"approach_steps": 8}, r"approach_steps must be in \[1, min_segments\)"),
    ],
)
def test_bad_parameters_are_refused(kwargs: dict[str, float], message: str) -> None:
    with pytest.raises(InvalidParameterError, match=message):
        TrajOptParams(**kwargs)  # type: ignore[arg-type]


def test_bad_phase_and_seed_are_refused() -> None:
    with pytest.raises(InvalidParameterError, match="phase must be 'pick' or 'place'"):
        optimize_trajectory(np.zeros(2), np.ones(2) * 0.3, OBSTACLE, "carry")
    with pytest.raises(InvalidParameterError, match="seed must be >= 0, got -1"):
        generate_demonstrations(1, -1)

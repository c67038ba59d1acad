"""Metrics on hand-made trajectories whose answers are known."""

import numpy as np
import pandas as pd
import pytest
from hypothesis import given
from hypothesis import strategies as st

from analysis.metrics import (
    cosine_distance_steps,
    mean_cosine_distance,
    obstacle_surface_distance_m,
    path_length_m,
    trial_metrics,
)

OBSTACLE = {"x_m": 0.25, "y_m": 0.25, "radius_m": 0.03}


def _trial(trial_id: int, participant: str = "P01", outcome: str = "success", **kw) -> dict:
    row = {
        "trial_id": trial_id,
        "participant": participant,
        "method": "NG",
        "environment": "E1",
        "set_index": 1,
        "episode_index": trial_id,
        "attempt": 1,
        "study_id": 1,
        "practice": False,
        "status": "completed",
        "outcome": outcome,
        "success": outcome == "success",
        "duration_s": 12.5,
    }
    row.update(kw)
    return row


def _samples(trial_id: int, xy: np.ndarray, user: np.ndarray, cmd: np.ndarray, obstacle_d=None):
    n = len(xy)
    return pd.DataFrame(
        {
            "trial_id": trial_id,
            "step": np.arange(n),
            "x_m": xy[:, 0],
            "y_m": xy[:, 1],
            "user_vx": user[:, 0],
            "user_vy": user[:, 1],
            "cmd_vx": cmd[:, 0],
            "cmd_vy": cmd[:, 1],
            "obstacle_distance_m": np.full(n, np.nan) if obstacle_d is None else obstacle_d,
        }
    )


def test_path_length_of_a_3_4_5_path() -> None:
    # (0,0) -> (0.03,0) -> (0.03,0.04): 0.03 + 0.04 = 0.07 m
    assert path_length_m(np.array([0.0, 0.03, 0.03]), np.array([0.0, 0.0, 0.04])) == pytest.approx(
        0.07
    )


def test_obstacle_distance_is_to_the_surface() -> None:
    d = obstacle_surface_distance_m(np.array([0.25, 0.35]), np.array([0.30, 0.25]), OBSTACLE)
    np.testing.assert_allclose(d, [0.05 - 0.03, 0.10 - 0.03])


def test_cosine_distance_identical_orthogonal_opposite_zero() -> None:
    user = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 2.0], [0.0, 0.0], [0.3, 0.4]])
    cmd = np.array([[3.0, 0.0], [0.0, 5.0], [0.0, -1.0], [1.0, 1.0], [0.0, 0.0]])
    d = cosine_distance_steps(user, cmd)
    # identical direction 0, orthogonal 1, opposite 2, no input -> NaN, zero executed -> 1
    np.testing.assert_allclose(d[[0, 1, 2, 4]], [0.0, 1.0, 2.0, 1.0], atol=1e-12)
    assert np.isnan(d[3])
    assert mean_cosine_distance(user, cmd) == pytest.approx((0 + 1 + 2 + 1) / 4)


@given(
    st.floats(-3.0, 3.0),
    st.floats(0.01, 5.0),
    st.floats(0.01, 5.0),
    st.floats(-np.pi, np.pi),
)
def test_cosine_distance_is_one_minus_cos_of_the_angle(base, r_user, r_cmd, angle) -> None:
    user = r_user * np.array([[np.cos(base), np.sin(base)]])
    cmd = r_cmd * np.array([[np.cos(base + angle), np.sin(base + angle)]])
    assert cosine_distance_steps(user, cmd)[0] == pytest.approx(1 - np.cos(angle), abs=1e-9)


def test_trial_metrics_known_answers() -> None:
    # Trial 1: a straight pass along y = 0.30 from x = 0.10 to 0.40 in 30 steps:
    # length 0.30 m, closest approach to the obstacle surface 0.05 - 0.03 = 0.02 m.
    x = np.linspace(0.10, 0.40, 31)
    xy1 = np.column_stack([x, np.full_like(x, 0.30)])
    user1 = np.tile([1.0, 0.0], (31, 1))
    user1[:5] = 0.0  # no input yet: not counted in the cosine mean
    cmd1 = user1.copy()
    cmd1[5:15] = [0.0, 1.0]  # 10 orthogonal steps out of 26 with input
    # Trial 2: starts far away (no segment across trials), with the distance column filled.
    xy2 = np.array([[0.0, 0.0], [0.0, 0.1]])
    user2 = np.array([[0.0, 1.0], [0.0, 1.0]])
    samples = pd.concat(
        [
            _samples(1, xy1, user1, cmd1),
            _samples(2, xy2, user2, user2, obstacle_d=np.array([0.2, 0.1])),
        ],
        ignore_index=True,
    )
    trials = pd.DataFrame(
        [
            _trial(1),
            _trial(2, outcome="timeout"),
            _trial(3, status="aborted", outcome=None),
            _trial(4, practice=True),
        ]
    )
    envs = pd.DataFrame([{"study_id": 1, "name": "E1", "spec": {"obstacle": OBSTACLE}}])
    m = trial_metrics(trials, samples, envs).set_index("trial_id")
    assert list(m.index) == [1, 2]  # aborted and practice trials are not analysed
    assert m.at[1, "travel_cm"] == pytest.approx(30.0)
    assert m.at[1, "proximity_cm"] == pytest.approx(2.0)
    assert m.at[1, "cosine_dist"] == pytest.approx(10 / 26)
    assert m.at[1, "cosine_e2"] == pytest.approx(100 * 10 / 26)
    assert m.at[1, "n_input_steps"] == 26
    assert m.at[1, "duration_s"] == 12.5
    assert bool(m.at[1, "success"]) and not bool(m.at[1, "timeout"])
    assert m.at[2, "travel_cm"] == pytest.approx(10.0)
    assert m.at[2, "proximity_cm"] == pytest.approx(10.0)
    assert m.at[2, "cosine_dist"] == pytest.approx(0.0)
    assert bool(m.at[2, "timeout"]) and not bool(m.at[2, "success"])


def test_trial_without_samples_is_kept_with_empty_metrics() -> None:
    trials = pd.DataFrame([_trial(7)])
    empty = _samples(7, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2)))
    m = trial_metrics(trials, empty)
    assert len(m) == 1
    assert m.loc[0, "n_samples"] == 0
    assert np.isnan(m.loc[0, "travel_cm"])

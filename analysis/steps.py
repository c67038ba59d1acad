"""The per-step measures behind the per-trial metrics (`analysis.metrics`), numpy only.

Path length, the distance to the obstacle's surface and the cosine distance
between the user's and the executed command, on arrays of one trial's steps.
`analysis.metrics` builds the per-trial table from them; a simulated
participant's questionnaire answers and the calibration's statistics read
them here, so that a process that only runs trials does not import pandas.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

#: a step has input when the user's planar command is longer than this (m/s)
INPUT_EPS = 1e-9


def path_length_m(x_m: np.ndarray, y_m: np.ndarray) -> float:
    """Return the length (m) of the polyline through the points (x_m, y_m)."""
    x, y = np.asarray(x_m, dtype=float), np.asarray(y_m, dtype=float)
    return float(np.hypot(np.diff(x), np.diff(y)).sum())


def obstacle_surface_distance_m(
    x_m: np.ndarray, y_m: np.ndarray, obstacle: Mapping[str, float]
) -> np.ndarray:
    """Return the distance (m) from each gripper centre to the cylinder obstacle's surface."""
    d = (
        np.hypot(np.asarray(x_m) - obstacle["x_m"], np.asarray(y_m) - obstacle["y_m"])
        - obstacle["radius_m"]
    )
    return np.asarray(d)


def cosine_distance_steps(
    user_xy: np.ndarray, cmd_xy: np.ndarray, input_eps: float = INPUT_EPS
) -> np.ndarray:
    """Return 1 - cos(user, cmd) per step; NaN where the user gave no input.

    ``user_xy`` and ``cmd_xy`` have shape (n, 2). A zero executed command
    under non-zero input gives 1 (see the module docstring).
    """
    user = np.asarray(user_xy, dtype=float).reshape(-1, 2)
    cmd = np.asarray(cmd_xy, dtype=float).reshape(-1, 2)
    user_norm = np.hypot(user[:, 0], user[:, 1])
    cmd_norm = np.hypot(cmd[:, 0], cmd[:, 1])
    has_input = user_norm > input_eps
    moving = cmd_norm > input_eps
    dot = user[:, 0] * cmd[:, 0] + user[:, 1] * cmd[:, 1]
    denom = np.where(has_input & moving, user_norm * cmd_norm, 1.0)
    cos = np.where(has_input & moving, np.clip(dot / denom, -1.0, 1.0), 0.0)
    return np.where(has_input, 1.0 - cos, np.nan)


def mean_cosine_distance(
    user_xy: np.ndarray, cmd_xy: np.ndarray, input_eps: float = INPUT_EPS
) -> float:
    """Return the mean cosine distance over the steps with input (NaN if none)."""
    d = cosine_distance_steps(user_xy, cmd_xy, input_eps)
    return float(np.nanmean(d)) if np.isfinite(d).any() else float("nan")

"""Per-trial metrics of Section VIII (duration, travel, proximity, cosine distance) and safety.

Definitions (all planar, in the table frame):

- **duration** (s): ``trials.duration_s``, from the first user input to the
  release, as the platform records it. NaN when the trial had no input.
- **travel distance** (cm): length of the polyline through the reached
  gripper positions ``(x_m, y_m)`` of all samples of the trial, in step
  order, times 100.
- **minimum proximity** (cm): the smallest distance from the gripper centre
  to the obstacle's surface (the obstacle is a vertical cylinder, so this is
  the distance from the gripper centre to the cylinder axis minus its
  radius) over the trial, times 100. Negative means the gripper centre was
  inside the obstacle. Taken from ``samples.obstacle_distance_m``; samples
  where it is NULL use the environment's obstacle from ``environments.spec``.
- **cosine distance**: ``1 - cos(angle)`` between the planar raw user command
  ``(user_vx, user_vy)`` and the planar executed command ``(cmd_vx, cmd_vy)``,
  averaged over the steps with input, i.e. where ``|user| > input_eps``.
  0 means the executed command points where the user pushed, 1 orthogonal,
  2 opposite. A step with input whose executed command is zero
  (``|cmd| <= input_eps``) counts as distance 1: none of the user's command
  was executed, which is the cosine distance of a command with no component
  along the user's. Such steps are counted per trial (``n_zero_cmd_steps``)
  so a reader can see how often it happened. Table I reports it x 1e-2
  (column ``cosine_e2`` = 100 x distance).
- **success** / **timeout**: from ``trials.outcome``.

Safety (not in the paper; :data:`SAFETY_METRICS`): whether, how deep and how
long the gripper entered the obstacle. Like the proximity metric, it is about
the gripper *centre* and the same distance ``d`` (``obstacle_distance_m``,
NULL samples from the spec): a sample is **inside** when ``d < -ENTRY_EPS_M``
(1 nm, only to absorb floating-point round-off of the distance). The fingers
reach a few centimetres beyond the centre, so they can touch the pole while
the centre stays outside: these measures are a lower bound of contact, not a
collision detector.

- **entered** (bool): some sample of the trial was inside. A path that grazes
  the surface (``d`` reaching exactly 0, or staying ``>= 0``) did not enter.
  NA when the trial has no distance at all (no samples, no obstacle in the
  spec).
- **depth** (cm): the deepest penetration, ``max(-d, 0)`` over the trial,
  times 100; 0 when the trial did not enter.
- **time inside** (s): the summed duration of the samples inside. A sample
  lasts until the next sample's ``t_s`` (the state it records holds until
  the next step); the last sample of a trial has no next one and lasts as
  long as the interval before it (the loop's period where the trial ended,
  which a trial-wide median would smooth over when the loop slowed down).
  0 when the trial did not enter; NaN when it entered but a duration is
  unknown (``t_s`` absent or NULL, or a trial of one sample).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

# the per-step measures, numpy only (a trial worker reads them without pandas)
from analysis.steps import (
    INPUT_EPS,
    cosine_distance_steps,
    mean_cosine_distance,
    obstacle_surface_distance_m,
    path_length_m,
)

__all__ = [
    "ENTRY_EPS_M",
    "INPUT_EPS",
    "METRICS",
    "METRIC_LABELS",
    "METRIC_LONG_NAMES",
    "METRIC_UNITS",
    "SAFETY_LABELS",
    "SAFETY_LONG_NAMES",
    "SAFETY_METRICS",
    "SAFETY_UNITS",
    "cosine_distance_steps",
    "mean_cosine_distance",
    "obstacle_surface_distance_m",
    "path_length_m",
    "trial_metrics",
]

#: a sample is inside the obstacle when its surface distance is below -ENTRY_EPS_M (m)
ENTRY_EPS_M = 1e-9

METRICS: tuple[str, ...] = ("duration_s", "travel_cm", "proximity_cm", "cosine_e2")
"""The four metrics of Table I, in the paper's column order."""

METRIC_LABELS: dict[str, str] = {
    "duration_s": "Duration",
    "travel_cm": "Travel Dist.",
    "proximity_cm": "Proximity",
    "cosine_e2": "Cosine Dist.",
}
METRIC_UNITS: dict[str, str] = {
    "duration_s": "s",
    "travel_cm": "cm",
    "proximity_cm": "cm",
    "cosine_e2": "x 1e-2",
}
METRIC_LONG_NAMES: dict[str, str] = {
    "duration_s": "task duration",
    "travel_cm": "travel distance",
    "proximity_cm": "minimum proximity to the obstacle",
    "cosine_e2": "cosine distance",
}

SAFETY_METRICS: tuple[str, ...] = ("entered", "depth_cm", "time_inside_s")
"""The per-trial safety measures (not in the paper's Table I; see the module docstring)."""

SAFETY_LABELS: dict[str, str] = {
    "entered": "Entered",
    "depth_cm": "Depth",
    "time_inside_s": "Time inside",
}
SAFETY_UNITS: dict[str, str] = {
    "entered": "% of trials",
    "depth_cm": "cm",
    "time_inside_s": "s",
}
SAFETY_LONG_NAMES: dict[str, str] = {
    "entered": "share of trials in which the gripper centre entered the obstacle",
    "depth_cm": "depth of an entry (a trial's deepest penetration of the gripper centre)",
    "time_inside_s": "time the gripper centre spent inside the obstacle",
}


def trial_metrics(
    trials: pd.DataFrame,
    samples: pd.DataFrame,
    environments: pd.DataFrame | None = None,
    *,
    input_eps: float = INPUT_EPS,
) -> pd.DataFrame:
    """Return one row of metrics per completed, non-practice trial.

    ``trials`` and ``samples`` are the long frames of
    :func:`analysis.load.load_study` (samples sorted by trial and step).
    Columns: the trial's identifiers (``trial_id``, ``participant``,
    ``method``, ``environment``, ``set_index``, ``episode_index``,
    ``attempt``), ``outcome``, ``success``, ``timeout``, the four
    :data:`METRICS`, ``cosine_dist`` (unscaled), ``n_samples``,
    ``n_input_steps`` and ``n_zero_cmd_steps``, and the three
    :data:`SAFETY_METRICS` (``entered`` a nullable boolean). A trial without
    samples has NaN metrics (``entered`` NA) and ``n_samples`` 0; it is
    kept, not dropped. ``samples`` without a ``t_s`` column give NaN
    ``time_inside_s`` for the trials that entered.
    """
    analysed = trials[
        (trials["status"] == "completed") & ~trials["practice"].fillna(False).astype(bool)
    ]
    keep = [
        c
        for c in (
            "trial_id",
            "participant",
            "method",
            "environment",
            "set_index",
            "episode_index",
            "attempt",
            "study_id",
            "outcome",
            "success",
            "duration_s",
        )
        if c in analysed.columns
    ]
    out = analysed[keep].reset_index(drop=True).copy()
    out["timeout"] = out["outcome"] == "timeout"
    out["success"] = out["outcome"] == "success"

    s = samples[samples["trial_id"].isin(out["trial_id"])]
    per_trial = _sample_metrics(s, out, environments, input_eps)
    out = out.merge(per_trial, on="trial_id", how="left")
    out["n_samples"] = out["n_samples"].fillna(0).astype(int)
    out["n_input_steps"] = out["n_input_steps"].fillna(0).astype(int)
    out["n_zero_cmd_steps"] = out["n_zero_cmd_steps"].fillna(0).astype(int)
    out["cosine_e2"] = 100.0 * out["cosine_dist"]
    out["entered"] = out["entered"].astype("boolean")
    return out


def _sample_metrics(
    s: pd.DataFrame,
    trials: pd.DataFrame,
    environments: pd.DataFrame | None,
    input_eps: float,
) -> pd.DataFrame:
    """Vectorised per-trial reductions over samples sorted by (trial_id, step)."""
    columns = [
        "trial_id",
        "n_samples",
        "travel_cm",
        "proximity_cm",
        "cosine_dist",
        "n_input_steps",
        "n_zero_cmd_steps",
        *SAFETY_METRICS,
    ]
    if s.empty:
        frame = pd.DataFrame({c: pd.Series(dtype=float) for c in columns})
        frame["entered"] = frame["entered"].astype("boolean")
        return frame
    if not s["trial_id"].is_monotonic_increasing:
        s = s.sort_values(["trial_id", "step"], kind="stable")
    tid = s["trial_id"].to_numpy()
    x = s["x_m"].to_numpy(dtype=float)
    y = s["y_m"].to_numpy(dtype=float)
    starts = np.flatnonzero(np.r_[True, tid[1:] != tid[:-1]])
    ids = tid[starts]
    counts = np.diff(np.r_[starts, len(tid)])

    step_len = np.r_[0.0, np.hypot(np.diff(x), np.diff(y))]
    step_len[starts] = 0.0  # no segment across two trials
    travel_m = np.add.reduceat(step_len, starts)

    obstacle_d = s["obstacle_distance_m"].to_numpy(dtype=float).copy()
    missing = np.isnan(obstacle_d)
    if missing.any() and environments is not None and not environments.empty:
        obstacle_d[missing] = _distance_from_spec(s[missing], trials, environments)
    # fmin ignores NaN; a trial with no distance at all stays NaN.
    proximity_m = np.fmin.reduceat(obstacle_d, starts)

    user = s[["user_vx", "user_vy"]].to_numpy(dtype=float)
    cmd = s[["cmd_vx", "cmd_vy"]].to_numpy(dtype=float)
    d = cosine_distance_steps(user, cmd, input_eps)
    has_input = np.isfinite(d)
    zero_cmd = has_input & (np.hypot(cmd[:, 0], cmd[:, 1]) <= input_eps)
    n_input = np.add.reduceat(has_input.astype(np.int64), starts)
    sum_d = np.add.reduceat(np.where(has_input, d, 0.0), starts)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_d = np.where(n_input > 0, sum_d / np.maximum(n_input, 1), np.nan)
    t = s["t_s"].to_numpy(dtype=float) if "t_s" in s else np.full(len(s), np.nan)
    entered, depth_m, inside_s = _safety(obstacle_d, proximity_m, t, starts, counts)
    return pd.DataFrame(
        {
            "trial_id": ids,
            "n_samples": counts,
            "travel_cm": 100.0 * travel_m,
            "proximity_cm": 100.0 * proximity_m,
            "cosine_dist": mean_d,
            "n_input_steps": n_input,
            "n_zero_cmd_steps": np.add.reduceat(zero_cmd.astype(np.int64), starts),
            "entered": entered,
            "depth_cm": 100.0 * depth_m,
            "time_inside_s": inside_s,
        }
    )


def _safety(
    obstacle_d: np.ndarray,
    proximity_m: np.ndarray,
    t_s: np.ndarray,
    starts: np.ndarray,
    counts: np.ndarray,
) -> tuple[pd.arrays.BooleanArray, np.ndarray, np.ndarray]:
    """Per trial: entered (NA without any distance), depth (m) and time inside (s).

    ``obstacle_d`` and ``t_s`` are per sample, trials contiguous from
    ``starts`` with ``counts`` samples; ``proximity_m`` is the per-trial
    minimum of ``obstacle_d``. See the module docstring for the definitions.
    """
    inside = obstacle_d < -ENTRY_EPS_M  # NaN is not inside
    known = np.logical_or.reduceat(np.isfinite(obstacle_d), starts)
    entered = np.logical_or.reduceat(inside, starts)
    # Each sample lasts until the next one; a trial's last sample as long as the one before.
    step = np.diff(t_s)
    duration = np.r_[step, np.nan]
    ends = starts + counts - 1
    duration[ends] = np.where(counts > 1, np.r_[np.nan, step][ends], np.nan)
    inside_s = np.add.reduceat(np.where(inside, duration, 0.0), starts)
    depth_m = np.where(entered, -proximity_m, 0.0)
    return (
        pd.array(np.where(known, entered, pd.NA), dtype="boolean"),
        np.where(known, depth_m, np.nan),
        np.where(known, inside_s, np.nan),
    )


def _distance_from_spec(
    s: pd.DataFrame, trials: pd.DataFrame, environments: pd.DataFrame
) -> np.ndarray:
    """Obstacle surface distance from the environment spec, for samples lacking it."""
    env_of_trial = trials.set_index("trial_id")["environment"]
    study_of_trial = trials.set_index("trial_id")["study_id"] if "study_id" in trials else None
    out = np.full(len(s), np.nan)
    tids = s["trial_id"].to_numpy()
    for tid in np.unique(tids):
        env = env_of_trial.get(tid)
        rows = environments[environments["name"] == env]
        if study_of_trial is not None and len(rows) > 1:
            rows = rows[rows["study_id"] == study_of_trial.get(tid)]
        if rows.empty:
            continue
        obstacle = rows.iloc[0]["spec"].get("obstacle")
        if not obstacle:
            continue
        mask = tids == tid
        out[mask] = obstacle_surface_distance_m(
            s["x_m"].to_numpy()[mask], s["y_m"].to_numpy()[mask], obstacle
        )
    return out

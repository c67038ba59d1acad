"""Per-trial summary statistics: what calibration compares between a pilot and a simulation.

One function (`trial_statistics`) computes them from one trial's samples and
events, whether the trial was read from a study database (`pilot_trials`) or
simulated a moment ago (`study.calibration.simulate`), so the two sides of a
fit are measured the same way. Positions are the reached gripper positions
in the table frame; times are the trial's ``t_s``.

Statistics (`STATISTICS`, with units):

- ``duration_s``, ``travel_cm``, ``proximity_cm``, ``cosine_e2``: Table I's,
  as `analysis.metrics` defines them (duration from the first input to the
  release; the path's length; the closest approach of the gripper centre to
  the pole's surface; 100 x the mean cosine distance between the user's and
  the executed command);
- ``start_s``: time of the first input;
- ``grasp_s``: from the first input to the grasp of the red object;
- ``cruise_cm_s``: the 90th percentile of the gripper's speed after the first
  input (how fast the participant drives when it drives);
- ``pause_pct``: % of the time after the first input the gripper stood still
  (speed below 0.5 cm/s);
- ``border_pct``: % of the samples within 2 cm of the workspace's edge;
- ``turn_deg_s``: the median absolute turning rate of the gripper's heading
  while it moves faster than 2 cm/s (wandering, corrections);
- ``approach_deg``: the angle between the final approach to the red object
  (its last 6 cm) and the straight line from the start to it, and the same for
  the place from the grasp, averaged (approach directions);
- ``overshoot_cm``: how far the gripper went past the object and the place
  along its final approach before the grasp and the release, averaged;
- ``near_speed_ratio``: the median speed within 5 cm of the pole's surface
  over the cruise speed (caution near the pole); NaN if it never came that
  close;
- ``wiggle_mm``: the path resampled every 5 mm of its length, the median
  distance of each point from the chord between the points 8 cm before and
  after it along the path (how far the path bends away from straight at the
  scale a wandering heading bends it; independent of speed);
- ``heading_change_deg``: on the same resampled path, the median absolute
  change of the heading of 2 cm chords over 4 cm of path (wandering and
  corrections, by path length rather than time);
- ``excess_pct``: the path's length over the straight start -> object ->
  place distance, minus 1, in % (any way other than the straight one);
- ``approach_turn_deg``: the angle between the path's chord from 15 cm to 6
  cm before the object (and before the place) and the chord from 6 cm to it,
  averaged (how much the final approach turns: approach directions);
- ``arrive_speed_ratio``: the speed on first coming within 1 cm of the
  object (and of the place) over the cruise speed, averaged (braking late);
- ``failed_triggers``: trigger pulls that grasped nothing or were refused, and
  releases off the place;
- ``push_pct``: the mean magnitude of the user's planar command, % of the
  joystick's maximum speed (how hard the participant pushes).

A statistic a trial cannot have (no grasp, no pass near the pole) is NaN and
left out of the means. A trial that failed (a timeout) has no statistics:
Table I leaves failed trials out of its metrics, and so does calibration, on
both sides of a fit.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from analysis.steps import mean_cosine_distance, path_length_m
from ngsc.geometry import Environment, Workspace
from ngsc.types import FloatArray

STATISTICS: dict[str, str] = {
    "duration_s": "s",
    "travel_cm": "cm",
    "proximity_cm": "cm",
    "cosine_e2": "x 1e-2",
    "start_s": "s",
    "grasp_s": "s",
    "cruise_cm_s": "cm/s",
    "pause_pct": "%",
    "border_pct": "%",
    "turn_deg_s": "deg/s",
    "approach_deg": "deg",
    "overshoot_cm": "cm",
    "near_speed_ratio": "",
    "wiggle_mm": "mm",
    "heading_change_deg": "deg",
    "excess_pct": "%",
    "approach_turn_deg": "deg",
    "arrive_speed_ratio": "",
    "failed_triggers": "",
    "push_pct": "%",
}
"""Every statistic `trial_statistics` returns, with its unit."""

#: below this speed (m/s) the gripper stands still
_STILL_M_S = 0.005
#: within this distance (m) of the workspace's edge a sample is at the border
_BORDER_M = 0.02
#: faster than this (m/s) the heading of the motion is meaningful
_HEADING_SPEED_M_S = 0.02
#: the final approach: the last this many metres to the object or the place
_APPROACH_M = 0.06
#: within this distance (m) of the pole's surface it is near the pole
_NEAR_POLE_M = 0.05
#: the path's resampling step (m) for the statistics of its shape
_PATH_STEP_M = 0.005
#: ``wiggle_mm``'s chord reaches this far (m) along the path on each side of a point
_WIGGLE_HALF_M = 0.08
#: ``heading_change_deg``: headings of chords this long (m), compared this far (m) apart
_HEADING_CHORD_M = 0.02
_HEADING_LAG_M = 0.04
#: ``approach_turn_deg`` compares the chord from this far (m) to `_APPROACH_M` with the last
_APPROACH_FAR_M = 0.15
#: ``arrive_speed_ratio``: the speed on first coming this close (m) to a goal
_ARRIVE_M = 0.01


@dataclass(frozen=True)
class TrialRecord:
    """One completed trial as calibration reads it: samples as arrays, events, what it was."""

    participant: str
    method: str
    environment: str
    duration_s: float
    t_s: FloatArray
    x_m: FloatArray
    y_m: FloatArray
    #: the user's and the executed planar command, shape (n, 2), m/s
    user_xy: FloatArray
    cmd_xy: FloatArray
    #: events as (t_s, kind, detail)
    events: tuple[tuple[float, str, str], ...]
    #: whether the trial ended with the object on the place (not a timeout)
    success: bool = True


def _event_times(events: Iterable[tuple[float, str, str]], kind: str) -> list[float]:
    return [float(t) for t, k, _ in events if k == kind]


def _speeds(t: FloatArray, x: FloatArray, y: FloatArray) -> FloatArray:
    dt = np.diff(t)
    step = np.hypot(np.diff(x), np.diff(y))
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.where(dt > 0, step / np.where(dt > 0, dt, 1.0), 0.0)
    return v


def _resampled(x: FloatArray, y: FloatArray, step: float) -> tuple[FloatArray, FloatArray]:
    """The path at every ``step`` metres of its length (linear interpolation)."""
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
    q = np.arange(0.0, float(s[-1]), step)
    return np.interp(q, s, x), np.interp(q, s, y)


def _shape_statistics(x: FloatArray, y: FloatArray) -> tuple[float, float]:
    """(``wiggle_mm``, ``heading_change_deg``) of a path (module docstring); NaN if too short."""
    px, py = _resampled(x, y, _PATH_STEP_M)
    wiggle = heading = math.nan
    k = round(_WIGGLE_HALF_M / _PATH_STEP_M)
    if len(px) > 2 * k + 2:
        ax, ay, bx, by = px[: -2 * k], py[: -2 * k], px[2 * k :], py[2 * k :]
        cx, cy = px[k:-k], py[k:-k]
        chord = np.hypot(bx - ax, by - ay)
        # A chord much shorter than its path turned back on itself: no bend to measure.
        ok = chord > 0.75 * 2 * _WIGGLE_HALF_M
        if ok.any():
            cross = np.abs((bx - ax) * (cy - ay) - (by - ay) * (cx - ax))
            wiggle = 1000.0 * float(np.median(cross[ok] / chord[ok]))
    c, lag = round(_HEADING_CHORD_M / _PATH_STEP_M), round(_HEADING_LAG_M / _PATH_STEP_M)
    if len(px) > c + lag + 2:
        h = np.arctan2(py[c:] - py[:-c], px[c:] - px[:-c])
        change = np.abs(np.angle(np.exp(1j * (h[lag:] - h[:-lag]))))
        heading = math.degrees(float(np.median(change)))
    return wiggle, heading


def _approach_turn_and_arrival(
    t: FloatArray,
    x: FloatArray,
    y: FloatArray,
    v: FloatArray,
    until_s: float,
    since_s: float,
    goal: tuple[float, float],
) -> tuple[float, float]:
    """(the final approach's turn in degrees, the speed on arriving within `_ARRIVE_M`, m/s)."""
    sel = (t >= since_s) & (t <= until_s)
    px, py = x[sel], y[sel]
    d = np.hypot(px - goal[0], py - goal[1])
    turn = arrive = math.nan
    near, far = np.flatnonzero(d > _APPROACH_M), np.flatnonzero(d > _APPROACH_FAR_M)
    if len(near) and len(far) and far[-1] < near[-1]:
        i, j = int(far[-1]), int(near[-1])
        a = np.array([px[j] - px[i], py[j] - py[i]])
        b = np.array([goal[0] - px[j], goal[1] - py[j]])
        norm = float(np.linalg.norm(a) * np.linalg.norm(b))
        if norm > 1e-12:
            turn = math.degrees(math.acos(min(max(float(a @ b) / norm, -1.0), 1.0)))
    # v[i] is the speed from sample i to i + 1: the one arriving at sample i + 1.
    arrived = np.flatnonzero(sel[1:] & (np.hypot(x[1:] - goal[0], y[1:] - goal[1]) < _ARRIVE_M))
    if len(arrived):
        arrive = float(v[int(arrived[0])])
    return turn, arrive


def _approach_and_overshoot(
    t: FloatArray,
    x: FloatArray,
    y: FloatArray,
    until_s: float,
    since_s: float,
    goal: tuple[float, float],
    origin: tuple[float, float],
) -> tuple[float, float]:
    """(angle in degrees of the final approach against origin->goal, overshoot in cm)."""
    sel = (t >= since_s) & (t <= until_s)
    if sel.sum() < 3:
        return math.nan, math.nan
    px, py = x[sel], y[sel]
    d = np.hypot(px - goal[0], py - goal[1])
    outside = np.flatnonzero(d > _APPROACH_M)
    if len(outside) == 0:
        return math.nan, math.nan
    entry = int(outside[-1])
    ex, ey = goal[0] - px[entry], goal[1] - py[entry]
    en = math.hypot(ex, ey)
    sx, sy = goal[0] - origin[0], goal[1] - origin[1]
    sn = math.hypot(sx, sy)
    if en < 1e-9 or sn < 1e-9:
        return math.nan, math.nan
    cos = (ex * sx + ey * sy) / (en * sn)
    angle = math.degrees(math.acos(min(max(cos, -1.0), 1.0)))
    ux, uy = ex / en, ey / en
    past = (px[entry:] - goal[0]) * ux + (py[entry:] - goal[1]) * uy
    return angle, 100.0 * max(float(past.max()), 0.0)


def trial_statistics(
    record: TrialRecord, environment: Environment, workspace: Workspace, max_speed_m_s: float
) -> dict[str, float]:
    """Every statistic of `STATISTICS` for one completed trial (module docstring).

    A trial that failed (a timeout) has none: NaN throughout, as Table I
    leaves failed trials out of its metrics.
    """
    t, x, y = record.t_s, record.x_m, record.y_m
    out = dict.fromkeys(STATISTICS, math.nan)
    if not record.success:
        return out
    out["duration_s"] = float(record.duration_s)
    if len(t) < 2:
        return out
    out["travel_cm"] = 100.0 * path_length_m(x, y)
    obstacle = environment.obstacle
    surface = np.hypot(x - obstacle.x_m, y - obstacle.y_m) - obstacle.radius_m
    out["proximity_cm"] = 100.0 * float(surface.min())
    out["cosine_e2"] = 100.0 * mean_cosine_distance(record.user_xy, record.cmd_xy)
    user_speed = np.hypot(record.user_xy[:, 0], record.user_xy[:, 1])
    has_input = user_speed > 1e-9
    first = _event_times(record.events, "first_input")
    if first:
        start = first[0]
    elif has_input.any():
        start = float(t[int(np.argmax(has_input))])
    else:
        return out
    out["start_s"] = start
    if has_input.any():
        out["push_pct"] = 100.0 * float(user_speed[has_input].mean()) / max_speed_m_s

    v = _speeds(t, x, y)
    tv = t[1:]
    moving_window = tv > start
    if moving_window.any():
        vm = v[moving_window]
        cruise = float(np.percentile(vm, 90))
        out["cruise_cm_s"] = 100.0 * cruise
        dt = np.diff(t)[moving_window]
        total = float(dt.sum())
        if total > 0:
            out["pause_pct"] = 100.0 * float(dt[vm < _STILL_M_S].sum()) / total
        near = surface[1:][moving_window] <= _NEAR_POLE_M
        if near.any() and cruise > 0:
            out["near_speed_ratio"] = float(np.median(vm[near])) / cruise
        # Heading of each step's motion where it is fast enough to have one.
        dx, dy = np.diff(x)[moving_window], np.diff(y)[moving_window]
        fast = vm > _HEADING_SPEED_M_S
        if fast.sum() >= 3:
            heading = np.arctan2(dy[fast], dx[fast])
            turn = np.abs(np.angle(np.exp(1j * np.diff(heading))))
            dts = np.diff(tv[moving_window][fast])
            ok = dts > 0
            if ok.any():
                out["turn_deg_s"] = float(np.degrees(np.median(turn[ok] / dts[ok])))
    edge = np.minimum.reduce(
        [x - workspace.x_min_m, workspace.x_max_m - x, y - workspace.y_min_m, workspace.y_max_m - y]
    )
    out["border_pct"] = 100.0 * float((edge <= _BORDER_M).mean())
    out["wiggle_mm"], out["heading_change_deg"] = _shape_statistics(x, y)

    grasps = [(tt, d) for tt, k, d in record.events if k == "grasp" and _is_target(d, environment)]
    releases = _event_times(record.events, "release")
    notes = [d for _, k, d in record.events if k == "note"]
    failed = sum(1 for d in notes if "trigger with no object" in d or "grasp refused" in d)
    failed += sum(1 for _, k, d in record.events if k == "release" and '"success": false' in d)
    out["failed_triggers"] = float(failed)
    if grasps:
        grasp_t = grasps[0][0]
        out["grasp_s"] = grasp_t - start
        target = environment.objects[environment.target_index]
        a1, o1 = _approach_and_overshoot(
            t, x, y, grasp_t, start, (target.x_m, target.y_m), (float(x[0]), float(y[0]))
        )
        angles, overshoots = [a1], [o1]
        cruise_m_s = out["cruise_cm_s"] / 100.0
        tr1, ar1 = _approach_turn_and_arrival(t, x, y, v, grasp_t, start, (target.x_m, target.y_m))
        turns, arrivals = [tr1], [ar1 / cruise_m_s if cruise_m_s > 0 else math.nan]
        straight = math.hypot(target.x_m - float(x[0]), target.y_m - float(y[0]))
        after = [r for r in releases if r >= grasp_t]
        if after:
            gi = int(np.searchsorted(t, grasp_t))
            gi = min(gi, len(t) - 1)
            place = environment.place
            a2, o2 = _approach_and_overshoot(
                t, x, y, after[-1], grasp_t, (place.x_m, place.y_m), (float(x[gi]), float(y[gi]))
            )
            angles.append(a2)
            overshoots.append(o2)
            tr2, ar2 = _approach_turn_and_arrival(
                t, x, y, v, after[-1], grasp_t, (place.x_m, place.y_m)
            )
            turns.append(tr2)
            arrivals.append(ar2 / cruise_m_s if cruise_m_s > 0 else math.nan)
            straight += math.hypot(place.x_m - target.x_m, place.y_m - target.y_m)
            if straight > 0:
                out["excess_pct"] = 100.0 * (out["travel_cm"] / (100.0 * straight) - 1.0)
        out["approach_deg"] = _nanmean(angles)
        out["overshoot_cm"] = _nanmean(overshoots)
        out["approach_turn_deg"] = _nanmean(turns)
        out["arrive_speed_ratio"] = _nanmean(arrivals)
    return out


def _nanmean(values: Sequence[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(sum(finite) / len(finite)) if finite else math.nan


def _is_target(detail: str, environment: Environment) -> bool:
    """Whether a grasp event's detail names the red object (the detail is JSON with ``object``)."""
    try:
        data: Any = json.loads(detail)
    except (TypeError, ValueError):
        return True
    if isinstance(data, Mapping) and "target" in data:
        return bool(data["target"])
    if isinstance(data, Mapping) and "object" in data:
        return bool(data["object"] == environment.target_index)
    return True


def pilot_trials(url: str) -> tuple[list[TrialRecord], Any]:
    """The completed, non-practice trials of a study database, and its `analysis.load.StudyData`.

    Reads the samples with `analysis.load.load_study` (what the analysis
    reads) and the events of those trials.
    """
    import sqlalchemy as sa

    from analysis.load import load_study

    data = load_study(url)
    trials = data.trials
    done = trials[
        (trials["status"] == "completed") & ~trials["practice"].fillna(False).astype(bool)
    ]
    ids = [int(i) for i in done["trial_id"]]
    events: dict[int, list[tuple[float, str, str]]] = {i: [] for i in ids}
    engine = sa.create_engine(url)
    try:
        meta = sa.MetaData()
        meta.reflect(engine, only=["events"])
        table = meta.tables["events"]
        with engine.connect() as conn:
            for start in range(0, len(ids), 500):
                chunk = ids[start : start + 500]
                rows = conn.execute(
                    sa.select(table.c.trial_id, table.c.t_s, table.c.kind, table.c.detail)
                    .where(table.c.trial_id.in_(chunk))
                    .order_by(table.c.trial_id, table.c.t_s, table.c.id)
                )
                for trial_id, t_s, kind, detail in rows:
                    events[int(trial_id)].append((float(t_s), str(kind), str(detail or "")))
    finally:
        engine.dispose()
    samples = data.samples  # sorted by (trial_id, step)
    cols = samples[["t_s", "x_m", "y_m", "user_vx", "user_vy", "cmd_vx", "cmd_vy"]].to_numpy(float)
    order = np.argsort(np.array(ids))
    sorted_ids = np.array(ids)[order]
    lo = np.searchsorted(samples["trial_id"].to_numpy(), sorted_ids, side="left")
    hi = np.searchsorted(samples["trial_id"].to_numpy(), sorted_ids, side="right")
    spans = {int(sorted_ids[k]): (int(lo[k]), int(hi[k])) for k in range(len(sorted_ids))}
    records = []
    for row in done.itertuples(index=False):
        a, b = spans[int(row.trial_id)]
        part = cols[a:b]
        records.append(
            TrialRecord(
                participant=str(row.participant),
                method=str(row.method),
                environment=str(row.environment),
                duration_s=float(row.duration_s),
                t_s=part[:, 0],
                x_m=part[:, 1],
                y_m=part[:, 2],
                user_xy=part[:, 3:5],
                cmd_xy=part[:, 5:7],
                events=tuple(events[int(row.trial_id)]),
                success=str(row.outcome) == "success",
            )
        )
    return records, data

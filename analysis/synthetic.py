"""Build synthetic study databases with the agreed schema, for tests and benchmarks.

The tables are declared here with plain SQLAlchemy Core, with the table and
column names of ``study/storage.py``, so the analysis can be tested without
the platform. The data are made up: trajectories that go from the start to
the target and on to the place position around the obstacle, with per-method
effects on duration, detour and command disagreement so that the statistics
have something to find. They are not a simulation of the study.

Example::

    from analysis.synthetic import SyntheticConfig, write_synthetic_study
    write_synthetic_study("sqlite:///synthetic.db", SyntheticConfig(n_participants=4))
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import sqlalchemy as sa

METHODS: tuple[str, ...] = ("DC", "NG", "LB", "OA")
LABELS: dict[str, str] = {"DC": "Mode A", "NG": "Mode B", "LB": "Mode C", "OA": "Mode D"}
CONTROL_RATE_HZ = 30.0

metadata = sa.MetaData()

participants_table = sa.Table(
    "participants",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True),
    sa.Column("code", sa.String, nullable=False),
    sa.Column("protocol_hash", sa.String),
    sa.Column("study_id", sa.Integer),
    sa.Column("simulated", sa.Boolean),
)
trials_table = sa.Table(
    "trials",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True),
    sa.Column("participant_id", sa.Integer, sa.ForeignKey("participants.id"), nullable=False),
    sa.Column("schedule_index", sa.Integer),
    sa.Column("set_index", sa.Integer),
    sa.Column("episode_index", sa.Integer),
    sa.Column("method", sa.String),
    sa.Column("method_label", sa.String),
    sa.Column("environment", sa.String),
    sa.Column("practice", sa.Boolean),
    sa.Column("status", sa.String),
    sa.Column("attempt", sa.Integer),
    sa.Column("reason", sa.String),
    sa.Column("outcome", sa.String),
    sa.Column("success", sa.Boolean),
    sa.Column("started_at", sa.String),
    sa.Column("ended_at", sa.String),
    sa.Column("duration_s", sa.Float),
    sa.Column("n_samples", sa.Integer),
    sa.Column("runner", sa.String),
)
samples_table = sa.Table(
    "samples",
    metadata,
    sa.Column("trial_id", sa.Integer, sa.ForeignKey("trials.id"), nullable=False),
    sa.Column("step", sa.Integer, nullable=False),
    sa.Column("t_s", sa.Float),
    sa.Column("phase", sa.String),
    sa.Column("x_m", sa.Float),
    sa.Column("y_m", sa.Float),
    sa.Column("yaw_rad", sa.Float),
    sa.Column("user_vx", sa.Float),
    sa.Column("user_vy", sa.Float),
    sa.Column("user_wz", sa.Float),
    sa.Column("cmd_vx", sa.Float),
    sa.Column("cmd_vy", sa.Float),
    sa.Column("cmd_wz", sa.Float),
    sa.Column("robot_vx", sa.Float),
    sa.Column("robot_vy", sa.Float),
    sa.Column("robot_rot_cos", sa.Float),
    sa.Column("robot_rot_sin", sa.Float),
    sa.Column("alpha", sa.Float),
    sa.Column("f_inv_xx", sa.Float),
    sa.Column("f_inv_xy", sa.Float),
    sa.Column("f_inv_yy", sa.Float),
    sa.Column("beliefs", sa.Text),
    sa.Column("grasped", sa.Boolean),
    sa.Column("obstacle_distance_m", sa.Float),
    sa.Column("loop_period_s", sa.Float),
    sa.PrimaryKeyConstraint("trial_id", "step"),
)
events_table = sa.Table(
    "events",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True),
    sa.Column("trial_id", sa.Integer, sa.ForeignKey("trials.id")),
    sa.Column("t_s", sa.Float),
    sa.Column("kind", sa.String),
    sa.Column("detail", sa.Text),
)
environments_table = sa.Table(
    "environments",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True),
    sa.Column("study_id", sa.Integer),
    sa.Column("name", sa.String),
    sa.Column("spec", sa.Text),
)


def environment_specs() -> dict[str, dict[str, object]]:
    """Return four fixed environment specs (E1..E4) in the schema's JSON layout."""
    layouts = {
        "E1": ((0.12, 0.40), (0.25, 0.42), (0.38, 0.40), 0, (0.25, 0.25), (0.40, 0.10)),
        "E2": ((0.10, 0.38), (0.18, 0.42), (0.40, 0.35), 1, (0.22, 0.24), (0.10, 0.10)),
        "E3": ((0.35, 0.40), (0.42, 0.30), (0.12, 0.38), 0, (0.30, 0.22), (0.12, 0.12)),
        "E4": ((0.20, 0.42), (0.30, 0.42), (0.40, 0.42), 2, (0.30, 0.28), (0.25, 0.08)),
    }
    specs: dict[str, dict[str, object]] = {}
    for name, (o1, o2, o3, target, obstacle, place) in layouts.items():
        specs[name] = {
            "objects": [{"x_m": x, "y_m": y, "radius_m": 0.02} for x, y in (o1, o2, o3)],
            "target_index": target,
            "obstacle": {"x_m": obstacle[0], "y_m": obstacle[1], "radius_m": 0.03},
            "place": {"x_m": place[0], "y_m": place[1], "radius_m": 0.03},
            "start": {"x_m": 0.25, "y_m": 0.05, "yaw_rad": 0.0},
        }
    return specs


@dataclass(frozen=True)
class SyntheticConfig:
    """Size and effects of a synthetic study."""

    n_participants: int = 16
    n_sets: int = 3
    environments: tuple[str, ...] = ("E1", "E2", "E3", "E4")
    methods: tuple[str, ...] = METHODS
    seed: int = 0
    mean_duration_s: dict[str, float] = field(
        default_factory=lambda: {"DC": 14.1, "NG": 12.7, "LB": 15.2, "OA": 16.5}
    )
    # Angle (rad) between user and executed command; 1 - cos gives Table I's scale.
    disagreement_rad: dict[str, float] = field(
        default_factory=lambda: {"DC": 0.0, "NG": 0.36, "LB": 0.62, "OA": 0.17}
    )
    detour_m: dict[str, float] = field(
        default_factory=lambda: {"DC": 0.05, "NG": 0.07, "LB": 0.06, "OA": 0.065}
    )
    timeout_rate: float = 0.02
    aborted_rate: float = 0.01
    study_id: int = 1
    control_rate_hz: float = CONTROL_RATE_HZ


def make_synthetic_tables(config: SyntheticConfig = SyntheticConfig()) -> dict[str, pd.DataFrame]:
    """Return DataFrames for every table of a synthetic study, keyed by table name."""
    rng = np.random.default_rng(config.seed)
    specs = environment_specs()
    participants = pd.DataFrame(
        {
            "id": np.arange(1, config.n_participants + 1),
            "code": [f"P{i:02d}" for i in range(1, config.n_participants + 1)],
            "protocol_hash": "synthetic",
            "study_id": config.study_id,
            "simulated": True,
        }
    )
    trial_rows: list[dict[str, object]] = []
    sample_blocks: list[pd.DataFrame] = []
    trial_id = 0
    for pid in participants["id"]:
        skill = rng.normal(1.0, 0.15)
        compliance = {m: max(0.2, rng.normal(1.0, 0.2)) for m in config.methods}
        schedule_index = 0
        for set_index in range(1, config.n_sets + 1):
            episodes = [(m, e) for m in config.methods for e in config.environments]
            order = rng.permutation(len(episodes))
            for episode_index, k in enumerate(order, start=1):
                method, env = episodes[k]
                attempt = 1
                if rng.random() < config.aborted_rate:
                    trial_id += 1
                    trial_rows.append(
                        _trial_row(
                            trial_id, pid, schedule_index, set_index, episode_index, method,
                            env, "aborted", attempt, "joystick unplugged", None, None, None,
                        )
                    )  # fmt: skip
                    attempt += 1
                trial_id += 1
                timeout = bool(rng.random() < config.timeout_rate)
                duration = max(4.0, rng.normal(config.mean_duration_s[method] * skill, 1.5))
                if timeout:
                    duration = 60.0
                samples = _trajectory(
                    rng, trial_id, specs[env], duration, config.control_rate_hz,
                    config.detour_m[method],
                    config.disagreement_rad[method] * compliance[method], timeout,
                )  # fmt: skip
                sample_blocks.append(samples)
                trial_rows.append(
                    _trial_row(
                        trial_id, pid, schedule_index, set_index, episode_index, method, env,
                        "completed", attempt, None, "timeout" if timeout else "success",
                        not timeout, duration,
                    )
                )  # fmt: skip
                trial_rows[-1]["n_samples"] = len(samples)
                schedule_index += 1
    environments = pd.DataFrame(
        {
            "id": np.arange(1, len(config.environments) + 1),
            "study_id": config.study_id,
            "name": list(config.environments),
            "spec": [json.dumps(specs[e]) for e in config.environments],
        }
    )
    return {
        "participants": participants,
        "trials": pd.DataFrame(trial_rows),
        "samples": pd.concat(sample_blocks, ignore_index=True),
        "environments": environments,
    }


def _trial_row(
    trial_id: int,
    participant_id: int,
    schedule_index: int,
    set_index: int,
    episode_index: int,
    method: str,
    environment: str,
    status: str,
    attempt: int,
    reason: str | None,
    outcome: str | None,
    success: bool | None,
    duration_s: float | None,
) -> dict[str, object]:
    return {
        "id": trial_id,
        "participant_id": int(participant_id),
        "schedule_index": schedule_index,
        "set_index": set_index,
        "episode_index": episode_index,
        "method": method,
        "method_label": LABELS.get(method, method),
        "environment": environment,
        "practice": False,
        "status": status,
        "attempt": attempt,
        "reason": reason,
        "outcome": outcome,
        "success": success,
        "started_at": None,
        "ended_at": None,
        "duration_s": duration_s,
        "n_samples": None,
        "runner": "synthetic",
    }


def _trajectory(
    rng: np.random.Generator,
    trial_id: int,
    spec: dict[str, object],
    duration_s: float,
    rate_hz: float,
    detour_m: float,
    disagreement_rad: float,
    timeout: bool,
) -> pd.DataFrame:
    """Return samples of a start -> target -> place path bent away from the obstacle."""
    start = spec["start"]
    target = spec["objects"][spec["target_index"]]  # type: ignore[index]
    place = spec["place"]
    obstacle = spec["obstacle"]
    pts = np.array(
        [
            [start["x_m"], start["y_m"]],  # type: ignore[index]
            [target["x_m"], target["y_m"]],
            [place["x_m"], place["y_m"]],  # type: ignore[index]
        ]
    )
    n_idle = int(rng.integers(3, 15))  # steps before the first input
    n = max(round(duration_s * rate_hz), 10)
    s = np.linspace(0.0, 2.0, n)
    seg = np.minimum(s.astype(int), 1)
    frac = s - seg
    base = pts[seg] + (pts[seg + 1] - pts[seg]) * frac[:, None]
    # Bend each leg sideways, away from the obstacle, by a sine bump.
    direction = pts[seg + 1] - pts[seg]
    normal = np.stack([-direction[:, 1], direction[:, 0]], axis=1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    obs = np.array([obstacle["x_m"], obstacle["y_m"]])  # type: ignore[index]
    side = np.sign(np.einsum("ij,ij->i", base - obs, normal))
    side[side == 0] = 1.0
    amplitude = detour_m * rng.uniform(0.6, 1.4)
    wobble = np.cumsum(rng.normal(0.0, 0.0008, size=(n, 2)), axis=0)
    path = base + normal * (side * amplitude * np.sin(np.pi * frac))[:, None] + wobble
    if timeout:
        path = path[: n // 2].repeat(2, axis=0)[:n]
    path = np.clip(path, 0.0, 0.5)
    path = np.vstack([np.repeat(path[:1], n_idle, axis=0), path])
    velocity = np.gradient(path, axis=0) * rate_hz
    user = velocity.copy()
    user[:n_idle] = 0.0
    angle = rng.normal(disagreement_rad, 0.08 * disagreement_rad + 1e-9, size=len(path))
    cos_a, sin_a = np.cos(angle), np.sin(angle)
    cmd = np.stack(
        [cos_a * user[:, 0] - sin_a * user[:, 1], sin_a * user[:, 0] + cos_a * user[:, 1]],
        axis=1,
    )
    steps = np.arange(len(path))
    obstacle_distance = np.hypot(path[:, 0] - obs[0], path[:, 1] - obs[1]) - float(
        obstacle["radius_m"]  # type: ignore[index]
    )
    half = len(path) // 2
    return pd.DataFrame(
        {
            "trial_id": trial_id,
            "step": steps,
            "t_s": steps / rate_hz,
            "phase": np.where(steps < half, "pick", "place"),
            "x_m": path[:, 0],
            "y_m": path[:, 1],
            "yaw_rad": 0.0,
            "user_vx": user[:, 0],
            "user_vy": user[:, 1],
            "user_wz": 0.0,
            "cmd_vx": cmd[:, 0],
            "cmd_vy": cmd[:, 1],
            "cmd_wz": 0.0,
            "grasped": steps >= half,
            "obstacle_distance_m": obstacle_distance,
            "loop_period_s": 1.0 / rate_hz,
        }
    )


def write_tables(db: str | sa.Engine, tables: dict[str, pd.DataFrame]) -> sa.Engine:
    """Create the schema in ``db`` and insert the given DataFrames; return the Engine.

    Rows go through the DBAPI cursor's ``executemany`` with plain tuples:
    SQLAlchemy's per-row dicts take ten times longer for 350,000 samples.
    """
    engine = db if isinstance(db, sa.Engine) else sa.create_engine(db)
    metadata.create_all(engine)
    marker = {"qmark": "?", "format": "%s", "pyformat": "%s"}.get(engine.dialect.paramstyle)
    if marker is None:
        raise ValueError(f"unsupported DBAPI paramstyle {engine.dialect.paramstyle!r}")
    order = ("participants", "environments", "trials", "samples", "events")
    with engine.begin() as conn:
        cursor = conn.connection.dbapi_connection.cursor()  # type: ignore[union-attr]
        for name in order:
            if name not in tables or tables[name].empty:
                continue
            frame = tables[name]
            cols = [c for c in frame.columns if c in metadata.tables[name].c]
            sql = (
                f"INSERT INTO {name} ({', '.join(cols)}) VALUES ({', '.join([marker] * len(cols))})"
            )
            columns = []
            for c in cols:
                values = frame[c].tolist()  # Python scalars
                if frame[c].isna().any():
                    values = [None if v is None or v != v else v for v in values]
                columns.append(values)
            cursor.executemany(sql, list(zip(*columns, strict=True)))
        cursor.close()
    return engine


def write_synthetic_study(
    db: str | sa.Engine, config: SyntheticConfig = SyntheticConfig()
) -> sa.Engine:
    """Write a synthetic study into ``db`` (a URL or Engine) and return the Engine."""
    return write_tables(db, make_synthetic_tables(config))

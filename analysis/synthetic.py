"""Build synthetic study databases with the study's schema, for tests and benchmarks.

The tables are the platform's own, `study.record.schema` (the one module of
``study`` that the analysis may import: it needs only SQLAlchemy):
`write_tables` runs ``Base.metadata.create_all`` and inserts rows that satisfy
its NOT NULL columns, foreign keys and check constraints, so a synthetic
database passes `study.record.database.check_schema`. The sample and event
columns come from `SAMPLE_COLUMNS` / `EVENT_COLUMNS`; nothing here declares a
column again.

The data are made up: trajectories that go from the start to the target and
on to the place position around the obstacle, with per-method effects on
duration, detour and command disagreement so that the statistics have
something to find. They are not a simulation of the study, and every row
says so: the ``meta`` row ``created_by``, the ``studies`` title, a placeholder
``protocols`` row (hash ``"synthetic"``, which is not a SHA-256; its TOML is a
comment and its canonical JSON the `SyntheticConfig`), and ``runner``
``"synthetic"`` on every trial. No controller ran, so the samples have what
the scripted runner writes: no robot action (``robot_*`` NULL), ``alpha`` 0,
F^-1 the identity, uniform beliefs over the phase's goals, ``extras`` NULL.
The trials are in a random order within each set rather than in method
blocks; ``block_index`` numbers consecutive runs of ``len(environments)``
episodes. Times are a fixed date (`SYNTHETIC_TIME`), so the same config
gives the same database.

Example::

    from analysis.synthetic import SyntheticConfig, write_synthetic_study
    write_synthetic_study("sqlite:///synthetic.db", SyntheticConfig(n_participants=4))
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
import sqlalchemy as sa

from study.record.schema import SCHEMA_VERSION, Base

METHODS: tuple[str, ...] = ("DC", "NG", "LB", "OA")
LABELS: dict[str, str] = {"DC": "Mode A", "NG": "Mode B", "LB": "Mode C", "OA": "Mode D"}
CONTROL_RATE_HZ = 30.0
#: Duration of a timed-out synthetic trial, and every trial's ``timeout_s``.
TIMEOUT_S = 60.0
#: Placeholder protocol hash of every synthetic row (not a SHA-256: nothing was hashed).
PROTOCOL_HASH = "synthetic"
#: The fixed (naive UTC) time stamped on the synthetic rows that need one.
SYNTHETIC_TIME = dt.datetime(2000, 1, 1)
#: ``meta.created_by`` and the ``runner`` of every synthetic trial name this module.
CREATED_BY = "analysis.synthetic (synthetic test data)"
RUNNER = "synthetic"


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
    """Return DataFrames for every table of a synthetic study, keyed by table name.

    The keys are the tables of `study.record.schema` ("meta", "studies",
    "protocols", "environments", "participants", "trials", "samples",
    "events", and the empty "responses", "response_items" and "stations");
    each frame has its table's columns in table order, NaN/None
    where the column is NULL. `write_tables` writes them.
    """
    rng = np.random.default_rng(config.seed)
    specs = environment_specs()
    n = config.n_participants
    participants = pd.DataFrame(
        {
            "id": np.arange(1, n + 1),
            "code": [f"P{i:02d}" for i in range(1, n + 1)],
            "protocol_hash": PROTOCOL_HASH,
            "study_id": config.study_id,
            "simulated": True,
            "method_row": np.arange(n) % len(config.methods),
            "environment_row": np.arange(n) % len(config.environments),
            "created_at": SYNTHETIC_TIME,
        }
    )
    trial_constants: dict[str, object] = {
        "timeout_s": TIMEOUT_S,
        "control_rate_hz": config.control_rate_hz,
        "controller_seed": config.seed % 2**31,  # like the platform: one seed for every trial
        "runner": RUNNER,
        "protocol_hash": PROTOCOL_HASH,
    }
    trial_rows: list[dict[str, object]] = []
    sample_blocks: list[pd.DataFrame] = []
    aborts: list[dict[str, object]] = []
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
                block_index = (episode_index - 1) // len(config.environments) + 1
                attempt = 1
                if rng.random() < config.aborted_rate:
                    trial_id += 1
                    reason = "joystick unplugged"
                    trial_rows.append(
                        _trial_row(
                            trial_id, pid, schedule_index, set_index, episode_index, block_index,
                            method, env, "aborted", attempt, reason, None, None, None,
                        )
                        | trial_constants
                    )  # fmt: skip
                    aborts.append(
                        {"trial_id": trial_id, "t_s": 0.0, "kind": "abort", "detail": reason}
                    )
                    attempt += 1
                trial_id += 1
                timeout = bool(rng.random() < config.timeout_rate)
                duration = max(4.0, rng.normal(config.mean_duration_s[method] * skill, 1.5))
                if timeout:
                    duration = TIMEOUT_S
                samples = _trajectory(
                    rng, trial_id, specs[env], duration, config.control_rate_hz,
                    config.detour_m[method],
                    config.disagreement_rad[method] * compliance[method], timeout,
                )  # fmt: skip
                sample_blocks.append(samples)
                trial_rows.append(
                    _trial_row(
                        trial_id, pid, schedule_index, set_index, episode_index, block_index,
                        method, env, "completed", attempt, None,
                        "timeout" if timeout else "success", not timeout, duration,
                    )
                    | trial_constants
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
    trials = pd.DataFrame(trial_rows)
    samples_frame = pd.concat(sample_blocks, ignore_index=True) if sample_blocks else pd.DataFrame()
    frames = {
        **_study_tables(config),
        "environments": environments,
        "participants": participants,
        "trials": trials,
        "samples": samples_frame,
        "events": _events(aborts, trials, samples_frame, specs),
        # a synthetic study asks no questionnaires (`write_synthetic_responses` adds answers)
        # and has no station: these tables are empty
        "responses": pd.DataFrame(),
        "response_items": pd.DataFrame(),
        "stations": pd.DataFrame(),
    }
    return {name: _conform(frame, Base.metadata.tables[name]) for name, frame in frames.items()}


def _study_tables(config: SyntheticConfig) -> dict[str, pd.DataFrame]:
    """The ``meta``, ``studies`` and ``protocols`` rows, each saying that the study is synthetic."""
    canonical = json.dumps(
        {
            "generator": "analysis.synthetic",
            "synthetic": True,
            "config": dataclasses.asdict(config),
        },
        sort_keys=True,
        separators=(",", ":"),
    )
    meta = pd.DataFrame(
        {
            "key": ["schema_version", "created_at", "created_by"],
            "value": [str(SCHEMA_VERSION), SYNTHETIC_TIME.isoformat(), CREATED_BY],
        }
    )
    studies = pd.DataFrame(
        [
            {
                "id": config.study_id,
                "name": "synthetic",
                "title": "Synthetic study (analysis.synthetic): made-up data, not participants",
                "protocol_hash": PROTOCOL_HASH,
                "seed": config.seed,
                "created_at": SYNTHETIC_TIME,
            }
        ]
    )
    protocols = pd.DataFrame(
        [
            {
                "hash": PROTOCOL_HASH,
                "study_id": config.study_id,
                "name": "synthetic",
                "version": "0",
                "source_path": "<synthetic: analysis.synthetic>",
                "toml_text": "# Synthetic placeholder (analysis.synthetic): no protocol read.\n",
                "canonical_json": canonical,
                "added_at": SYNTHETIC_TIME,
            }
        ]
    )
    return {"meta": meta, "studies": studies, "protocols": protocols}


def _trial_row(
    trial_id: int,
    participant_id: int,
    schedule_index: int,
    set_index: int,
    episode_index: int,
    block_index: int,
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
        "block_index": block_index,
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
    }


def _events(
    aborts: list[dict[str, object]],
    trials: pd.DataFrame,
    samples: pd.DataFrame,
    specs: dict[str, dict[str, object]],
) -> pd.DataFrame:
    """Every trial's events: ``abort``, or ``first_input``, ``grasp`` and (on success) ``release``.

    Read off the samples: the first step with a user command, the first
    grasped step, and the last step of a successful trial.
    """
    columns = ["trial_id", "t_s", "kind", "detail"]
    if samples.empty:
        frame = pd.DataFrame(aborts, columns=columns)
        frame.insert(0, "id", np.arange(1, len(frame) + 1))
        return frame
    env_of = trials.set_index("id")["environment"]
    target = {
        int(tid): int(specs[env]["target_index"])  # type: ignore[call-overload]
        for tid, env in env_of.items()
    }
    moving = (samples["user_vx"] != 0.0) | (samples["user_vy"] != 0.0)
    first_input = samples.loc[moving, ["trial_id", "t_s"]].drop_duplicates("trial_id")
    first_input = first_input.assign(kind="first_input", detail="")
    grasp = samples.loc[samples["grasped"].astype(bool), ["trial_id", "t_s"]]
    grasp = grasp.drop_duplicates("trial_id").assign(kind="grasp")
    grasp["detail"] = [json.dumps({"object": target[t], "target": True}) for t in grasp["trial_id"]]
    succeeded = trials.loc[trials["success"].eq(True), "id"]
    last = samples.drop_duplicates("trial_id", keep="last")
    last = last[last["trial_id"].isin(succeeded)]
    release = last[["trial_id", "t_s"]].assign(kind="release")
    release["detail"] = [
        json.dumps(
            {
                "object": target[t],
                "target": True,
                "x_m": round(float(x), 5),
                "y_m": round(float(y), 5),
                "success": True,
            }
        )
        for t, x, y in zip(last["trial_id"], last["x_m"], last["y_m"], strict=True)
    ]
    frames = [pd.DataFrame(aborts, columns=columns), first_input, grasp, release]
    frame = pd.concat([f[columns] for f in frames if len(f)], ignore_index=True)
    frame = frame.sort_values(["trial_id", "t_s"], kind="stable", ignore_index=True)
    frame.insert(0, "id", np.arange(1, len(frame) + 1))
    return frame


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
    """Return samples of a start -> target -> place path bent away from the obstacle.

    No controller runs: the robot action is NULL (the columns are left out),
    alpha 0, F^-1 the identity, and the beliefs uniform over the phase's goals
    (the objects while picking, the place position while placing).
    """
    start = spec["start"]
    objects = spec["objects"]
    target = objects[spec["target_index"]]  # type: ignore[index]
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
    n_objects = len(objects)  # type: ignore[arg-type]
    pick_beliefs = json.dumps([1.0 / n_objects] * n_objects)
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
            "alpha": 0.0,
            "f_inv_xx": 1.0,
            "f_inv_xy": 0.0,
            "f_inv_yy": 1.0,
            "beliefs": np.where(steps < half, pick_beliefs, json.dumps([1.0])),
            "grasped": steps >= half,
            "obstacle_distance_m": obstacle_distance,
            "loop_period_s": 1.0 / rate_hz,
        }
    )


def _conform(frame: pd.DataFrame, table: sa.Table) -> pd.DataFrame:
    """``frame`` with exactly ``table``'s columns in table order; a left-out column is NULL.

    Raises `ValueError` for a column the table does not have, or a NOT NULL
    column without values (a column added to the schema that this module
    does not fill yet).
    """
    unknown = [c for c in frame.columns if c not in table.c]
    if unknown:
        raise ValueError(f"table {table.name!r} has no column(s) {unknown}")
    missing = [c.name for c in table.c if c.name not in frame.columns and not c.nullable]
    if missing and len(frame):
        raise ValueError(f"synthetic {table.name!r} rows have no value for NOT NULL {missing}")
    return frame.reindex(columns=[c.name for c in table.c])


def write_tables(db: str | sa.Engine, tables: dict[str, pd.DataFrame]) -> sa.Engine:
    """Create the study schema in ``db``, insert the given DataFrames and return the Engine.

    The schema is `study.record.schema`'s (``Base.metadata.create_all``);
    ``tables`` maps table names to frames (`make_synthetic_tables`), whose
    columns must be columns of the table (a left-out column is NULL). The
    tables are written parents first; on SQLite the foreign keys are checked
    before the commit, and a violation raises `ValueError`.

    Rows go through the DBAPI cursor's ``executemany`` with plain tuples
    (booleans, times through their column type's bind processor): SQLAlchemy's
    per-row dicts take ten times longer for 350,000 samples.
    """
    engine = db if isinstance(db, sa.Engine) else sa.create_engine(db)
    unknown = sorted(set(tables) - set(Base.metadata.tables))
    if unknown:
        raise ValueError(f"no table(s) {unknown} in the study schema")
    Base.metadata.create_all(engine)
    dialect = engine.dialect
    marker = {"qmark": "?", "format": "%s", "pyformat": "%s"}.get(dialect.paramstyle)
    if marker is None:
        raise ValueError(f"unsupported DBAPI paramstyle {dialect.paramstyle!r}")
    quote = dialect.identifier_preparer
    with engine.begin() as conn:
        cursor = conn.connection.dbapi_connection.cursor()  # type: ignore[union-attr]
        for table in Base.metadata.sorted_tables:
            frame = tables.get(table.name)
            if frame is None or frame.empty:
                continue
            unknown = [c for c in frame.columns if c not in table.c]
            if unknown:
                raise ValueError(f"table {table.name!r} has no column(s) {unknown}")
            cols = [c for c in table.c if c.name in frame.columns]
            sql = (
                f"INSERT INTO {quote.format_table(table)}"
                f" ({', '.join(quote.quote(c.name) for c in cols)})"
                f" VALUES ({', '.join([marker] * len(cols))})"
            )
            columns = [_db_values(frame[c.name], c, dialect) for c in cols]
            cursor.executemany(sql, list(zip(*columns, strict=True)))
        cursor.close()
        if dialect.name == "sqlite":
            broken = conn.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
            if broken:
                raise ValueError(
                    f"{len(broken)} row(s) break a foreign key (table, rowid, parent): "
                    + ", ".join(f"({r[0]}, {r[1]}, {r[2]})" for r in broken[:10])
                )
    return engine


def _db_values(series: pd.Series, column: sa.Column[Any], dialect: sa.Dialect) -> list[Any]:
    """The values of ``series`` as the DBAPI takes them for ``column``: NaN is None."""
    values: list[Any]
    if series.dtype.kind == "M":  # datetime64 -> datetime.datetime
        values = [None if pd.isna(v) else v.to_pydatetime() for v in series]
    elif series.isna().any():
        values = series.astype(object).where(series.notna(), None).tolist()
    else:
        values = series.tolist()  # Python scalars
    if isinstance(column.type, sa.Integer) and series.dtype.kind == "f":
        values = [None if v is None else int(v) for v in values]
    process: Callable[[Any], Any] | None = column.type.dialect_impl(dialect).bind_processor(dialect)
    numeric = isinstance(column.type, sa.Integer | sa.Float) and series.dtype.kind in "fiu"
    if process is not None and not numeric:  # a float column's values are floats already
        values = [process(v) for v in values]
    return values


def write_synthetic_study(
    db: str | sa.Engine, config: SyntheticConfig = SyntheticConfig()
) -> sa.Engine:
    """Write a synthetic study into ``db`` (a URL or Engine) and return the Engine."""
    return write_tables(db, make_synthetic_tables(config))


@dataclass(frozen=True)
class SyntheticAnswers:
    """Questionnaire answers with known method effects, for a synthetic study's trials.

    Three of the built-in instruments (`study.config.questionnaires`):
    ``trial_items`` after every completed trial (ordinal, 1-7: the mean per
    method plus a participant offset plus noise, rounded and clipped),
    ``nasa_tlx`` once per method in the last set (interval, six subscales
    0-100 in steps of 5, the score their mean; the synthetic trials are not
    in method blocks, so the last trial of each method in the set stands
    for its block, ``block_index`` the method's position), and
    ``mode_ranking`` at the end of the session (each participant ranks the
    methods by ``preference`` plus noise, most preferred first).
    """

    in_control: dict[str, float] = field(
        default_factory=lambda: {"DC": 6.0, "NG": 5.0, "LB": 3.0, "OA": 5.0}
    )
    robot_helped: dict[str, float] = field(
        default_factory=lambda: {"DC": 2.0, "NG": 5.5, "LB": 4.5, "OA": 5.0}
    )
    #: the mean of every TLX subscale per method (0-100)
    tlx: dict[str, float] = field(
        default_factory=lambda: {"DC": 45.0, "NG": 30.0, "LB": 60.0, "OA": 40.0}
    )
    #: a latent preference per method: the rankings follow it, with noise
    preference: dict[str, float] = field(
        default_factory=lambda: {"DC": 0.0, "NG": 2.0, "LB": -2.0, "OA": 1.0}
    )
    likert_participant_sd: float = 0.4
    likert_answer_sd: float = 0.7
    tlx_participant_sd: float = 6.0
    tlx_answer_sd: float = 6.0
    ranking_sd: float = 0.7
    instruments: tuple[str, ...] = ("trial_items", "nasa_tlx", "mode_ranking")
    #: ``responses.source`` of every answer
    source: str = "simulated"
    seed: int = 0


_TLX_ITEMS = ("mental", "physical", "temporal", "performance", "effort", "frustration")


def make_synthetic_responses(
    tables: dict[str, pd.DataFrame], answers: SyntheticAnswers = SyntheticAnswers()
) -> dict[str, pd.DataFrame]:
    """The ``responses`` and ``response_items`` of `SyntheticAnswers` for ``tables``' trials."""
    rng = np.random.default_rng(answers.seed)
    trials = tables["trials"]
    done = trials[(trials["status"] == "completed") & ~trials["practice"].astype(bool)]
    responses: list[dict[str, object]] = []
    items: list[dict[str, object]] = []

    def respond(
        pid: int, instrument: str, occasion: str, after: str, trial: Any, **row: Any
    ) -> int:
        rid = len(responses) + 1
        responses.append(
            {
                "id": rid,
                "participant_id": int(pid),
                "instrument": instrument,
                "occasion": occasion,
                "after": after,
                "set_index": None if trial is None else int(trial["set_index"]),
                "block_index": None,
                "schedule_index": None if trial is None else int(trial["schedule_index"]),
                "trial_id": None if trial is None else int(trial["id"]),
                "method": None if trial is None else str(trial["method"]),
                "method_label": None if trial is None else str(trial["method_label"]),
                "kind": "scale",
                "scale": "ordinal",
                "score": None,
                "source": answers.source,
                "protocol_hash": PROTOCOL_HASH,
                "submitted_at": SYNTHETIC_TIME,
                **row,
            }
        )
        return rid

    for pid, mine in done.groupby("participant_id", sort=True):
        mine = mine.sort_values("schedule_index")
        control_offset = rng.normal(0.0, answers.likert_participant_sd)
        helped_offset = rng.normal(0.0, answers.likert_participant_sd)
        tlx_offset = rng.normal(0.0, answers.tlx_participant_sd)
        if "trial_items" in answers.instruments:
            for _, t in mine.iterrows():
                rid = respond(pid, "trial_items", f"trial:{t['schedule_index']}", "trial", t,
                              block_index=int(t["block_index"]))  # fmt: skip
                for item, means, offset in (
                    ("in_control", answers.in_control, control_offset),
                    ("robot_helped", answers.robot_helped, helped_offset),
                ):
                    v = means[t["method"]] + offset + rng.normal(0.0, answers.likert_answer_sd)
                    value = float(np.clip(np.round(v), 1, 7))
                    items.append({"response_id": rid, "item": item, "value": value, "method": None})
        if "nasa_tlx" in answers.instruments:
            last_set = mine[mine["set_index"] == mine["set_index"].max()]
            methods = list(dict.fromkeys(m for m in METHODS if m in set(last_set["method"])))
            methods += sorted(set(last_set["method"]) - set(methods))
            for k, method in enumerate(methods, start=1):
                t = last_set[last_set["method"] == method].iloc[-1]
                values = [
                    float(np.clip(5 * np.round(
                        (answers.tlx[method] + tlx_offset + rng.normal(0, answers.tlx_answer_sd))
                        / 5), 0, 100))
                    for _ in _TLX_ITEMS
                ]  # fmt: skip
                rid = respond(pid, "nasa_tlx", f"block:{t['set_index']}:{k}", "block", t,
                              block_index=k, scale="interval",
                              score=float(np.mean(values)))  # fmt: skip
                items += [
                    {"response_id": rid, "item": item, "value": v, "method": None}
                    for item, v in zip(_TLX_ITEMS, values, strict=True)
                ]
        if "mode_ranking" in answers.instruments:
            methods = [m for m in METHODS if m in set(trials["method"])]
            methods += sorted(set(trials["method"]) - set(methods))
            noisy = {m: answers.preference.get(m, 0.0) + rng.normal(0, answers.ranking_sd)
                     for m in methods}  # fmt: skip
            order = sorted(methods, key=lambda m: -noisy[m])
            rid = respond(pid, "mode_ranking", "session", "session", None, kind="ranking")
            items += [
                {"response_id": rid, "item": LABELS.get(m, m), "value": float(r), "method": m}
                for r, m in enumerate(order, start=1)
            ]
    return {
        "responses": _conform(pd.DataFrame(responses), Base.metadata.tables["responses"]),
        "response_items": _conform(
            pd.DataFrame(items, columns=["response_id", "item", "value", "method"]),
            Base.metadata.tables["response_items"],
        ),
    }


def write_synthetic_responses(
    db: str | sa.Engine,
    tables: dict[str, pd.DataFrame],
    answers: SyntheticAnswers = SyntheticAnswers(),
) -> dict[str, pd.DataFrame]:
    """Add the answers of `make_synthetic_responses` to ``db``, which holds ``tables``; the rows."""
    rows = make_synthetic_responses(tables, answers)
    write_tables(db, rows)
    return rows

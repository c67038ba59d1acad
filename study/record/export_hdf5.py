"""Export the completed trials as a robomimic dataset: one HDF5 file, one demo per trial.

`write_robomimic` writes ``robomimic.hdf5`` in the layout robomimic reads
(its ``docs/datasets/overview.md``; `robomimic.utils.dataset.SequenceDataset`
loads it as it is), so a policy can be trained on the study's trials with
robomimic, or with anything that reads that layout through h5py.

**Episodes.** One demo per *completed* trial, practice trials and timeouts
included: a timeout is a whole episode that failed, marked ``success =
False`` and listed in ``mask/timeout``; a practice trial is marked
``practice = True`` and listed in ``mask/practice`` (``mask/study`` holds the
analysed ones). Aborted attempts are left out: they stopped part-way (the
trial was run again as the next attempt) and their samples end nowhere.
Demos are numbered ``demo_0, demo_1, ...`` in a stable order: by participant
code, then schedule index.

**Layout** (``data`` holds nothing but the demos, as robomimic expects)::

    data                  attrs: total (samples), env_args (JSON), the study, the
                          action columns and obs keys, format, schema version
      demo_<i>            attrs: num_samples and the trial's row (below)
        actions           (N, 3) the executed command [cmd_vx, cmd_vy, cmd_wz]
        rewards           (N,)   1.0 on the step of the success, else 0.0
        dones             (N,)   1 on the last step of every demo
        states            (N, 0) no simulator state (robomimic asks non-robosuite
                                 datasets for an empty one)
        obs/<key>         (N, D) `OBS_FEATURES`
        next_obs/<key>    (N, D) the same after the step
        t_s, loop_period_s (N,)  trial time and measured loop period
        extras            (N,)   the controller's other internals, JSON text
    mask/<name>           demo names (bytes): train, valid, success, timeout,
                          study, practice, method_<M>, participant_<code>,
                          environment_<name>

**Features come from the one sample schema.** Every column of
`study.record.schema.SAMPLE_COLUMNS` is in exactly one place: the actions,
one obs key (`OBS_FEATURES`), a per-step dataset (`STEP_DATASETS`), or the
demo itself (``trial_id`` and ``step``: a demo holds steps 0..N-1 in
order). Each array's attributes ``columns`` and ``descriptions`` name its
columns and give their meaning and units as the schema declares them.
Values are the database's own, as float64 (NULL is NaN: the robot policy's
action of a method without one, ``loop_period_s`` at step 0); ``grasped`` is
1.0 while an object is held, ``phase`` 0.0 pick and 1.0 place, and
``beliefs`` has one column per goal of the widest phase in the file (the
objects of the pick phase; the place phase's one goal is column 0, the rest
0.0).

**Timing.** ``obs`` at step k is what the controller had when it produced
the executed command of step k, ``next_obs`` what followed: the trial loop
(`study.runtime.trial_loop`) runs the controller at the pose reached the
step before, then moves the arm and records the pose it reached. So the
gripper pose and the obstacle distance in ``obs`` are those of sample k-1
(at step 0 the environment's start pose, and its distance to the obstacle
by `ngsc.geometry.signed_distance_xy`), in ``next_obs`` those of sample k.
Every other key is the sample's own in ``obs`` (the user's command of that
step, the controller's internals computed with it, whether an object was
held before the step's trigger pull) and the next sample's in ``next_obs``
(at the last step, its own again).

**Actions** are in the schema's units (m/s, m/s, rad/s), not scaled: a
demo's ``max_speed_m_s`` and ``max_yaw_rate_rad_s`` (its protocol's
joystick) are the full deflection, the divisors to robomimic's [-1, 1]
convention (nothing here clips the actions to them).
They are what the arm executed after the method's assistance, so they are
not the action of ``ngsc-study/PickPlace-v0`` (``env_args``), which takes
the user's command and a trigger.

**Demo attributes**: every ``trials`` column but ``participant_id``, with
``trial_id`` for ``id`` (the method, its label, the environment, set,
episode, block and schedule index, practice, outcome, success, timing, the
protocol hash and the content hash that `study verify` checks); plus
``participant`` (the code), ``participant_simulated``, ``max_speed_m_s``,
``max_yaw_rate_rad_s`` and ``environment_spec`` (the environment's geometry,
JSON). A NULL is left out; times are ISO text (UTC).

**Train and valid.** ``mask/valid`` holds the demos whose scheduled trial
(participant code and schedule index) hashes below ``valid_fraction``
(SHA-256), ``mask/train`` the rest: about that fraction, and a trial stays
on its side when more participants are exported later. robomimic's
``split_train_val.py`` makes another split where wanted.

Needs h5py (``pip install 'ngsc-study[learning]'``); without it the export
stops with one line saying so, before anything is written.

Example::

    from study.record.export import export_database
    export_database("study.db", "export", formats=("hdf5",))  # export/robomimic.hdf5
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from ngsc.geometry import Cylinder, signed_distance_xy
from study import __version__
from study.errors import OutputWriteError, StorageError
from study.record import database as storage
from study.record.schema import (
    SAMPLE_COLUMNS,
    SCHEMA_VERSION,
    Participant,
    ProtocolRecord,
    Trial,
    samples_table,
)

#: The file an hdf5 export writes into its folder.
HDF5_FILE = "robomimic.hdf5"
#: Version tag of this layout, in ``data.attrs["format"]``.
HDF5_FORMAT = "ngsc-study robomimic export 1"
#: The Gymnasium id of the task (`study.sim.env.ENV_ID`; not imported: this package does not
#: import the simulator).
ENV_ID = "ngsc-study/PickPlace-v0"
#: robomimic's ``EnvType.GYM_TYPE`` (robomimic/envs/env_base.py), ``env_args["type"]``.
ROBOMIMIC_GYM_TYPE = 2
#: Default share of the demos in ``mask/valid``.
VALID_FRACTION = 0.1
#: The install line an export without h5py names.
INSTALL_HINT = "pip install 'ngsc-study[learning]' (or pip install h5py)"


@dataclass(frozen=True)
class Feature:
    """One observation key: the sample columns it stacks, in order, and when it is observed.

    ``reached``: a value of the pose the step reached (the gripper pose, the
    obstacle distance), so ``obs`` holds the previous sample's (module
    docstring, Timing); otherwise the sample's own.
    """

    key: str
    columns: tuple[str, ...]
    reached: bool = False
    note: str = ""


#: The executed command: ``actions``.
ACTION_COLUMNS = ("cmd_vx", "cmd_vy", "cmd_wz")
#: The observation keys, ``obs/<key>`` and ``next_obs/<key>``, in this order.
OBS_FEATURES: tuple[Feature, ...] = (
    Feature("gripper_pose", ("x_m", "y_m", "yaw_rad"), reached=True),
    Feature("obstacle_distance_m", ("obstacle_distance_m",), reached=True),
    Feature("grasped", ("grasped",), note="1.0 while an object is held, else 0.0"),
    Feature("phase", ("phase",), note="0.0 pick, 1.0 place"),
    Feature("user_command", ("user_vx", "user_vy", "user_wz")),
    Feature(
        "robot_action",
        ("robot_vx", "robot_vy", "robot_rot_cos", "robot_rot_sin"),
        note="NaN where the method has no robot policy",
    ),
    Feature("alpha", ("alpha",)),
    Feature("f_inv", ("f_inv_xx", "f_inv_xy", "f_inv_yy")),
    Feature(
        "beliefs",
        ("beliefs",),
        note="one column per goal of the widest phase in the file; a phase with fewer goals"
        " has 0.0 in the rest",
    ),
)
#: Per-step datasets beside ``actions`` that are not observations: column -> dataset name.
STEP_DATASETS = ("t_s", "loop_period_s", "extras")
#: Sample columns that a demo carries by itself: its trial, and its steps in order.
DEMO_INDEX_COLUMNS = ("trial_id", "step")

_DOC = {c.name: c.doc for c in SAMPLE_COLUMNS}
_COLUMN = {name: i for i, name in enumerate(c.name for c in SAMPLE_COLUMNS)}
#: trials columns not copied into a demo's attributes (``participant`` replaces the id)
_TRIAL_ATTRS = tuple(c.name for c in Trial.__table__.c if c.name != "participant_id")


@dataclass(frozen=True)
class RobomimicExport:
    """What `write_robomimic` wrote: the file, its demos and samples, and its masks' sizes."""

    path: Path
    demos: int
    samples: int
    masks: dict[str, int]


def exported_columns() -> dict[str, str]:
    """Every sample column and where the export puts it (``actions``, ``obs/<key>``, ...)."""
    where: dict[str, str] = {}

    def put(column: str, place: str) -> None:
        if column in where:
            raise ValueError(f"sample column {column} is exported twice ({where[column]}, {place})")
        where[column] = place

    for c in ACTION_COLUMNS:
        put(c, "actions")
    for f in OBS_FEATURES:
        for c in f.columns:
            put(c, f"obs/{f.key}")
    for c in STEP_DATASETS:
        put(c, c)
    for c in DEMO_INDEX_COLUMNS:
        put(c, "demo")
    return where


def require_h5py() -> ModuleType:
    """The h5py module, or `OutputWriteError` naming the install command."""
    try:
        import h5py  # type: ignore[import-untyped,import-not-found,unused-ignore]
    except ImportError as e:
        raise OutputWriteError(
            f"the hdf5 export needs h5py, which is not installed: {INSTALL_HINT}"
        ) from e
    module: ModuleType = h5py
    return module


def in_valid(participant: str, schedule_index: int, valid_fraction: float) -> bool:
    """Whether the scheduled trial goes to ``mask/valid`` (module docstring, Train and valid)."""
    digest = hashlib.sha256(f"{participant}/{schedule_index}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2.0**64 < valid_fraction


def write_robomimic(
    engine: Engine,
    path: str | Path,
    *,
    valid_fraction: float = VALID_FRACTION,
    progress: Callable[[str, int, int], None] | None = None,
) -> RobomimicExport:
    """Write the completed trials of the study database ``engine`` to ``path`` (module docstring).

    ``progress(HDF5_FILE, trials_done, trials_total)`` is called after each
    trial. Raises `OutputWriteError` without h5py, `StorageError` for a
    completed trial whose samples are not steps 0..N-1 (run ``study verify``).
    """
    if not 0.0 <= valid_fraction <= 1.0:
        raise ValueError(f"valid_fraction must be in [0, 1], got {valid_fraction}")
    h5py = require_h5py()
    out = Path(path)
    with Session(engine) as session:
        study = storage.get_study(session)
        trials = session.execute(
            select(Trial.__table__, Participant.code, Participant.simulated)
            .join(Participant, Participant.id == Trial.participant_id)
            .where(Trial.status == "completed")
            .order_by(Participant.code, Trial.schedule_index, Trial.attempt)
        ).all()
        protocols = _Protocols(session, study)
        # the widest phase: the pick phase's goals are the objects, the place phase has one
        specs = [protocols.environment(t.protocol_hash, t.environment) for t in trials]
        width = max([1, *(len(spec["objects"]) for spec in specs)])
        masks: dict[str, list[str]] = defaultdict(list)
        total = 0
        with h5py.File(out, "w") as f:
            data = f.create_group("data")
            for i, (t, spec) in enumerate(zip(trials, specs, strict=True)):
                name = f"demo_{i}"
                rows = session.execute(
                    select(samples_table)
                    .where(samples_table.c.trial_id == t.id)
                    .order_by(samples_table.c.step)
                ).all()
                steps = [r[_COLUMN["step"]] for r in rows]
                if not rows or steps != list(range(len(rows))):
                    raise StorageError(
                        f"trial {t.id} ({t.code} #{t.schedule_index}) is completed but its"
                        f" samples are not steps 0..n-1 ({len(rows)} stored); run `study verify`"
                    )
                demo = data.create_group(name)
                _write_demo(demo, t, rows, spec, width, protocols.joystick(t.protocol_hash))
                total += len(rows)
                for mask in (
                    "valid" if in_valid(t.code, t.schedule_index, valid_fraction) else "train",
                    "success" if t.success else "timeout",
                    "practice" if t.practice else "study",
                    f"method_{t.method}",
                    f"participant_{t.code}",
                    f"environment_{t.environment}",
                ):
                    masks[mask].append(name)
                if progress is not None:
                    progress(HDF5_FILE, i + 1, len(trials))
            if progress is not None and not trials:
                progress(HDF5_FILE, 0, 0)
            data.attrs["total"] = total
            data.attrs["env_args"] = json.dumps(
                {
                    "env_name": ENV_ID,
                    "type": ROBOMIMIC_GYM_TYPE,
                    "env_kwargs": protocols.env_kwargs(),
                }
            )
            _write_file_attrs(data, study, width, valid_fraction)
            group = f.create_group("mask")
            for mask in ("train", "valid"):
                masks.setdefault(mask, [])
            for mask, names in sorted(masks.items()):
                group.create_dataset(mask, data=np.array(names, dtype="S"))
    return RobomimicExport(out, len(trials), total, {m: len(n) for m, n in sorted(masks.items())})


class _Protocols:
    """The protocols and environments of the study, read once per protocol hash."""

    def __init__(self, session: Session, study: Any) -> None:
        self._session = session
        self._study = study
        self._specs: dict[str, dict[str, Any]] = {}
        self._joysticks: dict[str, dict[str, Any]] = {}

    def _hash(self, protocol_hash: str | None) -> str:
        return str(protocol_hash or self._study.protocol_hash)

    def environment(self, protocol_hash: str | None, name: str) -> dict[str, Any]:
        h = self._hash(protocol_hash)
        if h not in self._specs:
            self._specs[h] = storage.environment_specs(self._session, self._study, h)
        spec = self._specs[h].get(name)
        if spec is None:
            raise StorageError(f"environment {name} of protocol {h[:12]} is not in the database")
        return dict(spec)

    def joystick(self, protocol_hash: str | None) -> dict[str, Any]:
        h = self._hash(protocol_hash)
        if h not in self._joysticks:
            record = self._session.get(ProtocolRecord, h)
            if record is None:
                raise StorageError(f"protocol {h[:12]} is not in the database")
            self._joysticks[h] = dict(json.loads(record.canonical_json)["joystick"])
        return self._joysticks[h]

    def env_kwargs(self) -> dict[str, Any]:
        """``PickPlaceEnv``'s study-wide arguments under the study's initial protocol."""
        record = self._session.get(ProtocolRecord, self._study.protocol_hash)
        if record is None:
            raise StorageError(f"protocol {self._study.protocol_hash[:12]} is not in the database")
        protocol = json.loads(record.canonical_json)
        return {
            "rate_hz": protocol["timing"]["control_rate_hz"],
            "max_speed_m_s": protocol["joystick"]["max_speed_m_s"],
            "max_yaw_rate_rad_s": protocol["joystick"]["max_yaw_rate_rad_s"],
        }


def _floats(rows: Sequence[Any], columns: Sequence[str]) -> np.ndarray:
    """The sample columns ``columns`` of ``rows`` as an (N, len(columns)) float64 array."""
    idx = [_COLUMN[c] for c in columns]
    # numpy turns None (NULL) into NaN for a float array
    return np.array([[r[i] for i in idx] for r in rows], dtype=np.float64).reshape(len(rows), -1)


def _feature(rows: Sequence[Any], feature: Feature, width: int) -> np.ndarray:
    if feature.key == "phase":
        return np.array([[r[_COLUMN["phase"]] == "place"] for r in rows], dtype=np.float64)
    if feature.key == "beliefs":
        out = np.zeros((len(rows), width))
        for k, r in enumerate(rows):
            beliefs = json.loads(r[_COLUMN["beliefs"]])
            if len(beliefs) > width:
                raise StorageError(
                    f"trial {r[_COLUMN['trial_id']]} step {k}: {len(beliefs)} beliefs, more than"
                    f" the {width} goals of its environments"
                )
            out[k, : len(beliefs)] = beliefs
        return out
    return _floats(rows, feature.columns)


def _start_value(feature: Feature, spec: dict[str, Any]) -> list[float]:
    """The value of a ``reached`` feature before step 0: at the environment's start pose."""
    start = spec["start"]
    if feature.key == "gripper_pose":
        return [float(start["x_m"]), float(start["y_m"]), float(start["yaw_rad"])]
    if feature.key == "obstacle_distance_m":
        return [signed_distance_xy(start["x_m"], start["y_m"], Cylinder(**spec["obstacle"]))]
    raise ValueError(f"no start value for {feature.key}")


def _write_demo(
    demo: Any,
    trial: Any,
    rows: Sequence[Any],
    spec: dict[str, Any],
    width: int,
    joystick: dict[str, Any],
) -> None:
    n = len(rows)
    demo.attrs["num_samples"] = n
    for name in _TRIAL_ATTRS:
        value = getattr(trial, name)
        if value is None:
            continue
        if isinstance(value, dt.datetime):
            value = value.isoformat()
        demo.attrs["trial_id" if name == "id" else name] = value
    demo.attrs["participant"] = trial.code
    demo.attrs["participant_simulated"] = bool(trial.simulated)
    demo.attrs["max_speed_m_s"] = float(joystick["max_speed_m_s"])
    demo.attrs["max_yaw_rate_rad_s"] = float(joystick["max_yaw_rate_rad_s"])
    demo.attrs["environment_spec"] = json.dumps(spec)

    _dataset(demo, "actions", _floats(rows, ACTION_COLUMNS), ACTION_COLUMNS)
    rewards = np.zeros(n)
    if trial.success:
        rewards[-1] = 1.0  # the release on the last step is the success
    demo.create_dataset("rewards", data=rewards)
    dones = np.zeros(n, dtype=np.int64)
    dones[-1] = 1
    demo.create_dataset("dones", data=dones)
    demo.create_dataset("states", data=np.zeros((n, 0)))
    for feature in OBS_FEATURES:
        values = _feature(rows, feature, width)
        if feature.reached:
            before = np.vstack([_start_value(feature, spec), values[:-1]])
            obs, next_obs = before, values
        else:
            obs, next_obs = values, np.vstack([values[1:], values[-1:]])
        columns, docs = _columns(feature, width)
        for group, array in (("obs", obs), ("next_obs", next_obs)):
            ds = _dataset(demo, f"{group}/{feature.key}", array, columns, feature.note, docs)
            ds.attrs["timing"] = _TIMING[(group, feature.reached)]
    for column in ("t_s", "loop_period_s"):
        _dataset(demo, column, _floats(rows, (column,))[:, 0], (column,))
    extras = [r[_COLUMN["extras"]] or "" for r in rows]
    demo.create_dataset("extras", data=extras, dtype=_string_dtype())
    demo["extras"].attrs["descriptions"] = [_DOC["extras"] + ' ("" for NULL)']


def _string_dtype() -> Any:
    return require_h5py().string_dtype()


def _columns(feature: Feature, width: int) -> tuple[list[str], list[str]]:
    """The names and descriptions of ``feature``'s columns (``beliefs[0]``, ... for beliefs)."""
    if feature.key == "beliefs":
        names = [f"beliefs[{j}]" for j in range(width)]
        return names, [f"{_DOC['beliefs']}: goal {j}" for j in range(width)]
    return list(feature.columns), [_DOC[c] for c in feature.columns]


def _dataset(
    demo: Any,
    key: str,
    array: np.ndarray,
    columns: Sequence[str],
    note: str = "",
    descriptions: Sequence[str] | None = None,
) -> Any:
    ds = demo.create_dataset(key, data=array)
    ds.attrs["columns"] = list(columns)
    ds.attrs["descriptions"] = list(descriptions or [_DOC[c] for c in columns])
    if note:
        ds.attrs["note"] = note
    return ds


#: ``timing`` attribute of obs and next_obs datasets, by (group, `Feature.reached`)
_TIMING = {
    ("obs", True): "row k: the pose step k started from (sample k-1's; the start pose at k = 0)",
    ("next_obs", True): "row k: the pose step k reached (sample k's)",
    ("obs", False): "row k: sample k's",
    ("next_obs", False): "row k: sample k+1's (the last row: its own)",
}


def _write_file_attrs(data: Any, study: Any, width: int, valid_fraction: float) -> None:
    data.attrs["format"] = HDF5_FORMAT
    data.attrs["created_by"] = f"ngsc-study {__version__}"
    data.attrs["exported_at"] = dt.datetime.now(dt.UTC).replace(tzinfo=None).isoformat()
    data.attrs["schema_version"] = SCHEMA_VERSION
    data.attrs["study"] = study.name
    data.attrs["protocol_hash"] = study.protocol_hash
    data.attrs["action_columns"] = list(ACTION_COLUMNS)
    data.attrs["action_descriptions"] = [_DOC[c] for c in ACTION_COLUMNS]
    data.attrs["obs_keys"] = [f.key for f in OBS_FEATURES]
    data.attrs["beliefs_width"] = width
    data.attrs["valid_fraction"] = valid_fraction
    data.attrs["episodes"] = (
        "completed trials (practice and timeouts included, see mask/practice, mask/timeout);"
        " aborted attempts left out"
    )

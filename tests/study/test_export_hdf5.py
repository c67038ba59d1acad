"""``study export --format hdf5``: the completed trials as a robomimic dataset, read back.

A small real study database (the scripted runner: successes, a timeout and
an aborted attempt, practice and study trials) is exported; the file is
read with h5py (the layout, the masks, every value against the samples
read straight from the database with pandas) and with robomimic's own
loader, `robomimic.utils.dataset.SequenceDataset`. robomimic is installed
beside this project's torch without its dependencies (its install_requires
pull torchvision, which this torch build has none of; the loader needs
only h5py, numpy, torch, tqdm and termcolor)::

    pip install --no-deps robomimic==0.3.0 && pip install tqdm termcolor

Without it the loader tests skip, naming that command, except in CI, where
they fail.
"""

from __future__ import annotations

import json
import os
import sqlite3
import sys
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from study.cli import app
from study.config.protocol import load_protocol
from study.record import export_hdf5
from study.record.export import export_database, export_file_names
from study.record.schema import SAMPLE_COLUMN_NAMES, SCHEMA_VERSION
from study.runtime.scripted import ScriptedRunner
from study.runtime.session import init_study
from tests.study.conftest import PAPER_PROTOCOL, run_scheduled

cli = CliRunner()
ROBOMIMIC_INSTALL = "pip install --no-deps robomimic==0.3.0 && pip install tqdm termcolor"


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> Path:
    """A database with 7 completed trials (6 of P01, one a rerun of an aborted attempt; P02's
    first one a timeout) and the aborted attempt."""
    db = tmp_path_factory.mktemp("hdf5") / "study.db"
    init_study(db, load_protocol(PAPER_PROTOCOL))
    ok = {"allow_simulated_input": True}
    first = run_scheduled(db, "P01", ScriptedRunner(faults={2: ("abort", 5)}), max_trials=6, **ok)
    assert first.completed == 1 and "aborted" in (first.stopped or "")
    assert run_scheduled(db, "P01", ScriptedRunner(), max_trials=5, **ok).completed == 5
    # a twentieth of the joystick's speed: the trial times out (60 s, 1,800 samples)
    assert run_scheduled(db, "P02", ScriptedRunner(speed_fraction=0.02), max_trials=1, **ok)
    return db


@pytest.fixture(scope="module")
def exported(study, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export") / "demos"
    export_database(study, out, formats=("hdf5",))
    return out / export_hdf5.HDF5_FILE


def read_db(db: Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The completed trials in the export's order, and every sample, straight from SQLite."""
    with sqlite3.connect(db) as con:
        trials = pd.read_sql_query(
            "SELECT t.*, p.code FROM trials t JOIN participants p ON p.id = t.participant_id"
            " WHERE t.status = 'completed' ORDER BY p.code, t.schedule_index",
            con,
        )
        samples = pd.read_sql_query("SELECT * FROM samples ORDER BY trial_id, step", con)
        environments = pd.read_sql_query("SELECT name, spec FROM environments", con)
    trials["spec"] = trials["environment"].map(
        {n: json.loads(s) for n, s in zip(environments["name"], environments["spec"], strict=True)}
    )
    return trials, samples


def mask(f: h5py.File, name: str) -> list[str]:
    return [n.decode() for n in f[f"mask/{name}"][()]]


def test_every_sample_column_has_one_place() -> None:
    places = export_hdf5.exported_columns()  # raises if a column had two
    assert set(places) == set(SAMPLE_COLUMN_NAMES)
    assert places["cmd_vx"] == "actions" and places["x_m"] == "obs/gripper_pose"


def test_the_env_name_is_the_registered_environment() -> None:
    from study.sim.env import ENV_ID

    assert export_hdf5.ENV_ID == ENV_ID


def test_the_layout_and_every_value_match_the_database(study, exported) -> None:
    trials, samples = read_db(study)
    with sqlite3.connect(study) as con:
        aborted = [r[0] for r in con.execute("SELECT id FROM trials WHERE status = 'aborted'")]
    assert len(trials) == 7 and len(aborted) == 1
    with h5py.File(exported, "r") as f:
        data = f["data"]
        names = [f"demo_{i}" for i in range(len(trials))]
        assert sorted(data.keys()) == sorted(names)  # nothing else under data
        assert data.attrs["total"] == samples["trial_id"].isin(trials["id"]).sum()
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["env_name"] == "ngsc-study/PickPlace-v0" and env_args["type"] == 2
        assert env_args["env_kwargs"] == {
            "rate_hz": 30.0,
            "max_speed_m_s": 0.1,
            "max_yaw_rate_rad_s": 1.0,
        }
        assert list(data.attrs["action_columns"]) == ["cmd_vx", "cmd_vy", "cmd_wz"]
        assert data.attrs["schema_version"] == SCHEMA_VERSION == 4
        widest = max(len(spec["objects"]) for spec in trials["spec"])
        for name, t in zip(names, trials.itertuples(), strict=True):
            demo = data[name]
            s = samples[samples["trial_id"] == t.id]
            n = len(s)
            assert demo.attrs["num_samples"] == n == t.n_samples
            for attr, value in [
                ("trial_id", t.id),
                ("participant", t.code),
                ("method", t.method),
                ("method_label", t.method_label),
                ("environment", t.environment),
                ("set_index", t.set_index),
                ("schedule_index", t.schedule_index),
                ("practice", bool(t.practice)),
                ("success", bool(t.success)),
                ("outcome", t.outcome),
                ("protocol_hash", t.protocol_hash),
                ("content_hash", t.content_hash),
            ]:
                assert demo.attrs[attr] == value, (name, attr)
            assert "reason" not in demo.attrs  # NULL: left out
            assert json.loads(demo.attrs["environment_spec"]) == t.spec
            # the executed command, bit for bit
            np.testing.assert_array_equal(
                demo["actions"][()], s[["cmd_vx", "cmd_vy", "cmd_wz"]].to_numpy()
            )
            assert demo["actions"].attrs["descriptions"][2] == "executed command, yaw rate (rad/s)"
            reached = s[["x_m", "y_m", "yaw_rad"]].to_numpy()
            start = t.spec["start"]
            np.testing.assert_array_equal(demo["next_obs/gripper_pose"][()], reached)
            np.testing.assert_array_equal(demo["obs/gripper_pose"][1:], reached[:-1])
            np.testing.assert_array_equal(
                demo["obs/gripper_pose"][0], [start["x_m"], start["y_m"], start["yaw_rad"]]
            )
            obstacle = t.spec["obstacle"]
            at_start = np.hypot(start["x_m"] - obstacle["x_m"], start["y_m"] - obstacle["y_m"])
            assert demo["obs/obstacle_distance_m"][0, 0] == at_start - obstacle["radius_m"]
            np.testing.assert_array_equal(
                demo["next_obs/obstacle_distance_m"][:, 0], s["obstacle_distance_m"]
            )
            user = s[["user_vx", "user_vy", "user_wz"]].to_numpy()
            np.testing.assert_array_equal(demo["obs/user_command"][()], user)
            np.testing.assert_array_equal(demo["next_obs/user_command"][:-1], user[1:])
            np.testing.assert_array_equal(demo["next_obs/user_command"][-1], user[-1])
            np.testing.assert_array_equal(demo["obs/grasped"][:, 0], s["grasped"].astype(float))
            np.testing.assert_array_equal(demo["obs/phase"][:, 0], s["phase"] == "place")
            np.testing.assert_array_equal(
                demo["obs/f_inv"][()], s[["f_inv_xx", "f_inv_xy", "f_inv_yy"]].to_numpy()
            )
            assert np.isnan(demo["obs/robot_action"][()]).all()  # the scripted runner has none
            beliefs = demo["obs/beliefs"][()]
            assert beliefs.shape == (n, widest)
            for k, text in enumerate(s["beliefs"]):
                b = json.loads(text)
                np.testing.assert_array_equal(beliefs[k], b + [0.0] * (widest - len(b)))
            np.testing.assert_array_equal(demo["t_s"][()], s["t_s"])
            assert np.isnan(demo["loop_period_s"][0])
            np.testing.assert_array_equal(demo["loop_period_s"][1:], s["loop_period_s"][1:])
            assert demo["states"].shape == (n, 0)
            rewards, dones = demo["rewards"][()], demo["dones"][()]
            assert rewards.sum() == rewards[-1] == (1.0 if t.success else 0.0)
            assert dones.sum() == dones[-1] == 1
        # the masks
        by_id = dict(zip(trials["id"], names, strict=True))

        def demos(where: pd.Series) -> list[str]:
            return sorted(by_id[i] for i in trials.loc[where, "id"])

        assert sorted(mask(f, "timeout")) == demos(trials["outcome"] == "timeout") == ["demo_6"]
        assert sorted(mask(f, "success")) == demos(trials["success"] == 1)
        assert sorted(mask(f, "practice")) == demos(trials["practice"] == 1)
        assert sorted(mask(f, "study")) == demos(trials["practice"] == 0) != []
        for method in trials["method"].unique():
            assert sorted(mask(f, f"method_{method}")) == demos(trials["method"] == method)
        for code in ("P01", "P02"):
            assert sorted(mask(f, f"participant_{code}")) == demos(trials["code"] == code)
        for env in trials["environment"].unique():
            assert sorted(mask(f, f"environment_{env}")) == demos(trials["environment"] == env)
        train, valid = mask(f, "train"), mask(f, "valid")
        assert sorted(train + valid) == sorted(names) and not set(train) & set(valid)
        assert valid == [
            by_id[t.id]
            for t in trials.itertuples()
            if export_hdf5.in_valid(t.code, t.schedule_index, 0.1)
        ]
        assert not set(aborted) & {data[n].attrs["trial_id"] for n in names}


def robomimic_loader() -> tuple[Any, Any]:
    """robomimic's `SequenceDataset` and `obs_utils`: skipped without robomimic, failed in CI."""
    try:
        import robomimic.utils.obs_utils as obs_utils
        from robomimic.utils.dataset import SequenceDataset
    except ImportError as e:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"robomimic's loader cannot be imported in CI ({e}): {ROBOMIMIC_INSTALL}")
        pytest.skip(f"robomimic's loader cannot be imported ({e}): {ROBOMIMIC_INSTALL}")
    return SequenceDataset, obs_utils


@pytest.mark.parametrize("cache_mode", [None, "low_dim"])
def test_robomimic_sequence_dataset_reads_every_frame_and_action(
    study, exported, cache_mode
) -> None:
    SequenceDataset, obs_utils = robomimic_loader()
    keys = [f.key for f in export_hdf5.OBS_FEATURES]
    obs_utils.initialize_obs_utils_with_obs_specs({"obs": {"low_dim": keys}})
    trials, samples = read_db(study)
    dataset = SequenceDataset(
        hdf5_path=str(exported),
        obs_keys=keys,
        dataset_keys=("actions", "rewards", "dones"),
        seq_length=1,
        frame_stack=1,
        hdf5_cache_mode=cache_mode,
        load_next_obs=True,
    )
    try:
        assert dataset.demos == [f"demo_{i}" for i in range(len(trials))]
        assert len(dataset) == samples["trial_id"].isin(trials["id"]).sum()
        actions = []
        for i, t in enumerate(trials.itertuples()):
            s = samples[samples["trial_id"] == t.id]
            trajectory = dataset.get_trajectory_at_index(i)
            expected = s[["cmd_vx", "cmd_vy", "cmd_wz"]].to_numpy()
            if cache_mode == "low_dim":  # robomimic's cache holds the dataset keys as float32
                expected = expected.astype(np.float32)
            actions.append(expected)
            assert trajectory["actions"].shape == (t.n_samples, 3)
            np.testing.assert_array_equal(trajectory["actions"], expected)
            np.testing.assert_array_equal(
                trajectory["next_obs"]["gripper_pose"], s[["x_m", "y_m", "yaw_rad"]].to_numpy()
            )
            assert trajectory["dones"][-1] == 1 and trajectory["rewards"][-1] == int(t.success)
        # frames through __getitem__, as a DataLoader takes them, demo after demo (without the
        # cache, where each is a read of the file, the first and last of each demo)
        expected = np.vstack(actions)
        starts = np.cumsum([0, *(len(a) for a in actions)])
        every = range(len(dataset)) if cache_mode else sorted({*starts[:-1], *(starts[1:] - 1)})
        frames = np.vstack([dataset[k]["actions"] for k in every])
        np.testing.assert_array_equal(frames, expected[list(every)])
        assert set(dataset[0]["obs"]) == set(keys)
    finally:
        dataset.close_and_delete_hdf5_handle()
    timeouts = SequenceDataset(
        hdf5_path=str(exported),
        obs_keys=keys,
        dataset_keys=("actions",),
        filter_by_attribute="timeout",
    )
    assert timeouts.demos == ["demo_6"] and len(timeouts) == 1800


def test_valid_fraction_and_progress(study, tmp_path) -> None:
    calls: list[tuple[str, int, int]] = []
    every = export_database(
        study,
        tmp_path / "all-valid",
        formats=("hdf5",),
        valid_fraction=1.0,
        progress=lambda *a: calls.append(a),
    )
    assert calls == [(export_hdf5.HDF5_FILE, i, 7) for i in range(1, 8)]
    assert every[0].demos == 7 and every[0].rows == 1800 + sum(
        t.n_samples for t in read_db(study)[0].itertuples() if t.code == "P01"
    )
    with h5py.File(every[0].paths[0], "r") as f:
        assert len(mask(f, "valid")) == 7 and mask(f, "train") == []
    none = export_database(study, tmp_path / "none-valid", formats=("hdf5",), valid_fraction=0.0)
    with h5py.File(none[0].paths[0], "r") as f:
        assert mask(f, "valid") == [] and len(mask(f, "train")) == 7
    with pytest.raises(ValueError, match="export format must be one of csv, parquet, hdf5"):
        export_database(study, tmp_path / "x", formats=("xlsx",))


def test_cli_writes_the_hdf5_file_alone_or_beside_the_tables(study, tmp_path) -> None:
    out = tmp_path / "demos"
    result = cli.invoke(app, ["export", "--db", str(study), "--out", str(out), "--format", "hdf5"])
    assert result.exit_code == 0, result.output
    total = sum(t.n_samples for t in read_db(study)[0].itertuples())
    assert f"robomimic: 7 demos, {total} samples -> {out / 'robomimic.hdf5'}" in result.stdout
    assert sorted(p.name for p in out.iterdir()) == ["robomimic.hdf5"]
    assert "robomimic.hdf5" in export_file_names()
    # an earlier export is replaced with --force, by the tables and the file together
    args = ["export", "--db", str(study), "--out", str(out), "--format", "csv", "--format", "hdf5"]
    assert cli.invoke(app, args).exit_code == 1
    result = cli.invoke(app, [*args, "--force", "--valid-fraction", "1"])
    assert result.exit_code == 0, result.output
    assert (out / "samples.csv").is_file() and not (out / "samples.parquet").exists()
    with h5py.File(out / "robomimic.hdf5", "r") as f:
        assert len(mask(f, "valid")) == 7
    bad = cli.invoke(
        app, ["export", "--db", str(study), "--out", str(tmp_path / "v"), "--valid-fraction", "2"]
    )
    assert bad.exit_code == 2 and "--valid-fraction" in bad.stderr


def test_without_h5py_the_export_says_what_to_install(study, tmp_path, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "h5py", None)  # import h5py raises ImportError
    out = tmp_path / "demos"
    result = cli.invoke(app, ["export", "--db", str(study), "--out", str(out), "--format", "hdf5"])
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.exit_code == 1 and len(lines) == 1, result.output
    assert lines[0].startswith("error: the hdf5 export needs h5py")
    assert "pip install 'ngsc-study[learning]'" in lines[0] and "Traceback" not in result.output
    assert not out.exists() and list(tmp_path.iterdir()) == []

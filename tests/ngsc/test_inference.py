"""Tests of the torch-free inference of the policy network (ngsc.inference) and its files."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from ngsc import inference, network
from ngsc.errors import WeightsError
from ngsc.policy import RobotPolicy, make_states

ROOT = Path(__file__).resolve().parents[2]


def _states(rng: np.random.Generator, n: int) -> np.ndarray:
    # the gripper also beyond the table, the obstacle and goal anywhere on it
    return make_states(
        rng.uniform(-0.1, 0.6, (n, 2)),
        rng.uniform(-4.0, 4.0, n),
        rng.uniform(0.0, 0.5, (n, 2)),
        rng.uniform(0.0, 0.5, (n, 2)),
    )


def _edge_states() -> np.ndarray:
    """The gripper on the goal, on the obstacle's centre, on both, and the goal on the obstacle."""
    return np.array(
        [
            [0.3, 0.2, 1.0, 0.0, 0.1, 0.1, 0.3, 0.2],
            [0.1, 0.1, 0.0, 1.0, 0.1, 0.1, 0.4, 0.4],
            [0.2, 0.2, -1.0, 0.0, 0.2, 0.2, 0.2, 0.2],
            [0.0, 0.5, 0.6, 0.8, 0.25, 0.25, 0.25, 0.25],
        ]
    )


@pytest.fixture(scope="module")
def shipped() -> inference.NetworkPolicy:
    return inference.load_default_policy()


@pytest.fixture(scope="module")
def torch_built() -> network.NetworkPolicy:
    return network.load_default_policy()


@pytest.mark.parametrize("n", [1, 2, 48, 147])
def test_actions_are_bitwise_those_of_the_torch_built_policy(
    n: int, shipped: inference.NetworkPolicy, torch_built: network.NetworkPolicy
) -> None:
    rng = np.random.default_rng(n)
    for _ in range(200 if n == 1 else 10):
        states = _states(rng, n)
        got, expected = shipped.actions(states), torch_built.actions(states)
        assert got.dtype == expected.dtype == np.float64 and got.shape == (n, 4)
        assert got.tobytes() == expected.tobytes()


def test_one_state_takes_a_shorter_route_to_the_batched_numbers(
    shipped: inference.NetworkPolicy,
) -> None:
    rng = np.random.default_rng(7)
    states = [*_states(rng, 2000), *_edge_states()]
    for s in states:
        one = s[None, :]
        got = shipped.actions(one)
        assert got.tobytes() == shipped._batch(one).tobytes(), s
        assert got.flags.c_contiguous and got.shape == (1, 4)
    # a batch's rows are not bitwise a single state's (numpy's matrix-vector
    # product on one row), so the batched route stays the batched code
    batch = np.array(states[:48])
    np.testing.assert_allclose(
        shipped.actions(batch), np.vstack([shipped.actions(s[None]) for s in batch]), atol=1e-6
    )


def test_edge_states_give_finite_actions(shipped: inference.NetworkPolicy) -> None:
    """Unit vectors, but on the goal itself, where the goal frame (and so the action) is 0."""
    edge = _edge_states()
    on_goal = np.hypot(edge[:, 6] - edge[:, 0], edge[:, 7] - edge[:, 1]) == 0
    for states, goal in ((edge, on_goal), (edge[1:2], on_goal[1:2])):
        out = shipped.actions(states)
        assert np.all(np.isfinite(out))
        np.testing.assert_allclose(np.hypot(out[:, 0], out[:, 1]), np.where(goal, 0, 1), atol=1e-9)
        np.testing.assert_allclose(np.hypot(out[:, 2], out[:, 3]), np.where(goal, 0, 1), atol=1e-9)


def test_the_numpy_policy_follows_the_torch_forward(shipped: inference.NetworkPolicy) -> None:
    net = network.load_default_policy().network
    states = _states(np.random.default_rng(3), 300)
    with torch.no_grad():
        expected = net(torch.from_numpy(states).float()).double().numpy()
    np.testing.assert_allclose(shipped.actions(states), expected, atol=2e-5)
    assert isinstance(shipped, RobotPolicy)


def test_bad_states_are_refused(shipped: inference.NetworkPolicy) -> None:
    with pytest.raises(ValueError, match=r"shape \(N, 8\)"):
        shipped.actions(np.zeros((1, 7)))
    bad = _edge_states()[:1].copy()
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="must be finite"):
        shipped.actions(bad)


def test_the_shipped_export_matches_the_shipped_weights(
    shipped: inference.NetworkPolicy, torch_built: network.NetworkPolicy
) -> None:
    path = inference.default_inference_path()
    assert path == network.inference_path(network.default_weights_path())
    json_meta = json.loads(network.default_weights_path().with_suffix(".pt.json").read_text())
    assert shipped.metadata == torch_built.metadata == json_meta
    with np.load(path, allow_pickle=False) as npz:
        header = json.loads(str(npz["header"]))
        state = torch_built.network.state_dict()
        for name in inference.expected_shapes(128, 64):
            assert npz[name].dtype == np.float32
            np.testing.assert_array_equal(npz[name], state[name].numpy())
    assert header["source"] == "policy.pt"
    assert header["source_sha256"] == inference.file_sha256(network.default_weights_path())
    assert header["config"] == {"hidden": 128, "latent": 64, "grid_size": 16, "decoder_channels": 8}


@pytest.fixture()
def exported(tmp_path: Path) -> Path:
    """A copy of the shipped weights file and its inference file, in a temporary folder."""
    pt = tmp_path / "w.pt"
    shutil.copy(network.default_weights_path(), pt)
    assert network.export_inference_weights(pt) == tmp_path / "w.npz"
    return tmp_path / "w.npz"


def test_export_round_trip(exported: Path, torch_built: network.NetworkPolicy) -> None:
    policy = inference.load_policy(exported)
    assert inference.load_policy(exported.with_suffix(".pt")).metadata == policy.metadata
    states = _states(np.random.default_rng(5), 60)
    assert policy.actions(states).tobytes() == torch_built.actions(states).tobytes()
    assert policy.metadata == torch_built.metadata


def test_a_stale_export_is_refused(exported: Path) -> None:
    pt = exported.with_suffix(".pt")
    torch.manual_seed(1)
    torch.save(network.weights_payload(network.PolicyNetwork(), {"seed": 1}), pt)
    with pytest.raises(WeightsError, match=r"w\.npz is stale: exported from a w\.pt") as e:
        inference.load_policy(exported)
    assert "\n" not in str(e.value) and "--export-only --out" in str(e.value)
    network.export_inference_weights(pt)
    assert inference.load_policy(exported).metadata == {"seed": 1}
    pt.unlink()
    with pytest.raises(WeightsError, match=r"exported from, .*w\.pt, is missing"):
        inference.load_policy(exported)


def test_missing_and_truncated_files_name_the_file(exported: Path, tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match=r"nothing\.npz does not exist"):
        inference.load_policy(tmp_path / "nothing.npz")
    data = exported.read_bytes()
    cut = tmp_path / "cut.npz"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(WeightsError, match=r"cut\.npz is truncated or not a numpy weights file"):
        inference.load_policy(cut)
    text = tmp_path / "text.npz"
    text.write_text("hello\n")
    with pytest.raises(WeightsError, match=r"text\.npz is truncated or not a numpy weights file"):
        inference.load_policy(text)


def _rewrite(path: Path, header: dict | None = None, **arrays: np.ndarray) -> None:
    """The inference file at ``path`` with some arrays (or the header) replaced."""
    with np.load(path, allow_pickle=False) as npz:
        content = {k: npz[k] for k in npz.files}
    if header is not None:
        content["header"] = np.array(json.dumps(header))
    content.update(arrays)
    with path.open("wb") as f:
        np.savez(f, **content)


def test_mismatched_files_are_refused(exported: Path) -> None:
    with np.load(exported, allow_pickle=False) as npz:
        header = json.loads(str(npz["header"]))
    original = exported.read_bytes()

    _rewrite(exported, {**header, "format_version": 2})
    with pytest.raises(WeightsError, match="inference format version 2"):
        inference.load_policy(exported)
    _rewrite(exported, {**header, "format": "something else"})
    with pytest.raises(WeightsError, match="not an ngsc policy inference file"):
        inference.load_policy(exported)
    for bad, message in [
        (
            {"trunk.4.weight": np.zeros((64, 3), np.float32)},
            r"'trunk.4.weight' is float32 \(64, 3\)",
        ),
        ({"trunk.0.bias": np.zeros(128)}, r"'trunk.0.bias' is float64 \(128,\)"),
        ({"action_head.bias": np.full(4, np.inf, np.float32)}, "holds non-finite values"),
        ({"extra": np.zeros(1, np.float32)}, r"unexpected \['extra'\]"),
    ]:
        exported.write_bytes(original)
        _rewrite(exported, **bad)
        with pytest.raises(WeightsError, match=message):
            inference.load_policy(exported)
    exported.write_bytes(original)
    with zipfile.ZipFile(exported) as z:
        kept = {n: z.read(n) for n in z.namelist() if n != "header.npy"}
    with zipfile.ZipFile(exported, "w") as z:
        for n, b in kept.items():
            z.writestr(n, b)
    with pytest.raises(WeightsError, match="no header"):
        inference.load_policy(exported)


def test_a_weights_file_named_like_its_export_is_refused(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match=r"cannot end in \.npz"):
        network.export_inference_weights(tmp_path / "w.npz")


def test_the_network_module_reexports_a_torch_built_policy() -> None:
    policy = network.NetworkPolicy(network.PolicyNetwork())
    assert isinstance(policy, inference.NetworkPolicy)
    assert isinstance(policy.network, network.PolicyNetwork)


_TRIAL = """
import json, sqlite3, sys, tempfile
from pathlib import Path

from study.config.protocol import load_protocol
from study.runtime import dryrun
from study.runtime.session import init_study, run_participant

out = Path(sys.argv[1])
pf = dryrun.protocol_with_overrides(load_protocol(sys.argv[2]), out, participants=4, sets=1)
db = str(out / "study.db")
init_study(db, pf, simulated=True)
runner = dryrun.make_simulated_runner(pf, "S01")
runner.open()
try:
    # the practice trials: one per method, LB's and NG's with the network
    summary = run_participant(db, "S01", runner, pf, rescue_dir=out / "unsaved", max_trials=4)
finally:
    runner.close()
# a whole participant as a dry-run's worker runs it: trials and questionnaire answers
error = dryrun.run_participant_to_end(db, "S02", pf, out / "unsaved", dryrun.make_simulated_runner)
with sqlite3.connect(db) as conn:
    (answered,) = conn.execute(
        "SELECT count(*) FROM responses r JOIN participants p ON p.id = r.participant_id"
        " WHERE p.code = 'S02'"
    ).fetchone()
    notes = conn.execute(
        "SELECT t.method, e.detail FROM events e JOIN trials t ON t.id = e.trial_id"
        " WHERE e.kind = 'note' AND e.detail LIKE 'robot policy:%' AND t.status = 'completed'"
    ).fetchall()
heavy = ["torch", "ngsc.trajopt", "ngsc.ioc", "ngsc.rollout", "ngsc.network",
         "scipy.optimize", "matplotlib", "pandas"]
print(json.dumps({
    "completed": summary.completed,
    "error": error,
    "answered": answered,
    "notes": notes,
    "loaded": [m for m in heavy if m in sys.modules],
    "inference": "ngsc.inference" in sys.modules,
}))
"""


def test_a_simulated_trial_imports_neither_torch_nor_the_training_code_nor_pandas(
    tmp_path: Path,
) -> None:
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    script = textwrap.dedent(_TRIAL)
    protocol = ROOT / "protocols" / "ngsc_2020.toml"
    proc = subprocess.run(
        [sys.executable, "-c", script, str(tmp_path), str(protocol)],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(next(line for line in proc.stdout.splitlines() if line.startswith("{")))
    assert result["completed"] == 4
    assert result["error"] is None and result["answered"] > 0
    methods = {method: detail for method, detail in result["notes"]}
    assert set(methods) == {"DC", "NG", "LB", "OA"}
    assert methods["NG"].startswith("robot policy: network;")
    assert methods["LB"].startswith("robot policy: network;")
    assert result["inference"] is True
    assert result["loaded"] == []

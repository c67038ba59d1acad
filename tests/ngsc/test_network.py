"""Tests of the policy network, its training and its weights files (ngsc.network).

The numpy inference and its files are tested in test_inference.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from ngsc import inference
from ngsc.network import (
    FORMAT_VERSION,
    NetworkConfig,
    NetworkPolicy,
    PolicyDataset,
    PolicyNetwork,
    TrainParams,
    WeightsError,
    build_dataset,
    default_weights_path,
    export_inference_weights,
    load_default_policy,
    load_policy,
    train_network,
    weights_payload,
)
from ngsc.policy import RobotPolicy, make_states
from ngsc.trajopt import generate_demonstrations


@pytest.fixture(scope="module")
def small_data() -> PolicyDataset:
    _, demos, _ = generate_demonstrations(3, 5)
    maps = np.random.default_rng(0).normal(-20.0, 3.0, size=(len(demos), 16, 16))
    return build_dataset(demos, maps, np.arange(len(demos)), np.random.default_rng(1))


QUICK = TrainParams(epochs=2, batch_size=64)


def _states(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return make_states(
        rng.uniform(0, 0.5, (n, 2)),
        rng.uniform(-3, 3, n),
        rng.uniform(0.1, 0.4, (n, 2)),
        rng.uniform(0, 0.5, (n, 2)),
    )


def test_numpy_inference_matches_torch() -> None:
    torch.manual_seed(0)
    net = PolicyNetwork().eval()
    states = _states(200)
    with torch.no_grad():
        expected = net(torch.from_numpy(states).float()).double().numpy()
    got = NetworkPolicy(net).actions(states)
    np.testing.assert_allclose(got, expected, atol=2e-5)
    assert isinstance(NetworkPolicy(net), RobotPolicy)


def test_actions_are_unit_vectors() -> None:
    out = NetworkPolicy(PolicyNetwork()).actions(_states(50))
    np.testing.assert_allclose(np.hypot(out[:, 0], out[:, 1]), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.hypot(out[:, 2], out[:, 3]), 1.0, atol=1e-9)


def test_heads_have_the_paper_shapes() -> None:
    net = PolicyNetwork(NetworkConfig(grid_size=32))
    states = torch.from_numpy(_states(5)).float()
    z = net.latent(states)
    assert net.approach(z, states).shape == (5, 2)
    assert net.value_map(z).shape == (5, 32, 32)


def test_training_is_reproducible_from_the_seed(small_data: PolicyDataset) -> None:
    a = train_network(small_data, 3, QUICK)
    b = train_network(small_data, 3, QUICK)
    c = train_network(small_data, 4, QUICK)
    for ha, hb in zip(a.history, b.history, strict=True):
        for key in ha:
            assert ha[key] == pytest.approx(hb[key], abs=1e-6)
    assert a.final_losses["total"] != c.final_losses["total"]
    assert a.history[-1]["total"] < a.history[0]["total"]


def test_weights_round_trip(tmp_path: Path, small_data: PolicyDataset) -> None:
    net = train_network(small_data, 0, QUICK).network
    path = tmp_path / "w.pt"
    torch.save(weights_payload(net, {"seed": 0}), path)
    policy = load_policy(path)
    states = _states(30)
    np.testing.assert_allclose(policy.actions(states), NetworkPolicy(net).actions(states))
    assert policy.metadata == {"seed": 0}


def test_a_trained_network_exports_to_the_same_numpy_policy(
    tmp_path: Path, small_data: PolicyDataset
) -> None:
    net = train_network(small_data, 0, QUICK).network
    path = tmp_path / "w.pt"
    torch.save(weights_payload(net, {"seed": 0, "note": "quick"}), path)
    policy = inference.load_policy(export_inference_weights(path))
    assert type(policy) is inference.NetworkPolicy
    assert policy.metadata == {"seed": 0, "note": "quick"}
    for n in (1, 2, 30):
        states = _states(n, seed=n)
        assert policy.actions(states).tobytes() == NetworkPolicy(net).actions(states).tobytes()


def test_missing_weights_file_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "nothing.pt"
    with pytest.raises(WeightsError, match=r"nothing\.pt does not exist"):
        load_policy(path)


def test_truncated_weights_file_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "cut.pt"
    torch.save(weights_payload(PolicyNetwork(), {}), path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(WeightsError, match=r"cut\.pt is truncated or not a torch weights file"):
        load_policy(path)


def test_mismatched_weights_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "old.pt"
    payload = weights_payload(PolicyNetwork(), {})
    payload["format_version"] = FORMAT_VERSION + 1
    torch.save(payload, path)
    with pytest.raises(WeightsError, match=r"old\.pt: weights format version 2"):
        load_policy(path)
    payload = weights_payload(PolicyNetwork(), {})
    payload["state_dict"]["action_head.weight"] = torch.zeros(4, 3)
    torch.save(payload, path)
    with pytest.raises(WeightsError, match=r"tensor 'action_head.weight' has shape \(4, 3\)"):
        load_policy(path)
    payload = weights_payload(PolicyNetwork(), {})
    del payload["state_dict"]["trunk.0.bias"]
    torch.save(payload, path)
    with pytest.raises(WeightsError, match=r"missing \['trunk.0.bias'\]"):
        load_policy(path)
    torch.save({"format": "something else"}, path)
    with pytest.raises(WeightsError, match="not an ngsc policy weights file"):
        load_policy(path)


def test_shipped_weights_load_offline_and_are_small() -> None:
    path = default_weights_path()
    assert path.is_file(), f"{path} is not shipped"
    assert path.stat().st_size < 5_000_000
    policy = load_default_policy()
    meta = policy.metadata
    for key in ("seed", "n_environments", "n_samples", "final_losses", "ngsc_version"):
        assert key in meta
    out = policy.actions(_states(10))
    assert out.shape == (10, 4) and np.all(np.isfinite(out))
    assert isinstance(policy, inference.NetworkPolicy)
    assert isinstance(policy.network, PolicyNetwork)

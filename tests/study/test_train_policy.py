"""``study train-policy`` and ``study policy-figures`` end to end (small data, few epochs)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ngsc import inference
from ngsc.network import load_policy
from study.cli import policy_figures, train_policy

QUICK = [
    "--seed",
    "1",
    "--environments",
    "6",
    "--epochs",
    "2",
    "--ioc-epochs",
    "2",
    "--ioc-demos",
    "20",
]


@pytest.mark.slow
def test_quick_training_writes_loadable_weights_with_metadata(tmp_path: Path) -> None:
    out = tmp_path / "sub" / "policy.pt"
    result = CliRunner().invoke(train_policy.app, ["--out", str(out), *QUICK])
    assert result.exit_code == 0, result.output
    assert f"wrote {out}" in result.output
    policy = load_policy(out)
    meta = policy.metadata
    assert meta["seed"] == 1 and meta["n_environments"] == 6
    assert meta["n_samples"] > 0 and set(meta["final_losses"]) >= {"action", "approach", "value"}
    assert meta["ioc_log_likelihood_learned"] > meta["ioc_log_likelihood_uniform"]
    assert json.loads(out.with_suffix(".pt.json").read_text())["seed"] == 1
    # the numpy inference file beside it, what trials read
    assert inference.load_policy(out.with_suffix(".npz")).metadata == meta
    # the same seed gives the same losses
    again = tmp_path / "again.pt"
    assert CliRunner().invoke(train_policy.app, ["--out", str(again), *QUICK]).exit_code == 0
    for key, value in meta["final_losses"].items():
        assert load_policy(again).metadata["final_losses"][key] == pytest.approx(value, abs=1e-6)


def test_unwritable_output_fails_with_a_clear_message(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    args = [
        "--out",
        str(blocker / "policy.pt"),
        "--environments",
        "1",
        "--epochs",
        "1",
        "--ioc-epochs",
        "1",
        "--ioc-demos",
        "2",
    ]
    result = CliRunner().invoke(train_policy.app, args)
    assert result.exit_code == 1
    assert "train-policy failed" in result.output


def test_export_only_writes_the_inference_file_of_existing_weights(tmp_path: Path) -> None:
    from ngsc.network import default_weights_path

    out = tmp_path / "policy.pt"
    out.write_bytes(default_weights_path().read_bytes())
    result = CliRunner().invoke(train_policy.app, ["--export-only", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert f"wrote {out.with_suffix('.npz')} from {out}" in result.output
    assert inference.load_policy(out).metadata == load_policy(out).metadata
    missing = CliRunner().invoke(
        train_policy.app, ["--export-only", "--out", str(tmp_path / "none.pt")]
    )
    assert missing.exit_code == 1 and "none.pt does not exist" in missing.output
    npz = CliRunner().invoke(train_policy.app, ["--out", str(tmp_path / "w.npz")])
    assert npz.exit_code == 2 and "cannot end in .npz" in npz.output


def test_bad_option_is_a_usage_error() -> None:
    result = CliRunner().invoke(train_policy.app, ["--seed", "-3"])
    assert result.exit_code == 2


def test_policy_figures_writes_pngs(tmp_path: Path) -> None:
    args = ["--out", str(tmp_path), "--env", "E1", "--phase", "place", "--grid", "4"]
    result = CliRunner().invoke(policy_figures.app, args)
    assert result.exit_code == 0, result.output
    png = tmp_path / "policy_E1_place.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_policy_figures_refuses_unknown_environment(tmp_path: Path) -> None:
    result = CliRunner().invoke(policy_figures.app, ["--out", str(tmp_path), "--env", "E9"])
    assert result.exit_code == 2
    assert "unknown environment E9" in result.output


def test_policy_figures_reports_a_missing_weights_file(tmp_path: Path) -> None:
    args = ["--out", str(tmp_path), "--weights", str(tmp_path / "none.pt"), "--env", "E1"]
    result = CliRunner().invoke(policy_figures.app, args)
    assert result.exit_code == 1
    assert "none.pt does not exist" in result.output

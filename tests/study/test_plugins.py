"""Plugin methods in the study: protocols, schedules for k methods, trials, an installed plugin.

The in-process tests add entry points to this process's registry
(`with_plugins`); the slow test installs the example plugin as its own
distribution into a fresh environment and runs a 5-method dry-run there.
"""

from __future__ import annotations

import itertools
import json
import os
import sqlite3
import subprocess
import sys
import sysconfig
from collections import Counter
from collections.abc import Iterator
from importlib import metadata
from pathlib import Path

import gymnasium
import numpy as np
import pytest

import ngsc
import ngsc.registry
from study.config.protocol import parse_protocol_text
from study.design.schedule import build_schedule, verify_balance
from study.errors import ProtocolError, UnbalancedError
from study.sim.env import ENV_ID
from tests.study.conftest import mutate

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "examples" / "ngsc-potential-field"
GROUP = ngsc.registry.ENTRY_POINT_GROUP
PF = ("PF", "ngsc_potential_field:PLUGIN")
EXTRA = (("X1", "tests.plugins.extra:X1_PLUGIN"), ("X2", "tests.plugins.extra:X2_PLUGIN"))
LABELS = {"DC": "Mode A", "NG": "Mode B", "LB": "Mode C", "OA": "Mode D"}


@pytest.fixture
def with_plugins(monkeypatch: pytest.MonkeyPatch) -> Iterator[object]:
    """Call with (code, "module:attr") pairs: this process's registry gets them beside its own."""
    monkeypatch.syspath_prepend(str(EXAMPLE))
    installed = metadata.entry_points

    def use(*pairs: tuple[str, str]) -> ngsc.registry.Registry:
        def entry_points(group: str) -> list[metadata.EntryPoint]:
            own = list(installed(group=group))
            if group != GROUP:
                return own
            return own + [metadata.EntryPoint(n, v, GROUP) for n, v in pairs]

        monkeypatch.setattr(ngsc.registry.metadata, "entry_points", entry_points)
        ngsc.registry.method_registry.cache_clear()
        return ngsc.registry.method_registry()

    yield use
    monkeypatch.undo()
    ngsc.registry.method_registry.cache_clear()


def protocol_text(paper_text: str, methods: list[str], participants: int, extra: str = "") -> str:
    labels = {**LABELS, "PF": "Mode E", "X1": "Mode F", "X2": "Mode G"}
    text = mutate(
        paper_text, 'methods = ["DC", "NG", "LB", "OA"]', f"methods = {json.dumps(methods)}"
    )
    text = mutate(text, "participants = 16", f"participants = {participants}")
    start, end = text.index("[labels]\n"), text.index("[timing]")
    block = "[labels]\n" + "".join(f'{m} = "{labels[m]}"\n' for m in methods) + "\n"
    text = text[:start] + block + text[end:]
    return mutate(text, "[controllers.avoidance]", extra + "[controllers.avoidance]")


def test_a_plugin_method_and_its_table_reach_the_controller(paper_text, with_plugins) -> None:
    with_plugins(PF)
    methods = ["DC", "NG", "LB", "OA", "PF"]
    pf = parse_protocol_text(
        protocol_text(
            paper_text, methods, 20, "[controllers.potential_field]\nrepulsion = 2.5\n\n"
        ),
        "five.toml",
    )
    assert pf.protocol.design.methods == methods
    params = pf.controller_params.plugin("PF")
    assert (params.attraction, params.repulsion, params.influence_m) == (0.5, 2.5, 0.08)
    controller = ngsc.make_controller("PF", pf.controller_params, None, 0)
    assert (
        type(controller).__name__ == "PotentialField" and controller.params is pf.controller_params
    )
    # the hash covers the plugin's values, a missing table's defaults included
    canonical = json.loads(pf.canonical_json)["controllers"]["potential_field"]
    assert canonical == {"attraction": 0.5, "repulsion": 2.5, "influence_m": 0.08}
    defaults = parse_protocol_text(protocol_text(paper_text, methods, 20), "five.toml")
    assert json.loads(defaults.canonical_json)["controllers"]["potential_field"]["repulsion"] == 1.5
    assert defaults.hash != pf.hash
    # the built-in protocol's hash does not change with a plugin installed
    assert parse_protocol_text(paper_text, "p.toml").hash.startswith("35233dfc878f")


@pytest.mark.parametrize(
    ("table", "message"),
    [
        (
            "[controllers.potential_field]\nrepulsion = 99.0\n\n",
            r"five.toml: controllers: \[controllers.potential_field\] repulsion: Input should be"
            r" less than or equal to 10 \(method PF, from ngsc_potential_field:PLUGIN\)$",
        ),
        (
            "[controllers.potential_field]\nrepulsoin = 1.0\n\n",
            r"\[controllers.potential_field\]: unknown key repulsoin; known: attraction,"
            r" repulsion, influence_m \(method PF",
        ),
        (
            "[controllers.potential_field]\nrepulsion = 'strong'\n\n",
            r"repulsion: Input should be a valid number",
        ),
        (
            "[controllers.potentail_field]\nrepulsion = 1.0\n\n",
            r"unknown table \[controllers.potentail_field\]: neither a built-in table nor an"
            r" installed method's; known: avoidance, .*potential_field, robot_policy$",
        ),
    ],
)
def test_a_plugin_table_the_protocol_refuses_is_one_line(
    paper_text, with_plugins, table, message
) -> None:
    with_plugins(PF)
    with pytest.raises(ProtocolError, match=message) as e:
        parse_protocol_text(protocol_text(paper_text, ["DC", "PF"], 2, table), "five.toml")
    assert "\n" not in str(e.value)


def test_a_method_that_is_not_installed_or_broken_is_named(paper_text, with_plugins) -> None:
    with pytest.raises(
        ProtocolError, match=r"design.methods: unknown method 'PF'; choose from DC, NG, LB, OA"
    ):
        parse_protocol_text(protocol_text(paper_text, ["DC", "PF"], 2), "two.toml")
    # a plugin whose import fails: the built-in study still loads; naming it gives the reason
    with_plugins(("PF", "tests.plugins.failing_import:PLUGIN"))
    assert parse_protocol_text(paper_text, "p.toml").protocol.design.methods[0] == "DC"
    with pytest.raises(ProtocolError) as e:
        parse_protocol_text(protocol_text(paper_text, ["DC", "PF"], 2), "two.toml")
    assert str(e.value) == (
        "two.toml: design.methods: method 'PF': its plugin 'tests.plugins.failing_import:PLUGIN'"
        " failed to load: ModuleNotFoundError: No module named"
        " 'a_dependency_that_is_not_installed'"
    )


def test_a_label_may_not_reveal_a_plugin_method(paper_text, with_plugins) -> None:
    with_plugins(PF)
    text = protocol_text(paper_text, ["DC", "PF"], 2).replace('PF = "Mode E"', 'PF = "PF mode"')
    with pytest.raises(ProtocolError, match=r"labels.PF: label 'PF mode' reveals a method name"):
        parse_protocol_text(text, "two.toml")


def _orders(schedule, set_index: int) -> list[list[str]]:
    orders = []
    for plan in schedule.plans:
        order: list[str] = []
        for t in plan.trials:
            if t.set_index == set_index and not t.practice and (not order or order[-1] != t.method):
                order.append(t.method)
        orders.append(order)
    return orders


@pytest.mark.parametrize(
    "methods",
    [
        ["DC", "NG", "PF"],
        ["DC", "NG", "LB", "PF"],
        ["DC", "NG", "LB", "OA", "PF"],
        ["DC", "NG", "LB", "OA", "PF", "X1"],
    ],
    ids=lambda m: f"k{len(m)}",
)
def test_k_method_schedules_are_williams_balanced(paper_text, with_plugins, methods) -> None:
    with_plugins(PF, *EXTRA)
    k = len(methods)
    rows = 2 * k if k % 2 else k
    n = int(np.lcm(rows, 4))  # the paper's four environments: a 4-row square
    pf = parse_protocol_text(protocol_text(paper_text, methods, n), "k.toml")
    schedule = build_schedule(pf.protocol)
    assert schedule.method_rows == rows
    assert verify_balance(schedule.plans, pf.protocol).balanced
    for s in range(1, pf.protocol.design.sets + 1):
        orders = _orders(schedule, s)
        # each method in each position equally often
        positions = Counter((m, i) for o in orders for i, m in enumerate(o))
        assert len(positions) == k * k and set(positions.values()) == {n // k}
        # first-order carry-over: every ordered pair adjacent equally often
        pairs = Counter(p for o in orders for p in itertools.pairwise(o))
        assert len(pairs) == k * (k - 1)
        assert set(pairs.values()) == {n * (k - 1) // (k * (k - 1))}
    # a count that cannot balance is refused, naming the multiple it needs
    with pytest.raises(UnbalancedError, match=rf"must be a multiple of {n}"):
        build_schedule(pf.protocol, participants=n + 1)


def test_the_gymnasium_environment_runs_a_plugin_method(with_plugins) -> None:
    with_plugins(PF)
    params = ngsc.ControllerParams(plugins={"PF": ngsc.method_registry().get("PF").plugin.params()})
    env = gymnasium.make(ENV_ID, method="PF", environment="E1", controller_params=params)
    try:
        env.reset(seed=0)
        _, _, _, _, info = env.step(np.array([0.05, 0.0, 0.0, 0.0], dtype=np.float32))
        assert np.hypot(*info["command"][:2]) == pytest.approx(0.05, rel=1e-6)
    finally:
        env.close()


# --------------------------------------------------------------------------- installed


def _fresh_environment(root: Path) -> Path:
    """A new virtual environment that sees this one's packages but not its own installs.

    Made without pip (fast); ``python -m pip`` and the build tools are this
    environment's, reached through a ``.pth`` file, so what is installed
    there lands in the new environment only.
    """
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(root)], check=True)
    python = root / "bin" / "python"
    purelib = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True, capture_output=True, text=True,
    ).stdout.strip()  # fmt: skip
    here = sysconfig.get_paths()["purelib"]
    (Path(purelib) / "_ngsc_study_base.pth").write_text(
        f"import site; site.addsitedir({here!r})\n", encoding="utf-8"
    )
    return python


@pytest.fixture(scope="module")
def plugin_env(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, str]]:
    """A fresh environment with the example plugin installed: (its python, the env variables)."""
    root = tmp_path_factory.mktemp("plugin-env")
    python = _fresh_environment(root / "venv")
    source = root / "plugin"  # a copy: the build writes into the source folder
    subprocess.run(["cp", "-r", str(EXAMPLE), str(source)], check=True)
    env = {**os.environ, "PIP_DISABLE_PIP_VERSION_CHECK": "1", "PYTHONPATH": str(REPO)}
    subprocess.run(
        [str(python), "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
         str(source)],
        check=True, env=env, cwd=root,
    )  # fmt: skip
    return python, env


@pytest.mark.slow
def test_the_example_plugin_installed_runs_a_five_method_dry_run(
    paper_text, tmp_path, plugin_env
) -> None:
    python, env = plugin_env
    listed = subprocess.run(
        [str(python), "-m", "study.cli", "methods"], env=env, cwd=tmp_path,
        capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    assert "PF       potential-field assistance" in listed
    assert "[controllers.potential_field]; from ngsc-potential-field 0.1.0" in listed

    methods = ["DC", "NG", "LB", "OA", "PF"]
    text = protocol_text(
        paper_text, methods, 10, "[controllers.potential_field]\nrepulsion = 2.0\n\n"
    )
    text = mutate(text, 'environments = ["E1", "E2", "E3", "E4"]', 'environments = ["E1"]')
    text = mutate(text, "sets = 3", "sets = 1")
    text = mutate(text, "trials_per_method = 1", "trials_per_method = 0")
    protocol = tmp_path / "five.toml"
    protocol.write_text(text, encoding="utf-8")

    # this environment does not have the plugin: one line, nothing run
    refused = subprocess.run(
        [sys.executable, "-m", "study.cli", "dry-run", "--protocol", str(protocol), "--out",
         str(tmp_path / "refused")],
        cwd=tmp_path, capture_output=True, text=True,
    )  # fmt: skip
    assert refused.returncode == 2
    assert refused.stderr.strip().splitlines() == [
        f"error: {protocol}: design.methods: unknown method 'PF'; choose from DC, NG, LB, OA"
        " (and 1 more problem)"  # its [controllers.potential_field], no table of this one
    ]
    assert not (tmp_path / "refused" / "study.db").exists()

    done = subprocess.run(
        [str(python), "-m", "study.cli", "dry-run", "--protocol", str(protocol), "--out",
         str(tmp_path / "out"), "--workers", "2"],
        env=env, cwd=tmp_path, capture_output=True, text=True,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "50 trials completed" in done.stdout
    db = sqlite3.connect(tmp_path / "out" / "study.db")
    try:
        rows = db.execute(
            "SELECT method, method_label, count(*) FROM trials WHERE status = 'completed'"
            " GROUP BY method, method_label ORDER BY method"
        ).fetchall()
        pf_samples = db.execute(
            "SELECT count(*), sum(extras LIKE '%repulsion_weight%') FROM samples"
            " JOIN trials ON trials.id = samples.trial_id WHERE trials.method = 'PF'"
        ).fetchone()
    finally:
        db.close()
    assert rows == [
        ("DC", "Mode A", 10), ("LB", "Mode C", 10), ("NG", "Mode B", 10), ("OA", "Mode D", 10),
        ("PF", "Mode E", 10),
    ]  # fmt: skip
    assert pf_samples[0] > 0 and pf_samples[1] == pf_samples[0]
    report = (tmp_path / "out" / "report" / "report.md").read_text(encoding="utf-8")
    assert "Methods: DC, NG, LB, OA, PF." in report
    table_one = [line for line in report.splitlines() if line.startswith("| PF ")]
    assert len(table_one) >= 2  # Table I and the Safety table
    assert "Repeated-measures ANOVA: F(4, 36)" in report


@pytest.mark.slow
def test_a_sweep_over_a_plugin_s_parameter(paper_text, tmp_path, plugin_env) -> None:
    python, env = plugin_env
    text = protocol_text(paper_text, ["DC", "PF"], 2)
    text = mutate(text, 'environments = ["E1", "E2", "E3", "E4"]', 'environments = ["E1"]')
    text = mutate(text, "trials_per_method = 1", "trials_per_method = 0")
    (tmp_path / "two.toml").write_text(text, encoding="utf-8")
    (tmp_path / "sweep.toml").write_text(
        'name = "pf-repulsion"\nprotocol = "two.toml"\nreplicates = 1\n\n'
        '[fixed]\n"design.sets" = 1\n\n'
        '[grid]\n"controllers.potential_field.repulsion" = [0.0, 4.0]\n',
        encoding="utf-8",
    )
    done = subprocess.run(
        [str(python), "-m", "study.cli", "sweep", "sweep.toml", "--out", "sw", "--workers", "1",
         "--no-report"],
        env=env, cwd=tmp_path, capture_output=True, text=True,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    manifest = json.loads((tmp_path / "sw" / "manifest.json").read_text())
    cohorts = [co for cell in manifest["cells"] for co in cell["cohorts"]]
    assert len(cohorts) == 2 and all(co["complete"] for co in cohorts)
    weights = []
    for cohort in sorted(cohorts, key=lambda c: c["dir"]):
        folder = tmp_path / "sw" / cohort["dir"]
        db = sqlite3.connect(folder / "study.db")
        try:
            weights.append(
                db.execute(
                    "SELECT max(json_extract(extras, '$.repulsion_weight')), count(*) FROM samples"
                    " JOIN trials ON trials.id = samples.trial_id WHERE trials.method = 'PF'"
                    " AND trials.status = 'completed'"
                ).fetchone()
            )
        finally:
            db.close()
    # no repulsion in the first cell, some in the second: the grid's value ran
    assert weights[0][0] == 0.0 and weights[0][1] > 0
    assert weights[1][0] > 0.0 and weights[1][1] > 0

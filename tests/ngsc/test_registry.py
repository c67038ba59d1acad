"""The method registry: entry points loaded one by one, the broken ones named, never fatal."""

from __future__ import annotations

from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

import ngsc
from ngsc.controllers import StepContext
from ngsc.errors import UnknownControllerError
from ngsc.geometry import STUDY_ENVIRONMENTS
from ngsc.registry import (
    BUILTIN_METHODS,
    ENTRY_POINT_GROUP,
    ControllerParams,
    load_registry,
    make_controller,
    method_registry,
)

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "ngsc-potential-field"


def ep(name: str, value: str) -> metadata.EntryPoint:
    return metadata.EntryPoint(name, value, ENTRY_POINT_GROUP)


def builtin_eps() -> list[metadata.EntryPoint]:
    return [ep(n, f"ngsc.registry:{a}") for n, a in zip(
        BUILTIN_METHODS,
        ("DIRECT_CONTROL", "NATURAL_GRADIENT", "LINEAR_BLENDING", "OBSTACLE_AVOIDANCE"),
        strict=True,
    )]  # fmt: skip


@pytest.fixture
def example_on_path(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(EXAMPLE))


def test_the_built_in_methods_come_from_this_package_s_entry_points() -> None:
    registry = method_registry()
    assert registry.names[:4] == ["DC", "NG", "LB", "OA"]
    installed = {e.name: e.value for e in metadata.entry_points(group=ENTRY_POINT_GROUP)}
    for name in BUILTIN_METHODS:
        assert installed[name].startswith("ngsc.registry:")
        assert registry.plugins[name].origin == f"ngsc-study {metadata.version('ngsc-study')}"
        assert registry.plugins[name].plugin.controller.name == name


@pytest.mark.parametrize(
    ("value", "problem"),
    [
        ("tests.plugins.failing_import:PLUGIN", "ModuleNotFoundError: No module named"),
        ("tests.plugins.broken:NOT_A_PLUGIN", "gave object, not an ngsc.registry.ControllerPlugin"),
        ("tests.plugins.broken:WRONG_NAME", "its controller's name is 'ZZ', not 'WN'"),
        ("tests.plugins.broken:NO_DEFAULTS_PARAMS", "its params model has no valid defaults"),
        ("tests.plugins.broken:BUILTIN_TABLE", "'fisher' is a built-in table"),
        ("tests.plugins.broken:MISSING", "AttributeError"),
    ],
)
def test_a_broken_plugin_is_named_and_the_others_still_load(value: str, problem: str) -> None:
    registry = load_registry([ep("WN", value), *builtin_eps()])
    assert registry.names == list(BUILTIN_METHODS)
    assert list(registry.broken) == ["WN"]
    message = registry.broken["WN"].message()
    assert problem in message and "\n" not in message
    assert message.startswith(f"method 'WN': its plugin {value!r} failed to load: ")
    with pytest.raises(UnknownControllerError) as e:
        registry.get("WN")
    assert str(e.value) == message
    with pytest.raises(UnknownControllerError, match=r"unknown method 'QQ'; .*failed to load: WN"):
        registry.get("QQ")


def test_a_code_that_cannot_be_stored_is_refused() -> None:
    registry = load_registry([ep("TOO_LONG_9", "ngsc.registry:DIRECT_CONTROL")])
    assert "is not a method code" in registry.broken["TOO_LONG_9"].message()


def test_one_code_names_one_method(example_on_path: None) -> None:
    # a plugin may not take a built-in code: the built-in stays, the plugin is named
    registry = load_registry([*builtin_eps(), ep("NG", "ngsc_potential_field:PLUGIN")])
    assert registry.plugins["NG"].plugin is ngsc.registry.NATURAL_GRADIENT
    assert [b.message() for b in registry.broken.values()] == [
        "method 'NG': its plugin 'ngsc_potential_field:PLUGIN' failed to load: 'NG' is a"
        " built-in method's code; choose another"
    ]
    # the same entry point twice counts once
    registry = load_registry([ep("PF", "ngsc_potential_field:PLUGIN")] * 2)
    assert list(registry.plugins) == ["PF"] and not registry.broken
    # two plugins of one code: neither runs, both named
    registry = load_registry(
        [ep("PF", "ngsc_potential_field:PLUGIN"), ep("PF", "ngsc_potential_field:OTHER")]
    )
    assert not registry.plugins and len(registry.broken) == 2
    with pytest.raises(UnknownControllerError, match=r"'PF' is registered by .* and .*; uninstall"):
        registry.get("PF")


def test_two_plugins_of_one_table_are_both_refused(example_on_path: None) -> None:
    registry = load_registry(
        [ep("PF", "ngsc_potential_field:PLUGIN"), ep("PF2", "tests.plugins.broken:SAME_TABLE")]
    )
    assert not registry.plugins
    assert "[controllers.potential_field] is also PF2's" in registry.broken["PF"].message()


def test_the_example_plugin_steps_at_the_user_s_speed(example_on_path: None) -> None:
    registry = load_registry([*builtin_eps(), ep("PF", "ngsc_potential_field:PLUGIN")])
    assert registry.names == ["DC", "NG", "LB", "OA", "PF"]
    plugin = registry.plugins["PF"]
    assert plugin.table == "potential_field"
    params_model = plugin.plugin.params
    assert params_model is not None
    env = STUDY_ENVIRONMENTS["E1"]
    ctx = StepContext(
        np.array([[o.x_m, o.y_m] for o in env.objects]), env.obstacle, np.array([0.0, 0.0])
    )
    params = ControllerParams(plugins={"PF": params_model(repulsion=3.0, influence_m=0.1)})
    controller = plugin.plugin.controller(params, None, 0)
    # next to the pole, heading into it: the command turns away, at the user's speed
    ob = env.obstacle
    pose = np.array([ob.x_m - ob.radius_m - 0.01, ob.y_m, 0.0])
    out = controller.step(pose, [0.1, 0.0, 0.3], ctx)
    assert np.hypot(*out.command[:2]) == pytest.approx(0.1)
    assert out.command[0] < 0.1 * np.cos(np.deg2rad(10))  # bent off the straight line
    assert out.command[2] == 0.3 and out.extras["repulsion_weight"] > 0
    # no planar command: no motion
    still = controller.step(pose, [0.0, 0.0, 0.2], ctx)
    assert still.command.tolist() == [0.0, 0.0, 0.2]
    # the default controller params carry no PF parameters: a clear error
    with pytest.raises(ngsc.InvalidParameterError, match="no parameters for method 'PF'"):
        plugin.plugin.controller(ControllerParams(), None, 0).step(pose, [0.1, 0, 0], ctx)


def test_make_controller_names_the_installed_methods() -> None:
    with pytest.raises(UnknownControllerError, match=r"^unknown method 'XX'; choose from DC, NG"):
        make_controller("XX")
    assert type(make_controller("OA")).__name__ == "ObstacleAvoidance"


def test_a_source_tree_without_metadata_still_has_the_built_ins(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(ngsc.registry.metadata, "entry_points", lambda group: [])
    method_registry.cache_clear()
    try:
        assert method_registry().names == list(BUILTIN_METHODS)
    finally:
        monkeypatch.undo()
        method_registry.cache_clear()
    assert "ngsc-study" in method_registry().plugins["DC"].origin

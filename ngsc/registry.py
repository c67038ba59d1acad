"""The control methods by name, from the ``ngsc.controllers`` entry point group.

Every method, the built-in four included, is a `ControllerPlugin` that an
installed distribution names in its metadata::

    [project.entry-points."ngsc.controllers"]
    PF = "ngsc_potential_field:PLUGIN"

The entry point's name is the method's code: what a protocol lists in
``design.methods``, what the schedule, the trials, the database (8
characters at most) and the analysis call it. Its value is a
`ControllerPlugin`: the `ngsc.controllers.Controller` subclass, and, for a
method with parameters of its own, a pydantic model of them that the
protocol validates under ``[controllers.<table>]`` (the table's name is the
plugin's ``table``, the lower-case code by default). The built-in methods
keep their parameters in the protocol's built-in tables (``fisher``,
``natural_gradient``, ``beliefs``, ``blending``, ``avoidance``), listed in
their ``tables``.

Entry points are read once (`method_registry`), each on its own: a plugin that
fails to import, or whose object is not a valid `ControllerPlugin`, is kept
as a one-line `BrokenPlugin` and never stops the others from loading. Asking
for it by name raises `UnknownControllerError` with that line.

A controller built for a plugin finds its validated parameters with
``self.params.plugin(self.name)`` (`ngsc.controllers.ControllerParams.plugin`).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from functools import cache
from importlib import metadata
from typing import Any

from ngsc.controllers import (
    Controller,
    ControllerParams,
    DirectControl,
    LinearBlending,
    NaturalGradient,
    ObstacleAvoidance,
)
from ngsc.errors import UnknownControllerError
from ngsc.policy import RobotPolicy

#: the entry point group a distribution registers its methods under
ENTRY_POINT_GROUP = "ngsc.controllers"
#: a method's code: a letter, then letters, digits or "_"; 8 characters at most
#: (the database's ``trials.method`` column)
NAME_PATTERN = r"^[A-Za-z][A-Za-z0-9_]{0,7}$"
#: a parameter table's name under ``[controllers]``
TABLE_PATTERN = r"^[a-z][a-z0-9_]{0,39}$"
#: the protocol's tables of the built-in methods (not a plugin's to take)
BUILTIN_TABLES = ("fisher", "natural_gradient", "beliefs", "blending", "avoidance")
#: the built-in methods, in the paper's order
BUILTIN_METHODS = ("DC", "NG", "LB", "OA")


@dataclass(frozen=True)
class ControllerPlugin:
    """One control method as an entry point registers it.

    ``params`` is a pydantic model class (``pydantic.BaseModel``) whose
    fields all have defaults; the protocol validates ``[controllers.<table>]``
    with it (unknown keys refused) and hands the controller the validated
    instance. ``None`` for a method without parameters of its own.
    """

    controller: type[Controller]
    params: type[Any] | None = None
    #: the parameter table's name under ``[controllers]``; default: the code in lower case
    table: str | None = None
    #: one line for ``study methods`` and the report
    description: str = ""
    #: the built-in tables the method reads (documentation only)
    tables: tuple[str, ...] = ()
    #: whether it assists toward a goal it predicts (NG, LB): the simulated participants'
    #: traits of assistance are calibrated from the trials of such methods
    #: (`study.calibration.fit.goal_methods`)
    predicts_goal: bool = False

    def table_name(self, name: str) -> str:
        return self.table if self.table is not None else name.lower()

    def default_params(self) -> Any:
        """The parameters of an absent table (the model's defaults), or None."""
        return None if self.params is None else self.params()


@dataclass(frozen=True)
class LoadedPlugin:
    """A plugin that loaded, with where it came from."""

    name: str
    plugin: ControllerPlugin
    #: "DIST VERSION" of the distribution that registered it, or the entry point's value
    origin: str

    @property
    def table(self) -> str | None:
        """Its parameter table's name, or None when it has no parameters of its own."""
        return None if self.plugin.params is None else self.plugin.table_name(self.name)


@dataclass(frozen=True)
class BrokenPlugin:
    """An entry point that did not give a usable plugin: its name and why, in one line."""

    name: str
    value: str
    problem: str

    def message(self) -> str:
        return f"method {self.name!r}: its plugin {self.value!r} failed to load: {self.problem}"


@dataclass(frozen=True)
class Registry:
    """The methods that loaded, by code, and the entry points that did not.

    ``broken`` is keyed by the code, or by "CODE (ORIGIN)" where one code has
    more than one broken entry point.
    """

    plugins: Mapping[str, LoadedPlugin] = field(default_factory=dict)
    broken: Mapping[str, BrokenPlugin] = field(default_factory=dict)

    @property
    def names(self) -> list[str]:
        """Every usable method: the built-in four first (the paper's order), then sorted."""
        builtin = [n for n in BUILTIN_METHODS if n in self.plugins]
        return builtin + sorted(set(self.plugins) - set(builtin))

    def get(self, name: str) -> LoadedPlugin:
        """The plugin of method ``name``; `UnknownControllerError` naming the problem if none."""
        try:
            return self.plugins[name]
        except KeyError:
            pass
        for broken in self.broken.values():
            if broken.name == name:
                raise UnknownControllerError(broken.message())
        failed = sorted({b.name for b in self.broken.values()})
        raise UnknownControllerError(
            f"unknown method {name!r}; choose from {', '.join(self.names)}"
            + (f" (failed to load: {', '.join(failed)})" if failed else "")
        )

    def by_table(self) -> dict[str, LoadedPlugin]:
        """The plugins with parameters, by their table's name."""
        return {p.table: p for p in self.plugins.values() if p.table is not None}


def _origin(ep: metadata.EntryPoint) -> str:
    dist = getattr(ep, "dist", None)
    if dist is not None:
        return f"{dist.metadata['Name']} {dist.version}"
    return ep.value


def _problem(name: str, obj: Any) -> str | None:
    """Why ``obj`` is not a usable plugin for method ``name``, or None."""
    if re.fullmatch(NAME_PATTERN, name) is None:
        return f"the name {name!r} is not a method code ({NAME_PATTERN})"
    if not isinstance(obj, ControllerPlugin):
        return f"it gave {type(obj).__name__}, not an ngsc.registry.ControllerPlugin"
    cls = obj.controller
    if not (isinstance(cls, type) and issubclass(cls, Controller)):
        return f"its controller {cls!r} is not an ngsc.controllers.Controller subclass"
    if getattr(cls, "name", None) != name:
        return f"its controller's name is {getattr(cls, 'name', None)!r}, not {name!r}"
    if obj.params is not None:
        table = obj.table_name(name)
        if re.fullmatch(TABLE_PATTERN, table) is None:
            return f"its table name {table!r} is not a TOML key of {TABLE_PATTERN}"
        if table in BUILTIN_TABLES or table == "robot_policy":
            return f"its table name {table!r} is a built-in table of [controllers]"
        if not hasattr(obj.params, "model_validate"):
            return f"its params {obj.params!r} is not a pydantic model"
        try:
            obj.params()
        except Exception as e:  # a plugin's own model: any error means no defaults
            return f"its params model has no valid defaults ({_one_line(e)})"
    return None


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def _load_one(ep: metadata.EntryPoint) -> LoadedPlugin | BrokenPlugin:
    try:
        obj = ep.load()
    except Exception as e:  # whatever a plugin's import raises; kept, not raised
        return BrokenPlugin(ep.name, ep.value, _one_line(e))
    problem = _problem(ep.name, obj)
    if problem is not None:
        return BrokenPlugin(ep.name, ep.value, problem)
    return LoadedPlugin(ep.name, obj, _origin(ep))


def load_registry(entry_points: Iterable[metadata.EntryPoint]) -> Registry:
    """The registry of ``entry_points``, each loaded on its own (see the module's docstring).

    A code must name one method: a plugin that registers a built-in code is
    broken (the built-in stays), and two plugins that register one code are
    both broken, as are two plugins with one parameter table. Entry points
    naming the same object count once.
    """
    by_name: dict[str, list[metadata.EntryPoint]] = {}
    for ep in entry_points:
        same = by_name.setdefault(ep.name, [])
        if all(e.value != ep.value for e in same):  # one object, one method
            same.append(ep)
    plugins: dict[str, LoadedPlugin] = {}
    broken: dict[str, BrokenPlugin] = {}
    for name, eps in by_name.items():
        if name in BUILTIN_METHODS:
            own = [e for e in eps if e.value == f"ngsc.registry:{_BUILTIN_ATTR[name]}"]
            for e in eps:
                if e not in own:
                    broken[f"{name} ({_origin(e)})"] = BrokenPlugin(
                        name, e.value, f"{name!r} is a built-in method's code; choose another"
                    )
            eps = own[:1]
        elif len(eps) > 1:
            origins = " and ".join(_origin(e) for e in eps)
            for e in eps:
                broken[f"{name} ({_origin(e)})"] = BrokenPlugin(
                    name, e.value, f"{name!r} is registered by {origins}; uninstall one"
                )
            continue
        for e in eps:
            result = _load_one(e)
            if isinstance(result, BrokenPlugin):
                broken[name] = result
            else:
                plugins[name] = result
    tables: dict[str, list[str]] = {}
    for name, loaded in plugins.items():
        if loaded.table is not None:
            tables.setdefault(loaded.table, []).append(name)
    for table, names in tables.items():
        if len(names) > 1:
            for name in names:
                loaded = plugins.pop(name)
                others = ", ".join(n for n in names if n != name)
                broken[name] = BrokenPlugin(
                    name, loaded.origin, f"its table [controllers.{table}] is also {others}'s"
                )
    return Registry(plugins, broken)


@cache
def method_registry() -> Registry:
    """The installed methods: the ``ngsc.controllers`` entry points of this environment.

    Read once per process. The built-in four come from this package's own
    entry points; a source tree run without being installed has none, and
    then gets the built-ins directly (with every installed plugin beside).
    """
    eps = list(metadata.entry_points(group=ENTRY_POINT_GROUP))
    if not any(ep.name in BUILTIN_METHODS for ep in eps):
        eps = [
            metadata.EntryPoint(n, f"ngsc.registry:{_BUILTIN_ATTR[n]}", ENTRY_POINT_GROUP)
            for n in BUILTIN_METHODS
        ] + eps
    return load_registry(eps)


def method_names() -> list[str]:
    """The codes of every usable method (`Registry.names`)."""
    return method_registry().names


def make_controller(
    name: str,
    params: ControllerParams | None = None,
    policy: RobotPolicy | None = None,
    seed: int = 0,
) -> Controller:
    """The controller of method ``name`` (DC, NG, LB, OA or an installed plugin's code).

    ``params`` defaults to ``ControllerParams()``.
    """
    cls = method_registry().get(name).plugin.controller
    return cls(ControllerParams() if params is None else params, policy, seed)


DIRECT_CONTROL = ControllerPlugin(DirectControl, description="direct control: u = a_h")
NATURAL_GRADIENT = ControllerPlugin(
    NaturalGradient,
    description="natural-gradient shared control (Algorithm 1): u along F^-1 a_h",
    tables=("fisher", "natural_gradient", "beliefs"),
    predicts_goal=True,
)
LINEAR_BLENDING = ControllerPlugin(
    LinearBlending,
    description="linear blending (Dragan & Srinivasa, timid): u = (1-alpha) a_h + alpha a_r",
    tables=("beliefs", "blending"),
    predicts_goal=True,
)
OBSTACLE_AVOIDANCE = ControllerPlugin(
    ObstacleAvoidance,
    description="obstacle avoidance: the velocity toward the pole attenuated near it",
    tables=("avoidance",),
)
_BUILTIN_ATTR = {
    "DC": "DIRECT_CONTROL",
    "NG": "NATURAL_GRADIENT",
    "LB": "LINEAR_BLENDING",
    "OA": "OBSTACLE_AVOIDANCE",
}

"""Protocol files: load, validate, hash.

A protocol is a TOML file (``protocols/ngsc_2020.toml`` is the paper's
study) holding everything a study needs: participants, methods,
environments, sets, the control rate, the trial timeout, practice trials,
the joystick mapping, the controllers' parameters and the seed the
schedule derives from. `load_protocol` validates every field (pydantic,
strict types: a string where a number belongs is an error, not a
conversion) and refuses a bad file with one line, ``path: field: problem``.

The hash is the SHA-256 of the validated protocol as canonical JSON (sorted
keys, every default filled in). Comments and layout do not change it; any
value does, including a changed default of the controllers' parameters in
`ngsc`. Each participant stores the hash it was scheduled under.

A protocol is read and validated once, by the command that was given it,
into a `ProtocolFile`: the validated tables, where the file came from, its
text and hash, and what the layers below need built from it (the
environments, the controllers' parameters, the task's rules, the simulated
population). Nothing below the CLI opens the file again.

The paper's protocol ships inside the package (`DEFAULT_PROTOCOL`, the
repository's ``protocols/`` folder installed as ``study/protocols``), so
an installed wheel finds it from any directory.

Example::

    from study.config.protocol import DEFAULT_PROTOCOL, load_protocol
    pf = load_protocol(DEFAULT_PROTOCOL)
    pf.protocol.design.methods, pf.short_hash, pf.task_rules

**Bounds.** Every number a protocol holds has a range that makes physical
sense, stated in its field's schema (``minimum``/``maximum`` in
``Protocol.model_json_schema()``, a `Bound` in the code) and in the error
that refuses it: ``protocol.toml: controllers.fisher.augment_gain: must be
in [0, 50], got 1e+308``. The controllers' tables are built from `ngsc`'s
dataclasses; their ranges are `CONTROLLER_BOUNDS` (ngsc's own checks run
too); those of the joystick and the camera, whose models live elsewhere,
are `EXTRA_BOUNDS`, checked on the validated protocol. No value anywhere
may be ``inf`` or ``nan`` (TOML can write both; the database and JSON
cannot hold them). Labels, the title and the joystick's device name are
printable single lines of bounded length: no control, format or escape
characters, no line breaks. The file itself must be a regular file of at
most `MAX_PROTOCOL_BYTES` (a FIFO or ``/dev/zero`` is refused before it is
read), UTF-8 (a leading byte-order mark is accepted and dropped), nested at
most `MAX_NESTING` levels deep.

**Changes in the middle of a study.** A participant runs under the protocol
it was scheduled under. A different file is refused, and with
``study run --accept-protocol-change`` it is accepted only if every
difference is in `CHANGEABLE_FIELDS` (`check_protocol_change` lists the
others; a refusal names each one with its old and new value):

- may change: ``version`` and ``title`` (bookkeeping);
  ``timing.trial_timeout_s`` (when a trial gives up; each attempt stores
  the timeout it ran with, ``trials.timeout_s``); the joystick's
  hardware description, ``joystick.device_name``, the axis numbers and
  their inversion (``joystick.vx``/``vy``/``wz``) and the button numbers
  (``joystick.grasp_button``/``pause_button``): a replacement stick that
  numbers its axes differently drives the gripper the same way.
- may not change: everything else, because the planned trials or the
  stored data mean something only under it: ``name`` and ``seed`` (the
  schedule derives from them), ``design`` (participants, methods,
  environments, sets: the schedule was planned from it), ``labels`` (what
  each participant saw is stored per trial), ``practice`` (planned too),
  ``timing.control_rate_hz``, the joystick's dead zone and speed scaling
  (what a deflection of the stick means), ``controllers`` (every setting:
  a changed controller is another condition, a new arm of the study, which
  is a new study database), ``task`` (when a grasp or a placement counts),
  ``display`` (what participants see), the inline ``environments`` and the
  geometry of every environment the schedule uses (`ngsc`'s built-in ones
  included), and ``simulation`` (the population simulated participants
  are drawn from).
"""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
import math
import os
import re
import stat
import tomllib
import typing
import unicodedata
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, TypeAlias

from pydantic import (
    ConfigDict,
    Field,
    GetCoreSchemaHandler,
    GetJsonSchemaHandler,
    ValidationError,
    create_model,
    model_validator,
)
from pydantic import field_validator as _field_validator
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import CoreSchema, core_schema

import ngsc
from ngsc.geometry import TABLE_WORKSPACE, Cylinder, Environment, Pose, environment_spec
from ngsc.task import TaskRules
from study.config.questionnaires import Questionnaires
from study.devices.mapping import JoystickMapping
from study.errors import ParticipantConfigError, ProtocolError
from study.participants.traits import PopulationSpec
from study.sim.camera import Camera
from study.strict import StrictModel

#: The paper's protocol: ``protocols/ngsc_2020.toml``, package data of `study`
#: (an absolute path, so commands find it from any working directory).
DEFAULT_PROTOCOL = Path(str(resources.files("study.protocols").joinpath("ngsc_2020.toml")))

_NAME = r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$"

#: the largest protocol file read (the paper's is about 10 kB)
MAX_PROTOCOL_BYTES = 1 << 20
#: the deepest nesting of tables and arrays a protocol may have (the paper's: 4)
MAX_NESTING = 16


def _num(x: float) -> str:
    """A bound or a value as the messages write it: ``0.001``, ``1e+308``, ``2020``."""
    if isinstance(x, int) and not isinstance(x, bool):
        return str(x)
    return f"{x:.6g}"


@dataclass(frozen=True)
class Bound:
    """The range of a numeric protocol field: pydantic metadata, ``Annotated[float, Bound(...)]``.

    The field's JSON schema gets ``minimum``/``maximum`` (or the exclusive
    forms) and the range in its description; a value outside it, or one
    that is not finite, is refused with ``must be in [lo, hi] unit, got x``
    and the reason when one is given.
    """

    lo: float
    hi: float
    unit: str = ""
    lo_open: bool = False
    hi_open: bool = False
    #: why the range is what it is, said in the error
    why: str = ""

    def text(self) -> str:
        """``[0.001, 0.1] m``, ``(0, 3600] s``."""
        left = "(" if self.lo_open else "["
        right = ")" if self.hi_open else "]"
        unit = f" {self.unit}" if self.unit else ""
        return f"{left}{_num(self.lo)}, {_num(self.hi)}{right}{unit}"

    def contains(self, value: object) -> bool:
        if isinstance(value, bool) or not isinstance(value, int | float):
            return False
        if not math.isfinite(value):
            return False
        above = value > self.lo if self.lo_open else value >= self.lo
        below = value < self.hi if self.hi_open else value <= self.hi
        return above and below

    def problem(self, value: object) -> str | None:
        """Why ``value`` is refused, or None."""
        if self.contains(value):
            return None
        why = f" ({self.why})" if self.why else ""
        return f"must be in {self.text()}{why}, got {_shorten(value)}"

    def _validate(self, value: Any) -> Any:
        problem = self.problem(value)
        if problem is not None:
            raise ValueError(problem)
        return value

    def __get_pydantic_core_schema__(
        self, source: Any, handler: GetCoreSchemaHandler
    ) -> CoreSchema:
        return core_schema.no_info_after_validator_function(self._validate, handler(source))

    def __get_pydantic_json_schema__(
        self, schema: CoreSchema, handler: GetJsonSchemaHandler
    ) -> JsonSchemaValue:
        js = handler(schema)
        js["exclusiveMinimum" if self.lo_open else "minimum"] = self.lo
        js["exclusiveMaximum" if self.hi_open else "maximum"] = self.hi
        js["description"] = " ".join(filter(None, [js.get("description"), f"in {self.text()}"]))
        return js


def line_problem(text: str, max_length: int, *, min_length: int = 0) -> str | None:
    """Why ``text`` is not a printable single line of ``min_length`` to ``max_length`` characters.

    Refused: line breaks, control characters (escape codes), format
    characters (zero-width, bidirectional overrides), unassigned or
    private-use code points, and spaces at either end.
    """
    if not min_length <= len(text) <= max_length:
        return f"must be {min_length} to {max_length} characters, got {len(text)}"
    for i, ch in enumerate(text):
        category = unicodedata.category(ch)
        if category[0] == "C" or category in ("Zl", "Zp"):
            return (
                f"must be one printable line: character {i + 1} is {_char_name(ch)},"
                f" got {_shorten(text)}"
            )
    if text != text.strip():
        return f"must not begin or end with a space, got {_shorten(text)}"
    return None


def _char_name(ch: str) -> str:
    names = {"\n": "a line break", "\r": "a carriage return", "\t": "a tab", "\x1b": "an escape"}
    return names.get(ch) or f"U+{ord(ch):04X} ({unicodedata.name(ch, 'a control character')})"


@dataclass(frozen=True)
class Line:
    """A printable single line of bounded length: metadata, ``Annotated[str, Line(64)]``."""

    max_length: int
    min_length: int = 0

    def _validate(self, value: str) -> str:
        problem = line_problem(value, self.max_length, min_length=self.min_length)
        if problem is not None:
            raise ValueError(problem)
        return value

    def __get_pydantic_core_schema__(
        self, source: Any, handler: GetCoreSchemaHandler
    ) -> CoreSchema:
        return core_schema.no_info_after_validator_function(self._validate, handler(source))

    def __get_pydantic_json_schema__(
        self, schema: CoreSchema, handler: GetJsonSchemaHandler
    ) -> JsonSchemaValue:
        js = handler(schema)
        js.update(minLength=self.min_length, maxLength=self.max_length)
        js["description"] = " ".join(
            filter(None, [js.get("description"), "one printable line, no control characters"])
        )
        return js


_WS = TABLE_WORKSPACE
#: a position on the table (the study's workspace, `ngsc.geometry.TABLE_WORKSPACE`)
_TABLE_X = Bound(_WS.x_min_m, _WS.x_max_m, "m", why="the table's workspace")
_TABLE_Y = Bound(_WS.y_min_m, _WS.y_max_m, "m", why="the table's workspace")


def _unique(values: list[str], what: str) -> list[str]:
    seen: set[str] = set()
    for v in values:
        if v in seen:
            raise ValueError(f"duplicate {what} {v!r}")
        seen.add(v)
    return values


class Design(StrictModel):
    """Who does what: participants, methods, environments, sets."""

    participants: Annotated[int, Bound(1, 999, why="participant codes have 2-3 digits")]
    methods: Annotated[list[str], Field(min_length=2)]
    environments: Annotated[list[str], Field(min_length=1)]
    sets: Annotated[int, Bound(1, 20)]

    @_field_validator("methods")
    @classmethod
    def _known_methods(cls, methods: list[str]) -> list[str]:
        # the built-in methods and every installed plugin's (`ngsc.registry`)
        known = ngsc.method_registry()
        for m in methods:
            try:
                known.get(m)
            except ngsc.UnknownControllerError as e:
                raise ValueError(str(e)) from None
        return _unique(methods, "method")

    @_field_validator("environments")
    @classmethod
    def _unique_environments(cls, environments: list[str]) -> list[str]:
        return _unique(environments, "environment")

    @property
    def episodes_per_set(self) -> int:
        return len(self.methods) * len(self.environments)


class Timing(StrictModel):
    """Control rate and the per-trial timeout (a trial that times out is a failure, still data)."""

    control_rate_hz: Annotated[float, Bound(1, 1000, "Hz")]
    trial_timeout_s: Annotated[float, Bound(1, 3600, "s")]


class Practice(StrictModel):
    """Practice trials before the first set: not analysed (``trials.practice``)."""

    trials_per_method: Annotated[int, Bound(0, 10)]
    #: environments cycled through by the practice trials
    environments: list[str] = Field(default_factory=list)

    @_field_validator("environments")
    @classmethod
    def _unique_environments(cls, environments: list[str]) -> list[str]:
        return _unique(environments, "practice environment")


class Task(StrictModel):
    """The ``[task]`` table: the task's rules (`ngsc.task`); a missing table takes their defaults.

    The paper attaches the object "when grasping is initiated" and states
    no alignment rule, so by default the gripper's yaw is not checked;
    ``grasp_yaw_tolerance_rad`` requires it to be within that angle of the
    approach direction (either finger pair). The timeout is
    ``timing.trial_timeout_s``; `ProtocolFile.task_rules` joins the two.
    """

    grasp_radius_m: Annotated[float, Bound(0.001, 0.1, "m")] = TaskRules.grasp_radius_m
    place_radius_m: Annotated[float, Bound(0.001, 0.1, "m")] = TaskRules.place_radius_m
    grasp_yaw_tolerance_rad: Annotated[float, Bound(0.01, math.pi / 2, "rad")] | None = None


class CylinderSpec(StrictModel):
    """A cylinder standing on the table: its centre on the workspace, radius and height."""

    x_m: Annotated[float, _TABLE_X]
    y_m: Annotated[float, _TABLE_Y]
    radius_m: Annotated[float, Bound(0.005, 0.1, "m")]
    height_m: Annotated[float, Bound(0.001, 0.5, "m")] = 0.1


class PoseSpec(StrictModel):
    x_m: Annotated[float, _TABLE_X]
    y_m: Annotated[float, _TABLE_Y]
    yaw_rad: Annotated[float, Bound(-2 * math.pi, 2 * math.pi, "rad")]


class EnvironmentSpec(StrictModel):
    """An inline environment, checked by constructing `ngsc.geometry.Environment`."""

    name: Annotated[str, Field(pattern=_NAME)]
    objects: Annotated[list[CylinderSpec], Field(min_length=1, max_length=8)]
    target_index: Annotated[int, Bound(0, 7, why="an index into objects")]
    obstacle: CylinderSpec
    place: CylinderSpec
    start: PoseSpec

    @model_validator(mode="after")
    def _valid_geometry(self) -> EnvironmentSpec:
        self.build()
        return self

    def build(self) -> Environment:
        def cyl(c: CylinderSpec) -> Cylinder:
            return Cylinder(c.x_m, c.y_m, c.radius_m, c.height_m)

        try:
            return Environment(
                self.name,
                tuple(cyl(o) for o in self.objects),
                self.target_index,
                cyl(self.obstacle),
                cyl(self.place),
                Pose(self.start.x_m, self.start.y_m, self.start.yaw_rad),
            )
        except ngsc.Error as e:
            raise ValueError(str(e)) from None


#: The protocol's range of every numeric field of the controllers' tables, by `ngsc` dataclass.
#: ngsc's ``__post_init__`` checks what makes a value computable; these say what makes
#: it sensible for this task (a 0.5 m table, objects of 2 cm, a 30 Hz loop).
CONTROLLER_BOUNDS: dict[type[Any], dict[str, Bound]] = {
    ngsc.FisherParams: {
        "n_samples": Bound(
            3,
            256,
            why="3 for a planar fit; at 256 an NG step takes about 8 ms of a 30 Hz loop's 33",
        ),
        "sample_std_m": Bound(0.001, 0.1, "m"),
        "bandwidth_m": Bound(0.001, 0.1, "m"),
        "fd_step_m": Bound(0.0001, 0.05, "m"),
        "eigen_floor_per_m": Bound(
            0.1, 100, "1/m", why="assistance reaching from 1 cm to 10 m (r = 1 / floor)"
        ),
        "ring_points": Bound(3, 64),
        "augment_margin_m": Bound(0.001, 0.25, "m"),
        "augment_gain": Bound(0, 50),
        "augment_power": Bound(1, 10),
        "augment_weight": Bound(0, 100),
        "ridge": Bound(0, 0.001, why="numerical safety only"),
    },
    ngsc.BeliefParams: {
        "distance_power": Bound(0.1, 20),
        "min_distance_m": Bound(0.0001, 0.1, "m"),
        "rationality_per_m": Bound(0.01, 1000, "1/m"),
    },
    ngsc.BlendingParams: {
        "confidence_threshold": Bound(0, 1, hi_open=True),
        "alpha_max": Bound(0, 1),
        "yaw_saturation_rad": Bound(0.01, math.pi, "rad"),
    },
    ngsc.AvoidanceParams: {
        "margin_m": Bound(0.001, 0.25, "m"),
        "max_attenuation": Bound(0, 1),
    },
    ngsc.NaturalGradientParams: {},
}


def _params_model(cls: type[Any]) -> type[StrictModel]:
    """A strict pydantic model, ``<cls>Spec``, with the fields of the frozen dataclass ``cls``.

    Each numeric field takes its `Bound` from `CONTROLLER_BOUNDS` (one
    missing there is an error at import: a new ngsc setting gets a range
    before a protocol can set it). Its validator builds ``cls`` too, so the
    ranges `ngsc` checks in ``__post_init__`` are checked here, with ngsc's
    message.
    """
    hints = typing.get_type_hints(cls)
    bounds = CONTROLLER_BOUNDS[cls]
    fields: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        hint = hints[f.name]
        if hint in (int, float):
            if f.name not in bounds:
                raise TypeError(f"{cls.__name__}.{f.name} has no range in CONTROLLER_BOUNDS")
            hint = Annotated[hint, bounds[f.name]]
        fields[f.name] = (hint, f.default)
    unused = set(bounds) - set(fields)
    if unused:
        raise TypeError(f"CONTROLLER_BOUNDS names no field of {cls.__name__}: {sorted(unused)}")

    def check(self: StrictModel) -> StrictModel:
        try:
            cls(**self.model_dump())
        except ngsc.Error as e:
            raise ValueError(str(e)) from None
        return self

    validators: dict[str, Any] = {"check_ranges": model_validator(mode="after")(check)}
    model: type[StrictModel] = create_model(
        f"{cls.__name__}Spec", __base__=StrictModel, __validators__=validators, **fields
    )
    return model


if TYPE_CHECKING:  # made at run time from ngsc's dataclasses; a StrictModel to a type checker
    FisherParamsSpec: TypeAlias = StrictModel
    NaturalGradientParamsSpec: TypeAlias = StrictModel
    BeliefParamsSpec: TypeAlias = StrictModel
    BlendingParamsSpec: TypeAlias = StrictModel
    AvoidanceParamsSpec: TypeAlias = StrictModel
else:
    FisherParamsSpec = _params_model(ngsc.FisherParams)
    NaturalGradientParamsSpec = _params_model(ngsc.NaturalGradientParams)
    BeliefParamsSpec = _params_model(ngsc.BeliefParams)
    BlendingParamsSpec = _params_model(ngsc.BlendingParams)
    AvoidanceParamsSpec = _params_model(ngsc.AvoidanceParams)


def _plugin_tables(values: Any) -> Any:
    """``[controllers]`` with each plugin method's table validated by the plugin's own model.

    A key that is neither a built-in field nor the table of an installed
    plugin is refused, naming the tables there are; a plugin's table is
    replaced by its validated values (defaults filled in), so the hash covers
    what the controller will run with.
    """
    if not isinstance(values, Mapping):
        return values
    builtin = set(Controllers.model_fields)
    tables = ngsc.method_registry().by_table()
    out: dict[str, Any] = {}
    for key, value in values.items():
        if key in builtin:
            out[key] = value
            continue
        plugin = tables.get(key)
        if plugin is None:
            choices = sorted(builtin | set(tables))
            raise ValueError(
                f"unknown table [controllers.{_key(str(key))}]: neither a built-in table nor an"
                f" installed method's; known: {', '.join(choices)}"
            )
        model = plugin.plugin.params
        assert model is not None  # by_table lists plugins with parameters only
        whose = f"(method {plugin.name}, from {plugin.origin})"
        if not isinstance(value, Mapping):
            raise ValueError(f"[controllers.{key}] must be a table {whose}")
        unknown = sorted(set(value) - set(model.model_fields))
        if unknown:
            raise ValueError(
                f"[controllers.{key}]: unknown key {', '.join(map(_key, map(str, unknown)))};"
                f" known: {', '.join(model.model_fields)} {whose}"
            )
        try:
            validated = model.model_validate(dict(value))
        except ValidationError as e:
            first = e.errors()[0]
            where = ".".join(str(part) for part in first["loc"])
            more = f"; {e.error_count() - 1} more" if e.error_count() > 1 else ""
            raise ValueError(
                f"[controllers.{key}] {where}: {first['msg']} {whose}{more}".replace("] :", "]:")
            ) from None
        except Exception as e:  # a plugin's own validator may raise anything
            raise ValueError(f"[controllers.{key}]: {' '.join(str(e).split())} {whose}") from None
        out[key] = validated.model_dump(mode="json")
    return out


class Controllers(StrictModel):
    """The controllers' parameters; a missing table takes `ngsc`'s defaults (hashed too).

    Beside the built-in tables, ``[controllers.<table>]`` holds the
    parameters of an installed plugin method (`ngsc.registry`), validated by
    the plugin's own model; a scheduled plugin method's missing table takes
    that model's defaults, hashed too.
    """

    model_config = ConfigDict(extra="allow", strict=True, frozen=True)

    #: "network": the trained policy shipped with ngsc (the paper's setup);
    #: "analytic": `ngsc.AnalyticExpert`
    robot_policy: Literal["network", "analytic"] = "network"
    fisher: FisherParamsSpec = FisherParamsSpec()
    natural_gradient: NaturalGradientParamsSpec = NaturalGradientParamsSpec()
    beliefs: BeliefParamsSpec = BeliefParamsSpec()
    blending: BlendingParamsSpec = BlendingParamsSpec()
    avoidance: AvoidanceParamsSpec = AvoidanceParamsSpec()

    @model_validator(mode="before")
    @classmethod
    def _validate_plugin_tables(cls, values: Any) -> Any:
        return _plugin_tables(values)

    def plugin_tables(self) -> dict[str, dict[str, Any]]:
        """The plugin methods' tables (validated values), by table name."""
        return dict(self.__pydantic_extra__ or {})

    def params(self) -> ngsc.ControllerParams:
        """The `ngsc.ControllerParams` these values describe."""
        tables = ngsc.method_registry().by_table()
        plugins: dict[str, Any] = {}
        for table, values in self.plugin_tables().items():
            plugin = tables[table]
            assert plugin.plugin.params is not None
            plugins[plugin.name] = plugin.plugin.params.model_validate(values)
        return ngsc.ControllerParams(
            fisher=ngsc.FisherParams(**self.fisher.model_dump()),
            natural_gradient=ngsc.NaturalGradientParams(**self.natural_gradient.model_dump()),
            beliefs=ngsc.BeliefParams(**self.beliefs.model_dump()),
            blending=ngsc.BlendingParams(**self.blending.model_dump()),
            avoidance=ngsc.AvoidanceParams(**self.avoidance.model_dump()),
            plugins=plugins,
        )


class Simulation(StrictModel):
    """Simulated participants for ``study dry-run``: the population their traits come from.

    ``population`` holds one table per trait of `study.participants.traits.ParticipantTraits`
    (``{mean, sd, min, max, distribution}``; a table may give only some keys,
    a missing trait keeps `study.participants.traits.PopulationSpec`'s default).
    Each simulated participant's traits are drawn from it with a seed derived
    from the protocol's seed and the participant's code.
    """

    population: dict[str, dict[str, float | str]] = Field(default_factory=dict)

    @_field_validator("population")
    @classmethod
    def _valid_population(
        cls, population: dict[str, dict[str, float | str]]
    ) -> dict[str, dict[str, float | str]]:
        try:
            PopulationSpec.from_mapping(population)
        except ParticipantConfigError as e:
            raise ValueError(str(e)) from None
        return population

    def population_spec(self) -> PopulationSpec:
        """The `study.participants.traits.PopulationSpec` this table describes."""
        try:
            return PopulationSpec.from_mapping(self.population)
        except ParticipantConfigError as e:
            raise ValueError(str(e)) from None


def _scheduled_plugin_tables(values: Any) -> Any:
    """The raw protocol with an empty table for each scheduled plugin method that has none.

    The table then takes the plugin's defaults, which the hash covers, as a
    missing built-in table takes `ngsc`'s.
    """
    if not isinstance(values, Mapping):
        return values
    design, controllers = values.get("design"), values.get("controllers")
    if not isinstance(design, Mapping) or not isinstance(controllers, Mapping):
        return values
    methods = design.get("methods")
    if not isinstance(methods, list):
        return values
    plugins = ngsc.method_registry().plugins
    missing: dict[str, dict[str, Any]] = {}
    for method in methods:
        plugin = plugins.get(method) if isinstance(method, str) else None
        if plugin is not None and plugin.table is not None and plugin.table not in controllers:
            missing[plugin.table] = {}
    if not missing:
        return values
    return {**values, "controllers": {**controllers, **missing}}


class Protocol(StrictModel):
    """A whole protocol file."""

    @model_validator(mode="before")
    @classmethod
    def _fill_plugin_tables(cls, values: Any) -> Any:
        return _scheduled_plugin_tables(values)

    name: Annotated[str, Field(pattern=_NAME)]
    version: Annotated[str, Field(pattern=r"^\d{1,6}\.\d{1,6}(\.\d{1,6})?$")]
    #: the study's title (never shown to participants)
    title: Annotated[str, Line(200)] = ""
    seed: Annotated[int, Bound(0, 2**63 - 1)]
    design: Design
    #: what the participant sees for each method (one printable line); must not reveal it
    labels: dict[str, Annotated[str, Line(64, min_length=1)]]
    timing: Timing
    practice: Practice
    joystick: JoystickMapping
    controllers: Controllers
    task: Task = Field(default_factory=Task)
    display: Camera = Field(default_factory=Camera)
    #: environments defined in the file, beside `ngsc.STUDY_ENVIRONMENTS`
    environments: list[EnvironmentSpec] = Field(default_factory=list)
    #: the simulated participants' population (dry-runs only)
    simulation: Simulation = Field(default_factory=Simulation)
    #: what participants are asked, and when (`study.config.questionnaires`); None: nothing
    questionnaires: Questionnaires | None = None

    def environment(self, name: str) -> Environment:
        """The `ngsc` environment called ``name``: inline first, then the study's."""
        for spec in self.environments:
            if spec.name == name:
                return spec.build()
        return ngsc.STUDY_ENVIRONMENTS[name]

    def environment_names(self) -> list[str]:
        """Every environment the schedule uses: the design's, then the practice ones."""
        names = list(self.design.environments)
        names += [n for n in self.practice.environments if n not in names]
        return names

    def label(self, method: str) -> str:
        return self.labels[method]


#: Ranges the protocol sets on fields of models that live elsewhere (the joystick's mapping,
#: `study.devices.mapping`; the camera, `study.sim.camera`), by the field's path in the file
#: (a list's every element): checked on the validated protocol, beside the models' own.
EXTRA_BOUNDS: dict[str, Bound] = {
    "joystick.max_speed_m_s": Bound(0.005, 1, "m/s"),
    "joystick.max_yaw_rate_rad_s": Bound(0.01, 10, "rad/s"),
    "display.camera_distance_m": Bound(
        0.05, 5, "m", why="the window's near plane is 0.01 m; the table is 0.5 m across"
    ),
    "display.camera_target_world_m": Bound(-2, 2, "m", why="around the robot's base"),
}
#: the longest ``joystick.device_name`` (the stored ``trials.device`` holds 128 characters)
DEVICE_NAME_MAX = 100


def _at(tables: Mapping[str, Any], path: str) -> Any:
    value: Any = tables
    for key in path.split("."):
        value = value[key]
    return value


def _bound_problems(p: Protocol) -> list[tuple[str, str]]:
    tables = p.model_dump(mode="python", by_alias=True)
    problems: list[tuple[str, str]] = []
    for path, bound in EXTRA_BOUNDS.items():
        value = _at(tables, path)
        items = list(enumerate(value)) if isinstance(value, list) else [(None, value)]
        for i, v in items:
            problem = bound.problem(v)
            if problem is not None:
                problems.append((path if i is None else f"{path}[{i}]", problem))
    problem = line_problem(p.joystick.device_name, DEVICE_NAME_MAX)
    if problem is not None:
        problems.append(("joystick.device_name", problem))
    return problems


def _cross_field_problems(p: Protocol) -> list[tuple[str, str]]:
    """Problems that need more than one field, as (field path, message)."""
    problems: list[tuple[str, str]] = _bound_problems(p)
    inline = [e.name for e in p.environments]
    for i, name in enumerate(inline):
        if name in ngsc.STUDY_ENVIRONMENTS:
            problems.append(
                (f"environments[{i}].name", f"{name!r} is a built-in study environment; rename it")
            )
        elif name in inline[:i]:
            problems.append((f"environments[{i}].name", f"duplicate environment {name!r}"))
    known = set(inline) | set(ngsc.STUDY_ENVIRONMENTS)
    choices = ", ".join(sorted(known))
    for i, name in enumerate(p.design.environments):
        if name not in known:
            problems.append(
                (f"design.environments[{i}]", f"unknown environment {name!r}; known: {choices}")
            )
    for i, name in enumerate(p.practice.environments):
        if name not in known:
            problems.append(
                (f"practice.environments[{i}]", f"unknown environment {name!r}; known: {choices}")
            )
    if p.practice.trials_per_method > 0 and not p.practice.environments:
        problems.append(("practice.environments", "practice trials need at least one environment"))
    methods = p.design.methods
    missing = [m for m in methods if m not in p.labels]
    extra = [m for m in p.labels if m not in methods]
    if missing:
        problems.append(("labels", f"no label for method {', '.join(missing)}"))
    if extra:
        problems.append(
            ("labels", f"label for a method not in design.methods: {', '.join(map(_key, extra))}")
        )
    seen: dict[str, str] = {}
    for method, label in p.labels.items():
        if label in seen:
            problems.append(
                (f"labels.{_key(method)}", f"label {label!r} is also the label of {seen[label]}")
            )
        seen[label] = method
        for code in ngsc.method_names():
            if re.search(rf"\b{code}\b", label, flags=re.IGNORECASE):
                problems.append(
                    (f"labels.{_key(method)}", f"label {label!r} reveals a method name ({code})")
                )
    if p.questionnaires is not None:
        for i, ask in enumerate(p.questionnaires.ask):
            listed = ask.sets if isinstance(ask.sets, list) else []
            beyond = [s for s in listed if s > p.design.sets]
            if beyond:
                problems.append(
                    (
                        f"questionnaires.ask[{i}].sets",
                        f"set {beyond[0]} is beyond design.sets = {p.design.sets}",
                    )
                )
    if p.timing.trial_timeout_s * p.timing.control_rate_hz < 1:
        problems.append(("timing.trial_timeout_s", "a trial must last at least one control step"))
    return problems


@dataclass(frozen=True)
class ProtocolFile:
    """A validated protocol, where it came from, its hash, and what is built from it.

    Made by `load_protocol` or `parse_protocol_text`, once; the layers
    below receive it and read these fields instead of the file.
    """

    protocol: Protocol
    #: the file's absolute path (what a study records and resumes from)
    source_path: str
    toml_text: str
    canonical_json: str
    hash: str
    #: every environment the schedule uses, by name
    environments: Mapping[str, Environment]
    controller_params: ngsc.ControllerParams
    #: the ``[task]`` table with the timeout: the rules every trial runs by
    task_rules: TaskRules
    #: the simulated participants' population
    population: PopulationSpec

    @property
    def short_hash(self) -> str:
        return self.hash[:12]

    @classmethod
    def from_protocol(cls, protocol: Protocol, source_path: str, toml_text: str) -> ProtocolFile:
        """The `ProtocolFile` of an already validated ``protocol``."""
        canonical = canonical_json(protocol)
        task = protocol.task
        return cls(
            protocol=protocol,
            source_path=source_path,
            toml_text=toml_text,
            canonical_json=canonical,
            hash=hashlib.sha256(canonical.encode("utf-8")).hexdigest(),
            environments={
                name: protocol.environment(name) for name in protocol.environment_names()
            },
            controller_params=protocol.controllers.params(),
            task_rules=TaskRules(
                grasp_radius_m=task.grasp_radius_m,
                place_radius_m=task.place_radius_m,
                timeout_s=protocol.timing.trial_timeout_s,
                grasp_yaw_tolerance_rad=task.grasp_yaw_tolerance_rad,
            ),
            population=protocol.simulation.population_spec(),
        )


# --- changes in the middle of a study (module docstring) ----------------------------------

#: The fields that may differ from the protocol a participant was scheduled under (paths as the
#: file writes them; a table's path covers its keys). Everything else may not: see the module
#: docstring for why each may or may not.
CHANGEABLE_FIELDS: tuple[str, ...] = (
    "version",
    "title",
    "timing.trial_timeout_s",
    "joystick.device_name",
    "joystick.vx",
    "joystick.vy",
    "joystick.wz",
    "joystick.grasp_button",
    "joystick.pause_button",
)


def is_changeable(path: str) -> bool:
    """Whether ``path`` (``timing.trial_timeout_s``, ``joystick.vx.axis``) may change mid-study."""
    return any(
        path == allowed or path.startswith((f"{allowed}.", f"{allowed}["))
        for allowed in CHANGEABLE_FIELDS
    )


_ABSENT = object()


def _show(value: Any) -> str:
    return "(absent)" if value is _ABSENT else _shorten(value)


def differences(old: Any, new: Any, path: str = "") -> list[tuple[str, Any, Any]]:
    """Every place two JSON-like values differ, as (field path, old, new), in ``old``'s key order.

    Tables are compared key by key, arrays of the same length element by
    element; an array whose length changed, a value of another type or a
    key only one side has is one difference at its own path (a missing
    side is `_ABSENT`, shown ``(absent)``).
    """
    if isinstance(old, Mapping) and isinstance(new, Mapping):
        out: list[tuple[str, Any, Any]] = []
        keys = list(old) + [k for k in new if k not in old]
        for key in keys:
            sub = f"{path}.{key}" if path else str(key)
            out += differences(old.get(key, _ABSENT), new.get(key, _ABSENT), sub)
        return out
    if (
        isinstance(old, Sequence)
        and isinstance(new, Sequence)
        and not isinstance(old, str)
        and not isinstance(new, str)
        and len(old) == len(new)
    ):
        out = []
        for i, (a, b) in enumerate(zip(old, new, strict=True)):
            out += differences(a, b, f"{path}[{i}]")
        return out
    if type(old) is type(new) and old == new:
        return []
    return [(path, old, new)]


def describe_difference(path: str, old: Any, new: Any) -> str:
    """``design.sets: 3 -> 1``."""
    return f"{path}: {_show(old)} -> {_show(new)}"


def protocol_changes(
    old_tables: Mapping[str, Any],
    new_tables: Mapping[str, Any],
    old_environments: Mapping[str, Mapping[str, Any]] | None = None,
    new_environments: Mapping[str, Mapping[str, Any]] | None = None,
) -> tuple[list[str], list[str]]:
    """(disallowed, allowed) differences between two protocols, each ``path: old -> new``.

    ``*_tables`` are validated protocols as JSON values (`canonical_json`
    parsed, so a stored protocol compares as it was hashed). ``*_environments``
    (optional) are the geometry of the environments each one uses, by name
    (`ngsc.geometry.environment_spec`): one that is not defined inline in either
    protocol (`ngsc`'s built-in ones, which the hash does not cover) and
    differs is a disallowed change ``environment E1: obstacle.x_m: ...``.
    """
    disallowed: list[str] = []
    allowed: list[str] = []
    for path, a, b in differences(old_tables, new_tables):
        (allowed if is_changeable(path) else disallowed).append(describe_difference(path, a, b))
    if old_environments is not None and new_environments is not None:
        inline = {
            e["name"]
            for tables in (old_tables, new_tables)
            for e in tables.get("environments", [])
            if isinstance(e, Mapping)
        }
        for name in old_environments:
            if name in inline or name not in new_environments:
                continue  # compared as the protocol's tables, or a change of the design
            for path, a, b in differences(old_environments[name], new_environments[name]):
                disallowed.append(f"environment {name}: {describe_difference(path, a, b)}")
    return disallowed, allowed


def _tables(pf: ProtocolFile) -> dict[str, Any]:
    tables: dict[str, Any] = json.loads(pf.canonical_json)
    return tables


def check_protocol_change(old: ProtocolFile, new: ProtocolFile) -> list[str]:
    """The differences from ``old`` to ``new`` that may not happen mid-study; empty if none.

    Each is ``field: old -> new`` (``design.sets: 3 -> 1``,
    ``labels.NG: 'Mode B' -> 'Mode X'``, ``environments[0].obstacle.x_m:
    0.3 -> 0.32``); the fields that may change are `CHANGEABLE_FIELDS`.
    The geometry of `ngsc`'s built-in environments is compared too.
    """
    disallowed, _ = protocol_changes(
        _tables(old),
        _tables(new),
        {n: environment_spec(e) for n, e in old.environments.items()},
        {n: environment_spec(e) for n, e in new.environments.items()},
    )
    return disallowed


def allowed_protocol_changes(old: ProtocolFile, new: ProtocolFile) -> list[str]:
    """The differences from ``old`` to ``new`` that may happen mid-study (`CHANGEABLE_FIELDS`)."""
    return protocol_changes(_tables(old), _tables(new))[1]


def canonical_json(protocol: Protocol) -> str:
    """The protocol as JSON with sorted keys and no whitespace: what the hash covers.

    A protocol without ``[questionnaires]`` leaves the key out, so that it
    keeps the hash it had before questionnaires existed.
    """
    # by_alias: the camera's keys as the file writes them (`study.sim.camera`)
    tables = protocol.model_dump(mode="json", by_alias=True)
    if tables.get("questionnaires") is None:
        tables.pop("questionnaires", None)
    return json.dumps(
        tables,
        sort_keys=True,
        separators=(",", ":"),
        allow_nan=False,
    )


_PLAIN_KEY = re.compile(r"[A-Za-z0-9_\-]{1,64}")


def _key(part: str) -> str:
    """A key as a message shows it: plain keys as they are, any other quoted (no escape codes)."""
    return part if _PLAIN_KEY.fullmatch(part) else _shorten(part)


def _loc(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + _key(str(part))
    return out or "(top level)"


def _shorten(value: Any) -> str:
    s = repr(value)
    return s if len(s) <= 60 else s[:57] + "..."


def _describe(error: Mapping[str, Any]) -> str:
    kind = error["type"]
    msg = str(error["msg"])
    if kind == "missing":
        return "required field is missing"
    if kind == "extra_forbidden":
        return "unknown field (check the spelling)"
    if kind == "value_error":
        return msg.removeprefix("Value error, ")
    if kind in ("model_type", "dict_type"):
        return f"expected a table, got {_shorten(error['input'])}"
    return f"{msg[0].lower()}{msg[1:]}, got {_shorten(error['input'])}"


def _one_line(s: str) -> str:
    return " ".join(s.split())


def _value_problem(data: Any) -> tuple[str, str] | None:
    """The first value nested too deeply or not finite in ``data``, as (field path, message).

    Walked without recursion, so a hostile document cannot exhaust the stack.
    """
    stack: list[tuple[tuple[int | str, ...], Any]] = [((), data)]
    while stack:
        loc, value = stack.pop()
        if isinstance(value, dict | list) and len(loc) >= MAX_NESTING:
            where = _loc(loc[:3]) + ("..." if len(loc) > 3 else "")
            return where, f"nested deeper than {MAX_NESTING} levels"
        if isinstance(value, dict):
            stack.extend(((*loc, k), v) for k, v in reversed(list(value.items())))
        elif isinstance(value, list):
            stack.extend(((*loc, i), v) for i, v in reversed(list(enumerate(value))))
        elif isinstance(value, float) and not math.isfinite(value):
            return _loc(loc), f"must be a finite number, got {value}"
    return None


def parse_protocol(data: dict[str, Any], source: str = "<protocol>") -> Protocol:
    """Validate ``data`` (a parsed TOML document); `ProtocolError` names the first bad field.

    Before the schema: nothing nested deeper than `MAX_NESTING`, no ``inf``
    or ``nan`` anywhere (`_value_problem`).
    """
    problem = _value_problem(data)
    if problem is not None:
        raise ProtocolError(_one_line(f"{source}: {problem[0]}: {problem[1]}"))
    try:
        protocol = Protocol.model_validate(data)
    except ValidationError as e:
        errors = e.errors()
        first = errors[0]
        more = len(errors) - 1
        tail = f" (and {more} more problem{'s' if more > 1 else ''})" if more else ""
        raise ProtocolError(
            _one_line(f"{source}: {_loc(first['loc'])}: {_describe(first)}{tail}")
        ) from None
    problems = _cross_field_problems(protocol)
    if problems:
        field, message = problems[0]
        more = len(problems) - 1
        tail = f" (and {more} more problem{'s' if more > 1 else ''})" if more else ""
        raise ProtocolError(_one_line(f"{source}: {field}: {message}{tail}"))
    return protocol


def load_protocol(path: str | os.PathLike[str]) -> ProtocolFile:
    """The validated protocol in the TOML file ``path``.

    Raises `ProtocolError` with one line ``path: field: problem`` for a
    missing, unreadable, malformed or invalid file.
    """
    p = Path(path)
    source = _one_line(str(p))
    raw = _read_regular_file(p, source)
    try:
        toml_text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ProtocolError(f"{source}: not UTF-8 text (byte {e.start})") from None
    # The absolute path is what the study records, so that resuming from
    # another working directory reads the same file again.
    return parse_protocol_text(toml_text, str(p.resolve()), source)


_FILE_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


def _read_regular_file(p: Path, source: str) -> bytes:
    """The bytes of the regular file ``p``, at most `MAX_PROTOCOL_BYTES`; else `ProtocolError`.

    Opened without blocking (a FIFO with no writer would hang a plain
    open) and checked on the open descriptor, so a FIFO, a device such as
    ``/dev/zero`` (a link to one too) or a directory is refused before a
    byte is read.
    """
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(p, flags)
    except FileNotFoundError:
        raise ProtocolError(f"{source}: file not found") from None
    except IsADirectoryError:
        raise ProtocolError(f"{source}: is a directory, not a protocol file") from None
    except OSError as e:
        if e.errno == errno.ENXIO:  # a socket, or a FIFO on some systems
            raise ProtocolError(f"{source}: not a regular file") from None
        raise ProtocolError(f"{source}: cannot read: {e.strerror}") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = next((name for test, name in _FILE_KINDS if test(mode)), "not a regular file")
            if kind == "a directory":
                raise ProtocolError(f"{source}: is a directory, not a protocol file")
            raise ProtocolError(f"{source}: is {kind}, not a regular protocol file")
        chunks: list[bytes] = []
        size = 0
        while size <= MAX_PROTOCOL_BYTES:
            chunk = os.read(fd, MAX_PROTOCOL_BYTES + 1 - size)
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    except OSError as e:
        raise ProtocolError(f"{source}: cannot read: {e.strerror}") from None
    finally:
        os.close(fd)
    if size > MAX_PROTOCOL_BYTES:
        raise ProtocolError(
            f"{source}: larger than {MAX_PROTOCOL_BYTES / 2**20:g} MiB; a protocol file is a few kB"
        )
    return b"".join(chunks)


def parse_protocol_text(
    toml_text: str, source_path: str, source: str | None = None
) -> ProtocolFile:
    """The validated protocol in ``toml_text``, recorded as coming from ``source_path``.

    ``source`` names the file in error messages (default ``source_path``).
    A leading byte-order mark is dropped (the text stored is without it).
    Raises `ProtocolError` with one line ``source: field: problem``.
    """
    where = _one_line(source_path if source is None else source)
    # A UTF-8 byte-order mark (some Windows editors write one) is not TOML; it is dropped.
    toml_text = toml_text.removeprefix("\ufeff")
    try:
        data = tomllib.loads(toml_text)
    except tomllib.TOMLDecodeError as e:
        raise ProtocolError(_one_line(f"{where}: TOML syntax: {e}")) from None
    except RecursionError:
        raise ProtocolError(
            f"{where}: TOML nested too deeply (a protocol nests at most {MAX_NESTING} levels)"
        ) from None
    return ProtocolFile.from_protocol(parse_protocol(data, where), source_path, toml_text)

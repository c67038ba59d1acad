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
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
import tomllib
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, TypeAlias

from pydantic import Field, ValidationError, create_model, model_validator
from pydantic import field_validator as _field_validator

import ngsc
from ngsc.geometry import Cylinder, Environment, Pose
from ngsc.task import TaskRules
from study.devices.mapping import JoystickMapping
from study.errors import ParticipantConfigError, ProtocolError
from study.participants.traits import PopulationSpec
from study.sim.camera import Camera
from study.strict import StrictModel

#: The paper's protocol: ``protocols/ngsc_2020.toml``, package data of `study`
#: (an absolute path, so commands find it from any working directory).
DEFAULT_PROTOCOL = Path(str(resources.files("study.protocols").joinpath("ngsc_2020.toml")))

_NAME = r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$"


def _unique(values: list[str], what: str) -> list[str]:
    seen: set[str] = set()
    for v in values:
        if v in seen:
            raise ValueError(f"duplicate {what} {v!r}")
        seen.add(v)
    return values


class Design(StrictModel):
    """Who does what: participants, methods, environments, sets."""

    participants: Annotated[int, Field(ge=1, le=999)]
    methods: Annotated[list[str], Field(min_length=2)]
    environments: Annotated[list[str], Field(min_length=1)]
    sets: Annotated[int, Field(ge=1, le=20)]

    @_field_validator("methods")
    @classmethod
    def _known_methods(cls, methods: list[str]) -> list[str]:
        for m in methods:
            if m not in ngsc.CONTROLLERS:
                raise ValueError(f"unknown method {m!r}; choose from {', '.join(ngsc.CONTROLLERS)}")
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

    control_rate_hz: Annotated[float, Field(gt=0, le=1000)]
    trial_timeout_s: Annotated[float, Field(gt=0, le=3600)]


class Practice(StrictModel):
    """Practice trials before the first set: not analysed (``trials.practice``)."""

    trials_per_method: Annotated[int, Field(ge=0, le=10)]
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

    grasp_radius_m: Annotated[float, Field(gt=0, le=0.1)] = TaskRules.grasp_radius_m
    place_radius_m: Annotated[float, Field(gt=0, le=0.1)] = TaskRules.place_radius_m
    grasp_yaw_tolerance_rad: Annotated[float, Field(gt=0, le=math.pi / 2)] | None = None


class CylinderSpec(StrictModel):
    x_m: float
    y_m: float
    radius_m: Annotated[float, Field(gt=0)]
    height_m: Annotated[float, Field(gt=0)] = 0.1


class PoseSpec(StrictModel):
    x_m: float
    y_m: float
    yaw_rad: float


class EnvironmentSpec(StrictModel):
    """An inline environment, checked by constructing `ngsc.geometry.Environment`."""

    name: Annotated[str, Field(pattern=_NAME)]
    objects: Annotated[list[CylinderSpec], Field(min_length=1)]
    target_index: Annotated[int, Field(ge=0)]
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


def _params_model(cls: type[Any]) -> type[StrictModel]:
    """A strict pydantic model, ``<cls>Spec``, with the fields of the frozen dataclass ``cls``.

    Its validator builds ``cls`` too, so the ranges `ngsc` checks in
    ``__post_init__`` are checked here, with ngsc's message.
    """
    hints = typing.get_type_hints(cls)
    fields: dict[str, Any] = {
        f.name: (hints[f.name], f.default) for f in dataclasses.fields(cls) if f.init
    }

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


class Controllers(StrictModel):
    """The controllers' parameters; a missing table takes `ngsc`'s defaults (hashed too)."""

    #: "network": the trained policy shipped with ngsc (the paper's setup);
    #: "analytic": `ngsc.AnalyticExpert`
    robot_policy: Literal["network", "analytic"] = "network"
    fisher: FisherParamsSpec = FisherParamsSpec()
    natural_gradient: NaturalGradientParamsSpec = NaturalGradientParamsSpec()
    beliefs: BeliefParamsSpec = BeliefParamsSpec()
    blending: BlendingParamsSpec = BlendingParamsSpec()
    avoidance: AvoidanceParamsSpec = AvoidanceParamsSpec()

    def params(self) -> ngsc.ControllerParams:
        """The `ngsc.ControllerParams` these values describe."""
        return ngsc.ControllerParams(
            fisher=ngsc.FisherParams(**self.fisher.model_dump()),
            natural_gradient=ngsc.NaturalGradientParams(**self.natural_gradient.model_dump()),
            beliefs=ngsc.BeliefParams(**self.beliefs.model_dump()),
            blending=ngsc.BlendingParams(**self.blending.model_dump()),
            avoidance=ngsc.AvoidanceParams(**self.avoidance.model_dump()),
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

    @model_validator(mode="after")
    def _valid_population(self) -> Simulation:
        self.population_spec()
        return self

    def population_spec(self) -> PopulationSpec:
        """The `study.participants.traits.PopulationSpec` this table describes."""
        try:
            return PopulationSpec.from_mapping(self.population)
        except ParticipantConfigError as e:
            raise ValueError(str(e)) from None


class Protocol(StrictModel):
    """A whole protocol file."""

    name: Annotated[str, Field(pattern=_NAME)]
    version: Annotated[str, Field(pattern=r"^\d+\.\d+(\.\d+)?$")]
    title: str = ""
    seed: Annotated[int, Field(ge=0, le=2**63 - 1)]
    design: Design
    #: what the participant sees for each method; must not reveal it
    labels: dict[str, Annotated[str, Field(min_length=1, max_length=64)]]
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


def _cross_field_problems(p: Protocol) -> list[tuple[str, str]]:
    """Problems that need more than one field, as (field path, message)."""
    problems: list[tuple[str, str]] = []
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
        problems.append(("labels", f"label for a method not in design.methods: {', '.join(extra)}"))
    seen: dict[str, str] = {}
    for method, label in p.labels.items():
        if label in seen:
            problems.append(
                (f"labels.{method}", f"label {label!r} is also the label of {seen[label]}")
            )
        seen[label] = method
        for code in ngsc.CONTROLLERS:
            if re.search(rf"\b{code}\b", label, flags=re.IGNORECASE):
                problems.append(
                    (f"labels.{method}", f"label {label!r} reveals a method name ({code})")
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


def canonical_json(protocol: Protocol) -> str:
    """The protocol as JSON with sorted keys and no whitespace: what the hash covers."""
    # by_alias: the camera's keys as the file writes them (`study.sim.camera`)
    return json.dumps(
        protocol.model_dump(mode="json", by_alias=True),
        sort_keys=True,
        separators=(",", ":"),
        allow_nan=False,
    )


def _loc(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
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


def parse_protocol(data: dict[str, Any], source: str = "<protocol>") -> Protocol:
    """Validate ``data`` (a parsed TOML document); `ProtocolError` names the first bad field."""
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
    source = str(p)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ProtocolError(f"{source}: file not found") from None
    except IsADirectoryError:
        raise ProtocolError(f"{source}: is a directory, not a protocol file") from None
    except OSError as e:
        raise ProtocolError(f"{source}: cannot read: {e.strerror}") from None
    try:
        toml_text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ProtocolError(f"{source}: not UTF-8 text (byte {e.start})") from None
    # The absolute path is what the study records, so that resuming from
    # another working directory reads the same file again.
    return parse_protocol_text(toml_text, str(p.resolve()), source)


def parse_protocol_text(
    toml_text: str, source_path: str, source: str | None = None
) -> ProtocolFile:
    """The validated protocol in ``toml_text``, recorded as coming from ``source_path``.

    ``source`` names the file in error messages (default ``source_path``).
    Raises `ProtocolError` with one line ``source: field: problem``.
    """
    where = source_path if source is None else source
    try:
        data = tomllib.loads(toml_text)
    except tomllib.TOMLDecodeError as e:
        raise ProtocolError(_one_line(f"{where}: TOML syntax: {e}")) from None
    return ProtocolFile.from_protocol(parse_protocol(data, where), source_path, toml_text)

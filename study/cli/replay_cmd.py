"""``study replay``: a stored trial as a video from the participant's camera, or methods compared.

The command reads the trial from the database and hands it to
`study.sim.replay`, which rebuilds the scene headless and draws it:

- **the trial**: its samples (``t_s``, the reached pose ``x_m``, ``y_m``,
  ``yaw_rad``, the user's command ``user_*`` and the executed one
  ``cmd_*``) in step order, and its ``grasp`` and ``release`` events
  (`study.sim.replay.object_events`);
- **the environment**: the ``environments`` row of its name stored for the
  protocol the attempt ran under (``trials.protocol_hash``; the
  participant's if the attempt has none), the geometry as it was, whatever
  the code's built-in environments are now;
- **the camera**: that protocol's ``[display]`` table, from its canonical
  JSON in ``protocols``;
- **--compare**: the participant's completed trials in the same
  environment (practice with practice), one per method, the given trial for
  its own method and for each other method the attempt of the same set if
  there is one, else of the nearest set (the earlier on a tie); panels in
  the protocol's method order.

Exit codes: 0 written; 2 bad input (a --db that holds no study, an unknown
trial id, a trial with no samples, a --out that is not .gif or .mp4 or
whose folder is missing, --compare with no other method's trial to compare
with, a bad --size); 1 a database of another schema version, an .mp4
without imageio and imageio-ffmpeg installed, a file that cannot be
written; 130 interrupted (nothing is written).

Example::

    study replay --db study.db --trial 17 --out trial.mp4
    study replay --db study.db --trial 17 --compare --out methods.gif --fps 10
"""

from __future__ import annotations

import dataclasses
import json
import re
import sys
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any, NoReturn

import numpy as np
import typer
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeRemainingColumn,
)
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from ngsc.errors import DependencyNotInstalled, InvalidParameterError
from ngsc.geometry import Cylinder, Environment, Pose
from study import errors
from study.cli.common import (
    EXIT_BAD_INPUT,
    EXIT_INTERRUPTED,
    DbOption,
    database_url,
    fail,
    make_console,
    open_db_or_fail,
    output_file_or_fail,
    writing,
)
from study.record import database as storage
from study.record.database import DEFAULT_DB
from study.record.schema import (
    Participant,
    ProtocolRecord,
    Study,
    Trial,
    events_table,
    samples_table,
)
from study.sim.camera import Camera
from study.sim.replay import (
    DEFAULT_FPS,
    DEFAULT_HEIGHT_PX,
    DEFAULT_WIDTH_PX,
    MAX_FPS,
    ReplayConfig,
    ReplayResult,
    TrialReplay,
    check_video_output,
    object_events,
    write_replay,
)

app = typer.Typer()

#: the sample columns a replay reads, in this order
_SAMPLE_COLUMNS = (
    "t_s",
    "x_m",
    "y_m",
    "yaw_rad",
    "user_vx",
    "user_vy",
    "user_wz",
    "cmd_vx",
    "cmd_vy",
    "cmd_wz",
)


class ArmMode(StrEnum):
    """``study replay --arm`` (`study.sim.replay.ARM_MODES`)."""

    hidden = "hidden"
    see_through = "see-through"


@dataclass(frozen=True)
class StoredReplay:
    """What `_load` read: the trials to draw, the camera, and how to name them."""

    trials: tuple[TrialReplay, ...]
    camera: Camera
    #: the trials' ids, in panel order
    trial_ids: tuple[int, ...]
    methods: tuple[str, ...]
    participant: str
    environment: str


def _bad_input(message: str) -> NoReturn:
    """Report ``message`` as bad input (exit 2): the wrong trial id or --db."""
    fail(message, EXIT_BAD_INPUT)


def _trial_label(trial: Trial, code: str) -> str:
    return (
        f"trial {trial.id} ({code} #{trial.schedule_index}, {trial.method} in {trial.environment})"
    )


def _environment(name: str, spec: dict[str, Any]) -> Environment:
    """The `Environment` of a stored spec (`ngsc.geometry.environment_spec`'s JSON)."""

    def cyl(c: dict[str, Any]) -> Cylinder:
        return Cylinder(
            float(c["x_m"]), float(c["y_m"]), float(c["radius_m"]), float(c["height_m"])
        )

    start = spec["start"]
    return Environment(
        name,
        tuple(cyl(o) for o in spec["objects"]),
        int(spec["target_index"]),
        cyl(spec["obstacle"]),
        cyl(spec["place"]),
        Pose(float(start["x_m"]), float(start["y_m"]), float(start["yaw_rad"])),
    )


def _protocol_tables(session: Session, protocol_hash: str, label: str) -> dict[str, Any]:
    record = session.get(ProtocolRecord, protocol_hash)
    if record is None:
        raise errors.StorageError(
            f"{label} ran under protocol {protocol_hash[:12]}, which the database does not hold"
        )
    tables: dict[str, Any] = json.loads(record.canonical_json)
    return tables


def _replay_of(
    session: Session, study: Study, trial: Trial, code: str, title: str
) -> tuple[TrialReplay, str]:
    """One trial's samples, events and environment; and the protocol hash it ran under."""
    label = _trial_label(trial, code)
    participant = session.get(Participant, trial.participant_id)
    protocol_hash = trial.protocol_hash or (participant.protocol_hash if participant else None)
    if protocol_hash is None:
        raise errors.StorageError(f"{label} records no protocol")
    columns = [samples_table.c[name] for name in _SAMPLE_COLUMNS]
    rows = session.execute(
        select(*columns).where(samples_table.c.trial_id == trial.id).order_by(samples_table.c.step)
    ).all()
    if not rows:
        _bad_input(
            f"{label} is {trial.status} and has no samples: there is nothing to replay"
            " (replay a completed trial)"
        )
    data = np.array([tuple(r) for r in rows], dtype=float)  # tuples: numpy probes a Row slowly
    t_s, pose, user, executed = data[:, 0], data[:, 1:4], data[:, 4:7], data[:, 7:10]
    specs = storage.environment_specs(session, study, protocol_hash)
    if trial.environment not in specs:
        raise errors.StorageError(
            f"{label}: environment {trial.environment} of protocol {protocol_hash[:12]} is not"
            " stored in the database"
        )
    try:
        env = _environment(trial.environment, specs[trial.environment])
    except (KeyError, TypeError, ValueError) as e:
        raise errors.StorageError(
            f"{label}: the stored environment {trial.environment} is not valid ({e})"
        ) from None
    events = session.execute(
        select(events_table.c.t_s, events_table.c.kind, events_table.c.detail)
        .where(events_table.c.trial_id == trial.id)
        .order_by(events_table.c.t_s, events_table.c.id)
    ).all()
    records = [(float(t), str(kind), detail) for t, kind, detail in events]
    replay = TrialReplay(
        title=title,
        environment=env,
        t_s=t_s,
        pose=pose,
        user_command=user,
        executed_command=executed,
        events=object_events(records, t_s, pose, env.target_index),
    )
    return replay, protocol_hash


def _ending(trial: Trial) -> str:
    if trial.status != "completed":
        return f" ({trial.status})"
    return "" if trial.outcome in (None, "success") else f" ({trial.outcome})"


def _counterparts(session: Session, trial: Trial, code: str) -> list[Trial]:
    """For each other method, the participant's completed trial in the same environment
    (module docstring: the same set if there is one, else the nearest)."""
    candidates = session.scalars(
        select(Trial)
        .where(
            Trial.participant_id == trial.participant_id,
            Trial.environment == trial.environment,
            Trial.practice == trial.practice,
            Trial.status == "completed",
            Trial.method != trial.method,
        )
        .order_by(Trial.schedule_index, Trial.attempt)
    ).all()

    def nearness(t: Trial) -> tuple[int, int, int]:
        return (abs(t.set_index - trial.set_index), t.set_index, t.schedule_index)

    best: dict[str, Trial] = {}
    for t in candidates:
        if t.method not in best or nearness(t) < nearness(best[t.method]):
            best[t.method] = t
    if not best:
        _bad_input(
            f"--compare: {code} has no completed trial of another method in"
            f" {trial.environment}{' (practice)' if trial.practice else ''} to compare"
            f" {_trial_label(trial, code)} with"
        )
    return list(best.values())


def _load(engine: Engine, trial_id: int, compare: bool) -> StoredReplay:
    """Read trial ``trial_id`` (and with ``compare`` its counterparts) for a replay.

    Exits with code 2 for bad input (no study, no such trial, no samples,
    nothing to compare with); raises `errors.StorageError` for a database
    that lacks what the trial needs (its protocol, its environment).
    """
    with Session(engine) as session:
        try:
            study = storage.get_study(session)
        except errors.StorageError as e:
            _bad_input(f"{e} (is --db the study's database?)")
        trial = session.get(Trial, trial_id)
        if trial is None:
            ids = session.scalars(select(Trial.id).order_by(Trial.id)).all()
            known = f"its trial ids run from {ids[0]} to {ids[-1]}" if ids else "it has no trials"
            _bad_input(f"no trial {trial_id} in study {study.name}: {known}")
        participant = session.get(Participant, trial.participant_id)
        code = (
            participant.code if participant is not None else f"participant {trial.participant_id}"
        )
        trials = [trial, *(_counterparts(session, trial, code) if compare else [])]
        replays: dict[int, TrialReplay] = {}
        camera_hash = None
        for t in trials:
            if compare:
                title = f"{t.method} ({t.method_label}), trial {t.id}{_ending(t)}"
            else:
                title = f"{code}, trial {t.id}: {t.method} ({t.method_label}) in {t.environment}"
                title += _ending(t)
            replays[t.id], protocol_hash = _replay_of(session, study, t, code, title)
            camera_hash = camera_hash or protocol_hash
        assert camera_hash is not None
        tables = _protocol_tables(session, camera_hash, _trial_label(trial, code))
        try:
            camera = Camera.model_validate(tables.get("display", {}))
        except ValueError as e:  # pydantic's ValidationError is a ValueError
            raise errors.StorageError(
                f"protocol {camera_hash[:12]}'s [display] is not a camera this version reads"
                f" ({' '.join(str(e).split())})"
            ) from None
        order = list(tables.get("design", {}).get("methods", []))
        rank = {m: i for i, m in enumerate(order)}
        trials.sort(key=lambda t: (rank.get(t.method, len(rank)), t.method))
        return StoredReplay(
            trials=tuple(replays[t.id] for t in trials),
            camera=camera,
            trial_ids=tuple(t.id for t in trials),
            methods=tuple(t.method for t in trials),
            participant=code,
            environment=trial.environment,
        )


def _size(text: str) -> tuple[int, int]:
    match = re.fullmatch(r"\s*(\d{1,5})\s*[xX]\s*(\d{1,5})\s*", text)
    if match is None:
        fail(f"--size must be WIDTHxHEIGHT in pixels, e.g. 480x360, got {text!r}", EXIT_BAD_INPUT)
    return int(match.group(1)), int(match.group(2))


def _open(db: str) -> Engine:
    """The study database at ``db``: a --db that holds no study is bad input (exit 2)."""
    try:
        database_url(db, "read")
    except errors.DatabaseUnavailableError as e:  # locked, truncated, unreadable: not the input
        fail(e)
    except errors.StorageError as e:  # no database there: the wrong --db
        fail(e, EXIT_BAD_INPUT)
    url = open_db_or_fail(db, "read")
    try:
        return storage.open_engine(url)
    except errors.SchemaVersionError as e:
        fail(e)
    except errors.StorageError as e:  # empty, or not a study database
        fail(e, EXIT_BAD_INPUT)


def _summary(stored: StoredReplay, result: ReplayResult) -> str:
    frames = (
        f"{result.n_frames} frames at {result.fps:g} fps, {result.duration_s:.2f} s of trial"
        f" time, {result.width_px}x{result.height_px}"
    )
    if result.panels == 1:
        return (
            f"trial {stored.trial_ids[0]} ({stored.participant}, {stored.methods[0]} in"
            f" {stored.environment}): {frames} -> {result.path}"
        )
    panels = ", ".join(
        f"{m} trial {i}" for m, i in zip(stored.methods, stored.trial_ids, strict=True)
    )
    return (
        f"{stored.participant} in {stored.environment}, {result.panels} methods side by side"
        f" ({panels}): {frames}; the longest trial sets the timeline, a shorter one holds its"
        f" last frame -> {result.path}"
    )


@app.command()
def replay(
    trial: Annotated[
        int,
        typer.Option(
            "--trial",
            min=1,
            help="The trial's id (trials.id, as `study export` writes it in trials.csv).",
            show_default=False,
        ),
    ],
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            dir_okay=False,
            help="The video file: .gif (Pillow) or .mp4 (needs imageio and imageio-ffmpeg).",
            show_default=False,
        ),
    ],
    db: DbOption = DEFAULT_DB,
    compare: Annotated[
        bool,
        typer.Option(
            "--compare",
            help="Put the participant's trials in the same environment under every method"
            " side by side, one panel per method, on one timeline (a shorter trial holds its"
            " last frame).",
        ),
    ] = False,
    fps: Annotated[
        float,
        typer.Option(
            "--fps",
            min=1.0,
            max=MAX_FPS,
            help="Frames per second, sampled from the stored samples; the video has"
            " ceil(duration x fps) frames, the last one at the trial's end (a GIF at most 50;"
            " exact in a GIF at 10, 20, 25 or 50).",
        ),
    ] = DEFAULT_FPS,
    size: Annotated[
        str,
        typer.Option("--size", help="One panel's WIDTHxHEIGHT in pixels, even numbers."),
    ] = f"{DEFAULT_WIDTH_PX}x{DEFAULT_HEIGHT_PX}",
    arm: Annotated[
        ArmMode,
        typer.Option(
            "--arm",
            help="The arm's links and hand: hidden (the fingers drawn; fast) or see-through at"
            " the protocol's arm_opacity, as the participant's window drew them (two renders"
            " a frame, about three times slower).",
        ),
    ] = ArmMode.hidden,
) -> None:
    """Render a stored trial as a video from the participant's camera, the commands drawn.

    The scene is rebuilt headless (PyBullet's software renderer: no display
    needed) as the samples say it was: the arm at each sample's gripper pose,
    the objects grasped and released where they were. Over it: the user's
    command (amber arrow) and the executed command (magenta), as the
    displacement each gives in 2 s, and the trial time. The video lasts the
    stored samples' time span. Reads only.

    Example: study replay --db study.db --trial 17 --out trial.mp4
    """
    try:
        check_video_output(out, fps)
    except (errors.Error, DependencyNotInstalled) as e:
        fail(e)
    output_file_or_fail(out, "--out")
    width, height = _size(size)
    try:
        config = ReplayConfig(fps=fps, width_px=width, height_px=height, arm=arm.value)
    except InvalidParameterError as e:
        fail(f"--size {size}: {e}", EXIT_BAD_INPUT)
    engine = _open(db)
    try:
        stored = _load(engine, trial, compare)
    except errors.Error as e:
        fail(e)
    finally:
        engine.dispose()
    config = dataclasses.replace(config, camera=stored.camera)
    progress = Progress(
        TextColumn("frames"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        console=make_console(stderr=True),
        transient=True,
        disable=not sys.stderr.isatty(),
    )
    task = progress.add_task("frames", total=None)

    def tick(done: int, total: int) -> None:
        progress.update(task, completed=done, total=total)

    try:
        with progress, writing(out, "--out"):
            result = write_replay(stored.trials, out, config, progress=tick)
    except KeyboardInterrupt:
        make_console(stderr=True).print(f"interrupted: nothing was written to {out}", markup=False)
        raise typer.Exit(code=EXIT_INTERRUPTED) from None
    except errors.Error as e:
        fail(e)
    make_console().print(_summary(stored, result), markup=False)

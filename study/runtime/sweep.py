"""``study sweep``: many simulated cohorts over a grid of protocol settings, on Dask.

A lab planning a study asks how many participants it needs and how much
its conclusions depend on the choices the paper leaves open (NG's
eigenvalue floor, N, the bandwidth, the speed law; the participants'
skill). Both need many simulated cohorts; a sweep runs them on a Dask
cluster: a `distributed.LocalCluster` on this machine by default, or an
existing scheduler (``tcp://HOST:PORT``) with the same code.

The sweep file
--------------
A TOML file::

    name = "ng-floor"                       # optional; default the file's stem
    protocol = "../protocols/ngsc_2020.toml" # relative to the sweep file; default the paper's
    replicates = 2                          # cohorts per cell, each with its own seed

    [fixed]                                 # set in every cell
    "design.participants" = 4
    "design.sets" = 1

    [grid]                                  # every combination is a cell
    "controllers.fisher.eigen_floor_per_m" = [0.5, 1.0]
    "controllers.natural_gradient.speed_law" = ["metric", "attenuate"]

A key is the dotted path of any protocol field (quoted, or as nested
tables: ``[grid.controllers.fisher]``); a grid value is a non-empty list.
Every cell's protocol is validated before anything runs, so an unknown
field, a value the protocol refuses, an empty grid or a field in both
``fixed`` and ``grid`` is one line naming it (`study.errors.SweepError`).

Cohorts and seeds
-----------------
Cell ``c01``'s replicate ``r`` is one cohort: the base protocol with the
cell's settings and ``seed = base seed + r`` (replicate 0 keeps the base
seed), written to ``DIR/cells/c01/r00/protocol.toml``, its database beside
it. The cohort is exactly the dry-run of that protocol file: ``study
dry-run --protocol DIR/cells/c01/r00/protocol.toml`` stores the same
samples and the same simulated questionnaire answers
(`study.runtime.dryrun`: a simulated trial is a function of its protocol,
participant and schedule index, and so are the answers).

Work and storage
----------------
Each participant of each cohort is one Dask task (`simulate_participant`),
which runs the participant's whole schedule with the dry-run's own runner
and session. Where the task's results go depends on where the worker runs:

- **A worker on this machine** (a `LocalCluster`, or workers of an
  existing cluster started here) writes each trial and answer into the
  cohort's database itself, as it completes, exactly as a dry-run's worker
  does: each trial is written once, and a stopped sweep keeps every trial
  completed so far. The worker knows it is here by the host name, the
  kernel's boot id and a random token the sweep writes into ``DIR``
  (`LocalWrite`). Before each attempt it checks that the sweep's process
  is still alive, so a worker orphaned by a killed sweep starts no new
  trial.
- **A worker elsewhere** never needs this disk: it runs the participant
  into a temporary database on its own disk and returns the attempts
  (rows, samples, events) and the questionnaire answers; the sweep's
  process writes them into the cohort's database (`store_participant`,
  `store_responses`).

A participant is done when every trial is completed and no questionnaire
is due (`cohort_state`).

- **Resume.** Run the same command again with the same ``--out``: the
  manifest and the sweep file must match; participants who are done get
  no task, a worker here runs only a participant's trials not yet
  completed, and a returned trial whose schedule index is already
  completed in the cohort's database, or an answer already stored for its
  occasion, is not stored again. A sweep stopped between a participant's trials and
  its answers runs that participant again and stores only the answers.
- **A lost worker.** Dask runs its tasks again on another worker
  (``distributed.scheduler.allowed-failures`` times; then the participant
  is reported as failed and the others go on). Dask counts a death against
  every task its worker was given, running or waiting, so the sweep gives
  the cluster no more tasks than it has threads (`as_threads_free`): a
  participant is counted only the deaths during its own trials. A returned result is
  stored only when it reaches the client, once. A worker on this machine
  that died mid-trial left that attempt running; the task run again
  stores it as aborted ("process died", as `study run` does) and runs the
  trial again, so no trial is completed twice.
- **Ctrl-C** cancels the tasks and closes the cluster (a local cluster's
  workers ignore the terminal's SIGINT, as the dry-run's do); what was stored
  stays (an attempt a closing worker had in progress is stored as aborted
  when the sweep resumes), and the next run resumes it.

``DIR/manifest.json`` describes the sweep (format 1: name, base protocol
and hash, grid, fixed, replicates, and per cell its settings and cohorts
with their seed, folder, protocol hash, participants and whether every
participant is done); `analysis.sweep` and `analysis.power`
read it. It is written before any task runs and rewritten as cohorts
complete.

Example::

    study sweep sweep.toml --out sweeps/ng-floor --workers 2
    study sweep sweep.toml --out sweeps/ng-floor --scheduler tcp://10.0.0.5:8786
"""

from __future__ import annotations

import collections
import contextlib
import itertools
import json
import logging
import os
import secrets
import socket
import tempfile
import time
import tomllib
from collections.abc import Callable, Generator, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TypeVar

import tomli_w
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from study.config.protocol import DEFAULT_PROTOCOL, ProtocolFile, load_protocol, parse_protocol_text
from study.errors import ClusterError, ProtocolError, SweepError
from study.record import database as storage
from study.record.schema import (
    EVENT_COLUMN_NAMES,
    SAMPLE_COLUMN_NAMES,
    Event,
    Participant,
    Response,
    ResponseItem,
    Sample,
    Trial,
)

#: the manifest's layout version
MANIFEST_FORMAT = 1
#: the sweep file's top-level keys
SWEEP_KEYS = ("name", "protocol", "replicates", "fixed", "grid")
#: at most this many cohorts in one sweep (a typo in a grid should not start a month of work)
MAX_COHORTS = 10_000
#: seconds to wait for an existing scheduler before giving up
CONNECT_TIMEOUT_S = 10.0
#: seconds between looks at the cluster's threads while each of them has a task
POLL_S = 1.0

_T = TypeVar("_T")

#: the ``trials`` columns a worker's attempt carries to the client (the rest is the schedule's)
ATTEMPT_COLUMNS = (
    "status",
    "outcome",
    "success",
    "duration_s",
    "reason",
    "runner",
    "protocol_hash",
    "started_at",
    "ended_at",
    "timeout_s",
    "control_rate_hz",
    "n_samples",
    "achieved_rate_hz",
    "min_rate_hz",
    "overruns",
    "device",
    "simulated_input",
    "screen_px",
    "window_px",
    "host",
    "pid",
)
#: of those, what `study.record.database.mark_running` sets
_STATION_COLUMNS = ("device", "simulated_input", "screen_px", "window_px")
_FINAL_COLUMNS = (
    "status",
    "outcome",
    "success",
    "duration_s",
    "reason",
    "ended_at",
    "n_samples",
    "achieved_rate_hz",
    "min_rate_hz",
    "overruns",
    "host",
    "pid",
)


# --------------------------------------------------------------------------- the sweep file


@dataclass(frozen=True)
class CohortPlan:
    """One cohort: a cell's protocol with one replicate's seed."""

    replicate: int
    seed: int
    #: relative to the sweep's folder, e.g. ``cells/c00/r00``
    rel_dir: str
    protocol: ProtocolFile

    @property
    def participants(self) -> int:
        return self.protocol.protocol.design.participants


@dataclass(frozen=True)
class CellPlan:
    id: str
    #: the grid's value of each grid field in this cell, in the file's order
    settings: dict[str, Any]
    cohorts: tuple[CohortPlan, ...]

    @property
    def label(self) -> str:
        return ", ".join(f"{k}={_show(v)}" for k, v in self.settings.items())


@dataclass(frozen=True)
class SweepPlan:
    """A validated sweep file: every cell's every cohort has a validated protocol."""

    name: str
    source_path: str
    sweep_text: str
    base: ProtocolFile
    replicates: int
    grid: dict[str, list[Any]]
    fixed: dict[str, Any]
    cells: tuple[CellPlan, ...]

    @property
    def cohorts(self) -> list[tuple[CellPlan, CohortPlan]]:
        return [(cell, cohort) for cell in self.cells for cohort in cell.cohorts]

    def manifest(self, complete: Mapping[str, bool] | None = None) -> dict[str, Any]:
        """The manifest (module docstring); ``complete`` maps a cohort's folder to its state."""
        done = dict(complete or {})
        return {
            "format": MANIFEST_FORMAT,
            "name": self.name,
            "base_protocol": self.base.source_path,
            "base_hash": self.base.hash,
            "replicates": self.replicates,
            "grid": self.grid,
            "fixed": self.fixed,
            "cells": [
                {
                    "id": cell.id,
                    "settings": cell.settings,
                    "label": cell.label,
                    "cohorts": [
                        {
                            "replicate": c.replicate,
                            "seed": c.seed,
                            "dir": c.rel_dir,
                            "protocol": f"{c.rel_dir}/protocol.toml",
                            "db": f"{c.rel_dir}/study.db",
                            "protocol_hash": c.protocol.hash,
                            "participants": c.participants,
                            "complete": bool(done.get(c.rel_dir, False)),
                        }
                        for c in cell.cohorts
                    ],
                }
                for cell in self.cells
            ],
        }


def _show(value: Any) -> str:
    return json.dumps(value) if not isinstance(value, str) else value


def _flatten(table: Mapping[str, Any], where: str, prefix: str = "") -> dict[str, Any]:
    """Dotted paths to values: ``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (a list is a value)."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict):
            nested = _flatten(value, where, path + ".")
            if not nested:
                raise SweepError(f"{where}: [{path}] is an empty table")
            out.update(nested)
        else:
            out[path] = value
    return out


def _set_path(data: dict[str, Any], path: str, value: Any, where: str) -> None:
    """Set the protocol field at dotted ``path`` in the TOML ``data`` (tables made as needed)."""
    parts = path.split(".")
    if any(not p for p in parts):
        raise SweepError(f"{where}: {path!r} is not a dotted field path")
    node = data
    for i, part in enumerate(parts[:-1]):
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise SweepError(
                f"{where}: {path}: {'.'.join(parts[: i + 1])} is a value in the protocol, not a"
                " table"
            )
        node = child
    node[parts[-1]] = value


def load_sweep(path: str | os.PathLike[str]) -> SweepPlan:
    """Read and validate a sweep file (module docstring); `SweepError` names any problem."""
    p = Path(path)
    where = str(p)
    try:
        text = p.read_text(encoding="utf-8").removeprefix("\ufeff")
    except FileNotFoundError:
        raise SweepError(f"{where}: no such sweep file") from None
    except IsADirectoryError:
        raise SweepError(f"{where}: is a folder, not a sweep file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SweepError(f"{where}: cannot be read: {e}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SweepError(" ".join(f"{where}: TOML syntax: {e}".split())) from None
    return parse_sweep(data, text, where, base_dir=p.resolve().parent, name=p.stem)


def parse_sweep(
    data: Mapping[str, Any],
    text: str,
    where: str,
    *,
    base_dir: Path,
    name: str,
) -> SweepPlan:
    """A `SweepPlan` from the sweep file's tables (see `load_sweep`)."""
    unknown = sorted(set(data) - set(SWEEP_KEYS))
    if unknown:
        raise SweepError(
            f"{where}: unknown key {unknown[0]!r}; a sweep file has {', '.join(SWEEP_KEYS)}"
        )
    sweep_name = data.get("name", name)
    if not isinstance(sweep_name, str) or not sweep_name.strip() or len(sweep_name) > 100:
        raise SweepError(f"{where}: name must be a non-empty line of at most 100 characters")
    replicates = data.get("replicates", 1)
    if isinstance(replicates, bool) or not isinstance(replicates, int) or not 1 <= replicates:
        raise SweepError(f"{where}: replicates must be a whole number >= 1, got {replicates!r}")
    base = _base_protocol(data.get("protocol"), where, base_dir)
    for key in ("fixed", "grid"):
        if not isinstance(data.get(key, {}), dict):
            raise SweepError(f"{where}: {key} must be a table of dotted protocol fields")
    fixed = _flatten(data.get("fixed", {}), where)
    grid = _flatten(data.get("grid", {}), where)
    if not grid:
        raise SweepError(
            f"{where}: the grid is empty; give [grid] at least one field with a list of values"
        )
    for path, values in grid.items():
        if not isinstance(values, list) or not values:
            raise SweepError(
                f"{where}: grid.{path} must be a non-empty list of values, got {_show(values)}"
            )
        shown = [json.dumps(v, sort_keys=True) for v in values]
        if len(set(shown)) != len(shown):
            raise SweepError(f"{where}: grid.{path} repeats a value: {_show(values)}")
    both = sorted(set(grid) & set(fixed))
    if both:
        raise SweepError(f"{where}: {both[0]} is in both [fixed] and [grid]")
    n_cells = 1
    for values in grid.values():
        n_cells *= len(values)
    if n_cells * replicates > MAX_COHORTS:
        raise SweepError(
            f"{where}: {n_cells} cells x {replicates} replicates is more than {MAX_COHORTS}"
            " cohorts; split the sweep"
        )
    base_data = tomllib.loads(base.toml_text)
    fields = list(grid)
    cells: list[CellPlan] = []
    for i, combo in enumerate(itertools.product(*(grid[f] for f in fields))):
        settings = dict(zip(fields, combo, strict=True))
        cell_id = f"c{i:02d}" if n_cells <= 100 else f"c{i:04d}"
        cohorts = tuple(
            _cohort(base, base_data, fixed, settings, cell_id, r, where) for r in range(replicates)
        )
        cells.append(CellPlan(cell_id, settings, cohorts))
    return SweepPlan(sweep_name, where, text, base, replicates, grid, fixed, tuple(cells))


def _base_protocol(value: Any, where: str, base_dir: Path) -> ProtocolFile:
    if value is None:
        path = Path(DEFAULT_PROTOCOL)
    elif isinstance(value, str) and value.strip():
        path = Path(value) if Path(value).is_absolute() else base_dir / value
    else:
        raise SweepError(f"{where}: protocol must be the path of a protocol file")
    try:
        return load_protocol(path)
    except ProtocolError as e:
        raise SweepError(f"{where}: base protocol: {e}") from None


def _cohort(
    base: ProtocolFile,
    base_data: Mapping[str, Any],
    fixed: Mapping[str, Any],
    settings: Mapping[str, Any],
    cell_id: str,
    replicate: int,
    where: str,
) -> CohortPlan:
    data = json.loads(json.dumps(base_data))  # a deep copy of plain TOML values
    for path, value in {**fixed, **settings}.items():
        _set_path(data, path, value, where)
    seed = data.get("seed")
    if isinstance(seed, int) and not isinstance(seed, bool):
        data["seed"] = seed + replicate
    rel = f"cells/{cell_id}/r{replicate:02d}"
    label = ", ".join(f"{k}={_show(v)}" for k, v in settings.items())
    head = f"# sweep {where}, cell {cell_id} ({label}), replicate {replicate}\n"
    try:
        text = head + tomli_w.dumps(data)
    except (TypeError, ValueError) as e:
        raise SweepError(f"{where}: cell {cell_id} ({label}): {e}") from None
    try:
        pf = parse_protocol_text(text, f"{rel}/protocol.toml", f"cell {cell_id} ({label})")
    except ProtocolError as e:
        raise SweepError(f"{where}: {e}") from None
    return CohortPlan(replicate, pf.protocol.seed, rel, pf)


# --------------------------------------------------------------------------- the worker's task


@dataclass
class ParticipantResult:
    """What a worker returns for one participant: its attempts in the order they ran."""

    code: str
    #: each attempt: (schedule_index, trial columns `ATTEMPT_COLUMNS`, samples, events)
    attempts: list[tuple[int, dict[str, Any], list[tuple[Any, ...]], list[dict[str, Any]]]]
    #: why the participant's run stopped early, or None
    error: str | None
    #: the worker's CPU seconds for the task (user + system) and its wall time
    cpu_s: float = 0.0
    wall_s: float = 0.0
    #: the worker process's peak resident memory (VmHWM, MiB), None where unknown
    peak_rss_mib: float | None = None
    host: str = ""
    pid: int = 0
    #: its simulated questionnaire answers in the order they were given: each the
    #: ``responses`` columns `RESPONSE_COLUMNS` and ``items``, its (item, value, method) rows
    responses: list[dict[str, Any]] = field(default_factory=list)
    #: trials this task completed and wrote into the cohort's database itself (`LocalWrite`;
    #: ``attempts`` and ``responses`` are empty then; an earlier try on a lost worker may have
    #: written others), None when it returned them instead
    written: int | None = None


#: the ``responses`` columns a worker's answer carries to the client (its trial is found by
#: ``schedule_index`` in the client's database)
RESPONSE_COLUMNS = (
    "instrument",
    "after",
    "set_index",
    "block_index",
    "schedule_index",
    "method",
    "method_label",
    "kind",
    "scale",
    "score",
    "source",
    "protocol_hash",
    "submitted_at",
)


#: the file in a sweep's folder that tells a worker it sees this folder (`LocalWrite`)
TOKEN_FILE = ".workers-token"


def _boot_id() -> str | None:
    """This kernel's boot id (Linux), None elsewhere: two processes with the same one run on
    the same machine, whatever their host names."""
    with contextlib.suppress(OSError):
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip() or None
    return None


def _start_time(pid: int) -> str | None:
    """When process ``pid`` started, in clock ticks since boot (Linux's /proc/PID/stat field
    22), None where /proc does not say: with the pid, it names one process (a pid is reused)."""
    with contextlib.suppress(OSError, IndexError):
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]
    return None


@dataclass(frozen=True)
class LocalWrite:
    """Where a worker on the sweep's machine writes a participant's trials itself.

    The sweep's process makes one per cohort (`local_write`); a worker
    uses it only if it runs on that machine (the same host name and boot
    id) and reads the sweep's random token from ``token_path`` (it sees
    the same folder). Elsewhere the task returns its results instead.
    """

    db: str
    rescue_dir: str
    host: str
    boot_id: str | None
    token_path: str
    token: str
    #: the sweep's process: while it lives, the worker starts the participant's next attempt
    client_pid: int
    client_start: str | None

    def here(self) -> bool:
        """Whether this process runs on the sweep's machine and sees its folder."""
        if socket.gethostname() != self.host or _boot_id() != self.boot_id:
            return False
        try:
            return Path(self.token_path).read_text().strip() == self.token
        except OSError:
            return False

    def client_alive(self) -> bool:
        """Whether the sweep's process that made this still runs."""
        if not storage.pid_alive(self.client_pid):
            return False
        return self.client_start is None or _start_time(self.client_pid) == self.client_start

    def check_client(self) -> None:
        """`SweepError` once the sweep's process is gone: checked before each attempt is
        marked running, so a worker it orphaned starts no new trial and leaves none half-done."""
        if not self.client_alive():
            raise SweepError(
                f"the sweep's process (pid {self.client_pid}) is gone; the worker starts"
                " no new trial (run the sweep again to resume)"
            )


def write_token(out: Path) -> str:
    """A new random token in ``out`` (`TOKEN_FILE`): workers that read it see this folder."""
    token = secrets.token_hex(16)
    _write_text(out / TOKEN_FILE, token + "\n")
    return token


def local_write(out: Path, rel_dir: str, token: str) -> LocalWrite:
    """The `LocalWrite` of the cohort in ``out / rel_dir``, for this process's workers."""
    folder = (out / rel_dir).resolve()
    return LocalWrite(
        db=str(folder / "study.db"),
        rescue_dir=str(folder / "unsaved_trials"),
        host=socket.gethostname(),
        boot_id=_boot_id(),
        token_path=str((out / TOKEN_FILE).resolve()),
        token=token,
        client_pid=os.getpid(),
        client_start=_start_time(os.getpid()),
    )


def completed_trials(engine: Engine, code: str | None = None) -> dict[str, int]:
    """Per participant code (or only ``code``), how many of its trials are completed."""
    from sqlalchemy import func

    query = (
        select(Participant.code, func.count(Trial.id))
        .join(Participant, Participant.id == Trial.participant_id)
        .where(Trial.status == "completed")
        .group_by(Participant.code)
    )
    if code is not None:
        query = query.where(Participant.code == code)
    with engine.connect() as conn:
        return {str(c): int(n) for c, n in conn.execute(query).all()}


def _completed(db: str, code: str) -> int:
    """How many of participant ``code``'s trials are completed in ``db``."""
    engine = storage.open_engine(db)
    try:
        return completed_trials(engine, code).get(code, 0)
    finally:
        engine.dispose()


def simulate_participant(
    protocol_text: str,
    source_path: str,
    code: str,
    runner_factory: Callable[[ProtocolFile, str], Any] | None = None,
    local: LocalWrite | None = None,
) -> ParticipantResult:
    """Run simulated participant ``code``'s whole schedule (a Dask task).

    The same runner and session as ``study dry-run`` (`study.runtime.dryrun`),
    with single-threaded BLAS (the matrices are small, and threads would
    compete with the other workers for the cores). On the sweep's machine
    (``local`` given and `LocalWrite.here`), into the cohort's database,
    as a dry-run's worker does; the result says how many trials it wrote.
    Elsewhere, into a temporary database on this process's disk, whose
    attempts and answers are read back and returned.
    """
    from threadpoolctl import threadpool_limits

    from study.runtime import dryrun
    from study.runtime.session import init_study

    cpu0, wall0 = time.process_time(), time.perf_counter()
    pf = parse_protocol_text(protocol_text, source_path)
    factory = runner_factory or dryrun.make_simulated_runner

    def result(error: str | None, **what: Any) -> ParticipantResult:
        return ParticipantResult(
            code,
            error=error,
            cpu_s=time.process_time() - cpu0,
            wall_s=time.perf_counter() - wall0,
            peak_rss_mib=peak_rss_mib(),
            host=socket.gethostname(),
            pid=os.getpid(),
            **what,
        )

    if local is not None and local.here():
        before = _completed(local.db, code)
        with threadpool_limits(1):
            error = dryrun.run_participant_to_end(
                local.db, code, pf, Path(local.rescue_dir), factory, local.check_client
            )
        return result(error, attempts=[], written=_completed(local.db, code) - before)
    with tempfile.TemporaryDirectory(prefix="study-sweep-", dir=_scratch_dir()) as tmp:
        db = str(Path(tmp) / "study.db")
        init_study(db, pf, allow_unbalanced=True, simulated=True)
        with threadpool_limits(1):
            error = dryrun.run_participant_to_end(db, code, pf, Path(tmp) / "unsaved", factory)
        engine = storage.open_engine(db)
        try:
            attempts = read_attempts(engine, code)
            responses = read_responses(engine, code)
        finally:
            engine.dispose()
    return result(error, attempts=attempts, responses=responses)


def _scratch_dir() -> str | None:
    """Where a task's temporary database goes: /dev/shm (memory) where writable, else the
    system's temporary folder. The database is scratch, read back at once, so the sync to
    disk that a study database does at every commit is only waiting here."""
    shm = Path("/dev/shm")
    return str(shm) if shm.is_dir() and os.access(shm, os.W_OK) else None


def peak_rss_mib() -> float | None:
    """This process's peak resident set (VmHWM) in MiB; None where /proc does not say."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return None


def read_attempts(
    engine: Engine, code: str
) -> list[tuple[int, dict[str, Any], list[tuple[Any, ...]], list[dict[str, Any]]]]:
    """Participant ``code``'s finished attempts (completed and aborted) in the order they ran."""
    sample_cols = [Sample.__table__.c[c] for c in SAMPLE_COLUMN_NAMES]
    event_cols = [c for c in EVENT_COLUMN_NAMES if c not in ("id", "trial_id")]
    out = []
    with Session(engine) as session:
        trials = session.scalars(
            select(Trial)
            .join(Participant, Participant.id == Trial.participant_id)
            .where(Participant.code == code, Trial.status.in_(("completed", "aborted")))
            .order_by(Trial.ended_at, Trial.id)
        ).all()
        for t in trials:
            samples = [
                tuple(r)
                for r in session.execute(
                    select(*sample_cols)
                    .where(Sample.__table__.c.trial_id == t.id)
                    .order_by(Sample.__table__.c.step)
                )
            ]
            events = [
                {c: getattr(e, c) for c in event_cols}
                for e in session.scalars(
                    select(Event)
                    .where(Event.__table__.c.trial_id == t.id)
                    .order_by(Event.__table__.c.id)
                )
            ]
            out.append(
                (t.schedule_index, {c: getattr(t, c) for c in ATTEMPT_COLUMNS}, samples, events)
            )
    return out


def read_responses(engine: Engine, code: str) -> list[dict[str, Any]]:
    """Participant ``code``'s questionnaire answers (`ParticipantResult.responses`), in the
    order they were stored."""
    table, items = Response.__table__, ResponseItem.__table__
    with engine.connect() as conn:
        pid = conn.execute(select(Participant.id).where(Participant.code == code)).scalar_one()
        rows = conn.execute(
            select(table.c.id, *(table.c[c] for c in RESPONSE_COLUMNS))
            .where(table.c.participant_id == pid)
            .order_by(table.c.id)
        ).all()
        out = []
        for row in rows:
            answer = {c: row._mapping[c] for c in RESPONSE_COLUMNS}
            answer["items"] = [
                (str(i), float(v), m)
                for i, v, m in conn.execute(
                    select(items.c.item, items.c.value, items.c.method)
                    .where(items.c.response_id == row.id)
                    .order_by(items.c.item)
                )
            ]
            out.append(answer)
    return out


# --------------------------------------------------------------------------- the client's storage


def store_participant(engine: Engine, result: ParticipantResult) -> int:
    """Write a worker's attempts of one participant into the cohort's database; how many.

    Each attempt becomes the participant's next planned attempt at its
    schedule index, marked running and written in one transaction, as the
    session would (`study.record.database.mark_running`, `write_attempt`:
    content hash, triggers and all). An attempt whose schedule index is
    already completed in the database is skipped, so a result delivered
    twice, or a resumed sweep, never stores a trial twice. Attempts a dead
    sweep process left running are stored as aborted first
    (`study.record.database.recover_running`).
    """
    with Session(engine) as session:
        participant = storage.get_participant(session, result.code)
        pid = participant.id
    storage.recover_running(engine, pid)
    stored = 0
    for schedule_index, columns, samples, events in result.attempts:
        with Session(engine) as session:
            rows = session.scalars(
                select(Trial).where(
                    Trial.participant_id == pid, Trial.schedule_index == schedule_index
                )
            ).all()
            if any(t.status == "completed" for t in rows):
                continue
            planned = [t for t in rows if t.status == "planned"]
            if not planned:
                raise SweepError(
                    f"{result.code} trial {schedule_index}: no planned attempt in the cohort's"
                    " database to store the worker's attempt into"
                )
            trial_id = planned[0].id
        storage.mark_running(
            engine,
            trial_id,
            runner=str(columns["runner"]),
            protocol_hash=str(columns["protocol_hash"]),
            started_at=columns["started_at"],
            timeout_s=columns["timeout_s"],
            control_rate_hz=columns["control_rate_hz"],
            station={k: columns[k] for k in _STATION_COLUMNS},
        )
        final = {k: columns[k] for k in _FINAL_COLUMNS if columns[k] is not None}
        final["status"] = columns["status"]
        storage.write_attempt(
            engine,
            trial_id,
            samples=[(trial_id, *row[1:]) for row in samples],
            events=[{"trial_id": trial_id, **e} for e in events],
            final=final,
        )
        stored += 1
    store_responses(engine, result)
    return stored


def store_responses(engine: Engine, result: ParticipantResult) -> int:
    """Write a worker's questionnaire answers of one participant into the cohort's database;
    how many were new.

    Each is stored as the session stores an answer (`study.record.answers.store_response`:
    once per participant, instrument and occasion, so a result delivered twice stores it
    once), about the completed trial of its schedule index in this database, with the time
    the worker's participant gave it.
    """
    from study.record.answers import Occasion, store_response

    if not result.responses:
        return 0
    with Session(engine) as session:
        completed = dict(
            session.execute(
                select(Trial.schedule_index, Trial.id)
                .join(Participant, Participant.id == Trial.participant_id)
                .where(Participant.code == result.code, Trial.status == "completed")
            ).all()
        )
    new = 0
    for answer in result.responses:
        index = answer["schedule_index"]
        if index is not None and index not in completed:
            raise SweepError(
                f"{result.code}: an answer about trial {index} ({answer['instrument']}), which"
                " is not completed in the cohort's database"
            )
        occasion = Occasion(
            str(answer["after"]),
            answer["set_index"],
            answer["block_index"],
            index,
            None if index is None else completed[index],
            answer["method"],
            answer["method_label"],
        )
        stored = store_response(
            engine,
            participant=result.code,
            instrument=str(answer["instrument"]),
            occasion=occasion,
            kind=str(answer["kind"]),
            scale=str(answer["scale"]),
            items=answer["items"],
            score=answer["score"],
            source=str(answer["source"]),
            protocol_hash=str(answer["protocol_hash"]),
            submitted_at=answer["submitted_at"],
        )
        new += stored.created
    return new


def cohort_state(
    engine: Engine, pf: ProtocolFile | None = None, codes: Sequence[str] | None = None
) -> dict[str, int]:
    """Per participant code (every one, or those in ``codes``), its scheduled trials not
    completed and, given the cohort's protocol ``pf``, its questionnaires due and not
    answered (0: the participant is done).

    A participant whose trials were stored but not its answers (a sweep stopped in
    between) is not done: its task runs again, and only the answers are new.
    """
    from sqlalchemy import func

    from study.runtime import questionnaires

    with Session(engine) as session:
        rows = session.execute(
            select(Participant.code, func.count(Trial.id))
            .join(Trial, Trial.participant_id == Participant.id, isouter=True)
            .where(Trial.status.in_(("planned", "running")))
            .group_by(Participant.code)
        ).all()
        known = session.scalars(select(Participant.code).order_by(Participant.code)).all()
    left = {code: int(n) for code, n in rows}
    wanted = None if codes is None else set(codes)
    codes = [c for c in known if wanted is None or c in wanted]
    state = {code: left.get(code, 0) for code in codes}
    if pf is not None:  # `due` is empty for a protocol without questionnaires
        for code in codes:
            state[code] += len(questionnaires.due(engine, pf, code))
    return state


# --------------------------------------------------------------------------- running a sweep


@dataclass
class CohortOutcome:
    cell: str
    replicate: int
    rel_dir: str
    participants: int
    #: participants with every scheduled trial completed, at the end
    done: int
    complete: bool


@dataclass
class SweepResult:
    out_dir: Path
    cohorts: list[CohortOutcome]
    #: participant tasks run now (not skipped as complete)
    tasks: int
    #: per failed task ("c00/r01 S03"), why
    errors: dict[str, str] = field(default_factory=dict)
    wall_time_s: float = 0.0
    #: the workers' CPU seconds over the tasks run now, and their largest peak memory (MiB)
    worker_cpu_s: float = 0.0
    worker_peak_rss_mib: float | None = None
    #: trials completed in the cohorts' databases by this run
    trials_stored: int = 0
    #: of ``trials_stored``, those the workers wrote themselves (`LocalWrite`)
    written_by_workers: int = 0
    resumed: bool = False

    @property
    def complete(self) -> bool:
        return all(c.complete for c in self.cohorts)


def _write_text(path: Path, text: str) -> None:
    """Write ``text`` atomically (a reader never sees half of it)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _write_json(path: Path, data: Any) -> None:
    """Write ``data`` as JSON atomically (a reader never sees half a manifest)."""
    _write_text(path, json.dumps(data, indent=2, default=str) + "\n")


def _check_folder(plan: SweepPlan, out: Path) -> bool:
    """Whether ``out`` holds this sweep already (resume); SweepError if it holds another."""
    manifest = out / "manifest.json"
    if not manifest.exists():
        if out.exists() and any(out.iterdir()):
            raise SweepError(f"{out} is not empty and holds no sweep; use another --out")
        return False
    try:
        old = json.loads(manifest.read_text())
    except (OSError, ValueError) as e:
        raise SweepError(f"{manifest} cannot be read: {e}") from None
    new = plan.manifest()
    keys = ("format", "base_hash", "replicates", "grid", "fixed")
    same = isinstance(old, dict) and all(
        json.dumps(old.get(k), sort_keys=True) == json.dumps(new[k], sort_keys=True) for k in keys
    )
    if not same:
        raise SweepError(
            f"{out} holds another sweep ({old.get('name') if isinstance(old, dict) else '?'});"
            " use another --out, or the same sweep file to resume it"
        )
    return True


@contextlib.contextmanager
def dask_client(scheduler: str | None, workers: int, echo: Callable[[str], None]) -> Iterator[Any]:
    """A Dask client: of a new `distributed.LocalCluster` (``workers`` processes, one thread
    each), or connected to ``scheduler``. `ClusterError` (one line) if it cannot be had."""
    try:
        from distributed import Client, LocalCluster
    except ImportError as e:  # a dependency; only a broken install lacks it
        raise ClusterError(f"dask.distributed is not installed ({e})") from None
    logging.getLogger("distributed").setLevel(logging.ERROR)
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as e:
            raise ClusterError(
                " ".join(f"cannot reach the Dask scheduler at {scheduler}: {e}".split())
            ) from None
        try:
            n = len(client.scheduler_info().get("workers", {}))
            echo(f"connected to the Dask scheduler at {scheduler} ({n} workers)")
            yield client
        finally:
            client.close()
        return
    from study.runtime.dryrun import sigint_ignored

    try:
        # the worker processes inherit SIGINT ignored: a terminal's Ctrl-C reaches the whole
        # process group, and only this process should act on it (it closes the cluster)
        with sigint_ignored():
            cluster = LocalCluster(
                n_workers=workers,
                threads_per_worker=1,
                processes=True,
                # loopback only; the scheduler's HTTP server on a free port, not a fixed 8787
                # that another local cluster may hold
                host="127.0.0.1",
                dashboard_address="127.0.0.1:0",
                silence_logs=logging.ERROR,
            )
    except Exception as e:
        raise ClusterError(" ".join(f"cannot start a local Dask cluster: {e}".split())) from None
    try:
        client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
    finally:
        cluster.close()


def as_threads_free(
    client: Any, items: Iterable[_T], submit: Callable[[_T], Any]
) -> Generator[tuple[Any, _T], None, None]:
    """``submit(item)`` for each of ``items`` in turn, never more tasks on the cluster than it
    has threads, and yield ``(future, item)`` as each task ends (its result or its error).

    Dask counts a worker's death against every task the scheduler had given that worker,
    the one running and those waiting behind it (dask/distributed#5234); after
    ``allowed-failures`` such deaths a task fails with ``KilledWorker``. With more tasks than
    threads, a participant waiting behind one whose trials kill their worker failed with it.
    With no more tasks than threads, each worker holds the task it runs (the scheduler gives
    a task without dependencies to an idle worker), so a participant is counted only the
    deaths during its own trials. While a dead worker's replacement starts, its task may wait
    on a busy worker; no new task is given until the threads are back. The threads are
    counted again after each task and at least every `POLL_S`, so a worker that joins gets
    work without waiting for a task to end.

    The threads a task held get their next task before ``(future, item)`` is yielded, so they
    do not wait while the caller handles its result. Closing the generator (or an error in
    it, Ctrl-C included) cancels the tasks it gave.
    """
    # written here: Dask has no option to bound a client's tasks on the cluster, and its own
    # `distributed.scheduler.worker-saturation` queues at least one task more per thread
    from distributed import wait

    queue = collections.deque(items)
    running: dict[Any, _T] = {}

    def give() -> None:
        free = max(1, sum(client.nthreads().values())) - len(running)
        while queue and free > 0:
            item = queue.popleft()
            running[submit(item)] = item
            free -= 1

    try:
        give()
        while running:
            try:
                ended, _ = wait(list(running), timeout=POLL_S, return_when="FIRST_COMPLETED")
            except TimeoutError:
                give()
                continue
            finished = [(future, running.pop(future)) for future in ended]
            # the threads these tasks held get their next task before the caller handles
            # the results (a worker elsewhere returns them, and this process stores them)
            give()
            yield from finished
    except BaseException:
        client.cancel(list(running))
        raise


def run_sweep(
    plan: SweepPlan,
    out_dir: str | os.PathLike[str],
    *,
    workers: int = 2,
    scheduler: str | None = None,
    progress: Callable[[int, int], None] | None = None,
    echo: Callable[[str], None] = print,
    runner_factory: Callable[[ProtocolFile, str], Any] | None = None,
    on_stored: Callable[[str, str], None] | None = None,
    client: Any | None = None,
    worker_writes: bool = True,
) -> SweepResult:
    """Run every cohort of ``plan`` into ``out_dir`` on Dask (module docstring).

    The cluster is reached (``scheduler``) or started (``workers``
    processes) before anything is written, so an unreachable scheduler
    changes nothing. ``progress(done, total)`` counts participant tasks;
    ``on_stored(cohort dir, code)`` is told after each participant's trials
    are stored (tests use it). ``runner_factory`` is the dry-run's
    (`study.runtime.dryrun.RunnerFactory`; default the simulated participant
    in PyBullet); it is pickled to the workers. ``client``: a connected
    `distributed.Client` to use instead (`dask_client` makes one).
    ``worker_writes``: workers on this machine write into the cohort
    databases themselves (`LocalWrite`); False: every worker returns its
    results and this process writes them (as for a remote worker).
    """
    from study.runtime import dryrun
    from study.runtime.session import init_study

    started = time.perf_counter()
    out = Path(out_dir)
    resumed = _check_folder(plan, out)
    result = SweepResult(out, [], 0, resumed=resumed)
    with (
        contextlib.nullcontext(client)
        if client is not None
        else dask_client(scheduler, workers, echo)
    ) as client:
        out.mkdir(parents=True, exist_ok=True)
        (out / "sweep.toml").write_text(plan.sweep_text)
        token = write_token(out) if worker_writes else None
        engines: dict[str, Engine] = {}
        #: per cohort, `cohort_state` as last read (after each of its participants is stored)
        states: dict[str, dict[str, int]] = {}
        pending: list[tuple[CohortPlan, str]] = []
        #: per cohort, each participant's completed trials before this run
        completed_at_start: dict[str, dict[str, int]] = {}
        #: trials this process wrote (results returned by workers elsewhere)
        client_stored = 0
        try:
            for _cell, cohort in plan.cohorts:
                folder = out / cohort.rel_dir
                folder.mkdir(parents=True, exist_ok=True)
                target = folder / "protocol.toml"
                if not target.exists() or target.read_text() != cohort.protocol.toml_text:
                    target.write_text(cohort.protocol.toml_text)
                db = folder / "study.db"
                url = storage.resolve_url(str(db))
                if dryrun.has_study(url):
                    dryrun.check_same_study(url, cohort.protocol)
                else:
                    # the study records where its protocol file is: this one, whatever the
                    # working directory (the plan's path is relative to the sweep's folder)
                    init_study(
                        str(db),
                        replace(cohort.protocol, source_path=str(target.resolve())),
                        allow_unbalanced=True,
                        simulated=True,
                    )
                engine = storage.open_engine(str(db))
                engines[cohort.rel_dir] = engine
                left = states[cohort.rel_dir] = cohort_state(engine, cohort.protocol)
                completed_at_start[cohort.rel_dir] = completed_trials(engine)
                dryrun.write_traits(folder / "participants.json", cohort.protocol, list(left))
                pending += [(cohort, code) for code, n in left.items() if n > 0]
            _write_json(out / "manifest.json", plan.manifest(_complete(states)))
            total = len(pending)
            result.tasks = total
            echo(
                f"sweep {plan.name}: {len(plan.cells)} cells x {plan.replicates} replicates,"
                f" {total} participant tasks to run"
                + (
                    f" (resumed; {_n_done(states)} participants already complete)"
                    if resumed
                    else ""
                )
            )
            if progress is not None:
                progress(0, total)

            def submit(task: tuple[CohortPlan, str]) -> Any:
                cohort, code = task
                return client.submit(
                    simulate_participant,
                    cohort.protocol.toml_text,
                    cohort.protocol.source_path,
                    code,
                    runner_factory,
                    None if token is None else local_write(out, cohort.rel_dir, token),
                    key=f"sweep-{plan.base.short_hash}-{cohort.rel_dir}-{code}-{cohort.protocol.short_hash}",
                    pure=False,
                )

            done = 0
            peak: float | None = None
            with contextlib.closing(as_threads_free(client, pending, submit)) as ended:
                for future, (cohort, code) in ended:
                    name = f"{cohort.rel_dir.removeprefix('cells/')} {code}"
                    try:
                        res: ParticipantResult = future.result()
                    except Exception as e:  # KilledWorker after allowed-failures, a task error
                        result.errors[name] = " ".join(f"{type(e).__name__}: {e}".split())
                        echo(f"WARNING: {name}: {result.errors[name]}")
                    else:
                        if res.written is None:  # else a worker here wrote them
                            client_stored += store_participant(engines[cohort.rel_dir], res)
                        result.worker_cpu_s += res.cpu_s
                        if res.peak_rss_mib is not None:
                            peak = max(peak or 0.0, res.peak_rss_mib)
                        if res.error:
                            result.errors[name] = res.error
                            echo(f"WARNING: {name}: {res.error}")
                        if on_stored is not None:
                            on_stored(cohort.rel_dir, code)
                    future.release()
                    done += 1
                    if progress is not None:
                        progress(done, total)
                    # only this participant's state changed (`due` for each of a cohort's
                    # participants after each result would grow with the square of its size)
                    states[cohort.rel_dir].update(
                        cohort_state(engines[cohort.rel_dir], cohort.protocol, [code])
                    )
                    if _done(states[cohort.rel_dir]):
                        _write_json(out / "manifest.json", plan.manifest(_complete(states)))
            result.worker_peak_rss_mib = peak
        finally:
            protocols = {cohort.rel_dir: cohort.protocol for _cell, cohort in plan.cohorts}
            states = {rel: cohort_state(e, protocols[rel]) for rel, e in engines.items()}
            with contextlib.suppress(Exception):
                _write_json(out / "manifest.json", plan.manifest(_complete(states)))
            # the trials completed now, whoever wrote them: also those of a task that failed
            # after its worker here had written some, or of a try on a worker that was lost
            for rel, start in completed_at_start.items():
                result.trials_stored += sum(
                    n - start.get(c, 0) for c, n in completed_trials(engines[rel]).items()
                )
            result.written_by_workers = result.trials_stored - client_stored
            for engine in engines.values():
                engine.dispose()
    for cell, cohort in plan.cohorts:
        left = states.get(cohort.rel_dir, {})
        n_done = sum(1 for n in left.values() if n == 0)
        result.cohorts.append(
            CohortOutcome(
                cell.id,
                cohort.replicate,
                cohort.rel_dir,
                cohort.participants,
                n_done,
                bool(left) and n_done == len(left),
            )
        )
    result.wall_time_s = time.perf_counter() - started
    return result


def _done(left: Mapping[str, int]) -> bool:
    """Whether a cohort's `cohort_state` says every participant is done."""
    return bool(left) and all(n == 0 for n in left.values())


def _complete(states: Mapping[str, Mapping[str, int]]) -> dict[str, bool]:
    return {rel: _done(left) for rel, left in states.items()}


def _n_done(states: Mapping[str, Mapping[str, int]]) -> int:
    return sum(sum(1 for n in left.values() if n == 0) for left in states.values())


def summary_lines(result: SweepResult) -> list[str]:
    """The sweep's closing lines: cohorts complete, trials stored, failures."""
    n = len(result.cohorts)
    complete = sum(c.complete for c in result.cohorts)
    lines = [
        f"{complete} of {n} cohorts complete; {result.trials_stored} trials stored now"
        f" in {result.wall_time_s:.0f} s ({result.tasks} participant tasks"
        + (
            f"; {result.written_by_workers} trials written by the workers on this machine"
            if result.written_by_workers
            else ""
        )
        + ")",
    ]
    for c in result.cohorts:
        if not c.complete:
            lines.append(
                f"  incomplete: {c.rel_dir} ({c.done} of {c.participants} participants done);"
                " run the same command again to resume"
            )
    for name, why in result.errors.items():
        lines.append(f"  failed: {name}: {why}")
    return lines


def sweep_cohort_dirs(out_dir: Path) -> Sequence[Path]:
    """The cohort folders of the sweep in ``out_dir`` (from its manifest)."""
    manifest = json.loads((out_dir / "manifest.json").read_text())
    return [out_dir / c["dir"] for cell in manifest["cells"] for c in cell["cohorts"]]

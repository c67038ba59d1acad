"""Rescue files: an attempt whose database write failed, saved as JSON, and its import.

When `study.record.recorder.TrialRecorder` cannot write an attempt (disk
full, the database gone), it saves the buffer with `write_rescue_file` and
stores the attempt as ``aborted`` with the file's path in
``trials.rescue_path`` (`study.record.database.mark_unsaved`), so the
trial runs again unless the file is imported first. `import_rescue_file`
(``study recover-unsaved FILE --db DB``) turns that aborted attempt into
the completed attempt it was:

- the file must name the database's trial: same id, participant,
  schedule index and attempt (and protocol hash), its samples numbered
  0..n-1 with n the ``n_samples`` it recorded, every row of that trial;
- the trial must be the one whose write failed: ``aborted`` with this
  file as its ``rescue_path`` (or still ``running``, if storing it as
  aborted failed too), with no samples or events stored;
- the trial must not have run again: a later attempt that is running or
  completed refuses the import (the file is not needed); a planned one
  is deleted.

Samples, events (and a ``note`` event saying where they came from) and the
outcome are then written with the content hash in one transaction; a
second import of the same file finds the attempt completed and refuses.
Every refusal is one line (`RescueImportError`, `RescueFileError` for a
file that is not a rescue file).

The file (``RESCUE_FORMAT``) holds ``format``, ``trial_id``,
``participant``, ``schedule_index``, ``attempt``, ``protocol_hash``,
``database`` (what to pass as ``--db``), ``error`` (why the write failed),
``saved_at``, ``final`` (the trials columns the write would have set; times
ISO 8601), ``samples`` (column -> value, `study.record.schema.SAMPLE_COLUMNS`)
and ``events`` (trial_id, t_s, kind, detail).
"""

from __future__ import annotations

import datetime as dt
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import delete, func, insert, select, update
from sqlalchemy.exc import DBAPIError

from study.errors import RescueFileError, RescueImportError, StorageError
from study.record import database
from study.record.schema import (
    EVENT_KINDS,
    OUTCOMES,
    SAMPLE_COLUMN_NAMES,
    Event,
    Participant,
    Sample,
    Trial,
    events_table,
    samples_table,
    trial_content_hash,
    utcnow,
)

#: The ``format`` of a rescue file this release writes and imports.
RESCUE_FORMAT = "ngsc-study rescue 2"

#: The trials columns a completed attempt's ``final`` may set.
_FINAL_KEYS = frozenset(
    {
        "status",
        "outcome",
        "success",
        "duration_s",
        "ended_at",
        "n_samples",
        "achieved_rate_hz",
        "min_rate_hz",
        "overruns",
        "reason",
    }
)
_EVENT_KEYS = frozenset({"trial_id", "t_s", "kind", "detail"})


def _json_value(value: Any) -> Any:
    if isinstance(value, dt.datetime):
        return value.isoformat()
    return value


def write_rescue_file(
    directory: Path,
    trial_id: int,
    *,
    identity: Mapping[str, Any] | None,
    final: Mapping[str, Any],
    samples: Sequence[Mapping[str, Any]],
    events: Sequence[Mapping[str, Any]],
    error: str,
    database_argument: str | None,
) -> Path:
    """Save an attempt that could not be written; the file's path (absolute).

    ``identity`` is `study.record.database.trial_identity` (None if the
    database could not say). Written to a temporary file, synced and renamed,
    so a file with the final name is whole. Raises OSError if it cannot be
    written.
    """
    directory.mkdir(parents=True, exist_ok=True)
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%S%fZ")
    path = (directory / f"trial-{trial_id}-{stamp}.json").resolve()
    ident = dict(identity or {})
    payload = {
        "format": RESCUE_FORMAT,
        "trial_id": trial_id,
        "participant": ident.get("participant"),
        "schedule_index": ident.get("schedule_index"),
        "attempt": ident.get("attempt"),
        "protocol_hash": ident.get("protocol_hash"),
        "database": database_argument,
        "error": error,
        "saved_at": utcnow().isoformat(),
        "final": {k: _json_value(v) for k, v in final.items()},
        "samples": list(samples),
        "events": list(events),
    }
    text = json.dumps(payload, default=str)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


@dataclass(frozen=True)
class RescueFile:
    """A rescue file, read and checked on its own (`read_rescue_file`)."""

    path: Path
    trial_id: int
    participant: str
    schedule_index: int
    attempt: int
    protocol_hash: str | None
    error: str
    final: dict[str, Any]
    samples: list[tuple[Any, ...]]
    events: list[dict[str, Any]]

    @property
    def label(self) -> str:
        who = f"{self.participant} #{self.schedule_index} attempt {self.attempt}"
        return f"trial {self.trial_id} ({who})"


def _int(payload: Mapping[str, Any], key: str, where: str) -> int:
    value = payload.get(key)
    if not isinstance(value, int) or isinstance(value, bool):
        raise RescueFileError(f"{where}: {key} must be an integer, got {value!r}")
    return value


def read_rescue_file(path: str | os.PathLike[str]) -> RescueFile:
    """Read and check a rescue file (module docstring); `RescueFileError` if it is not one.

    `RescueImportError` if it is a rescue file that holds nothing to import
    (an aborted attempt).
    """
    p = Path(path)
    where = str(p)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise RescueFileError(f"{where}: cannot read it ({type(e).__name__}: {e})") from e
    try:
        payload = json.loads(text)
    except json.JSONDecodeError as e:
        raise RescueFileError(f"{where}: not JSON ({e}); is it a rescue file?") from e
    if not isinstance(payload, dict):
        raise RescueFileError(f"{where}: not a rescue file (not a JSON object)")
    if payload.get("format") != RESCUE_FORMAT:
        if "format" not in payload and {"trial_id", "final", "samples"} <= set(payload):
            raise RescueFileError(
                f"{where}: a rescue file of an older ngsc-study, which does not record the"
                " participant, schedule index and attempt, so it cannot be checked against the"
                " database; it is not imported"
            )
        raise RescueFileError(
            f"{where}: not a rescue file (format {payload.get('format')!r}, expected"
            f" {RESCUE_FORMAT!r})"
        )
    trial_id = _int(payload, "trial_id", where)
    if not isinstance(payload.get("participant"), str):
        raise RescueFileError(
            f"{where}: the file does not name its participant (the database could not be read"
            " when it was saved), so it cannot be checked against the database"
        )
    schedule_index = _int(payload, "schedule_index", where)
    attempt = _int(payload, "attempt", where)
    final = payload.get("final")
    samples = payload.get("samples")
    events = payload.get("events")
    if not isinstance(final, dict) or not isinstance(samples, list) or not isinstance(events, list):
        raise RescueFileError(f"{where}: final, samples and events must be an object and lists")
    unknown = set(final) - _FINAL_KEYS
    if unknown:
        raise RescueFileError(f"{where}: final has unknown column(s) {', '.join(sorted(unknown))}")
    label = f"trial {trial_id} ({payload['participant']} #{schedule_index} attempt {attempt})"
    if final.get("status") != "completed":
        raise RescueImportError(
            f"{where}: {label} holds an aborted attempt ({final.get('reason') or 'no reason'});"
            " aborted attempts are not imported: the trial runs again"
        )
    if final.get("outcome") not in OUTCOMES:
        raise RescueFileError(f"{where}: final outcome {final.get('outcome')!r} is not valid")
    if isinstance(final.get("ended_at"), str):
        try:
            final["ended_at"] = dt.datetime.fromisoformat(final["ended_at"])
        except ValueError as e:
            raise RescueFileError(f"{where}: final ended_at is not a time ({e})") from e
    n = final.get("n_samples")
    if n != len(samples):
        raise RescueFileError(
            f"{where}: {label} records n_samples {n!r} but holds {len(samples)} samples"
        )
    rows: list[tuple[Any, ...]] = []
    for step, sample in enumerate(samples):
        if not isinstance(sample, dict) or set(sample) != set(SAMPLE_COLUMN_NAMES):
            raise RescueFileError(f"{where}: sample {step} does not have the samples columns")
        if sample["trial_id"] != trial_id or sample["step"] != step:
            raise RescueFileError(
                f"{where}: sample {step} is trial {sample['trial_id']!r} step"
                f" {sample['step']!r}, expected trial {trial_id} step {step}"
            )
        rows.append(tuple(sample[c] for c in SAMPLE_COLUMN_NAMES))
    for i, event in enumerate(events):
        if not isinstance(event, dict) or set(event) != _EVENT_KEYS:
            raise RescueFileError(f"{where}: event {i} does not have the events columns")
        if event["trial_id"] != trial_id or event["kind"] not in EVENT_KINDS:
            raise RescueFileError(f"{where}: event {i} is not an event of trial {trial_id}")
    return RescueFile(
        path=p,
        trial_id=trial_id,
        participant=payload["participant"],
        schedule_index=schedule_index,
        attempt=attempt,
        protocol_hash=payload.get("protocol_hash"),
        error=str(payload.get("error") or "unknown error"),
        final=final,
        samples=rows,
        events=list(events),
    )


@dataclass(frozen=True)
class ImportedTrial:
    """What `import_rescue_file` stored: the completed attempt and the planned ones it removed."""

    trial_id: int
    participant: str
    schedule_index: int
    attempt: int
    n_samples: int
    n_events: int
    path: Path
    #: ids of the planned re-runs deleted (the trial no longer runs again)
    removed_planned: tuple[int, ...]

    def __str__(self) -> str:
        return (
            f"imported trial {self.trial_id} ({self.participant} #{self.schedule_index} attempt"
            f" {self.attempt}): {self.n_samples} samples, {self.n_events} events from {self.path}"
        )


def import_rescue_file(url: str | os.PathLike[str], path: str | os.PathLike[str]) -> ImportedTrial:
    """Import rescue file ``path`` into database ``url`` as the completed attempt it was.

    Checked first (module docstring); refused with `RescueImportError`
    (one line) on any mismatch or a second import, and `RescueFileError`
    for a file that is not a rescue file. Nothing is written unless all of
    it is.
    """
    rescue = read_rescue_file(path)
    engine = database.open_engine(url)
    try:
        return _import(engine, rescue)
    except DBAPIError as e:
        cause = " ".join(f"{type(e.orig).__name__}: {e.orig}".split())
        raise StorageError(
            f"{rescue.path.name}: the database refused the import ({cause}); nothing was"
            " imported, the file is kept: run the command again once that is fixed"
        ) from e
    finally:
        engine.dispose()


def _import(engine: Any, rescue: RescueFile) -> ImportedTrial:
    name = rescue.path.name
    with engine.begin() as conn:
        before = conn.execute(select(Trial.__table__).where(Trial.id == rescue.trial_id)).first()
        if before is None:
            raise RescueImportError(
                f"{name}: trial {rescue.trial_id} is not in {database.db_argument(engine)}; was"
                f" the file saved for another database (it names {rescue.participant})?"
            )
        # The planned re-runs go first: the transaction then holds the write lock, and
        # everything below reads a state no other writer changes; a refusal rolls it back.
        removed = conn.execute(
            delete(Trial)
            .where(
                Trial.participant_id == before.participant_id,
                Trial.schedule_index == before.schedule_index,
                Trial.attempt > before.attempt,
                Trial.status == "planned",
            )
            .returning(Trial.id)
        ).scalars()
        removed_ids = tuple(int(i) for i in removed)
        row = (
            conn.execute(select(Trial.__table__).where(Trial.id == rescue.trial_id))
            .mappings()
            .one()
        )
        code = conn.execute(
            select(Participant.code).where(Participant.id == row["participant_id"])
        ).scalar_one()
        here = f"{code} #{row['schedule_index']} attempt {row['attempt']}"
        if (code, row["schedule_index"], row["attempt"]) != (
            rescue.participant,
            rescue.schedule_index,
            rescue.attempt,
        ):
            raise RescueImportError(
                f"{name}: the file's {rescue.label} is {here} in this database: not the database"
                " (or not the study) it was saved from; nothing imported"
            )
        if rescue.protocol_hash and row["protocol_hash"] not in (None, rescue.protocol_hash):
            raise RescueImportError(
                f"{name}: {rescue.label} ran under protocol {rescue.protocol_hash[:12]}, the"
                f" database's row under {row['protocol_hash'][:12]}; nothing imported"
            )
        _check_state(name, rescue, row)
        later = conn.execute(
            select(Trial.attempt, Trial.status).where(
                Trial.participant_id == row["participant_id"],
                Trial.schedule_index == row["schedule_index"],
                Trial.attempt > row["attempt"],
                Trial.status.in_(("running", "completed")),
            )
        ).first()
        if later is not None:
            raise RescueImportError(
                f"{name}: {rescue.label} ran again (attempt {later.attempt} is {later.status});"
                " the rescue file is not needed and nothing was imported"
            )
        stored = sum(
            conn.execute(
                select(func.count()).select_from(table).where(table.c.trial_id == rescue.trial_id)
            ).scalar_one()
            for table in (samples_table, events_table)
        )
        if stored:
            raise RescueImportError(
                f"{name}: {rescue.label} already has {stored} samples or events in the database;"
                " nothing imported"
            )
        t_end = max(
            [0.0]
            + [float(e["t_s"]) for e in rescue.events]
            + [float(r[SAMPLE_COLUMN_NAMES.index("t_s")]) for r in rescue.samples]
        )
        note = {
            "trial_id": rescue.trial_id,
            "t_s": t_end,
            "kind": "note",
            "detail": (
                f"imported from rescue file {name} at {utcnow().isoformat(timespec='seconds')}Z;"
                f" the first write failed: {rescue.error}"
            ),
        }
        events = [*rescue.events, note]
        if rescue.samples:
            rows = [dict(zip(SAMPLE_COLUMN_NAMES, r, strict=True)) for r in rescue.samples]
            conn.execute(insert(Sample), rows)
        conn.execute(insert(Event), events)
        values = {k: v for k, v in rescue.final.items() if k != "reason"}
        values["status"] = "completed"
        values["reason"] = None
        values["rescue_path"] = row["rescue_path"] or str(rescue.path.resolve())
        values["content_hash"] = trial_content_hash({**row, **values}, rescue.samples, events)
        conn.execute(update(Trial).where(Trial.id == rescue.trial_id).values(**values))
    return ImportedTrial(
        trial_id=rescue.trial_id,
        participant=code,
        schedule_index=rescue.schedule_index,
        attempt=rescue.attempt,
        n_samples=len(rescue.samples),
        n_events=len(events),
        path=rescue.path,
        removed_planned=removed_ids,
    )


def _check_state(name: str, rescue: RescueFile, row: Mapping[str, Any]) -> None:
    """Refuse unless the row is the attempt whose write failed, not yet imported."""
    status = row["status"]
    saved = row["rescue_path"]
    if status == "completed":
        if saved and Path(saved).name == name:
            raise RescueImportError(f"{name}: {rescue.label} was imported already; nothing to do")
        raise RescueImportError(
            f"{name}: {rescue.label} is completed in the database already; nothing imported"
        )
    if status == "planned":
        raise RescueImportError(
            f"{name}: {rescue.label} is planned in the database, it never failed to be written"
            " there; nothing imported"
        )
    if status == "aborted":
        if not saved:
            raise RescueImportError(
                f"{name}: {rescue.label} was stored as aborted without a rescue file"
                f" ({row['reason']}); this file is not the attempt the database knows; nothing"
                " imported"
            )
        if Path(saved).name != name:
            raise RescueImportError(
                f"{name}: {rescue.label}'s rescue file is {saved}, not this one; nothing imported"
            )

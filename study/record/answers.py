"""Questionnaire answers and station states in the database: written once, read by the dashboard.

`store_response` writes one answered questionnaire (``responses`` and its
``response_items``, `study.record.schema`) in one transaction, and only
once per participant, instrument and occasion: a second submit of the same
occasion stores nothing and says so (`Stored.created` False), whichever
process or web request sends it. Values are validated by the caller
(`study.runtime.questionnaires`, which knows the instruments); this module
stores what it is given.

`set_station` records what a station is doing now (``stations``, one row
per station name, overwritten), `station_states` reads them all.
"""

from __future__ import annotations

import datetime as dt
import os
import socket
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Engine, insert, select, update
from sqlalchemy.exc import IntegrityError

from study.record.schema import (
    QUESTIONNAIRE_AFTER,
    RESPONSE_SOURCES,
    STATION_STATES,
    Participant,
    Response,
    ResponseItem,
    StationState,
    utcnow,
)


@dataclass(frozen=True)
class Occasion:
    """When a questionnaire is asked: its key (unique per participant and instrument) and context.

    ``key`` is ``trial:<schedule_index>``, ``block:<set>:<block>``,
    ``set:<set>`` or ``session`` (`occasion_key`).
    """

    after: str
    set_index: int | None = None
    block_index: int | None = None
    #: the completed trial it follows (the last of its block or set)
    schedule_index: int | None = None
    trial_id: int | None = None
    #: the mode it is about (``trial`` and ``block``)
    method: str | None = None
    method_label: str | None = None

    @property
    def key(self) -> str:
        return occasion_key(self.after, self.set_index, self.block_index, self.schedule_index)


def occasion_key(
    after: str, set_index: int | None, block_index: int | None, schedule_index: int | None
) -> str:
    """The occasion's key (`Occasion`)."""
    if after == "trial":
        return f"trial:{schedule_index}"
    if after == "block":
        return f"block:{set_index}:{block_index}"
    if after == "set":
        return f"set:{set_index}"
    if after == "session":
        return "session"
    raise ValueError(f"after must be one of {', '.join(QUESTIONNAIRE_AFTER)}, got {after!r}")


@dataclass(frozen=True)
class Stored:
    """What `store_response` did: the response's id, and whether this call created it."""

    response_id: int
    created: bool


def store_response(
    engine: Engine,
    *,
    participant: str,
    instrument: str,
    occasion: Occasion,
    kind: str,
    scale: str,
    items: Sequence[tuple[str, float, str | None]],
    score: float | None,
    source: str,
    protocol_hash: str,
    submitted_at: dt.datetime | None = None,
) -> Stored:
    """Store one answered questionnaire once (module docstring).

    ``items`` are (item, value, method) rows (`study.record.schema`'s
    ``response_items``). ``submitted_at`` is when it was answered (default
    now; a sweep stores its worker's answers with the worker's time).
    Raises `KeyError` for an unknown participant, `ValueError` for a source
    outside `RESPONSE_SOURCES`.
    """
    if source not in RESPONSE_SOURCES:
        raise ValueError(f"source must be one of {', '.join(RESPONSE_SOURCES)}, got {source!r}")
    key = occasion.key
    with engine.begin() as conn:
        pid = conn.execute(select(Participant.id).where(Participant.code == participant)).scalar()
        if pid is None:
            raise KeyError(f"no participant {participant!r} in this study")
        existing = _existing(conn, pid, instrument, key)
        if existing is not None:
            return Stored(existing, False)
        try:
            with conn.begin_nested():
                rid = conn.execute(
                    insert(Response)
                    .values(
                        participant_id=pid,
                        instrument=instrument,
                        occasion=key,
                        after=occasion.after,
                        set_index=occasion.set_index,
                        block_index=occasion.block_index,
                        schedule_index=occasion.schedule_index,
                        trial_id=occasion.trial_id,
                        method=occasion.method,
                        method_label=occasion.method_label,
                        kind=kind,
                        scale=scale,
                        score=score,
                        source=source,
                        protocol_hash=protocol_hash,
                        submitted_at=utcnow() if submitted_at is None else submitted_at,
                    )
                    .returning(Response.id)
                ).scalar_one()
                if items:
                    conn.execute(
                        insert(ResponseItem),
                        [
                            {"response_id": rid, "item": i, "value": float(v), "method": m}
                            for i, v, m in items
                        ],
                    )
        except IntegrityError:
            # another process stored the same occasion between the check and the insert
            existing = _existing(conn, pid, instrument, key)
            if existing is None:
                raise
            return Stored(existing, False)
    return Stored(int(rid), True)


def _existing(conn: Any, participant_id: int, instrument: str, key: str) -> int | None:
    value = conn.execute(
        select(Response.id).where(
            Response.participant_id == participant_id,
            Response.instrument == instrument,
            Response.occasion == key,
        )
    ).scalar()
    return None if value is None else int(value)


def answered(engine: Engine, participant: str) -> set[tuple[str, str]]:
    """The (instrument, occasion key) pairs ``participant`` has answered."""
    with engine.connect() as conn:
        rows = conn.execute(
            select(Response.instrument, Response.occasion)
            .join(Participant, Participant.id == Response.participant_id)
            .where(Participant.code == participant)
        ).all()
    return {(str(i), str(o)) for i, o in rows}


def response_items(engine: Engine, response_id: int) -> dict[str, float]:
    """The item -> value of one stored response."""
    with engine.connect() as conn:
        rows = conn.execute(
            select(ResponseItem.item, ResponseItem.value).where(
                ResponseItem.response_id == response_id
            )
        ).all()
    return {str(i): float(v) for i, v in rows}


def set_station(engine: Engine, name: str, state: str, **fields: Any) -> None:
    """Record what station ``name`` is doing now (one row per station, overwritten).

    ``fields`` are other ``stations`` columns (participant, trial_id,
    schedule_index, schedule_length, method_label, environment, rate_hz,
    detail, started_at); the ones not given keep their stored value, except
    ``rate_hz`` and ``detail``, which belong to the state they were given with
    and are cleared by a new one.
    """
    if state not in STATION_STATES:
        raise ValueError(f"state must be one of {', '.join(STATION_STATES)}, got {state!r}")
    known = set(StationState.__table__.columns.keys()) - {"name", "host", "pid", "updated_at"}
    unknown = set(fields) - known
    if unknown:
        raise ValueError(f"unknown station fields: {', '.join(sorted(unknown))}")
    values: dict[str, Any] = {
        "state": state,
        "host": socket.gethostname()[:255],
        "pid": os.getpid(),
        "updated_at": utcnow(),
        "rate_hz": None,
        "detail": "",
        **fields,
    }
    with engine.begin() as conn:
        done = conn.execute(
            update(StationState).where(StationState.name == name).values(**values)
        ).rowcount
        if not done:
            conn.execute(insert(StationState).values(name=name, **values))


def station_states(engine: Engine) -> list[dict[str, Any]]:
    """Every station's row, by name."""
    with engine.connect() as conn:
        rows = conn.execute(select(StationState).order_by(StationState.name)).mappings().all()
    return [dict(r) for r in rows]


def station_age_s(row: Mapping[str, Any], now: dt.datetime | None = None) -> float:
    """Seconds since a station's row was last written."""
    updated: dt.datetime = row["updated_at"]
    return ((now or utcnow()) - updated).total_seconds()

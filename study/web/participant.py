"""The participant's side of ``study serve``: who is at a station, what is due, what was posted.

A station's page knows only its station's name. The ``stations`` row of
that name (written by the station's session, `study.record.answers.set_station`)
names the participant there now; the questionnaire shown is the first one
due for that participant (`study.runtime.questionnaires.due`, under the
protocol it runs under). No request names a participant, so no page can
show another participant's data. While the station runs a trial nothing
is shown (the participant is using the joystick).

A posted form is turned into the answer `study.runtime.questionnaires.submit`
takes (`answer_from_form`): a scale's fields ``item_<id>`` as numbers, a
ranking's fields ``rank_1`` .. ``rank_k`` as the modes' labels, most liked
first. What cannot be read (not a number, a field no form has, a rank not
chosen) is listed beside what the instrument refuses (`check_answer`), one
message each, and nothing is stored.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from study.config.protocol import ProtocolFile
from study.record import database as storage
from study.record.schema import StationState
from study.runtime.questionnaires import Due, check_answer, due
from study.runtime.session import current_protocol_hash
from study.web.protocols import Protocols

#: what a station may be called in an address (``study run --station``; a host name fits)
STATION_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
#: the form's own fields beside the answers
HIDDEN_FIELDS = ("instrument", "occasion", "csrf")
#: a scale item with at most this many values is a row of radio buttons, else a slider
MAX_RADIOS = 21
#: the longest text read as a number
_MAX_NUMBER_TEXT = 32


@dataclass(frozen=True)
class AtStation:
    """A station's row as the participant's page reads it (None: no such row, or no one)."""

    name: str
    state: str | None
    participant: str | None


def at_station(engine: Engine, name: str) -> AtStation:
    """Who is at station ``name`` and what it does, from its ``stations`` row."""
    table = StationState.__table__
    with engine.connect() as conn:
        row = conn.execute(
            select(table.c.state, table.c.participant).where(table.c.name == name)
        ).first()
    if row is None:
        return AtStation(name, None, None)
    return AtStation(
        name, str(row.state), None if row.participant is None else str(row.participant)
    )


def current_protocol(engine: Engine, protocols: Protocols, code: str) -> ProtocolFile:
    """The protocol ``code`` runs under now, as its session reads it."""
    with Session(engine) as session:
        participant = storage.get_participant(session, code)
        protocol_hash = current_protocol_hash(session, participant)
    return protocols.get(protocol_hash)


@dataclass(frozen=True)
class Asked:
    """What a station's page shows: the questionnaire due there now (None: please wait)."""

    station: AtStation
    item: Due | None = None
    pf: ProtocolFile | None = None


def asked_now(engine: Engine, protocols: Protocols, name: str) -> Asked:
    """The questionnaire due now for the participant at station ``name`` (module docstring)."""
    station = at_station(engine, name)
    if station.participant is None or station.state in (None, "trial"):
        return Asked(station)
    pf = current_protocol(engine, protocols, station.participant)
    items = due(engine, pf, station.participant)
    return Asked(station, items[0] if items else None, pf)


def answer_from_form(item: Due, fields: Iterable[tuple[str, Any]]) -> tuple[Any, list[str]]:
    """The answer the posted ``fields`` give to ``item`` and what in them cannot be read.

    The answer is what `submit` takes (module docstring); a field left empty
    is left out, so that the instrument's check says it was not answered.
    """
    problems: list[str] = []
    given: dict[str, str] = {}
    for key, value in fields:
        if key in HIDDEN_FIELDS:
            continue
        if not isinstance(value, str):
            problems.append(f"{key}: must be text, not a file")
            continue
        if key in given:
            problems.append(f"{key}: given more than once")
            continue
        given[key] = value.strip()
    if item.instrument.kind == "ranking":
        ranks = [f"rank_{r}" for r in range(1, len(item.labels) + 1)]
        problems += [f"unexpected field {key!r}" for key in given if key not in ranks]
        order: list[str] = []
        for r, key in enumerate(ranks, start=1):
            label = given.get(key, "")
            if label:
                order.append(label)
            else:
                problems.append(f"rank {r}: choose a mode")
        return order, problems
    values: dict[str, float] = {}
    for key, text in given.items():
        if not key.startswith("item_"):
            problems.append(f"unexpected field {key!r}")
            continue
        item_id = key.removeprefix("item_")
        if not text:
            continue
        try:
            if len(text) > _MAX_NUMBER_TEXT:
                raise ValueError(text)
            values[item_id] = float(text)
        except ValueError:
            shown = text if len(text) <= _MAX_NUMBER_TEXT else text[:_MAX_NUMBER_TEXT] + "..."
            problems.append(f"{item_id}: must be a number, got {shown!r}")
    return values, problems


def problems_of(item: Due, answer: Any, read_problems: list[str]) -> list[str]:
    """Every reason the posted answer is refused: what could not be read, then the instrument's."""
    if item.instrument.kind == "ranking" and read_problems:
        return read_problems  # a rank not chosen: the check would only say the same again
    unreadable = {p.split(":", 1)[0] for p in read_problems}
    checked = [p for p in check_answer(item, answer) if p.split(":", 1)[0] not in unreadable]
    return read_problems + checked


def shown_problems(item: Due, problems: list[str]) -> tuple[list[str], set[str]]:
    """The messages as the participant reads them (items by their text) and the items concerned."""
    texts = {i.id: i.text for i in item.instrument.items}
    shown: list[str] = []
    marked: set[str] = set()
    for problem in problems:
        key, sep, rest = problem.partition(": ")
        if sep and key in texts:
            shown.append(f"\u201c{texts[key]}\u201d {rest}")
            marked.add(key)
        else:
            shown.append(problem)
    return shown, marked

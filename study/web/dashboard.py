"""What the experimenter's dashboard shows, read from the study database in a few Core queries.

`read_dashboard` gives one `Dashboard`: the page renders it, ``/api/status``
sends it as JSON (`Dashboard.as_json`). Everything is SQLAlchemy Core
(``select`` on the tables of `study.record.schema`), so SQLite and
PostgreSQL give the same answer; a read is about ten statements whatever
the study's size, none of them over the samples.

- **participants**: per participant its practice and scheduled trials
  completed out of those scheduled (aborted attempts are not scheduled
  trials; the attempt that replaced one is), the next trial's schedule
  index, aborted attempts, a running one, and its questionnaires answered
  and due now (`study.runtime.questionnaires.occasions` of its trials under
  the protocol it was scheduled under, less those answered);
- **stations** (``stations``): what each station's session last wrote,
  the running trial's method label *and* method (this page is the
  experimenter's), environment, loop rate, and the seconds since the row
  was written;
- **aborted attempts** with their reasons, latest first (`ABORTED_SHOWN`
  of them, and how many there are);
- **warnings**: a station in a trial whose row is older than `STALE_AFTER_S`
  (its session stopped writing: crashed, frozen, or its database link is
  down), a running trial's loop rate under `SLOW_FRACTION` of the
  protocol's control rate, completed trials whose lowest one-second rate
  (``min_rate_hz``) was under it, a protocol this installation cannot read.

Times are naive UTC, as stored; the JSON writes them in ISO 8601.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import threading
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, cast

from sqlalchemy import Engine, func, select

from study.config.protocol import ProtocolFile
from study.config.questionnaires import Instrument
from study.errors import StorageError
from study.record.answers import Occasion
from study.record.schema import (
    Participant,
    Response,
    StationState,
    Study,
    Trial,
    utcnow,
)
from study.runtime.questionnaires import occasions
from study.runtime.trial_loop import SLOW_FRACTION
from study.web.protocols import Protocols

#: a station in a trial whose row is older than this (s) is flagged: its session stopped writing
STALE_AFTER_S = 5.0
#: how many aborted attempts and slow trials are listed (all are counted)
ABORTED_SHOWN = 50
SLOW_SHOWN = 20


@dataclass(frozen=True)
class StationView:
    """One station's row, with the running trial's method and the warnings about it."""

    name: str
    state: str
    participant: str | None
    host: str
    pid: int
    trial_id: int | None
    schedule_index: int | None
    schedule_length: int | None
    method_label: str | None
    #: the running trial's method (``trials.method`` of ``trial_id``)
    method: str | None
    environment: str | None
    rate_hz: float | None
    #: the control rate the trial should run at (its ``control_rate_hz``, else its protocol's)
    control_rate_hz: float | None
    detail: str
    started_at: dt.datetime | None
    updated_at: dt.datetime
    #: seconds since the row was written, and since the trial started
    age_s: float
    running_s: float | None
    stale: bool
    slow: bool


@dataclass(frozen=True)
class ParticipantView:
    """One participant's progress."""

    code: str
    simulated: bool
    practice_completed: int
    practice_scheduled: int
    completed: int
    scheduled: int
    #: the schedule index of its next trial to run (None: every trial completed)
    next_index: int | None
    aborted_attempts: int
    running: int
    answered: int
    #: questionnaires due now (None: its protocol cannot be read here)
    due: int | None
    #: the title of the first one due
    next_due: str | None


@dataclass(frozen=True)
class AbortedView:
    """An aborted attempt and its reason."""

    code: str
    schedule_index: int
    attempt: int
    method_label: str
    method: str
    environment: str
    ended_at: dt.datetime | None
    reason: str


@dataclass(frozen=True)
class SlowView:
    """A completed trial whose loop ran under `SLOW_FRACTION` of its rate over some second."""

    code: str
    schedule_index: int
    attempt: int
    method_label: str
    method: str
    min_rate_hz: float
    control_rate_hz: float


@dataclass(frozen=True)
class Dashboard:
    """Everything the dashboard shows, read at ``now`` (module docstring)."""

    study_name: str
    protocol_hash: str
    now: dt.datetime
    stations: list[StationView]
    participants: list[ParticipantView]
    aborted: list[AbortedView]
    aborted_total: int
    slow: list[SlowView]
    slow_total: int
    warnings: list[str] = field(default_factory=list)

    @property
    def answered_total(self) -> int:
        return sum(p.answered for p in self.participants)

    @property
    def due_total(self) -> int:
        return sum(p.due or 0 for p in self.participants)

    def as_json(self) -> dict[str, Any]:
        """The dashboard as JSON-ready values (times in ISO 8601, naive UTC)."""

        def plain(value: Any) -> Any:
            if isinstance(value, dt.datetime):
                return value.isoformat()
            if isinstance(value, dict):
                return {k: plain(v) for k, v in value.items()}
            if isinstance(value, list):
                return [plain(v) for v in value]
            return value

        out = plain(dataclasses.asdict(self))
        out["answered_total"] = self.answered_total
        out["due_total"] = self.due_total
        return cast(dict[str, Any], out)


def _station_rows(conn: Any) -> list[Any]:
    s, t = StationState.__table__, Trial.__table__
    return list(
        conn.execute(
            select(s, t.c.method.label("trial_method"), t.c.control_rate_hz.label("trial_rate_hz"))
            .select_from(s.outerjoin(t, t.c.id == s.c.trial_id))
            .order_by(s.c.name)
        ).all()
    )


def _stations(
    rows: list[Any],
    now: dt.datetime,
    rate_of_protocol: dict[str, float],
    protocol_of: dict[str, str],
) -> list[StationView]:
    out = []
    for r in rows:
        in_trial = r.state == "trial"
        age = (now - r.updated_at).total_seconds()
        rate = r.trial_rate_hz
        if rate is None and r.participant is not None:
            rate = rate_of_protocol.get(protocol_of.get(r.participant, ""))
        slow = (
            in_trial
            and r.rate_hz is not None
            and rate is not None
            and r.rate_hz < SLOW_FRACTION * rate
        )
        out.append(
            StationView(
                name=r.name,
                state=r.state,
                participant=r.participant,
                host=r.host,
                pid=r.pid,
                trial_id=r.trial_id if in_trial else None,
                schedule_index=r.schedule_index,
                schedule_length=r.schedule_length,
                method_label=r.method_label if in_trial else None,
                method=r.trial_method if in_trial else None,
                environment=r.environment if in_trial else None,
                rate_hz=r.rate_hz,
                control_rate_hz=rate,
                detail=r.detail or "",
                started_at=r.started_at,
                updated_at=r.updated_at,
                age_s=age,
                running_s=(now - r.started_at).total_seconds()
                if in_trial and r.started_at is not None
                else None,
                stale=in_trial and age > STALE_AFTER_S,
                slow=bool(slow),
            )
        )
    return out


class OccasionCache:
    """Each participant's questionnaire occasions, computed again only when its trials change.

    A dashboard polled every second would otherwise walk every trial of the
    study each time; the key is the protocol's hash and the participant's
    live trials as read (id, status and the rest of what `occasions` reads).
    """

    def __init__(self) -> None:
        self._cached: dict[int, tuple[Any, list[tuple[Instrument, Occasion]]]] = {}
        self._lock = threading.Lock()

    def occasions(
        self, participant_id: int, pf: ProtocolFile, trials: list[Any]
    ) -> list[tuple[Instrument, Occasion]]:
        key = (pf.hash, tuple(tuple(t) for t in trials))
        with self._lock:
            hit = self._cached.get(participant_id)
        if hit is not None and hit[0] == key:
            return hit[1]
        # `occasions` reads only the columns selected in ``read_dashboard``'s ``live``
        found = occasions(pf, cast(Sequence[Trial], trials))
        with self._lock:
            self._cached[participant_id] = (key, found)
        return found


def read_dashboard(
    engine: Engine,
    protocols: Protocols,
    now: dt.datetime | None = None,
    cache: OccasionCache | None = None,
) -> Dashboard:
    """The dashboard of the study in ``engine`` at ``now`` (default: the current UTC time).

    ``cache`` keeps each participant's occasions between reads (`OccasionCache`).
    """
    cache = cache or OccasionCache()
    p, t, r = Participant.__table__, Trial.__table__, Response.__table__
    st = Study.__table__
    with engine.connect() as conn:
        study = conn.execute(
            select(st.c.name, st.c.protocol_hash).order_by(st.c.id).limit(1)
        ).first()
        if study is None:
            raise StorageError("the database holds no study; run `study init`")
        people = conn.execute(
            select(p.c.id, p.c.code, p.c.simulated, p.c.protocol_hash).order_by(p.c.code)
        ).all()
        tallies = conn.execute(
            select(
                t.c.participant_id,
                t.c.status,
                t.c.practice,
                func.count().label("n"),
                func.min(t.c.schedule_index).label("first"),
            ).group_by(t.c.participant_id, t.c.status, t.c.practice)
        ).all()
        live = conn.execute(
            select(
                t.c.participant_id,
                t.c.id,
                t.c.schedule_index,
                t.c.set_index,
                t.c.block_index,
                t.c.method,
                t.c.method_label,
                t.c.practice,
                t.c.status,
            )
            .where(t.c.status != "aborted")
            .order_by(t.c.participant_id, t.c.schedule_index)
        ).all()
        answered_rows = conn.execute(select(r.c.participant_id, r.c.instrument, r.c.occasion)).all()
        aborted_total = conn.execute(
            select(func.count()).select_from(t).where(t.c.status == "aborted")
        ).scalar_one()
        aborted_rows = conn.execute(
            select(
                p.c.code,
                t.c.schedule_index,
                t.c.attempt,
                t.c.method_label,
                t.c.method,
                t.c.environment,
                t.c.ended_at,
                t.c.reason,
            )
            .join(p, p.c.id == t.c.participant_id)
            .where(t.c.status == "aborted")
            .order_by(t.c.ended_at.desc().nulls_last(), t.c.id.desc())
            .limit(ABORTED_SHOWN)
        ).all()
        slow_where = (
            (t.c.status == "completed")
            & t.c.min_rate_hz.is_not(None)
            & t.c.control_rate_hz.is_not(None)
            & (t.c.min_rate_hz < SLOW_FRACTION * t.c.control_rate_hz)
        )
        slow_total = conn.execute(
            select(func.count()).select_from(t).where(slow_where)
        ).scalar_one()
        slow_rows = conn.execute(
            select(
                p.c.code,
                t.c.schedule_index,
                t.c.attempt,
                t.c.method_label,
                t.c.method,
                t.c.min_rate_hz,
                t.c.control_rate_hz,
            )
            .join(p, p.c.id == t.c.participant_id)
            .where(slow_where)
            .order_by(t.c.ended_at.desc().nulls_last(), t.c.id.desc())
            .limit(SLOW_SHOWN)
        ).all()
        station_rows = _station_rows(conn)
        now = now or utcnow()
    warnings: list[str] = []
    protocol_of = {str(row.code): str(row.protocol_hash) for row in people}
    rate_of_protocol: dict[str, float] = {}
    parsed: dict[str, ProtocolFile] = {}
    for phash in sorted(set(protocol_of.values())):
        try:
            pf = protocols.get(phash)
        except StorageError as e:
            warnings.append(f"protocol {phash[:12]}: {e}; its questionnaires due are not counted")
            continue
        parsed[phash] = pf
        rate_of_protocol[phash] = pf.protocol.timing.control_rate_hz
    stations = _stations(station_rows, now, rate_of_protocol, protocol_of)

    counts: dict[int, dict[tuple[str, bool], int]] = defaultdict(dict)
    next_index: dict[int, int] = {}
    for row in tallies:
        counts[row.participant_id][(row.status, bool(row.practice))] = int(row.n)
        if row.status in ("planned", "running"):
            first = int(row.first)
            next_index[row.participant_id] = min(next_index.get(row.participant_id, first), first)
    trials_of: dict[int, list[Any]] = defaultdict(list)
    for trial_row in live:
        trials_of[trial_row.participant_id].append(trial_row)
    answered_of: dict[int, set[tuple[str, str]]] = defaultdict(set)
    for answer in answered_rows:
        answered_of[answer.participant_id].add((str(answer.instrument), str(answer.occasion)))

    participants = []
    for person in people:
        c = counts.get(person.id, {})

        def n(status: str, practice: bool, c: dict[tuple[str, bool], int] = c) -> int:
            return c.get((status, practice), 0)

        done = answered_of.get(person.id, set())
        scheduled_under = parsed.get(person.protocol_hash)
        due: int | None = None
        next_due: str | None = None
        if scheduled_under is not None:
            asked = cache.occasions(person.id, scheduled_under, trials_of.get(person.id, []))
            pending = [
                (instrument, occasion)
                for instrument, occasion in asked
                if (instrument.id, occasion.key) not in done
            ]
            due = len(pending)
            if pending:
                instrument, occasion = pending[0]
                label = occasion.method_label
                next_due = f"{instrument.title}: {label}" if label else instrument.title
        participants.append(
            ParticipantView(
                code=person.code,
                simulated=bool(person.simulated),
                practice_completed=n("completed", True),
                practice_scheduled=sum(n(s, True) for s in ("completed", "planned", "running")),
                completed=n("completed", False),
                scheduled=sum(n(s, False) for s in ("completed", "planned", "running")),
                next_index=next_index.get(person.id),
                aborted_attempts=n("aborted", True) + n("aborted", False),
                running=n("running", True) + n("running", False),
                answered=len(done),
                due=due,
                next_due=next_due,
            )
        )

    for s in stations:
        if s.stale:
            warnings.append(
                f"station {s.name}: in a trial, but its last update was {s.age_s:.0f} s ago"
                " (is its session still running?)"
            )
        if s.slow and s.rate_hz is not None and s.control_rate_hz is not None:
            warnings.append(
                f"station {s.name}: the loop runs at {s.rate_hz:.1f} Hz, under"
                f" {SLOW_FRACTION:.0%} of {s.control_rate_hz:g} Hz"
            )
    slow = [
        SlowView(
            row.code,
            row.schedule_index,
            row.attempt,
            row.method_label,
            row.method,
            float(row.min_rate_hz),
            float(row.control_rate_hz),
        )
        for row in slow_rows
    ]
    if slow_total:
        warnings.append(
            f"{slow_total} completed trial{'s' if slow_total != 1 else ''} ran under"
            f" {SLOW_FRACTION:.0%} of the control rate over some second (listed below)"
        )
    return Dashboard(
        study_name=str(study.name),
        protocol_hash=str(study.protocol_hash),
        now=now,
        stations=stations,
        participants=participants,
        aborted=[
            AbortedView(
                row.code,
                row.schedule_index,
                row.attempt,
                row.method_label,
                row.method,
                row.environment,
                row.ended_at,
                row.reason or "",
            )
            for row in aborted_rows
        ],
        aborted_total=int(aborted_total),
        slow=slow,
        slow_total=int(slow_total),
        warnings=warnings,
    )

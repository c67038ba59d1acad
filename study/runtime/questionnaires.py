"""Which questionnaire is due when, how an answer is checked and stored, and who answers.

The protocol's ``[questionnaires]`` (`study.config.questionnaires`) says
after which part of the session each instrument is asked. `due` turns that
and the participant's trials into the questionnaires due now, in order:
those of every completed trial, block, set and session that has no answer
yet. It is computed from the database, so a session stopped between a
trial and its questionnaire asks it first when it resumes.

`submit` checks an answer against its instrument (every item answered, in
range and on its step; a ranking holds each mode's label once) and stores
it once (`study.record.answers.store_response`): the web page, the
terminal and the simulated participants all go through it.

An `Asker` answers a due questionnaire during `study run`:
`TerminalAsker` prompts at the experimenter's terminal, `BrowserAsker`
shows it on the station's participant page (``study serve``) and waits for
the answer, and the dry-run's simulated participants answer from their
traits (`study.participants.answers`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from study.config.protocol import ProtocolFile
from study.config.questionnaires import Instrument
from study.errors import QuestionnaireError
from study.record import answers as store
from study.record.answers import Occasion, Stored
from study.record.schema import Participant, Trial


@dataclass(frozen=True)
class Due:
    """A questionnaire due now: what to ask, on which occasion, and the modes a ranking ranks."""

    participant: str
    instrument: Instrument
    occasion: Occasion
    #: the labels of the study's modes, in the order they are offered (a ranking's choices)
    labels: tuple[str, ...]

    @property
    def key(self) -> tuple[str, str]:
        return (self.instrument.id, self.occasion.key)

    def title(self) -> str:
        """What the participant reads as the questionnaire's heading (a mode's label, no method)."""
        label = self.occasion.method_label
        return f"{self.instrument.title}: {label}" if label else self.instrument.title


def occasions(pf: ProtocolFile, trials: Sequence[Trial]) -> list[tuple[Instrument, Occasion]]:
    """Every (instrument, occasion) the protocol asks about ``trials`` that are completed.

    ``trials`` are the participant's live attempts (one per scheduled trial,
    `study.record.database.live_trials`); the result follows the schedule,
    and at one trial the protocol's order of ``ask``.
    """
    q = pf.protocol.questionnaires
    if q is None or not q.ask:
        return []
    scheduled = [t for t in trials if not t.practice]
    if not scheduled:
        return []
    last_of_block: dict[tuple[int, int], int] = {}
    last_of_set: dict[int, int] = {}
    for t in scheduled:
        last_of_block[(t.set_index, t.block_index)] = max(
            last_of_block.get((t.set_index, t.block_index), 0), t.schedule_index
        )
        last_of_set[t.set_index] = max(last_of_set.get(t.set_index, 0), t.schedule_index)
    last = max(t.schedule_index for t in scheduled)
    out: list[tuple[Instrument, Occasion]] = []
    for t in scheduled:
        if t.status != "completed":
            continue
        for ask in q.ask:
            instrument = q.instrument(ask.instrument)
            in_set = ask.in_set(t.set_index, pf.protocol.design.sets)
            occasion: Occasion | None = None
            if ask.after == "trial" and in_set:
                occasion = Occasion(
                    "trial", t.set_index, t.block_index, t.schedule_index, t.id, t.method,
                    t.method_label,
                )  # fmt: skip
            elif ask.after == "block" and in_set:
                if last_of_block[(t.set_index, t.block_index)] == t.schedule_index:
                    occasion = Occasion(
                        "block", t.set_index, t.block_index, t.schedule_index, t.id, t.method,
                        t.method_label,
                    )  # fmt: skip
            elif ask.after == "set" and in_set:
                if last_of_set[t.set_index] == t.schedule_index:
                    occasion = Occasion("set", t.set_index, None, t.schedule_index, t.id)
            elif ask.after == "session" and t.schedule_index == last:
                occasion = Occasion("session")
            if occasion is not None:
                out.append((instrument, occasion))
    return out


def mode_labels(pf: ProtocolFile) -> tuple[str, ...]:
    """The modes' labels in the design's method order (what a ranking offers)."""
    return tuple(pf.protocol.labels[m] for m in pf.protocol.design.methods)


def due(engine: Engine, pf: ProtocolFile, participant: str) -> list[Due]:
    """The questionnaires ``participant`` has to answer now, in order (module docstring)."""
    if pf.protocol.questionnaires is None:
        return []
    with Session(engine) as session:
        pid = session.scalar(select(Participant.id).where(Participant.code == participant))
        if pid is None:
            raise QuestionnaireError(f"no participant {participant!r} in this study")
        trials = list(
            session.scalars(
                select(Trial)
                .where(Trial.participant_id == pid, Trial.status != "aborted")
                .order_by(Trial.schedule_index)
            )
        )
        session.expunge_all()
    done = store.answered(engine, participant)
    labels = mode_labels(pf)
    return [
        Due(participant, instrument, occasion, labels)
        for instrument, occasion in occasions(pf, trials)
        if (instrument.id, occasion.key) not in done
    ]


def check_answer(item: Due, answer: Any) -> list[str]:
    """Why ``answer`` is not an answer to ``item`` (empty: it is)."""
    return item.instrument.problems(answer, list(item.labels))


def submit(
    engine: Engine,
    pf: ProtocolFile,
    item: Due,
    answer: Any,
    source: str,
) -> Stored:
    """Check ``answer`` and store it once (module docstring).

    A scale's answer is ``{item id: value}``; a ranking's the labels, most
    preferred first. Raises `QuestionnaireError` naming every problem.
    """
    problems = check_answer(item, answer)
    if problems:
        raise QuestionnaireError(
            f"{item.instrument.id} ({item.occasion.key}): " + "; ".join(problems)
        )
    instrument = item.instrument
    rows: list[tuple[str, float, str | None]]
    if instrument.kind == "ranking":
        by_label = {pf.protocol.labels[m]: m for m in pf.protocol.design.methods}
        rows = [(label, float(rank + 1), by_label[label]) for rank, label in enumerate(answer)]
        score = None
    else:
        values = {k: float(v) for k, v in answer.items()}
        rows = [(i.id, values[i.id], None) for i in instrument.items]
        score = instrument.score_of(values)
    return store.store_response(
        engine,
        participant=item.participant,
        instrument=instrument.id,
        occasion=item.occasion,
        kind=instrument.kind,
        scale=instrument.scale,
        items=rows,
        score=score,
        source=source,
        protocol_hash=pf.hash,
    )


#: what `Asker.ask` returns when the answer was stored by another process (the web page)
ANSWERED_ELSEWHERE = object()


class Asker(Protocol):
    """Who answers a due questionnaire during a session (module docstring)."""

    #: ``responses.source`` of its answers: browser, terminal or simulated
    source: str

    def ask(self, item: Due) -> Any:
        """The answer to ``item`` (a scale's ``{item: value}``, a ranking's labels).

        Or `ANSWERED_ELSEWHERE`: another process stored it (`BrowserAsker`).
        """
        ...


def ask_due(
    engine: Engine,
    pf: ProtocolFile,
    participant: str,
    asker: Asker,
    on_asked: Callable[[Due, Stored], None] | None = None,
) -> int:
    """Ask every questionnaire due now, store each answer; the number stored.

    An answer the instrument refuses is asked again (`TerminalAsker` says
    why); one already stored (another process answered the same occasion)
    counts as answered.
    """
    stored = 0
    for item in due(engine, pf, participant):
        while True:
            answer = asker.ask(item)
            if answer is ANSWERED_ELSEWHERE:
                result = Stored(-1, True)
                break
            try:
                result = submit(engine, pf, item, answer, asker.source)
            except QuestionnaireError as e:
                if asker.source == "simulated":
                    raise
                tell = getattr(asker, "refused", None)
                if tell is not None:
                    tell(str(e))
                continue
            break
        stored += int(result.created)
        if on_asked is not None:
            on_asked(item, result)
    return stored


class TerminalAsker:
    """Asks at the terminal, item by item (the fallback when no browser is used).

    ``prompt`` reads one line after showing its text, ``echo`` shows a
    line: `typer.prompt` and `typer.echo` in ``study run``, scripted in
    tests. The experimenter reads the items aloud or turns the screen.
    """

    source = "terminal"

    def __init__(self, prompt: Callable[[str], str], echo: Callable[[str], None]) -> None:
        self.prompt = prompt
        self.echo = echo

    def refused(self, message: str) -> None:
        self.echo(f"not stored: {message}")

    def ask(self, item: Due) -> Any:
        instrument = item.instrument
        self.echo(f"--- {item.title()} ---")
        self.echo(instrument.instructions)
        if instrument.kind == "ranking":
            choices = ", ".join(f"{k + 1} = {label}" for k, label in enumerate(item.labels))
            while True:
                text = self.prompt(f"Order from most to least liked ({choices}), e.g. 2 1 3")
                picked = _ranking(text, item.labels)
                if picked is not None:
                    return picked
                self.echo(f"give each of 1..{len(item.labels)} once, separated by spaces")
        out: dict[str, float] = {}
        for it in instrument.items:
            while True:
                low, high = it.anchors
                text = self.prompt(
                    f"{it.text} [{it.min:g} = {low} .. {it.max:g} = {high}, step {it.step:g}]"
                )
                try:
                    value = float(text)
                except ValueError:
                    self.echo(f"a number from {it.min:g} to {it.max:g}, please")
                    continue
                problem = it.problem(value)
                if problem is None:
                    out[it.id] = value
                    break
                self.echo(problem)
        return out


def _ranking(text: str, labels: Sequence[str]) -> list[str] | None:
    parts = text.replace(",", " ").split()
    try:
        order = [int(p) for p in parts]
    except ValueError:
        return None
    if sorted(order) != list(range(1, len(labels) + 1)):
        return None
    return [labels[k - 1] for k in order]


class BrowserAsker:
    """Shows the questionnaire on the station's participant page and waits for its answer.

    The page (``study serve``, `study.web`) reads the due questionnaire from
    the database and stores the answer through `submit`; this asker marks
    the station as waiting and polls the database until the answer is
    there. ``on_wait`` is told once per questionnaire (where to answer).
    """

    source = "browser"

    def __init__(
        self,
        engine: Engine,
        station: str,
        poll_s: float = 0.25,
        on_wait: Callable[[Due], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.engine = engine
        self.station = station
        self.poll_s = poll_s
        self.on_wait = on_wait
        self.clock = clock
        self.sleep = sleep

    def ask(self, item: Due) -> Any:
        store.set_station(
            self.engine,
            self.station,
            "questionnaire",
            participant=item.participant,
            detail=f"waiting for {item.instrument.id} ({item.occasion.key})",
        )
        if self.on_wait is not None:
            self.on_wait(item)
        while item.key not in store.answered(self.engine, item.participant):
            self.sleep(self.poll_s)
        return ANSWERED_ELSEWHERE


def run_questionnaires(
    engine: Engine,
    pf: ProtocolFile,
    participant: str,
    asker: Asker,
    on_asked: Callable[[Due, Stored], None] | None = None,
) -> int:
    """Ask what is due now (`ask_due`; answering makes nothing new due); the number answered."""
    return ask_due(engine, pf, participant, asker, on_asked)

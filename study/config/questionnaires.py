"""Questionnaires: the protocol's ``[questionnaires]`` table and the built-in instruments.

What participants say beside what they do: an *instrument* is a set of
items on one scale (or a ranking of the modes), and the protocol says after
which part of the session each instrument is asked::

    [[questionnaires.ask]]
    instrument = "trial_items"   # after every (non-practice) trial
    after = "trial"

    [[questionnaires.ask]]
    instrument = "nasa_tlx"      # once per mode: after its block of the last set
    after = "block"
    sets = "last"

    [[questionnaires.ask]]
    instrument = "mode_ranking"  # at the end of the session
    after = "session"

``after`` is one of `AFTER`: ``trial`` (every trial of the sets, not the
practice ones), ``block`` (the last trial of a method's block: the answers
are about that mode), ``set`` (the last trial of a set) or ``session`` (the
participant's last trial). ``sets`` limits ``trial``, ``block`` and ``set``
to the sets listed, or to the last set with ``sets = "last"`` (default:
every set).

**Built-in instruments** (`BUILTIN_INSTRUMENTS`), each with its source:

- ``nasa_tlx``: raw NASA-TLX (Hart & Staveland 1988; raw, unweighted, as
  Hart 2006 reviews): six subscales 0-100 in steps of 5 with their anchors;
  the score is their mean. Interval scale.
- ``sus``: the System Usability Scale (Brooke 1996), ten items 1-5; the
  score is 2.5 x the sum of (item - 1) for odd items and (5 - item) for
  even ones, 0-100. Interval scale.
- ``trial_items``: two 7-point Likert items after a trial, "I felt in
  control" and "The robot helped me" (1 strongly disagree, 7 strongly
  agree), as shared-control studies ask them (e.g. Javdani et al. 2018;
  Dragan & Srinivasa 2013). Ordinal: analysed by Friedman's test.
- ``mode_ranking``: the modes ranked from most to least preferred by
  their neutral labels (each rank once). Ordinal.

A protocol may define its own under ``[[questionnaires.instruments]]``
(``id``, ``title``, ``kind`` ``scale`` or ``ranking``, ``scale``
``interval`` or ``ordinal``, ``score`` ``mean``/``sum``/``none``, and the
``items``, each ``{id, text, min, max, step, anchors = [low, high]}``); a
built-in id may not be redefined. Everything here is validated and hashed
with the rest of the protocol. A protocol without the table asks nothing
(and keeps the hash it had before questionnaires existed).

Participants see an item's text and anchors and the mode's neutral label,
never the method's name.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator

from study.strict import StrictModel

#: after which part of a session an instrument is asked
AFTER = ("trial", "block", "set", "session")
_ID = r"^[a-z][a-z0-9_]{0,31}$"
_TEXT_MAX = 200


def _line(text: str, what: str, max_length: int = _TEXT_MAX) -> str:
    if not text or len(text) > max_length or not text.isprintable() or text != text.strip():
        raise ValueError(
            f"{what} must be one printable line of 1 to {max_length} characters without"
            f" surrounding spaces, got {text!r}"
        )
    return text


class Item(StrictModel):
    """One question: its text, its range and step, and the words at both ends."""

    id: Annotated[str, Field(pattern=_ID)]
    text: str
    min: Annotated[float, Field(ge=-1000, le=1000)]
    max: Annotated[float, Field(ge=-1000, le=1000)]
    step: Annotated[float, Field(gt=0, le=1000)] = 1.0
    #: what the lowest and the highest value mean, as the participant reads them
    anchors: Annotated[list[str], Field(min_length=2, max_length=2)]

    @field_validator("text")
    @classmethod
    def _text(cls, text: str) -> str:
        return _line(text, "an item's text")

    @field_validator("anchors")
    @classmethod
    def _anchors(cls, anchors: list[str]) -> list[str]:
        for a in anchors:
            _line(a, "an anchor", 64)
        return anchors

    @model_validator(mode="after")
    def _range(self) -> Item:
        if not self.min < self.max:
            raise ValueError(
                f"item {self.id}: min must be below max, got {self.min} and {self.max}"
            )
        n = (self.max - self.min) / self.step
        if abs(n - round(n)) > 1e-9 or round(n) > 1000:
            raise ValueError(
                f"item {self.id}: (max - min) / step must be a whole number of at most 1000 steps"
            )
        return self

    def values(self) -> list[float]:
        """Every value the item allows, lowest first."""
        n = round((self.max - self.min) / self.step)
        return [self.min + i * self.step for i in range(n + 1)]

    def problem(self, value: Any) -> str | None:
        """Why ``value`` is not an answer to this item, or None."""
        if isinstance(value, bool) or not isinstance(value, int | float):
            return f"{self.id}: must be a number, got {value!r}"
        v = float(value)
        if not math.isfinite(v) or not self.min <= v <= self.max:
            return f"{self.id}: must be in [{self.min:g}, {self.max:g}], got {value!r}"
        k = (v - self.min) / self.step
        if abs(k - round(k)) > 1e-9:
            return (
                f"{self.id}: must be {self.min:g} plus a multiple of {self.step:g}, got {value!r}"
            )
        return None


class Instrument(StrictModel):
    """A questionnaire: items on one scale and how they are scored, or a ranking of the modes."""

    id: Annotated[str, Field(pattern=_ID)]
    title: str
    #: what the participant reads above the items
    instructions: str = "Please answer about the mode you just used."
    kind: Literal["scale", "ranking"] = "scale"
    #: how the analysis treats the values: interval (rm-ANOVA) or ordinal (Friedman)
    scale: Literal["interval", "ordinal"] = "ordinal"
    #: the instrument's score: the items' mean, their sum, SUS's rule, or none (items only)
    score: Literal["mean", "sum", "sus", "none"] = "none"
    items: list[Item] = Field(default_factory=list)
    #: where the definition comes from (shown in the report)
    source: str = ""

    @field_validator("title", "instructions")
    @classmethod
    def _texts(cls, text: str) -> str:
        return _line(text, "a title or instructions", 300)

    @field_validator("source")
    @classmethod
    def _source(cls, text: str) -> str:
        return text if text == "" else _line(text, "a source", 300)

    @model_validator(mode="after")
    def _items(self) -> Instrument:
        if self.kind == "ranking":
            if self.items:
                raise ValueError(f"instrument {self.id}: a ranking has no items (it ranks modes)")
            if self.score != "none":
                raise ValueError(f"instrument {self.id}: a ranking has no score")
            return self
        if not self.items:
            raise ValueError(f"instrument {self.id}: a scale needs at least one item")
        ids = [i.id for i in self.items]
        if len(set(ids)) != len(ids):
            raise ValueError(f"instrument {self.id}: item ids must be unique")
        if self.score == "sus" and (
            len(self.items) != 10 or any((i.min, i.max, i.step) != (1, 5, 1) for i in self.items)
        ):
            raise ValueError(f"instrument {self.id}: the SUS score needs ten items of 1-5")
        return self

    def score_of(self, values: Mapping[str, float]) -> float | None:
        """The instrument's score of validated ``values`` (item id -> value), or None."""
        if self.kind == "ranking" or self.score == "none":
            return None
        v = [float(values[i.id]) for i in self.items]
        if self.score == "mean":
            return sum(v) / len(v)
        if self.score == "sum":
            return sum(v)
        # SUS (Brooke 1996): odd items contribute value - 1, even ones 5 - value
        return 2.5 * sum((x - 1) if k % 2 == 0 else (5 - x) for k, x in enumerate(v))

    def problems(self, answers: Any, labels: Sequence[str]) -> list[str]:
        """Why ``answers`` is not a complete answer to this instrument (empty: it is).

        A scale's answer is ``{item id: value}`` with every item; a
        ranking's is the list of the modes' ``labels``, most preferred
        first, each once.
        """
        if self.kind == "ranking":
            if not isinstance(answers, list) or not all(isinstance(a, str) for a in answers):
                return ["the ranking must be a list of the modes' labels"]
            if sorted(answers) != sorted(labels) or len(set(answers)) != len(answers):
                return [f"the ranking must hold each of {', '.join(labels)} once, got {answers}"]
            return []
        if not isinstance(answers, Mapping):
            return ["the answers must be a table of item -> value"]
        known = {i.id: i for i in self.items}
        problems = [f"{k}: no such item" for k in answers if k not in known]
        for item in self.items:
            if item.id not in answers:
                problems.append(f"{item.id}: not answered")
            else:
                p = item.problem(answers[item.id])
                if p is not None:
                    problems.append(p)
        return problems


class Ask(StrictModel):
    """When one instrument is asked (module docstring)."""

    instrument: Annotated[str, Field(pattern=_ID)]
    after: Literal["trial", "block", "set", "session"]
    #: the sets it is asked in (``trial``, ``block``, ``set``): set numbers, or "last";
    #: default every set
    sets: list[Annotated[int, Field(ge=1, le=20)]] | Literal["last"] | None = None

    @model_validator(mode="after")
    def _sets(self) -> Ask:
        if self.sets is not None:
            if self.after == "session":
                raise ValueError("sets: a questionnaire at the end of the session has no sets")
            if self.sets != "last" and (not self.sets or len(set(self.sets)) != len(self.sets)):
                raise ValueError('sets must list distinct set numbers, or be "last"')
        return self

    def in_set(self, set_index: int, n_sets: int) -> bool:
        """Whether it is asked in set ``set_index`` of a study of ``n_sets`` sets."""
        if self.sets is None:
            return True
        if self.sets == "last":
            return set_index == n_sets
        return set_index in self.sets


class Questionnaires(StrictModel):
    """The ``[questionnaires]`` table: instruments defined here, and when each is asked."""

    instruments: list[Instrument] = Field(default_factory=list)
    ask: list[Ask] = Field(default_factory=list)

    @model_validator(mode="after")
    def _known(self) -> Questionnaires:
        ids = [i.id for i in self.instruments]
        for i in ids:
            if i in BUILTIN_INSTRUMENTS:
                raise ValueError(f"instruments: {i!r} is a built-in instrument; choose another id")
        if len(set(ids)) != len(ids):
            raise ValueError("instruments: ids must be unique")
        known = set(ids) | set(BUILTIN_INSTRUMENTS)
        seen: set[tuple[str, str]] = set()
        for a in self.ask:
            if a.instrument not in known:
                raise ValueError(
                    f"ask: unknown instrument {a.instrument!r}; known: {', '.join(sorted(known))}"
                )
            if (a.instrument, a.after) in seen:
                raise ValueError(f"ask: {a.instrument} after {a.after} is listed twice")
            seen.add((a.instrument, a.after))
        return self

    def instrument(self, instrument_id: str) -> Instrument:
        """The instrument called ``instrument_id``: defined here, or built in."""
        for i in self.instruments:
            if i.id == instrument_id:
                return i
        return BUILTIN_INSTRUMENTS[instrument_id]


def _tlx() -> Instrument:
    def item(id_: str, text: str, low: str = "Very low", high: str = "Very high") -> Item:
        return Item(id=id_, text=text, min=0, max=100, step=5, anchors=[low, high])

    return Instrument(
        id="nasa_tlx",
        title="Workload (NASA-TLX)",
        instructions="Please rate the mode you just used on each scale.",
        scale="interval",
        score="mean",
        source="raw NASA-TLX: Hart & Staveland 1988; Hart 2006",
        items=[
            item("mental", "Mental demand: how mentally demanding was the task?"),
            item("physical", "Physical demand: how physically demanding was the task?"),
            item("temporal", "Temporal demand: how hurried or rushed was the pace of the task?"),
            item(
                "performance",
                "Performance: how successful were you in accomplishing what you were asked to do?",
                "Perfect",
                "Failure",
            ),
            item(
                "effort",
                "Effort: how hard did you have to work to accomplish your level of performance?",
            ),
            item(
                "frustration",
                "Frustration: how insecure, discouraged, irritated, stressed and annoyed were you?",
            ),
        ],
    )


_SUS_ITEMS = (
    "I think that I would like to use this mode frequently.",
    "I found the mode unnecessarily complex.",
    "I thought the mode was easy to use.",
    "I think that I would need the support of a technical person to be able to use this mode.",
    "I found the various functions in this mode were well integrated.",
    "I thought there was too much inconsistency in this mode.",
    "I would imagine that most people would learn to use this mode very quickly.",
    "I found the mode very cumbersome to use.",
    "I felt very confident using the mode.",
    "I needed to learn a lot of things before I could get going with this mode.",
)

BUILTIN_INSTRUMENTS: dict[str, Instrument] = {
    "nasa_tlx": _tlx(),
    "sus": Instrument(
        id="sus",
        title="System Usability Scale",
        instructions="Please rate how much you agree with each statement about the mode.",
        scale="interval",
        score="sus",
        source="Brooke 1996",
        items=[
            Item(
                id=f"q{k + 1}",
                text=text,
                min=1,
                max=5,
                step=1,
                anchors=["Strongly disagree", "Strongly agree"],
            )
            for k, text in enumerate(_SUS_ITEMS)
        ],
    ),
    "trial_items": Instrument(
        id="trial_items",
        title="About this trial",
        instructions="Please rate how much you agree with each statement about the trial.",
        scale="ordinal",
        score="none",
        source="7-point Likert items as in shared-control studies (Dragan & Srinivasa 2013)",
        items=[
            Item(
                id="in_control",
                text="I felt in control.",
                min=1,
                max=7,
                step=1,
                anchors=["Strongly disagree", "Strongly agree"],
            ),
            Item(
                id="robot_helped",
                text="The robot helped me.",
                min=1,
                max=7,
                step=1,
                anchors=["Strongly disagree", "Strongly agree"],
            ),
        ],
    ),
    "mode_ranking": Instrument(
        id="mode_ranking",
        title="Your preference",
        instructions="Please order the modes from the one you liked most to the one you liked"
        " least.",
        kind="ranking",
        scale="ordinal",
        score="none",
        source="end-of-session ranking of the modes by their labels",
    ),
}
"""The built-in instruments by id (module docstring)."""

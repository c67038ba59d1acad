"""The dry-run's simulated participants answer their questionnaires: `SimulatedAsker`.

`SimulatedAsker` is an `study.runtime.questionnaires.Asker` whose answers
come from the placeholder model of `study.participants.answers` (read its
docstring: the directions are plausible, the numbers are not fitted, and
every answer is stored with ``responses.source = 'simulated'``). For a due
questionnaire it reads what the questionnaire is about from the database
(`occasion_summaries`):

- after a trial: that trial;
- after a block: the completed trials of that block (its set and block
  index), the mode it is about;
- after a set: the set's completed trials; after the session: every
  completed trial of the participant;
- a ranking: each mode's completed trials of the occasion's scope (the set
  for ``set``, every set for ``session``), grouped by the label the
  participant saw.

Practice trials are never what a questionnaire is about. Each trial
becomes a `TrialSummary`: its duration and success (``trials``), its mean
cosine distance between the user's and the executed planar command over
the steps with input (`analysis.steps.mean_cosine_distance`, as Table I
computes it, from ``samples``), and the participant's usual duration: the
median duration of its completed trials (practice included) up to the
occasion's trial, so an answer does not depend on what ran after it.

Seeds: the answer to an occasion is drawn from
``numpy.random.default_rng([*seed, crc32(instrument id), crc32(occasion key)])``,
so it is the same whichever order the questionnaires are asked in, and
whether the session was resumed in between. The dry-run's seed of a
participant's answers is its own choice, e.g. ``[protocol seed, participant
number, 2]`` beside its trials' ``[..., schedule index, 1]``.

Example::

    asker = SimulatedAsker(engine, participant_traits(pf, "S01"), seed=[pf.protocol.seed, 1, 2])
    ask_due(engine, pf, "S01", asker)
"""

from __future__ import annotations

import math
import statistics
import zlib
from collections.abc import Sequence
from typing import Any

import numpy as np
from sqlalchemy import Engine, select

from analysis.steps import mean_cosine_distance
from study.config.questionnaires import Instrument
from study.errors import QuestionnaireError
from study.participants.answers import AnswerModel, AnswerModelParams, ItemSpec, TrialSummary
from study.participants.traits import ParticipantTraits
from study.record.answers import Occasion
from study.record.schema import Participant, Trial, samples_table
from study.runtime.questionnaires import Due


def item_specs(instrument: Instrument) -> list[ItemSpec]:
    """The instrument's items as the answer model takes them (id, range, step)."""
    return [ItemSpec(i.id, i.min, i.max, i.step) for i in instrument.items]


def _participant_id(engine: Engine, code: str) -> int:
    with engine.connect() as conn:
        pid = conn.execute(select(Participant.id).where(Participant.code == code)).scalar()
    if pid is None:
        raise QuestionnaireError(f"no participant {code!r} in this study")
    return int(pid)


def _completed(engine: Engine, participant_id: int) -> list[Any]:
    """The participant's completed trials (practice too), in schedule order."""
    with engine.connect() as conn:
        return list(
            conn.execute(
                select(
                    Trial.id,
                    Trial.schedule_index,
                    Trial.set_index,
                    Trial.block_index,
                    Trial.method_label,
                    Trial.practice,
                    Trial.success,
                    Trial.duration_s,
                )
                .where(Trial.participant_id == participant_id, Trial.status == "completed")
                .order_by(Trial.schedule_index)
            ).all()
        )


def _cosine_distances(
    engine: Engine, trial_ids: Sequence[int], cache: dict[int, float] | None = None
) -> dict[int, float]:
    """Each trial's mean cosine distance (NaN without input), from its samples.

    ``cache`` keeps what was computed (a completed trial's samples never change).
    """
    s = samples_table.c
    out: dict[int, float] = {}
    cache = {} if cache is None else cache
    with engine.connect() as conn:
        for trial_id in trial_ids:
            if trial_id in cache:
                out[trial_id] = cache[trial_id]
                continue
            rows = conn.execute(
                select(s.user_vx, s.user_vy, s.cmd_vx, s.cmd_vy).where(s.trial_id == trial_id)
            ).all()
            # plain tuples: numpy probes each Row for the array protocols, and a Row's failed
            # attribute lookups made this take 30 us per stored sample of the trial
            values = np.array([tuple(r) for r in rows], dtype=float).reshape(-1, 4)
            out[trial_id] = cache[trial_id] = mean_cosine_distance(values[:, :2], values[:, 2:])
    return out


def _summaries(
    engine: Engine,
    trials: Sequence[Any],
    reference_duration_s: float | None,
    cache: dict[int, float] | None = None,
) -> list[TrialSummary]:
    cosine = _cosine_distances(engine, [int(t.id) for t in trials], cache)
    return [
        TrialSummary(
            duration_s=None if t.duration_s is None else float(t.duration_s),
            success=bool(t.success),
            # a float NaN or a number in [0, 2]; round-off can put 1 - cos a hair outside
            cosine_distance=min(max(cosine[int(t.id)], 0.0), 2.0)
            if math.isfinite(cosine[int(t.id)])
            else math.nan,
            reference_duration_s=reference_duration_s,
        )
        for t in trials
    ]


def _reference_duration(trials: Sequence[Any], up_to: int | None) -> float | None:
    """The median duration of the completed trials up to schedule index ``up_to`` (None: all)."""
    durations = [
        float(t.duration_s)
        for t in trials
        if t.duration_s is not None and (up_to is None or t.schedule_index <= up_to)
    ]
    return statistics.median(durations) if durations else None


def _in_scope(t: Any, occasion: Occasion) -> bool:
    """Whether non-practice trial ``t`` is one the occasion is about (module docstring)."""
    if occasion.after == "trial":
        return bool(t.id == occasion.trial_id)
    if occasion.after == "block":
        return bool(t.set_index == occasion.set_index and t.block_index == occasion.block_index)
    if occasion.after == "set":
        return bool(t.set_index == occasion.set_index)
    return True


def occasion_summaries(
    engine: Engine, participant: str, occasion: Occasion, cache: dict[int, float] | None = None
) -> list[TrialSummary]:
    """The `TrialSummary` of each completed trial a questionnaire on ``occasion`` is about."""
    trials = _completed(engine, _participant_id(engine, participant))
    reference = _reference_duration(trials, occasion.schedule_index)
    mine = [t for t in trials if not t.practice and _in_scope(t, occasion)]
    return _summaries(engine, mine, reference, cache)


def mode_summaries(
    engine: Engine,
    participant: str,
    occasion: Occasion,
    labels: Sequence[str],
    cache: dict[int, float] | None = None,
) -> dict[str, list[TrialSummary]]:
    """Each label's `TrialSummary` list in the occasion's scope, in the order of ``labels``."""
    trials = _completed(engine, _participant_id(engine, participant))
    reference = _reference_duration(trials, occasion.schedule_index)
    mine = [t for t in trials if not t.practice and _in_scope(t, occasion)]
    summaries = _summaries(engine, mine, reference, cache)
    by_label: dict[str, list[TrialSummary]] = {label: [] for label in labels}
    for t, summary in zip(mine, summaries, strict=True):
        if t.method_label in by_label:
            by_label[t.method_label].append(summary)
    return by_label


def occasion_seed(seed: Sequence[int], instrument: str, occasion_key: str) -> list[int]:
    """The seed of the answer to ``instrument`` on ``occasion_key`` (module docstring)."""
    return [
        *seed,
        zlib.crc32(instrument.encode("utf-8")),
        zlib.crc32(occasion_key.encode("utf-8")),
    ]


class SimulatedAsker:
    """Answers from the placeholder model, for a simulated participant of known traits."""

    source = "simulated"

    def __init__(
        self,
        engine: Engine,
        traits: ParticipantTraits,
        seed: int | Sequence[int],
        params: AnswerModelParams | None = None,
    ) -> None:
        self.engine = engine
        self.model = AnswerModel(traits, params or AnswerModelParams())
        #: each trial's mean cosine distance once computed (by trial id)
        self._cosine: dict[int, float] = {}
        self.seed = [int(seed)] if isinstance(seed, int) else [int(s) for s in seed]
        if any(s < 0 for s in self.seed):
            raise QuestionnaireError(f"seed must be >= 0, got {self.seed}")

    def ask(self, item: Due) -> Any:
        """The model's answer to ``item``: ``{item: value}``, or a ranking's labels."""
        instrument = item.instrument
        rng = np.random.default_rng(occasion_seed(self.seed, instrument.id, item.occasion.key))
        if instrument.kind == "ranking":
            modes = mode_summaries(
                self.engine, item.participant, item.occasion, item.labels, self._cosine
            )
            return self.model.answer_ranking(modes, rng)
        trials = occasion_summaries(self.engine, item.participant, item.occasion, self._cosine)
        return self.model.answer_scale(instrument.id, item_specs(instrument), trials, rng)

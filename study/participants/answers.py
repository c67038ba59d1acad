"""Simulated participants' questionnaire answers: a placeholder model, not a model of people.

A dry-run's simulated participants answer the protocol's questionnaires
(`study.config.questionnaires`) so that the whole pipeline, from asking to
the report's Questionnaires section, runs without people. What they answer
comes from this module. It is a **placeholder**: its directions follow what
shared-control studies report (people feel less in control when the robot
overrides them, credit the robot when it made the task quicker, report
more workload for long and failed trials), but none of its numbers is
fitted to data, and answers stored from it are marked
``responses.source = 'simulated'`` so that the analysis says so.

Inputs are plain numbers, read from the database by the caller
(`study.runtime.simulated_answers`): one `TrialSummary` per completed trial
the questionnaire is about (its duration, whether it succeeded, and the
mean cosine distance between the user's and the executed command), the
participant's `ParticipantTraits`, and the items as `ItemSpec` (id, range,
step). The instrument itself is not imported: `study.config` imports this
package, so this package cannot import it (see ``tests/test_layout.py``).

The model
---------
Four latent quantities on a standard-normal-like scale, each the mean over
the trials the questionnaire is about of a per-trial value, plus a
per-participant offset from the traits (`AnswerModelParams` holds every
coefficient):

- **control** ``c0 - k_cd d - k_cf f - k_trait skill``: falls with the
  disagreement ``d`` (mean 1 - cos between the user's and the executed
  command: how much the executed motion was not what the user asked for)
  and with failure ``f`` (1 for a timeout);
- **helped** ``h0 + k_ha a + k_hs a s``: the robot acted (``a``, the
  disagreement relative to `AnswerModelParams.assist_saturation`, at most
  1; no disagreement, no assistance seen) and, acting, shortened the trial
  (``s``, the speed-up against the participant's usual duration, in
  [-1, 1]); assistance that lengthened the trial lowers it;
- **workload** ``w0 + k_wr r + k_wf f + k_wd d + k_trait skill``: rises
  with the slowness ``r`` (duration over the usual one, minus 1, in [-1,
  2]), with failure and with disagreement (fighting the robot);
- **satisfaction** ``k_sc control + k_sh helped - k_sw workload``.

``skill`` is the participant's standardised noisiness: the mean of its
``motor_noise``, ``reaction_delay_s`` and ``perception_noise_m`` in
standard deviations of the default population (`PopulationSpec`); a
noisier hand and eye feel less in control and work harder.

Each item reads one latent quantity with a sign (`item_construct`):
``trial_items`` ``in_control`` control, ``robot_helped`` helped; the six
``nasa_tlx`` subscales workload (``performance`` adds failure,
``frustration`` disagreement, ``temporal`` slowness: their own causes);
``sus`` odd items satisfaction, even items (negatively worded) minus
satisfaction; any other item satisfaction. An answer is the item's range
at the logistic of (sign x latent + noise), noise normal with sd
`AnswerModelParams.noise_sd`, snapped to the item's step. A ranking orders
the modes by their satisfaction (over each mode's trials) plus noise of sd
`AnswerModelParams.ranking_noise_sd`, most satisfying first.

Every random number comes from the `numpy.random.Generator` given, one
normal per item or mode in their order, so a seed reproduces an answer.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields

import numpy as np

from study.errors import ParticipantConfigError
from study.participants.traits import ParticipantTraits, PopulationSpec

#: the latent quantities an item can read (module docstring)
CONSTRUCTS = ("control", "helped", "workload", "satisfaction")
#: the traits whose standardised mean is the participant's ``skill`` offset (noisiness)
SKILL_TRAITS = ("motor_noise", "reaction_delay_s", "perception_noise_m")


@dataclass(frozen=True)
class TrialSummary:
    """What the answer model knows of one completed trial: plain numbers from the database."""

    #: from the first user input to the release (``trials.duration_s``); None without input
    duration_s: float | None
    #: whether the object reached the place (``trials.success``)
    success: bool
    #: mean 1 - cos between the user's and the executed planar command over the steps with
    #: input (`analysis.metrics.mean_cosine_distance`), in [0, 2]; NaN without input
    cosine_distance: float
    #: the participant's usual duration (the caller's choice, e.g. the median of its completed
    #: trials so far); None: no comparison, no speed-up or slowness
    reference_duration_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("duration_s", "reference_duration_s"):
            value = getattr(self, name)
            if value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ParticipantConfigError(f"{name} must be a number or None, got {value!r}")
            if not math.isfinite(value) or value < 0:
                raise ParticipantConfigError(f"{name} must be finite and >= 0, got {value}")
        if not isinstance(self.success, bool | np.bool_):
            raise ParticipantConfigError(f"success must be a bool, got {self.success!r}")
        d = self.cosine_distance
        if isinstance(d, bool) or not isinstance(d, int | float):
            raise ParticipantConfigError(f"cosine_distance must be a number, got {d!r}")
        if not math.isnan(d) and not 0.0 <= d <= 2.0:
            raise ParticipantConfigError(f"cosine_distance must be in [0, 2] or NaN, got {d}")


@dataclass(frozen=True)
class ItemSpec:
    """One item as the model sees it: its id, range and step (an instrument's item, duck-typed)."""

    id: str
    min: float
    max: float
    step: float = 1.0

    def __post_init__(self) -> None:
        for name in ("min", "max", "step"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ParticipantConfigError(f"item {self.id}: {name} must be a number")
            if not math.isfinite(value):
                raise ParticipantConfigError(f"item {self.id}: {name} must be finite, got {value}")
        if not self.min < self.max:
            raise ParticipantConfigError(
                f"item {self.id}: min must be below max, got {self.min} and {self.max}"
            )
        if self.step <= 0:
            raise ParticipantConfigError(f"item {self.id}: step must be > 0, got {self.step}")

    def snap(self, value: float) -> float:
        """The allowed value nearest ``value``: ``min`` plus a whole number of steps, in range."""
        n = round((self.max - self.min) / self.step)
        k = min(max(round((value - self.min) / self.step), 0), n)
        return self.min + k * self.step


@dataclass(frozen=True)
class AnswerModelParams:
    """Every coefficient of the answer model (module docstring); stated guesses, not fits."""

    #: control: intercept, per unit of disagreement, for a failed trial
    c0: float = 1.0
    k_cd: float = 8.0
    k_cf: float = 1.0
    #: helped: intercept, for assistance seen, for assistance times the speed-up
    h0: float = -0.8
    k_ha: float = 1.2
    k_hs: float = 3.0
    #: the disagreement at which the assistance is fully seen (1 - cos of about 18 degrees)
    assist_saturation: float = 0.05
    #: workload: intercept, per unit of slowness, for a failed trial, per unit of disagreement
    w0: float = -0.5
    k_wr: float = 1.5
    k_wf: float = 1.2
    k_wd: float = 3.0
    #: TLX subscales' own causes: performance (failure), frustration (disagreement),
    #: temporal demand (slowness)
    k_performance_failure: float = 1.0
    k_frustration_disagreement: float = 4.0
    k_temporal_slowness: float = 0.5
    #: satisfaction from control, helped and workload
    k_sc: float = 0.5
    k_sh: float = 0.5
    k_sw: float = 0.5
    #: per standard deviation of the participant's noisiness (``skill``)
    k_trait: float = 0.3
    #: sd of the noise of one item's answer, and of a mode's place in a ranking (latent units)
    noise_sd: float = 0.5
    ranking_noise_sd: float = 0.3

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ParticipantConfigError(f"{f.name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ParticipantConfigError(f"{f.name} must be finite, got {value}")
        if self.assist_saturation <= 0:
            raise ParticipantConfigError(
                f"assist_saturation must be > 0, got {self.assist_saturation}"
            )
        for name in ("noise_sd", "ranking_noise_sd"):
            if getattr(self, name) < 0:
                raise ParticipantConfigError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class Latent:
    """The latent quantities behind one questionnaire's answers, and the trials' means."""

    control: float
    helped: float
    workload: float
    satisfaction: float
    #: the trials' share of failures, mean disagreement, slowness and speed-up
    failures: float
    disagreement: float
    slowness: float
    speedup: float

    def construct(self, name: str) -> float:
        """The latent quantity ``name`` (one of `CONSTRUCTS`)."""
        if name not in CONSTRUCTS:
            raise ParticipantConfigError(f"construct must be one of {', '.join(CONSTRUCTS)}")
        return float(getattr(self, name))


def item_construct(instrument_id: str, item_id: str) -> tuple[str, float]:
    """The latent quantity an item reads and its sign (module docstring)."""
    if instrument_id == "trial_items" and item_id == "in_control":
        return "control", 1.0
    if instrument_id == "trial_items" and item_id == "robot_helped":
        return "helped", 1.0
    if instrument_id == "nasa_tlx":
        return "workload", 1.0
    if instrument_id == "sus" and item_id.startswith("q") and item_id[1:].isdigit():
        return "satisfaction", 1.0 if int(item_id[1:]) % 2 == 1 else -1.0
    return "satisfaction", 1.0


def skill_offset(traits: ParticipantTraits) -> float:
    """The participant's noisiness: the mean of `SKILL_TRAITS` in the default population's sds."""
    population = PopulationSpec()
    z = []
    for name in SKILL_TRAITS:
        dist = getattr(population, name)
        z.append((getattr(traits, name) - dist.mean) / dist.sd)
    return float(np.mean(z))


def _sigmoid(z: float) -> float:
    return 1.0 / (1.0 + math.exp(-z))


class AnswerModel:
    """One simulated participant's answers (module docstring): scales and rankings."""

    def __init__(
        self, traits: ParticipantTraits, params: AnswerModelParams = AnswerModelParams()
    ) -> None:
        self.traits = traits
        self.params = params
        self.skill = skill_offset(traits)

    def latent(self, trials: Sequence[TrialSummary]) -> Latent:
        """The latent quantities for a questionnaire about ``trials`` (none: the intercepts)."""
        p = self.params
        per_trial = np.zeros((len(trials), 5))  # d, f, s, r, a: the module docstring's symbols
        for n, t in enumerate(trials):
            d = 0.0 if math.isnan(t.cosine_distance) else float(t.cosine_distance)
            s = r = 0.0
            ref = t.reference_duration_s
            if t.duration_s is not None and ref is not None and ref > 0:
                s = min(max((ref - t.duration_s) / ref, -1.0), 1.0)
                r = min(max(t.duration_s / ref - 1.0, -1.0), 2.0)
            a = min(d / p.assist_saturation, 1.0)
            per_trial[n] = (d, 0.0 if t.success else 1.0, s, r, a)
        # the mean over the trials of each per-trial term (a x s is a product per trial)
        d, f, s, r, a = per_trial.mean(axis=0) if len(trials) else np.zeros(5)
        a_s = float((per_trial[:, 4] * per_trial[:, 2]).mean()) if len(trials) else 0.0
        control = p.c0 - p.k_cd * d - p.k_cf * f - p.k_trait * self.skill
        helped = p.h0 + p.k_ha * a + p.k_hs * a_s
        workload = p.w0 + p.k_wr * r + p.k_wf * f + p.k_wd * d + p.k_trait * self.skill
        satisfaction = p.k_sc * control + p.k_sh * helped - p.k_sw * workload
        return Latent(
            float(control), float(helped), float(workload), float(satisfaction),
            float(f), float(d), float(r), float(s),
        )  # fmt: skip

    def item_latent(self, instrument_id: str, item_id: str, latent: Latent) -> float:
        """The signed latent value item ``item_id`` of ``instrument_id`` answers from."""
        construct, sign = item_construct(instrument_id, item_id)
        value = sign * latent.construct(construct)
        if instrument_id == "nasa_tlx":
            p = self.params
            value += {
                "performance": p.k_performance_failure * latent.failures,
                "frustration": p.k_frustration_disagreement * latent.disagreement,
                "temporal": p.k_temporal_slowness * latent.slowness,
            }.get(item_id, 0.0)
        return value

    def answer_scale(
        self,
        instrument_id: str,
        items: Sequence[ItemSpec],
        trials: Sequence[TrialSummary],
        rng: np.random.Generator,
    ) -> dict[str, float]:
        """``{item id: value}`` for a scale about ``trials``: one normal draw per item, in order."""
        latent = self.latent(trials)
        out: dict[str, float] = {}
        for item in items:
            z = self.item_latent(instrument_id, item.id, latent)
            z += float(rng.normal(0.0, self.params.noise_sd))
            out[item.id] = item.snap(item.min + (item.max - item.min) * _sigmoid(z))
        return out

    def answer_ranking(
        self, modes: Mapping[str, Sequence[TrialSummary]], rng: np.random.Generator
    ) -> list[str]:
        """The modes' labels, most preferred first: one normal draw per mode, in the given order.

        ``modes`` maps each label to its trials; a mode without trials has
        the intercepts' satisfaction.
        """
        scored = []
        for n, (label, trials) in enumerate(modes.items()):
            value = self.latent(trials).satisfaction
            value += float(rng.normal(0.0, self.params.ranking_noise_sd))
            scored.append((-value, n, label))
        return [label for _, _, label in sorted(scored)]

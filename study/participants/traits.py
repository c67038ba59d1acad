"""Simulated participants' traits and the population they are drawn from.

Traits vary between participants: `PopulationSpec` gives, per trait, a
truncated normal or log-normal (mean, sd, [min, max]); `PopulationSpec.sample`
draws one `ParticipantTraits`. Every number is finite and within the
trait's valid range (`_TRAIT_RANGES`): the bounds of a distribution lie
within it (so its mean does), its sd is at most the range's width, and a
log-normal's sd at most `MAX_LOGNORMAL_CV` times its mean. What each trait does is in
`study.participants.behaviour`; the protocol's ``[simulation.population]``
table describes a population (`PopulationSpec.from_mapping`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Literal

import numpy as np

from study.errors import ParticipantConfigError

# Valid range of every trait, inclusive: what a value must satisfy to make
# sense at all (not what is plausible; `PopulationSpec` says that).
_TRAIT_RANGES: dict[str, tuple[float, float]] = {
    "preferred_speed_m_s": (0.005, 1.0),
    "start_hesitation_s": (0.0, 10.0),
    "reaction_delay_s": (0.0, 2.0),
    "perception_noise_m": (0.0, 0.05),
    "perception_bias_sd_m": (0.0, 0.05),
    "motor_noise": (0.0, 1.0),
    "motor_noise_time_constant_s": (0.01, 10.0),
    "command_smoothing_s": (0.0, 2.0),
    "obstacle_margin_m": (0.0, 0.2),
    "course_correction_gain_per_s": (0.0, 20.0),
    "tolerance_m": (0.001, 0.05),
    "trigger_miss_probability": (0.0, 0.9),
    "retry_wait_s": (0.0, 10.0),
    "yaw_rate_rad_s": (0.01, 10.0),
    "yaw_tolerance_rad": (0.01, math.pi / 2),
    "slowdown_radius_m": (0.001, 0.5),
    "wander_sd_rad": (0.0, 1.0),
    "border_following_probability": (0.0, 1.0),
    "approach_spread_rad": (0.0, math.pi / 2),
    "overshoot_fraction": (0.0, 1.0),
    "assistance_response": (0.0, 5.0),
    "goal_fight_gain": (0.0, 5.0),
    "camera_caution": (0.0, 1.0),
}


@dataclass(frozen=True)
class ParticipantTraits:
    """One simulated participant's traits; each is checked against its valid range."""

    #: cruising speed of the gripper the participant aims for
    preferred_speed_m_s: float
    #: time from the scene appearing to the first stick input
    start_hesitation_s: float
    #: visuomotor delay: it acts on the view of this long ago
    reaction_delay_s: float
    #: per-step jitter (sd, per axis) of the perceived gripper position
    perception_noise_m: float
    #: sd per axis of the per-trial bias in the perceived gripper position
    perception_bias_sd_m: float
    #: stationary sd of the stick noise relative to the commanded speed
    motor_noise: float
    #: time constant of that noise (Ornstein-Uhlenbeck)
    motor_noise_time_constant_s: float
    #: first-order lag of the stick behind the intention
    command_smoothing_s: float
    #: clearance it plans to keep from the pole surface
    obstacle_margin_m: float
    #: how fast a sideways deviation of the seen motion builds up a correction
    course_correction_gain_per_s: float
    #: perceived distance to the object or place within which it judges itself in place
    tolerance_m: float
    #: probability that a trigger press does not register
    trigger_miss_probability: float
    #: time beyond the reaction delay it waits to see whether a press worked
    retry_wait_s: float
    #: fastest yaw rate it turns the gripper with
    yaw_rate_rad_s: float
    #: yaw error it accepts as aligned
    yaw_tolerance_rad: float
    #: distance to the goal within which it slows down
    slowdown_radius_m: float
    # The behaviours below are off at 0, their defaults here: a participant
    # without them behaves as one of before they were modelled.
    #: stationary sd of the slow wander of its heading away from the final approach
    wander_sd_rad: float = 0.0
    #: probability, per goal, that it takes the way along the workspace's edge
    border_following_probability: float = 0.0
    #: sd of the angle by which its final approach turns from the straight one, per goal
    approach_spread_rad: float = 0.0
    #: how late it brakes: as if the goal were this fraction of its slowdown radius further on
    overshoot_fraction: float = 0.0
    #: how much harder it pushes when the gripper goes another way than it wants
    assistance_response: float = 0.0
    #: how much more it corrects a sideways drag toward another object or away from its goal
    goal_fight_gain: float = 0.0
    #: fraction by which it slows down when the pole looks close on the screen
    camera_caution: float = 0.0

    def __post_init__(self) -> None:
        for name, (lo, hi) in _TRAIT_RANGES.items():
            value = getattr(self, name)
            if not isinstance(value, int | float) or isinstance(value, bool):
                raise ParticipantConfigError(f"{name} must be a number, got {value!r}")
            if not (math.isfinite(value) and lo <= value <= hi):
                raise ParticipantConfigError(f"{name} must be in [{lo}, {hi}], got {value}")

    def as_dict(self) -> dict[str, float]:
        """The traits by field name, for storing beside a simulated participant's trials."""
        return {k: float(v) for k, v in asdict(self).items()}


Distribution = Literal["normal", "lognormal"]


@dataclass(frozen=True)
class TraitDistribution:
    """How one trait varies in a population: mean and sd, truncated to [min, max].

    ``normal`` is a normal truncated to the bounds; ``lognormal`` a log-normal
    with this mean and sd (of the value, not of its logarithm), truncated the
    same way. Truncation is by redrawing, so the mean of the draws moves a
    little toward the middle of the bounds when they cut asymmetrically.
    """

    mean: float
    sd: float
    min: float
    max: float
    distribution: Distribution = "normal"

    def __post_init__(self) -> None:
        for name in ("mean", "sd", "min", "max"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or isinstance(value, bool):
                raise ParticipantConfigError(f"{name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ParticipantConfigError(f"{name} must be finite, got {value}")
        if self.sd < 0:
            raise ParticipantConfigError(f"sd must be >= 0, got {self.sd}")
        if not self.min <= self.mean <= self.max:
            raise ParticipantConfigError(
                f"need min <= mean <= max, got {self.min}, {self.mean}, {self.max}"
            )
        if self.distribution not in ("normal", "lognormal"):
            raise ParticipantConfigError(
                f"distribution must be 'normal' or 'lognormal', got {self.distribution!r}"
            )
        if self.distribution == "lognormal" and self.mean <= 0:
            raise ParticipantConfigError(f"a lognormal needs mean > 0, got {self.mean}")
        if self.distribution == "lognormal" and self.sd > MAX_LOGNORMAL_CV * self.mean:
            raise ParticipantConfigError(
                f"a lognormal's sd must be at most {MAX_LOGNORMAL_CV:g} times its mean"
                f" ({MAX_LOGNORMAL_CV * self.mean:g}), got {self.sd}"
            )

    def sample(self, rng: np.random.Generator) -> float:
        """One draw within [min, max]."""
        if self.sd == 0 or self.min == self.max:
            return float(self.mean)
        for _ in range(_MAX_REDRAWS):
            if self.distribution == "normal":
                x = float(rng.normal(self.mean, self.sd))
            else:
                sigma2 = math.log1p((self.sd / self.mean) ** 2)
                x = float(rng.lognormal(math.log(self.mean) - sigma2 / 2, math.sqrt(sigma2)))
            if self.min <= x <= self.max:
                return x
        # Bounds far out in a tail: after this many misses a clipped draw is
        # a better answer than looping on.
        return float(min(max(x, self.min), self.max))


_MAX_REDRAWS = 1000
#: the largest coefficient of variation (sd / mean) of a lognormal trait: its log's
#: sd is then 2.1, and a larger one overflows on the way to it
MAX_LOGNORMAL_CV = 10.0


def _d(mean: float, sd: float, lo: float, hi: float, distribution: Distribution = "normal") -> Any:
    return field(default=TraitDistribution(mean, sd, lo, hi, distribution))


@dataclass(frozen=True)
class PopulationSpec:
    """The population simulated participants are drawn from: one `TraitDistribution` per trait.

    The defaults describe novice joystick users, the paper's participants
    ("no noticeable prior experience with robots"). Where a default comes
    from is said beside it; where the literature gives no number for this
    task, the default is a stated guess, never fitted to the paper's Table I.
    """

    # The protocol's stick tops out at 0.1 m/s. Novices rarely hold a stick
    # at full deflection while steering around things; half to three quarters
    # is the guess, a few cm/s at the slow end.
    preferred_speed_m_s: TraitDistribution = _d(0.06, 0.015, 0.025, 0.1, "lognormal")
    # Simple reaction time is ~0.2-0.3 s; here the person also has to find
    # the red object and decide on a way, so most take well under a second
    # or two; right-skewed like all response times.
    start_hesitation_s: TraitDistribution = _d(0.8, 0.3, 0.3, 2.0, "lognormal")
    # Effective delay of manual tracking by eye (McRuer's crossover-model
    # fits give ~0.15-0.35 s for a human operator).
    reaction_delay_s: TraitDistribution = _d(0.25, 0.05, 0.15, 0.4)
    # A few millimetres: how much a judged position on a screen jitters
    # from one look to the next (a guess; smaller than the bias below).
    perception_noise_m: TraitDistribution = _d(0.002, 0.001, 0.0005, 0.005)
    # The paper's participants saw the table through a perspective view with
    # a limited camera; depth along the line of sight is misjudged by
    # several millimetres to a centimetre (a guess), steady within a trial.
    perception_bias_sd_m: TraitDistribution = _d(0.005, 0.002, 0.001, 0.012)
    # Force and position output of the hand varies with a coefficient of
    # variation of ~5-15 % (signal-dependent noise, Harris & Wolpert 1998).
    motor_noise: TraitDistribution = _d(0.12, 0.05, 0.03, 0.3)
    # Stick wobble is slow compared with the 30 Hz loop (a guess: a few
    # tenths of a second, tremor aside).
    motor_noise_time_constant_s: TraitDistribution = _d(0.3, 0.1, 0.1, 0.8)
    # Hand and stick do not follow an intention instantly: ~0.1-0.2 s
    # (the neuromuscular lag of operator models).
    command_smoothing_s: TraitDistribution = _d(0.15, 0.05, 0.05, 0.3)
    # Clearance people keep from a pole they see on a screen: a few cm, with
    # some cutting close (a guess, deliberately wide: the bounds reach 8 mm).
    obstacle_margin_m: TraitDistribution = _d(0.035, 0.015, 0.008, 0.08)
    # How quickly people lean against a sideways drag: a correction builds
    # up in about a second (a guess). The crossover limit in
    # `SimulatedParticipant` caps it for participants with long delays.
    course_correction_gain_per_s: TraitDistribution = _d(1.5, 0.5, 0.3, 3.0)
    # How exactly "over the object" they accept before pressing: about the
    # object's radius (2 cm) or less.
    tolerance_m: TraitDistribution = _d(0.012, 0.003, 0.005, 0.02)
    # Trigger presses that do not register: a short or half press now and
    # then (a guess: a few per cent).
    trigger_miss_probability: TraitDistribution = _d(0.05, 0.04, 0.0, 0.2)
    # Looking for the result of a press: about half a second beyond the
    # reaction delay (a guess).
    retry_wait_s: TraitDistribution = _d(0.6, 0.2, 0.2, 1.5)
    # Twisting a stick is slower and less exact than pushing it; the
    # protocol's maximum is 1 rad/s (a guess: about half of it).
    yaw_rate_rad_s: TraitDistribution = _d(0.6, 0.2, 0.2, 1.0)
    # 10-25 degrees looks "aligned" on a screen (a guess).
    yaw_tolerance_rad: TraitDistribution = _d(0.3, 0.1, 0.1, 0.5)
    # Final approaches slow down over the last few centimetres (the
    # deceleration phase of aimed movements, Fitts-like).
    slowdown_radius_m: TraitDistribution = _d(0.06, 0.02, 0.02, 0.12)
    # Paths vary from one movement to the next in directions that do not
    # matter for the goal: people leave them uncorrected (the minimal
    # intervention principle, Todorov & Jordan 2002), and the paper's DC and
    # OA paths "exhibit divergent paths" (Section VIII). A heading that
    # wanders by ~10-30 degrees over a second is the guess; up to 0.5 rad.
    wander_sd_rad: TraitDistribution = _d(0.2, 0.1, 0.0, 0.5)
    # "Trajectories include dragging along the workspace boundary" (the
    # paper, Section VIII): some goals are reached along the table's edge,
    # which guides the hand. A quarter of them is a guess; at most 0.7.
    border_following_probability: TraitDistribution = _d(0.25, 0.15, 0.0, 0.7)
    # "... or approaching the place position from various directions"
    # (Section VIII): the final approach turns away from the straight one by
    # ~20 degrees (sd) is the guess; up to ~45 degrees for some.
    approach_spread_rad: TraitDistribution = _d(0.35, 0.15, 0.0, 0.8)
    # Aimed movements often overshoot and end in a corrective submovement
    # (Meyer et al. 1988; Elliott et al. 2001: a fast primary movement and a
    # slower correction). Braking as if the goal were a quarter of the
    # slowdown radius further on is the guess; up to 0.7.
    overshoot_fraction: TraitDistribution = _d(0.25, 0.15, 0.0, 0.7)
    # Users push against assistance that goes another way: the paper's LB
    # users "fight against the assistance" (Section VIII), as Dragan &
    # Srinivasa 2013 report of wrong predictions. Gain 1 (effort rises by
    # the rate of the effort loop where the motion is at right angles to the
    # intention) is the guess; 0 for some, up to 2.5.
    assistance_response: TraitDistribution = _d(1.0, 0.5, 0.0, 2.5)
    # "When the prediction is wrong with high confidence, the user must give
    # an exaggerated opposing command to fight off the autonomous robot
    # actions" (Section VIII; Dragan & Srinivasa 2013): a drag toward another
    # object is corrected about twice as hard as any drift (a guess), up to 4x.
    goal_fight_gain: TraitDistribution = _d(1.0, 0.5, 0.0, 3.0)
    # People slow down near obstacles (speed-accuracy trade-off of steering
    # between constraints, Accot & Zhai 1997), and in a perspective view a
    # gap along the line of sight looks smaller than one across it. Up to
    # 40 % slower where the pole looks touching is the guess; up to 80 %.
    camera_caution: TraitDistribution = _d(0.4, 0.2, 0.0, 0.8)

    def __post_init__(self) -> None:
        for name, (lo, hi) in _TRAIT_RANGES.items():
            dist = getattr(self, name)
            if not isinstance(dist, TraitDistribution):
                raise ParticipantConfigError(
                    f"{name} must be a TraitDistribution, got {type(dist).__name__}"
                )
            if dist.min < lo or dist.max > hi:
                raise ParticipantConfigError(
                    f"{name}: bounds [{dist.min}, {dist.max}] must lie within [{lo}, {hi}]"
                )
            # A spread wider than the trait's whole valid range says nothing a
            # uniform draw over the bounds would not; it is a typo, not a population.
            if dist.sd > hi - lo:
                raise ParticipantConfigError(
                    f"{name}: sd must be in [0, {hi - lo:g}] (the width of the trait's valid"
                    f" range [{lo}, {hi}]), got {dist.sd}"
                )

    def sample(self, rng: np.random.Generator) -> ParticipantTraits:
        """One participant's traits, every trait drawn independently from ``rng`` in field order."""
        values = {f.name: getattr(self, f.name).sample(rng) for f in fields(ParticipantTraits)}
        return ParticipantTraits(**values)

    def sample_many(self, n: int, rng: np.random.Generator) -> list[ParticipantTraits]:
        """``n`` participants' traits, drawn one after the other from ``rng``."""
        if n < 0:
            raise ParticipantConfigError(f"n must be >= 0, got {n}")
        return [self.sample(rng) for _ in range(n)]

    @classmethod
    def from_mapping(cls, data: Mapping[str, Mapping[str, Any]]) -> PopulationSpec:
        """The population described by ``data`` (a TOML table); absent traits keep their defaults.

        Each entry is ``{mean, sd, min, max, distribution}``; an entry may give
        only some of them, the rest come from the default. Unknown traits and
        keys are refused with a message that names them.
        """
        default = cls()
        known = {f.name for f in fields(cls)}
        changes: dict[str, TraitDistribution] = {}
        for name, entry in data.items():
            if name not in known:
                raise ParticipantConfigError(
                    f"unknown trait {name!r}; known: {', '.join(sorted(known))}"
                )
            if not isinstance(entry, Mapping):
                raise ParticipantConfigError(f"{name} must be a table, got {entry!r}")
            base = asdict(getattr(default, name))
            for key in entry:
                if key not in base:
                    shown = key if str(key).isidentifier() else repr(key)  # no escape codes
                    raise ParticipantConfigError(
                        f"{name}.{shown}: unknown key; use mean, sd, min, max, distribution"
                    )
            try:
                changes[name] = TraitDistribution(**{**base, **dict(entry)})
            except ParticipantConfigError as e:
                raise ParticipantConfigError(f"{name}: {e}") from None
        return cls(**changes)

    def to_mapping(self) -> dict[str, dict[str, Any]]:
        """Every trait's distribution as plain values (the inverse of `from_mapping`)."""
        return {f.name: asdict(getattr(self, f.name)) for f in fields(self)}

"""Simulated participants: a person at the joystick, modelled for dry-runs and CI.

A `SimulatedParticipant` plays the role of the person in a trial. Each
control step it gets a `ParticipantView` (what a person sees on the
screen: the gripper, the objects, which one is red, the blue pole, the
green place, and how fast the joystick can drive the robot) and returns a
`SimulatedInput`: stick deflections, the trigger, and the velocity those
deflections ask for. It knows nothing of the robot's side: no beliefs, no
F^-1, no alpha, no robot policy. The view has no field that could carry
them, and this module imports nothing of `ngsc.controllers`,
`ngsc.policy`, `ngsc.fisher` or `ngsc.beliefs`.

What is modelled, and why
-------------------------
The task is the study's pick-and-place. The participant intends the red
object in the pick phase and the green place once it holds the object.

- **Reaction delay.** It acts on the view of ``reaction_delay_s`` ago (a
  buffer of views), the visuomotor delay of a person closing a loop by eye.
  Before the first input it hesitates for ``start_hesitation_s``.
- **Perception.** It sees the gripper where it is plus a per-trial bias
  (drawn from ``perception_bias_sd_m``: a perspective view of a table makes
  depth misjudged by a steady amount) plus per-step jitter
  (``perception_noise_m``). Motion (how the gripper moved over the last
  0.3 s of its delayed views) is seen with a Weber-like relative error.
- **Planning.** Straight to the goal unless that segment passes within its
  own ``obstacle_margin_m`` of the pole surface; then toward the tangent
  point of the circle of that clearance, on the side it picked when the
  pole first got in the way (usually the shorter way, not always). It
  replans every step, so it follows the circle around and leaves it when
  the way to the goal is clear. Participants with a small margin cut close.
- **Course correction.** It compares the motion it sees with the direction
  it intended over the same interval. Motion across the intended direction
  builds up a correction against it (gain ``course_correction_gain_per_s``,
  leaking away over ``_CORRECTION_LEAK_S``); too little progress along it
  makes it push the stick further (an effort factor). Both loops are slowed
  for participants with long delays, as operators do (the crossover model):
  otherwise they would oscillate. This is how it pushes
  against assistance that drags it toward another goal, and how it gets
  through the joystick's dead zone on a slow final approach. It never sees
  what a controller did, only where the gripper went.
- **Speed.** ``preferred_speed_m_s``, slowing within ``slowdown_radius_m``
  of the goal as people do on a final approach, never above the joystick's
  maximum. The stick follows the intention with a first-order lag
  (``command_smoothing_s``) and signal-dependent motor noise: an
  Ornstein-Uhlenbeck process of relative size ``motor_noise`` and time
  constant ``motor_noise_time_constant_s``, so a released stick is quiet.
- **Yaw.** In the pick phase it turns the gripper toward the approach
  direction (the bearing from the gripper to the object, frozen within 5 cm
  of it, where the bearing is meaningless) at ``yaw_rate_rad_s``, starting
  when the error exceeds ``yaw_tolerance_rad`` and stopping at half of it.
  The gripper's two fingers make a yaw and the yaw plus pi look the same, so
  it turns the shorter way modulo pi.
- **Trigger.** When it judges itself in place (perceived distance within
  ``tolerance_m``), has stopped, and (pick phase) is aligned, it presses the
  trigger once. With ``trigger_miss_probability`` the press does not
  register. It waits ``retry_wait_s`` beyond its reaction delay to see the
  effect; if nothing changed it looks again more carefully (its bias halves,
  its tolerance tightens) and retries. A release that leaves the object off
  the place (the trial goes on) makes it pick the object up again, wherever
  the view shows it. Holding a wrong object, it lets go.

Traits vary between participants: `PopulationSpec` gives, per trait, a
truncated normal or log-normal (mean, sd, [min, max]); `PopulationSpec.sample`
draws one `ParticipantTraits`. Everything random comes from the
`numpy.random.Generator` given to the participant, drawn in the same amount
every step, so a seed reproduces a trial exactly.

Which output a device uses
--------------------------
A device should feed `SimulatedInput.raw_axes` (pygame-style axis values,
the protocol's ``invert`` flags applied the way a real stick reports them)
through the real joystick's mapping, `study.devices.map_axes`, so dead zone
and scaling treat the simulated participant like a person, and take
`SimulatedInput.trigger` as the trigger edge. `ParticipantScript` does
exactly that as a `study.devices.ScriptedDevice` script. ``command`` (vx,
vy in m/s, wz in rad/s) is what the deflections ask for with a linear
stick and no dead zone: for harnesses without a mapping.

Example::

    import numpy as np
    import ngsc
    from study.participants import ParticipantView, PopulationSpec, SimulatedParticipant

    rng = np.random.default_rng(7)
    traits = PopulationSpec().sample(rng)
    person = SimulatedParticipant(traits, rng, rate_hz=30.0)
    env = ngsc.STUDY_ENVIRONMENTS["E1"]
    view = ParticipantView.from_environment(
        env, time_s=0.0, gripper=env.start, max_speed_m_s=0.1, max_yaw_rate_rad_s=1.0
    )
    person.reset(view)
    step = person.act(view)        # step.raw_axes(joystick), step.trigger
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ngsc.geometry import TABLE_WORKSPACE, Environment, Pose
from study.devices import DeviceAction, Observation, map_axes
from study.errors import Error
from study.protocol import Joystick

FloatArray = NDArray[np.float64]


class ParticipantConfigError(Error, ValueError):
    """A trait, a population entry or a view is invalid; the message names it and its value."""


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
                    raise ParticipantConfigError(
                        f"{name}.{key}: unknown key; use mean, sd, min, max, distribution"
                    )
            try:
                changes[name] = TraitDistribution(**{**base, **dict(entry)})
            except ParticipantConfigError as e:
                raise ParticipantConfigError(f"{name}: {e}") from None
        return cls(**changes)

    def to_mapping(self) -> dict[str, dict[str, Any]]:
        """Every trait's distribution as plain values (the inverse of `from_mapping`)."""
        return {f.name: asdict(getattr(self, f.name)) for f in fields(self)}


def _readonly(a: ArrayLike, shape: tuple[int | None, ...], name: str) -> FloatArray:
    """``a`` as a read-only float array of ``shape`` (None: any length)."""
    v = np.array(a, dtype=float)
    fits = v.ndim == len(shape) and all(
        n is None or n == m for n, m in zip(shape, v.shape, strict=True)
    )
    # Three of these run every control step: a Python loop over the handful
    # of floats costs a fraction of numpy's isfinite-and-reduce.
    if not fits:
        want = "(" + ", ".join("n" if n is None else str(n) for n in shape) + ")"
        raise ParticipantConfigError(f"{name} must have shape {want}, got {v.shape}")
    if not all(map(math.isfinite, v.ravel().tolist())):
        raise ParticipantConfigError(f"{name} must be finite, got {v.tolist()}")
    v.setflags(write=False)
    return v


@dataclass(frozen=True, eq=False)
class ParticipantView:
    """What a participant sees at one control step: the screen and the stick, nothing else.

    Positions in metres in the table frame; ``gripper`` is the reached pose.
    ``grasped_index`` is the object the gripper holds, or None. There is
    deliberately no field for beliefs, F^-1, alpha or robot actions.
    """

    time_s: float
    gripper: Pose
    grasped_index: int | None
    #: centres of all objects, shape (n, 2); a held object moves with the gripper
    object_positions_m: FloatArray
    #: the red object
    target_index: int
    obstacle_center_m: FloatArray
    obstacle_radius_m: float
    place_m: FloatArray
    #: planar speed at full stick deflection
    max_speed_m_s: float
    #: yaw rate at full twist
    max_yaw_rate_rad_s: float

    def __post_init__(self) -> None:
        if not math.isfinite(self.time_s):
            raise ParticipantConfigError(f"time_s must be finite, got {self.time_s}")
        objects = _readonly(self.object_positions_m, (None, 2), "object_positions_m")
        n = objects.shape[0]
        if n < 1:
            raise ParticipantConfigError("object_positions_m must hold at least one object")
        object.__setattr__(self, "object_positions_m", objects)
        object.__setattr__(
            self, "obstacle_center_m", _readonly(self.obstacle_center_m, (2,), "obstacle_center_m")
        )
        object.__setattr__(self, "place_m", _readonly(self.place_m, (2,), "place_m"))
        if not 0 <= self.target_index < n:
            raise ParticipantConfigError(
                f"target_index must be in [0, {n - 1}], got {self.target_index}"
            )
        if self.grasped_index is not None and not 0 <= self.grasped_index < n:
            raise ParticipantConfigError(
                f"grasped_index must be None or in [0, {n - 1}], got {self.grasped_index}"
            )
        for name in ("obstacle_radius_m", "max_speed_m_s", "max_yaw_rate_rad_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ParticipantConfigError(f"{name} must be > 0, got {value}")

    @classmethod
    def from_observation(cls, observation: Observation, joystick: Joystick) -> ParticipantView:
        """The view of a trial loop's `study.devices.Observation` at the protocol's joystick."""
        x, y, yaw = (float(v) for v in observation.gripper)
        return cls(
            time_s=float(observation.t_s),
            gripper=Pose(x, y, yaw),
            grasped_index=observation.held,
            object_positions_m=np.asarray(observation.objects, dtype=float),
            target_index=observation.target_index,
            obstacle_center_m=observation.obstacle.center,
            obstacle_radius_m=observation.obstacle.radius_m,
            place_m=observation.place.center,
            max_speed_m_s=joystick.max_speed_m_s,
            max_yaw_rate_rad_s=joystick.max_yaw_rate_rad_s,
        )

    @classmethod
    def from_environment(
        cls,
        env: Environment,
        *,
        time_s: float,
        gripper: Pose,
        max_speed_m_s: float,
        max_yaw_rate_rad_s: float,
        grasped_index: int | None = None,
        object_positions_m: ArrayLike | None = None,
    ) -> ParticipantView:
        """The view of ``env`` with the gripper at ``gripper``; objects where ``env`` puts them
        unless ``object_positions_m`` says otherwise (a held or dropped object moves)."""
        objects = env.object_positions() if object_positions_m is None else object_positions_m
        return cls(
            time_s=time_s,
            gripper=gripper,
            grasped_index=grasped_index,
            object_positions_m=np.asarray(objects, dtype=float),
            target_index=env.target_index,
            obstacle_center_m=env.obstacle.center,
            obstacle_radius_m=env.obstacle.radius_m,
            place_m=env.place.center,
            max_speed_m_s=max_speed_m_s,
            max_yaw_rate_rad_s=max_yaw_rate_rad_s,
        )


@dataclass(frozen=True)
class SimulatedInput:
    """What the participant does with the stick in one control step.

    ``roll``, ``pitch``, ``twist`` are the deflections in [-1, 1] in the
    table frame: +roll drives +x, +pitch drives +y, +twist turns +yaw
    (counter-clockwise seen from above). ``trigger`` is True on the one step
    a press happens (an edge, not a held button). ``vx_m_s``, ``vy_m_s``,
    ``wz_rad_s`` are what those deflections ask for with a linear stick and
    no dead zone. A device should use `raw_axes` and ``trigger`` (module
    docstring).
    """

    roll: float
    pitch: float
    twist: float
    trigger: bool
    vx_m_s: float
    vy_m_s: float
    wz_rad_s: float

    @property
    def axes(self) -> tuple[float, float, float]:
        """The deflections as (pitch, roll, twist), each in [-1, 1]."""
        return (self.pitch, self.roll, self.twist)

    @property
    def command(self) -> FloatArray:
        """[vx, vy, wz] (m/s, m/s, rad/s) the deflections ask for, without a dead zone."""
        return np.array([self.vx_m_s, self.vy_m_s, self.wz_rad_s])

    def raw_axes(self, joystick: Joystick) -> list[float]:
        """The axis values, indexed by axis number, as the joystick would report them.

        The protocol's ``invert`` flags say how a device's raw axis relates
        to the table direction; applying them here means the joystick's own
        mapping (`study.devices.map_axes`: dead zone, invert, scale) turns
        these back into the same directions. Axes the mapping does not use
        read 0, like a stick at rest.
        """
        axes = [0.0] * (max(joystick.vx.axis, joystick.vy.axis, joystick.wz.axis) + 1)
        for mapped, value in (
            (joystick.vx, self.roll),
            (joystick.vy, self.pitch),
            (joystick.wz, self.twist),
        ):
            axes[mapped.axis] = -value if mapped.invert else value
        return axes


# Fixed parts of the model. They are constants, not traits, because they
# describe the way people do these things rather than how people differ, and
# the task is not sensitive to them within a plausible range.

#: window over which it judges how the gripper has been moving
_MOTION_WINDOW_S = 0.3
#: relative error of seen speed (speed discrimination Weber fraction ~5-10 %)
_MOTION_NOISE_RELATIVE = 0.08
#: absolute floor of that error: creeping slower than this looks still
_MOTION_NOISE_FLOOR_M_S = 0.002
#: seen speed below which the gripper counts as stopped (a trigger needs it)
_STILL_SPEED_M_S = 0.01
#: the slowest it ever drives toward a goal, relative to its preferred speed
_MIN_APPROACH_FRACTION = 0.25
#: how far out of the tolerance it drifts before it moves again once stopped
_RESTART_FACTOR = 1.5
#: a course correction fades with this time constant once it is not needed
_CORRECTION_LEAK_S = 1.5
#: the sideways correction is at most this large relative to the intention
_MAX_CORRECTION = 1.2
#: effort (stick deflection relative to the intention) stays in this range
_EFFORT_RANGE = (0.6, 3.0)
#: how fast effort follows a relative speed shortfall; it does not leak within
#: a phase, because a stick that needs more push keeps needing it
_EFFORT_RATE_PER_S = 2.0
#: phase a person's correction loops spend on delay at their crossover
#: frequency (McRuer's crossover model: operators choose a gain that leaves
#: a phase margin, ~0.5-0.8 rad of delay phase); it caps both correction
#: rates at this over the loop's total lag
_CROSSOVER_DELAY_PHASE_RAD = 0.7
#: outward push when it finds itself inside its own margin, per margin depth
_MARGIN_PUSH = 0.8
#: length difference at which it takes the shorter way round ~73 % of the time
_SIDE_CHOICE_SCALE_M = 0.03
#: detours that leave the table are this much longer in its eyes
_OFF_TABLE_PENALTY_M = 1.0
#: proportional yaw gain before its rate limit
_YAW_GAIN_PER_S = 3.0
#: within this distance of the object the approach bearing is frozen
_YAW_FREEZE_M = 0.05
#: per-step jitter (sd) of the seen yaw
_YAW_NOISE_RAD = 0.03
#: after a press that did nothing its bias shrinks by this factor...
_BIAS_SHRINK = 0.5
#: ... and its tolerance by this one, down to the floor
_TOLERANCE_SHRINK = 0.8
_TOLERANCE_FLOOR_M = 0.003


def _wrap_half(angle: float) -> float:
    """``angle`` wrapped into [-pi/2, pi/2): a two-finger gripper is symmetric under pi."""
    return (angle + math.pi / 2) % math.pi - math.pi / 2


def _segment_clearance(px: float, py: float, gx: float, gy: float, cx: float, cy: float) -> float:
    """Distance from (cx, cy) to the segment from (px, py) to (gx, gy)."""
    dx, dy = gx - px, gy - py
    length2 = dx * dx + dy * dy
    t = 0.0 if length2 < 1e-18 else min(max(((cx - px) * dx + (cy - py) * dy) / length2, 0.0), 1.0)
    return math.hypot(px + t * dx - cx, py + t * dy - cy)


def _detour_length(
    px: float, py: float, gx: float, gy: float, cx: float, cy: float, r: float, side: int
) -> float:
    """Length of the way from p around the circle (c, r) to g, counter-clockwise if ``side`` > 0.

    Tangent from p, arc, tangent to g; plus a penalty if the arc leaves the table.
    """
    dp = max(math.hypot(px - cx, py - cy), r)
    dg = max(math.hypot(gx - cx, gy - cy), r)
    ap, ag = math.acos(min(r / dp, 1.0)), math.acos(min(r / dg, 1.0))
    phi_p, phi_g = math.atan2(py - cy, px - cx), math.atan2(gy - cy, gx - cx)
    start = phi_p + side * ap
    end = phi_g - side * ag
    arc = ((end - start) * side) % (2.0 * math.pi)
    length = math.sqrt(dp * dp - r * r) + math.sqrt(dg * dg - r * r) + r * arc
    ws = TABLE_WORKSPACE
    for k in range(13):
        a = start + side * arc * k / 12
        x, y = cx + r * math.cos(a), cy + r * math.sin(a)
        if not (ws.x_min_m <= x <= ws.x_max_m and ws.y_min_m <= y <= ws.y_max_m):
            return length + _OFF_TABLE_PENALTY_M
    return length


class SimulatedParticipant:
    """A simulated person at the joystick (module docstring); one instance per participant.

    ``rng`` drives every random choice; the same traits, seed and views give
    the same inputs. ``rate_hz`` is the control rate `act` is called at: it
    sets the time step of the stick's lag and noise.
    """

    def __init__(
        self, traits: ParticipantTraits, rng: np.random.Generator, rate_hz: float = 30.0
    ) -> None:
        if not isinstance(traits, ParticipantTraits):
            raise ParticipantConfigError(
                f"traits must be ParticipantTraits, got {type(traits).__name__}"
            )
        if not isinstance(rng, np.random.Generator):
            raise ParticipantConfigError(
                f"rng must be a numpy.random.Generator, got {type(rng).__name__}"
            )
        if not (math.isfinite(rate_hz) and 0 < rate_hz <= 1000):
            raise ParticipantConfigError(f"rate_hz must be in (0, 1000], got {rate_hz}")
        self.traits = traits
        self.rng = rng
        self.rate_hz = float(rate_hz)
        self._dt = 1.0 / self.rate_hz
        # Everything between pushing the stick and judging the result: the
        # stick's lag, the visual delay, half the motion window.
        lag_s = traits.command_smoothing_s + traits.reaction_delay_s + _MOTION_WINDOW_S / 2
        cap = _CROSSOVER_DELAY_PHASE_RAD / lag_s
        self._correction_gain_per_s = min(traits.course_correction_gain_per_s, cap)
        self._effort_rate_per_s = min(_EFFORT_RATE_PER_S, cap)
        self._trial_started = False
        #: trigger presses it made this trial (registered or not)
        self.presses = 0
        #: presses after which it judged that nothing (or the wrong thing) happened
        self.failed_presses = 0

    def reset(self, view: ParticipantView) -> None:
        """Start a trial at ``view``: fresh buffers, a new perception bias, the stick released."""
        tr = self.traits
        self._t0 = view.time_s
        self._views: deque[ParticipantView] = deque([view])
        self._intents: deque[tuple[float, float, float, float]] = deque()
        bias = self.rng.normal(0.0, 1.0, 2) * tr.perception_bias_sd_m
        self._bias = (float(bias[0]), float(bias[1]))
        self._tolerance_m = tr.tolerance_m
        self._noise = [0.0, 0.0, 0.0]
        self._stick = [0.0, 0.0, 0.0]
        self._mode_key: tuple[str, int | None] | None = None
        self._pending: tuple[float, int | None] | None = None
        self.presses = 0
        self.failed_presses = 0
        self._new_mode()
        self._trial_started = True

    def _new_mode(self) -> None:
        # A new goal: a fresh decision about the way round, no leftover push.
        self._side: int | None = None
        self._correction = [0.0, 0.0]
        self._effort = 1.0
        self._stopped = False
        self._turning = False
        self._frozen_yaw: float | None = None
        self._intents.clear()

    def _seen_view(self, t: float) -> tuple[ParticipantView, ParticipantView]:
        """(the view of ``reaction_delay_s`` ago, the view a motion window before that)."""
        delay = self.traits.reaction_delay_s
        seen = self._views[0]
        for v in reversed(self._views):
            if v.time_s <= t - delay + 1e-9:
                seen = v
                break
        earlier = self._views[0]
        for v in reversed(self._views):
            if v.time_s <= seen.time_s - _MOTION_WINDOW_S + 1e-9:
                earlier = v
                break
        return seen, earlier

    def act(self, view: ParticipantView) -> SimulatedInput:
        """The stick and trigger for this control step, from the delayed, noisy view."""
        if not self._trial_started:
            raise ParticipantConfigError("call reset(view) at the start of a trial before act")
        tr = self.traits
        dt = self._dt
        t = view.time_s
        views = self._views
        if view.time_s < views[-1].time_s:
            raise ParticipantConfigError(
                f"views must come in time order, got {view.time_s} after {views[-1].time_s}"
            )
        views.append(view)
        horizon = t - tr.reaction_delay_s - _MOTION_WINDOW_S - 2 * dt
        while len(views) > 2 and views[1].time_s <= horizon:
            views.popleft()

        # The same draws every step, whatever happens, so that a scene change
        # cannot shift the random stream before the participant has seen it.
        z = self.rng.standard_normal(8).tolist()
        u_miss, u_side = self.rng.random(2).tolist()

        # Motor noise: Ornstein-Uhlenbeck with unit stationary sd.
        decay = math.exp(-dt / tr.motor_noise_time_constant_s)
        kick = math.sqrt(1.0 - decay * decay)
        for i in range(3):
            self._noise[i] = decay * self._noise[i] + kick * z[5 + i]

        seen, earlier = self._seen_view(t)
        if t - self._t0 < tr.start_hesitation_s:
            return SimulatedInput(0.0, 0.0, 0.0, False, 0.0, 0.0, 0.0)

        # Perception: where it believes the gripper is, and how it saw it move.
        px = seen.gripper.x_m + self._bias[0] + tr.perception_noise_m * z[0]
        py = seen.gripper.y_m + self._bias[1] + tr.perception_noise_m * z[1]
        yaw_seen = seen.gripper.yaw_rad + _YAW_NOISE_RAD * z[2]
        window = seen.time_s - earlier.time_s
        if window > 0.5 * dt:
            mvx = (seen.gripper.x_m - earlier.gripper.x_m) / window
            mvy = (seen.gripper.y_m - earlier.gripper.y_m) / window
        else:
            mvx = mvy = 0.0
        motion_sd = _MOTION_NOISE_RELATIVE * math.hypot(mvx, mvy) + _MOTION_NOISE_FLOOR_M_S
        mvx += motion_sd * z[3]
        mvy += motion_sd * z[4]
        seen_speed = math.hypot(mvx, mvy)

        mode, goal = self._mode(seen)
        key = (mode, seen.grasped_index)
        if key != self._mode_key:
            self._new_mode()
            self._mode_key = key

        self._resolve_press(t, seen, mode)

        # Where to go and how fast.
        speed = 0.0
        dx = dy = 0.0
        dist = math.inf
        if goal is not None:
            gx, gy = goal
            dist = math.hypot(gx - px, gy - py)
            if self._stopped:
                if dist > _RESTART_FACTOR * self._tolerance_m:
                    self._stopped = False
            elif dist <= self._tolerance_m:
                self._stopped = True
            if not self._stopped and self._pending is None:
                dx, dy = self._plan(px, py, gx, gy, seen, u_side)
                fraction = min(max(dist / tr.slowdown_radius_m, _MIN_APPROACH_FRACTION), 1.0)
                speed = min(tr.preferred_speed_m_s, seen.max_speed_m_s) * fraction
        self._intents.append((t, dx, dy, speed))
        while self._intents and self._intents[0][0] < horizon:
            self._intents.popleft()

        if speed > 0.0:
            self._correct(seen, earlier, mvx, mvy)

        cx, cy = dx + self._correction[0], dy + self._correction[1]
        norm = math.hypot(cx, cy)
        if speed > 0.0 and norm > 1e-9:
            scale = speed * self._effort / norm
            want_x, want_y = cx * scale, cy * scale
        else:
            want_x = want_y = 0.0

        want_wz, aligned = self._yaw(mode, px, py, goal, yaw_seen, dist, seen)

        # The stick lags the intention, and wobbles in proportion to it.
        if tr.command_smoothing_s > 0:
            a = 1.0 - math.exp(-dt / tr.command_smoothing_s)
        else:
            a = 1.0
        stick = self._stick
        stick[0] += a * (want_x - stick[0])
        stick[1] += a * (want_y - stick[1])
        stick[2] += a * (want_wz - stick[2])
        planar = math.hypot(stick[0], stick[1])
        vx = stick[0] + tr.motor_noise * planar * self._noise[0]
        vy = stick[1] + tr.motor_noise * planar * self._noise[1]
        wz = stick[2] + tr.motor_noise * abs(stick[2]) * self._noise[2]
        vmax, wmax = seen.max_speed_m_s, seen.max_yaw_rate_rad_s
        v = math.hypot(vx, vy)
        if v > vmax:
            vx, vy = vx * vmax / v, vy * vmax / v
        wz = min(max(wz, -wmax), wmax)

        trigger = False
        if self._pending is None and seen_speed <= _STILL_SPEED_M_S:
            wants_press = (mode == "drop") or (
                goal is not None and self._stopped and (mode != "pick" or aligned)
            )
            if wants_press:
                self.presses += 1
                self._pending = (t, seen.grasped_index)
                trigger = bool(u_miss >= tr.trigger_miss_probability)

        roll = min(max(vx / vmax, -1.0), 1.0)
        pitch = min(max(vy / vmax, -1.0), 1.0)
        twist = min(max(wz / wmax, -1.0), 1.0)
        return SimulatedInput(roll, pitch, twist, trigger, roll * vmax, pitch * vmax, twist * wmax)

    def _mode(self, seen: ParticipantView) -> tuple[str, tuple[float, float] | None]:
        """(what it is doing, its goal): pick the red object, place it, drop a wrong one, done."""
        held = seen.grasped_index
        place = (float(seen.place_m[0]), float(seen.place_m[1]))
        if held is None:
            obj = seen.object_positions_m[seen.target_index]
            ox, oy = float(obj[0]), float(obj[1])
            if math.hypot(ox - place[0], oy - place[1]) <= self.traits.tolerance_m:
                return "done", None
            return "pick", (ox, oy)
        if held == seen.target_index:
            return "place", place
        return "drop", None

    def _resolve_press(self, t: float, seen: ParticipantView, mode: str) -> None:
        """Decide, from what it now sees, whether its last press worked."""
        if self._pending is None:
            return
        pressed_at, held_before = self._pending
        changed = seen.time_s >= pressed_at and seen.grasped_index != held_before
        if changed:
            self._pending = None
            # Let go of the red object and it is not on the place: the
            # judgement was off even though the press registered.
            if held_before == seen.target_index and mode == "pick":
                self._judged_wrong()
        elif t >= pressed_at + self.traits.reaction_delay_s + self.traits.retry_wait_s:
            self._pending = None
            self._judged_wrong()

    def _judged_wrong(self) -> None:
        # Looking again, more carefully: the steady misjudgement shrinks and
        # it demands to be closer before the next press.
        self.failed_presses += 1
        self._bias = (self._bias[0] * _BIAS_SHRINK, self._bias[1] * _BIAS_SHRINK)
        self._tolerance_m = max(self._tolerance_m * _TOLERANCE_SHRINK, _TOLERANCE_FLOOR_M)
        self._stopped = False

    def _plan(
        self, px: float, py: float, gx: float, gy: float, seen: ParticipantView, u_side: float
    ) -> tuple[float, float]:
        """The unit direction it intends: straight to the goal, or around the pole by its margin."""
        cx, cy = float(seen.obstacle_center_m[0]), float(seen.obstacle_center_m[1])
        r_obs = seen.obstacle_radius_m
        # A goal next to the pole cannot be reached with a margin larger than
        # its own clearance; a person accepts coming that close to it.
        goal_clearance = math.hypot(gx - cx, gy - cy) - r_obs
        margin = min(self.traits.obstacle_margin_m, 0.8 * max(goal_clearance, 0.0))
        radius = r_obs + margin
        dp = math.hypot(px - cx, py - cy)
        r_plan = min(radius, dp)
        ex, ey = gx - px, gy - py
        eg = math.hypot(ex, ey)
        if eg < 1e-9:
            return 0.0, 0.0
        if _segment_clearance(px, py, gx, gy, cx, cy) >= r_plan - 1e-4:
            return ex / eg, ey / eg
        if self._side is None:
            ccw = _detour_length(px, py, gx, gy, cx, cy, radius, 1)
            cw = _detour_length(px, py, gx, gy, cx, cy, radius, -1)
            shorter, longer = (1, -1) if ccw <= cw else (-1, 1)
            p_shorter = 1.0 / (1.0 + math.exp(-abs(ccw - cw) / _SIDE_CHOICE_SCALE_M))
            self._side = shorter if u_side < p_shorter else longer
        side = self._side
        phi = math.atan2(py - cy, px - cx)
        nx, ny = math.cos(phi), math.sin(phi)
        tx, ty = -side * ny, side * nx
        if dp > r_plan + 1e-6:
            a = phi + side * math.acos(r_plan / dp)
            wx, wy = cx + r_plan * math.cos(a) - px, cy + r_plan * math.sin(a) - py
            w = math.hypot(wx, wy)
            dx, dy = (wx / w, wy / w) if w > 1e-4 else (tx, ty)
        else:
            dx, dy = tx, ty
        if dp < radius and margin > 1e-6:
            push = _MARGIN_PUSH * (radius - dp) / margin
            dx, dy = dx + push * nx, dy + push * ny
            n = math.hypot(dx, dy)
            dx, dy = dx / n, dy / n
        return dx, dy

    def _correct(
        self, seen: ParticipantView, earlier: ParticipantView, mvx: float, mvy: float
    ) -> None:
        """Update the course correction and effort from the seen motion against the intention."""
        tr = self.traits
        dt = self._dt
        leak = dt / _CORRECTION_LEAK_S
        self._correction[0] -= leak * self._correction[0]
        self._correction[1] -= leak * self._correction[1]
        # The intentions that produced the motion it sees: those of the same interval.
        sx = sy = ss = 0.0
        count = 0
        for ti, dxi, dyi, si in self._intents:
            if earlier.time_s - 1e-9 <= ti <= seen.time_s + 1e-9:
                if si <= 0.0:
                    return
                sx, sy, ss = sx + dxi, sy + dyi, ss + si
                count += 1
        if count < 2:
            return
        mean_dir = math.hypot(sx, sy) / count
        # While it was turning, the motion lags any one intention: no verdict.
        if mean_dir < 0.9:
            return
        ux, uy = sx / (mean_dir * count), sy / (mean_dir * count)
        intended_speed = ss / count
        along = mvx * ux + mvy * uy
        perp_x, perp_y = mvx - along * ux, mvy - along * uy
        ref = max(intended_speed, 0.5 * tr.preferred_speed_m_s)
        gain = self._correction_gain_per_s
        self._correction[0] -= dt * gain * perp_x / ref
        self._correction[1] -= dt * gain * perp_y / ref
        c = math.hypot(self._correction[0], self._correction[1])
        if c > _MAX_CORRECTION:
            self._correction[0] *= _MAX_CORRECTION / c
            self._correction[1] *= _MAX_CORRECTION / c
        shortfall = (intended_speed - along) / ref
        self._effort += dt * self._effort_rate_per_s * shortfall
        self._effort = min(max(self._effort, _EFFORT_RANGE[0]), _EFFORT_RANGE[1])

    def _yaw(
        self,
        mode: str,
        px: float,
        py: float,
        goal: tuple[float, float] | None,
        yaw_seen: float,
        dist: float,
        seen: ParticipantView,
    ) -> tuple[float, bool]:
        """(the yaw rate it wants, whether it judges the gripper aligned for a grasp)."""
        if mode != "pick" or goal is None:
            self._turning = False
            return 0.0, True
        tr = self.traits
        if dist > _YAW_FREEZE_M:
            self._frozen_yaw = None
            bearing = math.atan2(goal[1] - py, goal[0] - px)
        else:
            if self._frozen_yaw is None:
                self._frozen_yaw = math.atan2(goal[1] - py, goal[0] - px)
            bearing = self._frozen_yaw
        error = _wrap_half(bearing - yaw_seen)
        if self._turning:
            if abs(error) < 0.5 * tr.yaw_tolerance_rad:
                self._turning = False
        elif abs(error) > tr.yaw_tolerance_rad:
            self._turning = True
        rate = min(tr.yaw_rate_rad_s, seen.max_yaw_rate_rad_s)
        wz = min(max(_YAW_GAIN_PER_S * error, -rate), rate) if self._turning else 0.0
        return wz, abs(error) <= tr.yaw_tolerance_rad


class ParticipantScript:
    """One trial of a simulated participant as a `study.devices.ScriptedDevice` script.

    Each call turns the trial loop's `Observation` into a `ParticipantView`,
    lets the participant act, and maps its raw axes through the joystick's
    own `study.devices.map_axes`; the trigger becomes the grasp edge. The
    first call of a script resets the participant, so make one script per
    trial (``PyBulletRunner.script_factory``) and keep one
    `SimulatedParticipant` per participant across its trials::

        person = SimulatedParticipant(traits, rng, spec.control_rate_hz)
        device = ScriptedDevice(ParticipantScript(person, spec.joystick))
    """

    def __init__(self, participant: SimulatedParticipant, joystick: Joystick) -> None:
        self.participant = participant
        self.joystick = joystick
        self._started = False
        #: the participant's last input, for logging its traits' effect
        self.last_input: SimulatedInput | None = None

    def __call__(self, observation: Observation) -> DeviceAction:
        """The device reading for this step: the mapped command and the trigger edge."""
        view = ParticipantView.from_observation(observation, self.joystick)
        if not self._started:
            self.participant.reset(view)
            self._started = True
        step = self.participant.act(view)
        self.last_input = step
        command = map_axes(step.raw_axes(self.joystick), self.joystick)
        return DeviceAction(command, grasp=step.trigger)

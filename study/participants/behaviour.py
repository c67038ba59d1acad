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

The behaviours below are each off when their trait is 0 (the default of
`ParticipantTraits`; `PopulationSpec` gives them the population's spread).
Their random numbers come from a second generator, spawned from the
participant's (`SimulatedParticipant`), so switching them on or off leaves
every other draw where it was.

- **Wander.** Its heading wanders: the planned direction turns by an angle
  that follows an Ornstein-Uhlenbeck process of stationary sd
  ``wander_sd_rad`` and time constant `_WANDER_TIME_CONSTANT_S`, fading out
  within ``slowdown_radius_m`` of the goal and near the pole's margin. People
  leave deviations that do not matter for the goal uncorrected, so no two
  paths are alike; the course correction takes the wandered heading as the
  intended one.
- **Border following.** Per goal, with ``border_following_probability``, it
  goes the way along the table's edge (the paper: "dragging along the
  workspace boundary"): it heads for the edge of the shortest such way at a
  slant, slides along it leaning a little into it (the trial loop clips the
  gripper to the workspace), and leaves it toward the goal once the goal is
  within its slowdown radius or the way to it turns `_BORDER_LEAVE_RAD` from
  the edge. An edge it would barely slide along, or whose way passes the
  pole within its margin, is no way; it keeps its margin around the pole as
  ever.
- **Approach spread.** Per goal, its final approach comes in at an angle
  drawn from N(0, ``approach_spread_rad``) to the straight one (the paper:
  "approaching the place position from various directions"): it plans via
  a point `_APPROACH_POINT_M` out from the goal along that direction, then
  straight in.
- **Overshoot.** It brakes late: on the first arrival at a goal it slows
  down as if the goal were ``overshoot_fraction * slowdown_radius_m``
  further on, and brakes only once it sees itself at or past it (its
  reaction delay later), so it passes the goal and comes back in a slower
  corrective submovement (Meyer et al. 1988, Elliott et al. 2001).
- **Response to assistance.** Seen motion at an angle to the way it means
  to go makes it push harder: effort rises with (1 - cos of the angle)
  times ``assistance_response``, up to (1 + ``assistance_response``) times
  the effort loop's own limit; motion that agrees and is fast enough lets
  effort fall back toward 1 faster. Users fight assistance that takes them
  elsewhere (the paper, Section VIII; Dragan & Srinivasa 2013).
- **Fighting a wrong goal.** A sideways drag toward another object (one
  ahead, on the side it drags to), or away from the goal it heads for,
  that goes on for a few tenths of a second (`_FIGHT_ONSET_S`) is
  corrected up to (1 + ``goal_fight_gain``) times harder, beyond the usual
  limit of a correction, and the correction then adds to the stick's
  deflection instead of only turning it: the paper's
  "exaggerated opposing command to fight off the autonomous robot
  actions". Its loop is then faster than a stable one, so the fight
  wobbles (the paper's "noisy trajectories ... near the objects"). A drag
  is what the robot adds to the participant's own push: the gripper's seen
  motion less the stick of the steps that moved it (an efference copy;
  Wolpert, Ghahramani & Jordan 1995), averaged over `_DRAG_WATCH_S`. Its
  own wandering and corrections are not a drag, so under direct control it
  has nothing to fight. It judges by the objects and the gripper's motion
  on the screen and by its own stick, never by what the robot believes.
- **Caution near the pole, through the camera.** It slows down by up to
  ``camera_caution`` as the gap between gripper and pole looks smaller on
  the screen, from `_CAUTION_RANGE_M` in. How long a gap looks comes from the
  trial's camera (`study.sim.camera`): the projection's Jacobian at the pole,
  normalised to a mean scale of 1, once a trial; a gap along the line of
  sight looks shorter than one across it, so it is more cautious there.
  Without a camera, gaps look as long as they are.

Traits vary between participants: `PopulationSpec` gives, per trait, a
truncated normal or log-normal (mean, sd, [min, max]); `PopulationSpec.sample`
draws one `ParticipantTraits`. Everything random comes from the
`numpy.random.Generator` given to the participant (and the generator
spawned from it), drawn in the same amount every step, so a seed
reproduces a trial exactly.

Which output a device uses
--------------------------
A device should feed `SimulatedInput.raw_axes` (pygame-style axis values,
the protocol's ``invert`` flags applied the way a real stick reports them)
through the real joystick's mapping, `study.devices.mapping.map_axes`, so dead zone
and scaling treat the simulated participant like a person, and take
`SimulatedInput.trigger` as the trigger edge. `study.participants.script.ParticipantScript` does
exactly that as a `study.devices.scripted.ScriptedDevice` script. ``command`` (vx,
vy in m/s, wz in rad/s) is what the deflections ask for with a linear
stick and no dead zone: for harnesses without a mapping.

Example::

    import numpy as np
    import ngsc
    from study.participants.behaviour import SimulatedParticipant
    from study.participants.traits import PopulationSpec
    from study.participants.view import ParticipantView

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
from bisect import bisect_left, bisect_right
from collections import deque
from itertools import islice
from operator import attrgetter, itemgetter

import numpy as np

from ngsc.geometry import TABLE_WORKSPACE, Workspace, wrap_angle
from study.errors import ParticipantConfigError
from study.participants.traits import ParticipantTraits
from study.participants.view import ParticipantView, SimulatedInput
from study.sim.camera import Camera, project
from study.sim.ik import DEFAULT_FRAME, TableFrame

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

#: time constant of the heading's wander (an Ornstein-Uhlenbeck process on its angle):
#: slow enough to bend a path, not to wobble it
_WANDER_TIME_CONSTANT_S = 1.2
#: the wander fades out within this distance of the pole's margin
_WANDER_POLE_FADE_M = 0.03
#: on a border route it leaves the edge once the way to the goal turns this far from it
_BORDER_LEAVE_RAD = math.radians(60.0)
_BORDER_LEAVE_COT = 1.0 / math.tan(_BORDER_LEAVE_RAD)
#: a border route must slide at least this far along the edge to be one
_BORDER_MIN_SLIDE_M = 0.05
#: it heads for the edge this much along it per unit of distance to it (~27 degrees)
_BORDER_APPROACH_SLOPE = 0.5
_BORDER_APPROACH_NORM = math.hypot(1.0, _BORDER_APPROACH_SLOPE)
#: within this perceived distance of the edge it is on it; it aims this far beyond it
_BORDER_REACH_M = 0.02
#: ... and it is off it again (pushed or dragged away) beyond this one
_BORDER_LOST_M = 0.05
#: sliding, it leans into the edge by this much of its direction (the table clips the gripper)
_BORDER_LEAN = 0.2
#: the approach point lies this far out from the goal, along the approach direction
_APPROACH_POINT_M = 0.08
#: within this distance of the approach point it turns in toward the goal ...
_APPROACH_REACHED_M = 0.02
#: ... as it does if it finds itself this close to the goal first
_APPROACH_INSIDE_M = 0.04
#: a goal that moves further than this gets a new way to it
_GOAL_MOVED_M = 0.02
#: the approach point keeps this far inside the table's edges
_APPROACH_INSET_M = 0.01
#: apparent gap to the pole (image-plane metres at the pole) within which caution slows it
_CAUTION_RANGE_M = 0.06
#: the seen motion judges the assistance's direction only above this fraction of the speed
_RESPONSE_MIN_MOTION = 0.3
#: motion within this angle of the intention agrees with it (~20 degrees)
_AGREE_COS = math.cos(math.radians(20.0))
#: a sideways drift counts as a drag (toward another object, or away) above this fraction
#: of the speed: motion noise alone stays below it
_FIGHT_MIN_DRIFT = 0.15
#: a drift points away from the goal when the goal lies this far (sine) to the other side ...
_FIGHT_AWAY_SIN = math.sin(math.radians(10.0))
#: ... while it heads for the goal within this angle (cosine)
_FIGHT_HEADING_COS = math.cos(math.radians(30.0))
#: how long a drag must go on before it fights it in full (time constant)
_FIGHT_ONSET_S = 0.3
#: time constant (s) of its estimate of what the robot adds to its push (a drag is judged on
#: it: one step's misjudged motion is not a drag)
_DRAG_WATCH_S = 0.3
#: step (m) of the finite differences of the camera's projection at the pole
_SCREEN_STEP_M = 1e-3

#: the second stream's draws of a participant that needs none
_NO_DRAWS = [0.0, 0.0, 0.0]
#: steps of the second stream drawn at a time
_DRAWS_AHEAD = 64

#: the stick at rest, as it is before the first input
_RELEASED = SimulatedInput(0.0, 0.0, 0.0, False, 0.0, 0.0, 0.0)
#: the times (s) the buffers of views, of intentions and of pushes are ordered by
_TIME_S = attrgetter("time_s")
_TIME_OF_ENTRY = itemgetter(0)


def _segment_clearance(px: float, py: float, gx: float, gy: float, cx: float, cy: float) -> float:
    """Distance from (cx, cy) to the segment from (px, py) to (gx, gy)."""
    dx, dy = gx - px, gy - py
    length2 = dx * dx + dy * dy
    t = 0.0 if length2 < 1e-18 else min(max(((cx - px) * dx + (cy - py) * dy) / length2, 0.0), 1.0)
    return math.hypot(px + t * dx - cx, py + t * dy - cy)


def _detour_length(
    px: float,
    py: float,
    gx: float,
    gy: float,
    cx: float,
    cy: float,
    r: float,
    side: int,
    ws: Workspace,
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
    for k in range(13):
        a = start + side * arc * k / 12
        x, y = cx + r * math.cos(a), cy + r * math.sin(a)
        if not (ws.x_min_m <= x <= ws.x_max_m and ws.y_min_m <= y <= ws.y_max_m):
            return length + _OFF_TABLE_PENALTY_M
    return length


#: a border route: (normal axis, the edge's coordinate on it, outward sign, slide sign,
#: the coordinate along the edge where it leaves it)
_BorderRoute = tuple[int, float, float, float, float]


def _border_route(
    px: float,
    py: float,
    gx: float,
    gy: float,
    ws: Workspace,
    cx: float,
    cy: float,
    radius: float,
) -> _BorderRoute | None:
    """The shortest way from p to g along an edge of ``ws`` that keeps ``radius`` from (cx, cy).

    The way heads for the edge at `_BORDER_APPROACH_SLOPE`, slides along it
    toward g and leaves it where the way to g turns `_BORDER_LEAVE_RAD` from
    it. An edge it would slide along for less than `_BORDER_MIN_SLIDE_M`, or
    whose way passes the pole closer than ``radius``, is no way; None if no
    edge is one.
    """
    best: _BorderRoute | None = None
    best_length = math.inf
    edges = (
        (0, ws.x_min_m, -1.0),
        (0, ws.x_max_m, 1.0),
        (1, ws.y_min_m, -1.0),
        (1, ws.y_max_m, 1.0),
    )
    for axis, edge, out in edges:
        if axis == 0:
            dp, dg, ap, ag = out * (edge - px), out * (edge - gx), py, gy
        else:
            dp, dg, ap, ag = out * (edge - py), out * (edge - gy), px, gx
        dp, dg = max(dp, 0.0), max(dg, 0.0)
        if ag == ap:
            continue
        side = 1.0 if ag > ap else -1.0
        arrive = ap + side * _BORDER_APPROACH_SLOPE * dp
        leave = ag - side * _BORDER_LEAVE_COT * dg
        slide = side * (leave - arrive)
        if slide < _BORDER_MIN_SLIDE_M:
            continue
        if axis == 0:
            (ax, ay), (lx, ly) = (edge, arrive), (edge, leave)
        else:
            (ax, ay), (lx, ly) = (arrive, edge), (leave, edge)
        clearance = min(
            _segment_clearance(px, py, ax, ay, cx, cy),
            _segment_clearance(ax, ay, lx, ly, cx, cy),
            _segment_clearance(lx, ly, gx, gy, cx, cy),
        )
        if clearance < radius:
            continue
        length = dp * _BORDER_APPROACH_NORM + slide + dg * math.hypot(1.0, _BORDER_LEAVE_COT)
        if length < best_length:
            best, best_length = (axis, edge, out, side, leave), length
    return best


#: the image-plane metric of no camera: the table plane as it is
_FLAT_SCREEN = (1.0, 0.0, 1.0, 1.0)


def _screen_metric(
    camera: Camera, frame: TableFrame, cx: float, cy: float
) -> tuple[float, float, float, float]:
    """(a, b, c, smallest scale): how table-plane offsets at (cx, cy) look through ``camera``.

    J is the 2 x 2 Jacobian of the projection at the point (at the gripper's
    height, where the gap is seen), normalised so that its mean singular
    value is 1; an offset (dx, dy) looks |J (dx, dy)| long, whose square is
    a dx^2 + 2 b dx dy + c dy^2. Pixels are square, so the window's size
    does not matter. A point behind the camera gets the flat metric.
    """
    h = frame.gripper_height_m
    table = ((cx, cy), (cx + _SCREEN_STEP_M, cy), (cx, cy + _SCREEN_STEP_M))
    points = [(*frame.to_world(x, y), h) for x, y in table]
    uvd = project(camera, points, 640, 480)
    if float(uvd[:, 2].min()) <= 0.0:
        return _FLAT_SCREEN
    jac = np.column_stack(
        [(uvd[1, :2] - uvd[0, :2]) / _SCREEN_STEP_M, (uvd[2, :2] - uvd[0, :2]) / _SCREEN_STEP_M]
    )
    sv = np.linalg.svd(jac, compute_uv=False)
    mean = float(sv.mean())
    if not mean > 0.0:
        return _FLAT_SCREEN
    jac /= mean
    m = jac.T @ jac
    return float(m[0, 0]), float(m[0, 1]), float(m[1, 1]), float(sv.min()) / mean


class SimulatedParticipant:
    """A simulated person at the joystick (module docstring).

    ``rng`` drives every random choice; the same traits, seed and views give
    the same inputs. `reset` starts each trial, but the stream of ``rng``
    goes on across trials: for trials that do not depend on the ones before
    them (or on how often one was re-run), make one per trial with a seed of
    the trial's own, as the dry-run does (`study.runtime.dryrun.trial_noise_seed`).
    ``rate_hz`` is the control rate `act` is called at: it sets the time
    step of the stick's lag and noise. ``workspace`` is the
    task's (`ngsc.task.TaskRules.workspace`): the table it plans its way
    around the pole on, and whose edges it may follow. ``camera`` is the
    trial's view (`study.runtime.runner.TrialSpec.camera`) of the table that
    ``frame`` places in the world: it sets how close the pole looks. None:
    every gap looks as long as it is on the table.

    The behaviours whose traits are 0 unless given (``wander_sd_rad`` to
    ``camera_caution``) draw from a generator of their own, spawned from
    ``rng`` (`numpy.random.Generator.spawn` does not advance ``rng``): with
    those traits at 0 a participant draws and does exactly what it did
    before they were modelled.
    """

    def __init__(
        self,
        traits: ParticipantTraits,
        rng: np.random.Generator,
        rate_hz: float = 30.0,
        workspace: Workspace = TABLE_WORKSPACE,
        camera: Camera | None = None,
        frame: TableFrame = DEFAULT_FRAME,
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
        if camera is not None and not isinstance(camera, Camera):
            raise ParticipantConfigError(
                f"camera must be a study.sim.camera.Camera or None, got {type(camera).__name__}"
            )
        self.traits = traits
        self.rng = rng
        # The second stream: spawning uses rng's SeedSequence, not its state.
        try:
            self._rng2 = rng.spawn(1)[0]
        except TypeError:
            raise ParticipantConfigError(
                "rng must be made from a seed (numpy.random.default_rng), so that it can spawn"
            ) from None
        self._draws2 = (
            traits.wander_sd_rad > 0.0
            or traits.border_following_probability > 0.0
            or traits.approach_spread_rad > 0.0
        )
        #: the second stream's draws for the steps ahead, the next one last
        self._ahead: list[list[float]] = []
        self.camera = camera
        self.frame = frame
        #: the pole (x, y) the image-plane metric is for, and the metric (`_screen_metric`)
        self._screen_at: tuple[float, float] | None = None
        self._screen = _FLAT_SCREEN
        self.workspace = workspace
        self.rate_hz = float(rate_hz)
        self._dt = 1.0 / self.rate_hz
        # Everything between pushing the stick and judging the result: the
        # stick's lag, the visual delay, half the motion window.
        lag_s = traits.command_smoothing_s + traits.reaction_delay_s + _MOTION_WINDOW_S / 2
        cap = _CROSSOVER_DELAY_PHASE_RAD / lag_s
        self._correction_gain_per_s = min(traits.course_correction_gain_per_s, cap)
        self._effort_rate_per_s = min(_EFFORT_RATE_PER_S, cap)
        # Fighting the robot, people push the stick further than a sluggish
        # stick alone would make them.
        self._effort_max = _EFFORT_RANGE[1] * (1.0 + traits.assistance_response)
        # The motor noise's decay per step and the kick that keeps its sd at 1,
        # and the fraction of the way to the intention the stick moves per step.
        self._noise_decay = math.exp(-self._dt / traits.motor_noise_time_constant_s)
        self._noise_kick = math.sqrt(1.0 - self._noise_decay * self._noise_decay)
        if traits.command_smoothing_s > 0:
            self._stick_follow = 1.0 - math.exp(-self._dt / traits.command_smoothing_s)
        else:
            self._stick_follow = 1.0
        # The heading wander: Ornstein-Uhlenbeck with the trait's stationary sd.
        self._wander_decay = math.exp(-self._dt / _WANDER_TIME_CONSTANT_S)
        self._wander_kick = traits.wander_sd_rad * math.sqrt(1.0 - self._wander_decay**2)
        self._wander = 0.0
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
        #: (time, unit direction x, y, speed) it intended since this goal, as far back as the views
        self._intents: deque[tuple[float, float, float, float]] = deque()
        #: (time, vx, vy) of the stick it pushed, as far back as the views: what it knows it
        #: asked for (its efference copy), whatever the robot then did
        self._pushes: deque[tuple[float, float, float]] = deque()
        #: what it judges the robot adds to its push (m/s, `_DRAG_WATCH_S`)
        self._drag = (0.0, 0.0)
        bias = self.rng.normal(0.0, 1.0, 2) * tr.perception_bias_sd_m
        self._bias = (float(bias[0]), float(bias[1]))
        self._tolerance_m = tr.tolerance_m
        self._noise = (0.0, 0.0, 0.0)
        self._stick = (0.0, 0.0, 0.0)
        # The wander starts where it would be at any time (its stationary law).
        self._wander = 0.0
        if tr.wander_sd_rad > 0.0:
            self._wander = tr.wander_sd_rad * float(self._rng2.standard_normal())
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
        # The way to this goal (`_begin_goal`): along an edge, via an approach point.
        self._border: _BorderRoute | None = None
        self._on_edge = False
        self._approach: tuple[float, float] | None = None
        #: how much further on than the goal it brakes for, until it sees itself there
        self._overshoot_m = 0.0
        #: how much it is fighting a drag (1 when it sees one, leaking away after)
        self._fight = 0.0
        #: the goal the way was decided for
        self._way_to: tuple[float, float] | None = None

    def _seen_view(self, t: float) -> tuple[ParticipantView, ParticipantView]:
        """(the view of ``reaction_delay_s`` ago, the view a motion window before that).

        Each is the latest view at least that old, or the oldest view if none
        is (the buffer is in time order, `act`).
        """
        views = self._views
        i = bisect_right(views, t - self.traits.reaction_delay_s + 1e-9, key=_TIME_S)
        seen = views[max(i - 1, 0)]
        j = bisect_right(views, seen.time_s - _MOTION_WINDOW_S + 1e-9, key=_TIME_S)
        return seen, views[max(j - 1, 0)]

    def act(self, view: ParticipantView) -> SimulatedInput:
        """The stick and trigger for this control step, from the delayed, noisy view."""
        if not self._trial_started:
            raise ParticipantConfigError("call reset(view) at the start of a trial before act")
        tr = self.traits
        dt = self._dt
        t = view.time_s
        views = self._views
        if t < views[-1].time_s:
            raise ParticipantConfigError(
                f"views must come in time order, got {t} after {views[-1].time_s}"
            )
        views.append(view)
        horizon = t - tr.reaction_delay_s - _MOTION_WINDOW_S - 2 * dt
        while len(views) > 2 and views[1].time_s <= horizon:
            views.popleft()

        # The same draws every step, whatever happens, so that a scene change
        # cannot shift the random stream before the participant has seen it.
        z = self.rng.standard_normal(8).tolist()
        u_miss, u_side = self.rng.random(2).tolist()
        # The second stream's draws, alike every step: (wander, approach
        # angle, border choice), whether used or not.
        w = _NO_DRAWS
        if self._draws2:
            # drawn ahead, a batch at a time: one call costs as much as many numbers
            if not self._ahead:
                batch = self._rng2.standard_normal((_DRAWS_AHEAD, 3)).tolist()
                batch.reverse()
                self._ahead = batch
            w = self._ahead.pop()
            if self._wander_kick > 0.0:
                self._wander = self._wander_decay * self._wander + self._wander_kick * w[0]

        # Motor noise: Ornstein-Uhlenbeck with unit stationary sd.
        decay, kick = self._noise_decay, self._noise_kick
        n0, n1, n2 = self._noise
        self._noise = (decay * n0 + kick * z[5], decay * n1 + kick * z[6], decay * n2 + kick * z[7])

        seen, earlier = self._seen_view(t)
        if t - self._t0 < tr.start_hesitation_s:
            return _RELEASED

        # Perception: where it believes the gripper is, and how it saw it move.
        gripper, gripper_before = seen.gripper, earlier.gripper
        px = gripper.x_m + self._bias[0] + tr.perception_noise_m * z[0]
        py = gripper.y_m + self._bias[1] + tr.perception_noise_m * z[1]
        yaw_seen = gripper.yaw_rad + _YAW_NOISE_RAD * z[2]
        window = seen.time_s - earlier.time_s
        if window > 0.5 * dt:
            mvx = (gripper.x_m - gripper_before.x_m) / window
            mvy = (gripper.y_m - gripper_before.y_m) / window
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
            if goal is not None:
                self._begin_goal(px, py, goal, seen, w[1], w[2])
        elif goal is not None and self._way_to is not None:
            # The goal moved (an object it has seen jump): it decides the way anew.
            if math.hypot(goal[0] - self._way_to[0], goal[1] - self._way_to[1]) > _GOAL_MOVED_M:
                self._begin_goal(px, py, goal, seen, w[1], w[2])

        if self._pending is not None:
            self._resolve_press(t, seen, mode, *self._pending)

        # Where to go and how fast.
        speed = 0.0
        dx = dy = ix = iy = 0.0
        dist = math.inf
        if goal is not None:
            gx, gy = goal
            dist = math.hypot(gx - px, gy - py)
            # Braking late, it brakes once it sees itself at or past the goal.
            if (
                self._overshoot_m > 0.0
                and dist < tr.slowdown_radius_m
                and mvx * (gx - px) + mvy * (gy - py) <= 0.0
            ):
                self._overshoot_m = 0.0
            if self._stopped:
                if dist > _RESTART_FACTOR * self._tolerance_m:
                    self._stopped = False
            elif dist <= self._tolerance_m and self._overshoot_m <= 0.0:
                self._stopped = True
            if not self._stopped and self._pending is None:
                dx, dy, ix, iy = self._way(px, py, gx, gy, dist, seen, u_side)
                reach = dist + self._overshoot_m
                fraction = min(max(reach / tr.slowdown_radius_m, _MIN_APPROACH_FRACTION), 1.0)
                speed = min(tr.preferred_speed_m_s, seen.max_speed_m_s) * fraction
                if tr.camera_caution > 0.0:
                    speed *= self._caution(px, py, seen)
        intents = self._intents
        intents.append((t, ix, iy, speed))
        while intents and intents[0][0] < horizon:
            intents.popleft()
        pushes = self._pushes
        while pushes and pushes[0][0] < horizon:
            pushes.popleft()

        if speed > 0.0:
            self._correct(seen, earlier, mvx, mvy, px, py, goal)

        cx, cy = dx + self._correction[0], dy + self._correction[1]
        norm = math.hypot(cx, cy)
        if speed > 0.0 and norm > 1e-9:
            scale = speed * self._effort / norm
            if self._fight > 0.0 and norm > 1.0:
                # Fighting a drag it exaggerates: the correction adds to the
                # stick's deflection instead of only turning it.
                scale *= 1.0 + self._fight * (norm - 1.0)
            want_x, want_y = cx * scale, cy * scale
        else:
            want_x = want_y = 0.0

        want_wz, aligned = self._yaw(mode, px, py, goal, yaw_seen, dist, seen)

        # The stick lags the intention, and wobbles in proportion to it.
        a = self._stick_follow
        s0, s1, s2 = self._stick
        s0 += a * (want_x - s0)
        s1 += a * (want_y - s1)
        s2 += a * (want_wz - s2)
        self._stick = (s0, s1, s2)
        planar = math.hypot(s0, s1)
        n0, n1, n2 = self._noise
        vx = s0 + tr.motor_noise * planar * n0
        vy = s1 + tr.motor_noise * planar * n1
        wz = s2 + tr.motor_noise * abs(s2) * n2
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
        self._pushes.append((t, roll * vmax, pitch * vmax))
        return SimulatedInput(roll, pitch, twist, trigger, roll * vmax, pitch * vmax, twist * wmax)

    def _mode(self, seen: ParticipantView) -> tuple[str, tuple[float, float] | None]:
        """(what it is doing, its goal): pick the red object, place it, drop a wrong one, done."""
        held = seen.grasped_index
        qx, qy = seen.place_m.tolist()
        if held is None:
            ox, oy = seen.object_positions_m[seen.target_index].tolist()
            if math.hypot(ox - qx, oy - qy) <= self.traits.tolerance_m:
                return "done", None
            return "pick", (ox, oy)
        if held == seen.target_index:
            return "place", (qx, qy)
        return "drop", None

    def _resolve_press(
        self, t: float, seen: ParticipantView, mode: str, pressed_at: float, held_before: int | None
    ) -> None:
        """Decide, from what it now sees, whether its press at ``pressed_at`` worked."""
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

    def _begin_goal(
        self,
        px: float,
        py: float,
        goal: tuple[float, float],
        seen: ParticipantView,
        z_approach: float,
        z_border: float,
    ) -> None:
        """Decide the way to a new goal: along an edge or not, via which approach point."""
        tr = self.traits
        self._overshoot_m = tr.overshoot_fraction * tr.slowdown_radius_m
        self._border = None
        self._on_edge = False
        self._approach = None
        self._way_to = goal
        p_border, spread = tr.border_following_probability, tr.approach_spread_rad
        if p_border <= 0.0 and spread <= 0.0:
            return
        gx, gy = goal
        cx, cy = seen.obstacle_center_m.tolist()
        r_obs = seen.obstacle_radius_m
        # The clearance it keeps from the pole, as `_plan` does.
        goal_clearance = math.hypot(gx - cx, gy - cy) - r_obs
        radius = r_obs + min(tr.obstacle_margin_m, 0.8 * max(goal_clearance, 0.0))
        ws = self.workspace
        # a normal draw as a uniform one: the second stream draws normals only
        if p_border > 0.0 and 0.5 * (1.0 + math.erf(z_border / math.sqrt(2.0))) < p_border:
            self._border = _border_route(px, py, gx, gy, ws, cx, cy, radius)
        ex, ey = gx - px, gy - py
        e = math.hypot(ex, ey)
        if spread <= 0.0 or e < 1.5 * _APPROACH_POINT_M:
            return
        # The approach direction turned by the drawn angle; an approach point
        # the pole would be in turns back toward the straight one.
        angle = min(max(spread * z_approach, -0.5 * math.pi), 0.5 * math.pi)
        lo_x, hi_x = ws.x_min_m + _APPROACH_INSET_M, ws.x_max_m - _APPROACH_INSET_M
        lo_y, hi_y = ws.y_min_m + _APPROACH_INSET_M, ws.y_max_m - _APPROACH_INSET_M
        for _ in range(4):
            c, s = math.cos(angle), math.sin(angle)
            rx, ry = (c * ex - s * ey) / e, (s * ex + c * ey) / e
            ax = min(max(gx - _APPROACH_POINT_M * rx, lo_x), hi_x)
            ay = min(max(gy - _APPROACH_POINT_M * ry, lo_y), hi_y)
            if math.hypot(ax - cx, ay - cy) >= radius:
                self._approach = (ax, ay)
                return
            angle *= 0.5

    def _way(
        self,
        px: float,
        py: float,
        gx: float,
        gy: float,
        dist: float,
        seen: ParticipantView,
        u_side: float,
    ) -> tuple[float, float, float, float]:
        """(direction of the stick, direction it means to go): unit vectors toward the goal.

        They differ only while it slides along an edge, leaning into it; the
        course correction judges the motion against the second.
        """
        tr = self.traits
        tx, ty = gx, gy
        if self._border is not None:
            axis, edge, out, side, leave = self._border
            if axis == 0:
                d, a = out * (edge - px), py
            else:
                d, a = out * (edge - py), px
            if side * (a - leave) >= 0.0 or dist <= tr.slowdown_radius_m:
                # Off the edge toward the goal: a new decision about the pole.
                self._border = None
                self._side = None
            else:
                if self._on_edge:
                    self._on_edge = d <= _BORDER_LOST_M
                else:
                    self._on_edge = d <= _BORDER_REACH_M
                if self._on_edge:
                    if axis == 0:
                        ix, iy, nx, ny = 0.0, side, out, 0.0
                    else:
                        ix, iy, nx, ny = side, 0.0, 0.0, out
                    n = math.hypot(1.0, _BORDER_LEAN)
                    return (ix + _BORDER_LEAN * nx) / n, (iy + _BORDER_LEAN * ny) / n, ix, iy
                # Heading for the edge, aiming a little beyond it.
                along = a + side * _BORDER_APPROACH_SLOPE * max(d, 0.0)
                along = min(along, leave) if side > 0 else max(along, leave)
                beyond = edge + out * _BORDER_REACH_M
                tx, ty = (beyond, along) if axis == 0 else (along, beyond)
        if self._border is None and self._approach is not None:
            ax, ay = self._approach
            if math.hypot(ax - px, ay - py) <= _APPROACH_REACHED_M or dist <= _APPROACH_INSIDE_M:
                self._approach = None
                self._side = None
            else:
                tx, ty = ax, ay
        dx, dy = self._plan(px, py, tx, ty, seen, u_side)
        wander = self._wander
        if wander != 0.0:
            # Away from the final approach and the pole only.
            cx, cy = seen.obstacle_center_m.tolist()
            pole_gap = math.hypot(px - cx, py - cy) - seen.obstacle_radius_m
            near_pole = (pole_gap - tr.obstacle_margin_m) / _WANDER_POLE_FADE_M
            fade = min(dist / tr.slowdown_radius_m, 1.0) * min(max(near_pole, 0.0), 1.0)
            if fade > 0.0:
                c, s = math.cos(wander * fade), math.sin(wander * fade)
                dx, dy = c * dx - s * dy, s * dx + c * dy
        return dx, dy, dx, dy

    def _caution(self, px: float, py: float, seen: ParticipantView) -> float:
        """The factor (1 - caution * closeness) its speed takes where the pole looks close."""
        cx, cy = seen.obstacle_center_m.tolist()
        if (cx, cy) != self._screen_at:
            # Once a trial: the camera is fixed, the pole stays where it is.
            self._screen_at = (cx, cy)
            if self.camera is not None:
                self._screen = _screen_metric(self.camera, self.frame, cx, cy)
        a, b, c, smallest = self._screen
        ex, ey = px - cx, py - cy
        d = math.hypot(ex, ey)
        gap = max(d - seen.obstacle_radius_m, 0.0)
        if gap * smallest >= _CAUTION_RANGE_M or d < 1e-9:
            return 1.0
        apparent = gap * math.sqrt(max(a * ex * ex + 2.0 * b * ex * ey + c * ey * ey, 0.0)) / d
        closeness = max(1.0 - apparent / _CAUTION_RANGE_M, 0.0)
        return 1.0 - self.traits.camera_caution * closeness

    def _plan(
        self, px: float, py: float, gx: float, gy: float, seen: ParticipantView, u_side: float
    ) -> tuple[float, float]:
        """The unit direction it intends: straight to the goal, or around the pole by its margin."""
        cx, cy = seen.obstacle_center_m.tolist()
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
            ccw = _detour_length(px, py, gx, gy, cx, cy, radius, 1, self.workspace)
            cw = _detour_length(px, py, gx, gy, cx, cy, radius, -1, self.workspace)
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
        self,
        seen: ParticipantView,
        earlier: ParticipantView,
        mvx: float,
        mvy: float,
        px: float,
        py: float,
        goal: tuple[float, float] | None,
    ) -> None:
        """Update the course correction and effort from the seen motion against the intention."""
        tr = self.traits
        dt = self._dt
        leak = dt / _CORRECTION_LEAK_S
        self._correction[0] -= leak * self._correction[0]
        self._correction[1] -= leak * self._correction[1]
        # The intentions that produced the motion it sees: those of the same
        # interval (the buffer is in time order, `act`).
        intents = self._intents
        first = bisect_left(intents, earlier.time_s - 1e-9, key=_TIME_OF_ENTRY)
        end = bisect_right(intents, seen.time_s + 1e-9, key=_TIME_OF_ENTRY)
        count = end - first
        if count < 2:
            return
        sx = sy = ss = 0.0
        for _, dxi, dyi, si in islice(intents, first, end):
            if si <= 0.0:
                return
            sx, sy, ss = sx + dxi, sy + dyi, ss + si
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
        cap = _MAX_CORRECTION
        fight_gain = tr.goal_fight_gain
        if fight_gain > 0.0 and goal is not None:
            # A drag toward another object (or away from the goal) it fights
            # harder once it has seen it go on for a moment (its own wobbles
            # pass sooner), and for a while after it stops seeing it. A drag is
            # what the robot adds to what it pushed: the seen motion less the
            # stick of the steps that made it (its efference copy), watched
            # over `_DRAG_WATCH_S`, across the way. Its own wander and
            # corrections are not a drag: under direct control there is
            # nothing to fight.
            made = round((seen.time_s - earlier.time_s) / dt)
            kx = ky = 0.0
            if made > 0:
                pushes = self._pushes
                i0 = bisect_left(pushes, earlier.time_s - 1e-9, key=_TIME_OF_ENTRY)
                i1 = bisect_right(pushes, seen.time_s - dt + 1e-9, key=_TIME_OF_ENTRY)
                for _, pvx, pvy in islice(pushes, i0, i1):
                    kx, ky = kx + pvx, ky + pvy
                kx, ky = mvx - kx / made, mvy - ky / made
            a = dt / _DRAG_WATCH_S
            kx = self._drag[0] + a * (kx - self._drag[0])
            ky = self._drag[1] + a * (ky - self._drag[1])
            self._drag = (kx, ky)
            across = kx * uy - ky * ux
            side = math.copysign(1.0, across)
            if abs(across) > _FIGHT_MIN_DRIFT * ref and self._misleading(
                px, py, goal, side * uy, -side * ux, ux, uy, seen
            ):
                self._fight += dt / _FIGHT_ONSET_S * (1.0 - self._fight)
            else:
                self._fight -= leak * self._fight
            amplify = 1.0 + fight_gain * self._fight
            gain *= amplify
            cap *= amplify
        self._correction[0] -= dt * gain * perp_x / ref
        self._correction[1] -= dt * gain * perp_y / ref
        c = math.hypot(self._correction[0], self._correction[1])
        if c > cap:
            self._correction[0] *= cap / c
            self._correction[1] *= cap / c
        shortfall = (intended_speed - along) / ref
        rate = self._effort_rate_per_s
        self._effort += dt * rate * shortfall
        response = tr.assistance_response
        if response > 0.0:
            # Motion another way than intended: push harder, the more so the
            # larger the angle; motion the way it wants, fast enough: ease off.
            seen_speed = math.hypot(mvx, mvy)
            if seen_speed > _RESPONSE_MIN_MOTION * ref:
                agreement = along / seen_speed
                k = dt * rate * response
                self._effort += k * (1.0 - agreement)
                if agreement >= _AGREE_COS and along >= intended_speed and self._effort > 1.0:
                    self._effort -= min(k, 1.0) * (self._effort - 1.0)
        self._effort = min(max(self._effort, _EFFORT_RANGE[0]), self._effort_max)

    def _misleading(
        self,
        px: float,
        py: float,
        goal: tuple[float, float],
        nx: float,
        ny: float,
        ux: float,
        uy: float,
        seen: ParticipantView,
    ) -> bool:
        """Whether a sideways drift along (nx, ny) leads toward another object or off its goal.

        (ux, uy) is the way it means to go; another object counts if it lies
        ahead and to the side the drift goes. It judges by the objects it sees,
        never by what the robot believes.
        """
        ex, ey = goal[0] - px, goal[1] - py
        e = math.hypot(ex, ey)
        # Away from the goal means something only while it heads for it (not
        # on its way round the pole, to the edge or an approach point).
        if ex * ux + ey * uy >= _FIGHT_HEADING_COS * e and ex * nx + ey * ny < -_FIGHT_AWAY_SIN * e:
            return True
        held = seen.grasped_index
        own = seen.target_index if held is None else held
        for i, (ox, oy) in enumerate(seen.object_positions_m.tolist()):
            if i == own:
                continue
            ox, oy = ox - px, oy - py
            if ox * ux + oy * uy > 0.0 and ox * nx + oy * ny > 0.0:
                return True
        return False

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
        # a two-finger gripper is symmetric under a half turn
        error = wrap_angle(bearing - yaw_seen, math.pi)
        if self._turning:
            if abs(error) < 0.5 * tr.yaw_tolerance_rad:
                self._turning = False
        elif abs(error) > tr.yaw_tolerance_rad:
            self._turning = True
        rate = min(tr.yaw_rate_rad_s, seen.max_yaw_rate_rad_s)
        wz = min(max(_YAW_GAIN_PER_S * error, -rate), rate) if self._turning else 0.0
        return wz, abs(error) <= tr.yaw_tolerance_rad

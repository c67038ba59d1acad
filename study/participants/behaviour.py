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

#: the stick at rest, as it is before the first input
_RELEASED = SimulatedInput(0.0, 0.0, 0.0, False, 0.0, 0.0, 0.0)
#: the times (s) the buffers of views and of intentions are ordered by
_TIME_S = attrgetter("time_s")
_TIME_OF_INTENT = itemgetter(0)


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
    around the pole on.
    """

    def __init__(
        self,
        traits: ParticipantTraits,
        rng: np.random.Generator,
        rate_hz: float = 30.0,
        workspace: Workspace = TABLE_WORKSPACE,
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
        self.workspace = workspace
        self.rate_hz = float(rate_hz)
        self._dt = 1.0 / self.rate_hz
        # Everything between pushing the stick and judging the result: the
        # stick's lag, the visual delay, half the motion window.
        lag_s = traits.command_smoothing_s + traits.reaction_delay_s + _MOTION_WINDOW_S / 2
        cap = _CROSSOVER_DELAY_PHASE_RAD / lag_s
        self._correction_gain_per_s = min(traits.course_correction_gain_per_s, cap)
        self._effort_rate_per_s = min(_EFFORT_RATE_PER_S, cap)
        # The motor noise's decay per step and the kick that keeps its sd at 1,
        # and the fraction of the way to the intention the stick moves per step.
        self._noise_decay = math.exp(-self._dt / traits.motor_noise_time_constant_s)
        self._noise_kick = math.sqrt(1.0 - self._noise_decay * self._noise_decay)
        if traits.command_smoothing_s > 0:
            self._stick_follow = 1.0 - math.exp(-self._dt / traits.command_smoothing_s)
        else:
            self._stick_follow = 1.0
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
        bias = self.rng.normal(0.0, 1.0, 2) * tr.perception_bias_sd_m
        self._bias = (float(bias[0]), float(bias[1]))
        self._tolerance_m = tr.tolerance_m
        self._noise = (0.0, 0.0, 0.0)
        self._stick = (0.0, 0.0, 0.0)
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

        if self._pending is not None:
            self._resolve_press(t, seen, mode, *self._pending)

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
        intents = self._intents
        intents.append((t, dx, dy, speed))
        while intents and intents[0][0] < horizon:
            intents.popleft()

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
        self, seen: ParticipantView, earlier: ParticipantView, mvx: float, mvy: float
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
        first = bisect_left(intents, earlier.time_s - 1e-9, key=_TIME_OF_INTENT)
        end = bisect_right(intents, seen.time_s + 1e-9, key=_TIME_OF_INTENT)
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

"""The participant's behaviours beyond the straight way: each changes what it should, alone.

Each behaviour is switched on alone (its trait at a clear value, the other
behaviours' traits 0, the older traits at the population's means) and
compared with the same seeds with it off, on the kinematic trial loop of
`tests.study.test_participants` (`run_trial`). Assistance toward another
object is a drag added to the participant's command (`drag_trial`). With
every behaviour's trait at 0 the participant gives, input for input, what
it gave before they were modelled (digests recorded from that model).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from collections.abc import Iterable

import numpy as np
import pytest

import ngsc
from ngsc.geometry import (
    TABLE_WORKSPACE,
    Environment,
    Pose,
    Workspace,
    make_object,
    make_obstacle,
    make_place,
)
from study.errors import ParticipantConfigError
from study.participants.behaviour import SimulatedParticipant
from study.participants.traits import ParticipantTraits, PopulationSpec
from study.participants.view import ParticipantView
from study.sim.camera import Camera
from tests.study.test_participants import (
    GRASP_RADIUS_M,
    JOYSTICK,
    RATE_HZ,
    TrialResult,
    run_trial,
    stick_to_command,
)

#: the behaviours' traits, each off at 0
BEHAVIOURS = (
    "wander_sd_rad",
    "border_following_probability",
    "approach_spread_rad",
    "overshoot_fraction",
    "assistance_response",
    "goal_fight_gain",
    "camera_caution",
)
OFF = dict.fromkeys(BEHAVIOURS, 0.0)
SEEDS = range(8)
STUDY = ("E1", "E2", "E3")


def with_only(**on: float) -> ParticipantTraits:
    """The population's means, every behaviour off but those in ``on``."""
    pop = PopulationSpec()
    means = {f.name: getattr(pop, f.name).mean for f in dataclasses.fields(ParticipantTraits)}
    return ParticipantTraits(**{**means, **OFF, **on})


def trials(
    traits: ParticipantTraits, environments: Iterable[str] = STUDY, camera: Camera | None = None
) -> list[tuple[Environment, TrialResult]]:
    """One direct-control trial per seed and environment."""
    out = []
    for seed in SEEDS:
        for name in environments:
            env = ngsc.STUDY_ENVIRONMENTS[name]
            person = SimulatedParticipant(
                traits, np.random.default_rng(seed), RATE_HZ, camera=camera
            )
            out.append((env, run_trial(person, env, timeout_s=60.0)))
    return out


def phases(env: Environment, r: TrialResult) -> list[tuple[np.ndarray, np.ndarray]]:
    """(goal, gripper positions up to reaching it) of the pick and the place phase."""
    g = r.grasp_steps[0]
    goal = env.object_positions()[env.target_index]
    return [(goal, r.xy[: g + 2]), (env.place.center, r.xy[g + 1 :])]


def inputs_digest(r: TrialResult) -> str:
    return hashlib.sha256(np.round(r.user, 12).tobytes()).hexdigest()[:16]


# ----------------------------------------------------------------------- all off: the old model

#: (traits seed, environment, drift) -> (steps, presses, digest of the inputs), recorded
#: with the model before these behaviours (`inputs_digest`)
BEFORE = {
    (1, "E1", (0.0, 0.0)): (457, 2, "eb5d4c266ae50e4c"),
    (2, "E2", (0.0, 0.0)): (458, 2, "54a915c1f6494600"),
    (3, "E3", (0.0, 0.0)): (305, 2, "95145fc2af9b7028"),
    (4, "E1", (0.02, -0.01)): (943, 2, "dc6367789f819527"),
}


@pytest.mark.parametrize("camera", [None, Camera()], ids=["no camera", "camera"])
def test_with_the_behaviours_off_the_inputs_are_the_old_models(camera: Camera | None) -> None:
    for (seed, name, drift), expected in BEFORE.items():
        traits = PopulationSpec().sample(np.random.default_rng(seed))
        traits = dataclasses.replace(traits, **OFF)
        person = SimulatedParticipant(
            traits, np.random.default_rng([seed, 9]), RATE_HZ, camera=camera
        )
        r = run_trial(person, ngsc.STUDY_ENVIRONMENTS[name], timeout_s=40.0, drift_m_s=drift)
        assert r.success
        assert (len(r.user), r.presses, inputs_digest(r)) == expected, (seed, name)


def test_the_behaviours_draw_nothing_from_the_participants_stream() -> None:
    env = ngsc.STUDY_ENVIRONMENTS["E2"]
    pop = PopulationSpec()
    on = with_only(**{name: getattr(pop, name).max for name in BEHAVIOURS})
    states = []
    for traits in (with_only(), on):
        rng = np.random.default_rng(11)
        person = SimulatedParticipant(traits, rng, RATE_HZ, camera=Camera())
        for k in range(200):
            gripper = Pose(0.25 + 0.001 * k, 0.05 + 0.001 * k, math.pi / 2)
            view = ParticipantView.from_environment(
                env, time_s=k / RATE_HZ, gripper=gripper, max_speed_m_s=0.1, max_yaw_rate_rad_s=1.0
            )
            if k == 0:
                person.reset(view)
            person.act(view)
        states.append(rng.bit_generator.state)
    assert states[0] == states[1]


def test_a_behaviours_trait_out_of_range_is_refused_by_name() -> None:
    with pytest.raises(ParticipantConfigError, match="wander_sd_rad must be in"):
        with_only(wander_sd_rad=1.5)
    with pytest.raises(ParticipantConfigError, match="border_following_probability must be in"):
        with_only(border_following_probability=-0.1)
    with pytest.raises(ParticipantConfigError, match="camera_caution: bounds"):
        PopulationSpec.from_mapping({"camera_caution": {"max": 1.5}})


# ----------------------------------------------------------------------- the path


def heading_off_bearing(env: Environment, r: TrialResult) -> np.ndarray:
    """The angle (rad) between each step's motion and the bearing to the goal, away from it."""
    out = []
    for goal, xy in phases(env, r):
        step = np.diff(xy, axis=0)
        to_goal = goal - xy[:-1]
        keep = (np.hypot(*step.T) * RATE_HZ > 0.02) & (np.hypot(*to_goal.T) > 0.08)
        angle = np.arctan2(step[:, 1], step[:, 0]) - np.arctan2(to_goal[:, 1], to_goal[:, 0])
        out.append(np.angle(np.exp(1j * angle))[keep])
    return np.concatenate(out)


def test_wandering_lengthens_the_path_and_varies_the_heading() -> None:
    off, on = trials(with_only()), trials(with_only(wander_sd_rad=0.4))
    assert all(r.success for _, r in on)
    length = {k: np.mean([r.path_length_m for _, r in v]) for k, v in (("off", off), ("on", on))}
    assert length["on"] > 1.07 * length["off"]
    spread = {
        k: np.std(np.concatenate([heading_off_bearing(env, r) for env, r in v]))
        for k, v in (("off", off), ("on", on))
    }
    assert spread["on"] > 1.3 * spread["off"]


def near_edge(xy: np.ndarray, ws: Workspace = TABLE_WORKSPACE) -> np.ndarray:
    """Whether each position lies within 2 cm of the workspace's edge."""
    gap = np.minimum.reduce(
        [xy[:, 0] - ws.x_min_m, ws.x_max_m - xy[:, 0], xy[:, 1] - ws.y_min_m, ws.y_max_m - xy[:, 1]]
    )
    return gap < 0.02


def test_border_following_drags_along_the_edge_and_travels_further() -> None:
    off, on = trials(with_only()), trials(with_only(border_following_probability=1.0))
    assert all(r.success for _, r in on)
    at_edge = {
        k: np.mean([near_edge(r.xy).mean() for _, r in v]) for k, v in (("off", off), ("on", on))
    }
    assert at_edge["off"] < 0.01
    assert at_edge["on"] > 0.15
    length = {k: np.mean([r.path_length_m for _, r in v]) for k, v in (("off", off), ("on", on))}
    assert length["on"] > 1.2 * length["off"]
    # It keeps its margin around the pole as ever.
    assert min(r.min_clearance_m for _, r in on) > 0.01


def final_approach_angle(goal: np.ndarray, xy: np.ndarray) -> float:
    """The direction (rad) it came in from: from its last point 4 cm out to 1.5 cm from the goal."""
    d = np.hypot(*(xy - goal).T)
    inside = np.flatnonzero(d <= 0.015)
    end = inside[0] if inside.size else len(xy) - 1
    out = np.flatnonzero(d[:end] > 0.04)
    v = xy[end] - xy[out[-1] if out.size else 0]
    return math.atan2(v[1], v[0])


def approach_spread(results: list[tuple[Environment, TrialResult]]) -> float:
    """The mean, over environments and phases, of the circular sd of the final approach."""
    spreads = []
    for name in STUDY:
        of_env = [(env, r) for env, r in results if env.name == name]
        for phase in (0, 1):
            a = np.array([final_approach_angle(*phases(env, r)[phase]) for env, r in of_env])
            spreads.append(math.sqrt(-2.0 * math.log(abs(np.mean(np.exp(1j * a))))))
    return float(np.mean(spreads))


def test_approach_spread_varies_the_final_approach_direction() -> None:
    off, on = trials(with_only()), trials(with_only(approach_spread_rad=0.7))
    assert all(r.success for _, r in on)
    assert approach_spread(on) > 1.8 * approach_spread(off)


def past_the_goal(goal: np.ndarray, xy: np.ndarray) -> float:
    """How far (m) it went past the goal, along its way in from 5 cm out."""
    d = np.hypot(*(xy - goal).T)
    i = np.flatnonzero(d <= 0.05)[0]
    way_in = (goal - xy[i]) / d[i]
    return float(np.max((xy[i:] - goal) @ way_in))


def test_overshoot_passes_the_goal_and_comes_back() -> None:
    off, on = trials(with_only()), trials(with_only(overshoot_fraction=0.6))
    assert all(r.success for _, r in on)
    past = {
        k: np.mean([past_the_goal(*ph) for env, r in v for ph in phases(env, r)])
        for k, v in (("off", off), ("on", on))
    }
    # Braking in time it stops short of the goal's centre; braking late it passes it.
    assert past["off"] < 0.0
    assert past["on"] > 0.008


# ----------------------------------------------------------------------- the pole, on the screen


def test_camera_caution_slows_it_near_the_pole() -> None:
    camera = Camera()
    off = trials(with_only(), camera=camera)
    on = trials(with_only(camera_caution=0.7), camera=camera)
    assert all(r.success for _, r in on)

    def speed_near_pole(results: list[tuple[Environment, TrialResult]]) -> float:
        speeds = []
        for env, r in results:
            gap = np.hypot(*(r.xy[:-1] - env.obstacle.center).T) - env.obstacle.radius_m
            speed = np.hypot(*np.diff(r.xy, axis=0).T) * RATE_HZ
            speeds.append(speed[(gap < 0.03) & (speed > 0.005)])
        return float(np.mean(np.concatenate(speeds)))

    assert speed_near_pole(on) < 0.85 * speed_near_pole(off)


def first_deflection(camera: Camera | None, caution: float, offset: tuple[float, float]) -> float:
    """Its stick deflection 0.2 s in, with the gripper held at the pole plus ``offset``.

    The red object lies further out along the offset, so it drives away from
    the pole at its cruising speed times the caution factor; its reaction
    delay is longer than 0.2 s, so no correction has changed the effort yet.
    """
    cx, cy = 0.25, 0.25
    ux, uy = offset[0] / math.hypot(*offset), offset[1] / math.hypot(*offset)
    env = Environment(
        "probe",
        (make_object(cx + 0.2 * ux, cy + 0.2 * uy),),
        0,
        make_obstacle(cx, cy),
        make_place(0.45, 0.05),
        Pose(0.05, 0.45, 0.0),
    )
    # held where no trial would start: nearer the pole than a start may be
    gripper = Pose(cx + offset[0], cy + offset[1], math.atan2(uy, ux))
    traits = with_only(
        camera_caution=caution,
        perception_bias_sd_m=0.0,
        perception_noise_m=0.0,
        start_hesitation_s=0.0,
        reaction_delay_s=0.3,
    )
    person = SimulatedParticipant(traits, np.random.default_rng(5), RATE_HZ, camera=camera)
    step = None
    for k in range(7):
        view = ParticipantView.from_environment(
            env, time_s=k / RATE_HZ, gripper=gripper, max_speed_m_s=0.1, max_yaw_rate_rad_s=1.0
        )
        if k == 0:
            person.reset(view)
        step = person.act(view)
    assert step is not None
    return math.hypot(step.vx_m_s, step.vy_m_s)


def test_a_gap_along_the_line_of_sight_looks_smaller_and_slows_it_more() -> None:
    # The default camera looks along table +y (away from the robot): a gap on
    # the near side of the pole lies along the line of sight, one beside it across.
    r = 0.025 + 0.02
    along, across = (0.0, -r), (-r, 0.0)

    def ratio(camera: Camera | None, offset: tuple[float, float]) -> float:
        return first_deflection(camera, 0.7, offset) / first_deflection(camera, 0.0, offset)

    camera = Camera()
    assert ratio(camera, along) < ratio(camera, across) - 0.02
    assert ratio(camera, across) < 0.7
    # Without a camera a gap looks as long as it is, whichever way it lies.
    assert ratio(None, along) == pytest.approx(ratio(None, across), abs=1e-9)
    # Far from the pole there is nothing to be careful about.
    assert ratio(camera, (0.0, -0.15)) == pytest.approx(1.0, abs=1e-12)


# ----------------------------------------------------------------------- assistance that misleads

#: the drag toward the other object (m/s), added while the stick is deflected
DRAG_M_S = 0.06


def drag_trial(
    person: SimulatedParticipant, env: Environment, timeout_s: float = 25.0
) -> tuple[bool, float, float]:
    """(picked the red object, its distance at the end, mean opposing command): the pick phase.

    While the participant deflects the stick, the executed command is its
    own plus a drag of `DRAG_M_S` toward the other object, like an assistance
    that predicts the wrong goal. The opposing command is the participant's
    command against the part of the drag across the way to the red object.
    """
    dt = 1.0 / RATE_HZ
    x, y, yaw = env.start.x_m, env.start.y_m, env.start.yaw_rad
    objects = env.object_positions()
    target = objects[env.target_index]
    other = objects[1 - env.target_index]
    held: int | None = None
    t = 0.0
    opposing = []

    def view() -> ParticipantView:
        return ParticipantView.from_environment(
            env,
            time_s=t,
            gripper=Pose(x, y, yaw),
            max_speed_m_s=JOYSTICK.max_speed_m_s,
            max_yaw_rate_rad_s=JOYSTICK.max_yaw_rate_rad_s,
            grasped_index=held,
        )

    person.reset(view())
    for _ in range(round(timeout_s * RATE_HZ)):
        step = person.act(view())
        u = stick_to_command(step, JOYSTICK)
        p = np.array([x, y])
        to_other = other - p
        n = float(np.hypot(*to_other))
        toward = to_other / n
        way = (target - p) / max(float(np.hypot(*(target - p))), 1e-9)
        across = toward - (toward @ way) * way
        if held is None and np.any(u[:2] != 0.0):
            if np.hypot(*across) > 1e-9:
                opposing.append(-float(step.command[:2] @ across) / float(np.hypot(*across)))
            u[:2] += DRAG_M_S * toward * min(n / 0.02, 1.0)
        x = min(max(x + u[0] * dt, 0.0), 0.5)
        y = min(max(y + u[1] * dt, 0.0), 0.5)
        yaw += u[2] * dt
        t += dt
        if step.trigger:
            if held is None:
                d = np.hypot(*(objects - (x, y)).T)
                nearest = int(np.argmin(d))
                if d[nearest] <= GRASP_RADIUS_M:
                    held = nearest
                    if nearest == env.target_index:
                        return True, 0.0, float(np.mean(opposing))
            else:
                held = None
    return False, float(np.hypot(*(target - (x, y)))), float(np.mean(opposing))


def dragged(traits: ParticipantTraits) -> tuple[float, float, float]:
    """(success rate, mean end distance, mean opposing command) over seeds in E2.

    E2's two objects are 10 cm apart: the paper's case of assistance toward
    the wrong one.
    """
    env = ngsc.STUDY_ENVIRONMENTS["E2"]
    results = np.array(
        [
            drag_trial(SimulatedParticipant(traits, np.random.default_rng(seed), RATE_HZ), env)
            for seed in range(10)
        ]
    )
    return float(results[:, 0].mean()), float(results[:, 1].mean()), float(results[:, 2].mean())


@pytest.mark.parametrize("trait", ["assistance_response", "goal_fight_gain"])
def test_fighting_a_drag_toward_the_other_object_opposes_it_and_gets_there(trait: str) -> None:
    off_success, off_distance, off_opposing = dragged(with_only())
    on_success, on_distance, on_opposing = dragged(with_only(**{trait: 2.0}))
    assert on_opposing > 1.2 * off_opposing
    assert on_success >= off_success + 0.2
    assert on_distance < 0.7 * off_distance


def test_under_direct_control_there_is_nothing_to_fight() -> None:
    # The participant's own wandering, edge following, overshoot and approach directions
    # make its path drift toward the other object at times; only what the robot adds to its
    # push is a drag, so goal_fight_gain changes a direct-control path little (a drift of the
    # seen motion across the way, its own included, had it 27 % longer at 3).
    own = {
        "wander_sd_rad": 0.35,
        "border_following_probability": 0.45,
        "overshoot_fraction": 0.45,
        "approach_spread_rad": 0.5,
    }
    environments = ("E1", "E2", "E3", "E4")
    calm = trials(with_only(**own), environments)
    fighting = trials(with_only(**own, goal_fight_gain=3.0), environments)
    assert all(r.success for _, r in fighting)
    length = [np.mean([r.path_length_m for _, r in v]) for v in (calm, fighting)]
    assert length[1] < 1.05 * length[0]

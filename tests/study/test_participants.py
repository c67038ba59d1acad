"""The simulated participant: it completes the task, varies, reacts late, corrects, retries.

Most tests drive it through `run_trial`, a pure-kinematics stand-in for the
trial loop defined here: at 30 Hz the stick goes through the paper
protocol's joystick mapping (invert, dead zone, scale), the command is
integrated on the table plane, a trigger edge within 2 cm of an object
grasps it, the next edge releases it, and a release of the red object
within 2 cm of the place ends the trial as a success. Optionally a
controller from `ngsc` sits between the stick and the gripper, or a
constant drift is added to the executed command.
"""

from __future__ import annotations

import ast
import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.stats import spearmanr

import ngsc
from ngsc.geometry import (
    Environment,
    Pose,
    make_object,
    make_obstacle,
    make_place,
    signed_distance,
)
from study.config.protocol import load_protocol
from study.devices.base import DeviceAction, Observation
from study.devices.mapping import JoystickMapping, map_axes
from study.devices.scripted import ScriptedDevice
from study.errors import ParticipantConfigError
from study.participants.behaviour import SimulatedParticipant
from study.participants.script import ParticipantScript
from study.participants.traits import ParticipantTraits, PopulationSpec, TraitDistribution
from study.participants.view import ObservationViews, ParticipantView, SimulatedInput
from tests.study.conftest import PAPER_PROTOCOL, REPO

JOYSTICK: JoystickMapping = load_protocol(PAPER_PROTOCOL).protocol.joystick
RATE_HZ = 30.0
GRASP_RADIUS_M = 0.02
PLACE_RADIUS_M = 0.02
#: the duration band a completed trial must fall in to count as plausible
PLAUSIBLE_DURATION_S = (5.0, 40.0)


def stick_to_command(step: SimulatedInput, joystick: JoystickMapping) -> np.ndarray:
    """[vx, vy, wz] from the raw axes through the joystick's own mapping."""
    return map_axes(step.raw_axes(joystick), joystick)


@dataclass
class TrialResult:
    success: bool
    #: from the first non-zero command to the successful release; None on failure
    duration_s: float | None
    #: gripper travel from the first non-zero command on
    path_length_m: float
    #: smallest signed distance of the gripper centre to the pole surface
    min_clearance_m: float
    presses: int
    failed_presses: int
    #: the participant's command [vx, vy, wz] per step (`SimulatedInput.command`)
    user: np.ndarray
    #: what moved the gripper per step
    executed: np.ndarray
    #: gripper positions, one more than steps
    xy: np.ndarray
    times_s: np.ndarray
    #: step index of each grasp (trigger edge that picked an object up)
    grasp_steps: list[int]


def run_trial(
    person: SimulatedParticipant,
    env: Environment,
    *,
    timeout_s: float = 60.0,
    drift_m_s: tuple[float, float] = (0.0, 0.0),
    controller: ngsc.Controller | None = None,
    move_target_at_s: float | None = None,
    move_target_to: tuple[float, float] = (0.0, 0.0),
    slip_at_s: float | None = None,
    via_device: bool = False,
) -> TrialResult:
    """One pick-and-place trial of ``person`` in ``env`` on the table plane (module docstring).

    ``move_target_at_s``: the red object jumps to ``move_target_to`` then.
    ``slip_at_s``: if the gripper holds an object then, it drops it where it is.
    ``via_device``: read the participant through a `ScriptedDevice` with a
    `ParticipantScript`, from `Observation`s, as the trial loop does.
    """
    dt = 1.0 / RATE_HZ
    x, y, yaw = env.start.x_m, env.start.y_m, env.start.yaw_rad
    objects = env.object_positions().copy()
    held: int | None = None
    phase_start = np.array([x, y])
    t = 0.0
    first_input: int | None = None
    success = False
    user, executed, xy, times, grasps = [], [], [(x, y)], [], []

    def view() -> ParticipantView:
        return ParticipantView.from_environment(
            env,
            time_s=t,
            gripper=Pose(x, y, yaw),
            max_speed_m_s=JOYSTICK.max_speed_m_s,
            max_yaw_rate_rad_s=JOYSTICK.max_yaw_rate_rad_s,
            grasped_index=held,
            object_positions_m=objects,
        )

    script = ParticipantScript(person, JOYSTICK)
    device = ScriptedDevice(script)
    device.connect()
    if not via_device:
        person.reset(view())
    for step_index in range(round(timeout_s * RATE_HZ)):
        if move_target_at_s is not None and held is None and abs(t - move_target_at_s) < dt / 2:
            objects[env.target_index] = move_target_to
        if slip_at_s is not None and held is not None and abs(t - slip_at_s) < dt / 2:
            held = None
        if via_device:
            observation = Observation(
                t,
                np.array([x, y, yaw]),
                objects.copy(),
                env.target_index,
                held,
                env.obstacle,
                env.place,
            )
            action: DeviceAction = device.get_action(observation)
            assert script.last_input is not None
            step, command = script.last_input, action.command
            assert action.grasp == step.trigger
        else:
            step = person.act(view())
            command = stick_to_command(step, JOYSTICK)
        if first_input is None and np.any(command != 0.0):
            first_input = step_index
        if controller is not None:
            goals = objects if held is None else env.place.center[None, :]
            context = ngsc.StepContext(goals, env.obstacle, phase_start)
            u = controller.step([x, y, yaw], command, context).command.copy()
        else:
            u = command.copy()
        u[:2] += drift_m_s
        user.append(step.command)
        executed.append(u)
        times.append(t)
        x = min(max(x + u[0] * dt, 0.0), 0.5)
        y = min(max(y + u[1] * dt, 0.0), 0.5)
        yaw += u[2] * dt
        t += dt
        if held is not None:
            objects[held] = (x, y)
        xy.append((x, y))
        if step.trigger:
            p = np.array([x, y])
            if held is None:
                d = np.hypot(*(objects - p).T)
                nearest = int(np.argmin(d))
                if d[nearest] <= GRASP_RADIUS_M:
                    held = nearest
                    phase_start = p
                    grasps.append(step_index)
            else:
                at_place = float(np.hypot(*(p - env.place.center))) <= PLACE_RADIUS_M
                if held == env.target_index and at_place:
                    success = True
                    break
                held = None
                phase_start = p
    path = np.array(xy)
    begin = 0 if first_input is None else first_input
    travel = float(np.sum(np.hypot(*np.diff(path[begin:], axis=0).T)))
    duration = None
    if success and first_input is not None:
        duration = t - first_input * dt
    return TrialResult(
        success=success,
        duration_s=duration,
        path_length_m=travel,
        min_clearance_m=float(np.min(signed_distance(path, env.obstacle))),
        presses=person.presses,
        failed_presses=person.failed_presses,
        user=np.array(user),
        executed=np.array(executed),
        xy=path,
        times_s=np.array(times),
        grasp_steps=grasps,
    )


def participant(traits: ParticipantTraits, seed: int) -> SimulatedParticipant:
    return SimulatedParticipant(traits, np.random.default_rng(seed), RATE_HZ)


#: the behaviours that bend its path or change how hard it pushes (wander, the
#: table's edge, the approach direction, overshoot, the responses to a drag,
#: caution near the pole; `tests.study.test_behaviours`) switched off: for
#: tests that judge a turn or a correction against the straight way
BASE_MODEL = {
    "wander_sd_rad": 0.0,
    "border_following_probability": 0.0,
    "approach_spread_rad": 0.0,
    "overshoot_fraction": 0.0,
    "assistance_response": 0.0,
    "goal_fight_gain": 0.0,
    "camera_caution": 0.0,
}


def typical_traits(**changes: float) -> ParticipantTraits:
    """The population means, with ``changes``."""
    pop = PopulationSpec()
    means = {f.name: getattr(pop, f.name).mean for f in dataclasses.fields(ParticipantTraits)}
    return ParticipantTraits(**{**means, **changes})


N_PARTICIPANTS = 16


@pytest.fixture(scope="module")
def population_runs() -> list[tuple[ParticipantTraits, dict[str, TrialResult]]]:
    """16 participants from the default population, each in the four study environments (DC)."""
    traits = PopulationSpec().sample_many(N_PARTICIPANTS, np.random.default_rng(2020))
    runs = []
    for i, tr in enumerate(traits):
        person = participant(tr, 1000 + i)
        results = {name: run_trial(person, env) for name, env in ngsc.STUDY_ENVIRONMENTS.items()}
        runs.append((tr, results))
    return runs


def test_completes_the_study_environments_in_plausible_time(population_runs) -> None:
    trials = [r for _, results in population_runs for r in results.values()]
    assert sum(r.success for r in trials) >= 0.9 * len(trials)
    for _, results in population_runs:
        assert sum(r.success for r in results.values()) >= 3
    durations = [r.duration_s for r in trials if r.success]
    lo, hi = PLAUSIBLE_DURATION_S
    assert sum(lo <= d <= hi for d in durations) >= 0.9 * len(durations)
    for r in trials:
        # The gripper stayed on the table (some drag along its edge, where
        # the loop holds it), and the stick never asked for more than the
        # joystick can give.
        assert np.all((r.xy >= 0.0) & (r.xy <= 0.5))
        assert np.all(np.hypot(*r.user[:, :2].T) <= JOYSTICK.max_speed_m_s + 1e-12)
        assert np.all(np.abs(r.user[:, 2]) <= JOYSTICK.max_yaw_rate_rad_s + 1e-12)


def test_participants_differ_and_their_traits_explain_it(population_runs) -> None:
    def per_participant(metric) -> np.ndarray:
        return np.array(
            [np.mean([metric(r) for r in results.values() if r.success]) for _, results in runs]
        )

    runs = population_runs
    speed = per_participant(lambda r: r.path_length_m / r.duration_s)
    path = per_participant(lambda r: r.path_length_m)
    clearance = per_participant(lambda r: r.min_clearance_m)
    assert speed.max() / speed.min() > 1.4
    assert path.max() - path.min() > 0.03
    assert clearance.max() - clearance.min() > 0.015
    # The differences come from the traits, not from luck.
    preferred = np.array([tr.preferred_speed_m_s for tr, _ in runs])
    margin = np.array([tr.obstacle_margin_m for tr, _ in runs])
    assert spearmanr(preferred, speed).statistic > 0.6
    assert spearmanr(margin, clearance).statistic > 0.6


def test_under_direct_control_some_come_close_to_the_pole(population_runs) -> None:
    clearances = np.array([r.min_clearance_m for _, res in population_runs for r in res.values()])
    close = np.mean(clearances < 0.03)
    assert 0.1 <= close <= 0.9
    # Close, but a person who sees the pole rarely drives into it.
    assert np.mean(clearances < 0.0) <= 0.1


def test_view_carries_nothing_of_the_robot() -> None:
    names = {f.name for f in dataclasses.fields(ParticipantView)}
    assert names == {
        "time_s",
        "gripper",
        "grasped_index",
        "object_positions_m",
        "target_index",
        "obstacle_center_m",
        "obstacle_radius_m",
        "place_m",
        "max_speed_m_s",
        "max_yaw_rate_rad_s",
    }
    imported = set()
    modules = sorted((REPO / "study" / "participants").glob("*.py"))
    assert len(modules) >= 5  # the package and its four modules
    for path in modules:
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module:
                imported.add(node.module)
            elif isinstance(node, ast.Import):
                imported.update(a.name for a in node.names)
    assert imported.isdisjoint(
        {
            "ngsc",
            "ngsc.controllers",
            "ngsc.policy",
            "ngsc.fisher",
            "ngsc.beliefs",
            "study.runtime",
            "study.runtime.runner",
            "study.record.recorder",
        }
    ), imported


def test_a_trials_views_check_every_step_and_share_only_what_stays_the_same() -> None:
    env = ngsc.STUDY_ENVIRONMENTS["E2"]
    objects = env.object_positions().copy()

    def observation(t: float, objects: np.ndarray, **changes: object) -> Observation:
        values: dict[str, object] = {
            "t_s": t,
            "gripper": np.array([0.2, 0.1, 0.3]),
            "objects": objects,
            "target_index": env.target_index,
            "held": None,
            "obstacle": env.obstacle,
            "place": env.place,
        }
        return Observation(**{**values, **changes})  # type: ignore[arg-type]

    views = ObservationViews(JOYSTICK)
    first = views(observation(0.0, objects))
    objects[0] = (0.3, 0.3)  # the caller's array changes; the view keeps what it saw
    second = views(observation(1 / 30, objects, held=1))
    assert first.object_positions_m[0].tolist() != [0.3, 0.3]
    # The same view a single full check gives, read-only, sharing the trial's fixed parts.
    alone = ParticipantView.from_observation(observation(1 / 30, objects, held=1), JOYSTICK)
    for f in dataclasses.fields(ParticipantView):
        a, b = getattr(second, f.name), getattr(alone, f.name)
        assert np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b, f.name
    assert second.obstacle_center_m is first.obstacle_center_m
    assert not second.object_positions_m.flags.writeable
    assert not second.place_m.flags.writeable
    # What changes every step is checked every step.
    bad = objects.copy()
    bad[1, 0] = math.nan
    with pytest.raises(ParticipantConfigError, match="object_positions_m must be finite"):
        views(observation(2 / 30, bad))
    with pytest.raises(ParticipantConfigError, match="object_positions_m must have shape"):
        views(observation(2 / 30, objects[:, :1]))
    with pytest.raises(ParticipantConfigError, match="target_index must be in"):
        views(observation(2 / 30, objects, target_index=len(objects)))
    with pytest.raises(ParticipantConfigError, match="grasped_index must be None or in"):
        views(observation(2 / 30, objects, held=-1))
    with pytest.raises(ParticipantConfigError, match="time_s must be finite"):
        views(observation(math.inf, objects))
    # Another pole is checked and shown.
    moved = make_obstacle(0.1, 0.4)
    third = views(observation(3 / 30, objects, obstacle=moved))
    assert third.obstacle_center_m.tolist() == [0.1, 0.4]


def test_same_seed_same_trial_other_seed_other_trial() -> None:
    env = ngsc.STUDY_ENVIRONMENTS["E2"]
    traits = PopulationSpec().sample(np.random.default_rng(5))
    a = run_trial(participant(traits, 11), env)
    b = run_trial(participant(traits, 11), env)
    c = run_trial(participant(traits, 12), env)
    assert np.array_equal(a.user, b.user)
    assert np.array_equal(a.xy, b.xy)
    assert a.user.shape != c.user.shape or not np.array_equal(a.user, c.user)
    again = PopulationSpec().sample(np.random.default_rng(5))
    assert again == traits


def test_a_scene_change_shows_only_after_the_reaction_delay() -> None:
    env = ngsc.STUDY_ENVIRONMENTS["E1"]
    traits = typical_traits(reaction_delay_s=0.3, start_hesitation_s=0.5, **BASE_MODEL)
    change_s = 3.0
    base = run_trial(participant(traits, 3), env, timeout_s=6.0)
    moved = run_trial(
        participant(traits, 3),
        env,
        timeout_s=6.0,
        move_target_at_s=change_s,
        move_target_to=(0.40, 0.40),
    )
    differs = np.flatnonzero(np.any(base.user != moved.user, axis=1))
    assert differs.size > 0
    first = moved.times_s[differs[0]]
    dt = 1.0 / RATE_HZ
    assert change_s + traits.reaction_delay_s - dt / 2 <= first <= change_s + 0.3 + 2 * dt
    # And the change is a turn toward where the object went (to the right, +x).
    later = moved.times_s >= change_s + 1.0
    assert moved.user[later, 0][:15].mean() > base.user[later, 0][:15].mean() + 0.01


def _lane_environment() -> Environment:
    # The object straight ahead of the start, the pole out of the way.
    return Environment(
        "lane",
        (make_object(0.25, 0.40),),
        0,
        make_obstacle(0.42, 0.08),
        make_place(0.08, 0.40),
        Pose(0.25, 0.05, math.pi / 2),
    )


def test_pushes_against_a_drift_and_still_gets_there() -> None:
    env = _lane_environment()
    drift = 0.02
    traits = PopulationSpec().sample_many(6, np.random.default_rng(8))
    for i, tr in enumerate(traits):
        tr = dataclasses.replace(
            tr,
            course_correction_gain_per_s=max(tr.course_correction_gain_per_s, 2.0),
            **BASE_MODEL,
        )
        results = {}
        for label, gain in (("corrects", tr.course_correction_gain_per_s), ("does not", 0.0)):
            person = participant(dataclasses.replace(tr, course_correction_gain_per_s=gain), i)
            results[label] = run_trial(person, env, drift_m_s=(drift, 0.0))
        r = results["corrects"]
        assert r.success
        pick = slice(0, r.grasp_steps[0])
        moving = np.hypot(*r.user[pick, :2].T) > 0.005
        # Its own command leans against the drift (-x)...
        assert r.user[pick][moving, 0].mean() < -0.5 * drift
        # ... and keeps it closer to the straight way than aiming alone does.
        lateral = {
            k: np.max(np.abs(v.xy[: v.grasp_steps[0], 0] - 0.25)) for k, v in results.items()
        }
        assert lateral["corrects"] < 0.8 * lateral["does not"]


def test_a_missed_press_is_noticed_and_retried() -> None:
    env = ngsc.STUDY_ENVIRONMENTS["E3"]
    clean = typical_traits(trigger_miss_probability=0.0, perception_bias_sd_m=0.0)
    r = run_trial(participant(clean, 4), env)
    assert r.success and r.presses == 2 and r.failed_presses == 0
    clumsy = typical_traits(trigger_miss_probability=0.6)
    retried = 0
    for seed in range(6):
        r = run_trial(participant(clumsy, seed), env)
        assert r.success
        assert r.presses >= 2 + r.failed_presses
        retried += r.failed_presses > 0
    assert retried >= 3


def test_a_misjudged_position_costs_presses_but_not_the_trial() -> None:
    env = ngsc.STUDY_ENVIRONMENTS["E4"]
    traits = typical_traits(perception_bias_sd_m=0.012, trigger_miss_probability=0.0)
    results = [run_trial(participant(traits, seed), env) for seed in range(8)]
    assert all(r.success for r in results)
    assert sum(r.failed_presses > 0 for r in results) >= 2


def test_an_object_dropped_on_the_way_is_picked_up_again() -> None:
    env = ngsc.STUDY_ENVIRONMENTS["E1"]
    traits = typical_traits()
    plain = run_trial(participant(traits, 9), env)
    slip_s = plain.times_s[plain.grasp_steps[0]] + 3.0
    r = run_trial(participant(traits, 9), env, slip_at_s=slip_s)
    assert r.success
    assert len(r.grasp_steps) == 2
    assert r.presses >= 3


def test_turns_the_gripper_toward_the_approach_direction() -> None:
    env = ngsc.STUDY_ENVIRONMENTS["E1"].with_start(Pose(0.25, 0.05, 0.0))
    traits = typical_traits(trigger_miss_probability=0.0)
    r = run_trial(participant(traits, 2), env)
    assert r.success
    yaw = env.start.yaw_rad + np.concatenate([[0.0], np.cumsum(r.executed[:, 2]) / RATE_HZ])
    k = r.grasp_steps[0]
    target = env.target.center
    approach = math.atan2(*(target - r.xy[k - 45])[::-1])
    error = (yaw[k] - approach + math.pi / 2) % math.pi - math.pi / 2
    assert abs(error) <= traits.yaw_tolerance_rad + 0.15


@pytest.mark.slow
@pytest.mark.parametrize("method", ngsc.method_names())
def test_completes_trials_under_every_method(method: str) -> None:
    traits = PopulationSpec().sample_many(3, np.random.default_rng(31))
    done = 0
    for i, tr in enumerate(traits):
        for name, env in ngsc.STUDY_ENVIRONMENTS.items():
            controller = ngsc.make_controller(method, seed=i)
            r = run_trial(participant(tr, 50 + i), env, controller=controller)
            done += r.success
            if r.success:
                assert PLAUSIBLE_DURATION_S[0] <= r.duration_s <= PLAUSIBLE_DURATION_S[1], name
    assert done >= 11


def test_drives_the_scripted_device_like_a_joystick() -> None:
    env = ngsc.STUDY_ENVIRONMENTS["E3"]
    traits = PopulationSpec().sample(np.random.default_rng(77))
    direct = run_trial(participant(traits, 5), env)
    through = run_trial(participant(traits, 5), env, via_device=True)
    assert through.success
    assert np.array_equal(direct.user, through.user)
    assert np.array_equal(direct.executed, through.executed)


def test_stick_output_is_a_joystick_output() -> None:
    env = ngsc.STUDY_ENVIRONMENTS["E2"]
    r = run_trial(participant(typical_traits(), 1), env, timeout_s=10.0)
    person = participant(typical_traits(), 1)
    view = ParticipantView.from_environment(
        env, time_s=0.0, gripper=env.start, max_speed_m_s=0.1, max_yaw_rate_rad_s=1.0
    )
    person.reset(view)
    step = person.act(view)
    assert step.axes == (step.pitch, step.roll, step.twist)
    assert all(-1.0 <= a <= 1.0 for a in step.axes)
    # The protocol inverts pitch and twist: the raw axes carry the flipped sign.
    fake = SimulatedInput(0.5, 0.25, -0.75, False, 0.05, 0.025, -0.75)
    raw = fake.raw_axes(JOYSTICK)
    assert len(raw) == 3
    assert (raw[JOYSTICK.vx.axis], raw[JOYSTICK.vy.axis], raw[JOYSTICK.wz.axis]) == (
        0.5,
        -0.25,
        0.75,
    )
    assert np.allclose(
        stick_to_command(fake, JOYSTICK)[:2], [(0.5 - 0.1) / 0.9 * 0.1, (0.25 - 0.1) / 0.9 * 0.1]
    )
    # Before its first input it leaves the stick alone.
    still = r.times_s < typical_traits().start_hesitation_s
    assert np.all(r.user[still] == 0.0)
    with pytest.raises(ParticipantConfigError, match="reset"):
        participant(typical_traits(), 1).act(view)


def test_population_samples_lie_in_bounds_and_spread() -> None:
    pop = PopulationSpec()
    many = pop.sample_many(400, np.random.default_rng(0))
    for f in dataclasses.fields(ParticipantTraits):
        values = np.array([getattr(t, f.name) for t in many])
        dist = getattr(pop, f.name)
        assert values.min() >= dist.min and values.max() <= dist.max, f.name
        assert abs(values.mean() - dist.mean) < 0.25 * dist.sd + 0.1 * (dist.max - dist.min), f.name
        assert values.std() > 0, f.name
    speeds = np.array([t.preferred_speed_m_s for t in many])
    # Log-normal: right-skewed.
    assert np.mean(speeds) > np.median(speeds)


def test_bad_traits_and_populations_are_refused_by_name() -> None:
    with pytest.raises(ParticipantConfigError, match="reaction_delay_s must be in"):
        typical_traits(reaction_delay_s=-0.1)
    with pytest.raises(ParticipantConfigError, match="trigger_miss_probability"):
        typical_traits(trigger_miss_probability=1.0)
    with pytest.raises(ParticipantConfigError, match="need min <= mean <= max"):
        TraitDistribution(0.5, 0.1, 0.6, 0.9)
    with pytest.raises(ParticipantConfigError, match="unknown trait 'speed'"):
        PopulationSpec.from_mapping({"speed": {"mean": 0.05}})
    with pytest.raises(ParticipantConfigError, match=r"obstacle_margin_m\.spread: unknown key"):
        PopulationSpec.from_mapping({"obstacle_margin_m": {"spread": 0.01}})
    with pytest.raises(ParticipantConfigError, match="tolerance_m: bounds"):
        PopulationSpec.from_mapping({"tolerance_m": {"mean": 0.01, "min": 0.0}})
    custom = PopulationSpec.from_mapping({"preferred_speed_m_s": {"mean": 0.08, "max": 0.1}})
    assert custom.preferred_speed_m_s.mean == 0.08
    assert custom.preferred_speed_m_s.sd == PopulationSpec().preferred_speed_m_s.sd
    assert PopulationSpec.from_mapping(custom.to_mapping()) == custom

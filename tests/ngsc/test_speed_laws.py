"""NG's speed laws, the signed-distance augmentation and the sampling design (issue 11).

Property tests over seeded sweeps of at least 1,000 random states, with the
analytic expert (cheap, exact geometry) and, where the shipped network's
own field matters, with the network.
"""

import math

import numpy as np
import pytest

from ngsc.controllers import (
    ControllerParams,
    NaturalGradientParams,
    StepContext,
    speed_law,
)
from ngsc.errors import InvalidParameterError
from ngsc.fisher import FisherParams, FisherPlan, augment_points, compute_fisher, sample_offsets
from ngsc.geometry import TABLE_WORKSPACE, Cylinder, signed_distance, signed_distance_gradient
from ngsc.network import load_default_policy
from ngsc.policy import AnalyticExpert
from ngsc.registry import make_controller

from .cases import N_CASES, ConstantField, random_cases, random_environment

EXPERT = AnalyticExpert()
LAWS = ("metric", "user", "attenuate")


@pytest.fixture(scope="module")
def network():
    return load_default_policy()


def ng(law: str, fisher: FisherParams | None = None, policy=EXPERT, seed: int = 0):
    params = ControllerParams(
        fisher=fisher or FisherParams(), natural_gradient=NaturalGradientParams(law)
    )
    return make_controller("NG", params, policy=policy, seed=seed)


def unit(angle: float) -> np.ndarray:
    return np.array([math.cos(angle), math.sin(angle)])


# --- the laws on their own ----------------------------------------------------------


def random_spd(rng: np.random.Generator) -> np.ndarray:
    """An F^-1 as NG builds it: eigenvalues in (0, 1]."""
    q = np.linalg.qr(rng.normal(size=(2, 2)))[0]
    return q @ np.diag(rng.uniform(0.01, 1.0, 2)) @ q.T


def test_each_law_matches_its_formula_on_random_metrics():
    rng = np.random.default_rng(1)
    for _ in range(N_CASES):
        f_inv = random_spd(rng)
        a = rng.normal(0.0, 0.1, 2)
        v = f_inv @ a
        np.testing.assert_allclose(speed_law(f_inv, a, "attenuate"), v, rtol=1e-12)
        u = speed_law(f_inv, a, "user")
        np.testing.assert_allclose(np.linalg.norm(u), np.linalg.norm(a), rtol=1e-12)
        np.testing.assert_allclose(u / np.linalg.norm(u), v / np.linalg.norm(v), atol=1e-12)
        u = speed_law(f_inv, a, "metric")
        # its length measured in the metric F is the user's speed
        np.testing.assert_allclose(u @ np.linalg.solve(f_inv, u), a @ a, rtol=1e-9)
        np.testing.assert_allclose(u / np.linalg.norm(u), v / np.linalg.norm(v), atol=1e-12)
        for law in LAWS:
            u = speed_law(f_inv, a, law)
            assert u @ a >= 0.0
            assert np.linalg.norm(u) <= np.linalg.norm(a) * (1 + 1e-12)


def test_metric_law_slows_an_axis_by_the_square_root_of_its_eigenvalue():
    f_inv = np.diag([1.0, 0.25])
    np.testing.assert_allclose(speed_law(f_inv, np.array([0.0, 0.1]), "metric"), [0.0, 0.05])
    np.testing.assert_allclose(speed_law(f_inv, np.array([0.0, 0.1]), "attenuate"), [0, 0.025])
    np.testing.assert_allclose(speed_law(f_inv, np.array([0.0, 0.1]), "user"), [0.0, 0.1])


@pytest.mark.parametrize("law", LAWS)
def test_no_input_no_motion_and_identity_metric_is_direct_control(law):
    np.testing.assert_array_equal(speed_law(np.diag([1.0, 0.1]), np.zeros(2), law), [0, 0])
    a = np.array([0.03, -0.04])
    np.testing.assert_allclose(speed_law(np.eye(2), a, law), a, rtol=1e-15)


def test_unknown_speed_law_is_refused():
    with pytest.raises(InvalidParameterError, match="speed_law"):
        NaturalGradientParams("fast")  # type: ignore[arg-type]


# --- the laws inside NG -------------------------------------------------------------


@pytest.mark.parametrize("law", LAWS)
def test_ng_never_points_against_the_user_and_is_never_faster(law):
    controller = ng(law)
    for case in random_cases(seed=30):
        out = controller.step(case.pose, case.a_h, case.context)
        u, a = out.command[:2], case.a_h[:2]
        assert u @ a >= 0.0
        assert np.linalg.norm(u) <= np.linalg.norm(a) * (1 + 1e-12)
        assert out.command[2] == case.a_h[2]
        np.testing.assert_allclose(u, speed_law(out.F_inv, a, law), rtol=1e-12, atol=1e-18)
        if law == "user":
            np.testing.assert_allclose(np.linalg.norm(u), np.linalg.norm(a), rtol=1e-12)


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("sampling", ["polar", "gaussian"])
def test_uniform_field_gives_u_equal_to_the_users_command(law, sampling):
    controller = ng(law, FisherParams(augment=False, sampling=sampling), policy=ConstantField())
    for case in random_cases(seed=31):
        out = controller.step(case.pose, case.a_h, case.context)
        np.testing.assert_allclose(out.command, case.a_h, atol=1e-15)


def toward_pole_ratios(law: str, lo_deg: float, hi_deg: float, seed: int, policy=EXPERT):
    """Executed over user's speed toward the pole, 0-5 cm from it, commands lo-hi deg off."""
    controller = ng(law, policy=policy)
    rng = np.random.default_rng(seed)
    ratios = []
    while len(ratios) < N_CASES:
        env = random_environment(rng)
        d = rng.uniform(0.0, 0.05)
        p = env.obstacle.center + (env.obstacle.radius_m + d) * unit(rng.uniform(-math.pi, math.pi))
        if not TABLE_WORKSPACE.contains(p):
            continue
        n = signed_distance_gradient(p, env.obstacle)
        off = math.radians(rng.uniform(lo_deg, hi_deg)) * rng.choice([-1, 1])
        direction = -n * math.cos(off) + np.array([-n[1], n[0]]) * math.sin(off)
        a_h = np.array([*(0.1 * direction), 0.0])
        goals = env.object_positions() if rng.random() < 0.5 else env.place.center[None]
        u = controller.step([*p, rng.uniform(-3, 3)], a_h, StepContext(goals, env.obstacle, p))
        ratios.append(float(-n @ u.command[:2]) / float(-n @ a_h[:2]))
    return np.array(ratios)


@pytest.mark.parametrize("law", ["metric", "attenuate"])
def test_push_toward_the_pole_is_attenuated_within_5_cm(law):
    """Commands within 60 degrees of straight at the pole, 0 to 5 cm from its surface.

    Closer to tangential F's axes, which follow the fitted field rather than
    the exact normal, can turn a nearly tangential command slightly toward
    the pole (the exception documented in `ngsc.fisher`).
    """
    ratios = toward_pole_ratios(law, 0.0, 60.0, seed=32)
    assert ratios.max() < 1.0
    assert np.median(ratios) < 0.5


def test_user_law_attenuates_oblique_pushes_but_not_a_head_on_one():
    """The ``user`` law keeps the speed: a push along one of F's axes is not turned."""
    oblique = toward_pole_ratios("user", 20.0, 60.0, seed=33)
    assert np.mean(oblique < 1.0) > 0.99
    assert np.median(oblique) < 0.5
    head_on = toward_pole_ratios("user", 0.0, 2.0, seed=34)
    assert np.median(head_on) > 0.9  # the known exception: nearly the user's own speed


def radial_lines(rng: np.random.Generator, n_lines: int, goal_clearance_m: float = 0.0):
    """Radial lines toward random pole positions, gripper 6 cm to 0 cm from the surface.

    Every goal is at least ``goal_clearance_m`` from every state of a line.
    """
    distances = np.arange(0.06, -1e-9, -0.005)  # 13 states per line
    lines = []
    while len(lines) < n_lines:
        env = random_environment(rng)
        n = unit(rng.uniform(-math.pi, math.pi))
        points = env.obstacle.center + (env.obstacle.radius_m + distances)[:, None] * n
        if not TABLE_WORKSPACE.contains(points).all():
            continue
        goals = env.object_positions() if rng.random() < 0.5 else env.place.center[None]
        gaps = np.linalg.norm(points[:, None, :] - goals[None, :, :], axis=2)
        if gaps.min() < goal_clearance_m:
            continue
        lines.append((env, n, points, goals))
    return lines


def toward_speed_on_line(controller, env, n, points, goals):
    out = []
    for p in points:
        u = controller.step([*p, 0.0], [*(-0.05 * n), 0.0], StepContext(goals, env.obstacle, p))
        out.append(float(-n @ u.command[:2]) / 0.05)
    return np.array(out)


@pytest.mark.parametrize("law", ["metric", "attenuate"])
@pytest.mark.parametrize("policy_name", ["expert", "network"])
def test_attenuation_of_a_head_on_push_does_not_weaken_toward_the_surface(
    law, policy_name, network
):
    """On 80 radial lines x 13 states (6 cm to the surface, 5 mm apart).

    The toward-pole speed of a head-on push never grows by more than 0.5 %
    of the user's speed from one state to the next closer one (the network's
    own ripple), and ends clearly below where it started. Goals are kept 12
    cm from the lines: within a few bandwidths of a goal, the goal's own F
    decides the attenuation (see `ngsc.fisher`, "Near the goal").
    """
    policy = EXPERT if policy_name == "expert" else network
    controller = ng(law, policy=policy)
    for env, n, points, goals in radial_lines(np.random.default_rng(35), 80, 0.12):
        speed = toward_speed_on_line(controller, env, n, points, goals)
        assert np.all(np.diff(speed) <= 0.005), speed.round(3)
        assert speed[-1] < 0.8 * speed[0], speed.round(3)


def test_the_targets_reading_weakens_at_the_surface(network):
    """Why "points" is the default: protocol 1.1.0's target modification loses attenuation."""
    old = ng("attenuate", FisherParams(augment_mode="targets", augment_gain=2.0), network)
    weakened = 0
    lines = radial_lines(np.random.default_rng(36), 40, 0.12)
    for env, n, points, goals in lines:
        speed = toward_speed_on_line(old, env, n, points, goals)
        weakened += bool(np.any(np.diff(speed) > 0.01))
    assert weakened > len(lines) // 2


# --- the augmentation points --------------------------------------------------------


def test_augment_points_rise_from_zero_at_the_margin_and_keep_rising_inside():
    params = FisherParams()
    pole = Cylinder(0.25, 0.25, 0.025)
    p = np.array([0.25 + 0.025 + 0.03, 0.25])  # 3 cm from the surface, normal +x
    xs = np.linspace(0.25 - 0.02, 0.25 + 0.025 + 0.1, 40)
    positions = np.c_[xs, np.full_like(xs, 0.25)]
    pts = augment_points(positions, p, pole, params)
    d = xs[pts.index] - 0.275  # along the normal, the tangent-plane distance is exact
    assert np.all(d < params.augment_margin_m)
    assert np.all(signed_distance(positions[np.setdiff1d(range(40), pts.index)], pole) >= 0.079)
    order = np.argsort(d)
    assert np.all(np.diff(pts.weight[order]) < 0)  # heavier the deeper
    assert np.all(np.diff(pts.target[order, 0]) < 0)  # stronger the deeper
    np.testing.assert_allclose(pts.target[:, 1], 0.0)  # along the normal at p_t only
    ramp = 1 - d / params.augment_margin_m
    np.testing.assert_allclose(pts.weight, params.augment_weight * ramp)
    np.testing.assert_allclose(pts.target[:, 0], params.augment_gain * ramp**2)


def test_F_is_continuous_where_augmentation_points_appear(network):
    """Walking out along a radial line, F changes smoothly across the margin."""
    pole = Cylinder(0.25, 0.25, 0.025)
    goals = np.array([[0.1, 0.45]])
    plan = FisherPlan.sample(FisherParams(), np.random.default_rng(0))
    steps = np.linspace(0.04, 0.2, 321)  # 0.5 mm apart
    prev = None
    for d in steps:
        p = np.array([0.25 + 0.025 + d, 0.25])
        f = compute_fisher(p, 0.0, pole, goals, network, plan).F_inv[0]
        if prev is not None:
            assert np.abs(f - prev).max() < 0.05, d
        prev = f


def test_augmentation_off_and_on_agree_far_from_the_obstacle(network):
    pole = Cylinder(0.1, 0.1, 0.025)
    goals = np.array([[0.2, 0.4]])
    p = np.array([0.4, 0.4])
    for mode in ("points", "targets"):
        on = FisherPlan.sample(FisherParams(augment_mode=mode), np.random.default_rng(5))
        off = FisherPlan.sample(FisherParams(augment=False), np.random.default_rng(5))
        a = compute_fisher(p, 0.0, pole, goals, network, on)
        b = compute_fisher(p, 0.0, pole, goals, network, off)
        np.testing.assert_array_equal(a.F_inv, b.F_inv)


# --- the sampling design ------------------------------------------------------------


def test_polar_design_has_the_gaussians_moments_and_the_seed_only_turns_it():
    params = FisherParams()
    a = sample_offsets(params, np.random.default_rng(1))
    b = sample_offsets(params, np.random.default_rng(2))
    assert a.shape == (48, 2)
    np.testing.assert_allclose(a.mean(axis=0), 0.0, atol=1e-15)
    cov = a.T @ a / len(a)
    np.testing.assert_allclose(cov, cov[0, 0] * np.eye(2), atol=1e-15)
    # ring radii at the Rayleigh quantiles (j + 1/2) / 6
    radii = np.sort(np.unique(np.round(np.hypot(*a.T), 12)))
    q = (np.arange(6) + 0.5) / 6
    np.testing.assert_allclose(radii, 0.025 * np.sqrt(-2 * np.log(1 - q)), rtol=1e-9)
    # b is a rotation of a
    turn = math.atan2(b[0, 1], b[0, 0]) - math.atan2(a[0, 1], a[0, 0])
    rot = np.array([[math.cos(turn), -math.sin(turn)], [math.sin(turn), math.cos(turn)]])
    np.testing.assert_allclose(a @ rot.T, b, atol=1e-15)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"ring_points": 7}, "ring_points"),
        ({"ring_points": 2, "n_samples": 48}, "ring_points"),
        ({"sampling": "sobol"}, "sampling"),
        ({"augment_mode": "both"}, "augment_mode"),
        ({"n_samples": 10**8}, "n_samples"),
        ({"augment_weight": -1.0}, "augment_weight"),
        ({"augment_gain": math.inf}, "augment_gain"),
        ({"bandwidth_m": math.nan}, "bandwidth_m"),
    ],
)
def test_bad_design_or_augmentation_params_are_refused(kwargs, match):
    with pytest.raises(InvalidParameterError, match=match):
        FisherParams(**kwargs)


def stability_states(n: int = N_CASES):
    """A fixed set of states: 40 % within 10 cm of the pole, the rest anywhere."""
    rng = np.random.default_rng(37)
    states = []
    while len(states) < n:
        env = random_environment(rng)
        if rng.random() < 0.4:
            r = env.obstacle.radius_m + rng.uniform(0.0, 0.1)
            p = env.obstacle.center + r * unit(rng.uniform(-math.pi, math.pi))
        else:
            p = rng.uniform(0.0, 0.5, 2)
        if signed_distance(p, env.obstacle) <= 0 or not TABLE_WORKSPACE.contains(p):
            continue
        a_h = np.array([*(rng.uniform(0.02, 0.15) * unit(rng.uniform(-math.pi, math.pi))), 0.0])
        goals = env.object_positions() if rng.random() < 0.5 else env.place.center[None]
        states.append(([*p, rng.uniform(-3, 3)], a_h, StepContext(goals, env.obstacle, p)))
    return states


def command_changes(sampling: str, policy, seeds: range) -> np.ndarray:
    """|u_seed - u_next_seed| / |a_h| over the fixed states, for consecutive seed pairs."""
    states = stability_states()
    speeds = np.array([np.linalg.norm(a[:2]) for _, a, _ in states])
    commands = []
    for seed in seeds:
        controller = ng("metric", FisherParams(sampling=sampling), policy=policy, seed=seed)
        commands.append(np.array([controller.step(*s).command[:2] for s in states]))
    pairs = [
        np.linalg.norm(commands[k] - commands[k + 1], axis=1) / speeds
        for k in range(0, len(seeds) - 1, 2)
    ]
    return np.concatenate(pairs)


@pytest.mark.slow
def test_polar_design_makes_the_command_a_property_of_the_state(network):
    """1,000 fixed states, 5 pairs of seeds: the 90th percentile change at most 5 %."""
    polar = command_changes("polar", network, range(10))
    assert np.quantile(polar, 0.9) <= 0.05
    gaussian = command_changes("gaussian", network, range(10))
    assert np.quantile(gaussian, 0.9) > 2 * np.quantile(polar, 0.9)

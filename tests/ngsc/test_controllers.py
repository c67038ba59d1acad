"""The NG properties of DESIGN.md and the baselines' contracts, over seeded sweeps.

The speed laws, the augmentation and the sampling design: `test_speed_laws`.
"""

import math
import subprocess
import sys

import numpy as np
import pytest

from ngsc.beliefs import confidence
from ngsc.controllers import (
    AvoidanceParams,
    BlendingParams,
    ControllerParams,
    StepContext,
    arbitration,
    speed_law,
)
from ngsc.errors import InvalidBeliefsError, InvalidStateError, UnknownControllerError
from ngsc.fisher import FisherParams
from ngsc.geometry import (
    STUDY_ENVIRONMENTS,
    TABLE_WORKSPACE,
    signed_distance,
)
from ngsc.policy import AnalyticExpert
from ngsc.registry import BUILTIN_METHODS, make_controller

from .cases import N_CASES, ConstantField, random_cases, random_environment

EXPERT = AnalyticExpert()


def eig_ratio(m: np.ndarray) -> float:
    vals = np.linalg.eigvalsh(m)
    return float(vals[0] / vals[1])


def unit(angle: float) -> np.ndarray:
    return np.array([math.cos(angle), math.sin(angle)])


# --- NG -----------------------------------------------------------------------------


def test_uniform_robot_field_gives_the_user_full_authority():
    no_aug = make_controller(
        "NG", ControllerParams(fisher=FisherParams(augment=False)), policy=ConstantField()
    )
    with_aug = make_controller("NG", policy=ConstantField())
    for case in random_cases(seed=11):
        u = no_aug.step(case.pose, case.a_h, case.context)
        np.testing.assert_allclose(u.F_inv, np.eye(2), atol=1e-12)
        np.testing.assert_allclose(u.command, case.a_h, atol=1e-15)
    # with the augmentation on, the same holds where no sample is near the obstacle
    for case in random_cases(seed=12, n=200, min_obstacle_distance_m=0.25):
        u = with_aug.step(case.pose, case.a_h, case.context)
        np.testing.assert_allclose(u.command, case.a_h, atol=1e-15)


def test_single_goal_authority_grows_with_distance_from_the_goal():
    """min/max eigenvalue ratio of F^-1 along rays from the goal, away from the obstacle.

    From three LWR bandwidths on: closer in, the local fit sees the flow
    converge from every side and the ellipse rounds again at the goal itself.
    """
    ng = make_controller("NG", policy=EXPERT)
    rng = np.random.default_rng(13)
    radii = np.array([0.075, 0.1, 0.13, 0.16, 0.2, 0.25, 0.3, 0.4])
    cases = grew = 0
    while cases < N_CASES // 4:  # 250 rays, each 3 to 8 states
        env = random_environment(rng)
        goal = env.place.center if rng.random() < 0.5 else env.target.center
        points = goal + radii[:, None] * unit(rng.uniform(-math.pi, math.pi))
        ok = TABLE_WORKSPACE.contains(points) & (signed_distance(points, env.obstacle) > 0.14)
        if ok.sum() < 3:
            continue
        ctx = StepContext(goal[None], env.obstacle, env.start.position)
        ratios = [eig_ratio(ng.step([*q, 0.2], [0.1, 0.0, 0.0], ctx).F_inv) for q in points[ok]]
        assert np.all(np.diff(ratios) >= -1e-9), ratios
        grew += ratios[-1] > ratios[0] + 0.05
        cases += 1
    assert grew > 0.9 * cases  # strictly rounder farther out, not merely flat


def test_uncertain_beliefs_over_two_directions_give_a_rounder_F_inv():
    """Goals 45 to 135 degrees apart seen from s_t, within the assistance's reach.

    F^-1 is an ellipse, an axis rather than a direction: two goals on
    opposite sides of s_t share it, so "different directions" means axes at
    least 45 degrees apart.
    """
    ng = make_controller("NG", policy=EXPERT)
    rng = np.random.default_rng(15)
    cases = 0
    while cases < N_CASES:
        env = random_environment(rng)
        p = rng.uniform(0.02, 0.48, 2)
        r1 = rng.uniform(0.075, 0.15)
        r2 = r1 * rng.uniform(0.8, 1.25)
        a1 = rng.uniform(-math.pi, math.pi)
        a2 = a1 + rng.choice([-1, 1]) * rng.uniform(math.pi / 4, 3 * math.pi / 4)
        goals = np.array([p + r1 * unit(a1), p + r2 * unit(a2)])
        if min(signed_distance(p, env.obstacle), *signed_distance(goals, env.obstacle)) < 0.14:
            continue
        ctx = StepContext(goals, env.obstacle, env.start.position)
        pose, a_h = [*p, 0.0], [0.1, 0.0, 0.0]
        uniform = eig_ratio(ng.step(pose, a_h, ctx, beliefs=[0.5, 0.5]).F_inv)
        first = eig_ratio(ng.step(pose, a_h, ctx, beliefs=[1.0, 0.0]).F_inv)
        second = eig_ratio(ng.step(pose, a_h, ctx, beliefs=[0.0, 1.0]).F_inv)
        assert uniform > max(first, second), (uniform, first, second)
        cases += 1


def test_ng_logs_its_internals():
    env = STUDY_ENVIRONMENTS["E3"]
    ctx = StepContext(env.object_positions(), env.obstacle, env.start.position)
    out = make_controller("NG", policy=EXPERT).step([0.25, 0.1, 1.0], [0.1, 0.05, 0.2], ctx)
    assert out.F_inv.shape == (2, 2)
    assert out.beliefs.shape == (3,)
    assert out.robot_action is not None and out.robot_action.shape == (4,)
    np.testing.assert_allclose(
        out.command[:2], speed_law(out.F_inv, np.array([0.1, 0.05]), "metric")
    )


# --- LB -----------------------------------------------------------------------------


def test_lb_alpha_follows_the_arbitration_function():
    lb = make_controller("LB", policy=EXPERT)
    for case in random_cases(seed=16, n=300):
        out = lb.step(case.pose, case.a_h, case.context)
        assert out.alpha == pytest.approx(
            arbitration(confidence(out.beliefs), lb.params.blending), abs=1e-15
        )
    params = BlendingParams(confidence_threshold=0.2, alpha_max=0.6)
    assert arbitration(0.1, params) == 0.0
    assert arbitration(0.6, params) == pytest.approx(0.6 * 0.5)
    assert arbitration(1.0, params) == pytest.approx(0.6)


def test_lb_with_alpha_zero_is_direct_control():
    lb = make_controller(
        "LB", ControllerParams(blending=BlendingParams(alpha_max=0.0)), policy=EXPERT
    )
    dc = make_controller("DC")
    for case in random_cases(seed=17, n=300):
        np.testing.assert_allclose(
            lb.step(case.pose, case.a_h, case.context).command,
            dc.step(case.pose, case.a_h, case.context).command,
            atol=1e-15,
        )


def test_lb_with_full_confidence_moves_along_the_robot_action_at_user_speed():
    lb = make_controller("LB", ControllerParams(blending=BlendingParams(alpha_max=1.0)), EXPERT)
    env = STUDY_ENVIRONMENTS["E1"]
    ctx = StepContext(env.place.center[None], env.obstacle, env.start.position)
    out = lb.step([0.1, 0.4, 0.0], [0.0, 0.05, 0.0], ctx)  # one goal: confidence 1
    assert out.alpha == 1.0
    assert out.robot_action is not None
    np.testing.assert_allclose(out.command[:2], 0.05 * out.robot_action[:2], atol=1e-12)


# --- OA -----------------------------------------------------------------------------


def test_oa_has_no_effect_outside_its_margin():
    oa = make_controller("OA")
    margin = oa.params.avoidance.margin_m
    n = 0
    for case in random_cases(seed=18, n=600):
        if signed_distance(case.pose[:2], case.context.obstacle) <= margin:
            continue
        np.testing.assert_array_equal(oa.step(case.pose, case.a_h, case.context).command, case.a_h)
        n += 1
    assert n > 300


def test_oa_never_moves_closer_to_the_obstacle_than_the_user_would():
    oa = make_controller("OA", ControllerParams(avoidance=AvoidanceParams(margin_m=0.06)))
    rng = np.random.default_rng(19)
    dt = 1 / 30
    attenuated = 0
    for _ in range(N_CASES):
        env = random_environment(rng)
        d = rng.uniform(0.0, 0.06)
        p = env.obstacle.center + (env.obstacle.radius_m + d) * unit(rng.uniform(-math.pi, math.pi))
        a_h = np.array([*(rng.uniform(0.01, 0.2) * unit(rng.uniform(-math.pi, math.pi))), 0.0])
        u = oa.step([*p, 0.0], a_h, StepContext(env.object_positions(), env.obstacle, p)).command
        after_user = signed_distance(p + dt * a_h[:2], env.obstacle)
        after_exec = signed_distance(p + dt * u[:2], env.obstacle)
        assert after_exec >= after_user - 1e-12
        attenuated += after_exec > after_user + 1e-9
    assert attenuated > N_CASES // 4  # it does act inside the margin


# --- every controller -----------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(BUILTIN_METHODS))
def test_invariants_of_every_controller(name):
    """Finite output, deterministic for a fixed seed, never faster than the user."""
    a = make_controller(name, policy=EXPERT, seed=3)
    b = make_controller(name, policy=EXPERT, seed=3)
    for case in random_cases(seed=20, n=300):
        out_a = a.step(case.pose, case.a_h, case.context)
        out_b = b.step(case.pose, case.a_h, case.context)
        u = out_a.command
        assert np.all(np.isfinite(u)) and np.all(np.isfinite(out_a.F_inv))
        np.testing.assert_array_equal(u, out_b.command)
        assert np.linalg.norm(u[:2]) <= np.linalg.norm(case.a_h[:2]) * (1 + 1e-12)
        assert abs(u[2]) <= abs(case.a_h[2]) * (1 + 1e-12)
        np.testing.assert_allclose(out_a.beliefs.sum(), 1.0)


@pytest.mark.parametrize("name", sorted(BUILTIN_METHODS))
def test_no_user_input_means_no_motion(name):
    ctl = make_controller(name, policy=EXPERT)
    for case in random_cases(seed=21, n=100):
        assert not np.any(ctl.step(case.pose, np.zeros(3), case.context).command)


# --- bad input --------------------------------------------------------------------------


ENV = STUDY_ENVIRONMENTS["E1"]
CTX = StepContext(ENV.object_positions(), ENV.obstacle, ENV.start.position)


@pytest.mark.parametrize("name", sorted(BUILTIN_METHODS))
@pytest.mark.parametrize(
    "pose, a_h, match",
    [
        ([0.1, np.nan, 0.0], [0.1, 0.0, 0.0], r"pose must be finite, got \[0.1, nan, 0.0\]"),
        ([0.1, 0.2], [0.1, 0.0, 0.0], r"pose must have shape \(3,\), got \(2,\)"),
        ([0.1, 0.2, 0.0], [0.1, np.inf, 0.0], "user_command must be finite"),
        ([0.1, 0.2, 0.0], [[0.1, 0.0, 0.0]], r"user_command must have shape \(3,\)"),
    ],
)
def test_bad_state_or_command_is_refused(name, pose, a_h, match):
    with pytest.raises(InvalidStateError, match=match):
        make_controller(name, policy=EXPERT).step(pose, a_h, CTX)


@pytest.mark.parametrize(
    "beliefs, match",
    [
        ([0.5, 0.6], "must sum to 1"),
        ([1.0], r"shape \(2,\)"),
        ([1.5, -0.5], ">= 0"),
        ([np.nan, 1.0], "finite"),
    ],
)
def test_bad_beliefs_are_refused(beliefs, match):
    with pytest.raises(InvalidBeliefsError, match=match):
        make_controller("NG", policy=EXPERT).step([0.1, 0.2, 0.0], [0.1, 0.0, 0.0], CTX, beliefs)


def test_unknown_controller_name_lists_the_known_ones():
    with pytest.raises(
        UnknownControllerError, match=r"unknown method 'XX'; choose from DC, NG, LB, OA"
    ):
        make_controller("XX")


def test_bad_goals_in_the_context_are_refused():
    with pytest.raises(InvalidStateError, match="goals must have shape"):
        StepContext(np.zeros((0, 2)), ENV.obstacle, ENV.start.position)
    with pytest.raises(InvalidStateError, match="goals must be finite"):
        StepContext(np.array([[np.nan, 0.1]]), ENV.obstacle, ENV.start.position)


# --- the trial loop's fast path -----------------------------------------------------------


def _same(a, b) -> bool:
    """Bit for bit (and -0.0 is not 0.0), shape and all; None only equals None."""
    if a is None or b is None:
        return a is b
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


@pytest.mark.parametrize("name", sorted(BUILTIN_METHODS))
def test_step_trusted_gives_steps_result_bit_for_bit(name):
    trusted = make_controller(name, policy=EXPERT, seed=4)
    checked = make_controller(name, policy=EXPERT, seed=4)
    cases = list(random_cases(seed=22, n=200))
    for k, case in enumerate(cases):
        a_h = np.zeros(3) if k % 10 == 0 else case.a_h  # no input, too
        a = checked.step(case.pose, a_h, case.context)
        b = trusted.step_trusted(case.pose, a_h, case.context)
        for field in ("command", "user_command", "F_inv", "beliefs", "robot_action"):
            assert _same(getattr(a, field), getattr(b, field)), (name, k, field)
        assert (a.alpha, a.extras) == (b.alpha, b.extras)


@pytest.mark.parametrize("name", sorted(BUILTIN_METHODS))
@pytest.mark.parametrize(
    "a_h, match",
    [
        ([0.1, np.inf, 0.0], "user_command must be finite"),
        ([[0.1, 0.0, 0.0]], r"user_command must have shape \(3,\)"),
    ],
)
def test_step_trusted_still_checks_the_users_command(name, a_h, match):
    with pytest.raises(InvalidStateError, match=match):
        make_controller(name, policy=EXPERT).step_trusted(np.array([0.1, 0.2, 0.0]), a_h, CTX)


def test_the_default_policy_needs_no_torch():
    # What a trial-only worker runs: NG and LB with the shipped network, evaluated by numpy.
    code = (
        "import sys; import ngsc.registry as c; "
        "ng = c.make_controller('NG'); lb = c.make_controller('LB'); "
        "print(type(ng.policy).__module__, type(lb.policy).__module__, 'torch' in sys.modules)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.split() == ["ngsc.inference", "ngsc.inference", "False"]

import math

import numpy as np
import pytest

from ngsc.errors import InvalidEnvironmentError
from ngsc.geometry import (
    STUDY_ENVIRONMENTS,
    TABLE_WORKSPACE,
    Cylinder,
    Environment,
    Pose,
    SamplerParams,
    make_object,
    make_obstacle,
    make_place,
    sample_environment,
    signed_distance,
    signed_distance_gradient,
    signed_distance_xy,
)


def test_workspace_is_50_by_50_cm():
    assert TABLE_WORKSPACE.size_m == (0.5, 0.5)
    assert TABLE_WORKSPACE.contains([0.25, 0.25])
    assert not TABLE_WORKSPACE.contains([0.51, 0.25])


def test_signed_distance_and_gradient_of_a_cylinder():
    c = Cylinder(0.2, 0.3, 0.05)
    pts = np.array([[0.3, 0.3], [0.2, 0.3], [0.2, 0.34], [0.17, 0.26]])
    np.testing.assert_allclose(signed_distance(pts, c), [0.05, -0.05, -0.01, 0.0], atol=1e-12)
    grad = signed_distance_gradient(pts, c)
    np.testing.assert_allclose(grad[0], [1.0, 0.0])
    np.testing.assert_allclose(grad[2], [0.0, 1.0])
    np.testing.assert_allclose(grad[3], [-0.6, -0.8])
    np.testing.assert_allclose(np.linalg.norm(grad, axis=1), 1.0)  # centre included


def test_gradient_matches_finite_differences():
    c = Cylinder(0.25, 0.25, 0.025)
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 0.5, size=(200, 2))
    h = 1e-6
    ex, ey = np.array([h, 0.0]), np.array([0.0, h])
    fd = np.stack(
        [
            signed_distance(pts + ex, c) - signed_distance(pts - ex, c),
            signed_distance(pts + ey, c) - signed_distance(pts - ey, c),
        ],
        axis=1,
    ) / (2 * h)
    np.testing.assert_allclose(signed_distance_gradient(pts, c), fd, atol=1e-6)


def test_four_study_environments_are_valid_and_named():
    assert list(STUDY_ENVIRONMENTS) == ["E1", "E2", "E3", "E4"]
    for env in STUDY_ENVIRONMENTS.values():
        assert isinstance(env, Environment)
        assert 2 <= len(env.objects) <= 3
        # the pole stands between the target and the place: the segment passes near it
        a, b, c = env.target.center, env.place.center, env.obstacle.center
        t = np.clip(np.dot(c - a, b - a) / np.dot(b - a, b - a), 0, 1)
        assert np.linalg.norm(a + t * (b - a) - c) < 0.1, env.name


def test_sampler_yields_only_valid_environments():
    rng = np.random.default_rng(42)
    for _ in range(300):
        env = sample_environment(rng)
        cyl = list(env.cylinders().values())
        for i, a in enumerate(cyl):
            assert TABLE_WORKSPACE.contains(a.center, margin_m=a.radius_m)
            for b in cyl[i + 1 :]:
                gap = math.dist((a.x_m, a.y_m), (b.x_m, b.y_m)) - a.radius_m - b.radius_m
                assert gap >= env.rules.min_gap_m - 1e-9
            assert signed_distance(env.start.position, a) >= env.rules.start_clearance_m - 1e-9


def test_sampler_is_deterministic():
    a = [sample_environment(np.random.default_rng(7)) for _ in range(2)]
    assert a[0] == a[1]


def test_overlapping_cylinders_are_refused_with_their_names():
    with pytest.raises(InvalidEnvironmentError, match=r"object 0 and obstacle overlap"):
        Environment(
            "bad",
            (make_object(0.25, 0.25),),
            0,
            make_obstacle(0.26, 0.25),
            make_place(0.1, 0.1),
            Pose(0.4, 0.1, 0.0),
        )


def test_other_invalid_environments():
    ok = dict(
        objects=(make_object(0.1, 0.4),),
        target_index=0,
        obstacle=make_obstacle(0.25, 0.25),
        place=make_place(0.4, 0.1),
        start=Pose(0.25, 0.05, 0.0),
    )
    Environment("ok", **ok)
    with pytest.raises(InvalidEnvironmentError, match="target_index"):
        Environment("bad", **{**ok, "target_index": 1})
    with pytest.raises(InvalidEnvironmentError, match="inside the workspace"):
        Environment("bad", **{**ok, "place": make_place(0.49, 0.1)})
    with pytest.raises(InvalidEnvironmentError, match="start is"):
        Environment("bad", **{**ok, "start": Pose(0.1, 0.41, 0.0)})
    with pytest.raises(InvalidEnvironmentError, match="no objects"):
        Environment("bad", **{**ok, "objects": ()})
    with pytest.raises(InvalidEnvironmentError, match="finite"):
        Cylinder(float("nan"), 0.1, 0.02)


def test_sampler_gives_up_with_a_clear_error():
    # three objects, the pole and a marker cannot fit with a 40 cm gap
    from ngsc.geometry import EnvironmentRules

    params = SamplerParams(
        min_objects=3, max_objects=3, max_tries=20, rules=EnvironmentRules(min_gap_m=0.4)
    )
    with pytest.raises(InvalidEnvironmentError, match="no valid environment in 20 draws"):
        sample_environment(np.random.default_rng(0), params)


def test_unreachable_object_is_refused():
    from ngsc.geometry import EnvironmentRules

    rules = EnvironmentRules(
        min_gap_m=0.0, border_margin_m=0.0, start_clearance_m=0.0, gripper_clearance_m=0.1
    )
    with pytest.raises(InvalidEnvironmentError, match="object 0 cannot be reached"):
        Environment(
            "pocket",
            (make_object(0.03, 0.03),),
            0,
            make_obstacle(0.09, 0.09),
            make_place(0.4, 0.1),
            Pose(0.4, 0.4, 0.0),
            rules,
        )


def test_clip_xy_agrees_with_clip() -> None:
    from ngsc.geometry import TABLE_WORKSPACE as ws

    rng = np.random.default_rng(0)
    for x, y in rng.uniform(-0.3, 0.8, size=(200, 2)):
        assert ws.clip_xy(float(x), float(y)) == tuple(ws.clip([x, y]).tolist())


def test_signed_distance_xy_is_signed_distance_bit_for_bit() -> None:
    rng = np.random.default_rng(8)
    pole = Cylinder(0.25, 0.25, 0.025)
    points = np.vstack([rng.uniform(-0.2, 0.7, (5000, 2)), [[0.25, 0.25], [0.275, 0.25]]])
    for x, y in points.tolist():
        fast = signed_distance_xy(x, y, pole)
        assert type(fast) is float
        assert fast.hex() == float(signed_distance(np.array([x, y]), pole)).hex()

import numpy as np
import pytest

from ngsc.errors import InvalidParameterError
from ngsc.fisher import (
    FisherParams,
    FisherPlan,
    augment_points,
    compute_fisher,
    fd_queries,
    lwr_predict,
    lwr_smoother,
    make_spd,
)
from ngsc.geometry import Cylinder
from ngsc.policy import GOAL, GRIPPER


class LinearField:
    """a(s) = A (p - g): a linear velocity field, rotation target fixed."""

    def __init__(self, A: np.ndarray) -> None:
        self.A = A

    def actions(self, states: np.ndarray) -> np.ndarray:
        out = np.zeros((states.shape[0], 4))
        out[:, :2] = (states[:, GRIPPER] - states[:, GOAL]) @ self.A.T
        out[:, 2] = 1.0
        return out


class WavyField:
    """A smooth nonlinear field with random wave vectors and phases."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.k = rng.normal(0, 30, size=(2, 2))
        self.phase = rng.uniform(0, 2 * np.pi, size=2)

    def actions(self, states: np.ndarray) -> np.ndarray:
        p = states[:, GRIPPER]
        out = np.zeros((states.shape[0], 4))
        out[:, 0] = np.sin(p @ self.k[0] + self.phase[0])
        out[:, 1] = np.cos(p @ self.k[1] + self.phase[1])
        out[:, 2] = 1.0
        return out


FAR_OBSTACLE = Cylinder(10.0, 10.0, 0.025)


def test_lwr_reproduces_a_linear_field_exactly():
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 0.5, (40, 2))
    A = rng.normal(size=(2, 2))
    y = (x @ A.T + [0.3, -0.2])[None]
    q = rng.uniform(0, 0.5, (7, 2))
    np.testing.assert_allclose(lwr_predict(x, y, q, 0.05)[0], q @ A.T + [0.3, -0.2], atol=1e-9)


def test_fd_jacobian_of_lwr_recovers_sym_A_for_linear_fields():
    """Analytic check: a(s) = A (s - g) gives F_sym = (A + A^T) / 2 to 1e-6 (augmentation off)."""
    rng = np.random.default_rng(1)
    params = FisherParams(augment=False)
    worst = 0.0
    for _ in range(200):
        A = rng.normal(size=(2, 2)) * rng.uniform(0.1, 50)
        plan = FisherPlan.sample(params, rng)
        p = rng.uniform(0, 0.5, 2)
        goals = rng.uniform(0, 0.5, (3, 2))
        res = compute_fisher(p, 0.3, FAR_OBSTACLE, goals, LinearField(A), plan)
        sym = 0.5 * (A + A.T)
        for g in range(3):
            err = np.linalg.norm(res.F_sym[g] - sym) / np.linalg.norm(sym)
            worst = max(worst, err)
            np.testing.assert_allclose(res.lwr_velocity[g], A @ (p - goals[g]), atol=1e-9)
    assert worst < 1e-6, worst


def test_F_is_spd_for_every_state_of_random_fields():
    rng = np.random.default_rng(2)
    params = FisherParams()
    obstacle = Cylinder(0.25, 0.25, 0.025)
    for _ in range(1000):
        field = WavyField(rng)
        plan = FisherPlan.sample(params, rng)
        p = rng.uniform(0, 0.5, 2)
        res = compute_fisher(p, 0.0, obstacle, rng.uniform(0, 0.5, (2, 2)), field, plan)
        for F, F_inv in zip(res.F, res.F_inv, strict=True):
            np.testing.assert_allclose(F, F.T, atol=1e-12)
            eig = np.linalg.eigvalsh(F)
            assert eig.min() >= params.eigen_floor_per_m * (1 - 1e-12)
            eig_inv = np.linalg.eigvalsh(F_inv)
            assert 0 < eig_inv.min() and eig_inv.max() <= 1 + 1e-12
            np.testing.assert_allclose(F @ F_inv, params.eigen_floor_per_m * np.eye(2), atol=1e-9)


def test_make_spd_keeps_eigenvectors_and_floors_magnitudes():
    rng = np.random.default_rng(3)
    m = rng.normal(size=(500, 2, 2)) * 10
    sym = 0.5 * (m + np.swapaxes(m, 1, 2))
    sym[0] = 0.0  # isotropic corner case
    sym[1] = np.diag([-7.0, -7.0])
    f, f_inv = make_spd(sym, 4.0)
    vals, vecs = np.linalg.eigh(sym)
    expected = np.einsum("nik,nk,njk->nij", vecs, np.maximum(np.abs(vals), 4.0), vecs)
    np.testing.assert_allclose(f, expected, atol=1e-9)
    np.testing.assert_allclose(f_inv, 4.0 * np.linalg.inv(expected), atol=1e-9)


def test_augmentation_changes_nothing_far_from_the_obstacle():
    rng = np.random.default_rng(4)
    field = WavyField(rng)
    obstacle = Cylinder(0.1, 0.1, 0.025)
    on = FisherPlan.sample(FisherParams(), np.random.default_rng(5))
    off = FisherPlan.sample(FisherParams(augment=False), np.random.default_rng(5))
    p = np.array([0.4, 0.4])  # 40 cm from the pole, far beyond the margin
    goals = np.array([[0.2, 0.4]])
    a = compute_fisher(p, 0.0, obstacle, goals, field, on)
    b = compute_fisher(p, 0.0, obstacle, goals, field, off)
    np.testing.assert_array_equal(a.F_inv, b.F_inv)
    near = np.array([0.1, 0.14])  # 1.5 cm from the surface
    a = compute_fisher(near, 0.0, obstacle, goals, field, on)
    b = compute_fisher(near, 0.0, obstacle, goals, field, off)
    assert not np.allclose(a.F_inv, b.F_inv)


def test_lwr_smoother_is_the_weighted_least_squares_intercept():
    rng = np.random.default_rng(6)
    diff = rng.normal(0, 0.03, size=(5, 40, 2))
    weights = rng.uniform(0.0, 1.0, size=(5, 40))
    smoother = lwr_smoother(diff, weights, ridge=0.0)
    for q in range(5):
        design = np.column_stack([np.ones(40), diff[q]])
        sqrt_w = np.sqrt(weights[q])[:, None]
        # beta = pinv(sqrt(W) X) sqrt(W): its first row is the intercept's smoother row
        expected = (np.linalg.pinv(sqrt_w * design) * sqrt_w.T)[0]
        np.testing.assert_allclose(smoother[q], expected, atol=1e-9)


def test_the_augmented_fit_is_the_fit_over_samples_and_points_bit_for_bit():
    plan = FisherPlan.sample(FisherParams(), np.random.default_rng(7))
    pole = Cylinder(0.25, 0.25, 0.025)
    p = np.array([0.25, 0.345])  # 7 cm from the surface: some samples carry a point
    extra = augment_points(p + plan.offsets, p, pole, plan.params)
    assert 0 < extra.index.size < plan.offsets.shape[0]
    diff = np.concatenate([plan.diff, plan.diff[:, extra.index]], axis=1)
    weights = np.concatenate([plan.kernel, plan.kernel[:, extra.index] * extra.weight], axis=1)
    expected = lwr_smoother(diff, weights, plan.params.ridge)
    assert plan.augmented_smoother(extra.index, extra.weight).tobytes() == expected.tobytes()


def test_compute_fishers_F_is_make_spd_of_its_symmetric_jacobian_bit_for_bit():
    rng = np.random.default_rng(9)
    field = WavyField(rng)
    plan = FisherPlan.sample(FisherParams(), np.random.default_rng(3))
    pole = Cylinder(0.25, 0.25, 0.025)
    goals = np.array([[0.1, 0.4], [0.4, 0.4], [0.3, 0.1]])
    for p in rng.uniform(0.1, 0.4, size=(50, 2)):
        r = compute_fisher(p, 0.3, pole, goals, field, plan)
        assert r.F_sym.shape == r.F.shape == r.F_inv.shape == (3, 2, 2)
        assert np.array_equal(r.F_sym, np.swapaxes(r.F_sym, 1, 2))
        f, f_inv = make_spd(r.F_sym, plan.params.eigen_floor_per_m)
        assert r.F.tobytes() == f.tobytes() and r.F_inv.tobytes() == f_inv.tobytes()


def test_fd_queries_are_a_central_stencil():
    q = fd_queries(np.array([0.1, 0.2]), 0.01)
    np.testing.assert_allclose(q, [[0.1, 0.2], [0.11, 0.2], [0.09, 0.2], [0.1, 0.21], [0.1, 0.19]])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_samples": 2}, "n_samples"),
        ({"bandwidth_m": 0.0}, "bandwidth_m"),
        ({"fd_step_m": -1e-3}, "fd_step_m"),
        ({"eigen_floor_per_m": 0.0}, "eigen_floor_per_m"),
        ({"augment_gain": -1.0}, "augment_gain"),
        ({"augment_power": 0.5}, "augment_power"),
    ],
)
def test_bad_fisher_params_are_refused(kwargs, match):
    with pytest.raises(InvalidParameterError, match=match):
        FisherParams(**kwargs)


def test_params_are_frozen():
    with pytest.raises(AttributeError):
        FisherParams().n_samples = 3  # type: ignore[misc]

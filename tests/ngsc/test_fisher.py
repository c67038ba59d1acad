import numpy as np
import pytest

from ngsc.errors import InvalidParameterError
from ngsc.fisher import (
    FisherParams,
    FisherPlan,
    compute_fisher,
    fd_queries,
    lwr_predict,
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

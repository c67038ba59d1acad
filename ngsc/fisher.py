"""Algorithm 2, ComputeFisher: the metric F_g(s_t) from a locally weighted regression.

For each goal g (paper, Section IV-C and VI-B):

1. sample N positions around the gripper position ``p_t`` (the other state
   components, heading, obstacle and goal, are those of ``s_t``);
2. infer the robot actions there in one batched policy call (all goals at once);
3. fit a locally weighted linear regression (LWR) of the velocity part of the
   action on position, with a Gaussian kernel, near the obstacle with
   additional data points from its signed distance field;
4. query the LWR model at ``p_t`` and take its Jacobian H by central finite
   differences (each query point gets its own weighted fit, as LWR does);
5. ``F_g = (H + H^T) / 2``, then made SPD.

Decisions the paper leaves open, and why:

- **Which coordinates.** F is 2 x 2 over the planar position. The action's
  rotation target is not a gradient over position in the same units, and the
  paper's ellipse fields (Figs. 4 and 6) are drawn in position space, so yaw
  is not part of F: controllers pass the user's yaw rate through.
- **Making F SPD.** A sink (goal) or source (obstacle) gives a symmetric
  Jacobian with negative or positive eigenvalues, so each eigenvalue is
  replaced by ``max(|lambda|, eigen_floor)``. The floor (1/m) sets how far
  the assistance reaches: a unit-velocity field toward a goal at distance r
  has eigenvalues 0 and -1/r, so the user keeps full authority across the
  goal direction from ``r = 1 / eigen_floor`` on.
- **Scale.** Eq. (5) lets the step size absorb the proportionality constant.
  The returned ``F_inv`` is ``eigen_floor * F^-1``, F normalised by the
  floor so that F = I where the robot field is locally uniform (H = 0):
  its eigenvalues lie in (0, 1], ``F_inv`` is the identity there, and
  ``u = F_inv a^H`` never points against a^H. How long the executed step
  is, is NG's speed law (`ngsc.controllers.speed_law`): by default the
  user's command sets its length measured in this metric.
- **Sampling.** The sample design is fixed per controller and reused at
  every step, so F varies smoothly along a trajectory instead of jittering
  with fresh samples; its spread is ``sample_std_m``. The default design
  (``sampling = "polar"``, `sample_offsets`) places the N points on rings
  at the Gaussian's radius quantiles with evenly spaced angles, and the
  seed only turns it: F is then a property of the state, not of a draw
  (the executed command changes by about 1.5 % at the 90th percentile
  between two seeds, against about 7 % for N i.i.d. draws, measured by
  ``benchmarks/ng_ablation.py``). ``"gaussian"`` keeps the i.i.d. draws.
- **Augmentation.** Section VI-B: "additional data points computed using a
  signed distance field when fitting LWR near the obstacle". By default
  (``augment_mode = "points"``, `augment_points`) the sampled positions
  within ``augment_margin_m`` of the obstacle carry an additional data
  point each, whose target is a repulsion along the obstacle's normal at
  p_t and whose weight and magnitude grow with the depth below the margin
  of the signed distance field's tangent-plane model at p_t; the fit then
  runs over the samples and the additional points together. The policy's
  own actions are not changed. The fitted field gains a steep derivative
  along the normal that grows toward the surface, so the attenuation of a
  push toward the pole does not weaken as the gripper closes in (tested on
  radial lines). ``augment_mode = "targets"`` keeps protocol 1.1.0's
  reading: ``augment_gain * (1 - d_i / augment_margin_m)^augment_power``
  (clipped to [0, 1]) added to each sample's target along the normal at
  p_t, d_i the sample's exact signed distance; its attenuation weakens
  near the surface (the exact distance turns inside a thin pole and the
  clipped ramp is flat there). In both modes the augmentation vanishes at
  the margin, so F is continuous there.
- **Near the goal.** Within about two bandwidths of a goal the local fit
  sees the flow converge from every side, so the Jacobian of the smoothed
  sink becomes isotropic and F^-1 rounds again: the user regains lateral
  authority for the final alignment. The "authority grows with distance"
  property holds from about three bandwidths out.
- **Nearly tangential commands near the pole.** F's axes follow the fitted
  field and are not exactly the pole's normal, so a command almost parallel
  to the surface can gain a small component toward it; commands with a
  clear component toward the pole have it attenuated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ngsc.errors import InvalidParameterError
from ngsc.geometry import Cylinder, signed_distance, signed_distance_gradient
from ngsc.policy import GOAL, GRIPPER, HEADING, OBSTACLE, STATE_DIM, VELOCITY, RobotPolicy
from ngsc.types import FloatArray

#: more samples than this per goal make a control step slower than any rate the study runs at
MAX_SAMPLES = 1024


SamplingDesign = Literal["polar", "gaussian"]
AugmentMode = Literal["points", "targets"]


@dataclass(frozen=True)
class FisherParams:
    """Parameters of ComputeFisher (Algorithm 2); distances in metres."""

    #: number of sampled states N per goal
    n_samples: int = 48
    #: standard deviation of the sampled positions around p_t
    sample_std_m: float = 0.025
    #: Gaussian kernel bandwidth of the LWR weights, exp(-|x - q|^2 / (2 h^2))
    bandwidth_m: float = 0.025
    #: central finite-difference step for the Jacobian of the LWR model
    fd_step_m: float = 0.005
    #: floor on |eigenvalues| of F (1/m); sets how far assistance reaches
    eigen_floor_per_m: float = 4.0
    #: "polar": rings at the Gaussian's radius quantiles, evenly spaced angles,
    #: one random rotation per seed (see `sample_offsets`); "gaussian": N i.i.d. draws
    sampling: SamplingDesign = "polar"
    #: points per ring of the polar design (n_samples must be a multiple of it)
    ring_points: int = 8
    #: augment the fit near the obstacle from its signed distance field
    augment: bool = True
    #: "points": additional LWR data points (the paper's Section VI-B);
    #: "targets": a repulsion added to the sampled actions' targets
    augment_mode: AugmentMode = "points"
    augment_margin_m: float = 0.08
    augment_gain: float = 4.0
    augment_power: float = 2.0
    #: weight of an additional point at the obstacle surface, relative to a sample's ("points")
    augment_weight: float = 1.0
    #: Tikhonov term of the weighted normal equations (numerical safety only)
    ridge: float = 1e-10

    def __post_init__(self) -> None:
        if not 3 <= self.n_samples <= MAX_SAMPLES:
            raise InvalidParameterError(
                f"n_samples must be in [3, {MAX_SAMPLES}] (>= 3 for a planar linear fit),"
                f" got {self.n_samples}"
            )
        if self.sampling not in ("polar", "gaussian"):
            raise InvalidParameterError(
                f"sampling must be 'polar' or 'gaussian', got {self.sampling!r}"
            )
        if self.augment_mode not in ("points", "targets"):
            raise InvalidParameterError(
                f"augment_mode must be 'points' or 'targets', got {self.augment_mode!r}"
            )
        if self.sampling == "polar" and (
            self.ring_points < 3 or self.n_samples % self.ring_points != 0
        ):
            raise InvalidParameterError(
                f"the polar design needs ring_points >= 3 dividing n_samples, got"
                f" ring_points {self.ring_points} and n_samples {self.n_samples}"
            )
        for name in (
            "sample_std_m",
            "bandwidth_m",
            "fd_step_m",
            "eigen_floor_per_m",
            "augment_margin_m",
        ):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise InvalidParameterError(f"{name} must be finite and > 0, got {value}")
        for name in ("augment_gain", "augment_weight", "ridge"):
            value = getattr(self, name)
            if not (value >= 0 and math.isfinite(value)):
                raise InvalidParameterError(f"{name} must be finite and >= 0, got {value}")
        if not (1 <= self.augment_power <= 10):
            raise InvalidParameterError(
                f"augment_power must be in [1, 10] (>= 1: a continuous Jacobian),"
                f" got {self.augment_power}"
            )


def sample_offsets(params: FisherParams, rng: np.random.Generator) -> FloatArray:
    """The N sample offsets (N, 2) around p_t, with spread ``sample_std_m``.

    ``"gaussian"``: N i.i.d. draws from N(0, sample_std_m^2 I).

    ``"polar"``: the same Gaussian, laid out so that F is a property of the
    state and not of a draw. The radius of a 2-D Gaussian is Rayleigh
    distributed; ring j of R = N / ring_points rings sits at its quantile
    (j + 1/2) / R, ``r_j = sigma sqrt(-2 ln(1 - (j + 1/2) / R))``, with
    ``ring_points`` evenly spaced angles, every other ring turned by half a
    spacing; the seed only turns the whole design. Each ring is symmetric
    under a half turn, so the design's first moment is zero and its second
    moment isotropic, as the Gaussian's: the linear fit has no preferred
    direction. Measured over 100 seeds on 1,000 states (`tests/ngsc`,
    `benchmarks/ng_ablation.py`), the executed command changes between two
    seeds by about 1.5 % of the user's speed at the 90th percentile, against
    about 7 % for N i.i.d. draws.
    """
    n, sigma = params.n_samples, params.sample_std_m
    if params.sampling == "gaussian":
        return rng.normal(0.0, sigma, size=(n, 2))
    rings = n // params.ring_points
    q = (np.arange(rings) + 0.5) / rings
    radii = sigma * np.sqrt(-2.0 * np.log1p(-q))
    turn = rng.uniform(0.0, 2.0 * math.pi)
    k = np.arange(params.ring_points)
    angles = turn + (k[None, :] + 0.5 * (np.arange(rings)[:, None] % 2)) * (
        2.0 * math.pi / params.ring_points
    )
    out: FloatArray = np.stack(
        [radii[:, None] * np.cos(angles), radii[:, None] * np.sin(angles)], axis=-1
    ).reshape(-1, 2)
    return out


_STENCIL = np.array([[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1]], dtype=float)


def fd_queries(position: FloatArray, step_m: float) -> FloatArray:
    """Query points (5, 2): p, p + h e_x, p - h e_x, p + h e_y, p - h e_y."""
    out: FloatArray = position + _STENCIL * step_m
    return out


def lwr_smoother(diff: FloatArray, weights: FloatArray, ridge: float = 1e-10) -> FloatArray:
    """The LWR smoother rows S (Q, M): the local linear fit at query q predicts ``S[q] @ y``.

    ``diff`` (Q, M, 2) holds the data positions relative to each query point,
    ``weights`` (Q, M) the weight of each data point in each query's fit. The
    fit is ``y ~ beta_0 + B (x - q)`` by weighted least squares, and
    ``beta_0 = e_0^T (X^T W X)^-1 X^T W y``.
    """
    return _smoother(_design(diff), weights, ridge * np.eye(3))


def _design(diff: FloatArray) -> FloatArray:
    """The LWR design rows ``[1, dx, dy]`` (Q, M, 3) of relative positions (Q, M, 2)."""
    design = np.empty((*diff.shape[:2], 3))
    design[..., 0] = 1.0
    design[..., 1:] = diff
    return design


def _smoother(design: FloatArray, weights: FloatArray, ridge_matrix: FloatArray) -> FloatArray:
    """`lwr_smoother` from the design rows (Q, M, 3) (`_design`); ``ridge_matrix`` is ridge I."""
    weighted_t = (design * weights[:, :, None]).swapaxes(1, 2)  # (Q, 3, M)
    a = weighted_t @ design + ridge_matrix
    # The first row of the inverse of the symmetric 3 x 3 normal matrix is its
    # first cofactor row over the determinant; written out on Python floats
    # because a batched LAPACK solve of five 3 x 3 systems, or even numpy on
    # their five-element columns, costs more than the rest of the fit.
    first_row: list[float] = []  # (Q, 3), flat
    for a00, a01, a02, _, a11, a12, _, _, a22 in a.reshape(-1, 9).tolist():
        c0 = a11 * a22 - a12 * a12
        c1 = a02 * a12 - a01 * a22
        c2 = a01 * a12 - a02 * a11
        det = a00 * c0 + a01 * c1 + a02 * c2
        if det == 0.0:  # a degenerate fit: numpy's inf or nan, not ZeroDivisionError
            det = np.float64(det)
        first_row += (c0 / det, c1 / det, c2 / det)
    out: FloatArray = (np.array(first_row).reshape(-1, 1, 3) @ weighted_t)[:, 0, :]
    return out


def gaussian_kernel(diff: FloatArray, bandwidth_m: float) -> FloatArray:
    """LWR weights ``exp(-|x - q|^2 / (2 h^2))`` for relative positions (..., 2)."""
    out: FloatArray = np.exp(-(diff[..., 0] ** 2 + diff[..., 1] ** 2) / (2.0 * bandwidth_m**2))
    return out


def lwr_predict(
    x: FloatArray,
    y: FloatArray,
    queries: FloatArray,
    bandwidth_m: float,
    point_weights: FloatArray | None = None,
    ridge: float = 1e-10,
) -> FloatArray:
    """LWR predictions at each query point, shape (G, Q, D).

    ``x`` (M, 2) are the data positions, ``y`` (G, M, D) the targets of G
    fields that share those positions, ``queries`` (Q, 2). Each query point q
    gets its own weighted linear fit (see `lwr_smoother`) with Gaussian
    weights times ``point_weights``. The weights depend on q only, so the
    smoother is computed once and shared by all G fields.
    """
    diff = x[None, :, :] - queries[:, None, :]  # (Q, M, 2)
    w = gaussian_kernel(diff, bandwidth_m)
    if point_weights is not None:
        w = w * point_weights
    out: FloatArray = lwr_smoother(diff, w, ridge) @ y
    return out


@dataclass(frozen=True, eq=False)
class FisherPlan:
    """The fixed part of ComputeFisher for one set of sample offsets.

    The samples and the finite-difference queries both move with p_t, so
    their relative positions, the kernel weights and the LWR smoother are the
    same at every step; they are computed once here. Near the obstacle the
    additional points of ``augment_mode = "points"`` add weighted rows, and
    the smoother of that step is computed from these parts.
    """

    params: FisherParams
    #: sample offsets (N, 2) around p_t
    offsets: FloatArray
    #: sample positions relative to each query point, (5, N, 2)
    diff: FloatArray
    #: LWR design rows [1, dx, dy] of ``diff``, (5, N, 3)
    design: FloatArray
    #: Gaussian kernel weights, (5, N)
    kernel: FloatArray
    #: the Tikhonov term ``ridge * I`` of the normal equations, (3, 3)
    ridge_matrix: FloatArray
    #: LWR smoother, (5, N)
    smoother: FloatArray
    #: largest distance of a sample from p_t
    reach_m: float

    @classmethod
    def build(cls, params: FisherParams, offsets: FloatArray) -> FisherPlan:
        """The plan for ``offsets`` (N, 2), e.g. from `sample_offsets`."""
        offsets = np.asarray(offsets, dtype=float)
        if offsets.ndim != 2 or offsets.shape[1] != 2 or offsets.shape[0] < 3:
            raise InvalidParameterError(f"offsets must have shape (N >= 3, 2), got {offsets.shape}")
        diff = offsets[None, :, :] - (_STENCIL * params.fd_step_m)[:, None, :]
        design = _design(diff)
        kernel = gaussian_kernel(diff, params.bandwidth_m)
        ridge_matrix = params.ridge * np.eye(3)
        smoother = _smoother(design, kernel, ridge_matrix)
        reach = float(np.hypot(offsets[:, 0], offsets[:, 1]).max())
        return cls(params, offsets, diff, design, kernel, ridge_matrix, smoother, reach)

    def augmented_smoother(self, index: np.ndarray, weight: FloatArray) -> FloatArray:
        """The smoother (5, N + K) of the samples and K additional points (`augment_points`).

        The points sit at the positions of the samples ``index`` (K,), so
        their design rows and kernel weights are those samples', times each
        point's own ``weight`` (K,).
        """
        design = np.concatenate([self.design, self.design[:, index]], axis=1)
        weights = np.concatenate([self.kernel, self.kernel[:, index] * weight], axis=1)
        return _smoother(design, weights, self.ridge_matrix)

    @classmethod
    def sample(cls, params: FisherParams, rng: np.random.Generator) -> FisherPlan:
        """A plan with N offsets drawn from ``rng`` (`sample_offsets`)."""
        return cls.build(params, sample_offsets(params, rng))


def make_spd(sym: FloatArray, floor: float) -> tuple[FloatArray, FloatArray]:
    """``(F_spd, F_inv_scaled)`` for symmetric matrices (..., 2, 2).

    ``F_spd`` has eigenvalues ``max(|lambda|, floor)``; ``F_inv_scaled`` is
    ``floor * F_spd^-1``, with eigenvalues ``floor / max(|lambda|, floor)`` in (0, 1].
    The 2 x 2 eigen-decomposition is written in closed form on Python floats:
    for the handful of goals of an NG step, a batched LAPACK call (or even
    vectorised numpy) costs several times more than the arithmetic.
    """
    flat = np.asarray(sym, dtype=float).reshape(-1, 4).tolist()
    f_spd: list[float] = []
    f_inv: list[float] = []
    for a, b, _, c in flat:
        spd, inv = _spd_2x2(a, b, c, floor)
        f_spd += spd
        f_inv += inv
    shape = np.shape(sym)
    return np.array(f_spd).reshape(shape), np.array(f_inv).reshape(shape)


_Flat2x2 = tuple[float, float, float, float]


def _spd_2x2(a: float, b: float, c: float, floor: float) -> tuple[_Flat2x2, _Flat2x2]:
    """`make_spd` of one symmetric ``[[a, b], [b, c]]``: (F_spd, F_inv_scaled), row-major."""
    half_diff = 0.5 * (a - c)
    mean = 0.5 * (a + c)
    r = math.hypot(half_diff, b)
    mag_lo = max(abs(mean - r), floor)  # |eigenvalue m - r|
    mag_hi = max(abs(mean + r), floor)  # |eigenvalue m + r|, eigenvector v
    if r > 0.0:
        cos2, sin2 = half_diff / r, b / r
    else:
        cos2, sin2 = 1.0, 0.0
    # v v^T = (I + [[cos 2t, sin 2t], [sin 2t, -cos 2t]]) / 2
    vxx, vyy, vxy = 0.5 * (1.0 + cos2), 0.5 * (1.0 - cos2), 0.5 * sin2
    d = mag_hi - mag_lo
    f_spd = (mag_lo + d * vxx, d * vxy, d * vxy, mag_lo + d * vyy)
    inv_lo, inv_hi = floor / mag_lo, floor / mag_hi
    d = inv_hi - inv_lo
    return f_spd, (inv_lo + d * vxx, d * vxy, d * vxy, inv_lo + d * vyy)


@dataclass(frozen=True)
class FisherResult:
    """What ComputeFisher gives back for G goals (arrays indexed by goal first)."""

    #: symmetrised LWR Jacobian (H + H^T) / 2, before making it SPD, (G, 2, 2)
    F_sym: FloatArray
    #: F_g made SPD (1/m), (G, 2, 2)
    F: FloatArray
    #: eigen_floor * F_g^-1, eigenvalues in (0, 1], (G, 2, 2)
    F_inv: FloatArray
    #: LWR velocity at p_t, the a~^R_{t,g} of Algorithm 2, (G, 2)
    lwr_velocity: FloatArray
    #: the policy's own action at s_t for each goal, (G, 4)
    robot_actions: FloatArray


def augmentation(
    positions: FloatArray, position: FloatArray, obstacle: Cylinder, params: FisherParams
) -> FloatArray:
    """``augment_mode = "targets"``: repulsions (N, 2) added to the samples' actions.

    ``augment_gain * clip(1 - d_i / augment_margin_m, 0, 1)^augment_power``
    along the signed distance gradient at the query position ``position``,
    with d_i the signed distance of sample i (see the module docstring).
    """
    d = signed_distance(positions, obstacle)
    ramp = np.clip(1.0 - d / params.augment_margin_m, 0.0, 1.0)
    magnitude = params.augment_gain * ramp**params.augment_power
    normal = signed_distance_gradient(position, obstacle)
    out: FloatArray = magnitude[:, None] * normal
    return out


@dataclass(frozen=True)
class AugmentPoints:
    """``augment_mode = "points"``: the additional LWR data points near the obstacle."""

    #: indices of the samples whose positions carry an additional point, (K,)
    index: np.ndarray
    #: each point's weight relative to a sample's, (K,)
    weight: FloatArray
    #: each point's target velocity, (K, 2)
    target: FloatArray


def augment_points(
    positions: FloatArray, position: FloatArray, obstacle: Cylinder, params: FisherParams
) -> AugmentPoints:
    """The additional data points from the signed distance field (Section VI-B).

    Positions: the sampled positions within ``augment_margin_m`` of the
    obstacle (inside it included), so the points need no policy call of
    their own and share the samples' kernel weights. The obstacle is seen
    from p_t as its tangent plane: ``d_i = d(p_t) + n . (x_i - p_t)``, the
    signed distance field's first-order model at p_t, n its gradient there
    (the outward normal). With ``ramp_i = 1 - d_i / augment_margin_m`` (0 at
    the margin, 1 at the surface, above 1 inside), a point has the weight
    ``augment_weight * ramp_i`` and the target
    ``augment_gain * ramp_i^augment_power * n``.

    Why so: both weight and target rise from 0 at the margin, so F is
    continuous where points appear, and keep rising through the surface
    into the obstacle, so the fitted field's slope along n, and with it the
    attenuation of a push toward the obstacle, grows as the gripper closes
    in. The exact distance would not do that: inside a thin pole it is a
    cone that turns at the axis, and a ramp clipped at the surface is flat
    inside; in both cases the fit near the surface sees less slope than
    farther out. A single direction n, rather than each point's own radial
    direction, keeps the repulsion from adding divergence across n: around
    a thin pole the radial direction turns quickly and would slow motion
    along the pole as much as toward it.
    """
    # One point: Python floats cost less than numpy's calls (see `make_spd`).
    px, py = position.tolist()
    dx, dy = px - obstacle.x_m, py - obstacle.y_m
    r = math.hypot(dx, dy)
    normal = np.array([dx / r, dy / r]) if r > 1e-12 else np.array([1.0, 0.0])
    d = (r - obstacle.radius_m) + (positions - position) @ normal
    ramp = 1.0 - d / params.augment_margin_m
    index = (ramp > 0.0).nonzero()[0]
    ramp = ramp[index]
    magnitude = params.augment_gain * ramp**params.augment_power
    target: FloatArray = magnitude[:, None] * normal
    return AugmentPoints(index, params.augment_weight * ramp, target)


def compute_fisher(
    position: FloatArray,
    yaw_rad: float,
    obstacle: Cylinder,
    goals: FloatArray,
    policy: RobotPolicy,
    plan: FisherPlan,
) -> FisherResult:
    """Algorithm 2 for every goal in ``goals`` (G, 2) at gripper ``position`` (2,).

    ``plan`` holds the parameters and the sample offsets (see `FisherPlan`).
    The policy is called once, on G x (N + 1) states: the N samples and s_t
    itself for every goal.
    """
    params = plan.params
    offsets = plan.offsets
    n_goals = goals.shape[0]
    positions = np.empty((offsets.shape[0] + 1, 2))  # s_t, then the N samples
    positions[0] = position
    np.add(position, offsets, out=positions[1:])
    m = positions.shape[0]
    states = np.empty((n_goals, m, STATE_DIM))
    states[:, :, GRIPPER] = positions
    states[:, :, HEADING] = (math.cos(yaw_rad), math.sin(yaw_rad))
    states[:, :, OBSTACLE] = (obstacle.x_m, obstacle.y_m)
    states[:, :, GOAL] = goals[:, None, :]
    actions = np.asarray(policy.actions(states.reshape(-1, STATE_DIM)), dtype=float)
    actions = actions.reshape(n_goals, m, -1)
    robot_actions = actions[:, 0, :]
    x = positions[1:]
    y = actions[:, 1:, VELOCITY]
    # No sample can be within the margin when p_t is farther than margin + reach.
    px, py = position.tolist()
    clearance = math.hypot(px - obstacle.x_m, py - obstacle.y_m)
    near = clearance - obstacle.radius_m < params.augment_margin_m + plan.reach_m
    smoother = plan.smoother
    if params.augment and near and params.augment_mode == "targets":
        y = y + augmentation(x, position, obstacle, params)
    elif params.augment and near:
        extra = augment_points(x, position, obstacle, params)
        if extra.index.size:
            # The fit over the samples and the additional points together.
            smoother = plan.augmented_smoother(extra.index, extra.weight)
            n = y.shape[1]
            targets = np.empty((n_goals, n + extra.index.size, 2))
            targets[:, :n] = y
            targets[:, n:] = extra.target
            y = targets
    pred = smoother @ y  # (G, 5, 2): the LWR velocity at each query point
    # H[i, j] = d v_i / d p_j by central differences of the LWR model, then
    # F_sym = (H + H^T) / 2 and F made SPD: 2 x 2 per goal, on Python floats.
    step2 = 2.0 * params.fd_step_m
    floor = params.eigen_floor_per_m
    f_sym: list[float] = []
    f_spd: list[float] = []
    f_inv: list[float] = []
    for _, plus_x, minus_x, plus_y, minus_y in pred.tolist():
        h00 = (plus_x[0] - minus_x[0]) / step2
        h10 = (plus_x[1] - minus_x[1]) / step2
        h01 = (plus_y[0] - minus_y[0]) / step2
        h11 = (plus_y[1] - minus_y[1]) / step2
        # written as numpy's 0.5 * (H + H^T) evaluates it, element by element
        a, b, c = 0.5 * (h00 + h00), 0.5 * (h01 + h10), 0.5 * (h11 + h11)
        spd, inv = _spd_2x2(a, b, c, floor)
        f_sym += (a, b, b, c)
        f_spd += spd
        f_inv += inv
    shape = (n_goals, 2, 2)  # from flat lists: numpy reads those faster than nested ones
    return FisherResult(
        np.array(f_sym).reshape(shape),
        np.array(f_spd).reshape(shape),
        np.array(f_inv).reshape(shape),
        pred[:, 0],
        robot_actions,
    )

"""Fitting a population of simulated participants to a pilot: simulated method of moments.

The method (a simulated method of moments with a regression emulator, as in
Gourieroux & Monfort's indirect inference and the "emulator" route of
approximate Bayesian computation; Beaumont, Zhang & Balding 2002 for the
regression step):

1. **Design.** ``M`` trait vectors for the fitted traits, a Latin hypercube
   (`scipy.stats.qmc.LatinHypercube`) over each trait's box (the base
   population's ``[min, max]``); every other trait of each design point is
   drawn from the base population, so the emulator's residual carries their
   variation as the pilot's people carry theirs.
2. **Simulation.** Each design point plays one trial per environment and per
   method the pilot ran (`study.calibration.simulate`); its statistic per
   (method, statistic) is the mean over those trials.
3. **Emulator.** Per (method, statistic), a quadratic polynomial in the
   fitted traits (scaled to [0, 1]) fitted by least squares with a small
   ridge (`numpy.linalg.lstsq`); its residual SD is that statistic's scale.
4. **Population.** The fitted traits' population means and one factor on
   the base population's SDs of all of them, found with
   `scipy.optimize.least_squares` so that a cohort of virtual participants
   drawn from the population (through the emulator, plus its residual noise
   at the pilot's number of trials) has, per statistic, the pilot's mean and
   SD over participants of the participants' means; each residual divided by
   its standard error, plus weak pulls to the box's centre and to the base's
   SDs for directions the moments do not inform (`fit_moments`). Pooling
   the participants is what identifies traits that one participant's few
   trials cannot. One factor, not one per trait: several traits are spreads
   themselves (of a heading, of an approach angle), and a statistic of
   their effect cannot tell a population's mean of such a trait from its SD.
   The virtual participants are drawn as the dry-run draws a population
   (truncated to each trait's bounds, `truncated_draws`), so a fitted mean
   is the population file's mean. The means are fitted to the statistics'
   means weighted by their correlation and the SD factor to their SDs
   (`fit_moments`).
5. **Refinement** (`study.calibration.calibrate.refine`): the emulator's
   slopes are noisy, and the means it fits can sit where the simulation
   itself gives other moments. The means are then refined by Gauss-Newton
   on simulated cohorts with common random numbers (the slopes from cohorts
   with each trait stepped), which also gives each mean's standard error.
6. **Each participant** (reported, not used for the population): the traits
   whose emulated statistics are nearest that participant's means, with
   Gauss-Newton standard errors (`fit_participant`).

From published summary statistics (`fit_table_one`): the same moment fit
to a Table I row (mean and SD over participants of duration, travel and
proximity), for the population means of `TABLE1_TRAITS` and one factor on
all their SDs (six moments cannot fit more), then the same refinement.

Why by hand: the pieces are numpy's least squares and scipy's Latin hypercube
and bounded least squares; what joins them (the emulator over simulated
trials of this task) is specific to the platform. ABC packages (pyabc, ELFI)
run the simulator inside their own samplers and would cost many more
simulated trials than an emulator fitted once.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.special import ndtr, ndtri
from scipy.stats import qmc

from ngsc.registry import method_registry
from ngsc.types import FloatArray
from study.calibration.simulate import SimTrial, simulate
from study.config.protocol import ProtocolFile
from study.errors import CalibrationError
from study.participants.traits import (
    _TRAIT_RANGES,
    MAX_LOGNORMAL_CV,
    ParticipantTraits,
    PopulationSpec,
    TraitDistribution,
)

#: traits fitted from direct-control trials: none of them involves assistance
DC_TRAITS: tuple[str, ...] = (
    "preferred_speed_m_s",
    "start_hesitation_s",
    "obstacle_margin_m",
    "wander_sd_rad",
    "border_following_probability",
    "approach_spread_rad",
    "overshoot_fraction",
    "camera_caution",
)
#: traits that only show under assistance: fitted from the trials of `goal_methods`
ASSIST_TRAITS: tuple[str, ...] = ("assistance_response", "goal_fight_gain")
#: the statistics of direct-control trials the fit matches
DC_STATISTICS: tuple[str, ...] = (
    "duration_s",
    "travel_cm",
    "proximity_cm",
    "start_s",
    "grasp_s",
    "cruise_cm_s",
    "pause_pct",
    "border_pct",
    "turn_deg_s",
    "approach_deg",
    "overshoot_cm",
    "near_speed_ratio",
    "wiggle_mm",
    "heading_change_deg",
    "excess_pct",
    "approach_turn_deg",
    "arrive_speed_ratio",
)
#: the statistics of an assisted method's trials the fit matches
ASSIST_STATISTICS: tuple[str, ...] = (
    "duration_s",
    "travel_cm",
    "proximity_cm",
    "cosine_e2",
    "push_pct",
)
#: Table I's statistics (the columns a published row gives)
TABLE1_STATISTICS: tuple[str, ...] = ("duration_s", "travel_cm", "proximity_cm")
#: the traits whose population means a Table I row is fitted with
TABLE1_TRAITS: tuple[str, ...] = (
    "preferred_speed_m_s",
    "border_following_probability",
    "obstacle_margin_m",
)
#: the direct-control method's code
DIRECT = "DC"
#: pull of the box's centre: residual (u - 0.5) / this, in box widths
_PRIOR_WIDTH = 1.0
#: ridge of the emulator's least squares (on standardised features)
_RIDGE = 1e-3
#: virtual participants of a moment fit's cohorts
_VIRTUAL = 400
#: pull of an SD factor toward 1: residual log(factor) / this
_SD_PRIOR_LOG = 2.0
#: the local emulator's box is at least this share of the global box's width
_LOCAL_MIN_WIDTH = 0.3
#: rounds of the SD factor's fit and the means' fit in turn (`fit_moments`)
_ALTERNATIONS = 2
#: correlations between statistics are shrunk this share toward none (sampling error in
#: them would otherwise let the fit lean on differences of nearly equal statistics)
_CORR_SHRINK = 0.1


@dataclass(frozen=True)
class Statistic:
    """One matched moment: a statistic of one method's trials, or a paired difference.

    With ``minus``, each participant's mean under ``method`` minus the same
    participant's mean under ``minus``: what a participant does differently
    under assistance, with what it does anyway (its speed, its wandering)
    cancelled.
    """

    method: str
    name: str
    minus: str | None = None

    def __str__(self) -> str:
        if self.minus is None:
            return f"{self.method}.{self.name}"
        return f"{self.method}-{self.minus}.{self.name}"


def statistics_for(methods: Sequence[str]) -> list[Statistic]:
    """The matched statistics of a pilot that ran ``methods``."""
    out: list[Statistic] = []
    for method in methods:
        names = DC_STATISTICS if method == DIRECT else ASSIST_STATISTICS
        out.extend(Statistic(method, n) for n in names)
    return out


#: the statistics of an assisted method taken as its difference from direct control
PAIRED_STATISTICS: tuple[str, ...] = ("duration_s", "travel_cm", "proximity_cm", "push_pct")


def assistance_statistics(assisted: Sequence[str]) -> list[Statistic]:
    """The moments the traits of assistance are fitted to: per assisted method its cosine
    distance, and its duration, travel, proximity and push paired against direct control."""
    out: list[Statistic] = []
    for method in assisted:
        out.append(Statistic(method, "cosine_e2"))
        out.extend(Statistic(method, n, DIRECT) for n in PAIRED_STATISTICS)
    return out


def goal_methods(methods: Sequence[str]) -> list[str]:
    """The methods of ``methods`` whose trials the traits of assistance are fitted to: those
    that assist toward a goal they predict (`ngsc.registry.ControllerPlugin.predicts_goal`;
    NG and LB of the built-in ones).

    Obstacle avoidance is not among them: it only bends the command near the
    pole, and its trials barely move with either trait (measured:
    benchmarks/RESULTS.md, parameter recovery) while they do move with the
    clearance and caution the direct-control stage fitted, so its statistics
    would pull the traits of assistance by those traits' errors. Its trials
    stay in the calibration's check.
    """
    registry = method_registry()
    return [m for m in methods if m != DIRECT and registry.get(m).plugin.predicts_goal]


def traits_for(methods: Sequence[str]) -> tuple[str, ...]:
    """The traits a pilot that ran ``methods`` can fit: DC's always, assistance's with a
    method that predicts the goal (`goal_methods`)."""
    if DIRECT not in methods:
        raise CalibrationError(
            f"calibration needs direct-control ({DIRECT}) trials; the pilot ran"
            f" {', '.join(methods)}"
        )
    return DC_TRAITS + (ASSIST_TRAITS if goal_methods(methods) else ())


def _features(u: FloatArray) -> FloatArray:
    """[1, u, u_i u_j (i <= j)] for each row of ``u`` (n, d), centred on the box's middle."""
    c = np.atleast_2d(u) - 0.5
    n, d = c.shape
    i, j = np.triu_indices(d)
    return np.hstack([np.ones((n, 1)), c, c[:, i] * c[:, j]])


def n_features(d: int) -> int:
    return 1 + d + d * (d + 1) // 2


@dataclass(frozen=True)
class Box:
    """The fitted traits and their bounds: maps traits to [0, 1] and back."""

    names: tuple[str, ...]
    lo: FloatArray
    hi: FloatArray

    @classmethod
    def of(cls, base: PopulationSpec, names: Sequence[str]) -> Box:
        dists = [getattr(base, n) for n in names]
        lo = np.array([d.min for d in dists], dtype=float)
        hi = np.array([d.max for d in dists], dtype=float)
        if np.any(hi <= lo):
            flat = [n for n, a, b in zip(names, lo, hi, strict=True) if b <= a]
            raise CalibrationError(
                f"the base population gives no range to fit for {', '.join(flat)} (min == max)"
            )
        return cls(tuple(names), lo, hi)

    def to_unit(self, values: FloatArray) -> FloatArray:
        return np.asarray((np.asarray(values, dtype=float) - self.lo) / (self.hi - self.lo))

    def from_unit(self, u: FloatArray) -> FloatArray:
        clipped = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
        return np.asarray(self.lo + clipped * (self.hi - self.lo), dtype=float)


@dataclass
class Emulator:
    """Per statistic, a quadratic in the fitted traits (scaled to [0, 1]) and its residual SD."""

    box: Box
    statistics: list[Statistic]
    coef: FloatArray  # (features, K)
    scale: FloatArray  # (K,)
    r2: FloatArray  # (K,)
    #: trials each design point played per method (one per environment)
    trials_per_point: int
    #: (K, K) correlation of the statistics' residuals over the design points (None: none);
    #: the virtual participants' noise has it, and the moment fit weighs with it
    corr: FloatArray | None = None

    def predict(self, u: FloatArray) -> FloatArray:
        return np.asarray(_features(u) @ self.coef, dtype=float)


def fit_emulator(
    box: Box, statistics: list[Statistic], u: FloatArray, y: FloatArray, trials_per_point: int
) -> Emulator:
    """Least squares per statistic over the design points where it is finite."""
    x = _features(u)
    p = x.shape[1]
    residuals = np.full(y.shape, np.nan)
    coef = np.zeros((p, len(statistics)))
    scale = np.ones(len(statistics))
    r2 = np.zeros(len(statistics))
    for k, stat in enumerate(statistics):
        ok = np.isfinite(y[:, k])
        if ok.sum() < p + 5:
            raise CalibrationError(
                f"only {int(ok.sum())} design points have {stat}; the emulator needs"
                f" {p + 5}: raise --design-points"
            )
        xk, yk = x[ok], y[ok, k]
        # Ridge by stacking: sqrt(ridge) * I rows (not on the intercept).
        penalty = math.sqrt(_RIDGE * len(yk)) * np.eye(p)[1:]
        a = np.vstack([xk, penalty])
        b = np.concatenate([yk, np.zeros(p - 1)])
        coef[:, k] = np.linalg.lstsq(a, b, rcond=None)[0]
        resid = yk - xk @ coef[:, k]
        dof = max(len(yk) - p, 1)
        sd = math.sqrt(float(resid @ resid) / dof)
        spread = float(np.var(yk))
        scale[k] = max(sd, 1e-6 * (abs(float(np.mean(yk))) + 1e-9), 1e-9)
        r2[k] = 1.0 - float(np.var(resid)) / spread if spread > 0 else 0.0
        residuals[ok, k] = resid
    return Emulator(box, statistics, coef, scale, r2, trials_per_point, _correlation(residuals))


def shrunk_correlation(rows: FloatArray, shrink: float) -> FloatArray:
    """The correlation between the columns of ``rows`` (undefined ones 0), shrunk ``shrink``
    toward none, its diagonal 1."""
    with np.errstate(all="ignore"):
        c = np.atleast_2d(np.corrcoef(rows, rowvar=False))
    c = np.where(np.isfinite(c), c, 0.0)
    c = (1.0 - shrink) * c + shrink * np.eye(c.shape[0])
    np.fill_diagonal(c, 1.0)
    return np.asarray(c, dtype=float)


def _correlation(residuals: FloatArray) -> FloatArray:
    """The residuals' correlation matrix, pairwise over the rows where both are finite,
    shrunk `_CORR_SHRINK` toward the identity and made positive definite."""
    k = residuals.shape[1]
    corr = np.eye(k)
    ok = np.isfinite(residuals)
    for i in range(k):
        for j in range(i + 1, k):
            both = ok[:, i] & ok[:, j]
            if both.sum() > 10:
                c = np.corrcoef(residuals[both, i], residuals[both, j])[0, 1]
                corr[i, j] = corr[j, i] = c if math.isfinite(c) else 0.0
    corr = (1.0 - _CORR_SHRINK) * corr + _CORR_SHRINK * np.eye(k)
    values, vectors = np.linalg.eigh(corr)
    corr = (vectors * np.maximum(values, 1e-3)) @ vectors.T
    d = np.sqrt(np.diag(corr))
    return np.asarray(corr / np.outer(d, d), dtype=float)


@dataclass(frozen=True)
class ParticipantFit:
    """One participant's fitted traits (trait units) and their standard errors."""

    participant: str
    values: FloatArray
    se: FloatArray
    cost: float


def fit_participant(
    emulator: Emulator, observed: FloatArray, participant: str, seed: int
) -> ParticipantFit:
    """The traits whose emulated statistics are nearest ``observed`` (NaN: not matched)."""
    ok = np.isfinite(observed)
    if not ok.any():
        raise CalibrationError(f"participant {participant} has no statistic to fit")
    # The emulator's scale is its residual SD at ``trials_per_point`` trials; a
    # participant's mean of n trials is compared at the same noise level (the
    # design's trial noise dominates the residual; its lack of fit does not shrink).
    weight = 1.0 / emulator.scale[ok]
    target = observed[ok]
    d = len(emulator.box.names)

    def residuals(u: FloatArray) -> FloatArray:
        pred = emulator.predict(u[None, :])[0, ok]
        return np.concatenate([(pred - target) * weight, (u - 0.5) / _PRIOR_WIDTH])

    starts = [np.full(d, 0.5)]
    starts += list(qmc.LatinHypercube(d, seed=seed).random(4))
    best = None
    for u0 in starts:
        res = least_squares(residuals, u0, bounds=(0.0, 1.0), method="trf")
        if best is None or res.cost < best.cost:
            best = res
    assert best is not None
    jac = best.jac
    try:
        cov = np.linalg.pinv(jac.T @ jac)
    except np.linalg.LinAlgError:
        cov = np.full((d, d), np.nan)
    width = emulator.box.hi - emulator.box.lo
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None)) * width
    return ParticipantFit(participant, emulator.box.from_unit(best.x), se, float(best.cost))


def fitted_distribution(
    name: str, old: TraitDistribution, mean: float, sd: float
) -> TraitDistribution:
    """``old`` with a new mean and SD, kept valid (bounds widened within the trait's range)."""
    lo_valid, hi_valid = _TRAIT_RANGES[name]
    lo = max(min(old.min, mean - 3 * sd), lo_valid)
    hi = min(max(old.max, mean + 3 * sd), hi_valid)
    mean = min(max(mean, lo), hi)
    sd = min(sd, hi_valid - lo_valid)
    if old.distribution == "lognormal":
        if mean <= 0:
            return TraitDistribution(max(lo, 1e-9), 0.0, lo, hi, "normal")
        sd = min(sd, MAX_LOGNORMAL_CV * mean)
    # Rounded for the file, then kept within the valid range the rounding may cross.
    lo_r, hi_r = max(_round(lo), lo_valid), min(_round(hi), hi_valid)
    mean_r = min(max(_round(mean), lo_r), hi_r)
    return TraitDistribution(mean_r, _round(sd), lo_r, hi_r, old.distribution)


def _round(x: float) -> float:
    return float(f"{x:.6g}")


def truncated_draws(
    d: TraitDistribution, mean: FloatArray, sd: FloatArray, z: FloatArray
) -> FloatArray:
    """The traits of standard normal draws ``z`` under ``d``'s law with ``mean`` and ``sd``.

    Within ``d``'s bounds as `TraitDistribution.sample` keeps them (it redraws
    until a draw falls inside: a truncated normal, or lognormal), but by the
    inverse of the truncated law's CDF at each ``z``'s quantile, so that a
    draw moves smoothly with the mean and SD for a fixed ``z`` (common random
    numbers). ``mean`` and ``sd`` broadcast against ``z``.
    """
    z = np.asarray(z, dtype=float)
    mean = np.broadcast_to(np.asarray(mean, dtype=float), z.shape)
    sd = np.broadcast_to(np.asarray(sd, dtype=float), z.shape)
    if d.min == d.max:
        return np.full(z.shape, float(d.min))
    spread = sd > 0
    sd_ = np.where(spread, sd, 1.0)
    if d.distribution == "normal":
        loc, scale = mean, sd_
        lo, hi = d.min, d.max
    else:
        m = np.maximum(mean, 1e-12)
        sigma2 = np.log1p((sd_ / m) ** 2)
        loc, scale = np.log(m) - sigma2 / 2, np.sqrt(sigma2)
        lo = math.log(d.min) if d.min > 0 else -math.inf
        hi = math.log(d.max)
    a, b = ndtr((lo - loc) / scale), ndtr((hi - loc) / scale)
    q = np.clip(a + ndtr(z) * (b - a), 1e-12, 1.0 - 1e-12)
    x = loc + scale * ndtri(q)
    if d.distribution != "normal":
        x = np.exp(x)
    x = np.where(spread, x, mean)
    return np.asarray(np.clip(x, d.min, d.max), dtype=float)


@dataclass
class Design:
    """The emulator's design: points, their traits, and the trials they play."""

    box: Box
    u: FloatArray
    participants: list[ParticipantTraits]
    methods: list[str]
    environments: list[str]
    trials: list[SimTrial] = field(default_factory=list)


def make_design(
    base: PopulationSpec,
    box: Box,
    points: int,
    methods: Sequence[str],
    environments: Sequence[str],
    seed: int,
) -> Design:
    """``points`` Latin-hypercube points over ``box``; other traits drawn from ``base``."""
    names = box.names
    u = qmc.LatinHypercube(len(names), seed=seed).random(points)
    rng = np.random.default_rng([seed, 1])
    people = []
    for k in range(points):
        drawn = base.sample(rng).as_dict()
        drawn.update(dict(zip(names, box.from_unit(u[k]).tolist(), strict=True)))
        people.append(ParticipantTraits(**drawn))
    trials = [
        SimTrial(person, method, env, (seed, k, m, e))
        for k, person in enumerate(people)
        for m, method in enumerate(methods)
        for e, env in enumerate(environments)
    ]
    return Design(box, u, people, list(methods), list(environments), trials)


def design_statistics(
    design: Design, stats: Sequence[Mapping[str, float]], statistics: Sequence[Statistic]
) -> FloatArray:
    """(points, K): per design point its mean of each statistic, as a participant's."""
    rows = [
        {"participant": f"{k:07d}", "method": trial.method, **s}
        for k, trial, s in zip(
            (i // (len(design.methods) * len(design.environments)) for i in range(len(stats))),
            design.trials,
            stats,
            strict=True,
        )
    ]
    codes, y, _ = participant_means(rows, statistics)
    if len(codes) != len(design.participants):
        raise CalibrationError("a design point played no trial")  # cannot happen: all play
    return y


def build_emulator(
    pf: ProtocolFile,
    base: PopulationSpec,
    box: Box,
    methods: Sequence[str],
    environments: Sequence[str],
    *,
    points: int,
    seed: int,
    workers: int,
    progress: Callable[[int], None] | None = None,
    statistics: Sequence[Statistic] | None = None,
) -> Emulator:
    """Simulate a design over ``box``; fit the emulator of ``statistics`` (default
    `statistics_for(methods)`)."""
    design = make_design(base, box, points, methods, environments, seed)
    stats = simulate(pf, design.trials, workers=workers, progress=progress)
    statistics = list(statistics) if statistics is not None else statistics_for(methods)
    y = design_statistics(design, stats, statistics)
    return fit_emulator(design.box, statistics, design.u, y, len(environments))


def local_box(box: Box, population: PopulationSpec, *, spread: float = 3.0) -> Box:
    """The part of ``box`` a population fills: each trait's mean ± ``spread`` SDs.

    At least `_LOCAL_MIN_WIDTH` of the box's width wide, so a narrow
    population still leaves the emulator room to see each trait's effect.
    """
    lo, hi = [], []
    for j, name in enumerate(box.names):
        d: TraitDistribution = getattr(population, name)
        width = box.hi[j] - box.lo[j]
        half = max(spread * d.sd, 0.5 * _LOCAL_MIN_WIDTH * width)
        a, b = max(d.mean - half, box.lo[j]), min(d.mean + half, box.hi[j])
        if b - a < _LOCAL_MIN_WIDTH * width:  # against an edge: keep the width inside
            if a == box.lo[j]:
                b = a + _LOCAL_MIN_WIDTH * width
            else:
                a = b - _LOCAL_MIN_WIDTH * width
        lo.append(a)
        hi.append(b)
    return Box(box.names, np.array(lo), np.array(hi))


def design_points(d: int) -> int:
    """The default number of design points for ``d`` fitted traits: 6 per emulator coefficient."""
    return 6 * n_features(d)


# --------------------------------------------------------------------------- Table I


@dataclass(frozen=True)
class TableRow:
    """A published Table I row: per statistic (mean, SD) over ``participants`` participant means."""

    method: str
    participants: int
    values: dict[str, tuple[float, float]]


@dataclass(frozen=True)
class TableFit:
    """The population fitted to a Table I row and the row its emulated cohort gives."""

    population: PopulationSpec
    predicted: dict[str, tuple[float, float]]
    sd_factor: float
    cost: float
    #: the moment fit behind it
    moments: MomentFit


@dataclass(frozen=True)
class MomentFit:
    """A population fitted to moments: its means and SDs, and the moments it gives."""

    population: PopulationSpec
    #: per matched statistic: (mean, SD) over the emulated cohort's participants
    predicted: list[tuple[float, float]]
    #: per fitted trait: its SD over the base population's
    sd_factors: FloatArray
    cost: float
    #: the emulator's statistics (indices) the moments are of, in ``predicted``'s order
    columns: list[int] = field(default_factory=list)


def fit_moments(
    emulator: Emulator,
    base: PopulationSpec,
    columns: Sequence[int],
    target_mean: FloatArray,
    target_sd: FloatArray,
    participants: int,
    *,
    trials_per_participant: float,
    seed: int,
    one_sd_factor: bool = False,
    fit_sd: bool = True,
) -> MomentFit:
    """Population means (and SD factors) of the emulator's traits that give these moments.

    The moments are, per statistic in ``columns``, the mean and the SD over
    ``participants`` participants of each participant's mean over
    ``trials_per_participant`` trials. A cohort of virtual participants
    (common random numbers, so the fit is smooth) is drawn from the candidate
    population, its statistics emulated, and its moments compared; each
    residual is divided by its standard error (``sd / sqrt(n)`` for a mean,
    ``sd / sqrt(2 (n - 1))`` for an SD, floored by the emulator's noise at
    that many trials). ``one_sd_factor`` fits one factor on all SDs (a Table
    I row has too few moments for one per trait); ``fit_sd`` False keeps the
    base population's SDs and fits the means alone.

    The means are fitted to the statistics' means and the SD factor to their
    SDs, in turn (`_ALTERNATIONS` rounds), not all to all at once: a
    statistic's SD over participants has causes the factor does not scale
    (trial noise, the traits not fitted, a population's SDs in other
    proportions than the base's), and in a joint fit a mismatch there moves
    the means to make up for it. The means are then fitted again weighted by
    their correlation (two-step efficient method of moments, Hansen 1982):
    the statistics of one
    participant go together (a long path is a long trial), and weighing each
    alone counts their shared information several times and the information
    in their differences too little. The correlation is the virtual cohort's
    at the first step's fit, its noise correlated as the emulator's residuals
    are (`Emulator.corr`), shrunk `_CORR_SHRINK` toward none; the residuals of
    the means are whitened with its Cholesky factor.
    """
    box = emulator.box
    names = box.names
    d = len(names)
    cols = list(columns)
    n = max(int(participants), 2)
    shrink = math.sqrt(emulator.trials_per_point / max(trials_per_participant, 1.0))
    resid_sd = emulator.scale[cols] * shrink
    floor = resid_sd / math.sqrt(n)
    target_mean = np.asarray(target_mean, dtype=float)
    target_sd = np.asarray(target_sd, dtype=float)
    se_mean = np.maximum(target_sd / math.sqrt(n), floor)
    se_sd = np.maximum(target_sd / math.sqrt(2.0 * (n - 1)), floor)
    dists = [getattr(base, nm) for nm in names]
    base_sd = np.array([dd.sd for dd in dists])
    rng = np.random.default_rng([seed, 7])
    z = rng.standard_normal((_VIRTUAL, d))
    noise = rng.standard_normal((_VIRTUAL, len(cols)))
    if emulator.corr is not None:
        noise = noise @ np.linalg.cholesky(emulator.corr[np.ix_(cols, cols)]).T
    k_f = 1 if one_sd_factor else d
    #: whitens the standardised residuals of the means (the identity in the first step)
    whiten = np.eye(len(cols))

    def cohort(params: FloatArray) -> FloatArray:
        mu = box.from_unit(params[:d])
        sds = np.broadcast_to(np.exp(params[d:]), (d,)) * base_sd
        # Drawn as the dry-run draws a population (truncated to each trait's bounds), so the
        # fitted mean is the population file's mean; then kept in the emulator's box.
        theta = np.column_stack(
            [truncated_draws(dists[j], mu[j], sds[j], z[:, j]) for j in range(d)]
        )
        u = np.clip(box.to_unit(theta), 0.0, 1.0)
        return np.asarray(emulator.predict(u)[:, cols] + resid_sd * noise, dtype=float)

    def moments(params: FloatArray) -> tuple[FloatArray, FloatArray]:
        pred = cohort(params)
        return pred.mean(axis=0), pred.std(axis=0, ddof=1)

    def mean_residuals(u: FloatArray, logf: FloatArray) -> FloatArray:
        m, _ = moments(np.concatenate([u, logf]))
        return np.concatenate([whiten @ ((m - target_mean) / se_mean), (u - 0.5) / _PRIOR_WIDTH])

    def sd_residuals(logf: FloatArray, u: FloatArray) -> FloatArray:
        _, s = moments(np.concatenate([u, logf]))
        return np.concatenate([(s - target_sd) / se_sd, logf / _SD_PRIOR_LOG])

    def fit_means(logf: FloatArray, starts: Sequence[FloatArray]) -> FloatArray:
        best = None
        for u0 in starts:
            res = least_squares(
                mean_residuals, u0, args=(logf,), bounds=(0.0, 1.0), method="trf", diff_step=1e-3
            )
            if best is None or res.cost < best.cost:
                best = res
        assert best is not None
        return np.asarray(best.x, dtype=float)

    def fit_sds(u: FloatArray, logf: FloatArray) -> FloatArray:
        bounds = (np.full(k_f, math.log(0.05)), np.full(k_f, math.log(4.0)))
        res = least_squares(
            sd_residuals, logf, args=(u,), bounds=bounds, method="trf", diff_step=1e-3
        )
        return np.asarray(res.x, dtype=float)

    centre = np.full(d, 0.5)
    logf = np.zeros(k_f)
    rounds = _ALTERNATIONS if fit_sd else 0
    u = fit_means(logf, [centre, *qmc.LatinHypercube(d, seed=seed).random(4)])
    for _ in range(rounds):
        logf = fit_sds(u, logf)
        u = fit_means(logf, [u])
    if len(cols) > 1:
        corr = shrunk_correlation(cohort(np.concatenate([u, logf])), _CORR_SHRINK)
        whiten = np.linalg.inv(np.linalg.cholesky(corr))
        u = fit_means(logf, [u, centre])
        for _ in range(rounds):
            logf = fit_sds(u, logf)
            u = fit_means(logf, [u])
    x = np.concatenate([u, logf])
    cost = 0.5 * float(np.sum(mean_residuals(u, logf) ** 2) + np.sum(sd_residuals(logf, u) ** 2))

    m, s = moments(x)
    factors = np.broadcast_to(np.exp(logf), (d,)).copy()
    mu = box.from_unit(u)
    changes = {
        nm: fitted_distribution(nm, getattr(base, nm), float(mu[j]), float(factors[j] * base_sd[j]))
        for j, nm in enumerate(names)
    }
    predicted = [(float(m[i]), float(s[i])) for i in range(len(cols))]
    return MomentFit(replace(base, **changes), predicted, factors, cost, cols)


def fit_pilot_population(
    emulator: Emulator,
    base: PopulationSpec,
    observed: FloatArray,
    counts: FloatArray,
    *,
    seed: int,
    fit_sd: bool = True,
) -> MomentFit:
    """The population whose cohort's moments match the pilot's: each statistic's mean and SD.

    ``observed`` (participants, K) are the participants' means, ``counts``
    the trials behind them. Pooling the participants is what identifies the
    traits a single participant's few trials cannot (their fits are reported
    beside, `fit_participant`).
    """
    cols, means, sds = [], [], []
    for k in range(observed.shape[1]):
        v = observed[:, k][np.isfinite(observed[:, k])]
        if len(v) >= 2:
            cols.append(k)
            means.append(float(v.mean()))
            sds.append(float(v.std(ddof=1)))
    if not cols:
        raise CalibrationError("no statistic has values from two participants")
    trials = float(np.nanmedian(np.where(counts > 0, counts, np.nan)))
    target_mean, target_sd = np.array(means), np.array(sds)
    return fit_moments(
        emulator,
        base,
        cols,
        target_mean,
        target_sd,
        observed.shape[0],
        trials_per_participant=trials,
        seed=seed,
        one_sd_factor=True,
        fit_sd=fit_sd,
    )


def fit_table_one(
    emulator: Emulator,
    base: PopulationSpec,
    row: TableRow,
    *,
    trials_per_participant: int,
    seed: int,
) -> TableFit:
    """Population means of the emulator's traits and one SD factor that reproduce ``row``."""
    index = {str(s): k for k, s in enumerate(emulator.statistics)}
    names = [n for n in TABLE1_STATISTICS if n in row.values]
    missing = [f"{row.method}.{n}" for n in names if f"{row.method}.{n}" not in index]
    if missing:
        raise CalibrationError(f"the emulator has no {', '.join(missing)}")
    cols = [index[f"{row.method}.{n}"] for n in names]
    target_mean = np.array([row.values[n][0] for n in names])
    target_sd = np.array([row.values[n][1] for n in names])
    fit = fit_moments(
        emulator,
        base,
        cols,
        target_mean,
        target_sd,
        row.participants,
        trials_per_participant=trials_per_participant,
        seed=seed,
        one_sd_factor=True,
    )
    predicted = {n: fit.predicted[i] for i, n in enumerate(names)}
    return TableFit(fit.population, predicted, float(fit.sd_factors[0]), fit.cost, fit)


def participant_means(
    rows: Sequence[Mapping[str, Any]], statistics: Sequence[Statistic]
) -> tuple[list[str], FloatArray, FloatArray]:
    """(participants, means (P, K), trial counts (P, K)) from per-trial statistic rows.

    Each row has ``participant``, ``method`` and the statistics' names. A
    paired statistic (``minus``) is the difference of the participant's two
    means; its count is the smaller of theirs.
    """
    participants = sorted({str(r["participant"]) for r in rows})
    pos = {p: i for i, p in enumerate(participants)}
    plain = sorted(
        {(s.method, s.name) for s in statistics}
        | {(s.minus, s.name) for s in statistics if s.minus is not None}
    )
    col = {key: j for j, key in enumerate(plain)}
    sums = np.zeros((len(participants), len(plain)))
    counts = np.zeros_like(sums)
    for r in rows:
        i = pos[str(r["participant"])]
        for (method, name), j in col.items():
            if r["method"] == method:
                v = float(r[name])
                if math.isfinite(v):
                    sums[i, j] += v
                    counts[i, j] += 1
    with np.errstate(invalid="ignore", divide="ignore"):
        means = np.where(counts > 0, sums / np.where(counts > 0, counts, 1), np.nan)
    out_means = np.full((len(participants), len(statistics)), np.nan)
    out_counts = np.zeros((len(participants), len(statistics)))
    for k, s in enumerate(statistics):
        j = col[(s.method, s.name)]
        if s.minus is None:
            out_means[:, k], out_counts[:, k] = means[:, j], counts[:, j]
        else:
            m = col[(s.minus, s.name)]
            out_means[:, k] = means[:, j] - means[:, m]
            out_counts[:, k] = np.minimum(counts[:, j], counts[:, m])
    return participants, out_means, out_counts

"""Power of the study's tests against the number of participants, by two routes, and its report.

The study's analysis (`analysis.report`) reduces each metric of Table I to
one mean per participant x method (failed trials left out), then runs a
one-way repeated-measures ANOVA over the methods with the Greenhouse-Geisser
correction (the decision is the corrected p) and Holm-corrected paired
t-tests between every pair of methods. The power of each of those tests is
the probability that its p falls below alpha. Two routes estimate it for
each participant count n:

(a) **From a sweep** (`sweep_power`): replicate cohorts of a ``study sweep``
    over ``design.participants`` (`read_sweep` reads its manifest.json with
    `analysis.sweep.read_manifest`, the one reader of the layout).
    Every complete cohort's database is analysed as ``study analyze`` would
    (`analyse_cohort`: `analysis.stats.rm_anova` and `analysis.stats.pairwise`,
    which are pingouin); the power at n is the share of complete cohorts of n
    participants whose test reached alpha, with a Clopper-Pearson interval.
    The effects are those of the simulated population; nothing is assumed.

(b) **From a fitted model** (`fit_power_model`, then `simulate_power`): a
    linear mixed model of each metric's per-trial values in a (pilot)
    database, then a parametric bootstrap of whole studies of n participants
    x methods x the protocol's trials per method, analysed as the study
    would be, with the statistics vectorised across simulated studies
    (`rm_anova_batch`, `pairwise_batch`, `holm`; equal to pingouin's to
    1e-9, tests/analysis/test_power.py). Thousands of studies a second on one
    core.

The model of route (b), per metric, for trial t of participant p under
method j::

    y_pjt = mu_j + u_p + v_pj + e_pjt,
    u_p ~ N(0, sd_participant^2), v_pj ~ N(0, sd_participant_method^2), e_pjt ~ N(0, sd_residual^2)

fitted by REML with statsmodels MixedLM (groups = participants, a random
intercept, a variance component over the indicator columns of the methods
within each participant, the method means ``mu_j`` as fixed effects). Why
the participant x method component: the study's unit is the cell mean
``ybar_pj = mu_j + u_p + v_pj + ebar_pj`` with ``var(ebar_pj) =
sd_residual^2 / k`` for k trials per method. The participant's own level
``u_p`` cancels from every within-participant comparison; what the tests
divide the method differences by is the within-person spread of the cell
means, ``sd_participant_method^2 + sd_residual^2 / k`` per cell. Without
``v_pj`` a model would put that spread at ``sd_residual^2 / k`` alone: it
would claim that people differ in their overall level but never in how
they take to one method rather than another, so that more trials per
method shrink the error without bound. Real participants differ in that,
more trials do not average it away, and leaving it out overstates the power
(the more, the more trials per method). Fitting it needs cells with two or
more trials, which a study has (k = sets x environments).

The fitted model is compound symmetric (equal variances and covariances of
a participant's method means), so sphericity holds in the simulated studies
and the GG correction costs little there; the report gives the pilot's own
GG epsilon and Mauchly p beside the model, and warns when Mauchly's test
rejects sphericity (a dry-run's cosine distance does: under DC the executed
command is the user's, so that method's cells hardly vary), because then
route (b) is optimistic for that metric and route (a) is the one to trust.
The simulated trial values are normal; durations are skewed in practice.
Failed trials: each simulated cell keeps a binomial number of its
k trials with the method's success rate in the pilot (the study leaves
failures out of the metrics); a study with an empty cell has no ANOVA, as
in the study's analysis, and counts as not reaching alpha.

Effect sizes: by default the method means fitted to the database; with
``effect_scale`` s (`PowerModel.with_effect_scale`) their deviations from the
grand mean are multiplied by s (s = 0.5 halves every difference between
methods). The report says which.

Example::

    from analysis.power import fit_power_model, simulate_power, write_power_report
    model = fit_power_model("sqlite:///pilot.db")
    result = simulate_power(model, range(4, 41, 4), trials_per_method=12, simulations=2000)
    result.curves.query("test == 'anova_gg'")
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import time
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import pandas as pd
import sqlalchemy as sa
from scipy import special

from analysis.errors import InvalidOptionError, NoDataError
from analysis.load import load_study
from analysis.metrics import METRIC_LABELS, METRIC_LONG_NAMES, METRIC_UNITS, METRICS, trial_metrics
from analysis.report import SLOW_FRACTION, check_schema_version, method_levels
from analysis.sweep import MANIFEST_NAME, SweepCohort, SweepManifest, read_manifest, settings_label

#: the omnibus test of the study (the decision): the GG-corrected rm-ANOVA
ANOVA_GG = "anova_gg"
#: the same F-test without correction (what `pingouin.power_rm_anova` computes)
ANOVA_UNCORRECTED = "anova_uncorrected"
#: studies simulated per block of route (b): the progress bar's step; memory
#: is block x max participants x methods floats (about 0.3 MB at 40 x 4)
BLOCK_STUDIES = 250
#: the confidence level of the binomial intervals
CONFIDENCE = 0.95
#: the grid key of the participant count in a sweep
PARTICIPANTS_KEY = "design.participants"
#: columns of `PowerResult.curves`
CURVE_COLUMNS: tuple[str, ...] = (
    "route",
    "group",
    "metric",
    "test",
    "n",
    "studies",
    "reached",
    "power",
    "ci_low",
    "ci_high",
    "mc_se",
)

Progress = Callable[[int], None]


def contrast_name(a: str, b: str) -> str:
    """The test name of the pairwise contrast of methods ``a`` and ``b``: ``'DC-NG'``."""
    return f"{a}-{b}"


# ------------------------------------------------------------------ vectorised statistics
#
# pingouin (through `analysis.stats`) analyses one study in about 10 ms; route
# (b) analyses hundreds of thousands, so the same statistics are computed here
# on arrays of studies at once. Every formula is pingouin 0.7's: the F-test
# of `pingouin.rm_anova`, its GG epsilon (`_gg_epsilon` of the covariance of
# orthonormal contrasts) and corrected p (degrees of freedom floored at 1),
# `scipy.stats.ttest_rel`'s paired t as `pingouin.pairwise_tests` calls it,
# and `pingouin.multicomp(method="holm")`. tests/analysis/test_power.py checks
# them against pingouin and `analysis.stats` to 1e-9.


@dataclass(frozen=True)
class RmAnovaBatch:
    """One-way repeated-measures ANOVA of many studies: arrays of shape (studies,)."""

    F: np.ndarray
    df1: float
    df2: float
    p_unc: np.ndarray
    eps_gg: np.ndarray
    p_gg: np.ndarray


@dataclass(frozen=True)
class PairwiseBatch:
    """Paired t-tests of every pair of levels in many studies: arrays (studies, pairs)."""

    pairs: tuple[tuple[int, int], ...]
    T: np.ndarray
    dof: np.ndarray
    p_unc: np.ndarray
    p_holm: np.ndarray


@functools.cache
def orthonormal_contrasts(m: int) -> np.ndarray:
    """An (m, m - 1) matrix of orthonormal contrasts (columns orthogonal to the ones vector).

    GG epsilon does not depend on which orthonormal basis is taken; this one
    is the QR factor of the centring matrix.
    """
    centring = np.eye(m) - 1.0 / m
    q, _ = np.linalg.qr(centring)
    return q[:, : m - 1]


def rm_anova_batch(y: np.ndarray) -> RmAnovaBatch:
    """Return the one-way rm-ANOVA of each study in ``y`` (studies, subjects, levels).

    A study with a non-finite value has NaN statistics (the study's analysis
    runs no ANOVA with a missing cell).
    """
    y = np.asarray(y, dtype=float)
    _, n, m = y.shape
    with np.errstate(invalid="ignore", divide="ignore"):
        grand = y.mean(axis=(1, 2))
        subject_means = y.mean(axis=2)
        level_means = y.mean(axis=1)
        ss_levels = n * ((level_means - grand[:, None]) ** 2).sum(axis=1)
        resid = y - subject_means[:, :, None] - level_means[:, None, :] + grand[:, None, None]
        ss_error = np.einsum("snm,snm->s", resid, resid)
        df1 = float(m - 1)
        df2 = float((m - 1) * (n - 1))
        f_value = (ss_levels / df1) / (ss_error / df2)
        p_unc = special.fdtrc(df1, df2, f_value)
        if m > 2:
            z = (y - level_means[:, None, :]) @ orthonormal_contrasts(m)
            cov = np.einsum("snd,sne->sde", z, z) / (n - 1)
            trace = np.einsum("sdd->s", cov)
            trace_sq = np.einsum("sde,sde->s", cov, cov)  # tr(M @ M) of a symmetric M
            eps = np.minimum(trace**2 / ((m - 1) * trace_sq), 1.0)
        else:  # one degree of freedom: epsilon is 1
            eps = np.where(np.isfinite(f_value), 1.0, np.nan)
        p_gg = special.fdtrc(np.maximum(df1 * eps, 1.0), np.maximum(df2 * eps, 1.0), f_value)
    return RmAnovaBatch(F=f_value, df1=df1, df2=df2, p_unc=p_unc, eps_gg=eps, p_gg=p_gg)


def holm(p: np.ndarray) -> np.ndarray:
    """Return Holm-adjusted p-values along the last axis; NaN is not a test (pingouin's rule)."""
    p = np.asarray(p, dtype=float)
    order = np.argsort(p, axis=-1, kind="stable")  # NaN sorts last
    ranked = np.take_along_axis(p, order, axis=-1)
    tests = np.isfinite(p).sum(axis=-1, keepdims=True)
    factor = tests - np.arange(p.shape[-1])
    with np.errstate(invalid="ignore"):
        adjusted = np.minimum(np.maximum.accumulate(ranked * factor, axis=-1), 1.0)
    out = np.empty_like(adjusted)
    np.put_along_axis(out, order, adjusted, axis=-1)
    return out


def pairwise_batch(y: np.ndarray) -> PairwiseBatch:
    """Return paired t-tests of every pair of levels of each study in ``y``, Holm within a study.

    Pairs follow the order of the levels (0-1, 0-2, ..., 1-2, ...); T is
    level A minus level B. Each pair uses the subjects with both values, as
    the study's analysis does (``nan_policy="pairwise"``); a pair with
    fewer than two has NaN statistics and is not counted by Holm.
    """
    y = np.asarray(y, dtype=float)
    studies, _, m = y.shape
    pairs = tuple(itertools.combinations(range(m), 2))
    t_values = np.empty((studies, len(pairs)))
    dof = np.empty((studies, len(pairs)))
    complete = bool(np.isfinite(y).all())
    with np.errstate(invalid="ignore", divide="ignore"):
        for i, (a, b) in enumerate(pairs):
            d = y[:, :, a] - y[:, :, b]
            if complete:
                count = np.full(studies, float(d.shape[1]))
                mean = d.mean(axis=1)
                centred = d - mean[:, None]
            else:
                valid = np.isfinite(d)
                count = valid.sum(axis=1).astype(float)
                mean = np.where(valid, d, 0.0).sum(axis=1) / count
                centred = np.where(valid, d - mean[:, None], 0.0)
            var = np.einsum("sn,sn->s", centred, centred) / (count - 1.0)
            t = mean / np.sqrt(var / count)
            t[count < 2] = np.nan
            t_values[:, i] = t
            dof[:, i] = count - 1.0
        p_unc = 2.0 * special.stdtr(dof, -np.abs(t_values))
    return PairwiseBatch(pairs=pairs, T=t_values, dof=dof, p_unc=p_unc, p_holm=holm(p_unc))


# ------------------------------------------------------------------ the protocol's design


@dataclass(frozen=True)
class StudyDesign:
    """What the protocol fixes for the power analysis and the analysis plan.

    Built from a validated protocol by the command (`study.cli.power_cmd`),
    which may read protocols; `analysis` may not.
    """

    methods: tuple[str, ...]
    environments: tuple[str, ...]
    sets: int
    #: the participant count the protocol plans
    participants: int
    #: participant counts that balance the schedule are multiples of this
    balanced_unit: int
    practice_trials_per_method: int = 0
    labels: Mapping[str, str] = field(default_factory=dict)
    trial_timeout_s: float = float("nan")
    control_rate_hz: float = float("nan")
    #: where the design came from, e.g. "ngsc_2020 1.2.0 (hash 1a2b3c4d5e6f), protocols/..."
    source: str = ""

    @property
    def trials_per_method(self) -> int:
        """Analysed trials of one participant under one method (sets x environments)."""
        return self.sets * len(self.environments)

    @property
    def trials_per_participant(self) -> int:
        """Analysed trials of one participant (sets x methods x environments)."""
        return self.sets * len(self.methods) * len(self.environments)


# ------------------------------------------------------------------ route (b): the model


@dataclass(frozen=True)
class MetricModel:
    """The fitted mixed model of one metric (units of the metric; see the module docstring)."""

    metric: str
    methods: tuple[str, ...]
    #: mu_j, the method means used in the simulation (after any effect scale)
    method_means: np.ndarray
    #: the method means as fitted, and their covariance (REML, from statsmodels)
    fitted_means: np.ndarray
    fitted_means_cov: np.ndarray
    sd_participant: float
    sd_participant_method: float
    sd_residual: float
    #: share of completed trials that succeeded, per method (failed trials leave the metrics)
    success_rate: np.ndarray
    n_participants: int
    n_trials: int
    #: the pilot's own rm-ANOVA on its cell means (NaN when it cannot run)
    pilot_eps_gg: float = float("nan")
    pilot_mauchly_p: float = float("nan")
    pilot_p_gg: float = float("nan")
    note: str = ""

    def cell_sd(self, trials_per_method: int) -> float:
        """The SD of one cell mean: sqrt(sd_u^2 + sd_v^2 + sd_e^2 / k)."""
        return math.sqrt(
            self.sd_participant**2
            + self.sd_participant_method**2
            + self.sd_residual**2 / trials_per_method
        )

    def within_sd(self, trials_per_method: int) -> float:
        """The SD of a cell mean around its participant's level: sqrt(sd_v^2 + sd_e^2 / k)."""
        return math.sqrt(self.sd_participant_method**2 + self.sd_residual**2 / trials_per_method)

    def difference_se(self) -> float:
        """The standard error of the difference of two fitted method means, mean over pairs."""
        cov = self.fitted_means_cov
        pairs = itertools.combinations(range(len(self.methods)), 2)
        return float(np.mean([math.sqrt(max(cov[i, i] + cov[j, j] - 2 * cov[i, j], 0.0))
                              for i, j in pairs]))  # fmt: skip

    def cohens_f(self, trials_per_method: int) -> float:
        """Cohen's f of the method effect on the cell means (G*Power's within-subjects f)."""
        spread = float(np.sqrt(np.mean((self.method_means - self.method_means.mean()) ** 2)))
        return spread / self.cell_sd(trials_per_method)

    def pingouin_effect(self, trials_per_method: int) -> tuple[float, float]:
        """(eta_squared, corr) of `pingouin.power_rm_anova` for this model (compound symmetry).

        pingouin's noncentrality ``f^2 n m / (1 - corr)``, with ``f^2 =
        eta^2 / (1 - eta^2)`` and ``corr`` the correlation of two cell means
        of a participant, equals ``n sum_j (mu_j - mu)^2 / (sd_v^2 +
        sd_e^2 / k)``, the noncentrality of this model's F-test.
        """
        f_sq = self.cohens_f(trials_per_method) ** 2
        corr = self.sd_participant**2 / self.cell_sd(trials_per_method) ** 2
        return f_sq / (1.0 + f_sq), corr


@dataclass(frozen=True)
class PowerModel:
    """The fitted models of the metrics, and where their effects came from."""

    metrics: Mapping[str, MetricModel]
    methods: tuple[str, ...]
    source: str
    n_participants: int
    n_trials: int
    effect_scale: float = 1.0

    @property
    def effect_source(self) -> str:
        """One sentence on where the assumed method effects came from."""
        base = (
            f"The method means fitted (REML) to the per-trial metrics of {self.source} "
            f"({self.n_participants} participants, {self.n_trials} analysed trials)"
        )
        if self.effect_scale == 1.0:
            return base + ", unscaled."
        return (
            base + ", with every method's deviation from the grand mean multiplied by"
            f" {self.effect_scale:g} (--effect-scale)."
        )

    def with_effect_scale(self, scale: float) -> PowerModel:
        """This model with the fitted method effects scaled by ``scale`` (>= 0)."""
        if not np.isfinite(scale) or scale < 0:
            raise InvalidOptionError(f"effect scale must be a number >= 0, got {scale}")
        metrics = {}
        for name, mm in self.metrics.items():
            grand = mm.fitted_means.mean()
            means = grand + scale * (mm.fitted_means - grand)
            metrics[name] = dataclasses.replace(mm, method_means=means)
        return dataclasses.replace(self, metrics=metrics, effect_scale=float(scale))


def _used_trials(db_url: str | sa.Engine) -> tuple[pd.DataFrame, list[str], list[str], str]:
    """The trials the study's analysis uses (completed, not practice, succeeded), levels, subjects.

    As ``study analyze`` does by default: failed trials (timeouts) are left
    out of the four metrics, slow trials kept, nobody excluded.
    """
    check_schema_version(db_url)
    study = load_study(db_url)
    metrics = trial_metrics(study.trials, study.samples, study.environments)
    if metrics.empty:
        raise NoDataError(f"no completed, non-practice trials in {study.source}")
    metrics = metrics.assign(used=metrics["success"].astype(bool))
    levels = method_levels(metrics["method"])
    subjects = sorted(study.participants["code"].astype(str))
    return metrics, levels, subjects, study.source


def fit_power_model(
    db_url: str | sa.Engine,
    *,
    methods: Sequence[str] | None = None,
    metrics: Sequence[str] = METRICS,
) -> PowerModel:
    """Return the mixed models of ``metrics`` fitted to the trials of ``db_url`` (module docstring).

    ``methods`` (default: those in the database, in the study's order) must
    each have completed trials; `NoDataError` says which has none.
    """
    from analysis.stats import participant_means, rm_anova

    trials, levels, subjects, source = _used_trials(db_url)
    expected = list(methods) if methods is not None else levels
    completed = set(trials["method"].astype(str))
    missing = [m for m in expected if m not in completed]
    if missing:
        raise NoDataError(
            f"{source} has no completed trial of method(s) {', '.join(missing)}"
            f" (methods with completed trials: {', '.join(levels) or 'none'}); the model needs"
            " every method"
        )
    used = trials[trials["used"] & trials["method"].isin(expected)]
    success = (
        trials[trials["method"].isin(expected)]
        .groupby("method")["success"]
        .mean()
        .reindex(expected)
        .to_numpy(dtype=float)
    )
    models: dict[str, MetricModel] = {}
    for metric in metrics:
        frame = used[["participant", "method", metric]].rename(columns={metric: "y"})
        frame = frame[np.isfinite(frame["y"].astype(float))]
        lacking = [m for m in expected if m not in set(frame["method"])]
        if lacking:
            raise NoDataError(
                f"{source}: {metric} has no value from a successful trial of method(s)"
                f" {', '.join(lacking)}; the model needs every method"
            )
        if frame["participant"].nunique() < 2:
            raise NoDataError(
                f"{source}: {metric} has values from {frame['participant'].nunique()}"
                " participant(s); the model needs at least two"
            )
        per_cell = frame.groupby(["participant", "method"]).size()
        if (per_cell < 2).all():
            raise NoDataError(
                f"{source}: every participant x method cell of {metric} has one trial, so the"
                " participant x method variance cannot be told from the trial-to-trial"
                " variance; the model needs cells with two or more trials"
            )
        model = _fit_metric(frame, metric, expected, source)
        present = set(used["participant"].astype(str))
        cells = participant_means(
            used, metric, levels=expected, subjects=[s for s in subjects if s in present]
        )
        eps = mauchly_p = p_gg = float("nan")
        if cells[metric].notna().all() and len(expected) > 1:
            row = rm_anova(cells, metric).iloc[0]
            if row["status"] == "ok":
                eps, mauchly_p, p_gg = (float(row[c]) for c in ("eps_gg", "mauchly_p", "p_gg"))
        models[metric] = dataclasses.replace(
            model,
            success_rate=success,
            pilot_eps_gg=eps,
            pilot_mauchly_p=mauchly_p,
            pilot_p_gg=p_gg,
        )
    return PowerModel(
        metrics=models,
        methods=tuple(expected),
        source=source,
        n_participants=int(used["participant"].nunique()),
        n_trials=len(used),
    )


def _fit_metric(frame: pd.DataFrame, metric: str, levels: list[str], source: str) -> MetricModel:
    """REML fit of ``y ~ 0 + method + (1 | participant) + (1 | participant:method)``.

    statsmodels MixedLM with the design matrices given as arrays: the
    formula interface builds the variance component's per-participant
    matrices with patsy, which takes longer than the fit itself (2 s of 3 s
    for 200 participants x 48 trials).
    """
    from statsmodels.regression.mixed_linear_model import MixedLM, VCSpec

    data = frame.sort_values("participant", kind="stable")
    groups = data["participant"].astype(str).to_numpy()
    codes = pd.Categorical(data["method"].astype(str), categories=levels).codes
    indicators = np.eye(len(levels))[codes]  # the fixed effects are the method means mu_j
    labels, starts = np.unique(groups, return_index=True)
    bounds = [*np.sort(starts).tolist(), len(groups)]
    blocks = [indicators[a:b] for a, b in itertools.pairwise(bounds)]
    vc = VCSpec(["participant x method"], [[list(levels)] * len(blocks)], [blocks])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            model = MixedLM(
                data["y"].to_numpy(dtype=float),
                indicators,
                groups=groups,
                exog_re=np.ones((len(groups), 1)),
                exog_vc=vc,
            )
            # the variance component's blocks are in sorted participant order, as statsmodels'
            if [str(g) for g in model.group_labels] != [str(g) for g in labels]:
                raise ValueError("participants out of order")  # pragma: no cover - internal
            fit = model.fit(reml=True, method=["lbfgs", "bfgs", "powell"])
        except (np.linalg.LinAlgError, ValueError) as e:
            raise NoDataError(
                f"{source}: the mixed model of {metric} could not be fitted: {e}"
            ) from None
    means = np.asarray(fit.fe_params, dtype=float)
    cov = np.asarray(fit.cov_params(), dtype=float)[: len(levels), : len(levels)]
    var_u = float(np.asarray(fit.cov_re)[0, 0])
    var_v = float(np.asarray(fit.vcomp)[0])
    var_e = float(fit.scale)
    if not all(np.isfinite([var_u, var_v, var_e, *means])):
        raise NoDataError(f"{source}: the mixed model of {metric} gave no finite estimates")
    notes = sorted({str(w.message).splitlines()[0] for w in caught})
    if not fit.converged:
        notes.append("the REML fit did not converge")
    return MetricModel(
        metric=metric,
        methods=tuple(levels),
        method_means=means,
        fitted_means=means,
        fitted_means_cov=cov,
        sd_participant=math.sqrt(max(var_u, 0.0)),
        sd_participant_method=math.sqrt(max(var_v, 0.0)),
        sd_residual=math.sqrt(max(var_e, 0.0)),
        success_rate=np.ones(len(levels)),
        n_participants=len(labels),
        n_trials=len(data),
        note="; ".join(notes),
    )


# ------------------------------------------------------------------ route (b): the bootstrap


@dataclass(frozen=True)
class PowerResult:
    """Power curves (`CURVE_COLUMNS`, one row per route x group x metric x test x n) and cost."""

    curves: pd.DataFrame
    studies: int
    seconds: float
    notes: tuple[str, ...] = ()

    @property
    def studies_per_second(self) -> float:
        return self.studies / self.seconds if self.seconds > 0 else float("nan")


def power_tests(methods: Sequence[str]) -> list[str]:
    """The tests of one metric: the GG-corrected and uncorrected ANOVA, then every pair."""
    pairs = [contrast_name(a, b) for a, b in itertools.combinations(methods, 2)]
    return [ANOVA_GG, ANOVA_UNCORRECTED, *pairs]


def binomial_interval(
    reached: np.ndarray | Sequence[int], studies: np.ndarray | Sequence[int]
) -> tuple[np.ndarray, np.ndarray]:
    """The Clopper-Pearson interval (`CONFIDENCE`) of a share, statsmodels' ``method="beta"``."""
    from statsmodels.stats.proportion import proportion_confint

    low, high = proportion_confint(
        np.asarray(reached), np.asarray(studies), alpha=1 - CONFIDENCE, method="beta"
    )
    return np.asarray(low, dtype=float), np.asarray(high, dtype=float)


def _curve_rows(
    route: str, group: str, metric: str, test: str, n: int, studies: int, reached: int
) -> dict[str, object]:
    power = reached / studies if studies else float("nan")
    low, high = binomial_interval([reached], [studies]) if studies else ([np.nan], [np.nan])
    return {
        "route": route,
        "group": group,
        "metric": metric,
        "test": test,
        "n": int(n),
        "studies": int(studies),
        "reached": int(reached),
        "power": power,
        "ci_low": float(low[0]),
        "ci_high": float(high[0]),
        "mc_se": math.sqrt(power * (1 - power) / studies) if studies else float("nan"),
    }


def parse_participants(text: str) -> list[int]:
    """Participant counts from ``'START:STOP:STEP'`` (STOP included) or ``'4,8,16'``."""
    text = text.strip()
    try:
        if ":" in text:
            parts = [int(p) for p in text.split(":")]
            if len(parts) not in (2, 3):
                raise ValueError
            start, stop = parts[0], parts[1]
            step = parts[2] if len(parts) == 3 else 1
            if step < 1 or stop < start:
                raise ValueError
            counts = list(range(start, stop + 1, step))
        else:
            counts = sorted({int(p) for p in text.split(",") if p.strip()})
    except ValueError:
        raise InvalidOptionError(
            f"participants must be START:STOP:STEP (e.g. 4:40:4, STOP included, STEP >= 1)"
            f" or a list (e.g. 4,8,16), got {text!r}"
        ) from None
    if not counts:
        raise InvalidOptionError(f"participants {text!r} gives no participant count")
    if counts[0] < 2:
        raise InvalidOptionError(
            f"participants {text!r} includes {counts[0]}: a repeated-measures ANOVA needs at"
            " least 2 participants"
        )
    if counts[-1] > 999:
        raise InvalidOptionError(
            f"participants {text!r} goes to {counts[-1]}; a protocol holds at most 999"
        )
    return counts


def simulate_power(
    model: PowerModel,
    participants: Iterable[int],
    *,
    trials_per_method: int,
    alpha: float = 0.05,
    simulations: int = 2000,
    seed: int = 0,
    progress: Progress | None = None,
) -> PowerResult:
    """Return route (b)'s power curves: ``simulations`` studies per participant count and metric.

    Each simulated study draws n participants from ``model`` (module
    docstring), each with ``trials_per_method`` trials under every method of
    which a binomial number with the method's success rate is analysed; the
    cell means are drawn from their exact distribution (the mean of k normal
    trial residuals is normal with variance sd_e^2 / k, so drawing the k
    trials one by one would give the same studies at k times the cost).
    Each study is analysed as the study would be: GG-corrected rm-ANOVA and
    Holm-corrected paired t-tests on the cell means. The same draws serve
    every n (a study of n participants is the first n of n_max), which makes
    the curves smooth; each point's Monte Carlo error is that of its own
    ``simulations`` studies. ``progress`` is called with the number of
    studies analysed since its last call. Reproducible for a given ``seed``.
    """
    counts = sorted(set(int(n) for n in participants))
    _check_common(alpha, simulations, counts)
    if trials_per_method < 1:
        raise InvalidOptionError(f"trials per method must be >= 1, got {trials_per_method}")
    levels = list(model.methods)
    names = power_tests(levels)
    n_max = counts[-1]
    k = int(trials_per_method)
    rows: list[dict[str, object]] = []
    start = time.perf_counter()
    studies = 0
    streams = np.random.SeedSequence(seed).spawn(len(model.metrics))
    for stream, (metric, mm) in zip(streams, model.metrics.items(), strict=True):
        rng = np.random.default_rng(stream)
        reached = {n: np.zeros(len(names), dtype=np.int64) for n in counts}
        done = 0
        while done < simulations:
            block = min(BLOCK_STUDIES, simulations - done)
            y = _draw_cell_means(rng, mm, block, n_max, k)
            for n in counts:
                reached[n] += _reached(y[:, :n, :], alpha)
                if progress is not None:
                    progress(block)
            done += block
            studies += block * len(counts)
        for n in counts:
            for test, hits in zip(names, reached[n], strict=True):
                rows.append(_curve_rows("b", "", metric, test, n, simulations, int(hits)))
    seconds = time.perf_counter() - start
    curves = pd.DataFrame(rows, columns=list(CURVE_COLUMNS))
    return PowerResult(curves=curves, studies=studies, seconds=seconds)


def _check_common(alpha: float, simulations: int, counts: Sequence[int]) -> None:
    if not (0.0 < alpha < 1.0):
        raise InvalidOptionError(f"alpha must be in (0, 1), got {alpha}")
    if simulations < 1:
        raise InvalidOptionError(f"simulations must be >= 1, got {simulations}")
    if not counts or counts[0] < 2:
        raise InvalidOptionError(
            f"participant counts must be >= 2 (a repeated-measures ANOVA needs two), got {counts}"
        )


def _draw_cell_means(
    rng: np.random.Generator, mm: MetricModel, studies: int, n: int, k: int
) -> np.ndarray:
    """Cell means (studies, n, methods) of the model; NaN for a cell whose trials all failed."""
    m = len(mm.methods)
    u = rng.standard_normal((studies, n, 1)) * mm.sd_participant
    v = rng.standard_normal((studies, n, m)) * mm.sd_participant_method
    rate = np.clip(mm.success_rate, 0.0, 1.0)
    if np.all(rate >= 1.0):
        kept = np.full((studies, n, m), float(k))
    else:
        # Binomial(k, rate_j) by inverse CDF of uniforms: numpy's binomial sampler is the
        # slowest step of the simulation otherwise (half its time)
        from scipy.stats import binom

        uniform = rng.random((studies, n, m))
        kept = np.empty((studies, n, m))
        for j in range(m):
            cdf = binom.cdf(np.arange(k + 1), k, rate[j])
            cdf[-1] = np.inf
            kept[..., j] = np.searchsorted(cdf, uniform[..., j], side="left")
    with np.errstate(divide="ignore", invalid="ignore"):
        e = rng.standard_normal((studies, n, m)) * (mm.sd_residual / np.sqrt(kept))
    y: np.ndarray = mm.method_means[None, None, :] + u + v + e
    empty = kept == 0
    if empty.any():
        y[empty] = np.nan
    return y


def _reached(y: np.ndarray, alpha: float) -> np.ndarray:
    """How many studies of ``y`` reach alpha in each test of `power_tests` (NaN p: not reached)."""
    anova = rm_anova_batch(y)
    pairs = pairwise_batch(y)
    with np.errstate(invalid="ignore"):
        return np.concatenate(
            [
                [(anova.p_gg < alpha).sum(), (anova.p_unc < alpha).sum()],
                (pairs.p_holm < alpha).sum(axis=0),
            ]
        ).astype(np.int64)


def effect_uncertainty(
    model: PowerModel,
    participants: Iterable[int],
    *,
    trials_per_method: int,
    alpha: float = 0.05,
    draws: int = 100,
    simulations: int = 1000,
    seed: int = 0,
) -> pd.DataFrame:
    """Return how much route (b)'s power moves with the fitted method means' estimation error.

    The fitted method means of each metric are drawn ``draws`` times from
    their estimated sampling distribution (normal, covariance from the REML
    fit) and the power is computed for each draw from the same simulated
    noise (common random numbers, so the spread is the effects', not the
    Monte Carlo error's). The variance components are held at their
    estimates. Columns: ``metric``, ``test``, ``n``, ``power_mean``,
    ``power_sd``, ``power_q10``, ``power_q90``.
    """
    counts = sorted(set(int(n) for n in participants))
    _check_common(alpha, simulations, counts)
    levels = list(model.methods)
    names = power_tests(levels)
    rows = []
    for i, (metric, mm) in enumerate(model.metrics.items()):
        rng = np.random.default_rng([seed, i])
        zero = dataclasses.replace(mm, method_means=np.zeros(len(levels)))
        noise = _draw_cell_means(rng, zero, simulations, counts[-1], trials_per_method)
        chol = np.linalg.cholesky(mm.fitted_means_cov + 1e-12 * np.eye(len(levels)))
        hits = np.zeros((draws, len(counts), len(names)))
        for d in range(draws):
            fitted = mm.fitted_means + chol @ rng.standard_normal(len(levels))
            means = fitted.mean() + model.effect_scale * (fitted - fitted.mean())
            y = noise + means[None, None, :]
            for j, n in enumerate(counts):
                hits[d, j] = _reached(y[:, :n, :], alpha) / simulations
        for j, n in enumerate(counts):
            for t, test in enumerate(names):
                values = hits[:, j, t]
                rows.append(
                    {
                        "metric": metric,
                        "test": test,
                        "n": n,
                        "power_mean": float(values.mean()),
                        "power_sd": float(values.std(ddof=1)) if draws > 1 else float("nan"),
                        "power_q10": float(np.quantile(values, 0.1)),
                        "power_q90": float(np.quantile(values, 0.9)),
                    }
                )
    return pd.DataFrame(rows)


# ------------------------------------------------------------------ route (a): a sweep


@dataclass(frozen=True)
class Sweep:
    """A sweep over ``design.participants`` (`read_sweep`): its manifest and each cell's curve.

    The manifest is `analysis.sweep.read_manifest`'s, checked there; the
    cohorts are its `analysis.sweep.SweepCohort`\\ s. A cell's curve (its
    ``group``) is the label of its settings other than the participant
    count: cells that differ in them are separate curves.
    """

    manifest: SweepManifest
    #: cell id -> the cell's settings other than the participant count ("" when there are none)
    group_of: Mapping[str, str]

    @property
    def directory(self) -> Path:
        return self.manifest.sweep_dir

    @property
    def name(self) -> str:
        return self.manifest.name

    @property
    def base_protocol(self) -> str:
        return self.manifest.base_protocol

    @property
    def fixed(self) -> Mapping[str, Any]:
        return self.manifest.fixed

    @property
    def cohorts(self) -> tuple[SweepCohort, ...]:
        return self.manifest.cohorts

    @property
    def participant_counts(self) -> list[int]:
        return sorted({c.participants for c in self.cohorts})

    @property
    def groups(self) -> list[str]:
        """The settings other than the participant count, one label per combination."""
        return sorted({self.group_of[c.cell] for c in self.cohorts})


def read_sweep(directory: str | Path) -> Sweep:
    """Return the sweep in ``directory``; a one-line error if it is not one for route (a).

    The manifest is read and checked by `analysis.sweep.read_manifest`
    (`ManifestError` if it is missing or malformed); its grid must vary
    ``design.participants`` (`InvalidOptionError` if not: a well-formed
    sweep of something else). Cells that differ in other grid settings form
    separate groups (separate curves).
    """
    manifest = read_manifest(directory)
    if PARTICIPANTS_KEY not in manifest.grid:
        where = (
            f"it fixes {PARTICIPANTS_KEY} at {manifest.fixed[PARTICIPANTS_KEY]}"
            if PARTICIPANTS_KEY in manifest.fixed
            else f"its grid has no {PARTICIPANTS_KEY}"
        )
        raise InvalidOptionError(
            f"{manifest.sweep_dir / MANIFEST_NAME}: {where}; a power curve needs a sweep whose"
            f" grid varies {PARTICIPANTS_KEY} (e.g. [4, 8, 12, 16])"
        )
    others = sorted(k for k in manifest.grid if k != PARTICIPANTS_KEY)
    groups = {
        cell.id: settings_label({k: cell.settings[k] for k in others}) for cell in manifest.cells
    }
    return Sweep(manifest=manifest, group_of=groups)


#: how `analyse_cohort` computes the tests: "study" calls `analysis.stats` (pingouin), as
#: ``study analyze`` does; "vectorised" uses `rm_anova_batch` / `pairwise_batch`, equal to it to
#: 1e-9 and about ten times cheaper per cohort (for many cohorts, e.g. the routes' comparison)
COHORT_STATISTICS: tuple[str, ...] = ("study", "vectorised")


def analyse_cohort(
    db_url: str | sa.Engine,
    *,
    alpha: float = 0.05,
    metrics: Sequence[str] = METRICS,
    statistics: str = "study",
) -> pd.DataFrame:
    """Return the p of every test of one cohort, analysed as ``study analyze`` does by default.

    Completed, non-practice trials; failed ones left out; one mean per
    participant x method (every participant of the database, so an empty
    cell shows); the GG-corrected rm-ANOVA and the Holm-corrected pairwise
    t-tests (`analysis.stats.rm_anova` and `analysis.stats.pairwise`, or
    their vectorised forms: `COHORT_STATISTICS`). With an empty cell the
    study runs no rm-ANOVA (``status`` ``refused``, p NaN): it does not
    reach alpha. Columns: ``metric``, ``test``, ``p``, ``reached``, ``status``.
    """
    from analysis.stats import pairwise, participant_means, rm_anova

    if statistics not in COHORT_STATISTICS:
        raise InvalidOptionError(
            f"statistics must be one of {COHORT_STATISTICS}, got {statistics!r}"
        )
    trials, levels, subjects, _ = _used_trials(db_url)
    used = trials[trials["used"]]
    pairs = list(itertools.combinations(levels, 2))
    rows: list[dict[str, object]] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pingouin's notices; the statuses say what matters
        for metric in metrics:
            cells = participant_means(used, metric, levels=levels, subjects=subjects)
            complete = bool(cells[metric].notna().all())
            status = "ok" if complete else "refused"
            p_gg = p_unc = float("nan")
            if statistics == "vectorised":
                wide = cells.pivot(index="participant", columns="method", values=metric)
                y = wide.reindex(index=subjects, columns=levels).to_numpy(dtype=float)[None]
                if complete:
                    anova = rm_anova_batch(y)
                    p_gg, p_unc = float(anova.p_gg[0]), float(anova.p_unc[0])
                    status = "ok" if np.isfinite(p_unc) else "undefined"
                p_holm = pairwise_batch(y).p_holm[0].tolist()
            else:
                if complete:
                    row = rm_anova(cells, metric).iloc[0]
                    status = str(row["status"])
                    p_unc = float(row["p"])
                    # pingouin gives no corrected p for two methods, where epsilon is 1
                    p_gg = float(row["p_gg"]) if len(levels) > 2 else p_unc
                post = pairwise(cells, metric, levels=levels).set_index(["A", "B"])
                p_holm = [float(post.loc[pair, "p_holm"]) for pair in pairs]
            rows.append(_p_row(metric, ANOVA_GG, p_gg, alpha, status))
            rows.append(_p_row(metric, ANOVA_UNCORRECTED, p_unc, alpha, status))
            for (a, b), p in zip(pairs, p_holm, strict=True):
                rows.append(_p_row(metric, contrast_name(a, b), p, alpha, "ok"))
    return pd.DataFrame(rows, columns=["metric", "test", "p", "reached", "status"])


def _p_row(metric: str, test: str, p: float, alpha: float, status: str) -> dict[str, object]:
    return {"metric": metric, "test": test, "p": p, "reached": bool(p < alpha), "status": status}


@dataclass(frozen=True)
class SweepPower(PowerResult):
    """Route (a)'s curves, plus every cohort's outcome (``cell``, ``replicate``, ``n``, ...)."""

    outcomes: pd.DataFrame = field(default_factory=pd.DataFrame)
    skipped: int = 0


def sweep_power(
    sweep: Sweep,
    *,
    alpha: float = 0.05,
    metrics: Sequence[str] = METRICS,
    statistics: str = "study",
    progress: Progress | None = None,
) -> SweepPower:
    """Return route (a)'s power curves: per group and participant count, the share reaching alpha.

    Only complete cohorts (manifest ``complete``: every scheduled trial
    completed) whose database exists count; the others are skipped and
    counted in ``skipped`` and the notes. (`analysis.sweep.sweep_report`
    also opens each database to check its trials against the manifest; this
    route takes the manifest's word.) ``statistics``: see `analyse_cohort`.
    ``progress`` is called with 1 per cohort looked at.
    """
    _check_common(alpha, 1, sweep.participant_counts or [2])
    start = time.perf_counter()
    outcomes = []
    skipped = 0
    notes = []
    for cohort in sweep.cohorts:
        if not cohort.complete or cohort.db_missing:
            skipped += 1
            if cohort.complete:
                notes.append(
                    f"{cohort.cell} {cohort.tag}: marked complete, but its database {cohort.db}"
                    " does not exist"
                )
        else:
            res = analyse_cohort(cohort.db_url, alpha=alpha, metrics=metrics, statistics=statistics)
            outcomes.append(
                res.assign(
                    cell=cohort.cell,
                    replicate=cohort.replicate,
                    n=cohort.participants,
                    group=sweep.group_of[cohort.cell],
                )
            )
        if progress is not None:
            progress(1)
    if not outcomes:
        raise NoDataError(
            f"no complete cohort in {sweep.directory} ({skipped} cohort(s) listed, none"
            " complete with its database): run or resume the sweep first"
        )
    table = pd.concat(outcomes, ignore_index=True)
    if skipped:
        notes.insert(0, f"{skipped} cohort(s) not complete (or without a database): not counted")
    refused = table[(table["test"] == ANOVA_GG) & (table["status"] != "ok")]
    if len(refused):
        notes.append(
            f"{len(refused)} cohort x metric ANOVA(s) not run (an empty participant x method"
            " cell, or undefined): counted as not reaching alpha"
        )
    rows = []
    grouped = table.groupby(["group", "metric", "test", "n"], sort=False)["reached"]
    for (group, metric, test, n), hits in grouped:
        rows.append(_curve_rows("a", group, metric, test, n, len(hits), int(hits.sum())))
    curves = pd.DataFrame(rows, columns=list(CURVE_COLUMNS))
    order = {m: i for i, m in enumerate(metrics)}
    curves = curves.sort_values(
        ["group", "metric", "n"], key=lambda s: s.map(order) if s.name == "metric" else s,
        kind="stable",
    ).reset_index(drop=True)  # fmt: skip
    return SweepPower(
        curves=curves,
        studies=len(outcomes),
        seconds=time.perf_counter() - start,
        notes=tuple(notes),
        outcomes=table,
        skipped=skipped,
    )


# ------------------------------------------------------------------ the report


def smallest_n(curves: pd.DataFrame, target: float) -> pd.DataFrame:
    """Per route, group, metric and test: the smallest n from which power stays >= ``target``.

    "Stays": at that n and at every larger n of the grid, so one noisy point
    does not decide. NaN when the grid's largest n falls short. Columns:
    ``route``, ``group``, ``metric``, ``test``, ``n_target``, ``power_at``,
    ``max_n``, ``power_max_n``.
    """
    rows = []
    for key, part in curves.groupby(["route", "group", "metric", "test"], sort=False):
        part = part.sort_values("n")
        ok = (part["power"] >= target).to_numpy()
        stays = np.flip(np.logical_and.accumulate(np.flip(ok)))
        n_target = float(part["n"].to_numpy()[stays][0]) if stays.any() else float("nan")
        at = part.loc[part["n"] == n_target, "power"]
        rows.append(
            {
                **dict(zip(["route", "group", "metric", "test"], key, strict=True)),
                "n_target": n_target,
                "power_at": float(at.iloc[0]) if len(at) else float("nan"),
                "max_n": int(part["n"].max()),
                "power_max_n": float(part["power"].iloc[-1]),
            }
        )
    return pd.DataFrame(rows)


def choose_sample_size(
    curves: pd.DataFrame, design: StudyDesign, target: float
) -> tuple[int | None, str]:
    """The smallest balanced n of the grid at which every metric's GG-corrected ANOVA has power.

    ``curves`` of one route and group. Returns (n or None, why in one sentence).
    """
    anova = curves[curves["test"] == ANOVA_GG]
    table = smallest_n(anova, target)
    if table["n_target"].isna().any():
        short = table[table["n_target"].isna()]
        which = ", ".join(
            f"{METRIC_LABELS.get(r['metric'], r['metric'])} ({r['power_max_n']:.2f} at"
            f" n = {r['max_n']})"
            for _, r in short.iterrows()
        )
        return None, (
            f"no participant count of the grid gives every metric's GG-corrected ANOVA a power"
            f" of {target:.2f}: {which} fall(s) short"
        )
    need = int(table["n_target"].max())
    unit = max(1, design.balanced_unit)
    grid = sorted(int(n) for n in anova["n"].unique())
    for n in grid:
        if n >= need and n % unit == 0:
            return n, (
                f"the smallest participant count of the grid that is a multiple of {unit} (so the"
                f" schedule balances) and at or above {need}, the count from which every"
                f" metric's GG-corrected ANOVA keeps a power of at least {target:.2f}"
            )
    return None, (
        f"every metric's ANOVA reaches {target:.2f} from n = {need}, but no count of the grid"
        f" from there on is a multiple of {unit}, which the schedule needs: extend the grid"
    )


def _power_cell(row: pd.Series) -> str:
    return f"{row['power']:.2f} [{row['ci_low']:.2f}, {row['ci_high']:.2f}]"


def _test_label(test: str) -> str:
    if test == ANOVA_GG:
        return "ANOVA (GG)"
    if test == ANOVA_UNCORRECTED:
        return "ANOVA (uncorr.)"
    return test.replace("-", " vs ")


def _route_label(route: str, group: str) -> str:
    name = "sweep (a)" if route == "a" else "model (b)"
    return f"{name}: {group}" if isinstance(group, str) and group else name


def write_power_figure(
    curves: pd.DataFrame, path: Path, *, target: float, metrics: Sequence[str] = METRICS
) -> Path:
    """Draw the power curves per metric (one panel each) into ``path`` (PNG) and return it.

    Route (b) as lines, route (a) as points with their Clopper-Pearson
    intervals; the GG-corrected ANOVA in black, the contrasts in colour.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    shown = [m for m in metrics if m in set(curves["metric"])]
    cols = 2 if len(shown) > 1 else 1
    rows_n = math.ceil(len(shown) / cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(6.2 * cols, 3.8 * rows_n + 0.9), squeeze=False)
    tests = [t for t in dict.fromkeys(curves["test"]) if t != ANOVA_UNCORRECTED]
    palette = plt.get_cmap("tab10")
    colours = {t: ("black" if t == ANOVA_GG else palette(i % 10)) for i, t in enumerate(tests)}
    routes = list(dict.fromkeys(zip(curves["route"], curves["group"], strict=True)))
    markers = dict(zip([r for r in routes if r[0] == "a"], "osD^v<>p" * 4, strict=False))
    counts = sorted(int(n) for n in curves["n"].unique())
    # fixed ticks: matplotlib's automatic tick layout is most of the drawing time
    step = max(1, math.ceil(len(counts) / 10))
    for ax, metric in zip(axes.flat, shown, strict=False):
        part = curves[curves["metric"] == metric]
        for route, group in routes:
            sub = part[(part["route"] == route) & (part["group"] == group)]
            for test in tests:
                line = sub[sub["test"] == test].sort_values("n")
                if line.empty:
                    continue
                width = 2.2 if test == ANOVA_GG else 1.2
                if route == "b":
                    ax.plot(line["n"], line["power"], color=colours[test], lw=width)
                    continue
                n_values = line["n"].to_numpy(dtype=float)
                ax.vlines(n_values, line["ci_low"], line["ci_high"], color=colours[test], lw=0.8)
                ax.plot(n_values, line["power"], color=colours[test], lw=width * 0.5, ls=":",
                        marker=markers[(route, group)], ms=4)  # fmt: skip
        ax.axhline(target, color="grey", ls="--", lw=0.8)
        ax.set_ylim(-0.02, 1.02)
        ax.set_yticks(np.linspace(0.0, 1.0, 6))
        ax.set_xticks(counts[::step])
        ax.set_xlabel("participants")
        ax.set_ylabel("power")
        ax.set_title(f"{METRIC_LABELS.get(metric, metric)} ({METRIC_UNITS.get(metric, '')})")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(shown) :]:
        ax.set_visible(False)
    handles = [Line2D([], [], color=colours[t], lw=2.2 if t == ANOVA_GG else 1.2) for t in tests]
    labels = [_test_label(t) for t in tests]
    for route, group in routes:
        if route == "b":
            handles.append(Line2D([], [], color="grey", lw=1.2))
        else:
            handles.append(Line2D([], [], color="grey", ls=":", marker=markers[(route, group)]))
        labels.append(_route_label(route, group) + (" (95 % CI)" if route == "a" else ""))
    fig.legend(handles, labels, loc="lower center", ncol=min(5, len(labels)), fontsize=8,
               frameon=False)  # fmt: skip
    legend_rows = math.ceil(len(labels) / 5)
    fig.subplots_adjust(left=0.07, right=0.98, top=0.95, hspace=0.35, wspace=0.18,
                        bottom=(0.45 + 0.2 * legend_rows) / fig.get_figheight() + 0.06)  # fmt: skip
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


@dataclass(frozen=True)
class ReportInputs:
    """Everything `write_power_report` writes about (either result may be None, not both)."""

    design: StudyDesign
    alpha: float
    target: float
    model_result: PowerResult | None = None
    model: PowerModel | None = None
    sweep_result: SweepPower | None = None
    sweep: Sweep | None = None
    simulations: int = 0
    seed: int = 0
    #: the command that made the report, for the reader to run it again
    command: str = ""


def write_power_report(out_dir: str | Path, inputs: ReportInputs) -> list[Path]:
    """Write power.md, power.png and power.csv into ``out_dir`` and return their paths."""
    if inputs.model_result is None and inputs.sweep_result is None:
        raise InvalidOptionError("a power report needs route (a), route (b) or both")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    frames = [r.curves for r in (inputs.sweep_result, inputs.model_result) if r is not None]
    curves = pd.concat(frames, ignore_index=True)
    csv_path = out / "power.csv"
    curves.to_csv(csv_path, index=False)
    png_path = write_power_figure(curves, out / "power.png", target=inputs.target)
    md_path = out / "power.md"
    md_path.write_text(_report_text(inputs, curves), encoding="utf-8")
    return [md_path, png_path, csv_path]


def _fmt(x: float, digits: int = 2) -> str:
    return "" if not np.isfinite(x) else f"{x:.{digits}f}"


def _report_text(inp: ReportInputs, curves: pd.DataFrame) -> str:
    d = inp.design
    lines = ["# Power analysis", ""]
    routes = []
    if inp.sweep_result is not None and inp.sweep is not None:
        routes.append(
            f"(a) {inp.sweep_result.studies} complete replicate cohorts of the sweep"
            f" `{inp.sweep.directory}` ({inp.sweep.name}), each analysed as `study analyze` does"
        )
    if inp.model_result is not None and inp.model is not None:
        routes.append(
            f"(b) {inp.simulations} simulated studies per participant count and metric from a"
            f" mixed model fitted to `{inp.model.source}` (seed {inp.seed})"
        )
    lines += [
        "Power: the probability that a test of the study's analysis reaches alpha"
        f" (p < {inp.alpha:g}), against the number of participants, by "
        + " and ".join(routes)
        + ".",
        "",
        f"Design (from {d.source or 'the protocol'}): methods {', '.join(d.methods)};"
        f" {d.sets} set(s) x {len(d.environments)} environments = {d.trials_per_method} analysed"
        f" trials per participant and method. Target power {inp.target:g}.",
        "",
    ]
    if inp.command:
        lines += ["Made with:", "", "```", inp.command, "```", ""]
    lines += ["Files: [power.csv](power.csv) (every point, with its 95 % Clopper-Pearson"
              " interval and Monte Carlo SE), [power.png](power.png).", ""]  # fmt: skip
    if inp.model is not None and inp.model_result is not None:
        lines += _model_section(inp.model, inp.model_result, d)
    if inp.sweep_result is not None and inp.sweep is not None:
        lines += _sweep_section(inp.sweep, inp.sweep_result)
    lines += ["## Power curves", "", "![power curves](power.png)", ""]
    lines += [
        "Each cell: power [95 % Clopper-Pearson interval]. ANOVA (GG): the Greenhouse-Geisser"
        " corrected repeated-measures ANOVA over the methods, the study's omnibus test;"
        " A vs B: the Holm-corrected paired t-test of the pair (two-sided). The uncorrected"
        " ANOVA is in power.csv.",
        "",
    ]
    for metric in dict.fromkeys(curves["metric"]):
        lines += _metric_table(curves[curves["metric"] == metric], metric)
    lines += _smallest_section(curves, inp.target)
    lines += _preregistration(inp, curves)
    return "\n".join(lines)


def _model_section(model: PowerModel, result: PowerResult, d: StudyDesign) -> list[str]:
    k = d.trials_per_method
    lines = [
        "## Route (b): the fitted model",
        "",
        "Per metric, a linear mixed model of the per-trial values (statsmodels MixedLM, REML):"
        " method means as fixed effects, a random intercept per participant (SD u), a"
        " participant x method variance component (SD v) and the trial residual (SD e)."
        " The tests see a participant's method means scatter by sqrt(v^2 + e^2/k) around the"
        " method effects; u cancels. Simulated studies draw participants from this model with"
        f" k = {k} trials per method, keep each trial with its method's success rate in the"
        " pilot, and are analysed like the study (cell means, GG-corrected rm-ANOVA, Holm"
        " pairwise t-tests).",
        "",
        f"Effect sizes: {model.effect_source}",
        "",
    ]
    rows = []
    for metric, mm in model.metrics.items():
        eta, corr = mm.pingouin_effect(k)
        rows.append(
            {
                "metric": f"{METRIC_LABELS.get(metric, metric)} ({METRIC_UNITS.get(metric, '')})",
                **{
                    f"mean {m}": _fmt(float(v), 2)
                    for m, v in zip(mm.methods, mm.method_means, strict=True)
                },
                "SD u": _fmt(mm.sd_participant, 2),
                "SD v": _fmt(mm.sd_participant_method, 2),
                "SD e": _fmt(mm.sd_residual, 2),
                "SE of a difference": _fmt(mm.difference_se(), 2),
                "Cohen's f": _fmt(mm.cohens_f(k), 3),
                "eta2 (pingouin)": _fmt(eta, 3),
                "corr": _fmt(corr, 2),
                "pilot GG eps": _fmt(mm.pilot_eps_gg, 3),
                "pilot Mauchly p": _fmt(mm.pilot_mauchly_p, 3),
            }
        )
    lines += [cast(str, pd.DataFrame(rows).to_markdown(index=False, disable_numparse=True)), ""]
    lines += [
        "SE of a difference: the standard error (REML) of the difference of two fitted method"
        " means, averaged over the pairs: how far the pilot's effects may be from the"
        " population's; power at effects one SE smaller can be much lower"
        " (`analysis.power.effect_uncertainty` gives the spread)."
        " Cohen's f and eta2/corr are the effect in the form of G*Power and"
        " `pingouin.power_rm_anova` (cell means, k trials per method). The model is compound"
        " symmetric, so sphericity holds in the simulated studies; the pilot's GG epsilon"
        " (1 = spherical) and Mauchly p show whether its data agree. An epsilon well below 1"
        " means the study's GG-corrected test will have less power than shown here.",
        "",
    ]
    notes = [f"{m}: statsmodels warned: {mm.note}" for m, mm in model.metrics.items() if mm.note]
    if notes:
        lines += [*(f"- {n}" for n in notes), ""]
    rejected = [
        f"{METRIC_LABELS.get(m, m)} (epsilon {mm.pilot_eps_gg:.2f}, p = {mm.pilot_mauchly_p:.3f})"
        for m, mm in model.metrics.items()
        if mm.pilot_mauchly_p < 0.05
    ]
    if rejected:
        lines += [
            "> **Warning:** the pilot's Mauchly test rejects sphericity (p < 0.05) for "
            + ", ".join(rejected)
            + ": their method means do not vary alike (e.g. one method with much less spread"
            " than the others), which the model assumes, so route (b)'s power of their"
            " GG-corrected ANOVA and pairwise tests is optimistic. A sweep (route a) assumes"
            " nothing of the kind.",
            "",
        ]
    lines += [
        f"Cost: {result.studies} simulated studies analysed in {result.seconds:.2f} s"
        f" ({result.studies_per_second:,.0f} studies per second, one process).",
        "",
    ]
    return lines


def _sweep_section(sweep: Sweep, result: SweepPower) -> list[str]:
    counts = sweep.participant_counts
    lines = [
        "## Route (a): the sweep",
        "",
        f"Sweep `{sweep.directory}` ({sweep.name}), base protocol `{sweep.base_protocol}`;"
        f" participant counts {', '.join(map(str, counts))}"
        + (f"; other settings of the grid: {'; '.join(sweep.groups)}" if any(sweep.groups) else "")
        + f". {result.studies} complete cohorts analysed ({result.skipped} skipped) in"
        f" {result.seconds:.1f} s. Effect sizes: those of the simulated participants of the"
        " sweep's protocol (nothing is assumed); power at n is the share of its complete"
        " cohorts of n participants whose test reached alpha.",
        "",
    ]
    lines += [f"- {n}" for n in result.notes]
    if result.notes:
        lines.append("")
    return lines


def _metric_table(part: pd.DataFrame, metric: str) -> list[str]:
    name = f"{METRIC_LABELS.get(metric, metric)} ({METRIC_UNITS.get(metric, '')})"
    tests = [t for t in dict.fromkeys(part["test"]) if t != ANOVA_UNCORRECTED]
    routes = list(dict.fromkeys(zip(part["route"], part["group"], strict=True)))
    rows = []
    for n in sorted(part["n"].unique()):
        for route, group in routes:
            sub = part[(part["n"] == n) & (part["route"] == route) & (part["group"] == group)]
            if sub.empty:
                continue
            row: dict[str, str] = {"n": str(int(n))}
            if len(routes) > 1:
                row["route"] = _route_label(route, group)
            row["studies"] = str(int(sub["studies"].iloc[0]))
            by_test = sub.set_index("test")
            for test in tests:
                row[_test_label(test)] = _power_cell(by_test.loc[test]) if test in by_test.index \
                    else ""  # fmt: skip
            rows.append(row)
    return [
        f"### {name}",
        "",
        cast(str, pd.DataFrame(rows).to_markdown(index=False, disable_numparse=True)),
        "",
    ]


def _smallest_section(curves: pd.DataFrame, target: float) -> list[str]:
    table = smallest_n(curves[curves["test"] != ANOVA_UNCORRECTED], target)
    rows = []
    for _, r in table.iterrows():
        rows.append(
            {
                "metric": METRIC_LABELS.get(r["metric"], r["metric"]),
                "route": _route_label(r["route"], r["group"]),
                "test": _test_label(r["test"]),
                f"smallest n with power >= {target:g}": str(int(r["n_target"]))
                if np.isfinite(r["n_target"])
                else f"not reached (power {r['power_max_n']:.2f} at n = {r['max_n']})",
            }
        )
    return [
        f"## Smallest n reaching power {target:g}",
        "",
        "The smallest participant count of the grid from which the power stays at or above"
        " the target for every larger count of the grid.",
        "",
        cast(str, pd.DataFrame(rows).to_markdown(index=False, disable_numparse=True)),
        "",
    ]


def _preregistration(inp: ReportInputs, curves: pd.DataFrame) -> list[str]:
    d = inp.design
    if inp.model_result is not None:
        basis, route, group = "route (b), the fitted model", "b", ""
    else:
        assert inp.sweep_result is not None
        groups = sorted(set(inp.sweep_result.curves["group"]))
        basis, route, group = "route (a), the sweep", "a", groups[0]
    chosen_part = curves[(curves["route"] == route) & (curves["group"] == group)]
    n, why = choose_sample_size(chosen_part, d, inp.target)
    lines = ["## Preregistration", "", "### Sample size and its justification", ""]
    if n is None:
        lines += [
            f"Not determined: {why}. With these effect sizes the study cannot be preregistered"
            " at this power from this analysis; extend the participant grid (--participants),"
            " or justify a smaller target.",
            "",
        ]
        at = None
    else:
        lines += [f"**N = {n} participants**: {why} ({basis}).", ""]
        at = chosen_part[chosen_part["n"] == n]
    if inp.model is not None and route == "b":
        lines += [
            f"- Effect sizes assumed: {inp.model.effect_source} Per metric, the method means"
            " and SDs are in the table of route (b) above (Cohen's f there).",
        ]
    else:
        lines += [
            "- Effect sizes: not assumed; those of the simulated population of the sweep's"
            f" protocol (`{inp.sweep.base_protocol if inp.sweep else ''}`)"
            + (f", settings {group}" if group else "")
            + ".",
        ]
    lines += [
        f"- Alpha {inp.alpha:g} per test, two-sided; target power {inp.target:g}.",
        "- Corrections: Greenhouse-Geisser for the repeated-measures ANOVA (the decision is"
        f" the corrected p); Holm over the {math.comb(len(d.methods), 2)} pairwise contrasts"
        " within each metric. The four metrics are separate families: no correction across"
        " them (as `study analyze` reports them).",
    ]
    if at is not None and not at.empty:
        by = at.set_index(["metric", "test"])
        for metric in dict.fromkeys(at["metric"]):
            parts = [
                f"{_test_label(t)} {by.loc[(metric, t), 'power']:.2f}"
                for t in dict.fromkeys(at.loc[at["metric"] == metric, "test"])
                if t != ANOVA_UNCORRECTED
            ]
            lines.append(
                f"- Power at N = {n}, {METRIC_LABELS.get(metric, metric)}: " + ", ".join(parts)
            )
        low = at[(at["test"] != ANOVA_UNCORRECTED) & (at["test"] != ANOVA_GG)]
        low = low[low["power"] < inp.target]
        if len(low):
            lines.append(
                f"- {len(low)} pairwise contrast(s) stay below {inp.target:g} at N = {n}; a"
                " null result there is not evidence of no difference."
            )
    lines += ["", *_analysis_plan(d, inp.alpha, n)]
    return lines


#: one-line definitions of the metrics for the analysis plan (`analysis.metrics` has them in full)
_DEFINITIONS: dict[str, str] = {
    "duration_s": "from the first user input to the release of the object",
    "travel_cm": "length of the gripper's planar path over the trial",
    "proximity_cm": "smallest distance from the gripper centre to the obstacle's surface"
    " (negative inside it)",
    "cosine_e2": "1 - cos of the angle between the user's planar command and the executed"
    " one, averaged over the steps with input (a step with input and no motion counts 1),"
    " x 1e-2",
}


def _analysis_plan(d: StudyDesign, alpha: float, n: int | None) -> list[str]:
    from analysis.stats import MISSING_POLICIES

    labels = ", ".join(f"{m} (shown as \"{d.labels[m]}\")" if m in d.labels else m
                       for m in d.methods)  # fmt: skip
    practice = d.practice_trials_per_method * len(d.methods)
    participants = f"{n}" if n is not None else f"N (the protocol plans {d.participants})"
    metric_lines = [
        f"  - {METRIC_LABELS[m]} ({METRIC_UNITS[m]}): {METRIC_LONG_NAMES[m]}; {_DEFINITIONS[m]}"
        for m in METRICS
    ]
    return [
        "### Analysis plan (what `study analyze --db study.db --out report/` runs)",
        "",
        f"Written from the protocol {d.source}.",
        "",
        f"- Design: within subjects; {participants} participants (a multiple of"
        f" {d.balanced_unit}, so that the Williams squares balance the order of the methods and"
        f" of the environments); methods {labels}; environments {', '.join(d.environments)};"
        f" {d.sets} set(s), each running every environment under every method once:"
        f" {d.trials_per_participant} analysed trials per participant, {d.trials_per_method}"
        f" per method, after {practice} practice trial(s) that are not analysed. Trials time out"
        f" after {d.trial_timeout_s:g} s; the control loop runs at {d.control_rate_hz:g} Hz.",
        "- Trials analysed: completed, non-practice trials. Aborted attempts are re-run and"
        " not analysed. Failed trials (timeouts) are counted per method (success rate) and"
        " left out of the four metrics. Slow trials (the loop under"
        f" {SLOW_FRACTION:.0%} of its rate over some second) are kept and flagged.",
        "- Metrics (Table I), per trial:",
        *metric_lines,
        "- Unit of analysis: each participant's mean under each method; Table I gives the mean"
        " and SD of those means per method.",
        f"- Tests, per metric, at alpha {alpha:g}: one-way repeated-measures ANOVA over the"
        " methods (pingouin), Mauchly's test of sphericity and the Greenhouse-Geisser"
        " corrected p (the decision), generalized and partial eta squared; paired t-tests"
        f" of all {math.comb(len(d.methods), 2)} pairs of methods with Holm's correction within"
        " the metric, Hedges' g; the Friedman test as a check that does not assume normality.",
        "- Missing cells (a participant with no analysed trial under a method): the ANOVA and"
        " the Friedman test are not run; a linear mixed model (random intercept per"
        " participant, REML, Wald chi-squared of the method term) is reported instead"
        f" (`--missing {MISSING_POLICIES[0]}`); pairwise tests use the participants with both"
        " methods.",
        "- Also reported, not part of this power analysis: the safety measures (whether, how"
        " deep and how long the gripper entered the obstacle) with Cochran's Q, the Friedman"
        " test and the rm-ANOVA.",
        "",
    ]

"""The whole calibration: pilot statistics, emulator, fits, population, check, report.

`calibrate_pilot` fits a population to the completed trials of the people
in a study database; `calibrate_table_one` to a published Table I row. Both
then simulate a cohort from the fitted population and set its statistics
beside the ones fitted to (`Check`), which `write_outputs` writes with the
population file (``[simulation.population]``, what ``study dry-run
--population`` reads), a report and a figure.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from study.calibration.fit import (
    ASSIST_TRAITS,
    DC_TRAITS,
    DIRECT,
    TABLE1_STATISTICS,
    TABLE1_TRAITS,
    Box,
    Emulator,
    ParticipantFit,
    Statistic,
    TableRow,
    assistance_statistics,
    build_emulator,
    design_points,
    fit_participant,
    fit_pilot_population,
    fit_table_one,
    fitted_distribution,
    goal_methods,
    local_box,
    n_features,
    participant_means,
    shrunk_correlation,
    statistics_for,
    traits_for,
    truncated_draws,
)
from study.calibration.simulate import SimTrial, keeps_workers, simulate
from study.calibration.statistics import STATISTICS, pilot_trials, trial_statistics
from study.config.protocol import ProtocolFile
from study.errors import CalibrationError
from study.participants.traits import ParticipantTraits, PopulationSpec, TraitDistribution

#: the paper's Table I (`study analyze`'s table1.csv layout), installed with the protocols
PAPER_TABLE_ONE = Path(str(resources.files("study.protocols").joinpath("ngsc_2020_table1.csv")))
#: completed direct-control trials a participant needs to be fitted
MIN_DC_TRIALS = 8
#: participants a population's SDs need
MIN_PARTICIPANTS = 2
#: participants of each cohort of the refinement (`refine`), in antithetic pairs
_REFINE_PARTICIPANTS = 32
#: ... and of the assistance stage's (each plays every method)
_ASSIST_REFINE_PARTICIPANTS = 12
#: a trait's step in the refinement's finite differences, as a share of its range
_REFINE_STEP = 0.15
#: Gauss-Newton steps of the refinement: the first brings the cost to about the number of
#: statistics matched, its noise floor; in the recorded runs a second one was worse in 5 of 6
#: (benchmarks/RESULTS.md) and chased the cohorts' noise
_REFINE_STEPS = 1
#: ... and of the assistance stage's, the lowest cost kept: its cohorts are smaller, and the
#: second step was the lowest in 2 of the 5 recorded and development runs
#: (benchmarks/RESULTS.md); it costs one cohort
_ASSIST_REFINE_STEPS = 2
#: design rounds of the direct-control stage; the assistance stage's design seeds follow
#: them, also when the direct-control traits are kept from an earlier fit
_DC_ROUNDS = 2
#: the refinement's correlations between statistics are shrunk this share toward none
_REFINE_CORR_SHRINK = 0.3
#: bootstrap replicates behind the refinement's standard errors (`_bootstrap_se`)
_BOOTSTRAP = 400

Progress = Callable[[str, int], Callable[[int], None]]
"""``progress(what, total)`` returns the callback that advances a bar by n."""


def _no_progress(what: str, total: int) -> Callable[[int], None]:
    return lambda n: None


@dataclass
class Check:
    """Per statistic, the fitted-to values beside the calibrated simulation's (mean, SD)."""

    rows: list[dict[str, Any]]
    #: per-participant means of both sides, for the figure: (side, participant, stat, value)
    points: list[tuple[str, str, str, float]] = field(default_factory=list)

    def frame(self) -> pd.DataFrame:
        return pd.DataFrame(self.rows)


@dataclass
class Calibration:
    """What a calibration found and how well its population reproduces what it was fitted to."""

    source: str
    population: PopulationSpec
    fitted: tuple[str, ...]
    methods: list[str]
    #: the emulators of the last round of each stage
    emulators: list[Emulator]
    check: Check
    fits: list[ParticipantFit] = field(default_factory=list)
    left_out: list[str] = field(default_factory=list)
    #: a Table I fit: the row and its SD factor
    table_row: TableRow | None = None
    sd_factor: float | None = None
    design_trials: int = 0
    check_trials: int = 0
    #: the refinements of the means by simulated cohorts (`refine`), one per stage
    refinements: list[Refinement] = field(default_factory=list)
    #: where the traits without assistance were kept from (an earlier fit), if not fitted
    kept_from: str | None = None


def _target(observed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per statistic, the participants' mean of their means and its standard error."""
    n = np.sum(np.isfinite(observed), axis=0)
    with np.errstate(all="ignore"):
        mean = np.nanmean(observed, axis=0)
        se = np.nanstd(observed, axis=0, ddof=1) / np.sqrt(n)
    return np.where(n >= 2, mean, np.nan), np.where(n >= 2, se, np.nan)


def _per_trial_rows(pf: ProtocolFile, records: Sequence[Any]) -> list[dict[str, Any]]:
    rows = []
    workspace = pf.task_rules.workspace
    vmax = pf.protocol.joystick.max_speed_m_s
    for r in records:
        if r.environment not in pf.environments:
            raise CalibrationError(
                f"the pilot's environment {r.environment!r} is not in the protocol"
                f" {pf.protocol.name} {pf.protocol.version}; give the protocol the pilot ran"
                " with --protocol"
            )
        s = trial_statistics(r, pf.environments[r.environment], workspace, vmax)
        rows.append({"participant": r.participant, "method": r.method, **s})
    return rows


def _check_cohort(
    pf: ProtocolFile,
    population: PopulationSpec,
    methods: Sequence[str],
    environments: Sequence[str],
    participants: int,
    sets: int,
    seed: int,
) -> list[SimTrial]:
    rng = np.random.default_rng([seed, 11])
    people = population.sample_many(participants, rng)
    return _trials(people, methods, environments, sets, seed, 1000)


def _trials(
    people: Sequence[ParticipantTraits],
    methods: Sequence[str],
    environments: Sequence[str],
    sets: int,
    seed: int,
    first: int,
) -> list[SimTrial]:
    """Each person's trials of every method, environment and set; person p's trial seeds
    are (seed, first + p, method, environment, set)."""
    return [
        SimTrial(person, method, env, (seed, first + p, m, e, s))
        for p, person in enumerate(people)
        for m, method in enumerate(methods)
        for e, env in enumerate(environments)
        for s in range(sets)
    ]


def _cohort_rows(
    trials: Sequence[SimTrial], stats: Sequence[dict[str, float]]
) -> list[dict[str, Any]]:
    ids: dict[int, str] = {}
    rows = []
    for trial, s in zip(trials, stats, strict=True):
        code = ids.setdefault(id(trial.traits), f"C{len(ids) + 1:02d}")
        rows.append({"participant": code, "method": trial.method, **s})
    return rows


def _compare(
    statistics: Sequence[Statistic],
    pilot: tuple[list[str], np.ndarray],
    simulated: tuple[list[str], np.ndarray],
    emulators: Sequence[Emulator],
) -> Check:
    r2 = {str(st): float(e.r2[k]) for e in emulators for k, st in enumerate(e.statistics)}
    rows, points = [], []
    (pp, pm), (sp, sm) = pilot, simulated
    for k, stat in enumerate(statistics):
        a, b = pm[:, k], sm[:, k]
        a, b = a[np.isfinite(a)], b[np.isfinite(b)]
        row: dict[str, Any] = {
            "statistic": str(stat),
            "unit": STATISTICS[stat.name],
            "pilot_mean": float(a.mean()) if len(a) else math.nan,
            "pilot_sd": float(a.std(ddof=1)) if len(a) > 1 else math.nan,
            "pilot_n": len(a),
            "simulated_mean": float(b.mean()) if len(b) else math.nan,
            "simulated_sd": float(b.std(ddof=1)) if len(b) > 1 else math.nan,
            "simulated_n": len(b),
        }
        row["emulator_r2"] = r2.get(str(stat), math.nan)
        rows.append(row)
        points += [("pilot", p, str(stat), float(v)) for p, v in zip(pp, pm[:, k], strict=True)]
        points += [("simulated", p, str(stat), float(v)) for p, v in zip(sp, sm[:, k], strict=True)]
    return Check(rows, points)


@keeps_workers
def calibrate_pilot(
    url: str,
    pf: ProtocolFile,
    *,
    base: PopulationSpec | None = None,
    methods: Sequence[str] | None = None,
    points: int | None = None,
    check_participants: int = 16,
    seed: int = 0,
    workers: int = 1,
    progress: Progress = _no_progress,
    source: str | None = None,
    direct_control: PopulationSpec | None = None,
    direct_control_source: str | None = None,
) -> Calibration:
    """Fit a population to the pilot in ``url``; simulate trials with ``pf`` (module docstring).

    ``methods`` limits the methods used (e.g. ``["DC"]``); by default every
    method with completed trials. ``base`` is the population the unfitted
    traits come from (default: ``pf``'s). ``direct_control``, a population
    fitted earlier (e.g. to this pilot's direct control alone, named by
    ``direct_control_source``), gives the traits without assistance: they are
    kept, not fitted, and only the traits of assistance are (the
    direct-control stage is skipped; the assistance stage is the one a whole
    calibration runs, with the same seeds).
    """
    base = base if base is not None else pf.population
    records, _ = pilot_trials(url)
    if methods is not None:
        wanted = set(methods)
        records = [r for r in records if r.method in wanted]
    scheduled = list(pf.protocol.design.methods)
    if direct_control is not None and not goal_methods(
        sorted({r.method for r in records} & set(scheduled))
    ):
        raise CalibrationError(
            f"with the traits without assistance kept from {direct_control_source or 'a file'}"
            " only the traits of assistance are left to fit, from the trials of a method that"
            f" predicts the goal ({', '.join(goal_methods(scheduled))}); the pilot"
            + (f" (--methods {','.join(methods)})" if methods is not None else "")
            + " has none"
        )
    dc_counts: dict[str, int] = {}
    for r in records:
        if r.method == DIRECT:
            dc_counts[r.participant] = dc_counts.get(r.participant, 0) + 1
    enough = sorted(p for p, n in dc_counts.items() if n >= MIN_DC_TRIALS)
    left_out = sorted({r.participant for r in records} - set(enough))
    if len(enough) < MIN_PARTICIPANTS:
        total = sum(dc_counts.values())
        raise CalibrationError(
            f"the pilot has {total} completed direct-control trials from {len(dc_counts)}"
            f" participant(s), {len(enough)} of them with at least {MIN_DC_TRIALS}; calibration"
            f" needs at least {MIN_DC_TRIALS} per participant from at least {MIN_PARTICIPANTS}"
            f" participants ({MIN_DC_TRIALS * MIN_PARTICIPANTS} in all)"
        )
    records = [r for r in records if r.participant in set(enough)]
    known = set(pf.protocol.design.methods)
    ran = sorted({r.method for r in records}, key=lambda m: (m != DIRECT, m))
    unknown = [m for m in ran if m not in known]
    if unknown:
        raise CalibrationError(
            f"the pilot ran {', '.join(unknown)}, which the protocol {pf.protocol.name} does not"
            " schedule; give the protocol the pilot ran with --protocol, or --methods"
        )
    environments = sorted({r.environment for r in records if r.method == DIRECT})
    names = traits_for(ran)
    statistics = statistics_for(ran)
    rows = _per_trial_rows(pf, records)
    codes, observed, counts = participant_means(rows, statistics)

    stage = _Stage(pf, environments, points, seed, workers, progress)
    sets = max(1, round(float(np.median([dc_counts[p] for p in enough])) / len(environments)))
    refinements: list[Refinement] = []
    stages: list[tuple[Emulator, np.ndarray]] = []
    if direct_control is not None:
        # Stage 1 kept: the traits without assistance as the earlier fit found them.
        population = replace(base, **{n: getattr(direct_control, n) for n in DC_TRAITS})
        names = tuple(n for n in names if n not in DC_TRAITS)
        stage.rounds_run = _DC_ROUNDS
    else:
        # Stage 1, direct control: the traits that do not involve assistance, from DC trials.
        dc_cols = [k for k, st in enumerate(statistics) if st.method == DIRECT]
        dc_statistics = [statistics[k] for k in dc_cols]
        population, dc_emulator = stage.fit(
            base, [DIRECT], DC_TRAITS, dc_statistics, observed[:, dc_cols], counts[:, dc_cols],
            rounds=_DC_ROUNDS,
        )  # fmt: skip
        # The emulator's means refined on simulated cohorts (its slopes are noisy).
        population, refinement = refine(
            pf, population, DC_TRAITS, [DIRECT], environments, dc_statistics,
            *_target(observed[:, dc_cols]), sets=sets, seed=seed, workers=workers,
            progress=progress, bounds=Box.of(base, DC_TRAITS),
        )  # fmt: skip
        stage.trials += refinement.trials
        refinements.append(refinement)
        stages.append((dc_emulator, observed[:, dc_cols]))
    # Stage 2, assistance: its two traits from the trials of the methods that predict
    # the goal (`goal_methods`), each paired against the same participant's direct
    # control, the DC traits drawn from the population stage 1 found.
    assisted = goal_methods(ran)
    if assisted:
        paired = assistance_statistics(assisted)
        _, observed_a, counts_a = participant_means(rows, paired)
        # The base population's SDs (fit_sd=False): the SDs of paired statistics are mostly
        # the noise of two methods' trials and do not tell the traits' spread.
        population, assist_emulator = stage.fit(
            population, [DIRECT, *assisted], ASSIST_TRAITS, paired, observed_a, counts_a,
            rounds=1, fit_sd=False,
        )  # fmt: skip
        # Refined as the DC traits are, with a smaller cohort: every assisted trial costs
        # what NG's do.
        population, refinement = refine(
            pf, population, ASSIST_TRAITS, [DIRECT, *assisted], environments, paired,
            *_target(observed_a), sets=sets, seed=seed + 1, workers=workers, progress=progress,
            bounds=Box.of(base, ASSIST_TRAITS), participants=_ASSIST_REFINE_PARTICIPANTS,
            steps=_ASSIST_REFINE_STEPS,
        )  # fmt: skip
        stage.trials += refinement.trials
        refinements.append(refinement)
        stages.append((assist_emulator, observed_a))
    emulators = [e for e, _ in stages]
    # Each participant, against the emulators of the last round (reported only).
    fits = [
        _participant_fit([(e, o[i]) for e, o in stages], code, seed + i)
        for i, code in enumerate(codes)
    ]

    check = _check_cohort(pf, population, ran, environments, check_participants, sets, seed)
    stats = simulate(pf, check, workers=workers, progress=progress("check trials", len(check)))
    sim_codes, sim_means, _ = participant_means(_cohort_rows(check, stats), statistics)
    return Calibration(
        source=source or url,
        population=population,
        fitted=names,
        methods=ran,
        emulators=emulators,
        check=_compare(statistics, (codes, observed), (sim_codes, sim_means), emulators),
        fits=fits,
        left_out=left_out,
        design_trials=stage.trials,
        check_trials=len(check),
        refinements=refinements,
        kept_from=None if direct_control is None else (direct_control_source or "a file"),
    )


@dataclass
class _Stage:
    """Runs emulator designs and moment fits, counting the simulated trials (the means it
    finds are then refined, `refine`)."""

    pf: ProtocolFile
    environments: list[str]
    points: int | None
    seed: int
    workers: int
    progress: Progress
    trials: int = 0
    rounds_run: int = 0

    def fit(
        self,
        base: PopulationSpec,
        methods: Sequence[str],
        names: Sequence[str],
        statistics: Sequence[Statistic],
        observed: np.ndarray,
        counts: np.ndarray,
        *,
        rounds: int,
        fit_sd: bool = True,
    ) -> tuple[PopulationSpec, Emulator]:
        """``rounds`` designs, the first over the whole box, each next over the last fit's;
        ``fit_sd``: whether the moment fits fit an SD factor (else the base population's SDs)."""
        d = len(names)
        npts = self.points if self.points is not None else design_points(d)
        if npts < n_features(d) + 5:
            raise CalibrationError(
                f"--design-points must be at least {n_features(d) + 5} for {d} fitted traits,"
                f" got {npts}"
            )
        box = Box.of(base, names)
        population = base
        emulator = None
        for r in range(rounds):
            if r > 0:
                box = local_box(box, population)
            self.rounds_run += 1
            n = npts * len(methods) * len(self.environments)
            label = f"design trials ({', '.join(methods)}, round {r + 1} of {rounds})"
            emulator = build_emulator(
                self.pf,
                population,
                box,
                methods,
                self.environments,
                points=npts,
                seed=self.seed + 1000 * self.rounds_run,
                workers=self.workers,
                progress=self.progress(label, n),
                statistics=statistics,
            )
            self.trials += n
            fit = fit_pilot_population(
                emulator,
                base_with(population, base, names),
                observed,
                counts,
                seed=self.seed,
                fit_sd=fit_sd,
            )
            population = fit.population
        assert emulator is not None
        return population, emulator


@dataclass
class Refinement:
    """What `refine` did: the means it tried, each one's cost, and the trials it simulated."""

    names: tuple[str, ...]
    #: (means in trait units, cost) of each point simulated, the start first
    path: list[tuple[list[float], float]]
    trials: int
    #: per trait, the standard error of its mean that the target's noise and the cohort's
    #: leave, the slopes' included (`_bootstrap_se`), trait units
    se: list[float] = field(default_factory=list)
    #: statistics matched (with finite slopes and targets)
    matched: int = 0


def _crn_people(
    population: PopulationSpec, names: Sequence[str], n: int, seed: int
) -> tuple[list[ParticipantTraits], np.ndarray]:
    """``n`` participants (the traits not in ``names`` drawn from ``population``) and the
    standard normal draws of the ``names`` traits, in antithetic pairs (z and -z)."""
    rng = np.random.default_rng([seed, 13])
    people = population.sample_many(n, rng)
    half = rng.standard_normal(((n + 1) // 2, len(names)))
    z = np.vstack([half, -half])[:n]
    return people, z


def _crn_value(d: TraitDistribution, mean: float, z: float) -> float:
    """The trait of standard normal draw ``z`` under ``d`` with mean ``mean`` (see
    `truncated_draws`)."""
    return float(truncated_draws(d, np.array(mean), np.array(d.sd), np.array(z)))


def refine(
    pf: ProtocolFile,
    population: PopulationSpec,
    names: Sequence[str],
    methods: Sequence[str],
    environments: Sequence[str],
    statistics: Sequence[Statistic],
    target_mean: np.ndarray,
    target_se: np.ndarray,
    *,
    sets: int,
    seed: int,
    workers: int,
    progress: Progress,
    bounds: Box,
    participants: int = _REFINE_PARTICIPANTS,
    steps: int = _REFINE_STEPS,
) -> tuple[PopulationSpec, Refinement]:
    """The population means of ``names`` refined by Gauss-Newton on simulated cohorts.

    The emulator's quadratic gets close but its slopes are noisy (hundreds
    of design points of four trials each, every other trait varying): the
    means it fits can sit where the simulation itself gives other moments.
    Here the moments come from the simulation: a cohort of ``participants``
    with common random numbers (the same draws of every other trait, the
    same standard normals behind the fitted traits, in antithetic pairs so
    their sample mean is the population's, the same trial seeds) is
    simulated at the means and with each trait stepped by `_REFINE_STEP` of
    its range; the differences give the Jacobian of the cohort's mean of
    each statistic; `scipy.optimize.lsq_linear` finds the step, within
    ``bounds``, that brings the cohort's means to ``target_mean``, each
    residual in units of its standard error (the target's ``target_se`` and
    the cohort's own, combined) and whitened by the cohort's correlation
    between statistics; the cohort is simulated there, and again for
    `_REFINE_STEPS` steps; the means with the lowest cost are kept. The
    population's SDs are not changed. Each mean's standard error comes from
    a bootstrap of the first step over the cohort's participants and the
    target's noise (`_bootstrap_se`).
    """
    from scipy.optimize import lsq_linear

    names = tuple(names)
    d = len(names)
    dists = [getattr(population, n) for n in names]
    people, z = _crn_people(population, names, participants, seed)
    trials = 0

    def cohort(mu: np.ndarray) -> list[SimTrial]:
        at_mu = [
            replace(
                person,
                **{
                    n: _crn_value(dists[j], float(mu[j]), float(z[i, j]))
                    for j, n in enumerate(names)
                },
            )
            for i, person in enumerate(people)
        ]
        return _trials(at_mu, methods, environments, sets, seed, 3000)

    def moments(
        points: list[np.ndarray], label: str
    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per point, the cohort's mean and SD over participants of each statistic, and the
        participants' means; the points' cohorts run in one batch of trials."""
        nonlocal trials
        batches = [cohort(mu) for mu in points]
        flat = [t for b in batches for t in b]
        stats = simulate(pf, flat, workers=workers, progress=progress(label, len(flat)))
        out, at = [], 0
        for b in batches:
            _, means, _ = participant_means(_cohort_rows(b, stats[at : at + len(b)]), statistics)
            at += len(b)
            with np.errstate(all="ignore"):
                out.append((np.nanmean(means, axis=0), np.nanstd(means, axis=0, ddof=1), means))
        trials += len(flat)
        return out

    lo, hi = bounds.lo, bounds.hi
    width = hi - lo
    mu = np.array([dd.mean for dd in dists], dtype=float)
    mu = np.clip(mu, lo, hi)
    step = _REFINE_STEP * width * np.where(mu > (lo + hi) / 2, -1.0, 1.0)
    points = [mu] + [mu + step[j] * np.eye(d)[j] for j in range(d)]
    results = moments(points, f"refinement trials ({', '.join(methods)}, slopes)")
    m0, s0, per0 = results[0]
    jac = np.column_stack([(results[j + 1][0] - m0) / step[j] for j in range(d)])
    ok = np.isfinite(target_mean) & np.isfinite(target_se) & np.isfinite(m0) & np.isfinite(s0)
    ok &= np.all(np.isfinite(jac), axis=1)
    se = np.sqrt(target_se[ok] ** 2 + s0[ok] ** 2 / participants)
    corr = np.eye(int(ok.sum()))
    rows = per0[:, ok]
    rows = rows[np.all(np.isfinite(rows), axis=1)]
    if len(rows) > 2:
        corr = shrunk_correlation(rows, _REFINE_CORR_SHRINK)
    whiten = np.linalg.inv(np.linalg.cholesky(corr)) / se[None, :]

    def cost(m: np.ndarray) -> float:
        r = whiten @ (m[ok] - target_mean[ok])
        return float(r @ r)

    path = [(mu.tolist(), cost(m0))]
    best_mu, best_cost, m = mu, path[0][1], m0
    a = whiten @ jac[ok]
    se_mu = _bootstrap_se(
        [r[2][:, ok] for r in results], step, target_mean[ok], target_se[ok], corr, whiten,
        (lo - mu, hi - mu), seed,
    )  # fmt: skip
    for k in range(steps):
        b = whiten @ (target_mean[ok] - m[ok])
        res = lsq_linear(a, b, bounds=(lo - best_mu, hi - best_mu))
        mu_new = np.clip(best_mu + res.x, lo, hi)
        label = f"refinement trials ({', '.join(methods)}, step {k + 1} of {steps})"
        m_new = moments([mu_new], label)[0][0]
        c_new = cost(m_new)
        path.append((mu_new.tolist(), c_new))
        if c_new < best_cost:
            best_mu, best_cost, m = mu_new, c_new, m_new
    changes = {
        n: fitted_distribution(n, dists[j], float(best_mu[j]), dists[j].sd)
        for j, n in enumerate(names)
    }
    refinement = Refinement(names, path, trials, se_mu.tolist(), int(ok.sum()))
    return replace(population, **changes), refinement


def _bootstrap_se(
    per_point: Sequence[np.ndarray],
    step: np.ndarray,
    target_mean: np.ndarray,
    target_se: np.ndarray,
    corr: np.ndarray,
    whiten: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray],
    seed: int,
) -> np.ndarray:
    """The standard error of each mean `refine` finds, by a bootstrap of its linearised step.

    ``per_point[0]`` holds the cohort's participants' means (P, K) at the
    start, ``per_point[1 + j]`` with trait j stepped by ``step[j]``. Each of
    `_BOOTSTRAP` replicates resamples the cohort's antithetic pairs (the
    same participants at every point, so that whatever the common random
    numbers share stays shared and whatever a trait's change scrambles, a
    simulation that reacts chaotically, shows in the slopes), draws the
    target from its standard errors and correlations, and solves the
    step within ``bounds``; the SD of the solutions is the standard error.
    The slopes' noise is in it: an SE from the slopes alone (the inverse of
    the Gauss-Newton normal matrix) takes noisy slopes at their word and
    can be several times too small.
    """
    from scipy.optimize import lsq_linear

    rng = np.random.default_rng([seed, 17])
    n = per_point[0].shape[0]
    half = (n + 1) // 2
    chol = np.linalg.cholesky(corr)
    solutions = []
    for _ in range(_BOOTSTRAP):
        pairs = rng.integers(0, half, half)
        rows = np.concatenate([pairs, pairs + half])
        rows = rows[rows < n]
        with np.errstate(all="ignore"):
            m = [np.nanmean(p[rows], axis=0) for p in per_point]
        jac = np.column_stack([(m[j + 1] - m[0]) / step[j] for j in range(len(step))])
        target = target_mean + target_se * (chol @ rng.standard_normal(len(target_mean)))
        if not (np.all(np.isfinite(jac)) and np.all(np.isfinite(m[0]))):
            continue
        solutions.append(lsq_linear(whiten @ jac, whiten @ (target - m[0]), bounds=bounds).x)
    if len(solutions) < 2:
        return np.full(len(step), np.nan)
    # A bootstrap's variance of a mean of h units is (h - 1) / h of the mean's: undone here,
    # it matters with the 6 pairs of the assistance stage's cohort.
    return np.asarray(np.std(solutions, axis=0, ddof=1) * math.sqrt(half / max(half - 1, 1)))


def base_with(
    population: PopulationSpec, base: PopulationSpec, names: Sequence[str]
) -> PopulationSpec:
    """``population`` with ``base``'s distributions of ``names`` (the SDs a fit scales)."""
    return replace(population, **{n: getattr(base, n) for n in names})


def _participant_fit(
    stages: Sequence[tuple[Emulator, np.ndarray]], code: str, seed: int
) -> ParticipantFit:
    """One participant's traits, each stage's from its emulator and that participant's means."""
    values, se, cost = [], [], 0.0
    for emulator, observed in stages:
        f = fit_participant(emulator, observed, code, seed)
        values.append(f.values)
        se.append(f.se)
        cost += f.cost
    return ParticipantFit(code, np.concatenate(values), np.concatenate(se), cost)


def read_table_one(path: Path, method: str, participants: int | None = None) -> TableRow:
    """A Table I row from a CSV as ``study analyze`` writes it (``table1.csv``).

    Columns ``method`` and ``<statistic>_mean``, ``<statistic>_sd`` and
    optionally ``<statistic>_n`` for duration_s, travel_cm and proximity_cm
    (others are ignored). ``participants`` overrides the ``_n`` columns.
    """
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise CalibrationError(f"cannot read {path}: {e.strerror or e}") from None
    reader = csv.DictReader(text.splitlines())
    rows = [r for r in reader if r.get("method", "").strip() == method]
    if not rows:
        methods = sorted({r.get("method", "") for r in csv.DictReader(text.splitlines())})
        raise CalibrationError(
            f"{path} has no row for method {method!r} (rows: {', '.join(m for m in methods if m)})"
        )
    row = rows[0]
    values: dict[str, tuple[float, float]] = {}
    ns = []
    for name in TABLE1_STATISTICS:
        try:
            mean, sd = float(row[f"{name}_mean"]), float(row[f"{name}_sd"])
        except (KeyError, TypeError, ValueError):
            raise CalibrationError(
                f"{path}: the {method} row needs numbers in {name}_mean and {name}_sd"
            ) from None
        if not (math.isfinite(mean) and math.isfinite(sd) and sd > 0):
            raise CalibrationError(f"{path}: {method} {name} needs a finite mean and an SD > 0")
        values[name] = (mean, sd)
        n = row.get(f"{name}_n")
        if n not in (None, ""):
            ns.append(float(n))
    if participants is None:
        if not ns:
            raise CalibrationError(
                f"{path} gives no participant count (<statistic>_n columns); give --participants"
            )
        participants = int(min(ns))
    if participants < 2:
        raise CalibrationError(f"a Table I row needs at least 2 participants, got {participants}")
    return TableRow(method, participants, values)


@keeps_workers
def calibrate_table_one(
    row: TableRow,
    pf: ProtocolFile,
    *,
    base: PopulationSpec | None = None,
    points: int | None = None,
    seed: int = 0,
    workers: int = 1,
    progress: Progress = _no_progress,
    source: str = "Table I",
) -> Calibration:
    """Fit `TABLE1_TRAITS`' means and one SD factor to ``row``; check by simulating a cohort."""
    base = base if base is not None else pf.population
    if row.method not in pf.protocol.design.methods:
        raise CalibrationError(
            f"method {row.method!r} is not scheduled by the protocol {pf.protocol.name}"
        )
    environments = list(pf.protocol.design.environments)
    names = TABLE1_TRAITS
    stage = _Stage(pf, environments, points, seed, workers, progress)
    sets = pf.protocol.design.sets
    d = len(names)
    npts = points if points is not None else design_points(d)
    box = Box.of(base, names)
    population = base
    rounds = 2

    def refit() -> Any:
        return fit_table_one(
            emulator,
            base_with(population, base, names),
            row,
            trials_per_participant=sets * len(environments),
            seed=seed,
        )

    for r in range(rounds):
        if r > 0:
            box = local_box(box, population)
        n = npts * len(environments)
        emulator = build_emulator(
            pf,
            population,
            box,
            [row.method],
            environments,
            points=npts,
            seed=seed + 1000 * (r + 1),
            workers=workers,
            progress=progress(f"design trials (round {r + 1} of {rounds})", n),
        )
        stage.trials += n
        fit = refit()
        population = fit.population
    # The emulator's means refined on simulated cohorts, as for a pilot.
    statistics = [Statistic(row.method, n) for n in TABLE1_STATISTICS]
    target_mean = np.array([row.values[n][0] for n in TABLE1_STATISTICS])
    target_se = np.array(
        [row.values[n][1] / math.sqrt(row.participants) for n in TABLE1_STATISTICS]
    )
    population, refinement = refine(
        pf, population, names, [row.method], environments, statistics, target_mean, target_se,
        sets=sets, seed=seed, workers=workers, progress=progress, bounds=Box.of(base, names),
    )  # fmt: skip
    stage.trials += refinement.trials
    check = _check_cohort(pf, population, [row.method], environments, row.participants, sets, seed)
    stats = simulate(pf, check, workers=workers, progress=progress("check trials", len(check)))
    sim_codes, sim_means, _ = participant_means(_cohort_rows(check, stats), statistics)
    rows = []
    for k, stat in enumerate(statistics):
        mean, sd = row.values[stat.name]
        b = sim_means[:, k][np.isfinite(sim_means[:, k])]
        rows.append(
            {
                "statistic": str(stat),
                "unit": STATISTICS[stat.name],
                "pilot_mean": mean,
                "pilot_sd": sd,
                "pilot_n": row.participants,
                "emulated_mean": fit.predicted[stat.name][0],
                "emulated_sd": fit.predicted[stat.name][1],
                "simulated_mean": float(b.mean()) if len(b) else math.nan,
                "simulated_sd": float(b.std(ddof=1)) if len(b) > 1 else math.nan,
                "simulated_n": len(b),
            }
        )
    points_ = [
        ("simulated", p, str(stat), float(v))
        for k, stat in enumerate(statistics)
        for p, v in zip(sim_codes, sim_means[:, k], strict=True)
    ]
    return Calibration(
        source=source,
        population=population,
        fitted=names,
        methods=[row.method],
        emulators=[emulator],
        check=Check(rows, points_),
        table_row=row,
        sd_factor=fit.sd_factor,
        design_trials=stage.trials,
        check_trials=len(check),
        refinements=[refinement],
    )


def stored_protocol(url: str) -> ProtocolFile:
    """The protocol the pilot in ``url`` was scheduled under; refused if none can be read."""
    from study.runtime.session import stored_protocol as stored

    pf = stored(url)
    if pf is None:
        raise CalibrationError(
            "the database stores no protocol that can be read; give the one the pilot ran with"
            " --protocol FILE"
        )
    return pf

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
    emulator_bias,
    fit_participant,
    fit_pilot_population,
    fit_table_one,
    local_box,
    n_features,
    participant_means,
    statistics_for,
    traits_for,
)
from study.calibration.simulate import SimTrial, simulate
from study.calibration.statistics import STATISTICS, pilot_trials, trial_statistics
from study.config.protocol import ProtocolFile
from study.errors import CalibrationError
from study.participants.traits import PopulationSpec

#: completed direct-control trials a participant needs to be fitted
MIN_DC_TRIALS = 8
#: participants a population's SDs need
MIN_PARTICIPANTS = 2
#: participants of each cohort that corrects the emulator's level
_CORRECTION_PARTICIPANTS = 32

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
    return [
        SimTrial(person, method, env, (seed, 1000 + p, m, e, s))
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
) -> Calibration:
    """Fit a population to the pilot in ``url``; simulate trials with ``pf`` (module docstring).

    ``methods`` limits the methods used (e.g. ``["DC"]``); by default every
    method with completed trials. ``base`` is the population the unfitted
    traits come from (default: ``pf``'s).
    """
    base = base if base is not None else pf.population
    records, _ = pilot_trials(url)
    if methods is not None:
        wanted = set(methods)
        records = [r for r in records if r.method in wanted]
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

    # Stage 1, direct control: the traits that do not involve assistance, from DC trials.
    dc_cols = [k for k, st in enumerate(statistics) if st.method == DIRECT]
    stage = _Stage(pf, environments, points, seed, workers, progress)
    dc_statistics = [statistics[k] for k in dc_cols]
    population, dc_emulator = stage.fit(
        base, [DIRECT], DC_TRAITS, dc_statistics, observed[:, dc_cols], counts[:, dc_cols],
        rounds=2,
    )  # fmt: skip
    stages = [(dc_emulator, observed[:, dc_cols])]
    # Stage 2, assistance: its two traits from the other methods' trials, each
    # paired against the same participant's direct control, the DC traits drawn
    # from the population stage 1 found.
    assisted = [m for m in ran if m != DIRECT]
    if assisted:
        paired = assistance_statistics(assisted)
        _, observed_a, counts_a = participant_means(rows, paired)
        # one correction, a smaller cohort: every assisted trial costs what NG's do
        stage.corrections, stage.correction_participants = 1, _CORRECTION_PARTICIPANTS // 2
        population, assist_emulator = stage.fit(
            population, [DIRECT, *assisted], ASSIST_TRAITS, paired, observed_a, counts_a,
            rounds=1,
        )  # fmt: skip
        stages.append((assist_emulator, observed_a))
    emulators = [e for e, _ in stages]
    # Each participant, against the emulators of the last round (reported only).
    fits = [
        _participant_fit([(e, o[i]) for e, o in stages], code, seed + i)
        for i, code in enumerate(codes)
    ]

    sets = max(1, round(float(np.median([dc_counts[p] for p in enough])) / len(environments)))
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
    )


@dataclass
class _Stage:
    """Runs emulator designs and moment fits, counting the simulated trials."""

    pf: ProtocolFile
    environments: list[str]
    points: int | None
    seed: int
    workers: int
    progress: Progress
    trials: int = 0
    rounds_run: int = 0
    #: simulated cohorts that correct the emulator's level after its last round
    corrections: int = 2
    #: participants of each such cohort
    correction_participants: int = _CORRECTION_PARTICIPANTS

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
    ) -> tuple[PopulationSpec, Emulator]:
        """``rounds`` designs, the first over the whole box, each next over the last fit's."""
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
                emulator, base_with(population, base, names), observed, counts, seed=self.seed
            )
            population = fit.population
        assert emulator is not None
        # The emulator's level, corrected by simulating a cohort at the fit: its
        # gradients steer, the simulated cohort says where the fit really lands.
        sets = max(1, round(float(np.nanmedian(counts)) / len(self.environments)))
        for c in range(self.corrections):
            cohort = _check_cohort(
                self.pf, population, methods, self.environments, self.correction_participants,
                sets, self.seed + 7,
            )  # fmt: skip
            label = f"correction trials ({', '.join(methods)}, {c + 1} of {self.corrections})"
            stats = simulate(
                self.pf, cohort, workers=self.workers, progress=self.progress(label, len(cohort))
            )
            self.trials += len(cohort)
            _, simulated, _ = participant_means(_cohort_rows(cohort, stats), emulator.statistics)
            bias = emulator_bias(fit, simulated, len(emulator.statistics))
            fit = fit_pilot_population(
                emulator,
                base_with(population, base, names),
                observed,
                counts,
                seed=self.seed,
                bias=bias,
            )
            population = fit.population
        return population, emulator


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

    def refit(bias: Any = None) -> Any:
        return fit_table_one(
            emulator,
            base_with(population, base, names),
            row,
            trials_per_participant=sets * len(environments),
            seed=seed,
            bias=bias,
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
    # The emulator's level corrected by simulated cohorts, as for a pilot (`_Stage.fit`).
    for c in range(stage.corrections):
        cohort = _check_cohort(
            pf, population, [row.method], environments, _CORRECTION_PARTICIPANTS, sets, seed + 7
        )
        label = f"correction trials ({c + 1} of {stage.corrections})"
        stats = simulate(pf, cohort, workers=workers, progress=progress(label, len(cohort)))
        stage.trials += len(cohort)
        _, simulated, _ = participant_means(_cohort_rows(cohort, stats), emulator.statistics)
        fit = refit(emulator_bias(fit.moments, simulated, len(emulator.statistics)))
        population = fit.population
    check = _check_cohort(
        pf, fit.population, [row.method], environments, row.participants, sets, seed
    )
    stats = simulate(pf, check, workers=workers, progress=progress("check trials", len(check)))
    statistics = [Statistic(row.method, n) for n in TABLE1_STATISTICS]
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
        population=fit.population,
        fitted=names,
        methods=[row.method],
        emulators=[emulator],
        check=Check(rows, points_),
        table_row=row,
        sd_factor=fit.sd_factor,
        design_trials=stage.trials,
        check_trials=len(check),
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

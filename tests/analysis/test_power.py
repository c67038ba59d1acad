"""`analysis.power` and ``study power``: the vectorised statistics, both routes, the report.

The cohorts of these tests come from a known population: databases with the
study's schema (`analysis.synthetic` makes the participants, trials and
samples) whose per-trial metrics are then set to draws of a linear mixed
model (`POPULATION`): duration in ``trials.duration_s``, and two samples per
trial laid out so that `analysis.metrics.trial_metrics` reads back exactly
the drawn travel distance (the path's length), proximity (the stored
obstacle distance) and cosine distance (the angle between the one user
command and the executed one). So route (a) analyses ordinary study
databases, and the truth that route (b) estimates is known.
"""

from __future__ import annotations

import functools
import json
import math
import shutil
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pingouin as pg
import pytest
import tomli_w
from scipy import stats as sps
from typer.testing import CliRunner

from analysis import power as pw
from analysis import stats
from analysis.errors import InvalidOptionError, ManifestError, NoDataError
from analysis.metrics import METRICS, trial_metrics
from analysis.synthetic import SyntheticConfig, make_synthetic_tables, write_tables
from study.config.protocol import DEFAULT_PROTOCOL, load_protocol

METHODS = ("DC", "NG", "LB", "OA")
#: metric -> (method means, SD participant, SD participant x method, SD residual); units of
#: the metric. Effects chosen so that n = 4 and 8 participants with 4 trials per method give
#: powers between 0 and 1 rather than at either end.
POPULATION: dict[str, tuple[tuple[float, ...], float, float, float]] = {
    "duration_s": ((14.0, 12.8, 14.6, 15.4), 2.0, 1.0, 2.0),
    "travel_cm": ((60.0, 63.0, 61.0, 62.0), 4.0, 2.0, 3.0),
    "proximity_cm": ((2.0, 3.5, 2.5, 4.0), 1.0, 1.0, 1.5),
    "cosine_e2": ((20.0, 22.0, 23.0, 21.0), 1.0, 1.5, 2.0),
}

Tables = dict[str, pd.DataFrame]


# ------------------------------------------------------------------ known-population databases


@functools.cache
def _skeleton(n: int, sets: int) -> Tables:
    """A synthetic study of n participants (no timeouts, no aborts, two samples a trial), made once.

    A multiple of four participants is four participants' tables repeated with
    new ids: `analysis.synthetic` takes about 2 ms per trial, 20 s for a pilot
    of 200 x 48 trials, and the samples are replaced anyway.
    """
    if n > 4 and n % 4 == 0:
        unit = _skeleton(4, sets)
        n_trials = len(unit["trials"])
        parts: dict[str, list[pd.DataFrame]] = {"participants": [], "trials": [], "samples": []}
        for r in range(n // 4):
            p = unit["participants"].copy()
            p["id"] += 4 * r
            p["code"] = [f"P{i:02d}" for i in p["id"]]
            t = unit["trials"].copy()
            t["id"] += n_trials * r
            t["participant_id"] += 4 * r
            samples = unit["samples"].copy()
            samples["trial_id"] += n_trials * r
            for name, frame in (("participants", p), ("trials", t), ("samples", samples)):
                parts[name].append(frame)
        return {**unit, **{k: pd.concat(v, ignore_index=True) for k, v in parts.items()}}
    config = SyntheticConfig(
        n_participants=n, n_sets=sets, seed=n * 100 + sets, control_rate_hz=1.0,
        timeout_rate=0.0, aborted_rate=0.0,
    )  # fmt: skip
    tables = make_synthetic_tables(config)
    samples = tables["samples"]
    tables["samples"] = samples[samples.groupby("trial_id").cumcount() < 2].reset_index(drop=True)
    tables["events"] = tables["events"].iloc[0:0]
    return tables


@functools.cache
def _empty_database() -> bytes:
    """A SQLite file with the study's schema and no rows: copied, it saves create_all per cohort."""
    import sqlite3
    import tempfile

    import sqlalchemy as sa

    from study.record.schema import Base

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "empty.db"
        engine = sa.create_engine(f"sqlite:///{path}")
        Base.metadata.create_all(engine)
        engine.dispose()
        sqlite3.connect(path).close()
        return path.read_bytes()


def known_tables(
    n: int,
    sets: int,
    seed: int,
    population: Mapping[str, tuple[tuple[float, ...], float, float, float]] = POPULATION,
) -> Tables:
    """The tables of a study of n participants whose metrics are draws of ``population``."""
    base = _skeleton(n, sets)
    rng = np.random.default_rng([seed, 2020])
    trials = base["trials"].copy()
    pid = trials["participant_id"].to_numpy()
    method = trials["method"].map({m: i for i, m in enumerate(METHODS)}).to_numpy()
    values = {}
    for metric, (means, sd_u, sd_v, sd_e) in population.items():
        u = rng.normal(0.0, sd_u, n + 1)
        v = rng.normal(0.0, sd_v, (n + 1, len(METHODS)))
        e = rng.normal(0.0, sd_e, len(trials))
        values[metric] = np.asarray(means)[method] + u[pid] + v[pid, method] + e
    assert ((values["cosine_e2"] > 0) & (values["cosine_e2"] < 200)).all()
    assert (values["travel_cm"] > 0).all()
    trials["duration_s"] = values["duration_s"]
    trials["n_samples"] = 2
    s = base["samples"].copy()
    first = (s.groupby("trial_id").cumcount() == 0).to_numpy()
    row = pd.Index(trials["id"]).get_indexer(s["trial_id"])
    theta = np.arccos(1.0 - values["cosine_e2"][row] / 100.0)
    s["step"] = np.where(first, 0, 1)
    s["t_s"] = np.where(first, 0.0, 1.0)
    s["x_m"] = np.where(first, 0.0, values["travel_cm"][row] / 100.0)
    s["y_m"] = 0.0
    s["user_vx"] = np.where(first, 1.0, 0.0)  # one step with input, the first
    s["user_vy"] = 0.0
    s["cmd_vx"] = np.where(first, np.cos(theta), 0.0)
    s["cmd_vy"] = np.where(first, np.sin(theta), 0.0)
    s["obstacle_distance_m"] = values["proximity_cm"][row] / 100.0
    return {**base, "trials": trials, "samples": s}


def write_db(path: Path, tables: Tables) -> str:
    path.write_bytes(_empty_database())
    write_tables(f"sqlite:///{path}", tables).dispose()
    return f"sqlite:///{path}"


def cohort_protocol(folder: Path, n: int, sets: int) -> Path:
    """The paper's protocol with n participants and ``sets`` sets, as a sweep cohort's file."""
    import tomllib

    data = tomllib.loads(load_protocol(DEFAULT_PROTOCOL).toml_text)
    data["design"]["participants"] = n
    data["design"]["sets"] = sets
    path = folder / "protocol.toml"
    path.write_text(tomli_w.dumps(data))
    return path


def write_sweep(
    folder: Path,
    counts: Sequence[int],
    replicates: int,
    *,
    sets: int = 1,
    seed: int = 0,
    incomplete: Sequence[tuple[int, int]] = (),
    protocols: bool = True,
) -> Path:
    """A sweep folder in `study sweep`'s layout, one known-population database per cohort.

    ``incomplete`` lists (count index, replicate) cohorts marked not complete.
    """
    folder.mkdir(parents=True, exist_ok=True)
    cells = []
    for c, n in enumerate(counts):
        cohorts = []
        for r in range(replicates):
            rel = Path("cells") / f"c{c:02d}" / f"r{r:02d}"
            (folder / rel).mkdir(parents=True, exist_ok=True)
            write_db(folder / rel / "study.db", known_tables(n, sets, seed + 1000 * c + r))
            if protocols:
                cohort_protocol(folder / rel, n, sets)
            cohorts.append(
                {
                    "replicate": r, "seed": 2020 + r, "dir": str(rel),
                    "protocol": str(rel / "protocol.toml"), "db": str(rel / "study.db"),
                    "protocol_hash": "0" * 64, "participants": n,
                    "complete": (c, r) not in incomplete,
                }
            )  # fmt: skip
        cells.append(
            {
                "id": f"c{c:02d}",
                "settings": {"design.participants": n},
                "label": f"design.participants={n}",
                "cohorts": cohorts,
            }
        )
    manifest = {
        "format": 1, "name": "n-sweep", "base_protocol": str(DEFAULT_PROTOCOL),
        "base_hash": "0" * 64, "replicates": replicates,
        "grid": {"design.participants": list(counts)}, "fixed": {"design.sets": sets},
        "cells": cells,
    }  # fmt: skip
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return folder


def population_model(
    population: Mapping[str, tuple[tuple[float, ...], float, float, float]] = POPULATION,
) -> pw.PowerModel:
    """The route (b) model of the known population itself (no fit)."""
    models = {}
    for metric, (means, sd_u, sd_v, sd_e) in population.items():
        mu = np.asarray(means, dtype=float)
        models[metric] = pw.MetricModel(
            metric=metric, methods=METHODS, method_means=mu, fitted_means=mu,
            fitted_means_cov=np.zeros((4, 4)), sd_participant=sd_u, sd_participant_method=sd_v,
            sd_residual=sd_e, success_rate=np.ones(4), n_participants=0, n_trials=0,
        )  # fmt: skip
    return pw.PowerModel(
        metrics=models, methods=METHODS, source="the known population", n_participants=0,
        n_trials=0,
    )  # fmt: skip


@pytest.fixture(scope="module")
def pilot_db(tmp_path_factory: pytest.TempPathFactory) -> str:
    """A pilot of 16 participants x 2 sets (8 trials per method) from the known population."""
    return write_db(tmp_path_factory.mktemp("pilot") / "pilot.db", known_tables(16, 2, seed=7))


@pytest.fixture(scope="module")
def small_sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Counts 4 and 8, two replicates each, the second of each not complete."""
    folder = tmp_path_factory.mktemp("sweep") / "sweep"
    return write_sweep(folder, (4, 8), 2, incomplete=[(0, 1), (1, 1)])


@pytest.fixture(scope="module")
def pilot_model(pilot_db: str) -> pw.PowerModel:
    return pw.fit_power_model(pilot_db)


# ------------------------------------------------------------------ the vectorised statistics


def _long(y: np.ndarray, levels: Sequence[str]) -> pd.DataFrame:
    n, m = y.shape
    return pd.DataFrame(
        {
            "participant": np.repeat([f"S{i:02d}" for i in range(n)], m),
            "method": np.tile(list(levels), n),
            "y": y.ravel(),
        }
    )


def _random_study(rng: np.random.Generator, n: int, m: int) -> np.ndarray:
    """Unequal variances per level, a subject effect and level effects: sphericity violated."""
    return (
        rng.normal(size=(n, m)) * rng.uniform(0.3, 3.0, size=m)
        + rng.normal(size=(n, 1)) * 2.0
        + rng.normal(0.0, 0.8, size=m)
    )


def close(a: float, b: float) -> bool:
    """Equal to 1e-9, relative (absolute below 1e-300)."""
    return abs(a - b) <= 1e-9 * max(abs(a), abs(b), 1e-300)


@pytest.mark.parametrize("m", [2, 3, 4, 5])
def test_rm_anova_batch_equals_pingouin_and_analysis_stats(m: int) -> None:
    rng = np.random.default_rng(m)
    levels = [f"L{j}" for j in range(m)]
    for _ in range(6):
        n = int(rng.integers(3, 30))
        y = _random_study(rng, n, m)
        batch = pw.rm_anova_batch(y[None])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ref = pg.rm_anova(_long(y, levels), dv="y", within="method", subject="participant",
                              correction=True).iloc[0]  # fmt: skip
        assert close(batch.F[0], ref["F"]) and close(batch.p_unc[0], ref["p_unc"])
        assert close(batch.eps_gg[0], ref["eps"])
        # pingouin corrects only with three or more levels; with two, epsilon is 1
        assert close(batch.p_gg[0], ref["p_GG_corr"] if m > 2 else ref["p_unc"])
        ours = stats.rm_anova(_long(y, levels), "y").iloc[0]
        assert close(batch.eps_gg[0], ours["eps_gg"]) and close(batch.F[0], ours["F"])
        if m > 2:
            assert close(batch.p_gg[0], ours["p_gg"])


@pytest.mark.parametrize("m", [2, 3, 4])
def test_pairwise_batch_equals_pingouin_and_analysis_stats(m: int) -> None:
    rng = np.random.default_rng(10 + m)
    levels = [f"L{j}" for j in range(m)]
    for _ in range(6):
        n = int(rng.integers(3, 25))
        y = _random_study(rng, n, m)
        batch = pw.pairwise_batch(y[None])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ref = pg.pairwise_tests(data=_long(y, levels), dv="y", within="method",
                                    subject="participant", padjust="holm")  # fmt: skip
        ours = stats.pairwise(_long(y, levels), "y", levels=levels)
        for i, (a, b) in enumerate(batch.pairs):
            r = ref[(ref["A"] == levels[a]) & (ref["B"] == levels[b])].iloc[0]
            o = ours[(ours["A"] == levels[a]) & (ours["B"] == levels[b])].iloc[0]
            holm_ref = r["p_corr"] if "p_corr" in r else r["p_unc"]
            assert close(batch.T[0, i], r["T"]) and close(batch.T[0, i], o["T"])
            assert close(batch.p_unc[0, i], r["p_unc"])
            assert close(batch.p_holm[0, i], holm_ref) and close(batch.p_holm[0, i], o["p_holm"])


def test_pairwise_batch_with_empty_cells_equals_analysis_stats() -> None:
    """Missing values: each pair uses the subjects with both, Holm over the pairs tested."""
    rng = np.random.default_rng(5)
    levels = list(METHODS)
    for _ in range(6):
        y = _random_study(rng, 12, 4)
        y[rng.random(y.shape) < 0.15] = np.nan
        batch = pw.pairwise_batch(y[None])
        ours = stats.pairwise(_long(y, levels), "y", levels=levels)
        for i, (a, b) in enumerate(batch.pairs):
            o = ours[(ours["A"] == levels[a]) & (ours["B"] == levels[b])].iloc[0]
            assert batch.dof[0, i] == o["n"] - 1
            assert close(batch.T[0, i], o["T"]) and close(batch.p_holm[0, i], o["p_holm"])
        assert np.isnan(pw.rm_anova_batch(y[None]).p_gg[0])  # no ANOVA with an empty cell


def test_holm_equals_pingouin_multicomp_with_nan() -> None:
    rng = np.random.default_rng(3)
    p = rng.uniform(0, 0.2, size=(50, 6))
    p[rng.random(p.shape) < 0.2] = np.nan
    ours = pw.holm(p)
    for row, got in zip(p, ours, strict=True):
        _, ref = pg.multicomp(row, method="holm")
        np.testing.assert_allclose(got, ref, rtol=1e-12, equal_nan=True)


def test_batch_statistics_are_vectorised_per_study() -> None:
    """Many studies at once give each study's own statistics (no mixing across the batch)."""
    rng = np.random.default_rng(8)
    y = np.stack([_random_study(rng, 9, 4) for _ in range(7)])
    whole, pairs = pw.rm_anova_batch(y), pw.pairwise_batch(y)
    for s in range(7):
        one = pw.rm_anova_batch(y[s : s + 1])
        assert close(whole.p_gg[s], one.p_gg[0]) and close(whole.eps_gg[s], one.eps_gg[0])
        np.testing.assert_allclose(pairs.p_holm[s], pw.pairwise_batch(y[s : s + 1]).p_holm[0])


# ------------------------------------------------------------------ route (b)


def test_route_b_agrees_with_pingouin_power_rm_anova_under_compound_symmetry() -> None:
    """The uncorrected F-test's simulated power against pingouin's noncentral F.

    Case: the duration model of `POPULATION` with k = 12 trials per method,
    n = 5, 8, 12 and 20. The model is compound symmetric (sphericity holds),
    so the F ratio of its cell means is exactly noncentral F with
    ``lambda = n sum_j (mu_j - mu)^2 / (sd_v^2 + sd_e^2 / k)``, which is what
    `pingouin.power_rm_anova` computes from (eta_squared, corr)
    (`MetricModel.pingouin_effect`). Tolerance: 3 Monte Carlo SEs of 20,000
    studies, sqrt(p (1 - p) / 20000) <= 0.0035. The GG-corrected test, the
    study's, is conservative when sphericity holds: at most the uncorrected
    power, and close to it at n = 20.
    """
    model = population_model({"duration_s": POPULATION["duration_s"]})
    counts, k, sims = [5, 8, 12, 20], 12, 20_000
    result = pw.simulate_power(model, counts, trials_per_method=k, simulations=sims, seed=11)
    eta, corr = model.metrics["duration_s"].pingouin_effect(k)
    curves = result.curves.set_index(["test", "n"])
    for n in counts:
        expected = pg.power_rm_anova(eta_squared=eta, m=4, n=n, corr=corr, alpha=0.05)
        got = curves.loc[(pw.ANOVA_UNCORRECTED, n), "power"]
        se = math.sqrt(expected * (1 - expected) / sims)
        assert abs(got - expected) <= 3 * se, (n, got, expected, se)
        assert curves.loc[(pw.ANOVA_GG, n), "power"] <= got
    gg_cost = (
        curves.loc[(pw.ANOVA_UNCORRECTED, 20), "power"] - curves.loc[(pw.ANOVA_GG, 20), "power"]
    )
    assert gg_cost < 0.02


def test_route_b_fitted_to_a_database_agrees_with_pingouin(pilot_model: pw.PowerModel) -> None:
    """The check through the fit: pingouin at the fitted model's effect size and correlation.

    50,000 studies per point (SE <= 0.0023), 3 SEs.
    """
    mm = pilot_model.metrics["proximity_cm"]
    model = dataclasses_replace_metrics(pilot_model, {"proximity_cm": mm})
    k, sims = 4, 50_000
    eta, corr = mm.pingouin_effect(k)
    result = pw.simulate_power(model, [6, 10], trials_per_method=k, simulations=sims, seed=0)
    for n in (6, 10):
        expected = pg.power_rm_anova(eta_squared=eta, m=4, n=n, corr=corr, alpha=0.05)
        got = result.curves.set_index(["test", "n"]).loc[(pw.ANOVA_UNCORRECTED, n), "power"]
        assert abs(got - expected) <= 3 * math.sqrt(expected * (1 - expected) / sims)


def test_route_b_size_at_no_effect() -> None:
    """Effect scale 0: the uncorrected ANOVA rejects at alpha (3 MC SEs), GG and Holm at most."""
    model = population_model().with_effect_scale(0.0)
    sims = 20_000
    result = pw.simulate_power(model, [6, 12], trials_per_method=4, simulations=sims, seed=5)
    c = result.curves
    se = math.sqrt(0.05 * 0.95 / sims)
    unc = c[c["test"] == pw.ANOVA_UNCORRECTED]["power"]
    assert (abs(unc - 0.05) <= 3 * se).all(), unc.tolist()
    assert (c[c["test"] == pw.ANOVA_GG]["power"] <= 0.05 + 3 * se).all()
    # one pair of six under Holm: about alpha / 6 (0.008), far below alpha
    pairs = c[~c["test"].isin([pw.ANOVA_GG, pw.ANOVA_UNCORRECTED])]["power"]
    assert (pairs <= 0.02).all(), pairs.tolist()


def test_fit_recovers_the_known_population(tmp_path: Path) -> None:
    """REML estimates of a 40 x 3-set study near the truth: means within 3 SEs, SDs within 3 SEs."""
    url = write_db(tmp_path / "big.db", known_tables(40, 3, seed=4))
    model = pw.fit_power_model(url, metrics=("duration_s", "cosine_e2"))
    k, n, m = 12, 40, 4
    for metric in model.metrics:
        means, _, sd_v, sd_e = POPULATION[metric]
        mm = model.metrics[metric]
        se = np.sqrt(np.diag(mm.fitted_means_cov))
        assert (np.abs(mm.fitted_means - np.asarray(means)) <= 3 * se).all(), metric
        # SD of an SD estimate ~ sd / sqrt(2 df): residual df n m (k - 1), cell df (n - 1)(m - 1)
        assert abs(mm.sd_residual - sd_e) <= 3 * sd_e / math.sqrt(2 * n * m * (k - 1))
        cell = math.sqrt(sd_v**2 + sd_e**2 / k)
        assert abs(mm.within_sd(k) - cell) <= 3 * cell / math.sqrt(2 * (n - 1) * (m - 1))
        assert mm.note == "" and mm.pilot_eps_gg > 0.7
    assert model.n_participants == 40 and model.n_trials == 40 * 48


def test_a_model_without_the_participant_x_method_component_overstates_power() -> None:
    """Why the component is there: without it the cell means' error shrinks with 1/k.

    Duration of `POPULATION`, 4 participants: the GG-ANOVA's power with and
    without sd_v; the overstatement grows with the trials per method k.
    """
    full = population_model({"duration_s": POPULATION["duration_s"]})
    lean = dataclasses_replace_metric(full, "duration_s", sd_participant_method=0.0)

    def gap(k: int) -> float:
        powers = [
            pw.simulate_power(m, [4], trials_per_method=k, simulations=4000, seed=1)
            .curves.set_index("test")
            .loc[pw.ANOVA_GG, "power"]
            for m in (full, lean)
        ]
        return float(powers[1] - powers[0])

    assert 0.15 < gap(4) < gap(12) and gap(12) > 0.4


def dataclasses_replace_metrics(
    model: pw.PowerModel, metrics: Mapping[str, pw.MetricModel]
) -> pw.PowerModel:
    import dataclasses

    return dataclasses.replace(model, metrics=dict(metrics))


def dataclasses_replace_metric(model: pw.PowerModel, metric: str, **changes: Any) -> pw.PowerModel:
    import dataclasses

    metrics = dict(model.metrics)
    metrics[metric] = dataclasses.replace(metrics[metric], **changes)
    return dataclasses.replace(model, metrics=metrics)


def test_simulation_is_reproducible_and_counts_studies() -> None:
    model = population_model()
    a = pw.simulate_power(model, [4, 8], trials_per_method=4, simulations=300, seed=2)
    b = pw.simulate_power(model, [8, 4], trials_per_method=4, simulations=300, seed=2)
    pd.testing.assert_frame_equal(a.curves, b.curves)
    assert a.studies == 300 * 2 * 4
    assert set(a.curves["test"]) == set(pw.power_tests(METHODS))
    c = pw.simulate_power(model, [4, 8], trials_per_method=4, simulations=300, seed=3)
    assert not a.curves["power"].equals(c.curves["power"])


def test_failed_trials_are_simulated_with_the_pilots_success_rate() -> None:
    """OA's trials failing 90 % of the time: fewer trials in its cells, so less power."""
    import dataclasses

    model = population_model({"duration_s": POPULATION["duration_s"]})
    mm = model.metrics["duration_s"]
    failing = dataclasses.replace(mm, success_rate=np.array([1.0, 1.0, 1.0, 0.1]))
    failing_model = dataclasses.replace(model, metrics={"duration_s": failing})
    runs = [
        pw.simulate_power(m, [8], trials_per_method=4, simulations=4000, seed=9).curves
        for m in (model, failing_model)
    ]
    base, less = (r.set_index("test").loc["NG-OA", "power"] for r in runs)
    assert less < base - 0.05
    # an OA cell with no trial left (0.9^4 = 66 % of cells) leaves no ANOVA: not reached
    assert runs[1].set_index("test").loc[pw.ANOVA_GG, "power"] < 0.05


def test_kept_trials_are_binomial() -> None:
    """The trials kept per cell: Binomial(k, success rate); an empty cell is NaN."""
    mm = population_model().metrics["duration_s"]
    import dataclasses

    mm = dataclasses.replace(mm, success_rate=np.array([1.0, 0.5, 0.8, 0.2]))
    y = pw._draw_cell_means(np.random.default_rng(0), mm, 20_000, 4, 3)
    empty = np.isnan(y).mean(axis=(0, 1))
    expected = (1 - mm.success_rate) ** 3
    assert (np.abs(empty - expected) <= 3 * np.sqrt(expected * (1 - expected) / 80_000)).all()


def test_fit_refuses_a_database_without_every_method(tmp_path: Path) -> None:
    tables = known_tables(8, 1, seed=1)
    oa = tables["trials"]["method"] == "OA"
    gone = set(tables["trials"].loc[oa, "id"])
    tables = {
        **tables,
        "trials": tables["trials"][~oa],
        "samples": tables["samples"][~tables["samples"]["trial_id"].isin(gone)],
    }
    url = write_db(tmp_path / "no_oa.db", tables)
    with pytest.raises(NoDataError, match="no completed trial of method"):
        pw.fit_power_model(url, methods=METHODS)


def test_effect_scale_scales_the_differences_only() -> None:
    model = population_model()
    half = model.with_effect_scale(0.5)
    for metric, mm in half.metrics.items():
        mu = model.metrics[metric].method_means
        np.testing.assert_allclose(mm.method_means - mm.method_means.mean(),
                                   0.5 * (mu - mu.mean()))  # fmt: skip
        assert mm.method_means.mean() == pytest.approx(mu.mean())
    assert "multiplied by 0.5" in half.effect_source
    with pytest.raises(InvalidOptionError):
        model.with_effect_scale(-1.0)


def test_parse_participants() -> None:
    assert pw.parse_participants("4:40:4") == list(range(4, 41, 4))
    assert pw.parse_participants("4:8") == [4, 5, 6, 7, 8]
    assert pw.parse_participants("16,4,8") == [4, 8, 16]
    for bad in ("40:4", "4:40:0", "a:b", "1:10", "", "4:8:2:1", "2000"):
        with pytest.raises(InvalidOptionError):
            pw.parse_participants(bad)


# ------------------------------------------------------------------ route (a)


def test_known_databases_give_back_the_drawn_metrics(tmp_path: Path) -> None:
    from analysis.load import load_study

    tables = known_tables(4, 1, seed=3)
    url = write_db(tmp_path / "k.db", tables)
    study = load_study(url)
    got = trial_metrics(study.trials, study.samples, study.environments).set_index("trial_id")
    assert len(got) == 4 * 16
    t = tables["trials"].set_index("id")
    np.testing.assert_allclose(got["duration_s"], t.loc[got.index, "duration_s"])
    assert got["cosine_e2"].between(0, 200).all() and (got["travel_cm"] > 0).all()


def test_cohort_analysis_study_and_vectorised_give_the_same_p(small_sweep: Path) -> None:
    url = f"sqlite:///{small_sweep / 'cells/c01/r00/study.db'}"
    study = pw.analyse_cohort(url, statistics="study")
    fast = pw.analyse_cohort(url, statistics="vectorised")
    assert list(study["test"]) == list(fast["test"]) and len(study) == 4 * 8
    for a, b in zip(study["p"], fast["p"], strict=True):
        assert close(a, b)
    assert (study["reached"] == fast["reached"]).all()


def test_sweep_power_counts_complete_cohorts(small_sweep: Path) -> None:
    sweep = pw.read_sweep(small_sweep)
    assert sweep.participant_counts == [4, 8] and sweep.groups == [""]
    result = pw.sweep_power(sweep)
    assert result.studies == 2 and result.skipped == 2
    c = result.curves
    assert set(c["n"]) == {4, 8} and (c["route"] == "a").all()
    studies = c.groupby("n")["studies"].unique()
    assert list(studies[4]) == [1] and list(studies[8]) == [1]
    outcomes = result.outcomes
    for (metric, test, n), part in outcomes.groupby(["metric", "test", "n"]):
        row = c[(c["metric"] == metric) & (c["test"] == test) & (c["n"] == n)].iloc[0]
        assert row["reached"] == part["reached"].sum()
        assert row["ci_low"] <= row["power"] <= row["ci_high"]
    assert any("not complete" in note for note in result.notes)


def one_cell_manifest(field: str, value: object, fixed: Mapping[str, object]) -> dict[str, Any]:
    """A well-formed manifest of one cell setting ``field`` to ``value``, one cohort."""
    return {
        "format": 1, "name": "s", "base_protocol": str(DEFAULT_PROTOCOL), "base_hash": "0" * 64,
        "replicates": 1, "grid": {field: [value]}, "fixed": dict(fixed),
        "cells": [{"id": "c00", "settings": {field: value}, "label": f"{field}={value}",
                   "cohorts": [{"replicate": 0, "seed": 1, "dir": "cells/c00/r00",
                                "db": "cells/c00/r00/study.db", "protocol_hash": "0" * 64,
                                "participants": 4, "complete": True}]}],
    }  # fmt: skip


def test_read_sweep_refuses_what_is_not_a_participant_sweep(tmp_path: Path) -> None:
    """The manifest's own checks are `analysis.sweep.read_manifest`'s; power adds the grid's n."""
    path = tmp_path / "manifest.json"

    def refusal(manifest: object, kind: type[Exception] = ManifestError) -> str:
        path.write_text(manifest if isinstance(manifest, str) else json.dumps(manifest))
        with pytest.raises(kind) as e:
            pw.read_sweep(tmp_path)
        text = str(e.value)
        assert "\n" not in text and str(path) in text
        # well-formed but not over design.participants is an InvalidOptionError of its own
        assert isinstance(e.value, ManifestError) == (kind is ManifestError)
        return text

    with pytest.raises(ManifestError, match=r"^no manifest\.json in .*: not a sweep folder"):
        pw.read_sweep(tmp_path)
    with pytest.raises(ManifestError, match="does not exist"):
        pw.read_sweep(tmp_path / "nothing")
    assert "is not valid JSON" in refusal("{not json")
    good = one_cell_manifest("design.participants", 4, {"design.sets": 1})
    no_db = {**good, "cells": [{**good["cells"][0], "cohorts": [{"replicate": 0}]}]}
    assert "lacks cells[0].cohorts[0].db" in refusal(no_db)
    assert "cells is empty" in refusal({**good, "cells": []})
    floor = one_cell_manifest("controllers.fisher.eigen_floor_per_m", 0.5, {})
    fixed = {**floor, "fixed": {"design.participants": 8}}
    for manifest, message in ((fixed, "fixes design.participants at 8"),
                              (floor, "its grid has no design.participants")):  # fmt: skip
        text = refusal(manifest, InvalidOptionError)
        assert message in text and "whose grid varies design.participants" in text
    path.write_text(json.dumps(good))
    sweep = pw.read_sweep(tmp_path)  # the good one reads, paths resolved against the folder
    (cohort,) = sweep.cohorts
    assert cohort.db_path == tmp_path.resolve() / "cells/c00/r00/study.db" and cohort.db_missing
    assert sweep.participant_counts == [4] and sweep.groups == [""] and sweep.name == "s"


def test_sweep_power_skips_a_complete_cohort_without_its_database(
    tmp_path: Path, small_sweep: Path
) -> None:
    folder = tmp_path / "gone"
    shutil.copytree(small_sweep, folder)
    (folder / "cells/c00/r00/study.db").unlink()
    result = pw.sweep_power(pw.read_sweep(folder), statistics="vectorised")
    assert result.studies == 1 and result.skipped == 3
    assert set(result.curves["n"]) == {8}
    assert any(
        "c00 r00: marked complete, but its database cells/c00/r00/study.db does not exist" in n
        for n in result.notes
    )


def test_sweep_groups_by_the_other_grid_settings(tmp_path: Path, small_sweep: Path) -> None:
    folder = tmp_path / "two"
    shutil.copytree(small_sweep, folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["grid"]["controllers.fisher.eigen_floor_per_m"] = [0.5, 1.0]
    for i, cell in enumerate(manifest["cells"]):
        cell["settings"]["controllers.fisher.eigen_floor_per_m"] = [0.5, 1.0][i]
    (folder / "manifest.json").write_text(json.dumps(manifest))
    sweep = pw.read_sweep(folder)
    assert sweep.groups == [
        "controllers.fisher.eigen_floor_per_m=0.5",
        "controllers.fisher.eigen_floor_per_m=1.0",
    ]
    result = pw.sweep_power(sweep, statistics="vectorised")
    # one curve per floor, each with its one complete cohort
    assert sorted(set(zip(result.curves["group"], result.curves["n"], strict=True))) == [
        ("controllers.fisher.eigen_floor_per_m=0.5", 4),
        ("controllers.fisher.eigen_floor_per_m=1.0", 8),
    ]


@pytest.mark.slow
def test_route_a_agrees_with_route_b_on_one_population(tmp_path: Path) -> None:
    """Route (a) on 2 x 160 cohorts of `POPULATION` against route (b) fitted to a pilot of it.

    Sweep: n = 4 and 8 participants, 1 set (4 trials per method), 160 cohorts
    each, analysed with the vectorised statistics (equal to the study's to
    1e-9, test_cohort_analysis_study_and_vectorised_give_the_same_p). Pilot:
    200 participants x 3 sets of the same population, another seed. Route (b):
    4,000 studies per point.

    Error of a difference (a - b) at one point: the binomial MC error of both,
    p (1 - p) (1/160 + 1/4000) at the pooled p, plus the pilot's estimation
    error of the method means, the SD of route (b)'s power over 40 draws of
    the means from their REML sampling distribution with common random
    numbers (`effect_uncertainty`; the variance components' error is left
    out: with 200 x 12 trials per method it moves the power by about 0.01).
    Points with a pooled power in [0.05, 0.95] are compared (near 0 or 1 the
    normal approximation of a binomial fails); every |z| must stay within the
    Bonferroni bound of a family error rate of 1 % over them. The same bound
    holds for route (b) with the true parameters, and fails for a model without
    the participant x method component, so the comparison can tell.
    """
    counts, replicates, k = (4, 8), 160, 4
    sweep = pw.read_sweep(write_sweep(tmp_path / "sweep", counts, replicates, seed=50_000))
    a = pw.sweep_power(sweep, statistics="vectorised").curves
    pilot = write_db(tmp_path / "pilot.db", known_tables(200, 3, seed=99))
    model = pw.fit_power_model(pilot)
    sims = 4000
    b = pw.simulate_power(model, counts, trials_per_method=k, simulations=sims, seed=1).curves
    spread = pw.effect_uncertainty(
        model, counts, trials_per_method=k, draws=40, simulations=1000, seed=2
    ).set_index(["metric", "test", "n"])["power_sd"]
    truth = pw.simulate_power(population_model(), counts, trials_per_method=k, simulations=sims,
                              seed=1).curves  # fmt: skip
    lean = population_model()
    for metric in METRICS:
        lean = dataclasses_replace_metric(lean, metric, sd_participant_method=0.0)
    wrong = pw.simulate_power(lean, counts, trials_per_method=k, simulations=sims, seed=1).curves

    def z_scores(b_curves: pd.DataFrame, pilot_sd: pd.Series | None) -> pd.Series:
        keys = ["metric", "test", "n"]
        both = a.merge(b_curves, on=keys, suffixes=("_a", "_b"))
        both = both[both["test"] != pw.ANOVA_UNCORRECTED]
        pooled = (replicates * both["power_a"] + sims * both["power_b"]) / (replicates + sims)
        both = both[(pooled >= 0.05) & (pooled <= 0.95)]
        pooled = pooled[both.index]
        var = pooled * (1 - pooled) * (1 / replicates + 1 / sims)
        if pilot_sd is not None:
            var = var + pilot_sd.reindex(pd.MultiIndex.from_frame(both[keys])).to_numpy() ** 2
        return (both["power_a"] - both["power_b"]) / np.sqrt(var)

    z_fit, z_true, z_wrong = z_scores(b, spread), z_scores(truth, None), z_scores(wrong, None)
    assert len(z_fit) >= 20, len(z_fit)
    bound = sps.norm.ppf(1 - 0.01 / (2 * len(z_fit)))
    assert z_fit.abs().max() <= bound, (z_fit.abs().max(), bound)
    assert z_true.abs().max() <= sps.norm.ppf(1 - 0.01 / (2 * len(z_true)))
    assert z_wrong.abs().max() > sps.norm.ppf(1 - 0.01 / (2 * len(z_wrong)))


# ------------------------------------------------------------------ the report


def _curve(
    route: str, metric: str, test: str, powers: Mapping[int, float]
) -> list[dict[str, object]]:
    return [
        {"route": route, "group": "", "metric": metric, "test": test, "n": n, "studies": 100,
         "reached": round(100 * p), "power": p, "ci_low": max(p - 0.1, 0),
         "ci_high": min(p + 0.1, 1), "mc_se": 0.04}
        for n, p in powers.items()
    ]  # fmt: skip


def _design(unit: int = 4) -> pw.StudyDesign:
    return pw.StudyDesign(methods=METHODS, environments=("E1", "E2", "E3", "E4"), sets=3,
                          participants=16, balanced_unit=unit, source="test")  # fmt: skip


def test_smallest_n_needs_the_power_to_stay_above_target() -> None:
    rows = _curve("b", "duration_s", pw.ANOVA_GG, {4: 0.5, 8: 0.82, 12: 0.79, 16: 0.9, 20: 0.95})
    rows += _curve("b", "travel_cm", pw.ANOVA_GG, {4: 0.2, 8: 0.4, 12: 0.6, 16: 0.7, 20: 0.75})
    table = pw.smallest_n(pd.DataFrame(rows), 0.8).set_index("metric")
    assert table.loc["duration_s", "n_target"] == 16
    assert np.isnan(table.loc["travel_cm", "n_target"])
    assert table.loc["travel_cm", "power_max_n"] == 0.75


def test_choose_sample_size_takes_the_largest_need_and_balances() -> None:
    rows = _curve("b", "duration_s", pw.ANOVA_GG, {4: 0.5, 6: 0.85, 8: 0.9, 10: 0.95, 12: 0.97})
    rows += _curve("b", "travel_cm", pw.ANOVA_GG, {4: 0.3, 6: 0.6, 8: 0.7, 10: 0.85, 12: 0.9})
    n, why = pw.choose_sample_size(pd.DataFrame(rows), _design(4), 0.8)
    assert n == 12 and "multiple of 4" in why
    n, why = pw.choose_sample_size(pd.DataFrame(rows), _design(2), 0.8)
    assert n == 10
    n, why = pw.choose_sample_size(pd.DataFrame(rows), _design(2), 0.96)
    assert n is None and "Travel Dist." in why


def test_report_has_the_curves_the_smallest_n_and_the_preregistration(
    pilot_model: pw.PowerModel, small_sweep: Path, tmp_path: Path
) -> None:
    model = pilot_model
    design = _design()
    result = pw.simulate_power(model, [4, 8, 12, 16], trials_per_method=design.trials_per_method,
                               simulations=300)  # fmt: skip
    sweep = pw.read_sweep(small_sweep)
    sweep_result = pw.sweep_power(sweep, statistics="vectorised")
    paths = pw.write_power_report(
        tmp_path,
        pw.ReportInputs(design=design, alpha=0.05, target=0.8, model_result=result, model=model,
                        sweep_result=sweep_result, sweep=sweep, simulations=300),
    )  # fmt: skip
    assert [p.name for p in paths] == ["power.md", "power.png", "power.csv"]
    assert all(p.stat().st_size > 0 for p in paths)
    text = paths[0].read_text()
    for heading in ("## Route (b): the fitted model", "## Route (a): the sweep",
                    "## Smallest n reaching power 0.8", "## Preregistration",
                    "### Analysis plan"):  # fmt: skip
        assert heading in text
    assert "Effect sizes assumed: The method means fitted (REML)" in text
    assert "Greenhouse-Geisser" in text and "Holm" in text and "48 analysed trials" in text
    assert "sweep (a)" in text and "model (b)" in text  # side by side
    csv = pd.read_csv(paths[2])
    assert list(csv.columns) == list(pw.CURVE_COLUMNS) and set(csv["route"]) == {"a", "b"}


# ------------------------------------------------------------------ the command


def _invoke(args: list[str]) -> tuple[int, str]:
    from study.cli.power_cmd import app

    result = CliRunner().invoke(app, args)
    return result.exit_code, result.output


def test_cli_route_b(pilot_db: str, tmp_path: Path) -> None:
    db = pilot_db.removeprefix("sqlite:///")
    code, output = _invoke(["--db", db, "--out", str(tmp_path / "out"), "--protocol",
                            str(DEFAULT_PROTOCOL), "--participants", "4:16:4",
                            "--simulations", "200", "--effect-scale", "0.8"])  # fmt: skip
    assert code == 0, output
    assert "simulated studies" in output and "N = " in output
    text = (tmp_path / "out" / "power.md").read_text()
    assert "multiplied by 0.8 (--effect-scale)" in text and "--effect-scale 0.8" in text
    csv = pd.read_csv(tmp_path / "out" / "power.csv")
    assert sorted(csv["n"].unique()) == [4, 8, 12, 16] and (csv["studies"] == 200).all()


def test_cli_route_a_and_both(pilot_db: str, small_sweep: Path, tmp_path: Path) -> None:
    code, output = _invoke(["--sweep", str(small_sweep), "--out", str(tmp_path / "a")])
    assert code == 0, output
    text = (tmp_path / "a" / "power.md").read_text()
    assert "## Route (a): the sweep" in text and "cells/c00/r00/protocol.toml" in text
    db = pilot_db.removeprefix("sqlite:///")
    code, output = _invoke(["--db", db, "--sweep", str(small_sweep), "--out", str(tmp_path / "ab"),
                            "--simulations", "100", "--participants", "4,8"])  # fmt: skip
    assert code == 0, output
    csv = pd.read_csv(tmp_path / "ab" / "power.csv")
    assert set(csv["route"]) == {"a", "b"}
    # the sweep's design (1 set) is the simulated one, so both routes have the same studies
    assert (
        "1 set(s) x 4 environments = 4 analysed trials"
        in (tmp_path / "ab" / "power.md").read_text()
    )


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--out", "OUT"], "give --db PILOT.db"),
        (["--db", "MISSING.db", "--out", "OUT"], "no database at"),
        (["--db", "PILOT", "--out", "OUT", "--participants", "40:4"], "START:STOP:STEP"),
        (["--db", "PILOT", "--out", "OUT", "--participants", "1:8"], "at least 2"),
        (["--db", "PILOT", "--out", "OUT", "--alpha", "1.5"], "--alpha"),
        (["--db", "PILOT", "--out", "OUT", "--effect-scale", "-1"], "--effect-scale"),
        (["--db", "PILOT", "--out", "OUT"], "stores no protocol"),
        (["--db", "NO_OA", "--out", "OUT", "--protocol", "PROTOCOL"], "no completed trial"),
        (["--sweep", "EMPTY", "--out", "OUT"], "no manifest.json"),
        (["--sweep", "FIXED", "--out", "OUT"], "whose grid varies"),
    ],
)
def test_cli_bad_input_is_one_line_and_exit_2(
    args: list[str], message: str, pilot_db: str, tmp_path: Path
) -> None:
    tables = known_tables(4, 1, seed=1)
    oa = tables["trials"]["method"] == "OA"
    no_oa = write_db(tmp_path / "no_oa.db", {**tables, "trials": tables["trials"][~oa],
                     "samples": tables["samples"][~tables["samples"]["trial_id"].isin(
                         set(tables["trials"].loc[oa, "id"]))]})  # fmt: skip
    (tmp_path / "empty").mkdir()
    (tmp_path / "fixed").mkdir()
    (tmp_path / "fixed" / "manifest.json").write_text(
        json.dumps(one_cell_manifest("design.sets", 1, {}))
    )
    names = {
        "OUT": str(tmp_path / "out"), "MISSING.db": str(tmp_path / "missing.db"),
        "PILOT": pilot_db.removeprefix("sqlite:///"), "NO_OA": no_oa.removeprefix("sqlite:///"),
        "PROTOCOL": str(DEFAULT_PROTOCOL), "EMPTY": str(tmp_path / "empty"),
        "FIXED": str(tmp_path / "fixed"),
    }  # fmt: skip
    code, output = _invoke([names.get(a, a) for a in args])
    assert code == 2, output
    lines = [line for line in output.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and message in lines[0], output
    if message == "whose grid varies":
        assert "grid has no design.participants" in lines[0]

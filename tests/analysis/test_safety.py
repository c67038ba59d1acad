"""The safety measure (did the gripper centre enter the pole, how deep, how long) on known paths."""

import re
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.stats import ttest_rel
from statsmodels.stats.contingency_tables import cochrans_q

from analysis import tables
from analysis.errors import AnalysisWarning
from analysis.metrics import ENTRY_EPS_M, METRICS, SAFETY_METRICS, trial_metrics
from analysis.report import analyze
from analysis.stats import analyse_safety, cochran, pairwise, safety_cell_means
from tests.analysis.conftest import Tables

OBSTACLE = {"x_m": 0.25, "y_m": 0.25, "radius_m": 0.03}
ENVIRONMENTS = pd.DataFrame([{"study_id": 1, "name": "E1", "spec": {"obstacle": OBSTACLE}}])


def _trial(trial_id: int, participant: str = "P01", method: str = "NG", **kw) -> dict:
    row = {
        "trial_id": trial_id,
        "participant": participant,
        "method": method,
        "environment": "E1",
        "set_index": 1,
        "episode_index": trial_id,
        "attempt": 1,
        "study_id": 1,
        "practice": False,
        "status": "completed",
        "outcome": "success",
        "success": True,
        "duration_s": 10.0,
    }
    row.update(kw)
    return row


def _samples(
    trial_id: int,
    distance_m: list[float] | np.ndarray,
    t_s: list[float] | np.ndarray | None = None,
    xy: np.ndarray | None = None,
) -> pd.DataFrame:
    """Samples of one trial at 10 Hz (or at ``t_s``) with the given surface distances."""
    d = np.asarray(distance_m, dtype=float)
    n = len(d)
    xy = np.zeros((n, 2)) if xy is None else xy
    return pd.DataFrame(
        {
            "trial_id": trial_id,
            "step": np.arange(n),
            "t_s": np.arange(n) * 0.1 if t_s is None else np.asarray(t_s, dtype=float),
            "x_m": xy[:, 0],
            "y_m": xy[:, 1],
            "user_vx": 1.0,
            "user_vy": 0.0,
            "cmd_vx": 1.0,
            "cmd_vy": 0.0,
            "obstacle_distance_m": d,
        }
    )


def _safety_of(samples: pd.DataFrame, trial_ids: list[int] | None = None) -> pd.DataFrame:
    ids = trial_ids if trial_ids is not None else sorted(samples["trial_id"].unique())
    trials = pd.DataFrame([_trial(i) for i in ids])
    m = trial_metrics(trials, samples, ENVIRONMENTS)
    return m.set_index("trial_id")[["proximity_cm", *SAFETY_METRICS]]


# --------------------------------------------------------------------------- per trial


def test_a_path_that_stays_outside_did_not_enter() -> None:
    m = _safety_of(_samples(1, [0.10, 0.05, 0.01, 0.004, 0.02, 0.08]))
    assert not bool(m.at[1, "entered"])  # False, not NA (bool(NA) raises)
    assert m.at[1, "depth_cm"] == 0.0
    assert m.at[1, "time_inside_s"] == 0.0
    assert m.at[1, "proximity_cm"] == pytest.approx(0.4)


def test_in_and_out_gives_the_known_depth_and_time() -> None:
    # inside at samples 2, 3, 4; each lasts until the next sample (irregular times):
    # 0.40 - 0.20, 0.45 - 0.40, 0.60 - 0.45 -> 0.2 + 0.05 + 0.15 = 0.4 s
    d = [0.02, 0.005, -0.004, -0.012, -0.007, 0.003, 0.01]
    t = [0.0, 0.1, 0.2, 0.4, 0.45, 0.6, 0.7]
    m = _safety_of(_samples(1, d, t))
    assert bool(m.at[1, "entered"])
    assert m.at[1, "depth_cm"] == pytest.approx(1.2)
    assert m.at[1, "depth_cm"] == pytest.approx(-m.at[1, "proximity_cm"])
    assert m.at[1, "time_inside_s"] == pytest.approx(0.4)


def test_a_trial_ending_inside_counts_its_last_sample_as_the_interval_before() -> None:
    # the last sample has no next one: it lasts as long as the one before it
    # (0.55 - 0.30 = 0.25 s), not the trial's median step (0.1 s)
    d = [0.01, 0.01, 0.01, -0.01, -0.02]
    t = [0.0, 0.1, 0.2, 0.3, 0.55]
    m = _safety_of(_samples(1, d, t))
    assert m.at[1, "time_inside_s"] == pytest.approx(0.25 + 0.25)
    assert m.at[1, "depth_cm"] == pytest.approx(2.0)


@pytest.mark.parametrize(
    "distance_m",
    [
        [0.02, 0.0, 0.0, 0.01],  # touches the surface exactly
        [0.02, 0.0, 0.03],  # one touch
        [0.0, 0.0, 0.0],  # slides along the surface the whole trial
        [0.02, -0.5 * ENTRY_EPS_M, 0.02],  # round-off of a touch
    ],
)
def test_grazing_the_surface_is_not_an_entry(distance_m: list[float]) -> None:
    m = _safety_of(_samples(1, distance_m))
    assert not bool(m.at[1, "entered"])
    assert m.at[1, "depth_cm"] == 0.0
    assert m.at[1, "time_inside_s"] == 0.0


def test_a_path_tangent_to_the_pole_from_the_spec_is_grazing() -> None:
    # positions on the cylinder's circle: hypot - radius is round-off around 0
    angle = np.linspace(0.0, np.pi, 25)
    xy = np.column_stack(
        [
            OBSTACLE["x_m"] + OBSTACLE["radius_m"] * np.cos(angle),
            OBSTACLE["y_m"] + OBSTACLE["radius_m"] * np.sin(angle),
        ]
    )
    m = _safety_of(_samples(1, np.full(25, np.nan), xy=xy))
    assert m.at[1, "proximity_cm"] == pytest.approx(0.0, abs=1e-9)
    assert not bool(m.at[1, "entered"])
    assert m.at[1, "depth_cm"] == 0.0 and m.at[1, "time_inside_s"] == 0.0


def test_null_distances_fall_back_to_the_environment_spec() -> None:
    # straight through the pole along its axis' y, x = 0.15 .. 0.35 every 1 cm at 10 Hz;
    # inside where |x - 0.25| < 0.03: x = 0.23 .. 0.27 (0.22 and 0.28 graze), 5 samples
    x = np.linspace(0.15, 0.35, 21)
    xy = np.column_stack([x, np.full_like(x, OBSTACLE["y_m"])])
    d = np.full(21, np.nan)
    d[:3] = [0.07, 0.06, 0.05]  # recorded ones are used as they are
    m = _safety_of(_samples(1, d, xy=xy))
    assert bool(m.at[1, "entered"])
    assert m.at[1, "depth_cm"] == pytest.approx(3.0)
    assert m.at[1, "time_inside_s"] == pytest.approx(0.5)


def test_a_trial_without_any_distance_is_unknown_not_safe() -> None:
    trials = pd.DataFrame([_trial(1), _trial(2)])
    samples = _samples(1, [np.nan, np.nan, np.nan])
    m = trial_metrics(trials, samples).set_index("trial_id")  # no spec to fall back to
    assert m["entered"].dtype == "boolean"
    assert m["entered"].isna().all()  # trial 1: no distance, trial 2: no samples
    assert m[["depth_cm", "time_inside_s"]].isna().all().all()


def test_unknown_sample_times_leave_the_time_inside_unknown() -> None:
    no_times = _samples(1, [0.01, -0.01, 0.01]).drop(columns="t_s")
    no_times = pd.concat([no_times, _samples(2, [0.01, 0.02]).drop(columns="t_s")])
    m = _safety_of(no_times)
    assert bool(m.at[1, "entered"]) and m.at[1, "depth_cm"] == pytest.approx(1.0)
    assert np.isnan(m.at[1, "time_inside_s"])
    assert m.at[2, "time_inside_s"] == 0.0  # never inside: no time to know
    single = _safety_of(_samples(3, [-0.01]))  # one sample: no interval to measure
    assert bool(single.at[3, "entered"]) and np.isnan(single.at[3, "time_inside_s"])


def test_trials_in_one_frame_do_not_leak_into_each_other() -> None:
    # 1 ends inside (its last sample lasts as the one before, never up to trial 2's
    # first time, which restarts at 0); 2 starts inside; 3 stays out; 4 grazes.
    parts = {
        1: _samples(1, [0.02, 0.01, -0.01, -0.02], [0.0, 0.1, 0.2, 0.3]),
        2: _samples(2, [-0.005, 0.01, 0.02], [0.0, 0.2, 0.3]),
        3: _samples(3, [0.03, 0.02, 0.03]),
        4: _samples(4, [0.01, 0.0, 0.01]),
    }
    together = pd.concat([parts[k] for k in (3, 1, 4, 2)], ignore_index=True)  # unsorted
    m = _safety_of(together)
    expected = {
        1: (True, 2.0, 0.2),
        2: (True, 0.5, 0.2),
        3: (False, 0.0, 0.0),
        4: (False, 0.0, 0.0),
    }
    for tid, (entered, depth, inside) in expected.items():
        assert bool(m.at[tid, "entered"]) is entered, tid
        assert m.at[tid, "depth_cm"] == pytest.approx(depth), tid
        assert m.at[tid, "time_inside_s"] == pytest.approx(inside), tid
        alone = _safety_of(parts[tid])
        pd.testing.assert_series_equal(alone.loc[tid], m.loc[tid], check_names=False)


def test_table_one_keeps_the_papers_four_metrics() -> None:
    assert METRICS == ("duration_s", "travel_cm", "proximity_cm", "cosine_e2")
    assert SAFETY_METRICS == ("entered", "depth_cm", "time_inside_s")


# --------------------------------------------------------------------------- cells, table, stats


def _trial_rows(rows: list[tuple[str, str, bool, float, float]]) -> pd.DataFrame:
    frame = pd.DataFrame(
        rows, columns=["participant", "method", "entered", "depth_cm", "time_inside_s"]
    )
    frame["entered"] = frame["entered"].astype("boolean")
    return frame


def test_cells_and_table_count_pooled_and_per_participant() -> None:
    trials = _trial_rows(
        [
            # P01: NG 1 of 2 entered (2 cm, 0.5 s); DC none
            ("P01", "NG", True, 2.0, 0.5),
            ("P01", "NG", False, 0.0, 0.0),
            ("P01", "DC", False, 0.0, 0.0),
            ("P01", "DC", False, 0.0, 0.0),
            # P02: NG 2 of 2 (1 and 3 cm, 0.1 and 0.3 s); DC 1 of 2 (0.5 cm, 0.2 s)
            ("P02", "NG", True, 1.0, 0.1),
            ("P02", "NG", True, 3.0, 0.3),
            ("P02", "DC", True, 0.5, 0.2),
            ("P02", "DC", False, 0.0, 0.0),
        ]
    )
    cells = safety_cell_means(trials, ["P01", "P02"], ["DC", "NG"]).set_index(
        ["participant", "method"]
    )
    assert cells.loc[("P01", "NG"), "entered_pct"] == 50.0
    assert cells.loc[("P02", "NG"), "depth_cm"] == pytest.approx(2.0)  # mean over entries
    assert cells.loc[("P02", "NG"), "deepest_cm"] == pytest.approx(3.0)
    assert np.isnan(cells.loc[("P01", "DC"), "depth_cm"])  # no entry: no depth
    assert cells.loc[("P01", "DC"), "deepest_cm"] == 0.0
    assert cells.loc[("P01", "DC"), "entered_any"] == 0.0
    assert cells.loc[("P02", "NG"), "time_inside_s"] == pytest.approx(0.2)  # per trial
    assert cells.loc[("P02", "NG"), "total_time_inside_s"] == pytest.approx(0.4)

    table = tables.safety_table(cells.reset_index(), levels=["DC", "NG"]).set_index("method")
    assert (table.at["NG", "n_entered"], table.at["NG", "n_trials"]) == (3, 4)
    assert table.at["NG", "entered_pct"] == pytest.approx(75.0)  # pooled
    assert table.at["NG", "entered_pct_mean"] == pytest.approx(75.0)  # (50 + 100) / 2
    assert table.at["NG", "entered_pct_sd"] == pytest.approx(np.std([50, 100], ddof=1))
    assert table.at["NG", "depth_cm_mean"] == pytest.approx((2.0 + 2.0) / 2)
    assert table.at["DC", "depth_cm_n"] == 1 and np.isnan(table.at["DC", "depth_cm_sd"])
    assert table.at["NG", "deepest_cm"] == pytest.approx(3.0)
    assert table.at["NG", "time_inside_s_mean"] == pytest.approx((0.25 + 0.2) / 2)
    assert table.at["NG", "total_time_inside_s"] == pytest.approx(0.9)
    md = tables.safety_table_markdown(table.reset_index())
    assert "3 / 4 (75.0 %)" in md and "1 / 4 (25.0 %)" in md
    tex = tables.safety_table_latex(table.reset_index())
    assert r"\toprule" in tex and r"75.0 \%" in tex and r"$\pm$" in tex


def test_an_entry_of_unknown_duration_leaves_its_cells_time_unknown() -> None:
    trials = _trial_rows(
        [
            ("P01", "NG", True, 1.0, np.nan),
            ("P01", "NG", False, 0.0, 0.0),
            ("P01", "DC", True, 1.0, 0.2),
            ("P01", "DC", pd.NA, np.nan, np.nan),  # no distance: not counted
        ]
    )
    cells = safety_cell_means(trials, ["P01"], ["DC", "NG"]).set_index("method")
    assert np.isnan(cells.at["NG", "time_inside_s"]) and np.isnan(
        cells.at["NG", "total_time_inside_s"]
    )
    assert cells.at["NG", "n_entered"] == 1 and cells.at["NG", "depth_cm"] == 1.0
    assert cells.at["DC", "n_trials"] == 1 and cells.at["DC", "time_inside_s"] == pytest.approx(0.2)


def test_a_method_without_entries_reads_no_entry() -> None:
    trials = _trial_rows([("P01", "DC", False, 0.0, 0.0), ("P01", "NG", True, 1.0, 0.1)])
    table = tables.safety_table(safety_cell_means(trials, ["P01"], ["DC", "NG"]))
    md = tables.safety_table_markdown(table)
    assert re.search(r"\| DC +\| 0 / 1 \(0\.0 %\) .*\| no entry ", md)


def test_cochran_matches_statsmodels_and_refuses_missing_cells() -> None:
    rng = np.random.default_rng(4)
    wide = (rng.random((12, 4)) < [0.1, 0.5, 0.3, 0.6]).astype(float)
    long = pd.DataFrame(wide, columns=["DC", "NG", "LB", "OA"]).rename_axis("participant")
    long = long.reset_index().melt(id_vars="participant", var_name="method", value_name="any")
    row = cochran(long, "any").iloc[0]
    expected = cochrans_q(wide)
    assert row["status"] == "ok" and row["dof"] == 3 and row["n_subjects"] == 12
    assert row["Q"] == pytest.approx(expected.statistic)
    assert row["p"] == pytest.approx(expected.pvalue)
    long.loc[0, "any"] = np.nan
    assert cochran(long, "any").iloc[0]["status"] == "refused"
    constant = long.assign(any=1.0)
    assert cochran(constant, "any").iloc[0]["status"] == "undefined"


def test_no_entry_at_all_is_a_sentence_not_nan() -> None:
    trials = _trial_rows(
        [(p, m, False, 0.0, 0.0) for p in ("P01", "P02", "P03") for m in ("DC", "NG")]
    )
    cells = safety_cell_means(trials, ["P01", "P02", "P03"], ["DC", "NG"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning, no crash
        result = analyse_safety(cells, levels=["DC", "NG"])
    assert result.n_entered == 0 and result.metrics == {}
    assert result.notes == (
        "No analysed trial entered the obstacle (0 of 6): every method has 0 % entries, no "
        "depth and no time inside, so there is nothing to test.",
    )
    assert result.cochran.iloc[0]["status"] == "undefined"


def test_depth_needs_two_participants_who_entered() -> None:
    trials = _trial_rows(
        [("P01", "NG", True, 1.0, 0.1)]
        + [(p, m, False, 0.0, 0.0) for p in ("P01", "P02", "P03") for m in ("DC", "NG")]
    )
    cells = safety_cell_means(trials, ["P01", "P02", "P03"], ["DC", "NG"])
    result = analyse_safety(cells, levels=["DC", "NG"])
    assert set(result.metrics) == {"time_inside_s"}
    assert any("Depth is not tested: 0 participant(s) entered under two" in n for n in result.notes)
    assert result.cochran.iloc[0]["status"] == "ok"


# --------------------------------------------------------------------------- report


def _with_entries(tables_: Tables) -> tuple[Tables, dict[str, tuple[int, float, float]]]:
    """``tables_`` with every sample outside the pole, then known entries put in.

    Returns the tables and, per method, (trials entered, deepest cm, total s inside).
    """
    trials = tables_["trials"]
    samples = tables_["samples"].copy()
    samples["obstacle_distance_m"] = samples["obstacle_distance_m"].abs() + 0.01
    codes = tables_["participants"].set_index("id")["code"]
    done = trials[(trials["status"] == "completed") & ~trials["practice"].astype(bool)]
    done = done.assign(code=done["participant_id"].map(codes))
    period = 1.0 / float(done["control_rate_hz"].iloc[0])

    def first(code: str, method: str) -> int:
        return int(done[(done["code"] == code) & (done["method"] == method)]["id"].iloc[0])

    # (participant, method, steps inside, depth m)
    entries = [
        ("P01", "NG", 5, 0.01),
        ("P02", "NG", 3, 0.02),
        ("P01", "DC", 2, 0.003),
        ("P02", "DC", 1, 0.004),
        ("P03", "DC", 1, 0.005),
    ]
    for code, method, n_inside, depth in entries:
        mask = (samples["trial_id"] == first(code, method)) & samples["step"].between(
            10, 9 + n_inside
        )
        samples.loc[mask, "obstacle_distance_m"] = -depth
    out = dict(tables_)
    out["samples"] = samples
    expected = {
        "NG": (2, 2.0, 8 * period),
        "DC": (3, 0.5, 4 * period),
        "LB": (0, 0.0, 0.0),
        "OA": (0, 0.0, 0.0),
    }
    return out, expected


@pytest.fixture(scope="module")
def entered_db(small_tables: Tables, make_db: Callable[[Tables, str], str]) -> tuple[str, dict]:
    changed, expected = _with_entries(small_tables)
    return make_db(changed, "entries"), expected


def test_report_has_the_safety_table_after_table_one(entered_db, tmp_path: Path) -> None:
    db, expected = entered_db
    result = analyze(db, tmp_path, figures=False)
    text = result.report_path.read_text()
    sections = re.findall(r"^## (.+)$", text, flags=re.M)
    assert sections[sections.index("Table I") + 1] == "Safety"
    assert sections[sections.index("Safety") + 1] == "Statistics"
    safety_md = (tmp_path / "safety.md").read_text().strip()
    section = text[text.index("## Safety") : text.index("## Statistics")]
    assert safety_md in section
    assert "Cochran's Q(3) = " in section and "Friedman chi2(3) = " in section
    assert "**Time the gripper centre spent inside the obstacle** (s)" in section
    assert "Depth is the mean over a participant's entries" in section
    assert "nan" not in section.lower()
    table = result.safety_table.set_index("method")
    for method, (n, deepest, total) in expected.items():
        assert table.at[method, "n_entered"] == n, method
        assert table.at[method, "deepest_cm"] == pytest.approx(deepest), method
        assert table.at[method, "total_time_inside_s"] == pytest.approx(total), method
    assert re.search(r"\| NG +\| 2 / \d+ \(\d+\.\d %\)", safety_md)
    csv = pd.read_csv(tmp_path / "safety.csv").set_index("method")
    assert csv.at["NG", "n_entered"] == 2
    assert csv.at["NG", "total_time_inside_s"] == pytest.approx(expected["NG"][2])
    for name in ("safety.tex", "safety_cells.csv", "safety_cochran.csv", "safety_anova.csv"):
        assert (tmp_path / name).exists() and f"]({name})" in text
    metrics = pd.read_csv(tmp_path / "trial_metrics.csv")
    assert {"entered", "depth_cm", "time_inside_s", "safety_used"} <= set(metrics.columns)


def test_safety_counts_timeouts_that_table_one_leaves_out(entered_db, tmp_path: Path) -> None:
    db, _ = entered_db
    result = analyze(db, tmp_path, figures=False)
    m = result.trial_metrics
    assert m["timeout"].any()
    assert int(result.safety_table["n_trials"].sum()) == len(m)  # nothing excluded
    assert int(m["used"].sum()) == len(m) - int(m["timeout"].sum())


def test_report_without_any_entry_says_so_in_a_sentence(
    small_tables: Tables, make_db: Callable[[Tables, str], str], tmp_path: Path
) -> None:
    outside = dict(small_tables)
    samples = small_tables["samples"].copy()
    samples["obstacle_distance_m"] = samples["obstacle_distance_m"].abs() + 0.01
    outside["samples"] = samples
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AnalysisWarning)
        result = analyze(make_db(outside, "outside"), tmp_path, figures=False)
    text = result.report_path.read_text()
    section = text[text.index("## Safety") : text.index("## Statistics")]
    assert "No analysed trial entered the obstacle (0 of " in section
    assert "nan" not in section.lower() and "Cochran" not in section
    assert not (tmp_path / "safety_cochran.csv").exists()
    assert (result.safety_table["n_entered"] == 0).all()


def test_pairwise_tests_the_pairs_it_can_and_corrects_over_those() -> None:
    # depths of entries: DC and NG shared by P01..P03, LB only by P01 (no pair with LB)
    data = pd.DataFrame(
        {
            "participant": ["P01", "P02", "P03"] * 3,
            "method": ["DC"] * 3 + ["NG"] * 3 + ["LB"] * 3,
            "depth_cm": [0.5, 0.7, 0.4, 1.5, 2.1, 1.2, 0.9, np.nan, np.nan],
        }
    )
    res = pairwise(data, "depth_cm", levels=["DC", "NG", "LB"]).set_index(["A", "B"])
    assert res.at[("DC", "LB"), "n"] == 1 and np.isnan(res.at[("DC", "LB"), "p_holm"])
    assert "fewer than two participants" in res.at[("NG", "LB"), "note"]
    t = ttest_rel([0.5, 0.7, 0.4], [1.5, 2.1, 1.2])
    assert res.at[("DC", "NG"), "T"] == pytest.approx(t.statistic)
    assert res.at[("DC", "NG"), "p_unc"] == pytest.approx(t.pvalue)
    assert res.at[("DC", "NG"), "p_holm"] == pytest.approx(t.pvalue)  # the one test made

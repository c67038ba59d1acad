"""The Questionnaires analysis: tables against pandas, each scale's test, rankings, the report."""

from __future__ import annotations

import sqlite3
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pingouin as pg
import pytest
import scipy.stats

from analysis.questionnaires import (
    BUILTIN_INSTRUMENTS,
    SIMULATED_MARK,
    QuestionnaireResult,
    analyse_questionnaires,
    load_responses,
    pairwise_wilcoxon,
    ranking_figure,
    section_lines,
)
from analysis.report import AnalysisResult, Exclusion, analyze
from analysis.synthetic import (
    SyntheticAnswers,
    make_synthetic_responses,
    write_synthetic_responses,
    write_tables,
)
from tests.analysis.conftest import Tables, files_under, report_links

MakeDb = Callable[[Tables, str], str]


@pytest.fixture(scope="module")
def answers(small_tables: Tables) -> dict[str, pd.DataFrame]:
    return make_synthetic_responses(small_tables)


@pytest.fixture(scope="module")
def answered_db(small_tables: Tables, make_db: MakeDb) -> str:
    url = make_db(small_tables, "answered")
    write_synthetic_responses(url, small_tables)
    return url


@pytest.fixture(scope="module")
def result(answered_db: str, tmp_path_factory: pytest.TempPathFactory) -> QuestionnaireResult:
    return analyse_questionnaires(answered_db, tmp_path_factory.mktemp("q"))


def _long(tables: Tables, answers: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """Every item value beside its response, the participant's code joined (by hand)."""
    codes = tables["participants"].set_index("id")["code"]
    r = answers["responses"].assign(participant=lambda f: f["participant_id"].map(codes))
    return answers["response_items"].merge(
        r, left_on="response_id", right_on="id", suffixes=("_item", "")
    )


def _hand_cells(frame: pd.DataFrame, column: str = "value") -> pd.DataFrame:
    return frame.groupby(["participant", "method"])[column].mean().reset_index()


def _row(result: QuestionnaireResult, instrument: str, measure: str, method: str) -> pd.Series:
    s = result.summary
    part = s[(s["instrument"] == instrument) & (s["measure"] == measure) & (s["method"] == method)]
    assert len(part) == 1
    return part.iloc[0]


def test_the_tables_are_the_participant_means_summarised(result, small_tables, answers) -> None:
    long = _long(small_tables, answers)
    items = long[long["instrument"] == "trial_items"]
    for item in ("in_control", "robot_helped"):
        mine = items[items["item"] == item]
        cells = _hand_cells(mine)
        for method, part in cells.groupby("method"):
            v = part["value"]
            row = _row(result, "trial_items", item, str(method))
            assert row["n"] == len(v) == 6
            assert row["n_answers"] == int((mine["method"] == method).sum())
            assert row["mean"] == pytest.approx(v.mean())
            assert row["sd"] == pytest.approx(v.std(ddof=1))
            assert row["median"] == pytest.approx(v.median())
            assert (row["q1"], row["q3"]) == pytest.approx((v.quantile(0.25), v.quantile(0.75)))
    # the TLX score: one answer per participant x method, the mean of its six subscales
    tlx = answers["responses"][answers["responses"]["instrument"] == "nasa_tlx"]
    codes = small_tables["participants"].set_index("id")["code"]
    scores = tlx.assign(participant=tlx["participant_id"].map(codes))
    for method, part in scores.groupby("method"):
        row = _row(result, "nasa_tlx", "score", str(method))
        assert row["mean"] == pytest.approx(part["score"].mean())
        assert row["n"] == row["n_answers"] == 6
    # the known effects come through: LB is least in control, NG the least workload
    means = result.summary.set_index(["instrument", "measure", "method"])["mean"].sort_index()
    assert means["trial_items", "in_control"].idxmin() == "LB"
    assert means["nasa_tlx", "score"].idxmin() == "NG"


def test_an_interval_scale_gets_the_rm_anova_and_an_ordinal_one_friedman(
    result, small_tables, answers
) -> None:
    long = _long(small_tables, answers)
    tlx = result.stats["nasa_tlx.score"]
    assert tlx.test == "rm_anova" and tlx.scale == "interval"
    row = tlx.omnibus.iloc[0]
    assert row["test"] == "rm_anova" and row["status"] == "ok"
    scores = answers["responses"].query("instrument == 'nasa_tlx'")
    codes = small_tables["participants"].set_index("id")["code"]
    hand = scores.assign(participant=scores["participant_id"].map(codes))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pingouin's own pandas deprecation notices
        aov = pg.rm_anova(hand, dv="score", within="method", subject="participant", correction=True)
    assert row["F"] == pytest.approx(aov.iloc[0]["F"])
    assert row["p_gg"] == pytest.approx(aov.iloc[0]["p_GG_corr"])
    assert {"T", "p_holm", "hedges_g"} <= set(tlx.posthoc.columns)  # paired t-tests, Holm

    control = result.stats["trial_items.in_control"]
    assert control.test == "friedman" and control.scale == "ordinal"
    cells = _hand_cells(
        long[(long["instrument"] == "trial_items") & (long["item"] == "in_control")]
    )
    wide = cells.pivot(index="participant", columns="method", values="value")
    chi2, p = scipy.stats.friedmanchisquare(*(wide[m] for m in ("DC", "NG", "LB", "OA")))
    f = control.omnibus.iloc[0]
    assert (f["Q"], f["p"]) == pytest.approx((chi2, p))
    assert f["kendall_W"] == pytest.approx(chi2 / (6 * 3))
    # Wilcoxon signed-rank per pair, Holm by hand
    pairs = control.posthoc.set_index(["A", "B"])
    raw = {
        (a, b): scipy.stats.wilcoxon(wide[a], wide[b]).pvalue
        for a, b in [("DC", "NG"), ("DC", "LB"), ("DC", "OA"), ("NG", "LB"), ("NG", "OA"),
                     ("LB", "OA")]
    }  # fmt: skip
    order = sorted(raw, key=raw.get)
    holm, running = {}, 0.0
    for k, pair in enumerate(order):
        running = max(running, min(1.0, (len(order) - k) * raw[pair]))
        holm[pair] = running
    for pair, p_holm in holm.items():
        assert pairs.at[pair, "p_unc"] == pytest.approx(raw[pair])
        assert pairs.at[pair, "p_holm"] == pytest.approx(p_holm)


def test_the_test_follows_the_stored_scale_not_the_instrument(small_tables, make_db) -> None:
    rows = make_synthetic_responses(small_tables)
    rows["responses"] = rows["responses"].assign(
        scale=np.where(rows["responses"]["instrument"] == "trial_items", "interval", "ordinal")
    )
    url = make_db(small_tables, "flipped")
    write_tables(url, rows)
    q = analyse_questionnaires(url)
    assert q.stats["trial_items.in_control"].test == "rm_anova"
    assert q.stats["nasa_tlx.score"].test == "friedman"


def test_the_ranking_counts_mean_ranks_and_friedman(result, small_tables, answers) -> None:
    long = _long(small_tables, answers)
    ranks = long[long["instrument"] == "mode_ranking"]
    hand = pd.crosstab(ranks["method_item"], ranks["value"].astype(int))
    counts = result.ranking_counts["mode_ranking"].set_index("method")
    assert list(counts.index) == ["DC", "NG", "LB", "OA"]
    for method in counts.index:
        for r in range(1, 5):
            expected = int(hand.at[method, r]) if r in hand.columns else 0
            assert counts.at[method, f"rank_{r}"] == expected
    assert (counts.sum(axis=1) == 6).all() and (counts.sum(axis=0) == 6).all()
    mean_rank = ranks.groupby("method_item")["value"].mean()
    for method in counts.index:
        assert _row(result, "mode_ranking", "rank", method)["mean"] == pytest.approx(
            mean_rank[method]
        )
    wide = ranks.pivot(index="participant", columns="method_item", values="value")
    chi2, p = scipy.stats.friedmanchisquare(*(wide[m] for m in ("DC", "NG", "LB", "OA")))
    f = result.stats["mode_ranking.rank"].omnibus.iloc[0]
    assert (f["Q"], f["p"]) == pytest.approx((chi2, p))


def test_the_ranking_figure_stacks_the_counts() -> None:
    counts = pd.DataFrame(
        {"method": ["DC", "NG"], "rank_1": [1, 4], "rank_2": [3, 0]}
    )  # fmt: skip
    fig = ranking_figure(counts, "Preference")
    bars = {p.get_gid(): p for p in fig.axes[0].patches if p.get_gid()}
    assert bars["DC rank_1"].get_height() == 1 and bars["DC rank_2"].get_height() == 3
    assert bars["DC rank_2"].get_y() == 1  # stacked on rank 1
    assert bars["NG rank_1"].get_height() == 4 and bars["NG rank_2"].get_height() == 0


def test_the_figures_are_written_in_every_format(result) -> None:
    names = {p.name for p in result.files}
    for stem in ("trial_items_in_control", "trial_items_robot_helped", "nasa_tlx_score",
                 "mode_ranking_ranks"):  # fmt: skip
        for ext in ("png", "pdf", "svg"):
            assert f"{stem}.{ext}" in names
    assert not any(n.startswith("nasa_tlx_mental") for n in names)  # a score: its boxplot only
    for p in result.files:
        assert p.is_file() and p.stat().st_size > 0


@pytest.fixture(scope="module")
def report(answered_db: str, tmp_path_factory: pytest.TempPathFactory) -> AnalysisResult:
    return analyze(answered_db, tmp_path_factory.mktemp("report"))


def test_the_report_has_a_questionnaires_section_and_links_its_files(report) -> None:
    text = report.report_path.read_text()
    section = text[text.index("## Questionnaires") : text.index("## Figures")]
    assert f"All of these answers are {SIMULATED_MARK}" in section
    assert "### About this trial (`trial_items`)" in section
    assert "### Workload (NASA-TLX) (`nasa_tlx`)" in section
    row = _row(report.questionnaires, "trial_items", "in_control", "LB")
    line = f"| in_control   | LB       | 6   | {row['n_answers']}"
    assert line in section and f"{row['mean']:.2f} ± {row['sd']:.2f}" in section
    assert "`in_control` (ordinal): Friedman chi2(3) = " in section
    assert "`score` (interval): rm-ANOVA F(3, 15) = " in section
    assert "averaged over the participant's answers under each method" in section
    assert "![trial_items_in_control](questionnaires/trial_items_in_control.png)" in section
    written = files_under(report.out_dir) - {"report.md"}
    assert report_links(report.report_path) == written
    assert "questionnaires/summary.csv" in written


def test_answers_from_people_are_not_marked_simulated(small_tables, make_db, tmp_path) -> None:
    url = make_db(small_tables, "people")
    write_synthetic_responses(url, small_tables, SyntheticAnswers(source="browser"))
    q = analyse_questionnaires(url)  # no files: the text only
    text = "\n".join(section_lines(q, tmp_path))
    assert SIMULATED_MARK not in text and "browser: " in text


def test_mixed_sources_say_how_many_are_simulated(small_tables, make_db, tmp_path) -> None:
    rows = make_synthetic_responses(small_tables)
    simulated = rows["responses"]["instrument"] == "mode_ranking"
    rows["responses"] = rows["responses"].assign(source=np.where(simulated, "simulated", "browser"))
    url = make_db(small_tables, "mixed")
    write_tables(url, rows)
    q = analyse_questionnaires(url)  # no files: the text only
    text = "\n".join(section_lines(q, tmp_path))
    n = len(rows["responses"])
    assert f"**6 of {n} of these answers are {SIMULATED_MARK}**" in text
    assert f"**6 are {SIMULATED_MARK}.**" in text  # under the ranking only


def test_excluded_participants_and_trials_take_their_answers_along(answered_db, answers, tmp_path):
    trial_id = int(answers["responses"].query("instrument == 'trial_items'").iloc[0]["trial_id"])
    res = analyze(
        answered_db,
        tmp_path,
        figures=False,
        exclusions=[
            Exclusion("participant", "P02", "did not follow the instructions"),
            Exclusion("trial", str(trial_id), "joystick fault"),
        ],
    )
    q = res.questionnaires
    assert q is not None and "P02" not in set(q.values["participant"])
    assert trial_id not in set(q.values["trial_id"].dropna().astype(int))
    p02 = answers["responses"]["participant_id"] == 2
    assert q.excluded == {
        "answers of excluded participants": int(p02.sum()),
        "answers about excluded trials": 1,
    }
    assert (q.summary["n"] <= 5).all()
    text = res.report_path.read_text()
    assert f"Left out: {int(p02.sum())} answers of excluded participants." in text
    assert report_links(res.report_path) == files_under(res.out_dir) - {"report.md"}


def test_a_database_without_answers_says_there_were_none(small_db, tmp_path) -> None:
    res = analyze(small_db, tmp_path / "report", figures=False)
    text = res.report_path.read_text()
    assert "## Questionnaires\n\nNo questionnaire answers in the database" in text
    assert res.questionnaires is not None and res.questionnaires.files == []
    assert not (tmp_path / "report" / "questionnaires").exists()


def test_an_older_database_without_the_tables_reads_as_no_answers(small_db, tmp_path) -> None:
    path = tmp_path / "old.db"
    path.write_bytes(Path(small_db.removeprefix("sqlite:///")).read_bytes())
    with sqlite3.connect(path) as conn:
        conn.execute("DROP TABLE response_items")
        conn.execute("DROP TABLE responses")
    data = load_responses(f"sqlite:///{path}")
    assert data.responses.empty and data.values.empty
    q = analyse_questionnaires(f"sqlite:///{path}", tmp_path / "out")
    assert q.files == [] and "there were none" in "\n".join(section_lines(q, tmp_path))


def test_pairwise_wilcoxon_says_why_a_pair_is_not_tested() -> None:
    data = pd.DataFrame(
        {
            "participant": ["a", "b", "c"] * 3,
            "method": ["X"] * 3 + ["Y"] * 3 + ["Z"] * 3,
            "v": [1.0, 2.0, 3.0, 1.0, 2.0, 3.0, 2.0, 4.0, np.nan],
        }
    )
    out = pairwise_wilcoxon(data, "v", levels=["X", "Y", "Z"]).set_index(["A", "B"])
    assert out.at[("X", "Y"), "note"] == "no test: the two methods have identical values"
    assert np.isnan(out.at[("X", "Y"), "p_holm"])
    assert out.at[("X", "Z"), "n"] == 2 and out.at[("X", "Z"), "note"] == ""
    # Holm over the two tested pairs
    tested = out["p_unc"].dropna()
    assert len(tested) == 2
    assert out["p_holm"].dropna().min() == pytest.approx(min(1.0, 2 * tested.min()))


def test_the_built_in_titles_and_item_order_are_the_platforms() -> None:
    from study.config.questionnaires import BUILTIN_INSTRUMENTS as PLATFORM

    assert set(BUILTIN_INSTRUMENTS) == set(PLATFORM)
    for inst, (title, items) in BUILTIN_INSTRUMENTS.items():
        assert title == PLATFORM[inst].title
        assert items == tuple(i.id for i in PLATFORM[inst].items)


def test_a_scale_about_no_mode_is_described_not_tested(small_tables, make_db) -> None:
    """SUS asked once at the end of the session, about the study as a whole (method NULL)."""
    rows = make_synthetic_responses(small_tables, SyntheticAnswers(instruments=("trial_items",)))
    responses, items = rows["responses"], rows["response_items"]
    extra, extra_items = [], []
    for k, pid in enumerate(small_tables["participants"]["id"], start=1):
        rid = len(responses) + k
        values = [3.0 + (k % 2)] * 10
        score = 2.5 * sum(v - 1 if n % 2 == 0 else 5 - v for n, v in enumerate(values))
        extra.append({**responses.iloc[0].to_dict(), "id": rid, "participant_id": int(pid),
                      "instrument": "sus", "occasion": "session", "after": "session",
                      "set_index": None, "block_index": None, "schedule_index": None,
                      "trial_id": None, "method": None, "method_label": None,
                      "scale": "interval", "score": score})  # fmt: skip
        extra_items += [
            {"response_id": rid, "item": f"q{n + 1}", "value": v, "method": None}
            for n, v in enumerate(values)
        ]
    rows["responses"] = pd.concat([responses, pd.DataFrame(extra)], ignore_index=True)
    rows["response_items"] = pd.concat([items, pd.DataFrame(extra_items)], ignore_index=True)
    url = make_db(small_tables, "no_mode")
    write_tables(url, rows)
    q = analyse_questionnaires(url)
    sus = q.summary[(q.summary["instrument"] == "sus") & (q.summary["measure"] == "score")]
    assert list(sus["method"]) == ["all"] and sus.iloc[0]["n"] == 6
    assert sus.iloc[0]["mean"] == pytest.approx(pd.DataFrame(extra)["score"].mean())
    assert q.stats["sus.score"].test == "none"
    text = "\n".join(section_lines(q, Path(".")))
    assert "### System Usability Scale (`sus`)" in text
    assert (
        "`score`: asked about no mode (after a set or the session): described, not tested." in text
    )

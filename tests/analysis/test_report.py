"""End to end on small synthetic databases: files, figures, missing cells, exclusions, CLI."""

import re
import warnings
from pathlib import Path

import matplotlib.image as mpimg
import pandas as pd
import pytest
import typer
from typer.testing import CliRunner

from analysis.cli import analyze_command
from analysis.errors import AnalysisWarning, InvalidOptionError
from analysis.report import AnalysisResult, Exclusion, analyze
from tests.analysis.conftest import drop_cell, files_under, report_links


@pytest.fixture(scope="module")
def full(small_db: str, tmp_path_factory: pytest.TempPathFactory) -> AnalysisResult:
    out = tmp_path_factory.mktemp("report")
    return analyze(small_db, out, by_set=True, by_environment=True)


def test_report_lists_exactly_the_files_it_references(full: AnalysisResult) -> None:
    written = files_under(full.out_dir) - {"report.md"}
    assert report_links(full.report_path) == written
    assert {p.relative_to(full.out_dir).as_posix() for p in full.files} == written
    for name in ("table1.md", "table1.tex", "table1.csv", "anova.csv", "posthoc.csv"):
        assert name in written
    assert any(n.startswith("by_set/set_2_") for n in written)
    assert any(n.startswith("by_environment/environment_E4_") for n in written)


def _saturated_fraction(path: Path) -> float:
    img = mpimg.imread(path)[..., :3]
    spread = img.max(axis=2) - img.min(axis=2)
    return float((spread > 0.25).mean())


def test_every_figure_is_written_and_not_blank(full: AnalysisResult) -> None:
    pngs = sorted(p for p in full.files if p.suffix == ".png")
    names = [p.name for p in pngs]
    assert sorted(n for n in names if n.startswith("boxplot_")) == [
        "boxplot_cosine_e2.png",
        "boxplot_duration_s.png",
        "boxplot_proximity_cm.png",
        "boxplot_travel_cm.png",
    ]
    assert sorted(n for n in names if n.startswith("trajectories_")) == [
        f"trajectories_E{i}.png" for i in range(1, 5)
    ]
    for p in pngs:
        # Coloured boxes or paths cover a visible part of the image; an empty
        # axes is black, grey and white only.
        assert _saturated_fraction(p) > 0.005, p.name


def test_report_writes_the_numbers_out(full: AnalysisResult) -> None:
    text = full.report_path.read_text()
    assert "F(3, 15)" in text  # 6 participants, 4 methods
    assert "Greenhouse-Geisser epsilon" in text
    assert "generalized eta squared" in text
    assert "Friedman chi2(3)" in text
    assert "Failed trials (timeouts)" in text and "left out of the four metrics" in text
    row = full.stats["duration_s"].anova.iloc[0]
    assert f"F(3, 15) = {row['F']:.2f}" in text
    table = (full.out_dir / "table1.md").read_text()
    assert table.strip() in text
    for method in ("DC", "NG", "LB", "OA"):
        assert re.search(rf"\| {method} +\| \d+\.\d ± \d+\.\d", table)


def test_table_one_csv_matches_cell_means(full: AnalysisResult) -> None:
    csv = pd.read_csv(full.out_dir / "table1.csv").set_index("method")
    ng = full.cell_means[full.cell_means["method"] == "NG"]["duration_s"]
    assert csv.at["NG", "duration_s_mean"] == pytest.approx(ng.mean())
    assert csv.at["NG", "duration_s_sd"] == pytest.approx(ng.std(ddof=1))
    assert csv.at["NG", "duration_s_n"] == 6
    tex = (full.out_dir / "table1.tex").read_text()
    assert r"\toprule" in tex and r"$\pm$" in tex and r"\textbf{NG}" in tex


def test_failures_are_counted_and_policy_applied(small_db: str, tmp_path: Path) -> None:
    incl = analyze(small_db, tmp_path / "incl", failures="include", figures=False)
    excl = analyze(small_db, tmp_path / "excl", figures=False)
    n_timeouts = int(excl.trial_metrics["timeout"].sum())
    assert n_timeouts > 0
    assert int(incl.trial_metrics["used"].sum()) - int(excl.trial_metrics["used"].sum()) == (
        n_timeouts
    )
    assert f"Failed trials (timeouts): {n_timeouts}" in excl.report_path.read_text()
    assert "policy: include" in incl.report_path.read_text()


def test_missing_cell_gives_mixed_model_and_a_visible_warning(
    small_tables, make_db, tmp_path: Path
) -> None:
    db = make_db(drop_cell(small_tables, "P02", "NG"), "missing_cell")
    with pytest.warns(AnalysisWarning, match="P02 x NG"):
        res = analyze(db, tmp_path / "r")
    anova = pd.read_csv(tmp_path / "r" / "anova.csv")
    dur = anova[anova["metric"] == "duration_s"]
    assert list(dur["test"]) == ["rm_anova", "mixedlm"]
    assert list(dur["status"]) == ["refused", "ok"]
    assert dur["n_subjects"].tolist() == [6, 6]  # P02 is still in the model
    text = res.report_path.read_text()
    assert "> **Warning:**" in text and "P02 x NG" in text
    assert "Linear mixed model" in text and "Repeated-measures ANOVA refused" in text
    assert report_links(res.report_path) == files_under(tmp_path / "r") - {"report.md"}
    assert "mixed_model.csv" in report_links(res.report_path)
    posthoc = pd.read_csv(tmp_path / "r" / "posthoc.csv")
    pair = posthoc[(posthoc["metric"] == "duration_s") & (posthoc["B"] == "NG")]
    assert set(pair["n"]) == {5}


def test_missing_cell_refuse_policy(small_tables, make_db, tmp_path: Path) -> None:
    db = make_db(drop_cell(small_tables, "P03", "LB"), "missing_refuse")
    with pytest.warns(AnalysisWarning, match="policy: refuse"):
        res = analyze(db, tmp_path / "r", missing="refuse", figures=False)
    anova = pd.read_csv(tmp_path / "r" / "anova.csv")
    assert set(anova["test"]) == {"rm_anova"}
    assert set(anova["status"]) == {"refused"}
    assert "P03 x LB" in res.report_path.read_text()


def test_participant_without_trials_is_not_dropped_silently(
    small_tables, make_db, tmp_path: Path
) -> None:
    tables = dict(small_tables)
    extra = tables["participants"].iloc[[0]].assign(id=99, code="P99")
    tables["participants"] = pd.concat([tables["participants"], extra], ignore_index=True)
    db = make_db(tables, "idle_participant")
    with pytest.warns(AnalysisWarning, match=r"P99 \(no data\)"):
        res = analyze(db, tmp_path / "r", figures=False)
    assert "P99" in set(res.cell_means["participant"])
    # Excluding the participant explicitly, with a reason, removes the warning.
    with warnings.catch_warnings():
        warnings.simplefilter("error", AnalysisWarning)
        res = analyze(
            db,
            tmp_path / "r2",
            exclusions=[Exclusion("participant", "P99", "withdrew")],
            figures=False,
        )
    assert "participant P99: withdrew" in res.report_path.read_text()
    assert "P99" not in set(res.cell_means["participant"])
    # ... and so does --exclude-not-run, which names the reason itself
    out = tmp_path / "r3"
    cli = CliRunner().invoke(
        _study_app(),
        ["analyze", "--db", db.removeprefix("sqlite:///"), "--out", str(out), "--no-progress",
         "--no-figures", "--exclude-not-run"],
    )  # fmt: skip
    assert cli.exit_code == 0, cli.output
    assert "P99 (no data)" not in cli.output
    text = (out / "report.md").read_text()
    assert "participant P99: no completed trial yet (--exclude-not-run)" in text


def test_exclusions_are_recorded_with_reason(small_db: str, tmp_path: Path) -> None:
    first_trial = 3
    res = analyze(
        small_db,
        tmp_path / "r",
        exclusions=[
            Exclusion("participant", "P04", "did not follow the instructions"),
            Exclusion("trial", str(first_trial), "joystick fault"),
        ],
        figures=False,
    )
    text = res.report_path.read_text()
    assert "participant P04: did not follow the instructions (32 trial(s) excluded)" in text
    assert f"trial {first_trial}: joystick fault (1 trial(s) excluded)" in text
    m = res.trial_metrics
    assert not m.loc[m["participant"] == "P04", "used"].any()
    assert m.loc[m["trial_id"] == first_trial, "excluded_reason"].item().endswith("joystick fault")
    assert res.stats["duration_s"].anova.iloc[0]["n_subjects"] == 5
    with pytest.raises(InvalidOptionError, match="P42"):
        analyze(
            small_db,
            tmp_path / "x",
            exclusions=[Exclusion("participant", "P42", "x")],
            figures=False,
        )
    with pytest.raises(InvalidOptionError, match="needs a reason"):
        Exclusion("trial", "3", " ")


def _study_app() -> typer.Typer:
    app = typer.Typer()

    @app.callback()
    def main() -> None:
        """Stand-in for the study CLI."""

    app.command("analyze")(analyze_command)
    return app


def test_cli_analyze(small_db: str, tmp_path: Path) -> None:
    db_file = small_db.removeprefix("sqlite:///")
    out = tmp_path / "report"
    runner = CliRunner()
    res = runner.invoke(
        _study_app(),
        ["analyze", "--db", db_file, "--out", str(out), "--by-set", "--no-progress", "--no-figures",
         "--exclude-participant", "P05=left early"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "Report:" in res.output
    assert (out / "report.md").is_file() and (out / "by_set").is_dir()
    assert "participant P05: left early" in (out / "report.md").read_text()

    bad = runner.invoke(_study_app(), ["analyze", "--db", db_file, "--exclude-trial", "12"])
    assert bad.exit_code == 2  # a malformed option: bad input
    assert "ID=reason" in bad.output

    missing = runner.invoke(_study_app(), ["analyze", "--db", str(tmp_path / "nope.db")])
    assert missing.exit_code == 2
    assert "database file not found" in missing.output


def test_cli_prints_missing_cell_warning(small_tables, make_db, tmp_path: Path) -> None:
    db = make_db(drop_cell(small_tables, "P01", "OA"), "cli_missing")
    with warnings.catch_warnings():
        warnings.simplefilter("error", AnalysisWarning)  # printed, not raised as a warning
        res = CliRunner().invoke(
            _study_app(),
            ["analyze", "--db", db, "--out", str(tmp_path / "r"), "--no-progress", "--no-figures"],
        )
    assert res.exit_code == 0, res.output
    assert "WARNING" in res.output and "P01 x OA" in res.output


def test_plot_functions_draw_data_on_the_given_axes(full: AnalysisResult) -> None:
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    from analysis.figures import boxplot, trajectory_plot
    from analysis.synthetic import environment_specs

    fig, ax = plt.subplots()
    assert boxplot(full.cell_means, "duration_s", levels=["DC", "NG", "LB", "OA"], ax=ax) is ax
    points = [line for line in ax.lines if line.get_marker() == "o"]
    assert sum(len(line.get_xdata()) for line in points) == 6 * 4
    plt.close(fig)

    samples = pd.DataFrame(
        {"trial_id": [1, 1, 2, 2], "x_m": [0.1, 0.2, 0.3, 0.4], "y_m": [0.1, 0.2, 0.1, 0.3]}
    )
    ax = trajectory_plot(samples, environment_specs()["E1"])
    paths = [c for c in ax.collections if isinstance(c, LineCollection)]
    assert len(paths) == 1 and len(paths[0].get_segments()) == 2
    assert len(ax.patches) >= 6  # table, three objects, obstacle, place
    plt.close(ax.figure)

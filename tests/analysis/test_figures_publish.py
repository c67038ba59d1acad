"""Figures fit to publish: PNG/PDF/SVG at column widths, legends, palette, significance brackets."""

import itertools
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import colorspacious
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from matplotlib.collections import LineCollection
from matplotlib.colors import to_rgb
from PIL import Image

from analysis import figures
from analysis.errors import InvalidOptionError
from analysis.report import AnalysisResult, analyze
from analysis.stats import pairwise
from analysis.synthetic import SyntheticConfig, environment_specs, make_synthetic_tables
from tests.analysis.conftest import report_links

SCENE = ["target", "other objects", "pole", "place", "start"]
SVG = "{http://www.w3.org/2000/svg}"
#: full colour-vision deficiencies, as colorspacious simulates them
CVD = ("deuteranomaly", "protanomaly", "tritanomaly")


def _delta_e(a: str, b: str, cvd: str | None = None) -> float:
    """CAM02-UCS distance of two colours, seen with normal vision or the given deficiency."""
    rgb = [np.array(to_rgb(c)) for c in (a, b)]
    if cvd is not None:
        space = {"name": "sRGB1+CVD", "cvd_type": cvd, "severity": 100}
        rgb = [np.clip(colorspacious.cspace_convert(c, space, "sRGB1"), 0, 1) for c in rgb]
    return float(colorspacious.deltaE(rgb[0], rgb[1], input_space="sRGB1"))


@pytest.fixture(scope="module")
def study() -> dict[str, pd.DataFrame]:
    """A three-participant synthetic study's trials (with ``trial_id``), samples and scenes."""
    tables = make_synthetic_tables(SyntheticConfig(n_participants=3, n_sets=1, seed=5))
    specs = environment_specs()
    return {
        "trials": tables["trials"].rename(columns={"id": "trial_id"}),
        "samples": tables["samples"],
        "environments": pd.DataFrame({"name": list(specs), "spec": list(specs.values())}),
    }


def _cell_means(shifts: dict[str, tuple[float, float]], n: int = 12, seed: int = 4) -> pd.DataFrame:
    """Participant means: a participant's base plus, per method, (shift, noise sd)."""
    rng = np.random.default_rng(seed)
    base = rng.normal(20.0, 3.0, size=n)
    rows = [
        {"participant": f"P{i:02d}", "method": m, "duration_s": base[i] + mu + rng.normal(0, sd)}
        for m, (mu, sd) in shifts.items()
        for i in range(n)
    ]
    return pd.DataFrame(rows)


def _brackets(ax: plt.Axes) -> dict[str, np.ndarray]:
    return {
        line.get_gid().removeprefix("bracket "): np.asarray(line.get_ydata(), float)
        for line in ax.lines
        if (line.get_gid() or "").startswith("bracket ")
    }


# ------------------------------------------------------------------ files


def _check_files(paths: list[Path], stem: str, width_in: float) -> None:
    """The three formats of ``stem`` exist, and each is what its suffix claims."""
    by_suffix = {p.suffix: p for p in paths if p.stem == stem}
    assert sorted(by_suffix) == [".pdf", ".png", ".svg"]
    with Image.open(by_suffix[".png"]) as png:
        assert png.format == "PNG"
        assert png.size[0] == round(width_in * figures.DPI)
        height_px = png.size[1]
        assert png.info["dpi"] == pytest.approx((figures.DPI, figures.DPI), abs=0.01)
    pdf = by_suffix[".pdf"].read_bytes()
    assert pdf.startswith(b"%PDF-")
    # the page is the figure: width in points, the PNG's height too
    box = re.search(rb"/MediaBox \[ *0 0 ([\d.]+) ([\d.]+) *\]", pdf)
    assert box is not None
    assert float(box[1]) == pytest.approx(72 * width_in, abs=0.01)
    assert float(box[2]) == pytest.approx(72 * height_px / figures.DPI, abs=0.01)
    assert b"/FontFile2" in pdf  # TrueType (Type 42) embedded, no Type 3
    assert b"/Subtype /Type3" not in pdf
    root = ET.parse(by_suffix[".svg"]).getroot()
    assert root.tag == f"{SVG}svg"
    assert root.get("width") == f"{72 * width_in:g}pt"


@pytest.mark.parametrize("width", ["single", "double"])
def test_boxplots_are_written_as_png_pdf_and_svg_at_column_width(
    width: figures.Width, tmp_path: Path
) -> None:
    means = _cell_means({"DC": (0, 1), "NG": (-3, 1), "LB": (1, 1), "OA": (2, 1)})
    paths = figures.write_boxplots(
        means, ["duration_s"], tmp_path, levels=["DC", "NG", "LB", "OA"], width=width
    )
    assert [p.name for p in paths] == [f"boxplot_duration_s.{f}" for f in ("png", "pdf", "svg")]
    _check_files(paths, "boxplot_duration_s", figures.WIDTHS_IN[width])
    with Image.open(paths[0]) as png:
        assert png.size[1] == round(figures.figure_size_in("boxplot", width)[1] * figures.DPI)


@pytest.mark.parametrize("width", ["single", "double"])
def test_trajectory_figures_are_written_at_column_width_with_their_legend(
    width: figures.Width, study: dict[str, pd.DataFrame], tmp_path: Path
) -> None:
    levels = ["DC", "NG", "LB", "OA"]
    trials = study["trials"][study["trials"]["environment"].isin(["E1", "E3"])]
    paths = figures.write_trajectory_figures(
        study["samples"], trials, study["environments"], tmp_path, levels=levels, width=width
    )
    assert sorted(p.name for p in paths) == sorted(
        f"trajectories_{e}.{f}" for e in ("E1", "E3") for f in ("png", "pdf", "svg")
    )
    _check_files(paths, "trajectories_E1", figures.WIDTHS_IN[width])
    # the SVG keeps text as text: every legend entry is there to read
    svg = ET.parse(tmp_path / "trajectories_E1.svg").getroot()
    texts = {"".join(t.itertext()).strip() for t in svg.iter(f"{SVG}text")}
    assert set(levels + SCENE) <= texts


def test_save_figure_refuses_unknown_formats(tmp_path: Path) -> None:
    fig = plt.figure()
    with pytest.raises(InvalidOptionError, match="formats must be some of"):
        figures.save_figure(fig, tmp_path / "x", ["png", "jpg"])
    plt.close(fig)
    with pytest.raises(InvalidOptionError, match="width must be one of"):
        figures.figure_size_in("boxplot", "triple")  # type: ignore[arg-type]


def test_the_same_data_give_the_same_vector_files(tmp_path: Path) -> None:
    means = _cell_means({"DC": (0, 1), "NG": (-3, 1)})
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        figures.write_boxplots(means, ["duration_s"], tmp_path / folder, levels=["DC", "NG"])
    for fmt in ("pdf", "svg"):
        name = f"boxplot_duration_s.{fmt}"
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


# ------------------------------------------------------------------ legends


def test_trajectory_legend_names_each_method_then_the_scene(
    study: dict[str, pd.DataFrame],
) -> None:
    levels = ["DC", "NG", "LB", "OA", "MPC"]
    trials = study["trials"].assign(
        method=study["trials"]["method"].where(study["trials"]["set_index"] != 0, "MPC")
    )
    fig = figures.trajectory_figure(
        study["samples"], trials, environment_specs()["E2"], "E2", levels=levels, width="double"
    )
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == levels + SCENE
    styles = figures.method_styles(levels)
    handles = dict(zip(levels, legend.legend_handles[: len(levels)], strict=True))
    drawn = {}
    for ax in fig.axes:
        for coll in ax.collections:
            if isinstance(coll, LineCollection) and coll.get_label() in levels:
                drawn[coll.get_label()] = coll
    assert sorted(drawn) == sorted(levels)
    for level in levels:
        want = to_rgb(styles[level].color)
        assert to_rgb(handles[level].get_color()) == pytest.approx(want)
        assert tuple(drawn[level].get_edgecolor()[0][:3]) == pytest.approx(want)
    # the scene's patches carry their legend entry's name and colour
    patches = {p.get_gid(): p for p in fig.axes[0].patches if p.get_gid()}
    for name in ("target", "other objects", "pole", "place"):
        assert to_rgb(patches[name].get_facecolor()) == pytest.approx(
            to_rgb(figures.SCENE_COLORS[name])
        )
    # four panels in the first row at double width, the fifth below
    assert len([ax for ax in fig.axes if ax.get_visible()]) == 5
    assert fig.get_size_inches()[0] == pytest.approx(7.16)
    plt.close(fig)


def test_a_trajectory_figure_without_scene_lists_only_the_methods(
    study: dict[str, pd.DataFrame],
) -> None:
    fig = figures.trajectory_figure(
        study["samples"], study["trials"], None, "E1", levels=["DC", "NG"], width="single"
    )
    assert [t.get_text() for t in fig.legends[0].get_texts()] == ["DC", "NG"]
    plt.close(fig)


# ------------------------------------------------------------------ palette


def test_method_colours_keep_away_from_the_scene_colours() -> None:
    for colour, (name, scene) in itertools.product(figures.PALETTE, figures.SCENE_COLORS.items()):
        assert _delta_e(colour, scene) >= figures.MIN_SCENE_DELTA_E, (colour, name)


def test_palette_colours_stay_apart_also_with_colour_vision_deficiencies() -> None:
    for a, b in itertools.combinations(figures.PALETTE, 2):
        assert _delta_e(a, b) >= 20.0, (a, b)
        for cvd in CVD:
            assert _delta_e(a, b, cvd) >= 10.0, (a, b, cvd)


def test_builtin_methods_keep_their_colours_whatever_else_is_drawn() -> None:
    fixed = {"DC": "#000000", "NG": "#E69F00", "LB": "#CC79A7", "OA": "#332288"}
    for levels in (["DC", "NG", "LB", "OA"], ["OA", "DC"], ["MPC", "LB", "Blend", "NG"]):
        styles = figures.method_styles(levels)
        for name in levels:
            if name in fixed:
                assert styles[name].color == fixed[name]
                assert styles[name].linestyle == "-"
    styles = figures.method_styles(["DC", "NG", "LB", "OA", "MPC", "Blend", "X", "Y"])
    assert [styles[n].color for n in ("MPC", "Blend")] == list(figures.PALETTE[4:6])
    # past the six colours: the palette again, dashed
    assert (styles["X"].color, styles["X"].linestyle) == (figures.PALETTE[0], "--")
    assert (styles["Y"].color, styles["Y"].hatch) == (figures.PALETTE[1], "////")


@given(
    st.lists(st.text(min_size=1, max_size=12), min_size=2, max_size=8, unique=True),
    st.randoms(use_true_random=False),
)
@settings(max_examples=60, deadline=None)
def test_any_names_get_distinct_deterministic_styles(names: list[str], rnd) -> None:
    styles = figures.method_styles(names)
    assert list(styles) == names
    looks = [(s.color, s.linestyle) for s in styles.values()]
    assert len(set(looks)) == len(names)
    assert figures.method_styles(list(names)) == styles  # same names, same styles
    # a built-in's style does not depend on the others or on the order
    shuffled = list(names)
    rnd.shuffle(shuffled)
    again = figures.method_styles(shuffled)
    for name in set(names) & set(figures.BUILTIN_METHODS):
        assert again[name] == styles[name]
    # the other names take the next slots in their order: same order, same styles
    others = [n for n in names if n not in figures.BUILTIN_METHODS]
    mixed = [*figures.BUILTIN_METHODS, *others]
    assert {n: figures.method_styles(mixed)[n] for n in others} == {n: styles[n] for n in others}


def test_method_styles_refuses_a_repeated_level() -> None:
    with pytest.raises(InvalidOptionError, match=r"unique, got \['NG'\]"):
        figures.method_styles(["DC", "NG", "NG"])


# ------------------------------------------------------------------ brackets


def test_only_the_strongly_different_pair_gets_a_bracket(tmp_path: Path) -> None:
    # NG is DC plus 3 s for every participant (tiny noise); LB sits between
    # them with a spread far larger than its shift.
    means = _cell_means({"DC": (0.0, 0.05), "NG": (3.0, 0.05), "LB": (1.5, 5.0)})
    levels = ["DC", "NG", "LB"]
    tests = pairwise(means, "duration_s", levels=levels)
    p = tests.set_index(["A", "B"])["p_holm"]
    assert p[("DC", "NG")] < 0.001
    assert p[("DC", "LB")] > 0.05 and p[("NG", "LB")] > 0.05
    fig = figures.boxplot_figure(means, "duration_s", levels=levels, posthoc=tests)
    (ax,) = fig.axes
    assert list(_brackets(ax)) == ["DC vs NG"]
    (stars,) = [t for t in ax.texts if (t.get_gid() or "").startswith("stars ")]
    assert (stars.get_gid(), stars.get_text()) == ("stars DC vs NG", "***")
    # above every box and point, inside the axes
    top = means["duration_s"].max()
    y = _brackets(ax)["DC vs NG"]
    assert y.min() > top and y.max() < ax.get_ylim()[1]
    assert list(ax.lines[-1].get_xdata()) == [0, 0, 1, 1]
    paths = figures.save_figure(fig, tmp_path / "box")
    ids = {e.get("id") for e in ET.parse(paths[2]).getroot().iter() if e.get("id")}
    assert {i for i in ids if i.startswith("bracket ")} == {"bracket DC vs NG"}


def test_no_bracket_without_tests_or_without_significance() -> None:
    means = _cell_means({"DC": (0.0, 2.0), "NG": (0.2, 2.0)})
    tests = pairwise(means, "duration_s", levels=["DC", "NG"])
    assert tests["p_holm"].iloc[0] > 0.05
    for posthoc in (None, tests):
        fig = figures.boxplot_figure(means, "duration_s", levels=["DC", "NG"], posthoc=posthoc)
        assert _brackets(fig.axes[0]) == {} and len(fig.axes[0].texts) == 0
        plt.close(fig)


@pytest.mark.parametrize(
    ("p", "mark"), [(0.2, ""), (0.049, "*"), (0.0099, "**"), (0.0009, "***"), (np.nan, "")]
)
def test_stars_follow_the_thresholds(p: float, mark: str) -> None:
    assert figures.stars(p) == mark


def test_stacked_brackets_never_overlap(tmp_path: Path) -> None:
    # every pair of four methods differs: six brackets
    shifts = {"DC": (0.0, 0.05), "NG": (2.0, 0.05), "LB": (4.0, 0.05), "OA": (6.0, 0.05)}
    means = _cell_means(shifts)
    levels = list(shifts)
    tests = pairwise(means, "duration_s", levels=levels)
    assert (tests["p_holm"] < 0.001).all()
    fig = figures.boxplot_figure(means, "duration_s", levels=levels, posthoc=tests)
    drawn = _brackets(fig.axes[0])
    assert len(drawn) == 6
    rank = {m: i for i, m in enumerate(levels)}
    spans = {k: tuple(rank[m] for m in k.split(" vs ")) for k in drawn}
    for a, b in itertools.combinations(drawn, 2):
        (i, j), (k, m) = spans[a], spans[b]
        if not (j < k or m < i):  # their x ranges touch: different heights
            assert drawn[a].max() != pytest.approx(drawn[b].max())
        if k <= i and j <= m and (k, m) != (i, j):  # b encloses a: b is higher
            assert drawn[b].max() > drawn[a].max()
    plt.close(fig)
    tiers = figures.bracket_tiers([(0, 1), (2, 3), (1, 2), (0, 3)])
    assert tiers == [0, 0, 1, 2]


def test_no_stars_touch_another_bracket_on_the_page_even_with_many_methods() -> None:
    # eight methods 0.8 s apart: most of the 28 pairs differ, twenty-odd brackets
    levels = ["DC", "NG", "LB", "OA", "MPC", "Blend-2", "X7", "assist"]
    means = _cell_means({m: (0.8 * i, 1.0) for i, m in enumerate(levels)}, seed=1)
    tests = pairwise(means, "duration_s", levels=levels)
    fig = figures.boxplot_figure(means, "duration_s", levels=levels, posthoc=tests)
    ax = fig.axes[0]
    drawn = _brackets(ax)
    assert len(drawn) == (tests["p_holm"] < 0.05).sum() > 15
    tiers = figures.bracket_tier_count(tests, levels)
    assert fig.get_size_inches()[1] == pytest.approx(
        figures.figure_size_in("boxplot", "single", tiers=tiers)[1]
    )
    assert fig.get_size_inches()[1] > figures.figure_size_in("boxplot", "single")[1]
    fig.canvas.draw()  # lays the figure out: positions on the page are final
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    lines = {ln.get_gid(): ln for ln in ax.lines if (ln.get_gid() or "").startswith("bracket ")}
    for text in (t for t in ax.texts if (t.get_gid() or "").startswith("stars ")):
        box = text.get_window_extent(renderer).shrunk(0.95, 0.9)
        mine = text.get_gid().replace("stars ", "bracket ")
        for gid, line in lines.items():
            if gid == mine:  # the stars sit on their own bracket
                continue
            x, y = line.get_xdata(), line.get_ydata()
            # the polyline sampled finely, in pixels
            t = np.linspace(0, 1, 200)[:, None]
            pts = np.vstack([np.array([x[k], y[k]]) * (1 - t) + np.array([x[k + 1], y[k + 1]]) * t
                             for k in range(3)])  # fmt: skip
            px = ax.transData.transform(pts)
            inside = (box.x0 < px[:, 0]) & (px[:, 0] < box.x1)
            inside &= (box.y0 < px[:, 1]) & (px[:, 1] < box.y1)
            assert not inside.any(), (text.get_gid(), gid)
        # and every bracket's stars sit inside the axes
        assert box.y1 <= ax.get_window_extent(renderer).y1 + 1
    plt.close(fig)


# ------------------------------------------------------------------ the report


@pytest.fixture(scope="module")
def report(small_db: str, tmp_path_factory: pytest.TempPathFactory) -> AnalysisResult:
    return analyze(small_db, tmp_path_factory.mktemp("report"))


def test_the_report_writes_every_figure_in_three_formats_and_links_them(
    report: AnalysisResult,
) -> None:
    out = report.out_dir
    pngs = sorted(p for p in report.files if p.suffix == ".png")
    assert len(pngs) == 8  # four boxplots, four environments
    links = report_links(report.report_path)
    text = report.report_path.read_text()
    for png in pngs:
        assert f"![{png.stem}]({png.name})" in text  # the PNG is the one shown
        for fmt in ("pdf", "svg"):
            assert (out / f"{png.stem}.{fmt}").is_file()
            assert f"{png.stem}.{fmt}" in links
        with Image.open(png) as image:
            width = image.size[0] / figures.DPI
        want = "single" if png.name.startswith("boxplot_") else "double"
        assert width == pytest.approx(figures.WIDTHS_IN[want])


def test_the_report_boxplots_bracket_exactly_the_significant_holm_pairs(
    report: AnalysisResult,
) -> None:
    tests = pd.read_csv(report.out_dir / "posthoc.csv")
    seen_any = False
    for metric, rows in tests.groupby("metric"):
        want = {f"bracket {a} vs {b}" for a, b, p in rows[["A", "B", "p_holm"]].itertuples(
            index=False) if p < 0.05}  # fmt: skip
        svg = ET.parse(report.out_dir / f"boxplot_{metric}.svg").getroot()
        ids = {e.get("id") for e in svg.iter() if (e.get("id") or "").startswith("bracket ")}
        assert ids == want, metric
        seen_any |= bool(want)
    assert seen_any  # the synthetic effects make some pair significant


def test_study_analyze_sets_every_figure_s_width(small_db: str, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from study.cli import app

    out = tmp_path / "double"
    done = CliRunner().invoke(
        app,
        ["analyze", "--db", small_db, "--out", str(out), "--figure-width", "double",
         "--no-progress"],
    )  # fmt: skip
    assert done.exit_code == 0, done.output
    boxplots = sorted(out.glob("boxplot_*.png"))
    assert boxplots
    for png in [*boxplots, *out.glob("trajectories_*.png")]:
        with Image.open(png) as image:
            assert image.size[0] == round(7.16 * 300), png.name
    refused = CliRunner().invoke(
        app, ["analyze", "--db", small_db, "--out", str(tmp_path / "x"), "--figure-width", "wide"]
    )
    assert refused.exit_code == 2

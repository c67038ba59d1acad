"""Questionnaires: what participants said about each mode, per instrument and method.

Reads the database only: ``responses`` and ``response_items`` (schema
version 4, `study.record.schema`'s docstring documents every column), the
participants' codes, and ``protocols.canonical_json`` for the titles and
item order of a protocol's own instruments. A database without these
tables, or without answers, gives an empty result and a report section
that says so.

The unit of analysis. A participant answers a trial-level instrument
(``trial_items``) after every trial, a block-level one (``nasa_tlx``) once
per block of the sets asked: so every value (an instrument's score, where
it has one, and each item) is first **averaged over the participant's
answers under each method**, one value per participant x method, as Table
I averages trials. The tables give over those participant means, per
method: ``n`` (participants with a value), ``n_answers`` (answers behind
them), mean ± SD (ddof 1) and median [Q1, Q3] (linear quantiles).

Which test. ``responses.scale`` says how the instrument's values are read:

- ``interval`` (NASA-TLX, SUS): the one-way repeated-measures ANOVA of
  `analysis.stats.analyse_metric` (Mauchly, Greenhouse-Geisser,
  generalized eta squared; a linear mixed model instead when a
  participant x method cell is empty) with Holm-corrected paired t-tests;
- ``ordinal`` (the 7-point ``trial_items``): Friedman's test with Kendall's
  W (`analysis.stats.friedman`) and Holm-corrected Wilcoxon signed-rank
  tests between methods (`pairwise_wilcoxon`). A participant's mean of
  several ordinal answers is ranked within the participant by Friedman's
  test like any value.

A ranking (``mode_ranking``, kind ``ranking``: one row per mode, its rank,
1 the most preferred, and the method behind the label) gives how often each
method got each rank (`ranking_counts`, over every ranking stored), the
mean rank per method over the participants' (mean) ranks, and Friedman's
test on those ranks with Wilcoxon-Holm pairs.

An instrument asked after a set or the session about no mode (a scale with
``method`` NULL) is described over participants, method ``all``, and not
tested.

Who is left out: the participants the report excludes (their answers
too), and the trial-level answers about an excluded trial. Failed trials
(timeouts) are not: an answer after a failed trial is what the participant
thought of that trial.

Simulated answers. ``responses.source = 'simulated'`` marks answers of a
placeholder model (`study.participants.answers`), not of people; the report
says how many there are, per instrument.

Figures (`analysis.figures`: its boxplots, method palette and file
formats): a boxplot of the participant means per method of each
instrument's score, or of each item when it has none, with the brackets of
its Holm-corrected pairwise tests; a stacked bar chart of each ranking's
distribution.

Example::

    from analysis.questionnaires import analyse_questionnaires
    q = analyse_questionnaires("sqlite:///study.db", "report/")
    print(q.summary)
"""

from __future__ import annotations

import itertools
import json
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pingouin as pg
import sqlalchemy as sa

from analysis import figures as plots
from analysis.errors import AnalysisWarning
from analysis.load import make_engine
from analysis.stats import MissingPolicy, analyse_metric, friedman, participant_means

RESPONSE_COLUMNS: tuple[str, ...] = (
    "id",
    "participant_id",
    "instrument",
    "occasion",
    "after",
    "set_index",
    "block_index",
    "schedule_index",
    "trial_id",
    "method",
    "method_label",
    "kind",
    "scale",
    "score",
    "source",
)
ITEM_COLUMNS: tuple[str, ...] = ("response_id", "item", "value", "method")
#: the long table of values: one row per answered item, score or rank
VALUE_COLUMNS: tuple[str, ...] = (
    "response_id",
    "participant",
    "instrument",
    "kind",
    "scale",
    "after",
    "occasion",
    "trial_id",
    "method",
    "source",
    "measure",
    "value",
)
SUMMARY_COLUMNS: tuple[str, ...] = (
    "instrument",
    "measure",
    "method",
    "n",
    "n_answers",
    "mean",
    "sd",
    "median",
    "q1",
    "q3",
)
WILCOXON_COLUMNS: tuple[str, ...] = (
    "metric",
    "A",
    "B",
    "n",
    "median_A",
    "median_B",
    "W",
    "p_unc",
    "p_holm",
    "rbc",
    "note",
)
#: the method of an instrument's values that are about no mode (after a set or the session)
NO_METHOD = "all"
#: the measure holding an instrument's score, and a ranking's ranks
SCORE = "score"
RANK = "rank"
#: the files' folder under the report's
FOLDER = "questionnaires"
#: the sentence that marks answers from the placeholder model
SIMULATED_MARK = "simulated answers (placeholder model), not people's"
#: the built-in instruments' titles and item order (`study.config.questionnaires`)
BUILTIN_INSTRUMENTS: dict[str, tuple[str, tuple[str, ...]]] = {
    "nasa_tlx": (
        "Workload (NASA-TLX)",
        ("mental", "physical", "temporal", "performance", "effort", "frustration"),
    ),
    "sus": ("System Usability Scale", tuple(f"q{k}" for k in range(1, 11))),
    "trial_items": ("About this trial", ("in_control", "robot_helped")),
    "mode_ranking": ("Your preference", ()),
}
_METHOD_ORDER: tuple[str, ...] = ("DC", "NG", "LB", "OA")


@dataclass(frozen=True)
class ResponseData:
    """The answers read from a database: responses, the long table of values, the instruments."""

    #: one row per response, ``participant`` the code
    responses: pd.DataFrame
    #: one row per item, score or rank (`VALUE_COLUMNS`)
    values: pd.DataFrame
    #: instrument id -> (title, item ids in order), for the instruments answered
    instruments: dict[str, tuple[str, tuple[str, ...]]]


def _empty_values() -> pd.DataFrame:
    return pd.DataFrame(columns=list(VALUE_COLUMNS))


def _protocol_instruments(conn: sa.Connection, meta: sa.MetaData) -> dict[str, Any]:
    """The protocols' own instruments by id, from ``protocols.canonical_json`` (any readable)."""
    found: dict[str, Any] = {}
    if "protocols" not in meta.tables or "canonical_json" not in meta.tables["protocols"].c:
        return found
    for (text,) in conn.execute(sa.select(meta.tables["protocols"].c.canonical_json)):
        try:
            tables = json.loads(text)
        except (TypeError, ValueError):
            continue  # a placeholder (synthetic data): no instruments
        q = tables.get("questionnaires") if isinstance(tables, dict) else None
        for inst in (q or {}).get("instruments", []) if isinstance(q, dict) else []:
            if isinstance(inst, dict) and isinstance(inst.get("id"), str):
                found.setdefault(inst["id"], inst)
    return found


def load_responses(db: str | sa.Engine) -> ResponseData:
    """The database's answers (module docstring); empty frames where it has none."""
    engine = make_engine(db)
    try:
        meta = sa.MetaData()
        wanted = {"participants", "responses", "response_items", "protocols"}
        meta.reflect(engine, only=lambda name, _: name in wanted)
        if not {"responses", "response_items", "participants"} <= set(meta.tables):
            return ResponseData(pd.DataFrame(columns=[*RESPONSE_COLUMNS, "participant"]),
                                _empty_values(), {})  # fmt: skip
        r, i, p = (meta.tables[n] for n in ("responses", "response_items", "participants"))
        with engine.connect() as conn:
            responses = pd.read_sql(
                sa.select(*[r.c[c] for c in RESPONSE_COLUMNS]).order_by(r.c.id), conn
            )
            items = pd.read_sql(sa.select(*[i.c[c] for c in ITEM_COLUMNS]), conn)
            codes = dict(conn.execute(sa.select(p.c.id, p.c.code)).all())
            own = _protocol_instruments(conn, meta)
    finally:
        if not isinstance(db, sa.Engine):
            engine.dispose()
    responses.insert(1, "participant", responses["participant_id"].map(codes).astype(str))
    responses["score"] = pd.to_numeric(responses["score"], errors="coerce").astype(float)
    instruments: dict[str, tuple[str, tuple[str, ...]]] = {}
    for inst in dict.fromkeys(responses["instrument"].astype(str)):
        if inst in own:
            spec = own[inst]
            ids = tuple(str(it.get("id")) for it in spec.get("items", []) if isinstance(it, dict))
            instruments[inst] = (str(spec.get("title", inst)), ids)
        else:
            instruments[inst] = BUILTIN_INSTRUMENTS.get(inst, (inst, ()))
    return ResponseData(responses, _values(responses, items, instruments), instruments)


def _values(
    responses: pd.DataFrame,
    items: pd.DataFrame,
    instruments: dict[str, tuple[str, tuple[str, ...]]],
) -> pd.DataFrame:
    """The long table of values: the items (a ranking's ranks) and the scores."""
    if responses.empty:
        return _empty_values()
    keep = ["participant", "instrument", "kind", "scale", "after", "occasion", "trial_id",
            "method", "source"]  # fmt: skip
    info = responses.set_index("id")[keep]
    rows = items.merge(info, left_on="response_id", right_index=True, suffixes=("_item", ""))
    ranking = rows["kind"] == "ranking"
    # a ranking's row is a mode: the method behind its label is the item row's
    rows.loc[ranking, "method"] = rows.loc[ranking, "method_item"]
    rows["measure"] = np.where(ranking, RANK, rows["item"].astype(str))
    scored = responses[responses["score"].notna()]
    scores = scored.rename(columns={"id": "response_id", "score": "value"})[
        ["response_id", *keep, "value"]
    ].assign(measure=SCORE)
    out = pd.concat([rows[list(VALUE_COLUMNS)], scores[list(VALUE_COLUMNS)]], ignore_index=True)
    out["value"] = out["value"].astype(float)
    out["method"] = out["method"].where(out["method"].notna(), NO_METHOD).astype(str)
    # measures in the instrument's order: its score, then its items (unknown ones as they came)
    order: dict[tuple[str, str], int] = {}
    for inst, (_, ids) in instruments.items():
        for n, m in enumerate((SCORE, RANK, *ids)):
            order[(inst, m)] = n
    pairs = list(zip(out["instrument"], out["measure"], strict=True))
    first = {key: n for n, key in enumerate(dict.fromkeys(pairs))}
    position = {inst: n for n, inst in enumerate(instruments)}
    out["_order"] = [
        position.get(inst, len(position)) * 10_000 + order.get((inst, m), 1000 + first[(inst, m)])
        for inst, m in zip(out["instrument"], out["measure"], strict=True)
    ]
    out = out.sort_values(["_order", "response_id"], kind="stable").drop(columns="_order")
    return out.reset_index(drop=True)


def method_order(methods: Iterable[str], levels: Sequence[str] | None = None) -> list[str]:
    """The methods present, in the order of ``levels`` (default DC, NG, LB, OA), others sorted."""
    present = {str(m) for m in methods} - {NO_METHOD}
    first = list(levels) if levels is not None else list(_METHOD_ORDER)
    ordered = [m for m in first if m in present]
    return ordered + sorted(present - set(ordered))


def participant_cells(values: pd.DataFrame, levels: Sequence[str] | None = None) -> pd.DataFrame:
    """One row per instrument x measure x participant x method: the mean value, empty cells kept.

    The participants of an instrument are those who answered it; its
    methods those it was answered about (``levels`` gives their order),
    then `NO_METHOD` for its answers about no mode.
    Columns: instrument, measure, participant, method, value, n_answers.
    """
    frames = []
    for (inst, measure), part in values.groupby(["instrument", "measure"], sort=False):
        # the modes it is about, then its answers about none (``all``), if any
        methods = method_order(part["method"], levels) + (
            [NO_METHOD] if (part["method"] == NO_METHOD).any() else []
        )
        subjects = sorted(values.loc[values["instrument"] == inst, "participant"].unique())
        means = participant_means(part, "value", levels=methods, subjects=subjects)
        means["method"] = means["method"].astype(str)
        frames.append(
            means.rename(columns={"n_trials": "n_answers"}).assign(instrument=inst, measure=measure)
        )
    columns = ["instrument", "measure", "participant", "method", "value", "n_answers"]
    if not frames:
        return pd.DataFrame(columns=columns)
    return pd.concat(frames, ignore_index=True)[columns]


def summarise(cells: pd.DataFrame) -> pd.DataFrame:
    """Per instrument, measure and method: n, answers, mean ± SD and median [IQR] of the cells."""
    rows = []
    for (inst, measure, method), part in cells.groupby(
        ["instrument", "measure", "method"], sort=False
    ):
        v = part["value"].astype(float).dropna()
        rows.append(
            {
                "instrument": inst,
                "measure": measure,
                "method": method,
                "n": len(v),
                "n_answers": int(part["n_answers"].sum()),
                "mean": float(v.mean()) if len(v) else np.nan,
                "sd": float(v.std(ddof=1)) if len(v) > 1 else np.nan,
                "median": float(v.median()) if len(v) else np.nan,
                "q1": float(v.quantile(0.25)) if len(v) else np.nan,
                "q3": float(v.quantile(0.75)) if len(v) else np.nan,
            }
        )
    return pd.DataFrame(rows, columns=list(SUMMARY_COLUMNS))


def pairwise_wilcoxon(
    data: pd.DataFrame,
    dv: str,
    within: str = "method",
    subject: str = "participant",
    *,
    levels: Sequence[str],
) -> pd.DataFrame:
    """Holm-corrected Wilcoxon signed-rank tests between every pair of ``levels`` (pingouin).

    Each pair uses the subjects with both values (``n``); a pair with
    fewer than two, or whose paired differences are all zero, is not
    tested (``note`` says why) and Holm's correction runs over the pairs
    that were. ``rbc`` is the matched-pairs rank-biserial correlation.
    Columns: `WILCOXON_COLUMNS`, with ``p_holm`` as
    `analysis.figures.significant_pairs` reads it.
    """
    wide = data.astype({within: str}).pivot(index=subject, columns=within, values=dv)
    wide = wide.reindex(columns=list(levels))
    rows: list[dict[str, object]] = []
    for a, b in itertools.combinations(levels, 2):
        both = wide[[a, b]].dropna()
        row: dict[str, object] = dict.fromkeys(WILCOXON_COLUMNS, np.nan)
        row.update(metric=dv, A=a, B=b, n=len(both), note="")
        row.update(median_A=float(both[a].median()), median_B=float(both[b].median()))
        if len(both) < 2:
            row["note"] = "no test: fewer than two participants have both methods"
        elif np.allclose(both[a], both[b]):
            row["note"] = "no test: the two methods have identical values"
        else:
            with warnings.catch_warnings(), np.errstate(invalid="ignore", divide="ignore"):
                # scipy's notices on ties and zero differences; the exact or normal p stands
                warnings.simplefilter("ignore")
                res = pg.wilcoxon(both[a].to_numpy(float), both[b].to_numpy(float)).iloc[0]
            row.update(W=float(res["W_val"]), p_unc=float(res["p_val"]), rbc=float(res["RBC"]))
        rows.append(row)
    out = pd.DataFrame(rows, columns=list(WILCOXON_COLUMNS))
    tested = out["p_unc"].notna().to_numpy()
    if tested.any():
        _, corrected = pg.multicomp(out.loc[tested, "p_unc"].to_numpy(float), method="holm")
        out.loc[tested, "p_holm"] = corrected
    return out


@dataclass(frozen=True)
class MeasureStats:
    """The test of one measure (an instrument's score, an item, a ranking's ranks)."""

    instrument: str
    measure: str
    scale: str
    #: ``rm_anova`` (interval), ``friedman`` (ordinal), ``none`` (about no mode)
    test: str
    #: `analysis.stats.ANOVA_COLUMNS` rows (rm-ANOVA, or MixedLM for missing cells) or one
    #: `analysis.stats.FRIEDMAN_COLUMNS` row; empty when not tested
    omnibus: pd.DataFrame
    #: Holm-corrected pairs: paired t-tests (`analysis.stats.POSTHOC_COLUMNS`) or
    #: Wilcoxon (`WILCOXON_COLUMNS`)
    posthoc: pd.DataFrame
    notes: tuple[str, ...] = ()

    @property
    def key(self) -> str:
        return f"{self.instrument}.{self.measure}"


@dataclass
class QuestionnaireResult:
    """What `analyse_questionnaires` computed and wrote."""

    data: ResponseData
    #: the values analysed (exclusions applied), `VALUE_COLUMNS`
    values: pd.DataFrame
    cells: pd.DataFrame
    summary: pd.DataFrame
    stats: dict[str, MeasureStats]
    #: per ranking instrument: its counts (method x rank)
    ranking_counts: dict[str, pd.DataFrame]
    files: list[Path] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    #: answers left out, and why
    excluded: dict[str, int] = field(default_factory=dict)


def ranking_counts(values: pd.DataFrame, instrument: str, levels: Sequence[str]) -> pd.DataFrame:
    """How many rankings put each method at each rank: one row per method, a column per rank."""
    part = values[(values["instrument"] == instrument) & (values["measure"] == RANK)]
    ranks = part["value"].round().astype(int)
    k = max(len(levels), int(ranks.max()) if len(ranks) else 0)
    counts = pd.crosstab(part["method"].astype(str), ranks)
    counts = counts.reindex(index=list(levels), columns=range(1, k + 1), fill_value=0)
    counts.index.name = "method"
    counts.columns = [f"rank_{r}" for r in counts.columns]
    return counts.reset_index()


def _test_measure(
    cells: pd.DataFrame, inst: str, measure: str, scale: str, missing: MissingPolicy
) -> MeasureStats:
    part = cells[(cells["instrument"] == inst) & (cells["measure"] == measure)]
    if (part["method"] == NO_METHOD).all():
        note = "asked about no mode (after a set or the session): described, not tested"
        return MeasureStats(inst, measure, scale, "none", pd.DataFrame(), pd.DataFrame(), (note,))
    part = part[part["method"] != NO_METHOD]  # the answers about no mode are described only
    levels = list(dict.fromkeys(part["method"]))
    key = f"{inst}.{measure}"
    if scale == "interval":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", AnalysisWarning)
            s = analyse_metric(part, "value", levels=levels, missing=missing)
        omnibus = s.anova.assign(metric=key)
        posthoc = s.posthoc.assign(metric=key)
        notes = tuple(w.replace("value: ", f"{key}: ", 1) for w in s.warnings)
        return MeasureStats(inst, measure, scale, "rm_anova", omnibus, posthoc, notes)
    omnibus = friedman(part, "value").assign(metric=key)
    posthoc = pairwise_wilcoxon(part, "value", levels=levels).assign(metric=key)
    row = omnibus.iloc[0]
    notes = (
        (f"{key}: Friedman's test {row['status']}: {row['note']}",) if row["status"] != "ok" else ()
    )
    return MeasureStats(inst, measure, scale, "friedman", omnibus, posthoc, notes)


def analyse_questionnaires(
    db: str | sa.Engine,
    out_dir: str | Path | None = None,
    *,
    levels: Sequence[str] | None = None,
    participants: Sequence[str] | None = None,
    excluded_trials: Iterable[int] = (),
    missing: MissingPolicy = "mixedlm",
    figures: bool = True,
) -> QuestionnaireResult:
    """Tables, tests and figures of the database's answers (module docstring).

    ``participants`` are the codes analysed (default: all; the report
    passes those it did not exclude); ``excluded_trials`` the trial ids it
    excluded, whose trial-level answers are left out. With ``out_dir``,
    writes into ``<out_dir>/questionnaires/``: ``summary.{csv,md}``,
    ``cells.csv``, ``tests.csv``, ``pairwise.csv``, ``ranking_<id>.csv``
    and (``figures``) the figures as PNG, PDF and SVG; nothing when there
    are no answers.
    """
    data = load_responses(db)
    values = data.values
    excluded: dict[str, int] = {}
    if participants is not None:
        keep = values["participant"].isin(list(participants))
        n = int(values.loc[~keep, "response_id"].nunique())
        if n:
            excluded["answers of excluded participants"] = n
        values = values[keep]
    gone = {int(t) for t in excluded_trials}
    if gone:
        about = (values["after"] == "trial") & values["trial_id"].isin(list(gone))
        n = int(values.loc[about, "response_id"].nunique())
        if n:
            excluded["answers about excluded trials"] = n
        values = values[~about]
    values = values.reset_index(drop=True)
    cells = participant_cells(values, levels)
    summary = summarise(cells)
    stats: dict[str, MeasureStats] = {}
    notes: list[str] = []
    counts: dict[str, pd.DataFrame] = {}
    for (inst, measure), part in values.groupby(["instrument", "measure"], sort=False):
        scale = str(part["scale"].iloc[0])
        if part["scale"].nunique() > 1:
            notes.append(f"{inst}: answers stored with scales {sorted(set(part['scale']))}")
        s = _test_measure(cells, str(inst), str(measure), scale, missing)
        stats[s.key] = s
        notes += [n for n in s.notes if s.test != "none"]
        if measure == RANK:
            lv = list(dict.fromkeys(cells.loc[cells["instrument"] == inst, "method"]))
            counts[str(inst)] = ranking_counts(values, str(inst), lv)
    result = QuestionnaireResult(data, values, cells, summary, stats, counts, [], notes, excluded)
    if out_dir is not None and len(values):
        result.files = _write(result, Path(out_dir), figures)
    return result


# ------------------------------------------------------------------ files


def _write_text(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


def _write(result: QuestionnaireResult, out: Path, figures: bool) -> list[Path]:
    folder = out / FOLDER
    files = [
        _write_text(folder / "summary.csv", result.summary.to_csv(index=False)),
        _write_text(folder / "summary.md", summary_markdown(result) + "\n"),
        _write_text(folder / "cells.csv", result.cells.to_csv(index=False)),
    ]
    tested = [s for s in result.stats.values() if s.test != "none"]
    if tested:
        omnibus = pd.concat([s.omnibus.assign(scale=s.scale) for s in tested], ignore_index=True)
        pairs = pd.concat([s.posthoc.assign(test=s.test) for s in tested], ignore_index=True)
        files.append(_write_text(folder / "tests.csv", omnibus.to_csv(index=False)))
        files.append(_write_text(folder / "pairwise.csv", pairs.to_csv(index=False)))
    for inst, counts in result.ranking_counts.items():
        files.append(_write_text(folder / f"ranking_{inst}.csv", counts.to_csv(index=False)))
    if figures:
        files += _figures(result, folder)
    return files


def _plotted(result: QuestionnaireResult) -> list[MeasureStats]:
    """The measures drawn as boxplots: each instrument's score, or its items when it has none."""
    by_instrument: dict[str, list[MeasureStats]] = {}
    for s in result.stats.values():
        if s.test != "none" and s.measure != RANK:
            by_instrument.setdefault(s.instrument, []).append(s)
    drawn = []
    for measures in by_instrument.values():
        scored = [s for s in measures if s.measure == SCORE]
        drawn += scored or measures
    return drawn


def _figures(result: QuestionnaireResult, folder: Path) -> list[Path]:
    files: list[Path] = []
    titles = result.data.instruments
    for s in _plotted(result):
        part = result.cells[
            (result.cells["instrument"] == s.instrument)
            & (result.cells["measure"] == s.measure)
            & (result.cells["method"] != NO_METHOD)
        ]
        levels = list(dict.fromkeys(part["method"]))
        posthoc = s.posthoc if len(s.posthoc) else None
        title = titles.get(s.instrument, (s.instrument, ()))[0]
        with plots.publication_style():
            tiers = plots.bracket_tier_count(posthoc, levels)
            fig = plt.figure(figsize=plots.figure_size_in("boxplot", "single", tiers=tiers),
                             layout="constrained")  # fmt: skip
            ax = fig.add_subplot()
            ylabel = f"{s.measure} (participant mean)"
            plots.boxplot(part, "value", levels=levels, ax=ax, ylabel=ylabel, posthoc=posthoc)
            ax.set_title(title if s.measure == SCORE else f"{title}: {s.measure}")
        files += plots.save_figure(fig, folder / f"{s.instrument}_{s.measure}")
    for inst, counts in result.ranking_counts.items():
        fig = ranking_figure(counts, titles.get(inst, (inst, ()))[0])
        files += plots.save_figure(fig, folder / f"{inst}_ranks")
    return files


def ranking_figure(counts: pd.DataFrame, title: str, width: plots.Width = "single") -> Any:
    """A stacked bar per method: how many rankings put it at each rank (rank 1 at the bottom).

    Ranks take colours from cividis (colour-blind safe, dark for rank 1);
    each bar's edge and hatch are its method's (`analysis.figures.method_styles`),
    and each segment's ``gid`` is ``"<method> rank_<k>"`` (an element id in the SVG).
    """
    levels = [str(m) for m in counts["method"]]
    styles = plots.method_styles(levels)
    rank_columns = [c for c in counts.columns if c.startswith("rank_")]
    colours = plt.get_cmap("cividis")(np.linspace(0.1, 0.9, max(len(rank_columns), 1)))
    with plots.publication_style():
        fig = plt.figure(figsize=plots.figure_size_in("boxplot", width), layout="constrained")
        ax = fig.add_subplot()
        bottom = np.zeros(len(levels))
        x = np.arange(len(levels))
        for n, column in enumerate(rank_columns):
            heights = counts[column].to_numpy(float)
            label = f"rank {n + 1}" + (" (most preferred)" if n == 0 else "")
            bars = ax.bar(x, heights, 0.6, bottom=bottom, color=colours[n], label=label)
            for bar, lvl in zip(bars, levels, strict=True):
                bar.set_gid(f"{lvl} {column}")
                bar.set_edgecolor(styles[lvl].color)
                bar.set_linewidth(0.8)
                bar.set_hatch(styles[lvl].hatch)
            bottom += heights
        ax.set_xticks(x, levels)
        ax.set_ylabel("rankings")
        ax.set_title(f"{title}: ranks per method")
        ax.set_ylim(0, max(float(bottom.max()), 1.0))
        ax.grid(axis="y", alpha=0.3, lw=0.5)
        fig.legend(loc="outside lower center", ncol=min(len(rank_columns), 4), frameon=False,
                   handlelength=1.2, columnspacing=1.0)  # fmt: skip
    return fig


# ------------------------------------------------------------------ report text


def _p(p: float) -> str:
    if not np.isfinite(p):
        return "p = n/a"
    return "p < 0.0001" if p < 1e-4 else f"p = {p:.4f}"


def _n(v: float, digits: int = 2) -> str:
    return f"{v:.{digits}f}" if np.isfinite(v) else "n/a"


def summary_markdown(result: QuestionnaireResult, instrument: str | None = None) -> str:
    """The summary table (of one instrument, or all) as Markdown: mean ± SD, median [Q1, Q3]."""
    s = result.summary
    if instrument is not None:
        s = s[s["instrument"] == instrument]
    frame = pd.DataFrame(
        {
            "instrument": s["instrument"],
            "measure": s["measure"],
            "method": s["method"],
            "n": s["n"].astype(int).astype(str),
            "answers": s["n_answers"].astype(int).astype(str),
            "mean ± SD": [f"{_n(m)} ± {_n(sd)}" for m, sd in zip(s["mean"], s["sd"], strict=True)],
            "median [IQR]": [
                f"{_n(md)} [{_n(a)}, {_n(b)}]"
                for md, a, b in zip(s["median"], s["q1"], s["q3"], strict=True)
            ],
        }
    )
    if instrument is not None:
        frame = frame.drop(columns="instrument")
    return cast(str, frame.to_markdown(index=False, disable_numparse=True))


def measure_sentence(s: MeasureStats) -> str:
    """The numbers of one measure's test written out."""
    if s.test == "none":
        return f"`{s.measure}`: {s.notes[0]}."
    parts = []
    if s.test == "rm_anova":
        for _, r in s.omnibus.iterrows():
            if r["status"] != "ok":
                what = "rm-ANOVA" if r["test"] == "rm_anova" else "linear mixed model"
                parts.append(f"{what} {r['status']}: {r['note']}.")
            elif r["test"] == "rm_anova":
                parts.append(
                    f"rm-ANOVA F({r['df1']:.0f}, {r['df2']:.0f}) = {r['F']:.2f}, {_p(r['p'])}, "
                    f"generalized eta squared = {r['ges']:.3f}; Greenhouse-Geisser epsilon = "
                    f"{r['eps_gg']:.3f}, corrected {_p(r['p_gg'])}."
                )
            else:
                parts.append(
                    f"linear mixed model (random intercept per participant): Wald chi2("
                    f"{r['df1']:.0f}) = {r['chi2']:.2f}, {_p(r['p'])}."
                )
        kind = "paired t-tests"
        sig = s.posthoc[s.posthoc["p_holm"] < 0.05]
        pairs = "; ".join(
            f"{r['A']} vs {r['B']}: t({r['dof']:.0f}) = {r['T']:.2f}, Holm {_p(r['p_holm'])}"
            for _, r in sig.iterrows()
        )
    else:
        f = s.omnibus.iloc[0]
        if f["status"] == "ok":
            parts.append(
                f"Friedman chi2({f['dof']:.0f}) = {f['Q']:.2f}, {_p(f['p'])}, Kendall's W = "
                f"{f['kendall_W']:.3f}."
            )
        else:
            parts.append(f"Friedman test {f['status']}: {f['note']}.")
        kind = "Wilcoxon signed-rank tests"
        sig = s.posthoc[s.posthoc["p_holm"] < 0.05]
        pairs = "; ".join(
            f"{r['A']} vs {r['B']}: W = {r['W']:.1f}, Holm {_p(r['p_holm'])}"
            for _, r in sig.iterrows()
        )
    if pairs:
        parts.append(f"Holm-corrected {kind} at 0.05: {pairs}.")
    else:
        parts.append(f"No Holm-corrected difference at 0.05 ({kind}).")
    return f"`{s.measure}` ({s.scale}): " + " ".join(parts)


def _link(path: Path, out: Path) -> str:
    rel = path.relative_to(out).as_posix()
    return f"[{rel}]({rel})"


def section_lines(result: QuestionnaireResult | None, out: Path) -> list[str]:
    """The report's "Questionnaires" section (module docstring), linking every file written."""
    lines = ["## Questionnaires", ""]
    if result is None or result.data.responses.empty:
        lines += ["No questionnaire answers in the database: there were none to analyse.", ""]
        return lines
    values = result.values
    if values.empty:
        lines += [
            "Every questionnaire answer in the database is of an excluded participant or about "
            "an excluded trial: there were none to analyse.",
            "",
        ]
        return lines
    answers = values.drop_duplicates("response_id")
    simulated = answers[answers["source"] == "simulated"]
    sources = answers["source"].value_counts().sort_index()
    lines += [
        f"{len(answers)} answers from {answers['participant'].nunique()} participant(s) "
        f"({', '.join(f'{k}: {v}' for k, v in sources.items())}).",
        "",
    ]
    if len(simulated):
        share = "All" if len(simulated) == len(answers) else f"{len(simulated)} of {len(answers)}"
        lines += [
            f"> **{share} of these answers are {SIMULATED_MARK}** (`responses.source` = "
            "`simulated`, from `study.participants.answers`): their numbers describe that model.",
            "",
        ]
    for what, n in result.excluded.items():
        lines += [f"Left out: {n} {what}.", ""]
    lines += [
        "Each value (an instrument's score where it has one, and each item) is first averaged "
        "over the participant's answers under each method (a trial-level item is answered "
        "after every trial): one value per participant x method. The tables give, over those "
        "participant means, n (participants), the answers behind them, mean ± SD and median "
        "[Q1, Q3]. Interval scales: repeated-measures ANOVA (Greenhouse-Geisser) with "
        "Holm-corrected paired t-tests; ordinal items and ranks: Friedman's test (Kendall's W) "
        "with Holm-corrected Wilcoxon signed-rank tests.",
        "",
    ]
    files = result.files
    out_files = {p.name: p for p in files}
    for inst, (title, _) in result.data.instruments.items():
        mine = answers[answers["instrument"] == inst]
        if mine.empty:
            continue
        n_sim = int((mine["source"] == "simulated").sum())
        scale = ", ".join(sorted(set(mine["scale"])))
        after = ", ".join(sorted(set(mine["after"])))
        lines += [f"### {title} (`{inst}`)", ""]
        lines += [
            f"{len(mine)} answers, {mine['participant'].nunique()} participant(s); asked after: "
            f"{after}; {scale} scale." + (f" **{n_sim} are {SIMULATED_MARK}.**" if n_sim else ""),
            "",
            summary_markdown(result, inst),
            "",
        ]
        for s in result.stats.values():
            if s.instrument == inst:
                lines += [measure_sentence(s), ""]
        if inst in result.ranking_counts:
            counts = result.ranking_counts[inst]
            lines += [
                "How many rankings put each method at each rank (1 most preferred):",
                "",
                cast(str, counts.to_markdown(index=False)),
                "",
            ]
        for name in sorted(out_files):
            p = out_files[name]
            if p.suffix == ".png" and (
                p.stem.startswith(f"{inst}_") and p.stem[len(inst) + 1 :] in _measures(result, inst)
            ):
                rel = p.relative_to(out).as_posix()
                others = [q for q in files if q.stem == p.stem and q != p]
                lines += [f"![{p.stem}]({rel})", ""]
                if others:
                    lines += ["Vector: " + ", ".join(_link(q, out) for q in others), ""]
    if result.warnings:
        lines += [f"> **Note:** {w}\n" for w in result.warnings]
    tables = [p for p in files if p.suffix in (".csv", ".md")]
    if tables:
        lines += ["Files: " + ", ".join(_link(p, out) for p in tables), ""]
    return lines


def _measures(result: QuestionnaireResult, inst: str) -> set[str]:
    return {s.measure for s in result.stats.values() if s.instrument == inst} | {"ranks"}

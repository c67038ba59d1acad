"""Repeated-measures statistics over methods: means, ANOVA, post-hoc, Friedman, mixed model.

Also the statistics of the safety measures (`analyse_safety`): Cochran's Q
for whether a participant entered the obstacle under a method, and the same
machinery as Table I's metrics for the depth and the time inside.

Every function takes a long DataFrame plus column names (``data, dv,
within, subject``) and returns a tidy DataFrame with stable column names.
The statistics come from pingouin (ANOVA, Mauchly, Greenhouse-Geisser,
pairwise tests, Friedman) and statsmodels (MixedLM); none is computed here.

Design (Section VIII): every participant runs every method, so the unit of
analysis is the participant x method mean of a metric. With 16 participants
and 4 methods the ANOVA has F(3, 45).

Effect size: ``ges`` is the generalized eta squared (Olejnik & Algina 2003;
Bakeman 2005), afex's default; for a one-way within-subjects design it is
``SS_method / (SS_method + SS_subject + SS_error)`` and equals pingouin's
``ng2``. ``np2`` (partial eta squared, ``SS_method / (SS_method + SS_error)``)
is given beside it.

Missing cells (a participant with no usable trial under some method): the
repeated-measures ANOVA and the Friedman test need complete blocks, and
pingouin would drop such a participant without a word. So they are not run;
the row says why (``status`` = ``refused``), and by default a linear mixed
model (statsmodels MixedLM, random intercept per participant, REML) on all
available cells is reported instead, with a Wald chi-squared test of the
method term. Pairwise tests then use every participant with both methods of
the pair, and ``n`` says how many that was.
"""

from __future__ import annotations

import itertools
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import pandas as pd
import pingouin as pg
import statsmodels.formula.api as smf

from analysis.errors import AnalysisWarning, InvalidOptionError

MissingPolicy = Literal["mixedlm", "refuse"]
MISSING_POLICIES: tuple[str, ...] = ("mixedlm", "refuse")

ANOVA_COLUMNS: tuple[str, ...] = (
    "metric",
    "test",
    "status",
    "n_subjects",
    "df1",
    "df2",
    "F",
    "p",
    "mauchly_W",
    "mauchly_p",
    "sphericity",
    "eps_gg",
    "df1_gg",
    "df2_gg",
    "p_gg",
    "ges",
    "np2",
    "chi2",
    "note",
)
POSTHOC_COLUMNS: tuple[str, ...] = (
    "metric",
    "A",
    "B",
    "n",
    "mean_A",
    "mean_B",
    "T",
    "dof",
    "p_unc",
    "p_holm",
    "hedges_g",
    "note",
)
FRIEDMAN_COLUMNS: tuple[str, ...] = (
    "metric",
    "status",
    "n_subjects",
    "Q",
    "dof",
    "p",
    "kendall_W",
    "note",
)
COCHRAN_COLUMNS: tuple[str, ...] = (
    "metric",
    "status",
    "n_subjects",
    "Q",
    "dof",
    "p",
    "note",
)


@contextmanager
def _pingouin_quiet() -> Iterator[None]:
    """Silence pingouin's notices that the tables already carry.

    Its pandas deprecation notices are about its code, not the data; "x and
    y are equals" and the division warnings that follow it become the
    ``note`` of that pair in :func:`pairwise`.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="The inplace keyword")
        warnings.filterwarnings("ignore", message="x and y are equals")
        warnings.filterwarnings("ignore", category=RuntimeWarning, module="pingouin")
        # one participant (a pilot): no degrees of freedom; the tables say so
        warnings.filterwarnings("ignore", message="Degrees of freedom <= 0")
        with np.errstate(invalid="ignore", divide="ignore"):
            yield


def participant_means(
    data: pd.DataFrame,
    dv: str,
    within: str = "method",
    subject: str = "participant",
    *,
    levels: Sequence[str] | None = None,
    subjects: Sequence[str] | None = None,
) -> pd.DataFrame:
    """Return the mean of ``dv`` per subject x level, one row per cell, empty cells kept.

    Every pair of ``subjects`` (default: those in ``data``) and ``levels``
    (default: those in ``data``) gets a row; a cell without a finite value
    has ``dv`` NaN and ``n_trials`` 0, so a missing cell is visible instead
    of absent. Columns: ``subject``, ``within``, ``dv``, ``n_trials``.
    """
    levels = list(levels) if levels is not None else sorted(data[within].unique())
    subjects = list(subjects) if subjects is not None else sorted(data[subject].unique())
    finite = data[np.isfinite(data[dv].astype(float))]
    grouped = finite.groupby([subject, within], observed=True)[dv].agg(["mean", "count"])
    index = pd.MultiIndex.from_product([subjects, levels], names=[subject, within])
    grouped = grouped.reindex(index)
    out = grouped.reset_index().rename(columns={"mean": dv, "count": "n_trials"})
    out["n_trials"] = out["n_trials"].fillna(0).astype(int)
    out[within] = pd.Categorical(out[within], categories=levels, ordered=True)
    return out


def missing_cells(
    data: pd.DataFrame, dv: str, within: str = "method", subject: str = "participant"
) -> pd.DataFrame:
    """Return the subject x level cells of ``data`` whose ``dv`` is NaN."""
    return data.loc[data[dv].isna(), [subject, within]].reset_index(drop=True)


def describe_missing(
    cells: pd.DataFrame, within: str, subject: str, levels: Sequence[str] | None = None
) -> str:
    """Return missing cells as text: 'P03 x NG, P07 x NG/LB, P09 (no data)'."""
    if cells.empty:
        return ""
    all_levels = set(map(str, levels)) if levels is not None else set()
    parts = []
    for subj, grp in cells.groupby(subject, sort=True):
        missing = list(grp[within].astype(str))
        if all_levels and set(missing) == all_levels:
            parts.append(f"{subj} (no data)")
        else:
            parts.append(f"{subj} x {'/'.join(missing)}")
    return ", ".join(parts)


def no_within_variation(
    data: pd.DataFrame, dv: str, within: str = "method", subject: str = "participant"
) -> bool:
    """True if every subject has the same value under every level (to round-off).

    Then F, the Friedman statistic and the effect sizes are 0/0; pingouin
    returns round-off noise (even negative F) instead of saying so.
    """
    values = data[dv].astype(float)
    spread = values.groupby(data[subject]).agg(lambda v: v.max() - v.min())
    scale = max(1.0, float(values.abs().max()))
    return bool((spread <= 1e-9 * scale).all())


def _empty_row(metric: str, test: str) -> dict[str, object]:
    row: dict[str, object] = dict.fromkeys(ANOVA_COLUMNS, np.nan)
    row.update(metric=metric, test=test, status="ok", note="")
    return row


def rm_anova(
    data: pd.DataFrame,
    dv: str,
    within: str = "method",
    subject: str = "participant",
) -> pd.DataFrame:
    """Return the one-way repeated-measures ANOVA of ``dv`` over ``within`` as one tidy row.

    ``data`` holds one value per subject x level with no missing cell
    (see :func:`participant_means`); a missing cell raises
    :class:`~analysis.errors.MissingCellsError` rather than letting pingouin
    drop the subject. Columns: :data:`ANOVA_COLUMNS` (``df1``, ``df2``,
    ``F``, ``p`` uncorrected; Mauchly's ``W`` and p; Greenhouse-Geisser
    ``eps_gg``, corrected dfs ``df1_gg``/``df2_gg`` and ``p_gg``; ``ges``
    generalized and ``np2`` partial eta squared).
    """
    from analysis.errors import MissingCellsError

    cells = missing_cells(data, dv, within, subject)
    if not cells.empty:
        raise MissingCellsError(
            f"repeated-measures ANOVA of {dv} needs every {subject} under every {within}; "
            f"missing: {describe_missing(cells, within, subject)}"
        )
    frame = data[[subject, within, dv]].astype({within: str})
    if frame[within].nunique() < 2:  # a pilot that has run one method
        row = _empty_row(dv, "rm_anova")
        row.update(
            status="undefined",
            n_subjects=int(frame[subject].nunique()),
            df1=0.0,
            note="F is undefined: the ANOVA needs at least two methods",
        )
        return pd.DataFrame([row], columns=list(ANOVA_COLUMNS))
    if frame[subject].nunique() < 2:  # pingouin divides by zero (a pilot of one person)
        row = _empty_row(dv, "rm_anova")
        row.update(
            status="undefined",
            n_subjects=int(frame[subject].nunique()),
            df1=float(frame[within].nunique() - 1),
            df2=0.0,
            note="F is undefined: the ANOVA needs at least two participants",
        )
        return pd.DataFrame([row], columns=list(ANOVA_COLUMNS))
    if no_within_variation(frame, dv, within, subject):
        row = _empty_row(dv, "rm_anova")
        row.update(
            status="undefined",
            n_subjects=int(frame[subject].nunique()),
            df1=float(frame[within].nunique() - 1),
            df2=float((frame[within].nunique() - 1) * (frame[subject].nunique() - 1)),
            note="F is undefined: every participant has the same value under every method",
        )
        return pd.DataFrame([row], columns=list(ANOVA_COLUMNS))
    with _pingouin_quiet():
        aov = pg.rm_anova(frame, dv=dv, within=within, subject=subject, correction=True)
        np2 = pg.rm_anova(frame, dv=dv, within=within, subject=subject, effsize="np2")
    # pingouin drops the columns it cannot compute (all-NaN), so read them with .get.
    a = aov.iloc[0]

    def get(key: str) -> float:
        return float(a[key]) if key in a and pd.notna(a[key]) else np.nan

    row = _empty_row(dv, "rm_anova")
    eps = get("eps")
    f_value = get("F")
    row.update(
        n_subjects=int(frame[subject].nunique()),
        df1=get("ddof1"),
        df2=get("ddof2"),
        F=f_value,
        p=get("p_unc"),
        mauchly_W=get("W_spher"),
        mauchly_p=get("p_spher"),
        sphericity=bool(a["sphericity"]) if "sphericity" in a else np.nan,
        eps_gg=eps,
        df1_gg=get("ddof1") * eps,
        df2_gg=get("ddof2") * eps,
        p_gg=get("p_GG_corr"),
        ges=get("ng2"),
        np2=float(np2.iloc[0]["np2"]) if "np2" in np2 else np.nan,
    )
    if not np.isfinite(f_value):
        row.update(status="undefined", note="pingouin returned no finite F")
    return pd.DataFrame([row], columns=list(ANOVA_COLUMNS))


def mixed_model(
    data: pd.DataFrame,
    dv: str,
    within: str = "method",
    subject: str = "participant",
    *,
    levels: Sequence[str] | None = None,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Return (omnibus row, coefficients) of a linear mixed model ``dv ~ within + (1 | subject)``.

    statsmodels MixedLM, REML, random intercept per subject, fitted on the
    rows with a finite ``dv`` (empty cells contribute nothing, and
    ``n_subjects`` counts every subject with at least one value). The
    omnibus test is the Wald chi-squared test of the ``within`` term
    (``MixedLMResults.wald_test_terms``); the reference level is the first of
    ``levels``. Convergence warnings are kept in ``note``.
    """
    levels = list(levels) if levels is not None else sorted(data[within].astype(str).unique())
    frame = pd.DataFrame(
        {
            "y": data[dv].astype(float).to_numpy(),
            "cond": data[within].astype(str).to_numpy(),
            "subj": data[subject].astype(str).to_numpy(),
        }
    )
    frame = frame[np.isfinite(frame["y"])]
    present = [lvl for lvl in levels if lvl in set(frame["cond"])]
    if len(present) < 2 or frame["subj"].nunique() < 2:
        # a pilot: one method or one participant with values; nothing to fit
        row = _empty_row(dv, "mixedlm")
        row.update(
            status="undefined",
            n_subjects=int(frame["subj"].nunique()),
            note="MixedLM is undefined: it needs values under at least two methods and"
            " from at least two participants",
        )
        return pd.DataFrame([row], columns=list(ANOVA_COLUMNS)), pd.DataFrame()
    # the reference level: the first of ``levels`` that has values
    term = f"C(cond, Treatment({present[0]!r}))"
    try:
        return _fit_mixed(frame, dv, within, term)
    except (np.linalg.LinAlgError, ValueError) as e:
        row = _empty_row(dv, "mixedlm")
        row.update(
            status="failed",
            n_subjects=int(frame["subj"].nunique()),
            note=f"MixedLM could not be fitted: {e}",
        )
        return pd.DataFrame([row], columns=list(ANOVA_COLUMNS)), pd.DataFrame()


def _fit_mixed(
    frame: pd.DataFrame, dv: str, within: str, term: str
) -> tuple[pd.DataFrame, pd.DataFrame]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fit = smf.mixedlm(f"y ~ {term}", frame, groups=frame["subj"]).fit(reml=True)
        terms = fit.wald_test_terms(scalar=True).summary_frame()
        coefs = pd.DataFrame(
            {
                "metric": dv,
                "term": fit.fe_params.index.str.replace(term, within, regex=False),
                "estimate": fit.fe_params.to_numpy(),
                "se": fit.bse_fe.to_numpy(),
                "z": fit.tvalues[fit.fe_params.index].to_numpy(),
                "p": fit.pvalues[fit.fe_params.index].to_numpy(),
            }
        )
    notes = sorted({str(w.message).splitlines()[0] for w in caught})
    row = _empty_row(dv, "mixedlm")
    test = terms.loc[term]
    row.update(
        n_subjects=int(frame["subj"].nunique()),
        df1=float(test["df constraint"]),
        chi2=float(test["chi2"]),
        p=float(test["P>chi2"]),
        note="MixedLM (REML, random intercept per participant), Wald chi2 of method"
        + (f"; statsmodels warned: {'; '.join(notes)}" if notes else ""),
    )
    return pd.DataFrame([row], columns=list(ANOVA_COLUMNS)), coefs


def pairwise(
    data: pd.DataFrame,
    dv: str,
    within: str = "method",
    subject: str = "participant",
    *,
    levels: Sequence[str] | None = None,
) -> pd.DataFrame:
    """Return Holm-corrected pairwise paired t-tests between the levels of ``within``.

    pingouin ``pairwise_tests(padjust="holm", nan_policy="pairwise")``: each
    pair uses the subjects with both values, and ``n`` reports how many.
    ``hedges_g`` is pingouin's Hedges' g. Rows follow the order of
    ``levels``. Columns: :data:`POSTHOC_COLUMNS`. A pair that fewer than two
    subjects have both of (sparse cells, e.g. the depth of the entries into
    the obstacle) gets a row without a test, and Holm's correction runs over
    the pairs that were tested (pingouin cannot test such a pair).
    """
    levels = list(levels) if levels is not None else sorted(data[within].astype(str).unique())
    if len(levels) < 2:  # a pilot that has run one method: there is no pair to test
        return pd.DataFrame(columns=list(POSTHOC_COLUMNS))
    wide = data.astype({within: str}).pivot(index=subject, columns=within, values=dv)
    wide = wide.reindex(columns=levels)
    long = wide.reset_index().melt(id_vars=subject, var_name=within, value_name=dv)
    pairs = list(itertools.combinations(levels, 2))
    testable = [(a, b) for a, b in pairs if len(wide[[a, b]].dropna()) >= 2]
    with _pingouin_quiet():
        if len(testable) == len(pairs):
            res = pg.pairwise_tests(
                data=long,
                dv=dv,
                within=within,
                subject=subject,
                padjust="holm",
                effsize="hedges",
                nan_policy="pairwise",
            )
        else:
            res = _sparse_pairwise(long, dv, within, subject, pairs, testable)
    if "p_corr" not in res:  # one pair: pingouin corrects nothing, Holm of one test is itself
        res["p_corr"] = res["p_unc"] if "p_unc" in res else np.nan
    rank = {lvl: i for i, lvl in enumerate(levels)}
    rows = []
    for _, r in res.iterrows():
        a, b = str(r["A"]), str(r["B"])
        if rank[a] > rank[b]:  # present pairs in the method order, signs follow
            a, b, sign = b, a, -1.0
        else:
            sign = 1.0
        both = wide[[a, b]].dropna()
        t_value = float(r["T"]) if "T" in r and pd.notna(r["T"]) else np.nan
        note = ""
        if len(both) < 2:
            note = "no test: fewer than two participants have both methods"
        elif not np.isfinite(t_value):
            # pingouin gives no t when the paired differences are all zero.
            note = "no test: the two methods have identical values"
        rows.append(
            {
                "metric": dv,
                "A": a,
                "B": b,
                "n": len(both),
                "mean_A": float(both[a].mean()),
                "mean_B": float(both[b].mean()),
                "T": sign * t_value,
                "dof": float(r.get("dof", len(both) - 1)),
                "p_unc": float(r.get("p_unc", np.nan)),
                "p_holm": float(r.get("p_corr", np.nan)),
                "hedges_g": sign * float(r.get("hedges", np.nan)),
                "note": note,
            }
        )
    out = pd.DataFrame(rows, columns=list(POSTHOC_COLUMNS))
    key = out["A"].map(rank) * len(levels) + out["B"].map(rank)
    return out.iloc[np.argsort(key.to_numpy(), kind="stable")].reset_index(drop=True)


def _sparse_pairwise(
    long: pd.DataFrame,
    dv: str,
    within: str,
    subject: str,
    pairs: Sequence[tuple[str, str]],
    testable: Sequence[tuple[str, str]],
) -> pd.DataFrame:
    """pingouin's pairwise rows for ``pairs``, testing only ``testable``, Holm over those."""
    rows: list[dict[str, object]] = []
    for a, b in pairs:
        row: dict[str, object] = {"A": a, "B": b}
        if (a, b) in testable:
            part = long[long[within].isin([a, b])]
            r = pg.pairwise_tests(
                data=part, dv=dv, within=within, subject=subject, effsize="hedges",
                nan_policy="pairwise",
            ).iloc[0]  # fmt: skip
            sign = 1.0 if str(r["A"]) == a else -1.0
            # pingouin leaves T, p and g out when the paired differences are all zero
            row.update(T=sign * float(r.get("T", np.nan)), dof=float(r.get("dof", np.nan)))
            row.update(p_unc=float(r.get("p_unc", np.nan)))
            row.update(hedges=sign * float(r.get("hedges", np.nan)))
        rows.append(row)
    res = pd.DataFrame(rows, columns=["A", "B", "T", "dof", "p_unc", "hedges"])
    tested = res["p_unc"].notna().to_numpy()
    res["p_corr"] = np.nan
    if tested.any():
        _, corrected = pg.multicomp(res.loc[tested, "p_unc"].to_numpy(float), method="holm")
        res.loc[tested, "p_corr"] = corrected
    return res


def _blocked_test_refused(
    row: dict[str, object],
    test: str,
    what: str,
    data: pd.DataFrame,
    dv: str,
    within: str,
    subject: str,
) -> bool:
    """Whether a test on complete blocks (Friedman, Cochran) cannot run; ``row`` says why.

    It cannot with a missing cell (``status`` ``refused``) or when every
    subject has the same ``what`` under every level (``undefined``: 0/0).
    """
    cells = missing_cells(data, dv, within, subject)
    if not cells.empty:
        row.update(
            status="refused",
            note=f"{test} needs every participant under every method; missing: "
            + describe_missing(cells, within, subject),
        )
        return True
    if no_within_variation(data, dv, within, subject):
        row.update(
            status="undefined",
            n_subjects=int(data[subject].nunique()),
            note=f"every participant has the same {what} under every method",
        )
        return True
    return False


def friedman(
    data: pd.DataFrame,
    dv: str,
    within: str = "method",
    subject: str = "participant",
) -> pd.DataFrame:
    """Return the Friedman test of ``dv`` over ``within`` (pingouin, chi-squared) as one row.

    Needs complete blocks; with a missing cell the row has ``status``
    ``refused`` and says why. ``kendall_W`` is Kendall's coefficient of
    concordance. Columns: :data:`FRIEDMAN_COLUMNS`.
    """
    row: dict[str, object] = dict.fromkeys(FRIEDMAN_COLUMNS, np.nan)
    row.update(metric=dv, status="ok", note="")
    if not _blocked_test_refused(row, "Friedman", "value", data, dv, within, subject):
        frame = data[[subject, within, dv]].astype({within: str})
        with _pingouin_quiet():
            res = pg.friedman(frame, dv=dv, within=within, subject=subject).iloc[0]
        row.update(
            n_subjects=int(frame[subject].nunique()),
            Q=float(res["Q"]),
            dof=float(res["ddof1"]),
            p=float(res["p_unc"]),
            kendall_W=float(res["W"]),
        )
    return pd.DataFrame([row], columns=list(FRIEDMAN_COLUMNS))


@dataclass(frozen=True)
class MetricStats:
    """All statistics of one metric: tidy tables plus the warnings a reader must see."""

    metric: str
    anova: pd.DataFrame
    posthoc: pd.DataFrame
    friedman: pd.DataFrame
    mixed_coefficients: pd.DataFrame | None
    missing: pd.DataFrame
    warnings: tuple[str, ...] = field(default_factory=tuple)


def analyse_metric(
    data: pd.DataFrame,
    dv: str,
    within: str = "method",
    subject: str = "participant",
    *,
    levels: Sequence[str] | None = None,
    missing: MissingPolicy = "mixedlm",
) -> MetricStats:
    """Return ANOVA, post-hoc and Friedman results of ``dv`` (one row per subject x level).

    With missing cells the ANOVA row is ``refused`` with the reason, and
    ``missing="mixedlm"`` adds a MixedLM row (see the module docstring);
    ``missing="refuse"`` stops there. Either way a warning naming the cells
    is returned and emitted as :class:`~analysis.errors.AnalysisWarning`.
    """
    if missing not in MISSING_POLICIES:
        raise InvalidOptionError(f"missing must be one of {MISSING_POLICIES}, got {missing!r}")
    levels = list(levels) if levels is not None else sorted(data[within].astype(str).unique())
    cells = missing_cells(data, dv, within, subject)
    notes: list[str] = []
    coefs = None
    if cells.empty:
        anova = rm_anova(data, dv, within, subject)
    else:
        text = describe_missing(cells, within, subject, levels)
        refused = _empty_row(dv, "rm_anova")
        refused.update(
            status="refused",
            n_subjects=int(data[subject].nunique()),
            note=f"not run: missing cells ({text}); the ANOVA would drop those participants",
        )
        rows = [pd.DataFrame([refused], columns=list(ANOVA_COLUMNS))]
        if missing == "mixedlm":
            mixed_row, coefs = mixed_model(data, dv, within, subject, levels=levels)
            rows.append(mixed_row)
            action = "a linear mixed model (MixedLM) on all available cells is reported instead"
            if mixed_row.iloc[0]["status"] != "ok":
                action += f", but it failed ({mixed_row.iloc[0]['note']})"
            if coefs is not None and coefs.empty:
                coefs = None
        else:
            action = "no omnibus test is reported (policy: refuse)"
        anova = pd.concat(rows, ignore_index=True)
        notes.append(
            f"{dv}: {len(cells)} missing {subject} x {within} cell(s): {text}. "
            f"The repeated-measures ANOVA and Friedman test were not run; {action}. "
            "Pairwise tests use the participants with both methods (see n)."
        )
    undefined = anova[anova["status"] == "undefined"]
    if len(undefined):
        notes.append(f"{dv}: the ANOVA is undefined: {undefined.iloc[0]['note']}.")
    for note in notes:
        warnings.warn(note, AnalysisWarning, stacklevel=2)
    return MetricStats(
        metric=dv,
        anova=anova,
        posthoc=pairwise(data, dv, within, subject, levels=levels),
        friedman=friedman(data, dv, within, subject),
        mixed_coefficients=coefs,
        missing=cells,
        warnings=tuple(notes),
    )


def cochran(
    data: pd.DataFrame,
    dv: str,
    within: str = "method",
    subject: str = "participant",
) -> pd.DataFrame:
    """Return Cochran's Q test of a binary ``dv`` over ``within`` (pingouin) as one row.

    ``data`` holds one 0/1 value per subject x level (Cochran 1950: matched
    binary outcomes; chi-squared with ``levels - 1`` df). Like
    :func:`friedman` it needs complete blocks (``status`` ``refused`` with a
    missing cell, where pingouin would drop the subject), and when every
    subject has the same outcome under every level Q is 0/0 (``status``
    ``undefined``). Columns: :data:`COCHRAN_COLUMNS`.
    """
    row: dict[str, object] = dict.fromkeys(COCHRAN_COLUMNS, np.nan)
    row.update(metric=dv, status="ok", note="")
    values = data[dv].astype(float)
    if not values.dropna().isin([0.0, 1.0]).all():
        raise InvalidOptionError(f"Cochran's Q needs a 0/1 variable; {dv} has other values")
    if not _blocked_test_refused(row, "Cochran's Q", "outcome", data, dv, within, subject):
        frame = data[[subject, within, dv]].astype({within: str, dv: float})
        with _pingouin_quiet():
            res = pg.cochran(frame, dv=dv, within=within, subject=subject).iloc[0]
        row.update(
            n_subjects=int(frame[subject].nunique()),
            Q=float(res["Q"]),
            dof=float(res["dof"]),
            p=float(res["p_unc"]),
        )
    return pd.DataFrame([row], columns=list(COCHRAN_COLUMNS))


SAFETY_CELL_COLUMNS: tuple[str, ...] = (
    "n_trials",
    "n_entered",
    "entered_any",
    "entered_pct",
    "depth_cm",
    "deepest_cm",
    "time_inside_s",
    "total_time_inside_s",
)


def safety_cell_means(
    trials: pd.DataFrame,
    subjects: Sequence[str],
    levels: Sequence[str],
    within: str = "method",
    subject: str = "participant",
) -> pd.DataFrame:
    """Return the safety measures per subject x level, one row per cell, empty cells kept.

    ``trials`` has one row per trial with ``entered``, ``depth_cm`` and
    ``time_inside_s`` (:func:`analysis.metrics.trial_metrics`); a trial whose
    ``entered`` is NA (no distance) is not counted. Per cell:
    ``n_trials``; ``n_entered``; ``entered_any`` (1 if some trial entered,
    else 0); ``entered_pct`` (100 x n_entered / n_trials); ``depth_cm``, the
    mean depth over the trials that entered (NaN without an entry: not a
    missing value but a depth that does not exist); ``deepest_cm`` (0
    without an entry); ``time_inside_s``, the mean time inside per trial
    (0 for a trial that did not enter); ``total_time_inside_s`` (both NaN
    when a trial of the cell entered for an unknown time, rather than too
    small). A cell without trials has NaN everywhere but ``n_trials`` and
    ``n_entered`` 0.
    """
    known = trials[trials["entered"].notna()]
    entered = known["entered"].astype(bool)
    frame = pd.DataFrame(
        {
            subject: known[subject].astype(str),
            within: known[within].astype(str),
            "entered": entered.astype(float),
            "depth_entry": known["depth_cm"].astype(float).where(entered),
            "depth_cm": known["depth_cm"].astype(float),
            "time_inside_s": known["time_inside_s"].astype(float),
        }
    )
    grouped = frame.groupby([subject, within])
    agg = pd.DataFrame(
        {
            "n_trials": grouped.size(),
            "n_entered": grouped["entered"].sum(),
            "depth_cm": grouped["depth_entry"].mean(),
            "deepest_cm": grouped["depth_cm"].max(),
            "time_inside_s": grouped["time_inside_s"].mean(),
            "total_time_inside_s": grouped["time_inside_s"].sum(),
        }
    )
    # a trial that entered for an unknown time makes its cell's times unknown, not smaller
    unknown_time = frame["time_inside_s"].isna().groupby([frame[subject], frame[within]]).any()
    agg.loc[unknown_time[unknown_time].index, ["time_inside_s", "total_time_inside_s"]] = np.nan
    index = pd.MultiIndex.from_product(
        [[str(s) for s in subjects], [str(v) for v in levels]], names=[subject, within]
    )
    agg = agg.reindex(index)
    agg["n_trials"] = agg["n_trials"].fillna(0).astype(int)
    agg["n_entered"] = agg["n_entered"].fillna(0).astype(int)
    has = agg["n_trials"] > 0
    agg["entered_any"] = (agg["n_entered"] > 0).astype(float).where(has)
    agg["entered_pct"] = (100.0 * agg["n_entered"] / agg["n_trials"].where(has)).astype(float)
    out = agg[list(SAFETY_CELL_COLUMNS)].reset_index()
    out[within] = pd.Categorical(out[within], categories=[str(v) for v in levels], ordered=True)
    return out


@dataclass(frozen=True)
class SafetyStats:
    """The statistics of the safety measures (see :func:`analyse_safety`).

    ``cochran`` and ``friedman`` are one row each (:data:`COCHRAN_COLUMNS`,
    :data:`FRIEDMAN_COLUMNS`) on ``entered_any`` and ``entered_pct``;
    ``metrics`` holds the :class:`MetricStats` of ``depth_cm`` and
    ``time_inside_s`` that were tested. ``notes`` are sentences for the
    reader: why a test was not run, and what the depth's empty cells mean.
    """

    n_entered: int
    cochran: pd.DataFrame
    friedman: pd.DataFrame
    metrics: dict[str, MetricStats]
    notes: tuple[str, ...] = field(default_factory=tuple)


def analyse_safety(
    cells: pd.DataFrame,
    within: str = "method",
    subject: str = "participant",
    *,
    levels: Sequence[str] | None = None,
    missing: MissingPolicy = "mixedlm",
) -> SafetyStats:
    """Return the statistics of the safety measures from :func:`safety_cell_means`.

    - whether a participant entered under a method (``entered_any``):
      Cochran's Q, the test for matched binary outcomes; the share of
      trials that entered (``entered_pct``, per participant): Friedman,
      which uses the proportions rather than only whether there was one
      entry (no ANOVA: proportions of a few trials are far from normal);
    - ``time_inside_s`` (per trial, 0 without entry, so every cell with
      trials has a value): :func:`analyse_metric` (rm-ANOVA, Friedman, Holm);
    - ``depth_cm`` (mean over the entries, so a cell without entries has no
      value): :func:`analyse_metric` with ``missing`` (MixedLM on the cells
      with entries, by default) over the methods with entries, when at
      least two participants entered under two methods or more.

    Without any entry there is nothing to test: no test is run, and
    ``notes`` says so in one sentence instead of a table of NaN. The
    warnings of :func:`analyse_metric` are not emitted; ``notes`` and the
    rows' ``note`` carry them.
    """
    levels = list(levels) if levels is not None else sorted(cells[within].astype(str).unique())
    n_entered = int(cells["n_entered"].sum())
    n_trials = int(cells["n_trials"].sum())
    if n_entered == 0:
        text = (
            f"No analysed trial entered the obstacle (0 of {n_trials}): every method has 0 % "
            "entries, no depth and no time inside, so there is nothing to test."
        )
        cochran_row = pd.DataFrame(
            [{**dict.fromkeys(COCHRAN_COLUMNS, np.nan), "metric": "entered_any",
              "status": "undefined", "note": "no trial entered the obstacle"}],
            columns=list(COCHRAN_COLUMNS),
        )  # fmt: skip
        friedman_row = pd.DataFrame(
            [{**dict.fromkeys(FRIEDMAN_COLUMNS, np.nan), "metric": "entered_pct",
              "status": "undefined", "note": "no trial entered the obstacle"}],
            columns=list(FRIEDMAN_COLUMNS),
        )  # fmt: skip
        return SafetyStats(0, cochran_row, friedman_row, {}, (text,))
    notes: list[str] = []
    tested: dict[str, MetricStats] = {}
    has_depth = cells["depth_cm"].notna()
    # a method without any entry has no depth at all: the depths compare the others
    depth_levels = [v for v in levels if (has_depth & (cells[within].astype(str) == v)).any()]
    depth_cells = cells[cells[within].astype(str).isin(depth_levels)]
    # the methods' depths differ within a participant only where one entered under two
    methods_entered = cells[has_depth].groupby(subject, observed=True)[within].nunique()
    paired = int((methods_entered >= 2).sum())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AnalysisWarning)
        tested["time_inside_s"] = analyse_metric(
            cells, "time_inside_s", within, subject, levels=levels, missing=missing
        )
        if paired >= 2:
            tested["depth_cm"] = analyse_metric(
                depth_cells, "depth_cm", within, subject, levels=depth_levels, missing=missing
            )
    if paired < 2:
        notes.append(
            f"Depth is not tested: {paired} participant(s) entered under two or more methods, "
            "and comparing the methods' depths within participants needs at least two."
        )
    else:
        n_cells = int((depth_cells["n_trials"] > 0).sum())
        n_with = int(depth_cells["depth_cm"].notna().sum())
        without = [v for v in levels if v not in depth_levels]
        if without:
            notes.append(
                f"Depth compares {', '.join(depth_levels)}: {', '.join(without)} had no entry, "
                "so no depth."
            )
        if n_with < n_cells:
            notes.append(
                "Depth is the mean over a participant's entries under a method, so it exists "
                f"in {n_with} of the {n_cells} participant x method cells (the others had no "
                "entry); the repeated-measures ANOVA and the Friedman test need every cell"
                + (
                    ", and the linear mixed model uses the cells with entries."
                    if missing == "mixedlm"
                    else "; no omnibus test is reported (policy: refuse)."
                )
            )
    return SafetyStats(
        n_entered,
        cochran(cells, "entered_any", within, subject),
        friedman(cells, "entered_pct", within, subject),
        tested,
        tuple(notes),
    )

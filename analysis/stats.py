"""Repeated-measures statistics over methods: means, ANOVA, post-hoc, Friedman, mixed model.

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
    term = f"C(cond, Treatment({levels[0]!r}))"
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
    ``levels``. Columns: :data:`POSTHOC_COLUMNS`.
    """
    levels = list(levels) if levels is not None else sorted(data[within].astype(str).unique())
    wide = data.astype({within: str}).pivot(index=subject, columns=within, values=dv)
    wide = wide.reindex(columns=levels)
    long = wide.reset_index().melt(id_vars=subject, var_name=within, value_name=dv)
    with _pingouin_quiet():
        res = pg.pairwise_tests(
            data=long,
            dv=dv,
            within=within,
            subject=subject,
            padjust="holm",
            effsize="hedges",
            nan_policy="pairwise",
        )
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
    cells = missing_cells(data, dv, within, subject)
    if not cells.empty:
        row.update(
            status="refused",
            note="Friedman needs every participant under every method; missing: "
            + describe_missing(cells, within, subject),
        )
    elif no_within_variation(data, dv, within, subject):
        row.update(
            status="undefined",
            n_subjects=int(data[subject].nunique()),
            note="every participant has the same value under every method",
        )
    else:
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

"""Statistics edge cases: empty cells kept, refusals that say why, degenerate data."""

import warnings

import numpy as np
import pandas as pd
import pytest

from analysis.errors import AnalysisWarning, InvalidOptionError, MissingCellsError
from analysis.stats import (
    analyse_metric,
    describe_missing,
    friedman,
    missing_cells,
    participant_means,
    rm_anova,
)

LEVELS = ["DC", "NG", "LB", "OA"]


def _trials(n_subjects: int = 5, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = [
        {"participant": f"P{i:02d}", "method": m, "y": i + j + rng.normal(0, 0.5)}
        for i in range(1, n_subjects + 1)
        for j, m in enumerate(LEVELS)
        for _ in range(3)
    ]
    return pd.DataFrame(rows)


def test_participant_means_keeps_empty_cells_and_subjects_without_data() -> None:
    trials = _trials()
    trials = trials[~((trials["participant"] == "P02") & (trials["method"] == "NG"))]
    means = participant_means(
        trials, "y", levels=LEVELS, subjects=[*sorted(set(trials.participant)), "P09"]
    )
    assert len(means) == 6 * 4
    cell = means[(means["participant"] == "P02") & (means["method"] == "NG")]
    assert cell["n_trials"].item() == 0 and np.isnan(cell["y"].item())
    assert means[means["participant"] == "P09"]["y"].isna().all()
    cells = missing_cells(means, "y")
    assert describe_missing(cells, "method", "participant", LEVELS) == "P02 x NG, P09 (no data)"


def test_rm_anova_refuses_missing_cells_instead_of_dropping() -> None:
    means = participant_means(_trials(), "y", levels=LEVELS)
    means.loc[0, "y"] = np.nan
    with pytest.raises(MissingCellsError, match="P01 x DC"):
        rm_anova(means, "y")
    assert friedman(means, "y").iloc[0]["status"] == "refused"


def test_rm_anova_degrees_of_freedom_follow_the_design() -> None:
    row = rm_anova(participant_means(_trials(16), "y", levels=LEVELS), "y").iloc[0]
    assert (row["df1"], row["df2"]) == (3, 45)  # the paper's design; it printed F(4, 12)


def test_no_variation_is_undefined_not_noise() -> None:
    means = participant_means(_trials(), "y", levels=LEVELS)
    means["y"] = means["participant"].str[1:].astype(float) / 3  # varies by participant only
    with pytest.warns(AnalysisWarning, match="undefined"):
        res = analyse_metric(means, "y", levels=LEVELS)
    assert res.anova.iloc[0]["status"] == "undefined"
    assert np.isnan(res.anova.iloc[0]["F"])
    assert res.friedman.iloc[0]["status"] == "undefined"
    assert set(res.posthoc["note"]) == {"no test: the two methods have identical values"}


def test_missing_policy_is_validated() -> None:
    with pytest.raises(InvalidOptionError, match="'drop'"):
        analyse_metric(participant_means(_trials(), "y"), "y", missing="drop")  # type: ignore[arg-type]


def test_complete_data_raise_no_warning() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = analyse_metric(participant_means(_trials(), "y", levels=LEVELS), "y", levels=LEVELS)
    assert res.anova.iloc[0]["status"] == "ok"
    assert list(zip(res.posthoc["A"], res.posthoc["B"], strict=True))[:3] == [
        ("DC", "NG"),
        ("DC", "LB"),
        ("DC", "OA"),
    ]

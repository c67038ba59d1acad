"""Golden values from R (afex, emmeans, lme4, car) on a fixed synthetic dataset.

The dataset is tests/analysis/golden/rm_duration.csv (16 participants x 4
methods, one mean per cell). The numbers below were printed by
tests/analysis/golden/afex_golden.R (R 4.2, afex 1.2.1, emmeans 1.8.4.1,
lme4 1.1.31, car 3.1.1) and pasted here; R is not needed to run this test.
"""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from analysis.stats import analyse_metric, friedman, mixed_model, pairwise, rm_anova

GOLDEN = Path(__file__).parent / "golden" / "rm_duration.csv"
LEVELS = ["DC", "NG", "LB", "OA"]
TOL = 1e-6


@pytest.fixture(scope="module")
def data() -> pd.DataFrame:
    return pd.read_csv(GOLDEN)


def test_rm_anova_matches_afex(data: pd.DataFrame) -> None:
    row = rm_anova(data, "duration_s").iloc[0]
    # R: aov_ez(id = "participant", dv = "duration_s", data = d, within = "method",
    #           anova_table = list(correction = "none", es = "ges"))
    #    num Df 3, den Df 45, F 13.0350463792188, ges 0.268528526111083,
    #    Pr(>F) 2.94059732088035e-06
    assert row["df1"] == 3
    assert row["df2"] == 45
    assert row["F"] == pytest.approx(13.0350463792188, rel=TOL)
    assert row["ges"] == pytest.approx(0.268528526111083, rel=TOL)
    assert row["p"] == pytest.approx(2.94059732088035e-06, rel=TOL)
    # R: anova(fit, correction = "GG", es = "pes")
    #    num Df 2.04864751395926, den Df 30.7297127093888, pes 0.464955406276093,
    #    Pr(>F) 7.15250494498482e-05
    assert row["df1_gg"] == pytest.approx(2.04864751395926, rel=TOL)
    assert row["df2_gg"] == pytest.approx(30.7297127093888, rel=TOL)
    assert row["np2"] == pytest.approx(0.464955406276093, rel=TOL)
    assert row["p_gg"] == pytest.approx(7.15250494498482e-05, rel=TOL)
    # R: summary(fit)$sphericity.tests: Test statistic 0.510665566861033,
    #    p-value 0.101325621235048; summary(fit)$pval.adjustments: GG eps 0.682882504653085
    assert row["mauchly_W"] == pytest.approx(0.510665566861033, rel=TOL)
    assert row["mauchly_p"] == pytest.approx(0.101325621235048, rel=TOL)
    assert row["eps_gg"] == pytest.approx(0.682882504653085, rel=TOL)
    assert bool(row["sphericity"]) is True


def test_pairwise_holm_matches_emmeans(data: pd.DataFrame) -> None:
    res = pairwise(data, "duration_s", levels=LEVELS)
    # R: ph <- summary(pairs(emmeans(fit, ~method), adjust = "holm"))
    #    (afex's multivariate model: each contrast is a paired t-test, df 15)
    expected = {
        ("DC", "NG"): (3.012500000000001, 4.51218651067314, 0.001652573837578791),
        ("DC", "LB"): (-0.291562499999998, -0.46423181057103, 0.649147823558578585),
        ("DC", "OA"): (-2.284062499999997, -2.47946700043303, 0.076555143086765434),
        ("NG", "LB"): (-3.304062499999999, -4.81293481503416, 0.001140154421019399),
        ("NG", "OA"): (-5.296562499999999, -5.58487321004805, 0.000312604429888718),
        ("LB", "OA"): (-1.992500000000000, -1.72272958449312, 0.210968532683526722),
    }
    assert list(zip(res["A"], res["B"], strict=True)) == list(expected)
    for _, r in res.iterrows():
        diff, t, p_holm = expected[(r["A"], r["B"])]
        assert r["mean_A"] - r["mean_B"] == pytest.approx(diff, rel=TOL)
        assert r["T"] == pytest.approx(t, rel=TOL)
        assert r["p_holm"] == pytest.approx(p_holm, rel=TOL)
        assert r["dof"] == 15
        assert r["n"] == 16


def test_friedman_matches_r(data: pd.DataFrame) -> None:
    row = friedman(data, "duration_s").iloc[0]
    # R: friedman.test(duration_s ~ method | participant, data = d)
    #    Friedman chi-squared 19.275, df 3, p-value 2.39837846374225e-04
    assert row["Q"] == pytest.approx(19.275, rel=TOL)
    assert row["dof"] == 3
    assert row["p"] == pytest.approx(2.39837846374225e-04, rel=TOL)


def test_mixed_model_matches_lmer_on_missing_cell(data: pd.DataFrame) -> None:
    d = data.copy()
    d.loc[(d["participant"] == "P03") & (d["method"] == "NG"), "duration_s"] = np.nan
    row, coefs = mixed_model(d, "duration_s", levels=LEVELS)
    # R: dm <- d[!(d$participant == "P03" & d$method == "NG"), ]
    #    m <- lmer(duration_s ~ method + (1 | participant), data = dm, REML = TRUE)
    #    car::Anova(m): Chisq 36.1245548229759, Df 3, Pr(>Chisq) 7.04778213351208e-08
    #    fixef(m): (Intercept) 15.708750000000048, methodNG -2.956641276918161,
    #              methodLB 0.291562499999978, methodOA 2.284062499999973
    # The REML fits agree (variances 4.713615 and 5.922848 in both, estimates to
    # 1e-6), but the Wald statistic does not to 1e-6: lme4's vcov is
    # (X' V^-1 X)^-1 at the REML variances, statsmodels' is the fixed-effect block
    # of the inverse Hessian of all parameters, which the unbalanced cell couples
    # (Var(NG) 0.7728 against 0.7708). That gives 36.019 against 36.125, 0.3 %.
    r = row.iloc[0]
    assert r["df1"] == 3
    assert r["chi2"] == pytest.approx(36.1245548229759, rel=5e-3)
    assert r["p"] == pytest.approx(7.04778213351208e-08, rel=0.1)
    est = dict(zip(coefs["term"], coefs["estimate"], strict=True))
    assert est["Intercept"] == pytest.approx(15.708750000000048, rel=1e-6)
    assert est["method[T.NG]"] == pytest.approx(-2.956641276918161, rel=1e-6)
    assert est["method[T.LB]"] == pytest.approx(0.291562499999978, rel=1e-6)
    assert est["method[T.OA]"] == pytest.approx(2.284062499999973, rel=1e-6)


def test_analyse_metric_complete_reports_anova_not_mixed(data: pd.DataFrame) -> None:
    res = analyse_metric(data, "duration_s", levels=LEVELS)
    assert list(res.anova["test"]) == ["rm_anova"]
    assert res.mixed_coefficients is None
    assert res.warnings == ()

"""Statistics of the braking sample against published reference values."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sst

from lib import params
from lib import stats as S

# R reference for Shapiro-Wilk: options(digits=16); shapiro.test(x) in R, as quoted by SciPy's
# test suite (scipy/stats/tests/test_morestats.py, TestShapiro; BSD-3-Clause). Numbers only.
R_SW_X = [-0.7746653110021126, -0.4344432067942129, 1.8157053280290931]
R_SW_W = 0.84658770645509
R_SW_P = 0.2313666489882


def test_shapiro_wilk_matches_published_r_value():
    res = S.normality(R_SW_X)
    assert res["shapiro"]["W"] == pytest.approx(R_SW_W, abs=1e-6, rel=1e-6)
    assert res["shapiro"]["p"] == pytest.approx(R_SW_P, abs=1e-6, rel=1e-6)
    assert res["computed"]


def test_tolerance_factor_n30_matches_tables():
    # two-sided normal tolerance factor, 95 % coverage, 95 % confidence, n = 30: 2.549 (tables)
    assert S.tolerance_factor(30, 0.95, 0.95) == pytest.approx(2.549, abs=1e-3)
    with pytest.raises(S.StatsError, match="n >= 2"):
        S.tolerance_factor(1)


def test_exact_tolerance_factor_has_nominal_confidence():
    """The exact factor gives intervals covering >= 95 % of the population in 95 % of samples
    (Monte Carlo with 100 000 samples of n = 10; standard error of the rate 0.0007)."""
    n = 10
    k = S.tolerance_factor(n, 0.95, 0.95, method="exact")
    assert k > S.tolerance_factor(n, 0.95, 0.95, method="howe") > 3.3
    rng = np.random.default_rng(0)
    x = rng.standard_normal((100_000, n))
    m, s = x.mean(axis=1), x.std(axis=1, ddof=1)
    cov = sst.norm.cdf(m + k * s) - sst.norm.cdf(m - k * s)
    assert np.mean(cov >= 0.95) == pytest.approx(0.95, abs=0.003)


def test_describe_intervals_and_seeded_bootstrap():
    x = np.random.default_rng(4).normal(2.89, 0.22, 30)
    d = S.describe(x, n_bootstrap=2000, seed=7)
    m, sd = x.mean(), x.std(ddof=1)
    assert d["n"] == 30 and d["mean"] == pytest.approx(m) and d["sd"] == pytest.approx(sd)
    assert d["central_interval"]["low"] == pytest.approx(m - 1.96 * sd)
    assert d["central_interval"]["high"] == pytest.approx(m + 1.96 * sd)
    assert d["empirical_quantiles"]["q025"] == pytest.approx(np.quantile(x, 0.025))
    t = d["tolerance_interval"]
    assert t["high"] - t["low"] == pytest.approx(2 * t["k"] * sd)
    b = d["bootstrap_ci_mean"]
    assert b["low"] < m < b["high"] and b["high"] - b["low"] < 4 * 1.96 * sd / np.sqrt(30)
    assert S.describe(x, n_bootstrap=2000, seed=7)["bootstrap_ci_mean"] == b
    assert d["normality"]["shapiro"]["W"] == pytest.approx(sst.shapiro(x).statistic)
    assert set(d["normality"]) >= {"anderson_darling", "lilliefors", "verdict"}


def test_normality_verdict_rejects_clearly_non_normal_sample():
    x = np.random.default_rng(1).exponential(1.0, 200)
    res = S.normality(x)
    assert "Shapiro-Wilk" in res["rejected_by"] and res["verdict"].startswith("Not normal")
    assert res["shapiro_verdict"] == "not normal"


@pytest.mark.parametrize("values", [[], [2.9], [2.8, 3.1]])
def test_fewer_than_three_events_do_not_crash(values):
    ev = pd.DataFrame({"mean_decel_ms2": values, "mfdd_decel_ms2": values}, dtype=float)
    summ = S.summarise(ev, {"n_bootstrap": 200})
    for q in ("mean_decel_ms2", "mfdd_decel_ms2"):
        nm = summ["quantities"][q]["normality"]
        assert nm["shapiro"] == "not computed (n < 3)"
        assert "not computed (n < 3)" in nm["verdict"]
    t6 = S.table6(summ)
    assert len(t6) == 7
    assert len(S.summary_frame(summ)) == 2


def test_thresholds_table_shares_and_tests():
    x = np.array([2.5, 2.7, 2.9, 3.0, 3.9, 4.1, 5.0])
    rows = S.thresholds_table(x)
    by = {r["name"]: r for r in rows}
    r29 = by[params.defaults("stats", "thresholds")[0]["name"]]
    assert r29["above"]["count"] == 4 and r29["above"]["share"] == pytest.approx(4 / 7)
    assert r29["t_test"]["p_two_sided"] == pytest.approx(sst.ttest_1samp(x, 2.9).pvalue)
    band = by["perceived-safe band"]
    assert (band["below"]["count"], band["inside"]["count"], band["above"]["count"]) == (4, 2, 1)
    df = S.thresholds_frame(rows, "mean_decel_ms2")
    assert list(df["share above [%]"].round(1)) == [57.1, 28.6, 14.3]


def test_missing_quantity_column_is_a_clear_error():
    with pytest.raises(S.StatsError, match="mfdd_decel_ms2"):
        S.summarise(pd.DataFrame({"mean_decel_ms2": [1.0, 2.0, 3.0]}))

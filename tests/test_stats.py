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


def test_deconvolve_recovers_the_drivers_spread():
    """True spread 0.30, per-event noise 0.20 m/s^2: the observed sd (0.36) is corrected
    back to 0.30 (eq. 1), its CI holds it, the percentiles narrow towards the mean."""
    rng = np.random.default_rng(4)
    n = 400
    true = rng.normal(3.0, 0.30, n)
    noise = rng.uniform(0.1, 0.26, n)
    x = true + rng.normal(0, noise)
    d = S.deconvolve(x, noise, np.full(n, 0.05), n_bootstrap=2000)
    assert d["sd_observed"] == pytest.approx(np.std(x, ddof=1))
    assert d["sd"] == pytest.approx(0.30, abs=0.03)
    assert d["sd_ci"]["low"] < 0.30 < d["sd_ci"]["high"]
    raw = S.percentiles(x)
    assert raw["p15"] < d["percentiles"]["p15"] < d["percentiles"]["p50"] \
        < d["percentiles"]["p85"] < raw["p85"]
    # the calibration's shared error widens the mean's CI, not the spread
    ci = d["mean_ci_with_calibration"]
    assert ci["high"] - ci["low"] == pytest.approx(2 * 1.96 * np.hypot(
        d["sd_observed"] / np.sqrt(n), 0.05), rel=1e-3)
    assert [t["name"] for t in d["thresholds"]] == [t["name"] for t in
                                                     S.defaults("stats", "thresholds")]


def test_the_build_up_part_is_shared_like_the_calibrations():
    """``<q>_sd_build_up`` moves every event alike: it is not taken out of the spread, and
    it widens the mean's CI with the calibration's part in quadrature (eq. 1, 3)."""
    rng = np.random.default_rng(6)
    n = 40
    ev = pd.DataFrame({"mean_decel_ms2": rng.normal(2.9, 0.25, n)})
    ev["mean_decel_ms2_sd_track"], ev["mean_decel_ms2_sd_time"] = 0.05, np.nan
    ev["mean_decel_ms2_sd_calib"] = 0.03
    prm = {"n_bootstrap": 300, "quantities": ["mean_decel_ms2"]}
    base = S.summarise(ev, prm)["quantities"]["mean_decel_ms2"]["corrected"]
    ev["mean_decel_ms2_sd_build_up"] = 0.04
    c = S.summarise(ev, prm)["quantities"]["mean_decel_ms2"]["corrected"]
    assert c["sd"] == pytest.approx(base["sd"])
    assert c["calibration_sd"] == pytest.approx(0.05)
    half = (c["mean_ci_with_calibration"]["high"] - c["mean_ci_with_calibration"]["low"]) / 2
    assert half == pytest.approx(1.96 * np.hypot(c["sd_observed"] / np.sqrt(n), 0.05), rel=1e-3)


def test_deconvolve_noise_larger_than_spread_gives_zero_and_short_samples_say_so():
    x = np.array([3.0, 3.1, 2.9, 3.05, 2.95])
    d = S.deconvolve(x, np.full(5, 0.5), n_bootstrap=500)
    assert d["sd"] == 0.0 and d["percentiles"]["p15"] == pytest.approx(np.mean(x))
    assert S.deconvolve([3.0, 3.1], [0.1, 0.1]).startswith("not computed")


def test_summary_has_corrected_figures_and_verdicts_in_words():
    rng = np.random.default_rng(2)
    n = 30
    ev = pd.DataFrame({"mean_decel_ms2": rng.normal(2.9, 0.25, n),
                       "mfdd_decel_ms2": rng.normal(3.2, 0.3, n)})
    for q in ("mean_decel_ms2", "mfdd_decel_ms2"):
        ev[f"{q}_sd_track"], ev[f"{q}_sd_time"], ev[f"{q}_sd_calib"] = 0.1, np.nan, 0.03
    s = S.summarise(ev, {"n_bootstrap": 500})
    d = s["quantities"]["mean_decel_ms2"]
    assert set(d["percentiles"]) == {"p15", "p50", "p85"}
    assert 0 < d["corrected"]["sd"] < d["sd"]
    lines = S.verdicts(s)
    assert len(lines) == 3 and all("nan" not in x.lower() for x in lines)
    assert "noise-corrected" in lines[0]
    # without budget columns: a clear string, and verdicts from the observed values
    s2 = S.summarise(ev[["mean_decel_ms2", "mfdd_decel_ms2"]], {"n_bootstrap": 500})
    assert s2["quantities"]["mean_decel_ms2"]["corrected"].startswith("not computed")
    assert "observed" in S.verdicts(s2)[0]


def test_headline_states_n_mean_ci_corrected_sd_percentiles_and_verdicts():
    from lib import headline

    rng = np.random.default_rng(9)
    ev = pd.DataFrame({"mean_decel_ms2": rng.normal(2.9, 0.25, 30),
                       "mfdd_decel_ms2": rng.normal(3.2, 0.3, 30)})
    for q in ("mean_decel_ms2", "mfdd_decel_ms2"):
        ev[f"{q}_sd_track"], ev[f"{q}_sd_time"], ev[f"{q}_sd_calib"] = 0.1, 0.01, 0.03
    md = headline.headline_markdown(S.summarise(ev, {"n_bootstrap": 500}))
    for text in ("30 stops", "95 % CI", "after removing the measurement noise",
                 "15th / 50th / 85th", "tolerance interval", "2.9 m/s²", "3.8–4.8 m/s²"):
        assert text in md, text
    assert "nan" not in md.lower()
    md2 = headline.headline_markdown(S.summarise(ev[["mean_decel_ms2", "mfdd_decel_ms2"]],
                                                 {"n_bootstrap": 500}))
    assert "measurement noise not removed" in md2 and "nan" not in md2.lower()
    one = S.summarise(ev.iloc[:1], {"n_bootstrap": 500})
    assert "too few" in headline.headline_markdown(one)

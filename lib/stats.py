"""Descriptive statistics, intervals, normality tests and threshold comparisons of a braking
sample (decelerations as positive numbers, m/s^2).

The reference study reports decelerations as negative accelerations (mean -2.89 m/s^2); this
module works with positive decelerations (``*_decel_ms2`` columns) and reports show the study's
sign where they compare with it.

Intervals
---------
central interval
    ``mean +/- z sd`` with ``z = 1.96`` (the study's "95 % of drivers" statement; it treats the
    sample mean and sd as the population's).
empirical quantiles
    ``numpy.quantile`` (linear interpolation, type 7) at 2.5 % and 97.5 %.
bootstrap CI of the mean
    ``scipy.stats.bootstrap`` (BCa, 9999 resamples, seeded ``numpy.random.Generator``).
normal tolerance interval
    ``mean +/- k sd`` with ``k`` such that the interval covers at least ``coverage`` (95 %) of
    the population with confidence ``confidence`` (95 %); the defensible "covers 95 % of
    drivers" statement for small n. ``method="howe"`` (default) is Howe's (1969)
    approximation ``k = sqrt((n - 1)(1 + 1/n) z_{(1+p)/2}^2 / chi2_{1-gamma, n-1})``, which
    reproduces the usual published tables to the third decimal (n = 30, 95/95: 2.549);
    ``method="exact"`` solves the exact two-sided condition (Odeh 1978) by numerical
    integration and is slightly larger (n = 30: 2.555).

Measurement noise (:func:`deconvolve`)
--------------------------------------
Each event's figure is the driver's true value plus a measurement error whose standard
deviation the events stage states (``<q>_sd_track``, ``<q>_sd_time``: independent per event;
``<q>_sd_calib``, the calibration's, and ``<q>_sd_build_up``, the pooled build-up's
(:func:`lib.phase.robust_parts`): shared by every event of a crossing). The observed
variance is the drivers' spread plus the mean error variance, so the drivers' own is (eq. 1)::

    sd_c^2 = sd_obs^2 - mean_i(sd_track,i^2 + sd_time,i^2)                            (1)

(0 when the noise explains the whole spread), with a percentile bootstrap CI (events
resampled with their error sds). Percentiles, the tolerance interval and the threshold shares
are recomputed on the values shrunk towards the mean by ``sd_c / sd_obs`` (eq. 2), which have
the corrected spread and the sample's shape::

    x_i' = mean + (x_i - mean) sd_c / sd_obs                                           (2)

The shared errors do not widen the spread (they move all events alike) but they move the
mean: the mean's CI with them is ``mean +/- z sqrt(se^2 + mean_i(sd_shared,i)^2)`` with
``sd_shared^2 = sd_calib^2 + sd_build_up^2`` (eq. 3).

Normality
---------
Shapiro-Wilk (``scipy.stats.shapiro``), Anderson-Darling (``statsmodels...normal_ad``, mean and
sd estimated) and Lilliefors (``statsmodels...lilliefors``), at ``alpha`` (0.05). With fewer than
3 values no test is computed and the verdict says so.
"""
from __future__ import annotations

import math
import warnings
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from .params import defaults, section_params

NOT_COMPUTED_N3 = "not computed (n < 3)"

#: The reference study's Table 6 (signed accelerations, m/s^2).
STUDY_TABLE6 = {"n": 30, "mean": -2.89, "sd": 0.22, "central_low": -3.33, "central_high": -2.46,
                "shapiro_W": 0.9561, "shapiro_p": 0.2451}


class StatsError(ValueError):
    """Bad input to the statistics stage."""


def _clean(x: Iterable[float]) -> np.ndarray:
    a = np.asarray(list(x) if not isinstance(x, np.ndarray) else x, dtype=float).ravel()
    return a[np.isfinite(a)]


# --------------------------------------------------------------------------------------------
# tolerance factor
# --------------------------------------------------------------------------------------------

def tolerance_factor(n: int, coverage: float = 0.95, confidence: float = 0.95,
                     method: str = "howe") -> float:
    """Two-sided normal tolerance factor ``k`` (interval ``mean +/- k sd``).

    Parameters
    ----------
    n : int
        Sample size (>= 2).
    coverage : float
        Population proportion ``p`` to cover (0..1).
    confidence : float
        Confidence level ``gamma`` (0..1).
    method : {"howe", "exact"}
        Howe's approximation (matches published tables, e.g. 2.549 for n = 30, 95/95) or the
        exact factor from numerical integration.

    Returns
    -------
    float
    """
    from scipy import integrate, optimize, stats

    if n < 2:
        raise StatsError(f"tolerance factor needs n >= 2, got n = {n}")
    if not (0 < coverage < 1 and 0 < confidence < 1):
        raise StatsError("coverage and confidence must lie strictly between 0 and 1")
    nu = n - 1
    z = stats.norm.ppf((1 + coverage) / 2)
    if method == "howe":
        chi = stats.chi2.ppf(1 - confidence, nu)
        return float(math.sqrt(nu * (1 + 1 / n) * z * z / chi))
    if method != "exact":
        raise StatsError(f"stats.tolerance_method: unknown method {method!r} (howe | exact)")

    def r_of(x: float) -> float:  # half-width (in sigma) covering `coverage` around x
        return optimize.brentq(lambda r: stats.norm.cdf(x + r) - stats.norm.cdf(x - r) - coverage,
                               0.0, x + 20.0)

    sd_mean = 1 / math.sqrt(n)

    def conf(k: float) -> float:
        f = lambda x: stats.chi2.sf(nu * r_of(x) ** 2 / k ** 2, nu) * 2 * stats.norm.pdf(x, 0, sd_mean)
        return integrate.quad(f, 0, 12 * sd_mean, limit=200, epsabs=1e-12)[0]

    k0 = tolerance_factor(n, coverage, confidence, "howe")
    return float(optimize.brentq(lambda k: conf(k) - confidence, 0.5 * k0, 2.0 * k0, xtol=1e-10))


# --------------------------------------------------------------------------------------------
# normality
# --------------------------------------------------------------------------------------------

def normality(x: Sequence[float], alpha: float = 0.05) -> dict:
    """Shapiro-Wilk, Anderson-Darling and Lilliefors tests and a plain-language verdict.

    Returns
    -------
    dict
        ``{"n", "alpha", "shapiro": {"W", "p"}, "anderson_darling": {"A2", "p"},
        "lilliefors": {"D", "p"}, "rejected_by": [...], "verdict": str, "computed": bool}``;
        with n < 3 every test entry is the string ``"not computed (n < 3)"``.
    """
    from scipy import stats as sst
    from statsmodels.stats.diagnostic import lilliefors, normal_ad

    a = _clean(x)
    n = len(a)
    out: dict[str, Any] = {"n": n, "alpha": alpha}
    if n < 3:
        for k in ("shapiro", "anderson_darling", "lilliefors"):
            out[k] = NOT_COMPUTED_N3
        out.update(rejected_by=[], computed=False,
                   verdict=f"Normality {NOT_COMPUTED_N3}: with {n} value(s) no normality test "
                           "is possible; collect more braking events.")
        return out
    if np.ptp(a) == 0:
        for k in ("shapiro", "anderson_darling", "lilliefors"):
            out[k] = "not computed (all values equal)"
        out.update(rejected_by=[], computed=False,
                   verdict="Normality not computed: all values are equal.")
        return out
    sw = sst.shapiro(a)
    out["shapiro"] = {"W": float(sw.statistic), "p": float(sw.pvalue)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        A2, p_ad = normal_ad(a)
        if n >= 4:
            D, p_l = lilliefors(a, dist="norm", pvalmethod="table")
            out["lilliefors"] = {"D": float(D), "p": float(p_l)}
        else:
            out["lilliefors"] = "not computed (n < 4)"
    out["anderson_darling"] = {"A2": float(A2), "p": float(p_ad)}
    names = {"shapiro": "Shapiro-Wilk", "anderson_darling": "Anderson-Darling",
             "lilliefors": "Lilliefors"}
    rej = [names[k] for k in names if isinstance(out[k], dict) and out[k]["p"] < alpha]
    out["rejected_by"] = rej
    out["computed"] = True
    sw_txt = f"Shapiro-Wilk W = {sw.statistic:.4f}, p = {sw.pvalue:.4f}"
    if not rej:
        out["verdict"] = (f"Consistent with a normal distribution: no test rejects normality at "
                          f"alpha = {alpha} ({sw_txt}). A normal model of the sample is "
                          "defensible (absence of evidence, not proof)." +
                          (" With n < 20 the tests have little power." if n < 20 else ""))
    elif len(rej) == len([k for k in names if isinstance(out[k], dict)]):
        out["verdict"] = (f"Not normal: every test rejects normality at alpha = {alpha} "
                          f"({sw_txt}); prefer the empirical quantiles to mean +/- 1.96 sd.")
    else:
        out["verdict"] = (f"Doubtful normality: rejected by {', '.join(rej)} at alpha = {alpha} "
                          f"({sw_txt}); report the empirical quantiles beside the normal-model "
                          "intervals.")
    out["shapiro_verdict"] = "normal" if sw.pvalue >= alpha else "not normal"
    return out


# --------------------------------------------------------------------------------------------
# descriptive statistics and intervals
# --------------------------------------------------------------------------------------------

def describe(x: Sequence[float], z: float = 1.96, coverage: float = 0.95,
             confidence: float = 0.95, tolerance_method: str = "howe",
             n_bootstrap: int = 9999, seed: int = 12345, alpha: float = 0.05) -> dict:
    """All summary statistics of one quantity.

    Parameters
    ----------
    x : sequence of float
        Decelerations, m/s^2 (positive); NaNs are dropped.
    z : float
        Multiplier of the central interval ``mean +/- z sd``.
    coverage, confidence : float
        Of the tolerance interval and the bootstrap CI (``confidence``).
    tolerance_method : {"howe", "exact"}
    n_bootstrap : int
        Bootstrap resamples.
    seed : int
        Seed of the ``numpy.random.Generator`` used by the bootstrap.
    alpha : float
        Significance level of the normality tests.

    Returns
    -------
    dict
        Keys ``n, mean, sd, se, min, median, max, central_interval, empirical_quantiles,
        bootstrap_ci_mean, tolerance_interval, normality``; entries that need more values are
        the string ``"not computed (n < k)"``.
    """
    from scipy import stats as sst

    a = _clean(x)
    n = len(a)
    out: dict[str, Any] = {"n": n}
    if n == 0:
        for k in ("mean", "sd", "se", "min", "median", "max"):
            out[k] = None
        for k in ("central_interval", "empirical_quantiles", "bootstrap_ci_mean",
                  "tolerance_interval"):
            out[k] = "not computed (n = 0)"
        out["normality"] = normality(a, alpha)
        return out
    mean = float(a.mean())
    sd = float(a.std(ddof=1)) if n >= 2 else float("nan")
    out.update(mean=mean, sd=sd if n >= 2 else None,
               se=sd / math.sqrt(n) if n >= 2 else None, min=float(a.min()),
               median=float(np.median(a)), max=float(a.max()))
    if n >= 2:
        out["central_interval"] = {"low": mean - z * sd, "high": mean + z * sd, "z": z}
        q = np.quantile(a, [0.025, 0.975])
        out["empirical_quantiles"] = {"q025": float(q[0]), "q975": float(q[1]),
                                      "method": "linear (type 7)"}
        k = tolerance_factor(n, coverage, confidence, tolerance_method)
        out["tolerance_interval"] = {"low": mean - k * sd, "high": mean + k * sd, "k": k,
                                     "coverage": coverage, "confidence": confidence,
                                     "method": tolerance_method}
        if np.ptp(a) > 0:
            rng = np.random.default_rng(seed)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = sst.bootstrap((a,), np.mean, confidence_level=confidence,
                                    n_resamples=n_bootstrap, method="BCa", rng=rng)
            lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
            if not (np.isfinite(lo) and np.isfinite(hi)):  # BCa degenerate -> percentile
                rng = np.random.default_rng(seed)
                res = sst.bootstrap((a,), np.mean, confidence_level=confidence,
                                    n_resamples=n_bootstrap, method="percentile", rng=rng)
                lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
            out["bootstrap_ci_mean"] = {"low": lo, "high": hi, "confidence": confidence,
                                        "n_resamples": n_bootstrap, "seed": seed,
                                        "method": "BCa"}
        else:
            out["bootstrap_ci_mean"] = {"low": mean, "high": mean, "confidence": confidence,
                                        "n_resamples": 0, "seed": seed,
                                        "method": "degenerate (all values equal)"}
    else:
        for k in ("central_interval", "empirical_quantiles", "bootstrap_ci_mean",
                  "tolerance_interval"):
            out[k] = "not computed (n < 2)"
    out["normality"] = normality(a, alpha)
    return out


# --------------------------------------------------------------------------------------------
# thresholds
# --------------------------------------------------------------------------------------------

def thresholds_table(x: Sequence[float], thresholds: Sequence[Mapping] | None = None,
                     alpha: float = 0.05) -> list[dict]:
    """Compare a sample with expert thresholds (m/s^2, positive decelerations; ``None`` = the
    schema default of ``stats.thresholds``).

    For a single value ``value``: share of drivers above it (with a Wilson 95 % interval),
    a one-sample t test of ``H0: mean = value`` (two-sided p, and one-sided p for
    ``mean < value``) and a Wilcoxon signed-rank test of the median against it.
    For a band ``low``-``high``: share below, inside and above, and t tests against both ends.

    Returns a list of dicts (one per threshold); tests need n >= 2 (t) / n >= 1 non-zero
    difference (Wilcoxon) and are the string ``"not computed (n < 2)"`` otherwise.
    """
    from scipy import stats as sst
    from statsmodels.stats.proportion import proportion_confint

    if thresholds is None:
        thresholds = defaults("stats", "thresholds")

    a = _clean(x)
    n = len(a)
    rows = []

    def ttest(val: float) -> dict | str:
        if n < 2 or np.ptp(a) == 0:
            return "not computed (n < 2)" if n < 2 else "not computed (all values equal)"
        r2 = sst.ttest_1samp(a, val)
        rl = sst.ttest_1samp(a, val, alternative="less")
        return {"t": float(r2.statistic), "p_two_sided": float(r2.pvalue),
                "p_mean_below": float(rl.pvalue), "df": n - 1,
                "mean_below": bool(rl.pvalue < alpha), "differs": bool(r2.pvalue < alpha)}

    def wilcoxon(val: float) -> dict | str:
        d = a - val
        if n < 2 or np.all(d == 0):
            return "not computed (n < 2)"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = sst.wilcoxon(d)
        return {"statistic": float(r.statistic), "p_two_sided": float(r.pvalue)}

    def share(k: int) -> dict:
        if n == 0:
            return {"count": 0, "share": None, "ci95": None}
        lo, hi = proportion_confint(k, n, alpha=0.05, method="wilson")
        return {"count": int(k), "share": k / n, "ci95": [float(lo), float(hi)]}

    for th in thresholds:
        if "value" in th:
            v = float(th["value"])
            rows.append({"name": th["name"], "kind": "value", "value": v, "n": n,
                         "above": share(int(np.sum(a > v))), "t_test": ttest(v),
                         "wilcoxon": wilcoxon(v)})
        else:
            lo, hi = float(th["low"]), float(th["high"])
            rows.append({"name": th["name"], "kind": "band", "low": lo, "high": hi, "n": n,
                         "below": share(int(np.sum(a < lo))),
                         "inside": share(int(np.sum((a >= lo) & (a <= hi)))),
                         "above": share(int(np.sum(a > hi))),
                         "t_test_low": ttest(lo), "t_test_high": ttest(hi)})
    return rows


def thresholds_frame(rows: Sequence[Mapping], quantity: str = ""):
    """Flat, readable DataFrame of :func:`thresholds_table` rows (shares in %, p values)."""
    import pandas as pd

    def pct(s):
        return None if not isinstance(s, Mapping) or s.get("share") is None else 100 * s["share"]

    def p(t, key="p_two_sided"):
        return t.get(key) if isinstance(t, Mapping) else None

    out = []
    for r in rows:
        if r["kind"] == "value":
            out.append({"quantity": quantity, "threshold": r["name"],
                        "m/s^2": f"{r['value']:.2f}", "share above [%]": pct(r["above"]),
                        "share inside [%]": None,
                        "t test p (mean = thr)": p(r["t_test"]),
                        "t test p (mean < thr)": p(r["t_test"], "p_mean_below"),
                        "Wilcoxon p": p(r["wilcoxon"])})
        else:
            out.append({"quantity": quantity, "threshold": r["name"],
                        "m/s^2": f"{r['low']:.2f}-{r['high']:.2f}",
                        "share above [%]": pct(r["above"]), "share inside [%]": pct(r["inside"]),
                        "t test p (mean = thr)": p(r["t_test_low"]),
                        "t test p (mean < thr)": p(r["t_test_low"], "p_mean_below"),
                        "Wilcoxon p": None})
    return pd.DataFrame(out)


# --------------------------------------------------------------------------------------------
# measurement noise
# --------------------------------------------------------------------------------------------

def percentiles(x: Sequence[float], levels: Sequence[float] = (0.15, 0.5, 0.85)) -> dict:
    """Empirical percentiles (linear, type 7) as ``{"p15": ..., "p50": ..., "p85": ...}``
    (None without values)."""
    a = _clean(x)
    return {f"p{round(100 * q)}": (float(np.quantile(a, q)) if len(a) else None)
            for q in levels}


def deconvolve(x: Sequence[float], noise_sd: Sequence[float], shared_sd: Sequence[float] | None = None,
               thresholds: Sequence[Mapping] | None = None, z: float = 1.96,
               coverage: float = 0.95, confidence: float = 0.95,
               tolerance_method: str = "howe", n_bootstrap: int = 9999, seed: int = 12345
               ) -> dict | str:
    """The sample's spread with the measurement noise taken out (module docstring, eq. 1-3).

    Parameters
    ----------
    x : (n,) sequence
        The events' values, m/s^2.
    noise_sd : (n,) sequence
        Each event's independent measurement error sd (track and timing parts combined in
        quadrature), m/s^2.
    shared_sd : (n,) sequence, optional
        Each event's error sd shared by all events (the calibration's and the pooled
        build-up's in quadrature, :func:`_corrected`), m/s^2; ``calibration_sd`` and
        ``mean_ci_with_calibration`` are built from it.
    thresholds : sequence of mapping, optional
        As for :func:`thresholds_table` (default: the schema's).
    z, coverage, confidence, tolerance_method, n_bootstrap, seed
        As for :func:`describe`.

    Returns
    -------
    dict or str
        ``sd`` (sd_c, eq. 1), ``sd_ci {low, high, confidence}``, ``sd_observed``,
        ``noise_sd`` (root mean noise variance), ``noise_share`` (of the observed variance),
        ``percentiles`` (p15/p50/p85 of eq. 2), ``central_interval``, ``tolerance_interval``
        (mean +/- k sd_c), ``mean_ci_with_calibration`` (eq. 3), ``calibration_sd`` and
        ``thresholds`` (shares of eq. 2's values); a ``"not computed (...)"`` string when
        fewer than 3 events have a finite value and noise sd.
    """
    from scipy.stats import norm

    xa = np.asarray(x, float)
    na = np.asarray(noise_sd, float)
    ok = np.isfinite(xa) & np.isfinite(na)
    if ok.sum() < 3:
        return "not computed (n < 3 events with a measurement sd)"
    xa, na = xa[ok], na[ok]
    n = len(xa)
    mean = float(xa.mean())
    var_obs = float(xa.var(ddof=1))
    noise_var = float(np.mean(na ** 2))
    sd_c = float(np.sqrt(max(var_obs - noise_var, 0.0)))
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(int(n_bootstrap), n))
    vb = xa[idx].var(axis=1, ddof=1) - np.mean(na[idx] ** 2, axis=1)
    sdb = np.sqrt(np.maximum(vb, 0.0))
    lo, hi = np.quantile(sdb, [(1 - confidence) / 2, (1 + confidence) / 2])
    sd_obs = float(np.sqrt(var_obs))
    shrink = sd_c / sd_obs if sd_obs > 0 else 0.0
    xs = mean + (xa - mean) * shrink
    k = tolerance_factor(n, coverage, confidence, tolerance_method)
    out: dict[str, Any] = {
        "n": n, "mean": mean, "sd": sd_c, "sd_observed": sd_obs,
        "sd_ci": {"low": float(lo), "high": float(hi), "confidence": confidence,
                  "method": "percentile bootstrap", "n_resamples": int(n_bootstrap),
                  "seed": seed},
        "noise_sd": float(np.sqrt(noise_var)),
        "noise_share": float(noise_var / var_obs) if var_obs > 0 else None,
        "percentiles": percentiles(xs),
        "central_interval": {"low": mean - z * sd_c, "high": mean + z * sd_c, "z": z},
        "tolerance_interval": {"low": mean - k * sd_c, "high": mean + k * sd_c, "k": k,
                               "coverage": coverage, "confidence": confidence,
                               "method": tolerance_method},
        "method": "sd_c^2 = sd_obs^2 - mean(noise_sd^2); values shrunk towards the mean by "
                  "sd_c / sd_obs (lib.stats.deconvolve)",
    }
    if shared_sd is not None:
        sa = np.asarray(shared_sd, float)[ok]
        cal = float(np.nanmean(sa)) if np.isfinite(sa).any() else 0.0
        se = sd_obs / np.sqrt(n)
        zc = float(norm.ppf(0.5 + confidence / 2))
        half = zc * float(np.sqrt(se ** 2 + cal ** 2))
        out["calibration_sd"] = cal
        out["mean_ci_with_calibration"] = {"low": mean - half, "high": mean + half,
                                           "confidence": confidence,
                                           "method": "normal, se and the mean shared "
                                                     "(calibration, build-up) sd in quadrature"}
    th = thresholds if thresholds is not None else defaults("stats", "thresholds")
    out["thresholds"] = [_shares(xs, t) for t in th]
    return out


def _shares(a: np.ndarray, th: Mapping) -> dict:
    """Share of the values above a threshold (or below / inside / above a band)."""
    n = len(a)
    if "value" in th:
        v = float(th["value"])
        return {"name": th["name"], "kind": "value", "value": v,
                "above": float(np.mean(a > v)) if n else None}
    lo, hi = float(th["low"]), float(th["high"])
    return {"name": th["name"], "kind": "band", "low": lo, "high": hi,
            "below": float(np.mean(a < lo)) if n else None,
            "inside": float(np.mean((a >= lo) & (a <= hi))) if n else None,
            "above": float(np.mean(a > hi)) if n else None}


def verdicts(summary: Mapping, quantity: str | None = None) -> list[str]:
    """One sentence per threshold, in words, for the first screen of the report.

    Each says whether the sample's mean lies below, within or above the threshold (from the
    mean's 95 % interval, with the calibration's shared error when the events state it,
    eq. 3) and which share of the drivers brake harder (from the noise-corrected values
    when available, eq. 2; else the observed ones)."""
    q = quantity or next(iter(summary["quantities"]))
    d = summary["quantities"][q]
    if not isinstance(d.get("mean"), (int, float)) or d.get("n", 0) < 2:
        return [f"Too few events ({d.get('n', 0)}) for a verdict."]
    cor = d.get("corrected") if isinstance(d.get("corrected"), Mapping) else None
    ci = (cor or {}).get("mean_ci_with_calibration") or d.get("bootstrap_ci_mean")
    lo, hi = (ci["low"], ci["high"]) if isinstance(ci, Mapping) else (d["mean"], d["mean"])
    shares = {t["name"]: t for t in (cor or {}).get("thresholds", [])}
    raw = {t["name"]: t for t in d.get("thresholds", [])}
    which = "noise-corrected" if cor else "observed"
    out = []
    for name, r in raw.items():
        if r["kind"] == "value":
            v = r["value"]
            pos = ("below" if hi < v else "above" if lo > v else "not distinguishable from")
            sh = shares.get(name, {}).get("above")
            if sh is None and isinstance(r.get("above"), Mapping):
                sh = r["above"].get("share")
            out.append(f"{v:.1f} m/s² ({name}): the mean {d['mean']:.2f} m/s² "
                       f"(95 % CI {lo:.2f}–{hi:.2f}) is {pos} it; "
                       f"{100 * sh:.0f} % of drivers ({which}) braked harder.")
        else:
            a, b = r["low"], r["high"]
            pos = ("below" if hi < a else "above" if lo > b else
                   "inside" if lo >= a and hi <= b else "overlapping")
            sh = shares.get(name, {})
            ins = sh.get("inside")
            if ins is None and isinstance(r.get("inside"), Mapping):
                ins = r["inside"].get("share")
            out.append(f"{a:.1f}–{b:.1f} m/s² ({name}): the mean is {pos} the band; "
                       f"{100 * ins:.0f} % of drivers ({which}) braked within it.")
    return out


# --------------------------------------------------------------------------------------------
# the stage
# --------------------------------------------------------------------------------------------

QUANTITIES = {"mean_decel_ms2": "mean deceleration over the braking phase",
              "mfdd_decel_ms2": "MFDD (UN ECE R13-H, 0.8 v0 -> 0.1 v0)"}


def summarise(events, prm: Mapping | None = None) -> dict:
    """Statistics of every quantity of an events table (``events.csv`` as a DataFrame).

    ``prm`` is the ``stats`` params section (keys ``z, coverage, confidence,
    tolerance_method, n_bootstrap, seed, alpha, thresholds, quantities``; missing keys take
    the schema defaults, and so does an empty ``quantities`` or ``thresholds`` list).
    """
    prm = section_params("stats", prm)
    qs = prm["quantities"] or defaults("stats", "quantities")
    th = prm["thresholds"] or defaults("stats", "thresholds")
    out: dict[str, Any] = {"n_events": int(len(events)), "quantities": {},
                           "sign_convention": "decelerations positive (m/s^2); the reference "
                           "study reports them as negative accelerations"}
    for q in qs:
        if q not in events.columns:
            raise StatsError(f"events.csv: column {q!r} (stats.quantities) not found; available: "
                             f"{[c for c in events.columns if c.endswith('_decel_ms2')]}")
        x = events[q].to_numpy(float)
        d = describe(x, z=prm["z"], coverage=prm["coverage"], confidence=prm["confidence"],
                     tolerance_method=prm["tolerance_method"], n_bootstrap=prm["n_bootstrap"],
                     seed=prm["seed"], alpha=prm["alpha"])
        d["label"] = QUANTITIES.get(q, q)
        d["n_missing"] = int(np.sum(~np.isfinite(x)))
        d["percentiles"] = percentiles(x)
        d["thresholds"] = thresholds_table(x, th, prm["alpha"])
        d["corrected"] = _corrected(events, q, x, th, prm)
        out["quantities"][q] = d
    return out


def _corrected(events, q: str, x: np.ndarray, th, prm: Mapping) -> dict | str:
    """:func:`deconvolve` of one quantity from its events' error columns (``<q>_sd_track``,
    ``<q>_sd_time`` independent; ``<q>_sd_calib`` and ``<q>_sd_build_up`` shared, in
    quadrature)."""
    cols = [f"{q}_sd_track", f"{q}_sd_time"]
    if f"{q}_sd_track" not in events.columns:
        return "not computed (events.csv has no error budget columns)"
    parts = np.column_stack([events[c].to_numpy(float) if c in events.columns
                             else np.full(len(events), np.nan) for c in cols])
    noise = np.sqrt(np.nansum(parts ** 2, axis=1))
    noise[~np.isfinite(parts[:, 0])] = np.nan
    sh = [events[f"{q}_sd_{p}"].to_numpy(float) for p in ("calib", "build_up")
          if f"{q}_sd_{p}" in events.columns]
    shared = None
    if sh:      # the shared parts in quadrature; NaN only where every one is
        sh = np.column_stack(sh)
        shared = np.sqrt(np.nansum(sh ** 2, axis=1))
        shared[~np.isfinite(sh).any(axis=1)] = np.nan
    return deconvolve(x, noise, shared, th, z=prm["z"], coverage=prm["coverage"],
                      confidence=prm["confidence"], tolerance_method=prm["tolerance_method"],
                      n_bootstrap=prm["n_bootstrap"], seed=prm["seed"])


def table6(summary: Mapping, quantity: str = "mean_decel_ms2"):
    """The study's Table 6 layout: study values (signed) beside ours (shown with the study's
    sign, i.e. as negative accelerations)."""
    import pandas as pd

    d = summary["quantities"][quantity]

    def neg(v):
        return None if v is None or isinstance(v, str) else -float(v)

    ci = d.get("central_interval")
    nm = d.get("normality", {})
    sw = nm.get("shapiro") if isinstance(nm, Mapping) else None
    rows = [
        ("number of stops n", STUDY_TABLE6["n"], d["n"]),
        ("mean acceleration [m/s^2]", STUDY_TABLE6["mean"], neg(d.get("mean"))),
        ("standard deviation [m/s^2]", STUDY_TABLE6["sd"], d.get("sd")),
        ("95 % interval low (mean - 1.96 sd) [m/s^2]", STUDY_TABLE6["central_low"],
         neg(ci["high"]) if isinstance(ci, Mapping) else ci),
        ("95 % interval high (mean + 1.96 sd) [m/s^2]", STUDY_TABLE6["central_high"],
         neg(ci["low"]) if isinstance(ci, Mapping) else ci),
        ("Shapiro-Wilk W", STUDY_TABLE6["shapiro_W"], sw["W"] if isinstance(sw, Mapping) else sw),
        ("Shapiro-Wilk p", STUDY_TABLE6["shapiro_p"], sw["p"] if isinstance(sw, Mapping) else sw),
    ]
    return pd.DataFrame(rows, columns=["quantity", "study", "this crossing"])


def summary_frame(summary: Mapping):
    """Compact table (one row per quantity) for printing: n, mean, sd, intervals, SW p."""
    import pandas as pd

    def fmt_iv(iv):
        return f"{iv['low']:.2f} .. {iv['high']:.2f}" if isinstance(iv, Mapping) else str(iv)

    rows = []
    for q, d in summary["quantities"].items():
        nm = d["normality"]
        sw = nm.get("shapiro")
        eq = d.get("empirical_quantiles")
        rows.append({
            "quantity": q, "n": d["n"],
            "mean": None if d.get("mean") is None else round(d["mean"], 3),
            "sd": None if d.get("sd") is None else round(d["sd"], 3),
            "mean±1.96sd": fmt_iv(d.get("central_interval")),
            "2.5–97.5 %": (f"{eq['q025']:.2f} .. {eq['q975']:.2f}" if isinstance(eq, Mapping)
                           else str(eq)),
            "bootstrap CI mean": fmt_iv(d.get("bootstrap_ci_mean")),
            "95/95 tolerance": fmt_iv(d.get("tolerance_interval")),
            "Shapiro-Wilk": (f"W={sw['W']:.4f} p={sw['p']:.4f}" if isinstance(sw, Mapping)
                             else str(sw)),
        })
    return pd.DataFrame(rows)


def corrected_frame(summary: Mapping, quantity: str | None = None):
    """Observed beside noise-corrected figures of one quantity (:func:`deconvolve`): sd,
    percentiles, central and tolerance intervals, the mean's CI and the threshold shares,
    as text (m/s^2, shares in %); one column ``observed``, one ``noise-corrected``."""
    import pandas as pd

    from .report import number as f

    q = quantity or next(iter(summary["quantities"]))
    d = summary["quantities"][q]
    c = d.get("corrected") if isinstance(d.get("corrected"), Mapping) else {}

    def iv(x):
        return f"{f(x['low'])} – {f(x['high'])}" if isinstance(x, Mapping) else "–"

    def pct(x):
        return "–" if x is None else f"{100 * x:.0f} %"

    po, pc = d.get("percentiles") or {}, c.get("percentiles") or {}
    rows = [("sd [m/s²]", f(d.get("sd")), f(c.get("sd"))),
            ("sd 95 % CI [m/s²]", "–", iv(c.get("sd_ci"))),
            ("measurement noise sd [m/s²]", "–", f(c.get("noise_sd"))),
            ("15th / 50th / 85th percentile [m/s²]",
             " / ".join(f(po.get(k)) for k in ("p15", "p50", "p85")),
             " / ".join(f(pc.get(k)) for k in ("p15", "p50", "p85")) if pc else "–"),
            ("mean ± z sd [m/s²]", iv(d.get("central_interval")), iv(c.get("central_interval"))),
            ("95/95 tolerance interval [m/s²]", iv(d.get("tolerance_interval")),
             iv(c.get("tolerance_interval"))),
            ("mean 95 % CI [m/s²]", iv(d.get("bootstrap_ci_mean")) + " (bootstrap)",
             iv(c.get("mean_ci_with_calibration")) + " (with calibration and build-up errors)"
             if c.get("mean_ci_with_calibration") else "–")]
    cs = {t["name"]: t for t in c.get("thresholds", [])}
    for t in d.get("thresholds", []):
        tc = cs.get(t["name"], {})
        if t["kind"] == "value":
            obs = t["above"]["share"] if isinstance(t.get("above"), Mapping) else None
            rows.append((f"share above {t['value']:.1f} m/s²", pct(obs), pct(tc.get("above"))))
        else:
            obs = t["inside"]["share"] if isinstance(t.get("inside"), Mapping) else None
            rows.append((f"share within {t['low']:.1f}–{t['high']:.1f} m/s²", pct(obs),
                         pct(tc.get("inside"))))
    return pd.DataFrame(rows, columns=["figure", "observed", "noise-corrected"])


# --------------------------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------------------------

def plot_histogram_normal(x: Sequence[float], ax=None, label: str = "deceleration [m/s²]",
                          thresholds: Sequence[Mapping] | None = None):
    """Histogram (density) with the fitted normal N(mean, sd) and the threshold lines
    (``None`` = the schema default of ``stats.thresholds``)."""
    import matplotlib.pyplot as plt
    from scipy import stats as sst

    if thresholds is None:
        thresholds = defaults("stats", "thresholds")

    a = _clean(x)
    if ax is None:
        _, ax = plt.subplots(figsize=(6, 3.5))
    if len(a):
        ax.hist(a, bins=max(5, int(np.sqrt(len(a))) + 2), density=True, color="C0", alpha=0.6,
                edgecolor="white", label=f"events (n = {len(a)})")
    if len(a) >= 2 and np.ptp(a) > 0:
        m, s = a.mean(), a.std(ddof=1)
        xx = np.linspace(min(a.min(), m - 4 * s), max(a.max(), m + 4 * s), 300)
        ax.plot(xx, sst.norm.pdf(xx, m, s), color="C1", label=f"N({m:.2f}, {s:.2f})")
    for th in thresholds:
        if "value" in th:
            ax.axvline(th["value"], color="0.3", ls="--", lw=0.8)
            ax.text(th["value"], ax.get_ylim()[1] * 0.95, f" {th['value']}", fontsize=7)
        else:
            ax.axvspan(th["low"], th["high"], color="C2", alpha=0.15, label=th["name"])
    ax.set_xlabel(label)
    ax.set_ylabel("density")
    ax.legend(fontsize=7)
    return ax


def plot_qq(x: Sequence[float], ax=None):
    """Normal Q-Q plot (statsmodels ``qqplot``, standardised, 45-degree line)."""
    import matplotlib.pyplot as plt
    import statsmodels.api as sm

    a = _clean(x)
    if ax is None:
        _, ax = plt.subplots(figsize=(3.5, 3.5))
    if len(a) >= 3 and np.ptp(a) > 0:
        sm.qqplot(a, line="45", fit=True, ax=ax, markersize=4)
        ax.set_title("normal Q-Q plot", fontsize=9)
    else:
        ax.text(0.5, 0.5, NOT_COMPUTED_N3, ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
    return ax

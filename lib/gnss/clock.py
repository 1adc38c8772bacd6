"""Clock alignment of a video track and a GNSS log: the offset ``L`` with ``t_gnss = t_video +
L``, coarse (speed cross-correlation or position RMS) then refined by least squares on
positions, robust to outliers, with an uncertainty."""
from __future__ import annotations

import math

import numpy as np
import pandas as pd

from .errors import GnssError
from .offsets import _pos_rms_scan, _speed_xcorr, _track_arrays
from .track import GnssTrack


def estimate_clock_offset(track: pd.DataFrame, gtrack: GnssTrack, *, initial_s: float = 0.0,
                          search_s: float = 5.0, coarse_step_s: float = 0.02,
                          refine_window_s: float = 1.0, min_overlap_s: float = 2.0,
                          min_speed_std_ms: float = 0.3, skip_first_s: float = 0.0,
                          robust: bool = True, fit_bias: bool = True) -> dict:
    """Clock offset ``L`` such that ``t_gnss = t_video + L``, with an uncertainty.

    1. Coarse: normalised cross-correlation of the speed profiles over
       ``initial_s +- search_s`` (step ``coarse_step_s``); when the video speed varies less than
       ``min_speed_std_ms`` (constant speed: the correlation is flat) the coarse value is the
       minimum of the position RMS instead.
    2. Refine: least squares on positions, ``min_L sum |p_video(t_i) - p_gnss(t_i + L) - b|^2``
       over ``coarse +- refine_window_s`` (bounded scalar minimisation). With ``fit_bias``
       (and a speed profile that varies, i.e. the coarse step was the speed correlation) the
       constant 2-D position bias ``b`` of the video (calibration, reference point: a few
       decimetres) is a free nuisance parameter (for each ``L`` its least-squares value, the
       mean residual); otherwise ``b = 0``. Without it an along-track bias ``b`` moves the
       clock by ``b / v`` (0.2 m at 12.5 m/s = 16 ms); with it the clock rests on the changes
       of velocity only, and the uncertainty says so.
       With ``robust``, samples whose distance exceeds ``max(3 * 1.4826 * MAD, 0.1 m)`` at the
       current estimate are left out and the minimisation repeated (twice): a track's entry
       into the image (truncated boxes) or a detector losing a slowing car must not pull the
       clock. ``skip_first_s`` drops the track's first seconds altogether (the comparison's
       rule: 1 s after first detection).
    3. Uncertainty: Gauss-Newton ``sigma_L^2 = s^2 / sum |v_gnss|^2`` (with the bias free:
       ``sum |v_gnss - mean v_gnss|^2``) with ``s^2`` the residual variance per coordinate,
       inflated by ``sqrt(N / N_eff)`` for residual autocorrelation
       (``N_eff = N (1 - rho1) / (1 + rho1)``, ``rho1`` lag-1 autocorrelation of the residuals).

    Parameters
    ----------
    track : DataFrame
        One video track: ``t`` (s, video time), ``x, y`` (m), ``v`` (m/s).
    gtrack : GnssTrack

    Returns
    -------
    dict
        ``offset_s, sigma_s, sigma_formal_s, coarse_s, coarse_method, xcorr_peak,
        position_rms_m`` (after the bias), ``bias_fitted, bias_x_m, bias_y_m, n, overlap_s``.
    """
    t, x, y, v = _track_arrays(track)
    if skip_first_s > 0 and len(t):
        keep = t >= t[0] + skip_first_s
        t, x, y, v = t[keep], x[keep], y[keep], v[keep]
    lags = np.arange(initial_s - search_s, initial_s + search_s + 1e-9, coarse_step_s)
    coarse, method, peak, scan = _coarse_offset(t, x, y, v, gtrack, lags, initial_s, search_s,
                                                min_overlap_s, min_speed_std_ms)
    fit = _PositionFit(t, x, y, gtrack, bool(fit_bias) and method == "speed_xcorr",
                       min_overlap_s)
    L, fine, vals = fit.refine(coarse, refine_window_s)
    n_out = 0
    if robust:
        L = fit.drop_outliers(L, refine_window_s)
        n_out = int((np.isfinite(x) & ~fit.use).sum())
    rx, ry, bias, m, g = fit.resid(L, fit.use)
    n = int(m.sum())
    sig_formal, n_eff = _offset_sigma(rx, ry, g, m, fit.with_bias)
    return {"offset_s": L, "sigma_s": sig_formal * math.sqrt(n / n_eff),
            "sigma_formal_s": sig_formal, "coarse_s": coarse, "coarse_method": method,
            "xcorr_peak": peak, "position_rms_m": math.sqrt(float(np.mean(rx ** 2 + ry ** 2))),
            "bias_fitted": fit.with_bias, "bias_x_m": bias[0], "bias_y_m": bias[1],
            "n": n, "n_eff": n_eff, "n_outliers": n_out,
            "overlap_s": float(t[m][-1] - t[m][0]) if n else 0.0,
            "_scan": pd.DataFrame({"lag_s": lags, "score": scan}),
            "_fine": pd.DataFrame({"lag_s": fine, "position_mse_m2": vals})}


def _coarse_offset(t, x, y, v, gtrack: GnssTrack, lags: np.ndarray, initial_s: float,
                   search_s: float, min_overlap_s: float, min_speed_std_ms: float
                   ) -> tuple[float, str, float | None, np.ndarray]:
    """Coarse clock offset (s) on the grid ``lags``: the peak of the speed cross-correlation,
    or, when the video speed varies by less than ``min_speed_std_ms`` (m/s, standard
    deviation), the minimum of the position RMS.

    Returns
    -------
    coarse, method, peak, scan
        The offset (s), ``speed_xcorr`` or ``position_rms``, the correlation peak (None for
        ``position_rms``) and the score per lag.

    Raises
    ------
    GnssError
        No offset in ``initial_s +- search_s`` with ``min_overlap_s`` of overlap.
    """
    vv = v[np.isfinite(v)]
    method, peak = "speed_xcorr", None
    if len(vv) > 5 and float(np.std(vv)) >= min_speed_std_ms:
        xc = _speed_xcorr(t, v, gtrack, lags, min_overlap_s)
        if np.all(np.isnan(xc)):
            raise GnssError(f"clock offset: the track and the GNSS log overlap less than "
                            f"{min_overlap_s} s for every offset in {initial_s} +- {search_s} s "
                            "(params gnss.clock.initial_s / search_s)")
        i = int(np.nanargmax(xc))
        coarse, peak = float(lags[i]), float(xc[i])
        scan = xc
    else:
        method = "position_rms"
        rms, _ = _pos_rms_scan(t, x, y, gtrack, lags, min_overlap_s)
        if not np.isfinite(rms).any():
            raise GnssError(f"clock offset: no overlap of at least {min_overlap_s} s in "
                            f"{initial_s} +- {search_s} s (params gnss.clock)")
        coarse = float(lags[int(np.argmin(rms))])
        scan = rms
    return coarse, method, peak, scan


class _PositionFit:
    """Least-squares clock offset of one video track on the GNSS positions.

    The residuals are ``p_video(t_i) - p_gnss(t_i + L) - b``, with the constant 2-D bias ``b``
    (m) at its least-squares value (the mean residual) when ``with_bias``, else 0. ``use``
    marks the samples that count: finite positions, less the outliers left out by
    :meth:`drop_outliers`.

    Parameters
    ----------
    t, x, y : ndarray
        Video track: times (s, video time base) and positions (m).
    gtrack : GnssTrack
    with_bias : bool
        Fit the position bias.
    min_overlap_s : float
        Shortest overlap (s) for a lag to count.
    """

    def __init__(self, t, x, y, gtrack: GnssTrack, with_bias: bool, min_overlap_s: float):
        self.t, self.x, self.y, self.gtrack = t, x, y, gtrack
        self.with_bias = with_bias
        self.min_overlap_s = min_overlap_s
        self.use = np.isfinite(x) & np.isfinite(y)

    def resid(self, L, mask):
        """Residuals (video - GNSS - bias) at the samples of ``mask`` and the bias."""
        t, x, y = self.t, self.x, self.y
        g = self.gtrack.evaluate(t + L)
        m = g["valid"].to_numpy() & mask
        rx = x[m] - g["x"].to_numpy()[m]
        ry = y[m] - g["y"].to_numpy()[m]
        b = (float(rx.mean()), float(ry.mean())) if self.with_bias and m.any() else (0.0, 0.0)
        return rx - b[0], ry - b[1], b, m, g

    def sse(self, L) -> float:
        """Mean squared residual (m^2) at offset ``L`` over the used samples (1e12 when fewer
        than 3 samples or less than ``min_overlap_s`` overlap)."""
        t = self.t
        rx, ry, _, m, _ = self.resid(L, self.use)
        if m.sum() < 3 or t[m][-1] - t[m][0] < self.min_overlap_s:
            return 1e12
        return float(np.mean(rx ** 2 + ry ** 2))

    def refine(self, center, half):
        """Offset minimising :meth:`sse` in ``center +- half`` (s): a 0.01 s grid, then a
        bounded scalar minimisation around its best point (guards against local minima).
        Returns ``(L, grid, sse per grid point)``."""
        from scipy.optimize import minimize_scalar

        fine = np.arange(center - half, center + half + 1e-9, 0.01)
        vals = np.array([self.sse(L) for L in fine])
        j = int(np.argmin(vals))
        lo, hi = fine[max(j - 2, 0)], fine[min(j + 2, len(fine) - 1)]
        res = minimize_scalar(self.sse, bounds=(lo, hi), method="bounded",
                              options={"xatol": 1e-5})
        return float(res.x), fine, vals

    def drop_outliers(self, L, refine_window_s: float) -> float:
        """Leave out samples farther than ``max(3 * 1.4826 * MAD, 0.1 m)`` above the median
        distance at ``L`` and refine again (twice at most); returns the offset (s)."""
        x, y = self.x, self.y
        for _ in range(2):
            _, _, b, _, g = self.resid(L, self.use)
            d = np.hypot(x - g["x"].to_numpy() - b[0], y - g["y"].to_numpy() - b[1])
            ok = np.isfinite(d) & np.isfinite(x)
            if ok.sum() < 10:
                break
            med = float(np.median(d[ok]))
            cut = max(med + 3 * 1.4826 * float(np.median(np.abs(d[ok] - med))), 0.1)
            new_use = np.isfinite(x) & np.isfinite(y) & ~(ok & (d > cut))
            if new_use.sum() < 10 or np.array_equal(new_use, self.use):
                break
            self.use = new_use
            L, _, _ = self.refine(L, min(refine_window_s, 0.3))
        return L


def _lag1_autocorrelation(r: np.ndarray) -> float:
    """Lag-1 autocorrelation of a residual series (0 for a constant one)."""
    r = r - r.mean()
    d = float(np.sum(r * r))
    return float(np.sum(r[1:] * r[:-1]) / d) if d > 0 else 0.0


def _offset_sigma(rx: np.ndarray, ry: np.ndarray, g: pd.DataFrame, m: np.ndarray,
                  with_bias: bool) -> tuple[float, float]:
    """Gauss-Newton standard deviation of the clock offset and the effective sample count.

    ``sigma_formal^2 = s^2 / sum |v_gnss|^2`` (with the bias free: ``sum |v_gnss - mean
    v_gnss|^2``), ``s^2`` the residual variance per coordinate (m^2); ``N_eff = N (1 - rho1) /
    (1 + rho1)`` with ``rho1`` the mean lag-1 autocorrelation of the residuals, clipped to
    [0, 0.99].

    Parameters
    ----------
    rx, ry : ndarray
        Residuals at the used samples, m.
    g : DataFrame
        :meth:`GnssTrack.evaluate` at the shifted video times (``vx, vy`` m/s).
    m : ndarray of bool
        The used samples.
    with_bias : bool
        Whether the position bias was fitted (two parameters more).

    Returns
    -------
    sigma_formal_s, n_eff
    """
    n = int(m.sum())
    s2 = float(np.sum(rx ** 2 + ry ** 2)) / max(2 * n - 1 - (2 if with_bias else 0), 1)
    gvx, gvy = g["vx"].to_numpy()[m], g["vy"].to_numpy()[m]
    if with_bias and n:
        gvx, gvy = gvx - gvx.mean(), gvy - gvy.mean()
    jj = float(np.sum(gvx ** 2 + gvy ** 2))
    sig_formal = math.sqrt(s2 / jj) if jj > 0 else float("inf")
    rho = max(0.0, min(0.99, 0.5 * (_lag1_autocorrelation(rx) + _lag1_autocorrelation(ry))))
    n_eff = max(n * (1 - rho) / (1 + rho), 1.0)
    return sig_formal, n_eff

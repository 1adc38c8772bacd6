"""The smoothed GNSS trajectory of the test vehicle's reference point: lever arm and heading,
smoothing per gap-free segment with the project's smoothers, and :class:`GnssTrack`, which
evaluates position, speed, tangential acceleration and travelled distance at any time."""
from __future__ import annotations

from typing import Any, Callable, Mapping, Sequence

import numpy as np
import pandas as pd

from ..params import defaults, section_params
from .errors import GnssError


def lever_offset(heading, along_m: float, across_m: float) -> tuple[np.ndarray, np.ndarray]:
    """World offset (dx, dy) of the antenna from the reference point for headings (rad)."""
    c, s = np.cos(heading), np.sin(heading)
    return along_m * c - across_m * s, along_m * s + across_m * c


def antenna_to_reference(x, y, heading, along_m: float = 0.0, across_m: float = 0.0):
    """Reference-point positions from antenna positions (m) and heading (rad)."""
    dx, dy = lever_offset(heading, along_m, across_m)
    return np.asarray(x) - dx, np.asarray(y) - dy


def reference_to_antenna(x, y, heading, along_m: float = 0.0, across_m: float = 0.0):
    """Antenna positions from reference-point positions (inverse of :func:`antenna_to_reference`)."""
    dx, dy = lever_offset(heading, along_m, across_m)
    return np.asarray(x) + dx, np.asarray(y) + dy


def heading_from_velocity(vx, vy, min_speed_ms: float = 0.5) -> np.ndarray:
    """atan2 heading (rad) of a velocity series; below ``min_speed_ms`` the last (or next)
    valid heading is held (a stopped car keeps its heading)."""
    vx, vy = np.asarray(vx, float), np.asarray(vy, float)
    hd = np.arctan2(vy, vx)
    ok = np.hypot(vx, vy) >= min_speed_ms
    if not ok.any():
        return np.zeros_like(hd)
    idx = np.where(ok, np.arange(len(hd)), -1)
    idx = np.maximum.accumulate(idx)
    first = int(np.argmax(ok))
    idx[idx < 0] = first
    return hd[idx]


def smoothing_from_params(sec: Mapping[str, Any] | None) -> dict:
    """params ``gnss.smoothing`` (``{method, <method>: {...}}``) -> ``{"method", **params}``
    with the method's parameters filled from the schema defaults of
    ``gnss.smoothing.<method>``; an already flat dict (``method`` and parameters) gives its
    parameters over those defaults; ``None`` or ``{}`` gives the defaults."""
    sec = dict(sec or {})
    flat = {k: v for k, v in sec.items() if k != "method" and not isinstance(v, Mapping)}
    sm = section_params("gnss", {"smoothing": {k: v for k, v in sec.items() if k not in flat}})
    method = sm["smoothing"]["method"]
    return {"method": method, **(sm["smoothing"].get(method) or {}), **flat}


SmoothFn = Callable[[np.ndarray, int], tuple[np.ndarray, np.ndarray]]


def fit_smoother(t, x, y, method: str = "spline", **kw) -> SmoothFn:
    """Fit a smoother to one gap-free segment; return ``f(t, deriv) -> (x, y)``.

    Parameters
    ----------
    t : (N,) s, strictly increasing (irregular sampling allowed)
    x, y : (N,) m
    method : str
        One of :data:`lib.smoothing.METHODS` (``savgol``, ``spline``, ``butterworth``, ``rts``;
        parameters and units as documented there, e.g. ``spline`` ``lam`` in s^4,
        ``butterworth`` ``cutoff_hz``), applied on the fix times; off-grid values come from a
        cubic Hermite interpolation of (position, velocity) and (velocity, acceleration).
        ``spline_analytic``: ``scipy.interpolate.make_smoothing_spline`` with ``lam_s3``
        (unweighted penalty, s^3), evaluated analytically (no lib.smoothing dependency).
    """
    t = np.asarray(t, float)
    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(t) < 5:
        raise GnssError(f"smoothing: a segment needs at least 5 fixes, got {len(t)}")
    if method in defaults("gnss", "smoothing"):
        kw = {**defaults("gnss", "smoothing", method), **kw}
    if method == "spline_analytic":
        from scipy.interpolate import make_smoothing_spline
        lam = kw["lam_s3"]
        sx = make_smoothing_spline(t, x, lam=lam)
        sy = make_smoothing_spline(t, y, lam=lam)
        ders = {0: (sx, sy)}

        def f(tt, deriv=0):
            if deriv not in ders:
                ders[deriv] = (sx.derivative(deriv), sy.derivative(deriv))
            a, b = ders[deriv]
            return a(tt), b(tt)
        return f
    from scipy.interpolate import CubicHermiteSpline
    from .. import smoothing as S
    if method not in S.METHODS:
        raise GnssError(f"params gnss.smoothing.method: unknown smoother {method!r} (expected "
                        f"one of {', '.join(S.METHODS)} or spline_analytic)")
    try:
        xs, v, a = S.smooth(t, np.column_stack([x, y]), method, track="GNSS", **kw)
    except S.SmoothingError as exc:
        raise GnssError(f"params gnss.smoothing: {exc}") from exc
    hp = CubicHermiteSpline(t, xs, v, axis=0)
    hv = CubicHermiteSpline(t, v, a, axis=0)

    def f(tt, deriv=0):
        tt = np.asarray(tt, float)
        if deriv == 0:
            r = hp(tt)
        elif deriv == 1:
            r = hv(tt)
        else:
            r = np.column_stack([np.interp(tt, t, a[:, 0]), np.interp(tt, t, a[:, 1])])
        return r[..., 0], r[..., 1]
    return f


def segments(t, alpha: float = 5.0, min_gap_s: float = 0.5) -> np.ndarray:
    """Segment index per sample: a new segment where dt > max(alpha * median(dt), min_gap_s)."""
    t = np.asarray(t, float)
    if len(t) < 2:
        return np.zeros(len(t), int)
    dt = np.diff(t)
    thr = max(alpha * float(np.median(dt)), min_gap_s)
    return np.concatenate([[0], np.cumsum(dt > thr)])


class GnssTrack:
    """Smoothed GNSS trajectory of the vehicle's reference point, evaluable at any time.

    Parameters
    ----------
    t : (N,) s
        GNSS times (``t_utc - t_ref``).
    x, y : (N,) m
        Antenna positions in the local world frame.
    lever_arm : (along_m, across_m)
        Antenna position relative to the reference point (see the module docstring).
    smoothing : dict
        ``{"method": ..., **params}`` for :func:`fit_smoother`.
    gap_alpha : float
        Segment split factor on the median interval (never smooth across a gap).
    """

    def __init__(self, t, x, y, lever_arm: Sequence[float] = (0.0, 0.0),
                 smoothing: Mapping[str, Any] | None = None, gap_alpha: float = 5.0,
                 min_speed_ms: float = 0.5):
        sm = smoothing_from_params(smoothing)
        method = sm.pop("method")
        self.smoothing = {"method": method, **sm}
        t = np.asarray(t, float)
        x, y = np.asarray(x, float), np.asarray(y, float)
        self.t_raw, self.x_ant, self.y_ant = t, x, y
        self.lever_arm = (float(lever_arm[0]), float(lever_arm[1]))
        seg = segments(t, gap_alpha)
        self.bounds: list[tuple[float, float]] = []
        self.fns: list[SmoothFn] = []
        xr, yr = x.copy(), y.copy()
        for k in np.unique(seg):
            m = seg == k
            if m.sum() < 5:
                continue
            f = fit_smoother(t[m], x[m], y[m], method, **sm)
            if any(self.lever_arm):
                vx, vy = f(t[m], 1)
                hd = heading_from_velocity(vx, vy, min_speed_ms)
                xr[m], yr[m] = antenna_to_reference(x[m], y[m], hd, *self.lever_arm)
                f = fit_smoother(t[m], xr[m], yr[m], method, **sm)
            self.bounds.append((float(t[m][0]), float(t[m][-1])))
            self.fns.append(f)
        if not self.fns:
            raise GnssError("GNSS track: no segment with at least 5 fixes")
        self.x_ref_raw, self.y_ref_raw = xr, yr
        self.min_speed_ms = min_speed_ms
        # distance along the path: cumulative integral of speed on a fine grid per segment
        self._s_grid = []
        s0 = 0.0
        for (a, b), f in zip(self.bounds, self.fns):
            tg = np.linspace(a, b, max(int((b - a) / 0.01) + 1, 2))
            vx, vy = f(tg, 1)
            sp = np.hypot(vx, vy)
            s = s0 + np.concatenate([[0], np.cumsum(0.5 * (sp[1:] + sp[:-1]) * np.diff(tg))])
            self._s_grid.append((tg, s))
            s0 = s[-1]

    @property
    def t_start(self) -> float:
        """Start of the GNSS coverage, s."""
        return self.bounds[0][0]

    @property
    def t_end(self) -> float:
        """End of the GNSS coverage, s."""
        return self.bounds[-1][1]

    def evaluate(self, t) -> pd.DataFrame:
        """Reference-point kinematics at times ``t`` (s, GNSS time base).

        Returns a DataFrame with ``t, x, y, vx, vy, ax, ay, v, a, s, heading, valid``; rows
        outside the GNSS coverage (or in a gap) are NaN with ``valid`` False.
        """
        t = np.atleast_1d(np.asarray(t, float))
        n = len(t)
        cols = {k: np.full(n, np.nan) for k in ("x", "y", "vx", "vy", "ax", "ay", "s")}
        valid = np.zeros(n, bool)
        for (a, b), f, (tg, sg) in zip(self.bounds, self.fns, self._s_grid):
            m = (t >= a) & (t <= b)
            if not m.any():
                continue
            valid |= m
            cols["x"][m], cols["y"][m] = f(t[m], 0)
            cols["vx"][m], cols["vy"][m] = f(t[m], 1)
            cols["ax"][m], cols["ay"][m] = f(t[m], 2)
            cols["s"][m] = np.interp(t[m], tg, sg)
        v = np.hypot(cols["vx"], cols["vy"])
        with np.errstate(invalid="ignore", divide="ignore"):
            a_t = (cols["vx"] * cols["ax"] + cols["vy"] * cols["ay"]) / v
        out = pd.DataFrame({"t": t, **cols, "v": v, "a": a_t})
        hd = np.full(n, np.nan)
        if valid.any():
            hd[valid] = heading_from_velocity(cols["vx"][valid], cols["vy"][valid], self.min_speed_ms)
        out["heading"] = hd
        out["valid"] = valid
        return out

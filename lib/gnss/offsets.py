"""A video track against the GNSS path over a range of clock offsets: the GNSS track evaluated at
shifted times, the position RMS and the speed cross-correlation per offset."""
from __future__ import annotations

import numpy as np
import pandas as pd

from .track import GnssTrack


def _track_arrays(track: pd.DataFrame) -> tuple[np.ndarray, ...]:
    """``t, x, y, v`` arrays of one video track, in time order."""
    tr = track.sort_values("t")
    return (tr["t"].to_numpy(float), tr["x"].to_numpy(float), tr["y"].to_numpy(float),
            tr["v"].to_numpy(float))


def _eval_lags(t, gtrack: GnssTrack, lags, keys=("x", "y", "v", "valid")):
    """GNSS evaluated at ``t + L`` for every lag: dict of (n_lags, n) arrays."""
    tt = (np.asarray(lags, float)[:, None] + t[None, :]).ravel()
    g = gtrack.evaluate(tt)
    shp = (len(lags), len(t))
    return {k: g[k].to_numpy().reshape(shp) for k in keys}


def _pos_rms_scan(t, x, y, gtrack: GnssTrack, lags, min_overlap_s: float):
    """RMS distance (m) and overlap (s) of the track vs the GNSS path for each lag."""
    G = _eval_lags(t, gtrack, lags)
    m = G["valid"] & np.isfinite(x)[None, :] & np.isfinite(y)[None, :]
    d2 = np.where(m, (x[None, :] - G["x"]) ** 2 + (y[None, :] - G["y"]) ** 2, 0.0)
    cnt = m.sum(axis=1)
    tmax = np.where(m, t[None, :], -np.inf).max(axis=1)
    tmin = np.where(m, t[None, :], np.inf).min(axis=1)
    ov = np.where(cnt > 0, tmax - tmin, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(d2.sum(axis=1) / cnt)
    rms[(cnt < 3) | (ov < min_overlap_s)] = np.inf
    return rms, ov


def _speed_xcorr(t, v, gtrack: GnssTrack, lags, min_overlap_s: float):
    """Normalised cross-correlation of the speed profiles for each lag (NaN when < overlap)."""
    G = _eval_lags(t, gtrack, lags)
    m = G["valid"] & np.isfinite(v)[None, :]
    cnt = m.sum(axis=1)
    tmax = np.where(m, t[None, :], -np.inf).max(axis=1)
    tmin = np.where(m, t[None, :], np.inf).min(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        va = np.where(m, v[None, :], 0.0)
        vb = np.where(m, G["v"], 0.0)
        ma, mb = va.sum(1) / cnt, vb.sum(1) / cnt
        a = np.where(m, va - ma[:, None], 0.0)
        b = np.where(m, vb - mb[:, None], 0.0)
        out = (a * b).sum(1) / np.sqrt((a * a).sum(1) * (b * b).sum(1))
    out[(cnt < 5) | (tmax - tmin < min_overlap_s)] = np.nan
    return out

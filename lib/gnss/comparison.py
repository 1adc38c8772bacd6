"""Video vs GNSS comparison on the video time base: distance, speed, acceleration and position
errors (RMSE, NRMSE, bias, residual lag) of one drive, and the table over drives."""
from __future__ import annotations

import math
from typing import Iterable, Mapping

import numpy as np
import pandas as pd

from .errors import GnssError
from .offsets import _eval_lags
from .track import GnssTrack


def _metrics(est: np.ndarray, ref: np.ndarray, t: np.ndarray, lag_fn=None) -> dict:
    """RMSE, NRMSE (RMSE / range of ``ref``), bias and, with ``lag_fn``, the residual lag of
    ``est`` against ``ref`` over the samples where both are finite."""
    m = np.isfinite(est) & np.isfinite(ref)
    if m.sum() < 2:
        return {"rmse": None, "nrmse": None, "bias": None, "range": None, "n": int(m.sum()),
                "lag_s": None}
    e = est[m] - ref[m]
    rmse = math.sqrt(float(np.mean(e ** 2)))
    rng = float(np.ptp(ref[m]))
    out = {"rmse": rmse, "nrmse": rmse / rng if rng > 0 else None, "bias": float(np.mean(e)),
           "range": rng, "n": int(m.sum()), "lag_s": None}
    if lag_fn is not None:
        out["lag_s"] = lag_fn(t[m], est[m])
    return out


def compare(track: pd.DataFrame, gtrack: GnssTrack, offset_s: float, *,
            skip_after_first_s: float = 1.0, max_lag_s: float = 1.0) -> tuple[dict, pd.DataFrame]:
    """Video vs GNSS distance, speed, acceleration (and position) on the video time base.

    Evaluated from ``skip_after_first_s`` after the track's first detection, where the GNSS
    covers ``t + offset_s``. Distance is the travelled distance since the start of the
    evaluation window for both. Per quantity: ``rmse, nrmse (= rmse / range of GNSS),
    bias (mean video - GNSS), lag_s`` (the residual shift, ``|lag| <= max_lag_s``, that
    minimises the mean squared difference: positive = video late).

    Returns
    -------
    metrics : dict
        ``{"position": {...}, "distance": {...}, "speed": {...}, "acceleration": {...},
        "t_start", "t_end", "n"}``.
    curves : DataFrame
        ``t, x_video, y_video, s_video, v_video, a_video, x_gnss, y_gnss, s_gnss, v_gnss, a_gnss``.
    """
    tr = track.sort_values("t")
    t = tr["t"].to_numpy(float)
    t0 = t[0] + skip_after_first_s
    g = gtrack.evaluate(t + offset_s)
    m = (t >= t0) & g["valid"].to_numpy()
    if m.sum() < 3:
        raise GnssError("compare: fewer than 3 video samples overlap the GNSS log after "
                        f"{skip_after_first_s} s from first detection")
    t = t[m]
    g = g[m].reset_index(drop=True)
    sv = tr["s"].to_numpy(float)[m] if "s" in tr else np.full(len(t), np.nan)
    fin = np.isfinite(sv)
    sv = sv - (sv[fin][0] if fin.any() else 0.0)
    curves = pd.DataFrame({
        "t": t, "x_video": tr["x"].to_numpy(float)[m], "y_video": tr["y"].to_numpy(float)[m],
        "s_video": sv, "v_video": tr["v"].to_numpy(float)[m],
        "a_video": tr["a"].to_numpy(float)[m] if "a" in tr else np.nan,
        "x_gnss": g["x"].to_numpy(), "y_gnss": g["y"].to_numpy(),
        "s_gnss": g["s"].to_numpy() - g["s"].to_numpy()[0], "v_gnss": g["v"].to_numpy(),
        "a_gnss": g["a"].to_numpy()})
    s_g0 = g["s"].to_numpy()[0]

    def lag_for(col):
        def fn(tt, est):
            lags = np.arange(-max_lag_s, max_lag_s + 1e-9, 0.01)
            G = _eval_lags(tt, gtrack, offset_s - lags, keys=(col, "valid"))
            ref = G[col] - (s_g0 if col == "s" else 0.0)
            mm = G["valid"] & np.isfinite(est)[None, :] & np.isfinite(ref)
            cnt = mm.sum(axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                mse = np.where(mm, (est[None, :] - ref) ** 2, 0.0).sum(axis=1) / cnt
            mse[cnt < 0.8 * len(tt)] = np.inf
            return float(lags[int(np.argmin(mse))]) if np.isfinite(mse).any() else None
        return fn
    d = np.hypot(curves["x_video"] - curves["x_gnss"], curves["y_video"] - curves["y_gnss"]).to_numpy()
    met = {
        "position": {"rmse": math.sqrt(float(np.nanmean(d ** 2))), "mean": float(np.nanmean(d)),
                     "max": float(np.nanmax(d)), "n": int(np.isfinite(d).sum())},
        "distance": _metrics(curves["s_video"].to_numpy(), curves["s_gnss"].to_numpy(), t, lag_for("s")),
        "speed": _metrics(curves["v_video"].to_numpy(), curves["v_gnss"].to_numpy(), t, lag_for("v")),
        "acceleration": _metrics(curves["a_video"].to_numpy(), curves["a_gnss"].to_numpy(), t, lag_for("a")),
        "t_start": float(t[0]), "t_end": float(t[-1]), "n": int(len(t)),
    }
    return met, curves


def drive_table(drives: Iterable[Mapping]) -> pd.DataFrame:
    """One row per drive: offset, track, and RMSE / NRMSE / bias / lag per quantity."""
    rows = []
    for d in drives:
        r = {"gnss_file": d.get("gnss_file"), "clip": d.get("clip"), "status": d.get("status"),
             "track_id": d.get("track_id")}
        co = d.get("clock_offset") or {}
        r["offset_s"], r["offset_sigma_s"] = co.get("offset_s"), co.get("sigma_s")
        met = d.get("metrics") or {}
        r["position_rmse_m"] = (met.get("position") or {}).get("rmse")
        for q, unit in [("distance", "m"), ("speed", "ms"), ("acceleration", "ms2")]:
            mq = met.get(q) or {}
            r[f"{q}_rmse_{unit}"] = mq.get("rmse")
            r[f"{q}_nrmse"] = mq.get("nrmse")
            r[f"{q}_bias_{unit}"] = mq.get("bias")
            r[f"{q}_lag_s"] = mq.get("lag_s")
        rows.append(r)
    return pd.DataFrame(rows)

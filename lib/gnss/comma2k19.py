"""Real-data check of the GNSS smoothing on a comma2k19 segment: GNSS-derived speed and
acceleration against the fused pose and the CAN speed."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

from ..geodesy import LocalFrame
from .track import GnssTrack, smoothing_from_params
from .utc import gps_to_posix


def comma2k19_check(folder: str | os.PathLike, *, smoothing: Mapping[str, Any] | None = None,
                    time_base: str = "fix", trim_s: float = 2.0,
                    ref_acc_window_s: float = 0.55, ref_acc_order: int = 2) -> dict:
    """GNSS-derived speed and acceleration vs the fused pose and CAN speed of a comma2k19 segment.

    u-blox fixes (lat, lon; ``live_gnss_ublox/value``) -> local ENU (pyproj) -> smoothing
    (:class:`GnssTrack`) -> speed, tangential acceleration, evaluated at the pose times
    (20 Hz) excluding ``trim_s`` at each end of the GNSS coverage.

    Time base: ``time_base="fix"`` uses the fix's UTC time (column 3, ms) mapped to the boot
    clock through the pose's ``frame_gps_times`` (GPS week, time of week) vs ``frame_times``
    (boot s): ``boot = utc - (GPS_epoch + week*604800 + tow - leap - frame_time)`` (a constant).
    ``time_base="arrival"`` uses the logger's arrival time ``t`` instead (for comparison).

    References: pose speed ``|frame_velocities|`` (ECEF, 3-D), its horizontal part (ENU), and its
    derivative: raw ``np.gradient`` and a Savitzky-Golay derivative (``ref_acc_window_s``,
    ``ref_acc_order``) because differencing a 20 Hz fused speed amplifies its noise; CAN speed
    interpolated to the pose times (RMSE and scale ``sum(v_can v_gnss)/sum(v_gnss^2)``).

    Returns
    -------
    dict of floats and the curves (``_curves`` DataFrame).
    """
    from scipy.signal import savgol_filter
    f = Path(folder)

    def ld(rel):
        return np.load(f / rel)
    val = ld("processed_log/GNSS/live_gnss_ublox/value")
    t_arr = ld("processed_log/GNSS/live_gnss_ublox/t")
    ft = ld("global_pose/frame_times")
    gt = ld("global_pose/frame_gps_times")
    vel = ld("global_pose/frame_velocities")
    pos = ld("global_pose/frame_positions")
    can_t = ld("processed_log/CAN/speed/t")
    can_v = ld("processed_log/CAN/speed/value").reshape(-1)
    # GPS time of each pose frame -> POSIX UTC; constant offset to the boot clock
    posix = gps_to_posix(gt[:, 0] * 604800.0 + gt[:, 1])
    boot_off = posix - ft
    off = float(np.mean(boot_off))
    t_fix_boot = val[:, 3] / 1000.0 - off
    t_gnss = t_fix_boot if time_base == "fix" else t_arr
    order = np.argsort(t_gnss, kind="stable")
    t_gnss = t_gnss[order]
    lat, lon, h = val[order, 0], val[order, 1], val[order, 4]
    keep = np.concatenate([[True], np.diff(t_gnss) > 0])
    frame = LocalFrame.enu(float(lat[0]), float(lon[0]), 0.0)
    x, y, _ = frame.from_wgs84(lat[keep], lon[keep], h[keep])
    gtrack = GnssTrack(t_gnss[keep], x, y, smoothing=smoothing_from_params(smoothing))
    m = (ft >= t_gnss[0] + trim_s) & (ft <= t_gnss[-1] - trim_s)
    tt = ft[m]
    g = gtrack.evaluate(tt)
    v_g, a_g = g["v"].to_numpy(), g["a"].to_numpy()
    sp = np.linalg.norm(vel, axis=1)
    lat0, lon0 = np.radians(lat[0]), np.radians(lon[0])
    east = np.array([-np.sin(lon0), np.cos(lon0), 0.0])
    north = np.array([-np.sin(lat0) * np.cos(lon0), -np.sin(lat0) * np.sin(lon0), np.cos(lat0)])
    sp_h = np.hypot(vel @ east, vel @ north)
    dt_pose = float(np.median(np.diff(ft)))
    win = int(round(ref_acc_window_s / dt_pose)) | 1
    a_ref_raw = np.gradient(sp, ft)
    a_ref_sg = savgol_filter(sp, win, ref_acc_order, deriv=1, delta=dt_pose)
    can = np.interp(tt, can_t, can_v)

    def rmse(a, b):
        return float(np.sqrt(np.mean((a - b) ** 2)))
    # residual lag of the GNSS speed vs pose speed (diagnostic; not applied)
    lags = np.arange(-0.5, 0.5001, 0.01)
    errs = [rmse(gtrack.evaluate(tt + L)["v"].to_numpy(), sp[m]) for L in lags]
    res = {
        "time_base": time_base, "smoothing": gtrack.smoothing, "trim_s": trim_s,
        "n_fixes": int(keep.sum()), "n_eval": int(m.sum()),
        "gnss_rate_hz": float(1.0 / np.median(np.diff(t_gnss))),
        "boot_to_utc_offset_s": off, "boot_to_utc_offset_ptp_s": float(np.ptp(boot_off)),
        "arrival_minus_fix_s": {"median": float(np.median(t_arr - t_fix_boot)),
                                "p5": float(np.percentile(t_arr - t_fix_boot, 5)),
                                "p95": float(np.percentile(t_arr - t_fix_boot, 95))},
        "speed_rmse_vs_pose_ms": rmse(v_g, sp[m]),
        "speed_bias_vs_pose_ms": float(np.mean(v_g - sp[m])),
        "speed_rmse_vs_pose_horizontal_ms": rmse(v_g, sp_h[m]),
        "acc_rmse_vs_pose_savgol_ms2": rmse(a_g, a_ref_sg[m]),
        "acc_rmse_vs_pose_raw_gradient_ms2": rmse(a_g, a_ref_raw[m]),
        "ref_acc_savgol": {"window_s": win * dt_pose, "order": ref_acc_order},
        "speed_rmse_vs_can_ms": rmse(v_g, can),
        "can_scale_vs_gnss": float(np.sum(can * v_g) / np.sum(v_g * v_g)),
        "speed_rmse_vs_can_after_scale_ms": rmse(v_g * float(np.sum(can * v_g) / np.sum(v_g * v_g)), can),
        "doppler_rmse_vs_pose_ms": rmse(np.interp(tt, t_gnss, val[order, 2]), sp[m]),
        "residual_lag_s": float(lags[int(np.argmin(errs))]),
        "speed_rmse_at_residual_lag_ms": float(np.min(errs)),
        "pose_path_m": float(np.sum(np.linalg.norm(np.diff(pos[m], axis=0), axis=1))),
        "gnss_path_m": float(g["s"].to_numpy()[-1] - g["s"].to_numpy()[0]),
    }
    res["_curves"] = pd.DataFrame({"t": tt, "v_gnss": v_g, "a_gnss": a_g, "v_pose": sp[m],
                                   "v_pose_horizontal": sp_h[m], "a_pose_raw": a_ref_raw[m],
                                   "a_pose_savgol": a_ref_sg[m], "v_can": can})
    return res

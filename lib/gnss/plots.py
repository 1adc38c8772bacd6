"""Figures of the GNSS alignment stage (``notebooks/50-align-gnss.ipynb``): one drive's plan
view, clock-offset scan, and GNSS-versus-video distance, speed and acceleration."""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np


def drive_heading(d: Mapping[str, Any]) -> str:
    """Markdown heading of one aligned drive: file x clip, the associated track, the refined
    clock offset with its sigma (s), the coarse estimate and the video position bias."""
    co = d["clock_offset"]
    bias = (f"({co['bias_x_m']:+.2f}, {co['bias_y_m']:+.2f}) m fitted)" if co.get("bias_fitted")
            else "not fitted)")
    return (f"### {d['gnss_file']} x {d['clip']}: track {d['track_id']}, offset "
            f"{co['offset_s']:.3f} ± {co['sigma_s']:.3f} s (coarse {co['coarse_s']:.2f} s by "
            f"{co['coarse_method']}; video position bias " + bias)


def drive_figure(d: Mapping[str, Any]):
    """Figure of one drive with status ``ok`` (an element of the ``drives`` list of
    :func:`lib.gnss.run_alignment`).

    Left: plan view (m) of the smoothed GNSS reference point, the antenna fixes and the video
    track; below it the clock-offset scan (speed cross-correlation or position RMS against the
    trial offset, s) with the refined offset. Right: distance (m), speed (km/h) and acceleration
    (m/s^2) of GNSS and video on the video time axis, titled with RMSE, NRMSE, bias and lag;
    the grey band is the second before the evaluated window.
    """
    import matplotlib.pyplot as plt

    co, met, tr, gt = d["clock_offset"], d["metrics"], d["_curves"], d["_gtrack"]
    fig = plt.figure(figsize=(13, 9))
    gs = fig.add_gridspec(6, 2, width_ratios=[1, 1.6])
    ax = fig.add_subplot(gs[0:3, 0])
    ev = gt.evaluate(np.linspace(gt.t_start, gt.t_end, 2000))
    ax.plot(ev["x"], ev["y"], "k-", lw=1, label="GNSS (reference point, smoothed)")
    ax.plot(gt.x_ant, gt.y_ant, ".", ms=2, color="0.6", label="GNSS antenna fixes")
    ax.plot(tr["x_video"], tr["y_video"], "r-", lw=1.5, label=f"video track {d['track_id']}")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(fontsize=7)
    ax.set_title("plan view")
    ax = fig.add_subplot(gs[3:6, 0])
    sc = co["_scan"]
    ax.plot(sc["lag_s"], sc["score"], "b-")
    ax.axvline(co["offset_s"], color="r", ls="--", label=f"refined {co['offset_s']:.3f} s")
    ax.set_xlabel("offset [s]")
    ax.set_ylabel("speed cross-correlation" if co["coarse_method"] == "speed_xcorr"
                  else "position RMS [m]")
    ax.legend()
    ax.set_title("clock offset scan")
    t1 = tr["t"].iloc[0]
    ax0 = None
    for k, (col, lab) in enumerate([("s", "distance [m]"), ("v", "speed [km/h]"),
                                    ("a", "acceleration [m/s²]")]):
        ax = fig.add_subplot(gs[2 * k:2 * k + 2, 1], sharex=ax0)
        ax0 = ax0 or ax
        f = 3.6 if col == "v" else 1.0
        ax.plot(tr["t"], tr[f"{col}_gnss"] * f, "k-", label="GNSS")
        ax.plot(tr["t"], tr[f"{col}_video"] * f, "r-", label="video")
        ax.axvspan(t1 - 1.0, t1, color="0.9")
        q = {"s": "distance", "v": "speed", "a": "acceleration"}[col]
        mq = met[q]
        lag = mq["lag_s"] if mq["lag_s"] is not None else float("nan")
        ax.set_title(f"{q}: RMSE {mq['rmse']:.3f}, NRMSE {mq['nrmse'] or float('nan'):.3f}, bias "
                     f"{mq['bias']:.3f}, lag {lag:.2f} s", fontsize=9)
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
        if k == 2:
            ax.set_xlabel("video time t [s]")
        if k == 0:
            ax.legend()
    fig.tight_layout()
    return fig

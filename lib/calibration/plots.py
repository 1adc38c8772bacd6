"""Figures of the calibration stage (``notebooks/10-calibrate-camera.ipynb``): control points and
their reprojection, the metric grid, the bird's-eye view and the uncertainty map, each drawn on
a video frame of the crossing.

Every function draws into a given Matplotlib ``Axes`` (image axes: ``u`` to the right, ``v``
down, pixels; world axes: metres in the calibration's local frame) and returns what the caller
may want to report.
"""
from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd


def preview_frame(cal, video: str | Path | None, t: float, pts: pd.DataFrame
                  ) -> tuple[np.ndarray, str]:
    """The frame to draw on: ``video`` at time ``t`` (s), else a blank grey canvas of the image
    size (``cal.image_size``, or 10 % beyond the clicked points). Returns ``(rgb, note)``."""
    from .. import calibration as C

    try:
        if video is None:
            raise FileNotFoundError("no video")
        return C.read_frame(video, t), f"{Path(video).name} at t = {t:.2f} s"
    except Exception as exc:  # no video: draw on a blank canvas of the image size
        w, h = cal.image_size or [int(pts.u.max() * 1.1) + 1, int(pts.v.max() * 1.1) + 1]
        return np.full((h, w, 3), 235, np.uint8), f"no video frame ({exc}); blank canvas"


def _image_axes(ax, frame: np.ndarray) -> None:
    H, W = frame.shape[:2]
    ax.imshow(frame)
    ax.set_xlim(0, W)
    ax.set_ylim(H, 0)


def _hull(cal) -> np.ndarray:
    return np.vstack([cal.hull_uv, cal.hull_uv[:1]])


def plot_points(ax, frame: np.ndarray, cal, pts: pd.DataFrame, note: str = "",
                arrow_gain: float = 20.0) -> None:
    """Clicked control points (+), their world positions reprojected (o) and the residual
    vectors magnified ``arrow_gain`` times (red), with the convex hull of the points."""
    uv = pts[["u", "v"]].to_numpy()
    uv_back = cal.world_to_image(pts[["x", "y"]].to_numpy())
    hull = _hull(cal)
    _image_axes(ax, frame)
    ax.plot(hull[:, 0], hull[:, 1], "--", color="w", lw=1, label="convex hull of control points")
    ax.plot(uv[:, 0], uv[:, 1], "+", color="yellow", ms=14, mew=2, label="clicked (u, v)")
    ax.plot(uv_back[:, 0], uv_back[:, 1], "o", mfc="none", mec="cyan", ms=10,
            label="world point reprojected")
    for (u0, v0), (u1, v1), pid in zip(uv, uv_back, pts.point_id):
        ax.plot([u0, u0 + arrow_gain * (u1 - u0)], [v0, v0 + arrow_gain * (v1 - v0)], "r-", lw=1.5)
        ax.annotate(pid, (u0, v0), xytext=(6, -6), textcoords="offset points", color="yellow",
                    fontsize=9)
    ax.set_title(f"Control points ({note}); method {cal.method}, rms {cal.rms_m:.3f} m / "
                 f"{cal.rms_px:.2f} px")
    ax.legend(loc="lower right", fontsize=8)


def plot_grid(ax, frame: np.ndarray, cal, pts: pd.DataFrame, step_m: float = 5.0) -> None:
    """A world grid of ``step_m`` metres projected into the image, with the points' hull."""
    from .. import calibration as C

    _image_axes(ax, frame)
    for line in C.world_grid_lines(cal, step_m=step_m):
        ax.plot(line[:, 0], line[:, 1], "-", color="lime", lw=0.8, alpha=0.8)
    hull = _hull(cal)
    ax.plot(hull[:, 0], hull[:, 1], "--", color="w", lw=1)
    ax.plot(pts.u, pts.v, "+", color="yellow", ms=12, mew=2)
    ax.set_title(f"{step_m:g} m world grid projected into the image")


def plot_birdseye(ax, bird: np.ndarray, extent, cal, pts: pd.DataFrame, px_per_m: float) -> None:
    """The frame warped to the road plane (``bird``, ``extent`` from
    :func:`lib.calibration.birdseye` at ``px_per_m`` pixels per metre), with the surveyed
    points (o) and the clicked points projected (+)."""
    xy = pts[["x", "y"]].to_numpy()
    xy_click = cal.image_to_world(pts[["u", "v"]].to_numpy(), warn=False)
    ax.imshow(bird, extent=extent)
    ax.plot(xy[:, 0], xy[:, 1], "o", mfc="none", mec="cyan", ms=10, label="surveyed (x, y)")
    ax.plot(xy_click[:, 0], xy_click[:, 1], "+", color="yellow", ms=12, mew=2,
            label="clicked, projected")
    for (x0, y0), pid in zip(xy, pts.point_id):
        ax.annotate(pid, (x0, y0), xytext=(6, 6), textcoords="offset points", color="yellow",
                    fontsize=9)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.set_title(f"Bird's-eye view ({px_per_m:g} px/m)")
    ax.legend(fontsize=8)


def uncertainty_grid(cal, image_size: tuple[int, int], step_px: int) -> dict[str, Any]:
    """1-sigma position uncertainty on a pixel grid.

    The grid has cell centres every ``step_px`` pixels over an image of ``image_size`` =
    (width, height). ``sigma_m`` is the semi-major axis (m) of the world-position covariance
    of each grid pixel (the calibration's Monte-Carlo homographies; NaN where the pixel does
    not map to the road or no samples exist); ``inside`` marks pixels in the control points'
    convex hull; ``ok`` those that map to the road.
    """
    from .. import calibration as C

    W, H = image_size
    gu, gv = np.meshgrid(np.arange(step_px / 2, W, step_px), np.arange(step_px / 2, H, step_px))
    g = np.column_stack([gu.ravel(), gv.ravel()])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", C.CalibrationWarning)
        ok = np.isfinite(cal.image_to_world(g, warn=False)).all(1)
        sig = np.full(len(g), np.nan)
        if cal.H_samples is not None:
            sig[ok] = cal.sigma_m(g[ok])[:, 0]
    return {"gu": gu, "gv": gv, "uv": g, "sigma_m": sig, "inside": cal.inside_hull(g), "ok": ok}


def plot_uncertainty(ax, frame: np.ndarray, cal, step_px: int = 40, colorbar=None) -> dict:
    """Map of the 1-sigma position uncertainty (log colour scale, contours at 0.02-2 m) with
    the image-space error ellipses at the grid points inside the hull.

    The world covariance ``Σ_w`` of a pixel maps to the image as ``Σ_px = J⁻¹ Σ_w J⁻ᵀ`` with
    ``J`` the Jacobian d(x, y)/d(u, v) of the homography; the ellipses are drawn magnified so
    that their median semi-major axis is 0.4 grid steps. Colours beyond 30 times the in-hull
    median are not drawn. ``colorbar``: a callable ``(mappable, ax) -> None`` (e.g.
    ``fig.colorbar``-based) to add a colour bar. Returns the grid of :func:`uncertainty_grid`
    plus ``scale`` (ellipse magnification).
    """
    from matplotlib.colors import LogNorm
    from matplotlib.patches import Ellipse

    H_img, W_img = frame.shape[:2]
    G = uncertainty_grid(cal, (W_img, H_img), step_px)
    gu, gv, g, sig, inside, ok = G["gu"], G["gv"], G["uv"], G["sigma_m"], G["inside"], G["ok"]
    ax.imshow(frame)
    fin = sig[np.isfinite(sig) & (sig > 0)]
    ref = sig[inside & np.isfinite(sig)] if (inside & np.isfinite(sig)).any() else fin
    norm = None
    if len(fin):
        lo = max(float(np.min(ref)) * 0.7, 1e-4)
        hi = max(min(float(np.max(fin)), 30 * float(np.median(ref))), lo * 10)
        norm = LogNorm(lo, hi)
    ue = np.arange(0, gu.shape[1] + 1) * step_px
    ve = np.arange(0, gu.shape[0] + 1) * step_px
    S2 = sig.reshape(gu.shape)
    S2m = np.ma.masked_invalid(S2)
    if norm is not None:
        S2m = np.ma.masked_where(S2m > norm.vmax, S2m)
    im = ax.pcolormesh(ue, ve, S2m, cmap="viridis", norm=norm, alpha=0.5, shading="flat")
    if colorbar is not None:
        colorbar(im, ax)
    if norm is not None:
        levels = [lv for lv in (0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0) if norm.vmin < lv < norm.vmax]
        if levels:
            cs = ax.contour(gu, gv, np.where(np.isfinite(S2), S2, np.nan), levels=levels,
                            colors="k", linewidths=0.8)
            ax.clabel(cs, fmt=lambda lv: f"{lv:g} m", fontsize=8)
    sel = inside & ok
    scale = 1.0
    if sel.any() and cal.H_samples is not None:
        cov = cal.covariance(g[sel], warn=False)
        Ji = np.linalg.inv(cal.jacobian(g[sel]))
        cov_px = np.einsum("nij,njk,nlk->nil", Ji, cov, Ji)
        ev_px = np.sqrt(np.linalg.eigvalsh(cov_px)[:, 1])
        scale = 0.4 * step_px / max(np.nanmedian(ev_px), 1e-9)
        for (u0, v0), cp in zip(g[sel], cov_px):
            evals, evecs = np.linalg.eigh(cp)
            ang = np.degrees(np.arctan2(evecs[1, 1], evecs[0, 1]))
            w_, h_ = 2 * scale * np.sqrt(np.clip(evals[::-1], 0, None))
            ax.add_patch(Ellipse((u0, v0), w_, h_, angle=ang, fill=False, ec="w", lw=0.8))
    hull = _hull(cal)
    ax.plot(hull[:, 0], hull[:, 1], "--", color="w", lw=1.2)
    ax.set_xlim(0, W_img)
    ax.set_ylim(H_img, 0)
    unc = cal.uncertainty
    what = (f"survey {unc['survey_sigma_m']} m" if cal.method != "lines" else
            "the segments' lengths (camera-parameter draws)")
    ax.set_title(f"1-sigma from click {unc['click_sigma_px']} px, {what}, "
                 f"{unc['n_samples']} MC samples (ellipses x{scale:.0f} in image space)")
    return {**G, "scale": scale}


def segment_points(cal, seg: pd.DataFrame) -> pd.DataFrame:
    """The endpoints of a segments table (``calibration.source: lines``) in the layout of
    the control-point table the other figures take: ``point_id`` (``<id>.1``, ``<id>.2``),
    ``u, v`` (px) and ``x, y`` (m) their projections through ``cal`` (so the reprojection
    residuals are zero: the constraints' own residuals are in ``cal.lines``)."""
    rows = []
    for r in seg.itertuples(index=False):
        ends = [(r.u1, r.v1)] if r.kind == "point" else [(r.u1, r.v1), (r.u2, r.v2)]
        for k, (u, v) in enumerate(ends, 1):
            rows.append({"point_id": f"{r.id}.{k}", "u": float(u), "v": float(v)})
    out = pd.DataFrame(rows, columns=["point_id", "u", "v"])
    xy = cal.image_to_world(out[["u", "v"]].to_numpy(float), warn=False)
    out["x"], out["y"] = xy[:, 0], xy[:, 1]
    return out


#: Colour of each segment kind in :func:`plot_segments`.
KIND_COLOURS = {"along": "yellow", "across": "cyan", "length": "magenta", "point": "orange"}


def plot_segments(ax, frame: np.ndarray, cal, seg: pd.DataFrame, note: str = "") -> None:
    """The segments of ``calibration.source: lines`` on the frame (polylines through their
    clicks), coloured by kind, each labelled with its id and its normalised residual
    (sigmas; the largest of its terms), with the hull of the endpoints."""
    res = pd.DataFrame((cal.lines or {}).get("residuals") or [])
    worst = (res.assign(a=res["norm"].abs()).groupby("id")["a"].max().to_dict()
             if len(res) else {})
    _image_axes(ax, frame)
    hull = _hull(cal)
    ax.plot(hull[:, 0], hull[:, 1], "--", color="w", lw=1, label="hull of the endpoints")
    seen = set()
    for r in seg.itertuples(index=False):
        c = KIND_COLOURS.get(r.kind, "white")
        lab = r.kind if r.kind not in seen else None
        seen.add(r.kind)
        if r.kind == "point":
            ax.plot([r.u1], [r.v1], "o", mfc="none", mec=c, ms=9, label=lab)
        else:
            mid = list(getattr(r, "points", None) or [])           # a polyline's clicks
            q = np.array([[r.u1, r.v1], *mid, [r.u2, r.v2]], float)
            ax.plot(q[:, 0], q[:, 1], ".-" if mid else "-", color=c, lw=2, label=lab)
        ax.annotate(f"{r.id} ({worst.get(r.id, float('nan')):.1f}σ)", (r.u1, r.v1),
                    xytext=(5, -5), textcoords="offset points", color=c, fontsize=8)
    p = (cal.lines or {}).get("params") or {}
    ax.set_title(f"Segments ({note}); f {p.get('focal_px', float('nan')):.0f} px, tilt "
                 f"{p.get('tilt_deg', float('nan')):.1f}°, height {p.get('height_m', float('nan')):.2f} m")
    ax.legend(loc="lower right", fontsize=8)

"""Drawing helpers of notebook 10: a metric world grid as image polylines, and a bird's-eye
rectified view of the road plane."""
from __future__ import annotations

import math

import numpy as np

from .result import Calibration, _none_to_nan


def _world_points(cal: Calibration) -> np.ndarray:
    """World points (N, 2) m spanning the calibrated area: the control points, or without
    them (``source: lines``) the hull of the segments' endpoints projected to the road."""
    if cal.residuals:
        return _none_to_nan([[r["x"], r["y"]] for r in cal.residuals])
    xy = cal.image_to_world(np.asarray(cal.hull_uv, float), warn=False)
    return xy[np.isfinite(xy).all(1)]


def world_grid_lines(cal: Calibration, step_m: float = 5.0, n_seg: int = 60
                     ) -> list[np.ndarray]:
    """Lines of a metric grid over the control points' world extent (plus one step), as image
    polylines (each (n_seg,2) px, NaN beyond the horizon)."""
    xy = _world_points(cal)
    lo = np.floor(xy.min(0) / step_m - 1) * step_m
    hi = np.ceil(xy.max(0) / step_m + 1) * step_m
    lines = []
    for x in np.arange(lo[0], hi[0] + 1e-9, step_m):
        ys = np.linspace(lo[1], hi[1], n_seg)
        lines.append(cal.world_to_image(np.column_stack([np.full(n_seg, x), ys])))
    for y in np.arange(lo[1], hi[1] + 1e-9, step_m):
        xs = np.linspace(lo[0], hi[0], n_seg)
        lines.append(cal.world_to_image(np.column_stack([xs, np.full(n_seg, y)])))
    return lines


def birdseye(cal: Calibration, frame: np.ndarray, px_per_m: float = 10.0,
             margin_m: float = 5.0, max_px: int = 2000) -> tuple[np.ndarray, tuple]:
    """Bird's-eye rectified view of the road plane (``cv2.warpPerspective``), x to the right,
    y up, over the control points' world extent plus ``margin_m``.

    Returns ``(image, extent)`` with ``extent = (x_min, x_max, y_min, y_max)`` metres for
    ``matplotlib.imshow(extent=...)``. Lens distortion is removed first (``cv2.undistort``).
    """
    import cv2

    xy = _world_points(cal)
    lo = xy.min(0) - margin_m
    hi = xy.max(0) + margin_m
    s = min(px_per_m, max_px / max(hi - lo))
    W, Hh = int(math.ceil((hi[0] - lo[0]) * s)), int(math.ceil((hi[1] - lo[1]) * s))
    img = frame
    if cal.camera and cal.camera.get("dist"):
        K = np.asarray(cal.camera["K"], float)
        img = cv2.undistort(frame, K, np.asarray(cal.camera["dist"], float), None, K)
    # world -> bird pixel: col = (x - lo_x) s, row = (hi_y - y) s
    A = np.array([[s, 0, -lo[0] * s], [0, -s, hi[1] * s], [0, 0, 1]])
    M = A @ cal.H
    out = cv2.warpPerspective(img, M, (W, Hh), flags=cv2.INTER_LINEAR)
    return out, (lo[0], lo[0] + W / s, hi[1] - Hh / s, hi[1])

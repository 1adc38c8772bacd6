"""Lens model of the calibration: raw <-> ideal (undistorted) pixels with OpenCV's distortion
model (``camera = {"K": 3x3, "dist": [...]}``); the homography maps ideal pixels."""
from __future__ import annotations

from typing import Mapping

import numpy as np


def _points_and_lens(uv: np.ndarray, camera: Mapping | None
                     ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
    """Pixels as an (N, 2) float array, and ``(K, dist)`` of a camera with a non-zero
    distortion model (else ``None``).

    Parameters
    ----------
    uv : array_like
        Pixels, reshaped to (N, 2).
    camera : dict or None
        ``{"K": 3x3 (px), "dist": OpenCV coefficients}``.
    """
    uv = np.asarray(uv, float).reshape(-1, 2)
    if not camera or not camera.get("dist") or not np.any(camera["dist"]):
        return uv, None
    return uv, (np.asarray(camera["K"], float), np.asarray(camera["dist"], float))


def undistort_px(uv: np.ndarray, camera: Mapping | None) -> np.ndarray:
    """Raw pixels -> ideal (undistorted) pixels with ``cv2.undistortPointsIter(P=K)``."""
    uv, lens = _points_and_lens(uv, camera)
    if lens is None:
        return uv.copy()
    import cv2

    K, d = lens
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    out = cv2.undistortPointsIter(uv.reshape(-1, 1, 2), K, d, None, K, crit)
    return out.reshape(-1, 2)


def distort_px(uv: np.ndarray, camera: Mapping | None) -> np.ndarray:
    """Ideal (undistorted) pixels -> raw pixels (``cv2.projectPoints`` of the normalised rays)."""
    uv, lens = _points_and_lens(uv, camera)
    if lens is None:
        return uv.copy()
    import cv2

    K, d = lens
    xn = (uv - K[:2, 2]) @ np.linalg.inv(K[:2, :2]).T
    rays = np.column_stack([xn, np.ones(len(xn))]).reshape(-1, 1, 3)
    out, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, d)
    return out.reshape(-1, 2)

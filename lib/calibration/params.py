"""The ``calibration`` params section: its defaults, the fitting methods and selection figures,
and the lens-model block (``camera_matrix``, ``dist_coeffs``)."""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from .errors import CalibrationError


#: All fitting methods, simplest first (ties in the selection figure go to the earlier one).
METHODS: tuple[str, ...] = ("lsq", "dlt", "lmeds", "ransac", "dlt_refined", "ml")
#: Figures a method can be chosen by (the lowest wins).
SELECT_BY: tuple[str, ...] = ("rms_norm", "rms_m")
#: Defaults of the calibration params section (mirrors lib/schemas/calibration.json) used when
#: lib functions are called with a partial dict, e.g. from tests.
DEFAULTS: dict[str, Any] = {
    "points_file": "calibration/points.csv",
    "world": "auto",
    "crs": None,
    "origin": None,
    "camera_matrix": None,
    "dist_coeffs": None,
    "image_size": None,
    "methods": list(METHODS),
    "select_by": "rms_norm",
    "ransac_reproj_threshold_m": 0.25,
    "refine_symmetric": False,
    "consistency_tol_m": 0.05,
    "collinear_tol": 1e-3,
    "max_anisotropy": 0.2,
    "click_sigma_px": 0.5,
    "survey_sigma_m": 0.02,
    "n_monte_carlo": 500,
    "seed": 0,
    "frame_for_preview": {"clip": None, "t": 0.0},
    "birdseye_px_per_m": 10.0,
    "pick_output": None,
}


def section(params: Mapping | None) -> dict:
    """The calibration section with defaults, from full params or the section itself."""
    if params is None:
        params = {}
    if isinstance(params.get("calibration"), Mapping):
        params = params["calibration"]
    elif any(k in params for k in ("crossing", "clips", "description", "scene")):
        params = params.get("calibration") or {}        # full params without the section
    out = dict(DEFAULTS)
    out.update({k: v for k, v in params.items()})
    unknown = set(out) - set(DEFAULTS)
    if unknown:
        raise CalibrationError(f"calibration: unknown key(s) {sorted(unknown)}")
    return out


def _camera(sec: Mapping) -> dict | None:
    """The lens model of the params (``{"K": 3x3 px, "dist": [...]}``) or None; raises
    :class:`CalibrationError` for a malformed camera matrix or coefficient count."""
    K, dist = sec.get("camera_matrix"), sec.get("dist_coeffs")
    if K is None and dist:
        raise CalibrationError("calibration.dist_coeffs: given without calibration.camera_matrix")
    if K is None:
        return None
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CalibrationError(f"calibration.camera_matrix: expected a 3x3 matrix with positive "
                               f"focal lengths, got {K.tolist()}")
    d = np.asarray(dist if dist else [], dtype=float).ravel()
    if d.size not in (0, 4, 5, 8, 12, 14):
        raise CalibrationError(f"calibration.dist_coeffs: expected 4, 5, 8, 12 or 14 "
                               f"coefficients, got {d.size}")
    return {"K": K.tolist(), "dist": d.tolist()}

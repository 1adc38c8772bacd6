"""The ``calibration`` params section (its defaults are the schema's, ``lib/schemas/calibration.json``),
the fitting methods and selection figures, and the lens-model block (``camera_matrix``,
``dist_coeffs``)."""
from __future__ import annotations

from typing import Mapping

import numpy as np

from ..params import section_params, section_schema
from .errors import CalibrationError


#: All fitting methods, simplest first (ties in the selection figure go to the earlier one).
METHODS: tuple[str, ...] = ("lsq", "dlt", "lmeds", "ransac", "dlt_refined", "ml")
#: Figures a method can be chosen by (the lowest wins).
SELECT_BY: tuple[str, ...] = ("rms_norm", "rms_m")


def section(params: Mapping | None) -> dict:
    """The calibration section with the schema defaults filled in
    (:func:`lib.params.section_params`), from full params or the section itself."""
    if params is None:
        params = {}
    if isinstance(params.get("calibration"), Mapping):
        params = params["calibration"]
    elif any(k in params for k in ("crossing", "clips", "description", "scene")):
        params = params.get("calibration") or {}        # full params without the section
    props = section_schema("calibration")["properties"]
    unknown = set(params) - set(props)
    if unknown:
        raise CalibrationError(f"calibration: unknown key(s) {sorted(unknown)}")
    sub = params.get("lines")
    if isinstance(sub, Mapping):
        unknown = set(sub) - set(props["lines"]["properties"])
        if unknown:
            raise CalibrationError(f"calibration.lines: unknown key(s) {sorted(unknown)} (known: "
                                   f"{', '.join(props['lines']['properties'])})")
    sec = section_params("calibration", params)
    for where, val, allowed in (("source", sec["source"], props["source"]["enum"]),
                                ("lines.contradiction", sec["lines"]["contradiction"],
                                 props["lines"]["properties"]["contradiction"]["enum"])):
        if val not in allowed:
            raise CalibrationError(f"calibration.{where}: {val!r} is not one of "
                                   f"{', '.join(allowed)}")
    return sec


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

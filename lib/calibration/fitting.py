"""Fitting the calibration: every configured method on the control points, per-point residuals
(m, px, noise-normalised), leave-one-out check-point errors, the choice of method by the
selection figure, and :func:`fit`, which assembles the :class:`Calibration`."""
from __future__ import annotations

import math
from typing import Any, Iterable, Mapping

import numpy as np
import pandas as pd

from ..geodesy import LocalFrame
from .errors import CalibrationError
from .homography import apply_h, fit_homography, normalised_residuals, orient
from .lens import undistort_px
from .params import METHODS, SELECT_BY, _camera, section
from .plausibility import check_pinhole
from .points import _ids, check_geometry
from .result import Calibration
from .uncertainty import monte_carlo, variance_factor


#: Relative tie tolerance on the selection figure when choosing the method (plus 1e-9).
TIE_REL = 1e-3


def _convex_hull(pts: np.ndarray) -> np.ndarray:
    """Convex hull (counter-clockwise in the maths sense of the coordinates), Andrew's chain."""
    P = sorted(map(tuple, np.asarray(pts, float)))
    if len(P) <= 2:
        return np.asarray(P)

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    for p in P:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list = []
    for p in reversed(P):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.asarray(lower[:-1] + upper[:-1])


def _residuals(H: np.ndarray, pts: pd.DataFrame, und: np.ndarray, camera,
               sec: Mapping) -> list[dict]:
    """Per-point residuals of ``H`` on the control points: world error (m, x, y and norm), image
    error of the back-projected world point (px) and the noise-normalised error."""
    tmp = Calibration(H=orient(H, und), method="", camera=camera)
    xy = pts[["x", "y"]].to_numpy(float)
    pred, _ = apply_h(H, und)
    back = tmp.world_to_image(xy)
    uv = pts[["u", "v"]].to_numpy(float)
    nr = np.hypot(*normalised_residuals(H, und, xy, sec["click_sigma_px"],
                                        sec["survey_sigma_m"]).T)
    out = []
    for i in range(len(pts)):
        ex, ey = pred[i] - xy[i]
        out.append({"point_id": str(pts["point_id"].iat[i]), "u": uv[i, 0], "v": uv[i, 1],
                    "x": xy[i, 0], "y": xy[i, 1], "err_x_m": float(ex), "err_y_m": float(ey),
                    "err_m": float(math.hypot(ex, ey)),
                    "err_px": float(np.hypot(*(back[i] - uv[i]))),
                    "err_norm": float(nr[i])})
    return out


def _rms(vals: Iterable) -> float:
    """Root mean square of the finite values (``None`` skipped); NaN when there is none."""
    v = np.array([np.nan if x is None else x for x in vals], float)
    v = v[np.isfinite(v)]
    return float(np.sqrt(np.mean(v ** 2))) if len(v) else float("nan")


def _loo(pts: pd.DataFrame, und: np.ndarray, method: str, sec: Mapping, camera) -> list[dict]:
    """Leave-one-out check-point errors: each point predicted by ``method`` refitted without
    it (``err_* = None`` and a ``note`` where the rest cannot define a homography)."""
    xy = pts[["x", "y"]].to_numpy(float)
    uv = pts[["u", "v"]].to_numpy(float)
    ids = pts["point_id"].tolist()
    n = len(pts)
    out = []
    for i in range(n):
        keep = np.arange(n) != i
        row = {"point_id": str(ids[i]), "u": uv[i, 0], "v": uv[i, 1], "x": xy[i, 0],
               "y": xy[i, 1], "err_x_m": None, "err_y_m": None, "err_m": None, "err_px": None,
               "note": ""}
        try:
            check_geometry(uv[keep], xy[keep], [ids[k] for k in np.flatnonzero(keep)],
                           "leave-one-out", float(sec["collinear_tol"]))
        except CalibrationError as exc:
            row["note"] = "not computable: " + str(exc).split(": ", 1)[-1]
            out.append(row)
            continue
        H, _ = fit_homography(und[keep], xy[keep], method, sec)
        if H is None:
            row["note"] = "fit failed"
            out.append(row)
            continue
        p, _ = apply_h(H, und[i:i + 1])
        ex, ey = p[0] - xy[i]
        back = Calibration(H=orient(H, und[keep]), method=method,
                           camera=camera).world_to_image(xy[i:i + 1])[0]
        row.update(err_x_m=float(ex), err_y_m=float(ey), err_m=float(math.hypot(ex, ey)),
                   err_px=float(np.hypot(*(back - uv[i]))))
        out.append(row)
    return out


def fit(points: pd.DataFrame, params: Mapping | None = None, loo: bool = True
        ) -> Calibration:
    """Fit the calibration from validated control points (:func:`load_points`).

    Every method in ``params.methods`` is fitted; per-point residuals (m, px, noise-normalised),
    ``rms_m``, ``rms_px``, ``rms_norm``, ``max_m`` and the leave-one-out RMS are recorded per
    method in ``methods``; the lowest ``params.select_by`` figure wins (``rms_norm`` by
    default, dimensionless; ties within 0.1 % to the simpler method). Then the leave-one-
    out table of the chosen method and the Monte-Carlo samples are computed; when the chosen
    fit's residuals reject the stated click and survey sigmas (chi-square test,
    ``params.sigma_scaling``) the draws use them scaled by the a-posteriori factor
    (:func:`lib.calibration.uncertainty.variance_factor`), recorded in
    ``uncertainty.variance_test``.

    Parameters
    ----------
    points : DataFrame
        ``point_id,u,v,x,y`` (px, m) as returned by :func:`load_points`.
    params : dict
        Calibration section or full params.
    loo : bool
        Compute leave-one-out errors (needs >= 5 points).
    """
    sec = section(params)
    camera = _camera(sec)
    source = points.attrs.get("source", "<points>")
    pts = points.reset_index(drop=True)
    check_geometry(pts[["u", "v"]].to_numpy(float), pts[["x", "y"]].to_numpy(float),
                   pts["point_id"].tolist(), source, float(sec["collinear_tol"]))
    if sec.get("image_size"):
        w, h = sec["image_size"]
        u, v = pts["u"].to_numpy(float), pts["v"].to_numpy(float)
        out = (u < 0) | (u > w) | (v < 0) | (v > h)
        if out.any():
            raise CalibrationError(f"{source}: image points outside the {w}x{h} px image: "
                                   f"{', '.join(_ids(pts, out))}")
    und = undistort_px(pts[["u", "v"]].to_numpy(float), camera)
    xy = pts[["x", "y"]].to_numpy(float)
    methods: dict[str, dict] = {}
    Hs: dict[str, np.ndarray] = {}
    for m in sec["methods"]:
        H, info = fit_homography(und, xy, m, sec)
        entry: dict[str, Any] = dict(info)
        if H is None or not np.all(np.isfinite(H)):
            entry.update(rms_m=None, rms_px=None, rms_norm=None, max_m=None)
            methods[m] = entry
            continue
        res = _residuals(H, pts, und, camera, sec)
        H = orient(H, und)
        entry.update(rms_m=_rms(r["err_m"] for r in res), rms_px=_rms(r["err_px"] for r in res),
                     rms_norm=_rms(r["err_norm"] for r in res),
                     max_m=max(r["err_m"] for r in res), H=H.tolist(), residuals=res)
        if loo and len(pts) >= 5:
            entry["loo_rms_m"] = _rms(r["err_m"] for r in _loo(pts, und, m, sec, camera))
        methods[m] = entry
        Hs[m] = H
    if not Hs:
        raise CalibrationError(f"{source}: no fitting method produced a homography "
                               f"({methods})")
    key = sec["select_by"]
    if key not in SELECT_BY:
        raise CalibrationError(f"calibration.select_by: unknown figure {key!r} "
                               f"(known: {', '.join(SELECT_BY)})")
    order = sorted(Hs, key=lambda m: METHODS.index(m))
    score = {m: methods[m][key] if np.isfinite(methods[m][key]) else np.inf for m in order}
    best = min(score.values())
    chosen = next(m for m in order if score[m] <= best * (1 + TIE_REL) + 1e-9)
    H = Hs[chosen]
    wf = dict(points.attrs.get("world_frame") or LocalFrame().to_dict())
    check_pinhole(H, und, sec.get("image_size"), source, float(sec["max_anisotropy"]),
                  wf.get("kind", "local"))
    loo_rows = _loo(pts, und, chosen, sec, camera) if loo else []
    loo_rms = _rms(r["err_m"] for r in loo_rows) if loo_rows else None
    if loo_rms is not None and not np.isfinite(loo_rms):
        loo_rms = None
    vf = variance_factor((r["err_norm"] for r in methods[chosen]["residuals"]),
                         float(sec["sigma_scaling_alpha"]))
    if sec["sigma_scaling"] == "never":
        vf.update(scale=1.0, scaled=False)
    mc_sec = dict(sec, click_sigma_px=float(sec["click_sigma_px"]) * vf["scale"],
                  survey_sigma_m=float(sec["survey_sigma_m"]) * vf["scale"])
    samples = monte_carlo(pts, chosen, H, mc_sec, camera)
    hull = _convex_hull(pts[["u", "v"]].to_numpy(float))
    return Calibration(
        H=H, method=chosen, methods=methods, residuals=methods[chosen]["residuals"],
        rms_m=methods[chosen]["rms_m"], rms_px=methods[chosen]["rms_px"], loo=loo_rows,
        loo_rms_m=loo_rms, world_frame=wf, camera=camera,
        image_size=list(sec["image_size"]) if sec.get("image_size") else None,
        hull_uv=hull,
        uncertainty={"click_sigma_px": float(mc_sec["click_sigma_px"]),
                     "survey_sigma_m": float(mc_sec["survey_sigma_m"]),
                     "stated_click_sigma_px": float(sec["click_sigma_px"]),
                     "stated_survey_sigma_m": float(sec["survey_sigma_m"]),
                     "variance_test": {**vf, "alpha": float(sec["sigma_scaling_alpha"]),
                                       "rule": sec["sigma_scaling"]},
                     "n_monte_carlo": int(sec["n_monte_carlo"]),
                     "n_samples": 0 if samples is None else int(len(samples)),
                     "seed": int(sec["seed"]), "method": chosen},
        H_samples=samples)

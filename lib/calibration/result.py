"""The fitted road-plane calibration, :class:`Calibration`: image <-> world projection (with the
lens model), the control points' convex hull, Jacobian and covariance of projected positions,
and ``calibration.json`` IO."""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np
import pandas as pd

from .. import provenance
from ..geodesy import LocalFrame
from .errors import CalibrationError, CalibrationWarning
from .homography import apply_h, jacobian, orient
from .lens import distort_px, undistort_px
from .uncertainty import projected_covariance


def _nan_to_none(o):
    """Nested lists / dicts / arrays as JSON-ready Python values, non-finite floats as None."""
    if isinstance(o, dict):
        return {k: _nan_to_none(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_nan_to_none(v) for v in o]
    if isinstance(o, np.ndarray):
        return _nan_to_none(o.tolist())
    if isinstance(o, (float, np.floating)):
        return None if not np.isfinite(o) else float(o)
    if isinstance(o, np.integer):
        return int(o)
    return o


def _none_to_nan(a) -> np.ndarray:
    """A (nested) list with None entries as a float array with NaN."""
    return np.array([[np.nan if v is None else v for v in row] for row in a], dtype=float) \
        if len(a) and isinstance(a[0], (list, tuple)) else \
        np.array([np.nan if v is None else v for v in a], dtype=float)


@dataclass
class Calibration:
    """A fitted road-plane calibration.

    Attributes
    ----------
    H : ndarray (3,3)
        Image -> world homography; applies to undistorted pixels when ``camera`` has a
        distortion model, to raw pixels otherwise. Scaled so that ``|H[2,2]| = 1`` and the
        projective denominator is positive on the visible road (see :func:`orient`).
    method : str
        The chosen fitting method. ``methods`` holds every method's summary.
    residuals : list of dict
        Per control point: ``point_id, u, v, x, y, err_x_m, err_y_m, err_m, err_px``.
    loo : list of dict
        Leave-one-out check-point errors (``err_m = None`` when not computable).
    world_frame : dict
        :meth:`lib.geodesy.LocalFrame.to_dict` plus ``origin_source``, ``world_columns``.
    camera : dict or None
        ``{"K": 3x3, "dist": [...]}``.
    hull_uv : ndarray (M,2)
        Convex hull of the control points in raw pixels.
    uncertainty : dict
        ``click_sigma_px, survey_sigma_m, n_monte_carlo, seed``.
    H_samples : ndarray (K,3,3) or None
        Monte-Carlo homographies (stored in the JSON as ``uncertainty.H_samples``).
    lines : dict or None
        ``calibration.source: lines`` only: the fitted camera
        (:meth:`lib.calibration.lines.LineCalibration.to_dict`: parameters, their sigmas and
        covariance, the residual of every segment); ``residuals`` and ``loo`` are then empty
        (no control points) and ``hull_uv`` is the hull of the segments' endpoints.
    """

    H: np.ndarray
    method: str
    methods: dict = field(default_factory=dict)
    residuals: list = field(default_factory=list)
    rms_m: float = float("nan")
    rms_px: float = float("nan")
    loo: list = field(default_factory=list)
    loo_rms_m: float | None = None
    world_frame: dict = field(default_factory=lambda: LocalFrame().to_dict())
    camera: dict | None = None
    image_size: list | None = None
    hull_uv: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    uncertainty: dict = field(default_factory=dict)
    H_samples: np.ndarray | None = None
    provenance: dict | None = None
    lines: dict | None = None

    # -- geometry -------------------------------------------------------------------------
    @property
    def H_inv(self) -> np.ndarray:
        """World -> (undistorted) image homography (scaled by a positive factor, so that
        ``w > 0`` for world points on the visible side of the horizon)."""
        Hi = np.linalg.inv(self.H)
        s = abs(Hi[2, 2]) if abs(Hi[2, 2]) > 1e-12 * np.abs(Hi).max() else np.linalg.norm(Hi)
        return Hi / s

    @property
    def H_image_to_world(self) -> np.ndarray:
        """Alias of :attr:`H` (the name used in ``calibration.json``)."""
        return self.H

    @property
    def H_world_to_image(self) -> np.ndarray:
        """Alias of :attr:`H_inv` (the name used in ``calibration.json``)."""
        return self.H_inv

    @property
    def frame(self) -> LocalFrame:
        """The world frame as a :class:`lib.geodesy.LocalFrame`."""
        return LocalFrame.from_dict(self.world_frame)

    def image_to_world(self, uv, warn: bool = True) -> np.ndarray:
        """Project image points (raw px, (N,2)) to the road plane (m, (N,2)).

        Points beyond the horizon give NaN. With ``warn`` a :class:`CalibrationWarning` is
        issued for points outside the control points' convex hull (extrapolation).
        """
        uv = np.asarray(uv, float).reshape(-1, 2)
        xy, w = apply_h(self.H, undistort_px(uv, self.camera))
        beyond = ~(w > 0)
        xy[beyond] = np.nan
        if warn:
            self._warn_hull(uv, beyond)
        return xy

    def world_to_image(self, xy) -> np.ndarray:
        """Road-plane points (m, (N,2)) -> raw image pixels (N,2) (NaN behind the camera)."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        uv, w = apply_h(self.H_inv, xy)
        bad = ~np.isfinite(uv).all(1) | ~(w > 0)
        uv[bad] = np.nan
        out = distort_px(np.where(bad[:, None], 0.0, uv), self.camera)
        out[bad] = np.nan
        return out

    def inside_hull(self, uv, margin_px: float = 1e-6) -> np.ndarray:
        """Whether each image point (raw px, (N,2)) lies inside the control points' convex
        hull (boundary included, within ``margin_px``)."""
        uv = np.asarray(uv, float).reshape(-1, 2)
        hull = np.asarray(self.hull_uv, float)
        if len(hull) < 3:
            return np.zeros(len(uv), bool)
        a = hull
        b = np.roll(hull, -1, axis=0)
        e = b - a
        L = np.hypot(e[:, 0], e[:, 1])
        cr = (e[None, :, 0] * (uv[:, None, 1] - a[None, :, 1])
              - e[None, :, 1] * (uv[:, None, 0] - a[None, :, 0])) / L[None, :]
        # hull is counter-clockwise in (u, v) coordinates -> cross >= 0 inside
        return np.all(cr >= -margin_px, axis=1)

    def _warn_hull(self, uv: np.ndarray, beyond: np.ndarray | None = None) -> None:
        """Warn (:class:`CalibrationWarning`) about image points beyond the horizon or outside
        the control points' convex hull."""
        ok = np.isfinite(uv).all(1)
        outside = ok & ~self.inside_hull(uv)
        if beyond is not None and beyond[ok].any():
            warnings.warn(f"{int(beyond[ok].sum())} of {len(uv)} image point(s) lie beyond the "
                          "horizon of the road plane; their world positions are NaN",
                          CalibrationWarning, stacklevel=3)
        if outside.any():
            warnings.warn(f"{int(outside.sum())} of {len(uv)} image point(s) lie outside the "
                          "convex hull of the control points: extrapolated, larger and less "
                          "reliable errors", CalibrationWarning, stacklevel=3)

    def jacobian(self, uv) -> np.ndarray:
        """d(x,y)/d(u,v) at raw image points, (N,2,2) metres per pixel (includes the lens
        model by finite differences when there is one)."""
        uv = np.asarray(uv, float).reshape(-1, 2)
        if not self.camera or not self.camera.get("dist"):
            return jacobian(self.H, uv)
        h = 0.5
        J = np.empty((len(uv), 2, 2))
        for k in range(2):
            d = np.zeros(2)
            d[k] = h
            J[:, :, k] = (self.image_to_world(uv + d, warn=False)
                          - self.image_to_world(uv - d, warn=False)) / (2 * h)
        return J

    def covariance(self, uv, point_sigma_px: float = 0.0, warn: bool = True) -> np.ndarray:
        """Covariance of the projected world position of image points, (N,2,2) m^2.

        From the Monte-Carlo homography samples (calibration uncertainty from the click and
        survey errors; :func:`lib.calibration.uncertainty.projected_covariance`).
        ``point_sigma_px`` adds the first-order effect of an isotropic error of the projected
        point itself (e.g. a detector's box jitter), ``sigma^2 J J^T``.
        Without samples (``n_monte_carlo = 0``) the calibration part is zero.
        """
        uv = np.asarray(uv, float).reshape(-1, 2)
        if warn:
            self._warn_hull(uv)
        cov = projected_covariance(self.H_samples, uv, self.camera)
        if point_sigma_px > 0:
            J = self.jacobian(uv)
            cov = cov + point_sigma_px ** 2 * np.einsum("nik,njk->nij", J, J)
        return cov

    def sigma_m(self, uv, point_sigma_px: float = 0.0) -> np.ndarray:
        """1-sigma ellipse semi-axes (N,2) metres (major, minor) at image points."""
        ev = np.linalg.eigvalsh(self.covariance(uv, point_sigma_px, warn=False))
        return np.sqrt(np.clip(ev[:, ::-1], 0, None))

    # -- IO -------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """The ``calibration.json`` content (contract in docs/architecture.md)."""
        unc = dict(self.uncertainty)
        if self.H_samples is not None:
            unc["H_samples"] = self.H_samples.reshape(len(self.H_samples), 9).tolist()
        d = {
            "H_image_to_world": self.H.tolist(),
            "H_world_to_image": self.H_inv.tolist(),
            "sign_convention": "w > 0 on the visible side of the horizon for both matrices",
            "pixel_model": ("undistorted pixels (cv2.undistortPointsIter with P=K)"
                            if self.camera and self.camera.get("dist") else "raw pixels"),
            "method": self.method,
            "methods": self.methods,
            "residuals": self.residuals,
            "rms_m": self.rms_m,
            "rms_px": self.rms_px,
            "loo_rms_m": self.loo_rms_m,
            "loo": self.loo,
            "world_frame": self.world_frame,
            "camera": self.camera,
            "image_size": self.image_size,
            "hull_uv": np.asarray(self.hull_uv).tolist(),
            "uncertainty": unc,
            "provenance": self.provenance,
        }
        if self.lines is not None:
            d["lines"] = self.lines
        return _nan_to_none(d)

    @classmethod
    def from_dict(cls, d: Mapping, source: str = "<calibration>") -> "Calibration":
        """Inverse of :meth:`to_dict`."""
        try:
            H = np.asarray(d["H_image_to_world"], float)
            if H.shape != (3, 3):
                raise ValueError("H_image_to_world is not 3x3")
            res = list(d.get("residuals") or [])
            if res:
                uv = _none_to_nan([[r["u"], r["v"]] for r in res])
                H = orient(H, undistort_px(uv, d.get("camera")))
            unc = dict(d.get("uncertainty") or {})
            S = unc.pop("H_samples", None)
            samples = np.asarray(S, float).reshape(-1, 3, 3) if S else None
            return cls(H=H, method=d["method"], methods=dict(d.get("methods") or {}),
                       residuals=list(d.get("residuals") or []),
                       rms_m=float(d["rms_m"]) if d.get("rms_m") is not None else float("nan"),
                       rms_px=float(d["rms_px"]) if d.get("rms_px") is not None else float("nan"),
                       loo=list(d.get("loo") or []), loo_rms_m=d.get("loo_rms_m"),
                       world_frame=dict(d.get("world_frame") or LocalFrame().to_dict()),
                       camera=d.get("camera"), image_size=d.get("image_size"),
                       hull_uv=np.asarray(d.get("hull_uv") or np.zeros((0, 2)), float),
                       uncertainty=unc, H_samples=samples, provenance=d.get("provenance"),
                       lines=d.get("lines"))
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"{source}: not a valid calibration file: {exc!r}") from exc

    def save(self, path: str | os.PathLike) -> Path:
        """Write ``calibration.json`` atomically (``lib.provenance.write_json``)."""
        return provenance.write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Calibration":
        """Read ``calibration.json``."""
        import json

        p = Path(path)
        if not p.is_file():
            raise CalibrationError(f"{path}: calibration file not found (run the "
                                   "10-calibrate-camera stage)")
        with open(p, encoding="utf-8") as f:
            try:
                d = json.load(f)
            except json.JSONDecodeError as exc:
                raise CalibrationError(f"{path}: not valid JSON: {exc}") from exc
        return cls.from_dict(d, source=str(path))

    def residual_table(self) -> pd.DataFrame:
        """Residuals of the chosen method as a DataFrame."""
        return pd.DataFrame(self.residuals)

    def methods_table(self) -> pd.DataFrame:
        """One row per method: rms_m, rms_px, rms_norm, max_m, loo_rms_m, chosen."""
        rows = []
        for name, m in self.methods.items():
            r = {"method": name}
            r.update({k: v for k, v in m.items() if k != "residuals"})
            r["chosen"] = name == self.method
            rows.append(r)
        return pd.DataFrame(rows).set_index("method")

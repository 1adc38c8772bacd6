"""Road-plane homography primitives and fitting methods: applying ``H`` (image px -> world m),
normalisation and orientation, the Hartley-normalised DLT, refinement by the geometric error in
metres or by maximum likelihood under the click / survey noise model, Jacobians, and
:func:`fit_homography`, one fit by method name."""
from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from .errors import CalibrationError
from .params import METHODS, section


def apply_h(H: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply a homography to ``pts`` (N,2); returns ``(out (N,2), w (N,))`` with ``w`` the
    projective denominator (its sign tells which side of the horizon a point is on)."""
    pts = np.asarray(pts, float).reshape(-1, 2)
    q = pts @ H[:, :2].T + H[:, 2]
    w = q[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return q[:, :2] / w[:, None], w


def _norm_h(H: np.ndarray) -> np.ndarray:
    """``H`` scaled to ``H[2,2] = 1`` (to unit Frobenius norm when ``H[2,2]`` is ~0)."""
    H = np.asarray(H, float)
    if abs(H[2, 2]) > 1e-12 * np.abs(H).max():
        return H / H[2, 2]
    return H / np.linalg.norm(H)


def orient(H: np.ndarray, src: np.ndarray) -> np.ndarray:
    """Scale ``H`` so that ``|H[2,2]| = 1`` and the projective denominator ``w`` is positive
    at the points ``src`` (N,2): then ``w > 0`` marks the visible side of the horizon, and
    ``inv(H)`` scaled by a positive factor has the same property for world points."""
    H = np.asarray(H, float)
    s = abs(H[2, 2]) if abs(H[2, 2]) > 1e-12 * np.abs(H).max() else np.linalg.norm(H)
    H = H / s
    _, w = apply_h(H, src)
    return -H if np.nanmedian(w) < 0 else H


def hartley(pts: np.ndarray) -> np.ndarray:
    """Hartley normalisation: similarity T moving the centroid to 0 and the mean distance
    from it to sqrt(2)."""
    c = pts.mean(0)
    d = np.mean(np.linalg.norm(pts - c, axis=1))
    s = math.sqrt(2) / d if d > 0 else 1.0
    return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])


def dlt(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Normalised DLT: ``H`` with ``dst ~ H src`` from >= 4 correspondences (N,2).

    Both point sets are Hartley-normalised, the 2N x 9 system solved by SVD (right singular
    vector of the smallest singular value), and the normalisation undone.
    """
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    Ts, Td = hartley(src), hartley(dst)
    s = src @ Ts[:2, :2].T + Ts[:2, 2]
    d = dst @ Td[:2, :2].T + Td[:2, 2]
    n = len(s)
    A = np.zeros((2 * n, 9))
    A[0::2, 0:2] = s
    A[0::2, 2] = 1
    A[0::2, 6:8] = -d[:, :1] * s
    A[0::2, 8] = -d[:, 0]
    A[1::2, 3:5] = s
    A[1::2, 5] = 1
    A[1::2, 6:8] = -d[:, 1:2] * s
    A[1::2, 8] = -d[:, 1]
    _, _, Vt = np.linalg.svd(A)
    Hn = Vt[-1].reshape(3, 3)
    return _norm_h(np.linalg.inv(Td) @ Hn @ Ts)


def refine(H0: np.ndarray, src: np.ndarray, dst: np.ndarray, symmetric: bool = False
           ) -> np.ndarray:
    """Refine ``H0`` (src -> dst) by minimising the geometric error in dst units (metres on
    the road plane) with ``scipy.optimize.least_squares``.

    ``H`` is parametrised by 8 entries in Hartley-normalised coordinates (the 9th fixed at 1,
    which is safe because the normalised centroid never maps to infinity for a valid
    calibration). With ``symmetric`` the image-side errors, converted to metres by the local
    scale ``sqrt|det J|`` of ``H0`` at each point, are added.
    """
    from scipy.optimize import least_squares

    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    Ts, Td = hartley(src), hartley(dst)
    Hn0 = Td @ H0 @ np.linalg.inv(Ts)
    if abs(Hn0[2, 2]) < 1e-9 * np.abs(Hn0).max():
        return _norm_h(H0)
    Hn0 = Hn0 / Hn0[2, 2]
    Tdi = np.linalg.inv(Td)
    scale = None
    if symmetric:
        scale = np.sqrt(np.abs(_jac_det(H0, src)))

    def unpack(p):
        return Tdi @ np.append(p, 1.0).reshape(3, 3) @ Ts

    def resid(p):
        H = unpack(p)
        pred, _ = apply_h(H, src)
        r = (pred - dst).ravel()
        if symmetric:
            try:
                back, _ = apply_h(np.linalg.inv(H), dst)
            except np.linalg.LinAlgError:
                back = np.full_like(src, 1e6)
            r = np.concatenate([r, ((back - src) * scale[:, None]).ravel()])
        return np.where(np.isfinite(r), r, 1e6)

    p0 = Hn0.ravel()[:8]
    method = "lm" if 2 * len(src) >= 8 else "trf"
    res = least_squares(resid, p0, method=method, xtol=1e-15, ftol=1e-15, gtol=1e-15,
                        max_nfev=2000)
    return _norm_h(unpack(res.x))


def normalised_residuals(H: np.ndarray, src: np.ndarray, dst: np.ndarray, click_sigma_px: float,
                         survey_sigma_m: float) -> np.ndarray:
    """Whitened residuals (N,2) of control points under ``H`` (image -> world).

    ``r_i = L_i^-1 (uv_i - H^-1(xy_i))`` with ``L_i L_i^T = s_px^2 I + s_m^2 J_i J_i^T``: the
    pixel residual of each surveyed point mapped into the image, divided by its standard
    deviation under the noise model (click error ``click_sigma_px`` per pixel axis, survey
    error ``survey_sigma_m`` per world axis propagated by the Jacobian ``J_i``, px/m). Their
    squared norm is the Mahalanobis distance of Hartley & Zisserman (2004), sec. 4.2.6, and
    ``sum |r_i|^2`` is the negative log-likelihood that :func:`refine_ml` minimises. With
    both sigmas 0 the residuals are plain pixels (``click_sigma_px`` taken as 1).
    """
    sp, sw = float(click_sigma_px), float(survey_sigma_m)
    if sp <= 0 and sw <= 0:
        sp = 1.0
    try:
        G = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return np.full(np.shape(src), np.inf)
    dst = np.asarray(dst, float)
    pred, _ = apply_h(G, dst)
    J = jacobian(G, dst)                                 # d(u,v)/d(x,y), px/m
    r = np.asarray(src, float) - pred
    cov = sp ** 2 * np.eye(2) + sw ** 2 * (J @ J.transpose(0, 2, 1))
    cov = cov + 1e-12 * np.eye(2)
    try:
        L = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        return np.full(r.shape, np.inf)
    return np.linalg.solve(L, r[..., None])[..., 0]


def refine_ml(H0: np.ndarray, src: np.ndarray, dst: np.ndarray, click_sigma_px: float,
              survey_sigma_m: float) -> np.ndarray:
    """Maximum-likelihood ``H`` (src = image px -> dst = world m) under the noise model of
    :func:`normalised_residuals`, refined from ``H0`` with ``scipy.optimize.least_squares``.

    The world -> image map is parametrised by 8 entries in Hartley-normalised coordinates
    (9th fixed at 1). Unlike :func:`refine`, which minimises the error in metres and so lets
    the far points' click noise (decimetres per pixel) dominate, every point here counts by
    its own precision.
    """
    from scipy.optimize import least_squares

    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    Ts, Td = hartley(src), hartley(dst)
    try:
        Gn0 = Ts @ np.linalg.inv(H0) @ np.linalg.inv(Td)
    except np.linalg.LinAlgError:
        return _norm_h(H0)
    if abs(Gn0[2, 2]) < 1e-9 * np.abs(Gn0).max():
        return _norm_h(H0)
    Gn0 = Gn0 / Gn0[2, 2]
    Tsi = np.linalg.inv(Ts)

    def unpack(p):
        return np.linalg.inv(Tsi @ np.append(p, 1.0).reshape(3, 3) @ Td)

    def resid(p):
        try:
            r = normalised_residuals(unpack(p), src, dst, click_sigma_px, survey_sigma_m).ravel()
        except np.linalg.LinAlgError:
            return np.full(2 * len(src), 1e6)
        return np.where(np.isfinite(r), r, 1e6)

    method = "lm" if 2 * len(src) >= 8 else "trf"
    res = least_squares(resid, Gn0.ravel()[:8], method=method, xtol=1e-15, ftol=1e-15,
                        gtol=1e-15, max_nfev=2000)
    return _norm_h(unpack(res.x))


def _jac_det(H: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Determinant of the 2x2 Jacobian d(world)/d(uv) of ``H`` at each point (m^2/px^2)."""
    J = jacobian(H, uv)
    return J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]


def jacobian(H: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Jacobian d(x,y)/d(u,v) of ``H`` at each point, shape (N,2,2), metres per pixel."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    q = uv @ H[:, :2].T + H[:, 2]
    w = q[:, 2]
    x = q[:, 0] / w
    y = q[:, 1] / w
    J = np.empty((len(uv), 2, 2))
    J[:, 0, 0] = (H[0, 0] - x * H[2, 0]) / w
    J[:, 0, 1] = (H[0, 1] - x * H[2, 1]) / w
    J[:, 1, 0] = (H[1, 0] - y * H[2, 0]) / w
    J[:, 1, 1] = (H[1, 1] - y * H[2, 1]) / w
    return J


def fit_homography(src: np.ndarray, dst: np.ndarray, method: str, params: Mapping | None = None,
                   H0: np.ndarray | None = None, rng_seed: int | None = None
                   ) -> tuple[np.ndarray | None, dict]:
    """Fit ``dst ~ H src`` by one method.

    Parameters
    ----------
    src, dst : ndarray (N,2)
        Image points (undistorted px) and world points (m).
    method : str
        One of :data:`METHODS`.
    params : dict
        Calibration section (``ransac_reproj_threshold_m``, ``refine_symmetric``, ``seed``;
        ``click_sigma_px``, ``survey_sigma_m`` for ``ml``).
    H0 : ndarray, optional
        Start for ``dlt_refined`` and ``ml`` (default: the normalised DLT).
    rng_seed : int, optional
        Seed for OpenCV's RANSAC/LMEDS sampling (``cv2.setRNGSeed``).

    Returns
    -------
    (H or None, info)
        ``H`` normalised to ``H[2,2] = 1``; ``info`` may hold ``n_inliers``/``error``.
    """
    import cv2

    sec = section(params)
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    info: dict[str, Any] = {}
    if method in ("lsq", "ransac", "lmeds"):
        flag = {"lsq": 0, "ransac": cv2.RANSAC, "lmeds": cv2.LMEDS}[method]
        cv2.setRNGSeed(int(sec["seed"] if rng_seed is None else rng_seed))
        kw = {}
        if method == "ransac":
            kw = {"ransacReprojThreshold": float(sec["ransac_reproj_threshold_m"]),
                  "maxIters": 2000, "confidence": 0.999}
        try:
            H, mask = cv2.findHomography(src.reshape(-1, 1, 2), dst.reshape(-1, 1, 2), flag, **kw)
        except cv2.error as exc:
            return None, {"error": f"cv2.findHomography failed: {exc}"}
        if H is None:
            return None, {"error": "cv2.findHomography returned no solution"}
        if mask is not None and method != "lsq":
            info["n_inliers"] = int(np.count_nonzero(mask))
        return _norm_h(H), info
    if method == "dlt":
        return dlt(src, dst), info
    if method == "dlt_refined":
        start = dlt(src, dst) if H0 is None else np.asarray(H0, float)
        return refine(start, src, dst, bool(sec["refine_symmetric"])), info
    if method == "ml":
        start = dlt(src, dst) if H0 is None else np.asarray(H0, float)
        return refine_ml(start, src, dst, float(sec["click_sigma_px"]),
                         float(sec["survey_sigma_m"])), info
    raise CalibrationError(f"calibration.methods: unknown method {method!r} "
                           f"(known: {', '.join(METHODS)})")

"""Whether a fitted image-to-road homography can come from a pinhole camera above the road:
mirrored view, horizon below the points, anisotropy no focal length explains."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .errors import CalibrationError
from .homography import _jac_det


def pinhole_check(H: np.ndarray, uv: np.ndarray, image_size: Sequence[int] | None = None
                  ) -> dict:
    """How well an image-to-road homography fits a pinhole camera above the road plane.

    A camera with square pixels, focal length ``f`` (px) and principal point ``c`` (the image
    centre; the control points' bounding-box centre when the image size is unknown) maps the
    road plane by ``G = H^-1 = s K [r1 r2 t]`` with ``K = [[f, 0, cx], [0, f, cy], [0, 0, 1]]``
    and orthonormal ``r1, r2``. With ``g_i`` the columns of ``T G`` (``T`` shifts ``c`` to the
    origin), ``q_i = (g_1i / f, g_2i / f, g_3i)`` must satisfy

    .. math::  |q_1| = |q_2|, \\qquad q_1 \\cdot q_2 = 0 .                               (1)

    The anisotropy is ``min_f max(| |q_1| / |q_2| - 1 |, |cos angle(q_1, q_2)|)`` over ``f`` in
    0.1-20 image widths (0 for a perfect camera). A world stretched along or across the
    viewing direction is indistinguishable from another focal length and tilt (anisotropy
    ~0); an oblique stretch is not (a 1.2x stretch at 30-60 deg to the view: ~0.16). The image's v axis points down and the world frame (ENU, UTM, local x/y) is
    right-handed, so a camera above the road sees it *mirrored* in neither image axis: the
    Jacobian ``d(x, y) / d(u, v)`` has a negative determinant at every point; a positive one means
    a mirrored world (x and y swapped, e.g. latitude and longitude exchanged). The horizon is
    the image line ``w(u, v) = h_31 u + h_32 v + h_33 = 0``; points see the road only on the
    side where ``w`` has their sign, and that side must be *below* the horizon (``v`` larger).

    Parameters
    ----------
    H : ndarray, shape (3, 3)
        Image (px, undistorted) to road plane (m).
    uv : ndarray, shape (N, 2)
        Control points in the image, px.
    image_size : (width, height), optional
        Pixels.

    Returns
    -------
    dict
        ``mirrored`` (bool), ``horizon_below`` (bool: the horizon crosses the image below the
        points), ``anisotropy`` (dimensionless), ``focal_px`` (the best ``f``).
    """
    uv = np.asarray(uv, float).reshape(-1, 2)
    det = _jac_det(H, uv)
    if image_size:
        w, h = float(image_size[0]), float(image_size[1])
        c = np.array([w / 2, h / 2])
    else:
        lo, hi = uv.min(0), uv.max(0)
        c, w = (lo + hi) / 2, float(max(hi - lo))
    T = np.array([[1.0, 0.0, -c[0]], [0.0, 1.0, -c[1]], [0.0, 0.0, 1.0]])
    G = T @ np.linalg.inv(H)
    f = np.geomspace(0.1 * w, 20.0 * w, 600)[:, None]
    q1 = np.c_[G[0, 0] / f, G[1, 0] / f, np.full_like(f, G[2, 0])]
    q2 = np.c_[G[0, 1] / f, G[1, 1] / f, np.full_like(f, G[2, 1])]
    n1, n2 = np.linalg.norm(q1, axis=1), np.linalg.norm(q2, axis=1)
    a = np.maximum(np.abs(n1 / n2 - 1.0), np.abs((q1 * q2).sum(1)) / (n1 * n2))
    k = int(np.argmin(a))
    wpt = uv @ H[2, :2] + H[2, 2]
    # moving down the image (v up) from the points towards w = 0 reaches the horizon below them
    below = bool(np.median(np.sign(wpt)) * H[2, 1] < 0)
    if below and image_size:
        # only when that horizon crosses the image (a camera looking up at the road's underside)
        v_h = -(H[2, 0] * uv[:, 0] + H[2, 2]) / H[2, 1] if H[2, 1] != 0 else np.inf
        below = bool(np.all(np.asarray(v_h) <= 2.0 * float(image_size[1])))
    return {"mirrored": bool(np.all(det > 0)), "horizon_below": below,
            "anisotropy": float(a[k]), "focal_px": float(f[k, 0])}


def check_pinhole(H: np.ndarray, uv: np.ndarray, image_size: Sequence[int] | None, source: str,
                  max_anisotropy: float, world_kind: str = "enu") -> dict:
    """Raise :class:`CalibrationError` when ``H`` cannot come from a camera above the road.

    See :func:`pinhole_check`. A mirrored view is an error for world frames whose handedness
    is known (``world_kind`` ``enu``: from latitude / longitude; ``projected``: easting /
    northing); a ``local`` x/y frame may be left-handed (some surveyors' and cadastral frames
    are), so there it is allowed. ``max_anisotropy`` 0 turns the anisotropy test off. Returns
    the check's figures.
    """
    chk = pinhole_check(H, uv, image_size)
    hint = ("check the world columns of the control points: are x and y (or e and n, lat and "
            "lon) swapped, or the points given in another order than their image clicks?")
    if chk["mirrored"] and world_kind != "local":
        raise CalibrationError(f"{source}: the fitted homography sees the road mirrored, which "
                               f"no camera above the road does; {hint}")
    if chk["horizon_below"]:
        raise CalibrationError(f"{source}: the fitted homography puts the horizon below the "
                               f"control points (the camera would look up at the road); {hint}")
    if max_anisotropy > 0 and chk["anisotropy"] > max_anisotropy:
        raise CalibrationError(
            f"{source}: the fitted homography stretches the road by "
            f"{100 * chk['anisotropy']:.0f} % in one direction more than a pinhole camera can "
            f"(calibration.max_anisotropy {max_anisotropy:g}); {hint} (or raise "
            "calibration.max_anisotropy for a strongly distorted or cropped image)")
    return chk

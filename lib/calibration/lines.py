"""Calibration without a survey: a pinhole camera over a planar road fitted to image lines
along and across the road, segments of known length and (optionally) points of known world
position.

Model
-----
World frame: x along the road (towards the vanishing point of the ``along`` lines), y across
(left of +x travel), z up, metres; the road is the plane z = 0. The camera is a pinhole with
square pixels, focal length ``f`` (px), principal point ``(cx, cy)`` (px; the image centre
unless fitted), centre ``C = (x0, y0, h)`` (m; ``x0 = y0 = 0`` -- the world origin under the
camera -- unless points of known world position are given) and orientation from ``pan``
(yaw of the optical axis from +x, about z), ``tilt`` (down from the horizon) and ``roll``
(about the optical axis), the convention of :meth:`lib.camera.PinholeCamera.from_spec`::

    fwd   = (cos pan cos tilt, sin pan cos tilt, -sin tilt)                          (1)
    right0 = fwd x z / |fwd x z|,  down0 = fwd x right0
    right = cos roll right0 + sin roll down0,  down = -sin roll right0 + cos roll down0
    R = [right; down; fwd]  (rows; world -> camera),  K = [[f, 0, cx], [0, f, cy], [0, 0, 1]]

A road point ``X = (x, y, 0)`` is imaged at ``u ~ K R (X - C)``, so the road plane maps to the
image by the homography (Hartley & Zisserman 2004, eq. 8.1 restricted to z = 0)::

    G = K [r1, r2, -R C]        (world m -> image px; r1, r2 the first two columns of R)  (2)
    H_image_to_world = G^-1 / (G^-1)[2, 2]                                              (3)

and the vanishing points of the road directions are ``v1 ~ K r1`` (along) and ``v2 ~ K r2``
(across).

Constraints and residuals (each divided by its standard deviation: every residual is a
number of sigmas, ``N(0, 1)`` when the sigmas are right)
--------------------------------------------------------------------------------------
``along`` / ``across`` segment ``(p1, p2)`` (px) with click sigma ``sigma_px`` per endpoint:
its back-projection onto the road is parallel to x / to y, i.e. the image segment passes
through ``v1`` / ``v2``. With ``l = m x v`` the image line through the segment's midpoint
``m`` and the vanishing point ``v`` (homogeneous)::

    d = (l . p1) / sqrt(l_1^2 + l_2^2)       (px; signed distance of p1 from l, = -d for p2)  (4)
    r = sqrt(2) d / sigma_px                                                             (5)

(the endpoints' perpendicular click errors ``e1, e2 ~ N(0, sigma_px^2)`` give ``d ~ (e1 - e2)
/ 2``, variance ``sigma_px^2 / 2``; one residual and one degree of freedom per segment).

``length`` segment with known length ``L`` (m), sigma ``sigma_m``: the back-projected length
``L^ = |H p2 - H p1|`` (eq. 3, m) gives::

    sigma^2 = sigma_m^2 + sigma_px^2 (|dL^/dp1|^2 + |dL^/dp2|^2)                        (6)
    r = (L^ - L) / sigma                                                                 (7)

(the clicks' pixel error propagated to metres, evaluated at the start values and refreshed
once after a first fit, so a far segment whose pixel is decimetres weighs less). A length
with ``direction`` ``along`` / ``across`` (BrnoCompSpeed's ``toVP1`` True / False) adds the
direction residual (5) of that segment.

``point`` of known world position ``(x, y)`` (m), sigma ``sigma_m`` per coordinate: the
back-projection ``H p`` minus ``(x, y)``, whitened by ``sigma_m^2 I + sigma_px^2 J J^T``
(``J = d(H p)/dp``; two residuals). Points free the camera's ``x0, y0``; their world frame
must have x along the road (the ``along`` direction).

Fit, covariance and errors
--------------------------
The parameters ``f, tilt, roll, pan, h`` (+ ``cx, cy`` with ``free_principal_point``, + ``x0,
y0`` with points) minimise ``sum r^2`` (``scipy.optimize.least_squares``, trust region
reflective with ``f, h > 0``). Starting values: ``v1`` the least-squares intersection of the
along-direction segments (the unit null vector of their stacked homogeneous lines), ``v2``
that of the across-direction segments when there are >= 2 of them; then ``f`` from the
orthogonality of the two directions (eq. 1 of :mod:`lib.calibration.vanishing`) and the
rotation from ``K^-1 v1, K^-1 v2``; without across information (or when that start fails or
ends with ``chi2 > 4 dof``) several focal guesses (:data:`FOCAL_GUESSES`, 0.5 ... 4 image
widths), each with the rotation from ``v1`` and roll 0 and, when ``v2`` exists, from ``v1``
and ``v2`` (the start that works when ``v1`` is near infinity: a camera looking across the
road, where eq. 1 gives no focal length); the lowest cost is kept; ``h``
from the median ratio of the known to the back-projected lengths (lengths scale with ``h``).

With ``J`` the Jacobian of the normalised residuals at the solution (``n`` residuals, ``p``
parameters, ``chi2 = sum r^2``, ``dof = n - p``)::

    Cov_apriori = (J^T J)^-1                                                            (8)
    s0^2 = chi2 / dof             (a-posteriori variance factor)                         (9)
    Cov = Cov_apriori max(1, s0^2)                                                      (10)

i.e. the covariance is inflated when the chi-square says the sigmas were too optimistic,
never deflated; both are reported. A parameter the constraints cannot determine (with the
Jacobian's columns scaled to unit norm, a smallest singular value below ``RANK_TOL`` times the
largest; the parameters named are the large components of its singular vector) raises :class:`CalibrationError` naming the parameter and the
missing constraint; so do missing inputs checked before the fit (no along direction, no
length and no point: the scale), a segment outside the image, bad cells. A residual beyond
``max_residual`` sigmas is a :class:`CalibrationWarning` (or, with ``contradiction="raise"``,
an error) naming the constraint id.

Lens distortion (``distortion="k1"`` or ``"k1k2"``; plumb-line)
-----------------------------------------------------------------
The radial model of :class:`lib.camera.PinholeCamera` (OpenCV's ``k1, k2`` with ``p1 = p2 =
k3 = 0``) on normalised coordinates ``x = (u - cx) / f``::

    x_d = x (1 + k1 r^2 + k2 r^4),   r^2 = |x|^2                                        (11)

Every raw pixel is undistorted (eq. 11 inverted, :func:`undistort`) with the current
``f, cx, cy, k1, k2`` before the residuals (4)-(7) are taken, so ``k1, k2`` are fitted with the
rest. What determines them is straightness: a road line imaged through a distorting lens is
curved, so a line should be given as a ``points`` polyline (several clicks along it); its
residual is each point's distance to the line through its centroid and the vanishing point::

    d_i = (l . p_i) / sqrt(l_1^2 + l_2^2),  l = m x v,  r_i = d_i / sigma_px             (12)

(``m`` the centroid of the undistorted points; one degree of freedom per polyline goes to it).
The fit starts with ``k1 = k2 = 0``.
Without distortion a polyline is just a better-determined line. ``H_image_to_world`` then
maps undistorted pixels; :meth:`LineCalibration.image_to_world` undistorts first.

Monte-Carlo homographies with a fitted lens. A consumer of ``H_samples`` undistorts with the
fitted lens and then applies each draw ``H_k``, so a draw ``x_k`` of the parameters whose
``k1, k2`` differ from the fit would lose the lens's share of the uncertainty if ``H_k`` were
just :func:`homography_from_params` of ``x_k``. Instead each draw is the homography that best
carries the fitted-lens pixels to the draw's own road positions over a grid ``u_i`` of raw
pixels in the measured region (:meth:`LineCalibration.homography_samples`)::

    H_k = argmin_H sum_i | H(und(u_i; x)) - W(u_i; x_k) |^2                              (13)

(``und`` eq. 11 inverted with the fitted lens, ``W`` the road position of a raw pixel under a
parameter vector: its own undistortion, then its own homography; normalised DLT). A change of
``k1`` is not a homography, so this is the draw's best homography over the region; without a
fitted lens ``H_k`` is the draw's own homography exactly.

Not yet modelled: tangential distortion, the road's slope or crown (a single plane), the pan
of a survey frame not aligned with the road.

Input file (CSV, ``#`` comments; one row per constraint)
--------------------------------------------------------
``id, kind, u1, v1, u2, v2, length_m, sigma_m, direction`` and optional ``sigma_px, x_m,
y_m``:

- ``kind``: ``along`` | ``across`` (a line segment; ``length_m``, ``sigma_m`` empty),
  ``length`` (``length_m`` > 0 and ``sigma_m`` > 0 m required), ``point`` (``u1, v1`` the
  pixel, ``x_m, y_m`` its world position, ``sigma_m`` > 0; ``u2, v2`` empty);
- ``direction`` (``length`` only): ``along`` | ``across`` | ``none`` (empty = none);
- ``sigma_px``: click sigma per endpoint (px), default the ``sigma_px`` argument (1 px);
- ``points`` (optional; ``along`` / ``across`` only): more clicks along the same line between
  ``(u1, v1)`` and ``(u2, v2)``, as ``u v; u v; ...`` (px), making the row a polyline
  (eq. 12) -- what a distorted (curved) line needs.
"""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd
from scipy.optimize import least_squares

from .errors import CalibrationError, CalibrationWarning
from .homography import apply_h, dlt

__all__ = ["KINDS", "DIRECTIONS", "DISTORTION", "SEGMENT_COLUMNS", "LineCalibration",
           "camera_rotation", "distort", "fit_lines", "undistort", "homography_from_params", "read_segments", "validate_segments",
           "vanishing_point"]

KINDS = ("along", "across", "length", "point")
DIRECTIONS = ("along", "across", "none")
SEGMENT_COLUMNS = ("id", "kind", "u1", "v1", "u2", "v2", "length_m", "sigma_m", "direction")
OPTIONAL_COLUMNS = ("sigma_px", "x_m", "y_m", "points")
#: Relative smallest singular value of the column-normalised Jacobian below which a
#: parameter counts as undetermined.
RANK_TOL = 1e-6
#: Grid points per side of eq. (13) (Monte-Carlo homographies with a fitted lens).
LENS_GRID = 15
#: Lens models of ``fit_lines(distortion=...)``: the fitted radial coefficients.
DISTORTION = {"none": (), "k1": ("k1",), "k1k2": ("k1", "k2")}
#: Focal-length guesses (image widths) when no across direction gives the focal length.
FOCAL_GUESSES = (0.5, 0.8, 1.2, 2.0, 3.0, 4.0)
_NUM = ("u1", "v1", "u2", "v2", "length_m", "sigma_m", "sigma_px", "x_m", "y_m")


# ----------------------------------------------------------------------------------------
# reading and validating the segments table
# ----------------------------------------------------------------------------------------
def read_segments(path: str | os.PathLike, image_size: Sequence[int] | None = None,
                  sigma_px: float = 1.0) -> pd.DataFrame:
    """Read and validate a segments CSV (format in the module docstring).

    Parameters
    ----------
    path : path-like
        CSV file; ``#`` starts a comment line.
    image_size : (w, h), optional
        Frame size (px): endpoints outside ``[0, w] x [0, h]`` are an error.
    sigma_px : float
        Default click sigma per endpoint (px) where the ``sigma_px`` cell is empty.

    Returns
    -------
    DataFrame
        The validated table (:func:`validate_segments`).

    Raises
    ------
    CalibrationError
        The file is missing or unreadable, or a column / cell is bad (the message names the
        file, the row's id and the field).
    """
    p = Path(path)
    if not p.is_file():
        raise CalibrationError(f"{path}: segments file not found")
    try:
        df = pd.read_csv(p, dtype={"id": str, "kind": str, "direction": str, "points": str},
                         comment="#",
                         skipinitialspace=True, encoding="utf-8-sig")
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: not a readable CSV table: {exc}") from exc
    df.columns = [str(c).strip().lower() for c in df.columns]
    return validate_segments(df, source=str(path), image_size=image_size, sigma_px=sigma_px)


def validate_segments(df: pd.DataFrame | Sequence[Mapping], source: str = "<segments>",
                      image_size: Sequence[int] | None = None,
                      sigma_px: float = 1.0) -> pd.DataFrame:
    """Check a segments table and return it normalised (lower-case kinds, numbers as float,
    ``direction`` filled with ``none``, ``sigma_px`` filled with the default).

    Parameters
    ----------
    df : DataFrame or list of dicts
        Columns :data:`SEGMENT_COLUMNS` (+ optional ``sigma_px, x_m, y_m``); the columns a row
        does not use may be absent or empty.
    source : str
        Named in the error messages (the file).
    image_size : (w, h), optional
        Frame size (px) for the outside-the-image check.
    sigma_px : float
        Default click sigma (px).

    Raises
    ------
    CalibrationError
        Naming ``source``, the id and the field.
    """
    df = pd.DataFrame(df).copy()
    if not len(df):
        raise CalibrationError(f"{source}: no segments")
    for c in ("id", "kind"):
        if c not in df.columns:
            raise CalibrationError(f"{source}: missing column {c!r} (need {', '.join(SEGMENT_COLUMNS)})")
    for c in SEGMENT_COLUMNS + OPTIONAL_COLUMNS:
        if c not in df.columns:
            df[c] = np.nan
    df["id"] = df["id"].astype(str).str.strip()
    dup = df["id"][df["id"].duplicated()].tolist()
    if dup:
        raise CalibrationError(f"{source}: duplicate id(s) {sorted(set(dup))}")
    df["kind"] = df["kind"].astype(str).str.strip().str.lower()
    d = df["direction"].astype(object)
    df["direction"] = [("none" if (x is None or (isinstance(x, float) and np.isnan(x))
                        or str(x).strip() == "") else str(x).strip().lower()) for x in d]
    for c in _NUM:
        vals = []
        for i, x in zip(df["id"], df[c]):
            try:
                vals.append(float(x) if not (x is None or (isinstance(x, str) and not x.strip()))
                            else np.nan)
            except (TypeError, ValueError):
                raise CalibrationError(f"{source}: id {i}: field {c}: {x!r} is not a number") from None
        df[c] = np.asarray(vals, float)
    df["sigma_px"] = df["sigma_px"].fillna(float(sigma_px))
    df["points"] = [_polyline(x, i, source) for i, x in zip(df["id"], df["points"])]
    w, h = (image_size if image_size is not None else (np.inf, np.inf))
    for r in df.itertuples(index=False):
        where = f"{source}: id {r.id}"
        if r.kind not in KINDS:
            raise CalibrationError(f"{where}: field kind: {r.kind!r} is not one of {', '.join(KINDS)}")
        if r.direction not in DIRECTIONS:
            raise CalibrationError(f"{where}: field direction: {r.direction!r} is not one of "
                                   f"{', '.join(DIRECTIONS)}")
        need = ("u1", "v1") if r.kind == "point" else ("u1", "v1", "u2", "v2")
        for c in need:
            if not np.isfinite(getattr(r, c)):
                raise CalibrationError(f"{where}: field {c} is empty (a {r.kind} needs {', '.join(need)})")
        if not (np.isfinite(r.sigma_px) and r.sigma_px > 0):
            raise CalibrationError(f"{where}: field sigma_px must be > 0 px, got {r.sigma_px}")
        for c in need:
            lim = w if c[0] == "u" else h
            x = getattr(r, c)
            if x < 0 or x > lim:
                raise CalibrationError(f"{where}: field {c} = {x:g} px is outside the image "
                                       f"(0..{lim:g} px)")
        if len(r.points):
            if r.kind not in ("along", "across"):
                raise CalibrationError(f"{where}: field points: only along / across lines can be "
                                       f"polylines, not a {r.kind}")
            q = np.asarray(r.points, float)
            bad = (q[:, 0] < 0) | (q[:, 0] > w) | (q[:, 1] < 0) | (q[:, 1] > h)
            if bad.any():
                raise CalibrationError(f"{where}: field points: point {int(np.argmax(bad)) + 1} "
                                       f"({q[bad][0, 0]:g}, {q[bad][0, 1]:g}) px is outside the "
                                       f"image (0..{w:g} x 0..{h:g} px)")
        if r.kind != "point" and np.hypot(r.u2 - r.u1, r.v2 - r.v1) < 1.0:
            raise CalibrationError(f"{where}: the segment is shorter than 1 px (endpoints coincide)")
        if r.kind == "length":
            if not (np.isfinite(r.length_m) and r.length_m > 0):
                raise CalibrationError(f"{where}: field length_m must be > 0 m, got {r.length_m}")
            if not (np.isfinite(r.sigma_m) and r.sigma_m > 0):
                raise CalibrationError(f"{where}: field sigma_m must be > 0 m, got {r.sigma_m}")
        elif r.kind == "point":
            for c in ("x_m", "y_m", "sigma_m"):
                if not np.isfinite(getattr(r, c)):
                    raise CalibrationError(f"{where}: field {c} is empty (a point needs x_m, y_m, sigma_m)")
            if not r.sigma_m > 0:
                raise CalibrationError(f"{where}: field sigma_m must be > 0 m, got {r.sigma_m}")
        else:
            if np.isfinite(r.length_m):
                raise CalibrationError(f"{where}: a {r.kind} line has no length_m; use kind length "
                                       f"with direction {r.kind}")
            if r.direction not in ("none", r.kind):
                raise CalibrationError(f"{where}: field direction {r.direction!r} contradicts kind {r.kind!r}")
    return df.reset_index(drop=True)


def _polyline(x, rid, source: str) -> list:
    """The ``points`` cell ``u v; u v; ...`` as a list of ``[u, v]`` (empty when blank)."""
    if x is None or (isinstance(x, float) and np.isnan(x)):
        return []
    if isinstance(x, (list, tuple, np.ndarray)):
        q = np.asarray(x, float).reshape(-1, 2)
        return q.tolist()
    text = str(x).strip()
    if not text:
        return []
    out = []
    for k, part in enumerate(text.split(";"), 1):
        if not part.strip():
            continue
        try:
            u, v = (float(t) for t in part.replace(",", " ").split())
        except ValueError:
            raise CalibrationError(f"{source}: id {rid}: field points: item {k} {part.strip()!r} "
                                   "is not 'u v' (expected 'u v; u v; ...' in px)") from None
        out.append([u, v])
    return out


# ----------------------------------------------------------------------------------------
# camera model
# ----------------------------------------------------------------------------------------
def camera_rotation(tilt: float, roll: float, pan: float) -> np.ndarray:
    """World -> camera rotation of eq. (1) (angles in radians)."""
    fwd = np.array([np.cos(pan) * np.cos(tilt), np.sin(pan) * np.cos(tilt), -np.sin(tilt)])
    right = np.array([np.sin(pan), -np.cos(pan), 0.0])            # fwd x z / |fwd x z|
    down = np.cross(fwd, right)
    cr, sr = np.cos(roll), np.sin(roll)
    return np.vstack([cr * right + sr * down, -sr * right + cr * down, fwd])


def _angles(R: np.ndarray) -> tuple[float, float, float]:
    """``(tilt, roll, pan)`` (rad) of a rotation of the form (1)."""
    fwd = R[2]
    tilt = float(np.arcsin(np.clip(-fwd[2], -1, 1)))
    pan = float(np.arctan2(fwd[1], fwd[0]))
    r0 = np.array([np.sin(pan), -np.cos(pan), 0.0])
    d0 = np.cross(fwd, r0)
    roll = float(np.arctan2(R[0] @ d0, R[0] @ r0))
    return tilt, roll, pan


def homography_from_params(f: float, tilt: float, roll: float, pan: float, h: float,
                           cx: float, cy: float, x0: float = 0.0, y0: float = 0.0
                           ) -> tuple[np.ndarray, np.ndarray]:
    """``(G, H)``: world (m) -> image (px) and image -> world homographies, eqs. (2)-(3)."""
    R = camera_rotation(tilt, roll, pan)
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    C = np.array([x0, y0, h])
    G = K @ np.column_stack([R[:, 0], R[:, 1], -R @ C])
    H = np.linalg.inv(G)
    return G, H / H[2, 2]


def distort(uv: np.ndarray, f: float, cx: float, cy: float, k1: float = 0.0,
            k2: float = 0.0) -> np.ndarray:
    """Ideal (undistorted) pixels (N, 2) -> raw pixels by the radial model of eq. (11)."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    x = (uv - [cx, cy]) / f
    r2 = np.sum(x * x, axis=1, keepdims=True)
    return x * (1.0 + k1 * r2 + k2 * r2 * r2) * f + [cx, cy]


def undistort(uv: np.ndarray, f: float, cx: float, cy: float, k1: float = 0.0,
              k2: float = 0.0, iterations: int = 12) -> np.ndarray:
    """Raw pixels (N, 2) -> ideal pixels: eq. (11) inverted by Newton's method on the
    radius, ``r_u (1 + k1 r_u^2 + k2 r_u^4) = r_d`` (normalised units), from ``r_u = r_d``,
    kept on the model's monotonic branch (``r_u`` below 0.999 of the fold radius, where
    ``d r_d / d r_u = 1 + 3 k1 r_u^2 + 5 k2 r_u^4`` reaches 0; a raw radius beyond that
    point's image is continued along the tangent there)."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    if not (k1 or k2) or not len(uv):
        return uv.copy()
    xd = (uv - [cx, cy]) / f
    rd = np.hypot(xd[:, 0], xd[:, 1])
    # fold radius: the smallest positive root of 1 + 3 k1 s + 5 k2 s^2 = 0 (s = r_u^2)
    roots = np.roots([5.0 * k2, 3.0 * k1, 1.0]) if k2 else np.array([-1.0 / (3.0 * k1)])
    roots = np.real(roots[np.isreal(roots)])
    roots = roots[roots > 0]
    r_max = 0.999 * np.sqrt(roots.min()) if len(roots) else np.inf
    ru = np.minimum(rd, r_max)
    for _ in range(iterations):
        r2 = ru * ru
        g = ru * (1.0 + k1 * r2 + k2 * r2 * r2) - rd
        dg = 1.0 + 3.0 * k1 * r2 + 5.0 * k2 * r2 * r2
        ru = np.clip(ru - g / np.where(np.abs(dg) > 1e-9, dg, 1e-9), 0.0, r_max)
    if np.isfinite(r_max):
        # beyond the image of r_max: continued along the tangent there (steep, monotonic),
        # so that a radius the model cannot reach keeps pulling the fit back instead of
        # sitting on a flat plateau
        m2 = r_max * r_max
        rd_max = r_max * (1.0 + k1 * m2 + k2 * m2 * m2)
        slope = max(1.0 + 3.0 * k1 * m2 + 5.0 * k2 * m2 * m2, 1e-3)
        ru = np.where(rd > rd_max, r_max + (rd - rd_max) / slope, ru)
    scale = np.where(rd > 0, ru / np.where(rd > 0, rd, 1.0), 1.0)
    return xd * scale[:, None] * f + [cx, cy]


def _to_world(H: np.ndarray, uv: np.ndarray) -> np.ndarray:
    q = np.column_stack([uv, np.ones(len(uv))]) @ H.T
    return q[:, :2] / q[:, 2:3]


def _world_jac(H: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """``d(world)/d(pixel)`` (N, 2, 2) of eq. (3) at pixels ``uv``."""
    q = np.column_stack([uv, np.ones(len(uv))]) @ H.T
    w = q[:, 2]
    xy = q[:, :2] / w[:, None]
    return (H[None, :2, :2] - xy[:, :, None] * H[None, 2:3, :2]) / w[:, None, None]


def vanishing_point(p1: np.ndarray, p2: np.ndarray, scale: float = 1000.0,
                    centre=(0.0, 0.0)) -> np.ndarray:
    """Least-squares intersection (homogeneous 3-vector, in px) of the image lines through
    ``p1[i], p2[i]`` (N, 2) px: the unit null vector of the stacked lines in coordinates
    ``(p - centre) / scale``, each line normalised to a unit normal and weighted by its
    length (a long segment's direction is better known)."""
    c = np.asarray(centre, float)
    a = np.column_stack([(p1 - c) / scale, np.ones(len(p1))])
    b = np.column_stack([(p2 - c) / scale, np.ones(len(p2))])
    L = np.cross(a, b)            # |(l_1, l_2)| = the segment's length: length-weighted lines
    _, _, Vt = np.linalg.svd(L)
    v = Vt[-1]
    T = np.array([[scale, 0, c[0]], [0, scale, c[1]], [0, 0, 1.0]])
    v = T @ v
    return v / np.linalg.norm(v)


# ----------------------------------------------------------------------------------------
# result
# ----------------------------------------------------------------------------------------
@dataclass
class LineCalibration:
    """A camera fitted to lines and lengths (:func:`fit_lines`).

    Attributes
    ----------
    H_image_to_world : (3, 3) ndarray
        Homogeneous pixels -> road-plane metres (x along the road), eq. (3).
    params : dict
        ``focal_px`` (px), ``tilt_deg``, ``roll_deg``, ``pan_deg`` (deg), ``height_m`` (m),
        ``cx_px, cy_px`` (px), ``x0_m, y0_m`` (m).
    param_names : list of str
        Names of the fitted parameters, the order of ``x`` and the covariances.
    x : (p,) ndarray
        Fitted parameter vector (angles in radians).
    cov_apriori, cov : (p, p) ndarray
        Eq. (8) and eq. (10) (the one to use).
    variance_factor : float
        ``s0^2`` of eq. (9) (NaN with ``dof = 0``).
    chi2 : float
        Sum of squared normalised residuals.
    dof : int
        Residuals minus parameters.
    residuals : DataFrame
        One row per residual: ``id, kind, term`` (``direction``, ``length``, ``x``, ``y``),
        ``value`` (px for a direction: eq. 4; m for a length or point: back-projected minus
        given), ``sigma`` (same unit), ``norm`` (sigmas), and for lengths ``length_m``,
        ``fitted_m``.
    image_size : (w, h)
    fixed : dict
        Parameters held fixed (principal point, ``x0, y0``).
    """

    H_image_to_world: np.ndarray
    params: dict
    param_names: list
    x: np.ndarray
    cov_apriori: np.ndarray
    cov: np.ndarray
    variance_factor: float
    chi2: float
    dof: int
    residuals: pd.DataFrame
    image_size: tuple
    fixed: dict = field(default_factory=dict)

    @property
    def param_covariance(self) -> np.ndarray:
        """The parameter covariance of eq. (10) (order :attr:`param_names`; angles in rad)."""
        return self.cov

    def _pjac(self, fun, x: np.ndarray) -> np.ndarray:
        """Central-difference Jacobian of ``fun`` (flat output) in the parameters."""
        cols = []
        for j in range(len(x)):
            e = np.zeros_like(x)
            e[j] = 1e-6 * max(1.0, abs(x[j]))
            cols.append((fun(x + e) - fun(x - e)) / (2 * e[j]))
        return np.column_stack(cols)

    def _world(self, x: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Road positions (N, 2) m of raw pixels ``uv`` under the parameters ``x`` (the lens
        of eq. 11 undone first)."""
        d = self._full(x)
        und = undistort(uv, d["f"], d["cx"], d["cy"], d.get("k1", 0.0), d.get("k2", 0.0))
        return _to_world(self._H(x), und)

    @property
    def distorted(self) -> bool:
        """Whether the fitted camera has radial distortion (eq. 11)."""
        d = self._full(self.x)
        return bool(d.get("k1", 0.0) or d.get("k2", 0.0))

    def undistort(self, uv) -> np.ndarray:
        """Raw pixels (N, 2) -> the ideal pixels ``H_image_to_world`` maps (eq. 11)."""
        d = self._full(self.x)
        return undistort(np.asarray(uv, float).reshape(-1, 2), d["f"], d["cx"], d["cy"],
                         d.get("k1", 0.0), d.get("k2", 0.0))

    def lens(self) -> dict | None:
        """The lens block of :class:`lib.calibration.Calibration` (``{"K", "dist"}``, OpenCV
        coefficients ``k1, k2, 0, 0, 0``) or None without distortion."""
        if not self.distorted:
            return None
        d = self._full(self.x)
        K = [[d["f"], 0.0, d["cx"]], [0.0, d["f"], d["cy"]], [0.0, 0.0, 1.0]]
        return {"K": K, "dist": [float(d.get("k1", 0.0)), float(d.get("k2", 0.0)), 0.0, 0.0, 0.0]}

    def jacobian(self, uv) -> np.ndarray:
        """``d(x, y)/d(u, v)`` (N, 2, 2), metres per pixel, at (raw) pixels ``uv``."""
        uv = np.asarray(uv, float).reshape(-1, 2)
        if not self.distorted:
            return _world_jac(self.H_image_to_world, uv)
        J = np.empty((len(uv), 2, 2))
        for k in range(2):
            e = np.zeros(2)
            e[k] = 0.5
            J[:, :, k] = (self._world(self.x, uv + e) - self._world(self.x, uv - e)) / 1.0
        return J

    def covariance(self, uv, point_sigma_px: float = 0.0, apriori: bool = False) -> np.ndarray:
        """Covariance (N, 2, 2) m^2 of the road positions of pixels ``uv`` from the parameter
        covariance (delta method; eq. 10, or eq. 8 with ``apriori``), plus
        ``point_sigma_px^2 J J^T`` for an isotropic error of the pixel itself -- the
        signature of :meth:`lib.calibration.Calibration.covariance`. Without points of known
        position the positions are relative to the camera's foot (the world origin), so a
        distance's sigma is best taken from :meth:`distance`."""
        uv = np.asarray(uv, float).reshape(-1, 2)
        Jp = self._pjac(lambda x: self._world(x, uv).ravel(), self.x)
        C = self.cov_apriori if apriori else self.cov
        P = (Jp @ C @ Jp.T).reshape(len(uv), 2, len(uv), 2)
        out = np.stack([P[i, :, i, :] for i in range(len(uv))])
        if point_sigma_px > 0:
            J = self.jacobian(uv)
            out = out + point_sigma_px ** 2 * np.einsum("nik,njk->nij", J, J)
        return out

    def homography_samples(self, n: int, rng: np.random.Generator | int | None = 0,
                           apriori: bool = False, region_uv=None) -> np.ndarray:
        """``n`` homographies (n, 3, 3) image -> world of parameter vectors drawn from
        ``N(x, Cov)`` (eq. 10, or eq. 8 with ``apriori``): the form of
        :attr:`lib.calibration.Calibration.H_samples` (maps pixels undistorted with the
        *fitted* lens), for a Monte-Carlo consumer.

        With a fitted lens (``k1`` or ``k2`` among :attr:`param_names`) each draw is eq. (13)
        over a grid of raw pixels: :data:`LENS_GRID` points per side over the bounding box of
        ``region_uv`` (raw px, e.g. the segments' endpoints; default the whole image), those
        mapped in front of the camera. A wider region spreads the fit of eq. (13) over more
        of the image (a looser fit inside it)."""
        rng = np.random.default_rng(rng)
        C = self.cov_apriori if apriori else self.cov
        X = rng.multivariate_normal(self.x, C, size=int(n), method="eigh")
        if not any(p in self.param_names for p in ("k1", "k2")):
            return np.stack([self._H(x) for x in X])
        grid = self._lens_grid(region_uv)
        src = self.undistort(grid)
        return np.stack([dlt(src, self._world(x, grid)) for x in X])

    def _lens_grid(self, region_uv=None) -> np.ndarray:
        """Raw pixels (M, 2) of eq. (13): a :data:`LENS_GRID` x :data:`LENS_GRID` grid over the
        bounding box of ``region_uv`` (default the image), those the fitted camera maps to the
        road in front of it."""
        w, h = self.image_size
        if region_uv is None:
            lo, hi = np.array([0.0, 0.0]), np.array([w, h], float)
        else:
            r = np.asarray(region_uv, float).reshape(-1, 2)
            lo, hi = np.clip(r.min(0), 0, [w, h]), np.clip(r.max(0), 0, [w, h])
        g = np.stack(np.meshgrid(np.linspace(lo[0], hi[0], LENS_GRID),
                                 np.linspace(lo[1], hi[1], LENS_GRID)), -1).reshape(-1, 2)
        xy, den = apply_h(self._H(self.x), self.undistort(g))
        ok = np.isfinite(xy).all(1) & (np.sign(den) == np.sign(np.nanmedian(den)))
        if ok.sum() < 4:
            raise ValueError("lines: fewer than 4 grid pixels of the region map to the road "
                             "(eq. 13)")
        return g[ok]

    @property
    def H_world_to_image(self) -> np.ndarray:
        return np.linalg.inv(self.H_image_to_world)

    def _full(self, x: np.ndarray) -> dict:
        d = dict(self.fixed)
        d.update(zip(self.param_names, x))
        return d

    def _H(self, x: np.ndarray) -> np.ndarray:
        d = self._full(x)
        return homography_from_params(d["f"], d["tilt"], d["roll"], d["pan"], d["h"], d["cx"],
                                      d["cy"], d["x0"], d["y0"])[1]

    def image_to_world(self, uv) -> np.ndarray:
        """Road-plane metres (N, 2) of (raw) pixels ``uv`` (N, 2)."""
        return _to_world(self.H_image_to_world, self.undistort(uv))

    def world_to_image(self, xy) -> np.ndarray:
        """Raw pixels (N, 2) of road-plane points ``xy`` (N, 2) m."""
        uv = _to_world(self.H_world_to_image, np.asarray(xy, float).reshape(-1, 2))
        d = self._full(self.x)
        return distort(uv, d["f"], d["cx"], d["cy"], d.get("k1", 0.0), d.get("k2", 0.0)) \
            if self.distorted else uv

    def camera(self):
        """The fitted :class:`lib.camera.PinholeCamera` (its ``k1``; that class has no ``k2``)."""
        from ..camera import PinholeCamera

        d = self._full(self.x)
        R = camera_rotation(d["tilt"], d["roll"], d["pan"])
        K = np.array([[d["f"], 0, d["cx"]], [0, d["f"], d["cy"]], [0, 0, 1.0]])
        C = np.array([d["x0"], d["y0"], d["h"]])
        return PinholeCamera(K, R, -R @ C, float(d.get("k1", 0.0)), tuple(self.image_size))

    def distance(self, uv1, uv2, apriori: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Road-plane distance (m) between pixels ``uv1[i]`` and ``uv2[i]`` and its standard
        deviation (m) from the parameter covariance (delta method: central differences of
        the distance in the parameters; eq. 10, or eq. 8 with ``apriori``)."""
        a = np.asarray(uv1, float).reshape(-1, 2)
        b = np.asarray(uv2, float).reshape(-1, 2)

        def dist(x):
            return np.linalg.norm(self._world(x, b) - self._world(x, a), axis=1)

        d0 = dist(self.x)
        Jd = self._pjac(dist, self.x)
        C = self.cov_apriori if apriori else self.cov
        return d0, np.sqrt(np.einsum("ij,jk,ik->i", Jd, C, Jd))

    def to_dict(self) -> dict:
        """JSON-ready summary: homography, parameters, their sigmas, residuals, chi-square."""
        sig = np.sqrt(np.diag(self.cov))
        sig_a = np.sqrt(np.diag(self.cov_apriori))
        unit = {"f": 1.0, "tilt": 180 / np.pi, "roll": 180 / np.pi, "pan": 180 / np.pi,
                "h": 1.0, "cx": 1.0, "cy": 1.0, "x0": 1.0, "y0": 1.0, "k1": 1.0, "k2": 1.0}
        names = {"f": "focal_px", "tilt": "tilt_deg", "roll": "roll_deg", "pan": "pan_deg",
                 "h": "height_m", "cx": "cx_px", "cy": "cy_px", "x0": "x0_m", "y0": "y0_m",
                 "k1": "k1", "k2": "k2"}
        return {
            "method": "lines",
            "H_image_to_world": self.H_image_to_world.tolist(),
            "image_size": list(self.image_size),
            "params": self.params,
            "param_sigma": {names[n]: float(s * unit[n]) for n, s in zip(self.param_names, sig)},
            "param_sigma_apriori": {names[n]: float(s * unit[n])
                                    for n, s in zip(self.param_names, sig_a)},
            "param_names": list(self.param_names),
            "covariance": self.cov.tolist(),
            "covariance_apriori": self.cov_apriori.tolist(),
            "variance_factor": None if not np.isfinite(self.variance_factor) else float(self.variance_factor),
            "chi2": float(self.chi2), "dof": int(self.dof),
            "residuals": [{k: (None if isinstance(v, float) and not np.isfinite(v) else v)
                           for k, v in r.items()} for r in self.residuals.to_dict("records")],
        }


# ----------------------------------------------------------------------------------------
# fitting
# ----------------------------------------------------------------------------------------
class _Problem:
    """Residuals of eqs. (4)-(7) for a validated table and a parameter layout."""

    def __init__(self, seg: pd.DataFrame, names: list, fixed: dict):
        self.names, self.fixed = names, fixed
        self.seg = seg
        poly = seg["points"].map(len) > 0
        Q = seg[poly]
        self.q_id = Q.id.tolist()
        self.q_kind = Q.kind.to_numpy()
        self.q_sig = Q.sigma_px.to_numpy(float)
        pts = [np.vstack([[r.u1, r.v1], np.asarray(r.points, float).reshape(-1, 2), [r.u2, r.v2]])
               for r in Q.itertuples(index=False)]
        self.q_idx = np.concatenate([np.full(len(p), j) for j, p in enumerate(pts)]).astype(int) \
            if pts else np.zeros(0, int)
        self.q_pts = np.vstack(pts) if pts else np.zeros((0, 2))
        dir_ = seg[~poly & ((seg.kind.isin(["along", "across"])) |
                            ((seg.kind == "length") & (seg.direction != "none")))]
        self.d_id = dir_.id.tolist()
        self.d_kind = np.where(dir_.kind == "length", dir_.direction, dir_.kind)
        self.d_p1 = dir_[["u1", "v1"]].to_numpy(float)
        self.d_p2 = dir_[["u2", "v2"]].to_numpy(float)
        self.d_sig = dir_.sigma_px.to_numpy(float)
        L = seg[seg.kind == "length"]
        self.l_id = L.id.tolist()
        self.l_p1 = L[["u1", "v1"]].to_numpy(float)
        self.l_p2 = L[["u2", "v2"]].to_numpy(float)
        self.l_len = L.length_m.to_numpy(float)
        self.l_sm = L.sigma_m.to_numpy(float)
        self.l_spx = L.sigma_px.to_numpy(float)
        self.l_sig = self.l_sm.copy()
        P = seg[seg.kind == "point"]
        self.p_id = P.id.tolist()
        self.p_uv = P[["u1", "v1"]].to_numpy(float)
        self.p_xy = P[["x_m", "y_m"]].to_numpy(float)
        self.p_sm = P.sigma_m.to_numpy(float)
        self.p_spx = P.sigma_px.to_numpy(float)
        self.p_W = np.tile(np.eye(2), (len(P), 1, 1)) / self.p_sm[:, None, None]
        self._raw = {k: getattr(self, k).copy() for k in self.PIXELS}
        self._lens = (0.0, 0.0, None)

    #: The pixel arrays (raw in ``_raw``; undistorted in the attributes, eq. 11).
    PIXELS = ("d_p1", "d_p2", "l_p1", "l_p2", "p_uv", "q_pts")

    def lens(self, x) -> None:
        """Set the pixel arrays to the raw pixels undistorted by the lens of ``x`` (eq. 11;
        a no-op without distortion)."""
        d = self.full(x)
        k1, k2 = float(d.get("k1", 0.0)), float(d.get("k2", 0.0))
        key = (k1, k2, (d["f"], d["cx"], d["cy"]) if (k1 or k2) else None)
        if key == self._lens:
            return
        self._lens = key
        for k in self.PIXELS:
            setattr(self, k, undistort(self._raw[k], d["f"], d["cx"], d["cy"], k1, k2)
                    if (k1 or k2) else self._raw[k])

    def polyline_d(self, G) -> np.ndarray:
        """Eq. (12), px: each polyline point's distance to the line through its polyline's
        centroid and the vanishing point."""
        if not len(self.q_id):
            return np.zeros(0)
        V = np.where((self.q_kind == "along")[:, None], G[:, 0][None, :], G[:, 1][None, :])
        n = np.bincount(self.q_idx)
        m = np.column_stack([np.bincount(self.q_idx, self.q_pts[:, 0]) / n,
                             np.bincount(self.q_idx, self.q_pts[:, 1]) / n, np.ones(len(n))])
        l = np.cross(m, V)[self.q_idx]
        p = np.column_stack([self.q_pts, np.ones(len(self.q_pts))])
        return np.sum(l * p, axis=1) / np.hypot(l[:, 0], l[:, 1])

    def full(self, x) -> dict:
        d = dict(self.fixed)
        d.update(zip(self.names, x))
        return d

    def GH(self, x):
        d = self.full(x)
        return homography_from_params(d["f"], d["tilt"], d["roll"], d["pan"], d["h"], d["cx"],
                                      d["cy"], d["x0"], d["y0"])

    def direction_d(self, G) -> np.ndarray:
        """Eq. (4), px."""
        v1, v2 = G[:, 0], G[:, 1]
        V = np.where((self.d_kind == "along")[:, None], v1[None, :], v2[None, :])
        m = np.column_stack([(self.d_p1 + self.d_p2) / 2, np.ones(len(self.d_p1))])
        l = np.cross(m, V)
        p = np.column_stack([self.d_p1, np.ones(len(self.d_p1))])
        return np.sum(l * p, axis=1) / np.hypot(l[:, 0], l[:, 1])

    def in_front(self, x) -> bool:
        """Cheirality: the road point of every length's endpoint and of every point lies in
        front of the camera (positive depth ``fwd . (X - C)``, eq. 1). The residuals (4)-(7)
        do not tell a camera from its mirror image through the centre, which sees the road
        behind it. (Direction segments are left out: only their image line counts, and a
        line clipped to the frame may run past the horizon.)"""
        self.lens(x)
        d = self.full(x)
        G, H = self.GH(x)
        R = camera_rotation(d["tilt"], d["roll"], d["pan"])
        C = np.array([d["x0"], d["y0"], d["h"]])
        uv = np.vstack([self.l_p1, self.l_p2, self.p_uv])
        q = np.column_stack([uv, np.ones(len(uv))]) @ H.T
        with np.errstate(all="ignore"):
            X = np.column_stack([q[:, :2] / q[:, 2:3], np.zeros(len(q))])
            depth = (X - C) @ R[2]
        return bool(np.all(np.isfinite(depth)) and np.all(depth > 0))

    def lengths(self, H) -> np.ndarray:
        return np.linalg.norm(_to_world(H, self.l_p2) - _to_world(H, self.l_p1), axis=1)

    def refresh_sigmas(self, x) -> None:
        """Eq. (6) and the points' whitening at the parameters ``x``."""
        self.lens(x)
        _, H = self.GH(x)
        if len(self.l_id):
            a, b = _to_world(H, self.l_p1), _to_world(H, self.l_p2)
            u = (b - a) / np.maximum(np.linalg.norm(b - a, axis=1), 1e-12)[:, None]
            g1 = np.einsum("ni,nij->nj", u, _world_jac(H, self.l_p1))
            g2 = np.einsum("ni,nij->nj", u, _world_jac(H, self.l_p2))
            self.l_sig = np.sqrt(self.l_sm ** 2 + self.l_spx ** 2 *
                                 (np.sum(g1 ** 2, 1) + np.sum(g2 ** 2, 1)))
        if len(self.p_id):
            J = _world_jac(H, self.p_uv)
            C = (self.p_sm[:, None, None] ** 2 * np.eye(2)[None] +
                 self.p_spx[:, None, None] ** 2 * J @ J.transpose(0, 2, 1))
            self.p_W = np.linalg.inv(np.linalg.cholesky(C))

    def __call__(self, x) -> np.ndarray:
        self.lens(x)
        G, H = self.GH(x)
        r = [np.sqrt(2.0) * self.direction_d(G) / self.d_sig,
             self.polyline_d(G) / self.q_sig[self.q_idx]]
        if len(self.l_id):
            r.append((self.lengths(H) - self.l_len) / self.l_sig)
        if len(self.p_id):
            e = _to_world(H, self.p_uv) - self.p_xy
            r.append(np.einsum("nij,nj->ni", self.p_W, e).ravel())
        return np.concatenate(r)

    def table(self, x) -> pd.DataFrame:
        self.lens(x)
        G, H = self.GH(x)
        rows = []
        d = self.direction_d(G)
        for i, k, v, s in zip(self.d_id, self.d_kind, d, self.d_sig):
            rows.append({"id": i, "kind": k, "term": "direction", "value": float(v),
                         "sigma": float(s / np.sqrt(2)), "norm": float(np.sqrt(2) * v / s)})
        q = self.polyline_d(G)
        for j, v in zip(self.q_idx, q):
            s = self.q_sig[j]
            rows.append({"id": self.q_id[j], "kind": self.q_kind[j], "term": "straightness",
                         "value": float(v), "sigma": float(s), "norm": float(v / s)})
        if len(self.l_id):
            Lh = self.lengths(H)
            for i, a, b, s in zip(self.l_id, Lh, self.l_len, self.l_sig):
                rows.append({"id": i, "kind": "length", "term": "length", "value": float(a - b),
                             "sigma": float(s), "norm": float((a - b) / s), "length_m": float(b),
                             "fitted_m": float(a)})
        if len(self.p_id):
            e = _to_world(H, self.p_uv) - self.p_xy
            n = np.einsum("nij,nj->ni", self.p_W, e)
            for i, ee, nn, s in zip(self.p_id, e, n, self.p_sm):
                for t in (0, 1):
                    rows.append({"id": i, "kind": "point", "term": "xy"[t], "value": float(ee[t]),
                                 "sigma": float(s), "norm": float(nn[t])})
        return pd.DataFrame(rows)


def _rotation_from_vps(d1: np.ndarray, d2: np.ndarray | None, probe: np.ndarray) -> np.ndarray:
    """World -> camera rotation with world x along camera-frame direction ``d1`` (towards
    the along vanishing point), y along ``d2`` (orthogonalised) or, without it, roll 0
    (camera x axis horizontal), and up chosen so that the road (the camera-frame ray
    ``probe`` through a segment's midpoint) is below the camera."""
    x = d1 / np.linalg.norm(d1)
    if d2 is not None:
        y = d2 - (d2 @ x) * x
        up = np.cross(x, y)
    else:
        up = np.cross(x, [1.0, 0.0, 0.0])
        if np.linalg.norm(up) < 1e-9:
            up = np.cross(x, [0.0, 1.0, 0.0])
    up = up / np.linalg.norm(up)
    if up @ probe > 0:
        up = -up
    y = np.cross(up, x)
    return np.column_stack([x, y, up])          # R: its columns are the world axes in camera frame


def _start(prob: _Problem, seg: pd.DataFrame, fixed: dict, names: list,
           image_size) -> list[np.ndarray]:
    """Starting parameter vectors (module docstring)."""
    for k in prob.PIXELS:                       # raw pixels (no distortion to start with)
        setattr(prob, k, prob._raw[k])
    prob._lens = (0.0, 0.0, None)
    w, hgt = image_size
    cx, cy = fixed.get("cx", w / 2), fixed.get("cy", hgt / 2)
    pp = np.array([cx, cy])
    # the direction segments and the polylines' first and last points
    first = np.r_[np.flatnonzero(np.diff(prob.q_idx)) + 1, 0] if len(prob.q_idx) else np.zeros(0, int)
    first = np.sort(first)
    last = np.r_[first[1:] - 1, len(prob.q_idx) - 1] if len(first) else np.zeros(0, int)
    kind = np.r_[prob.d_kind, prob.q_kind]
    P1 = np.vstack([prob.d_p1, prob.q_pts[first]])
    P2 = np.vstack([prob.d_p2, prob.q_pts[last]])
    al = kind == "along"
    ac = kind == "across"
    v1 = vanishing_point(P1[al], P2[al], scale=w, centre=pp)
    v2 = vanishing_point(P1[ac], P2[ac], scale=w, centre=pp) if ac.sum() >= 2 else None
    is_pt = (seg.kind == "point").to_numpy()
    a = seg[["u1", "v1"]].to_numpy(float)
    b = np.where(is_pt[:, None], a, seg[["u2", "v2"]].to_numpy(float))
    mid = ((a + b) / 2).mean(axis=0)
    focals = []
    if v2 is not None:
        # f^2 = -(v1 - pp) . (v2 - pp) (orthogonal directions; homogeneous form, so that a
        # vanishing point at infinity is allowed)
        q = -((v1[0] - pp[0] * v1[2]) * (v2[0] - pp[0] * v2[2]) +
              (v1[1] - pp[1] * v1[2]) * (v2[1] - pp[1] * v2[2]))
        den = v1[2] * v2[2]
        if den != 0 and q / den > 0:
            focals.append((np.sqrt(q / den), True))
    focals += [(g * w, False) for g in FOCAL_GUESSES]
    if v2 is not None:
        # both vanishing points at each guessed focal length: when the along vanishing point
        # is (nearly) at infinity -- a camera looking across the road -- eq. (1) of
        # lib.calibration.vanishing gives no focal length and roll 0 no tilt; the across
        # direction does
        focals += [(g * w, True) for g in FOCAL_GUESSES]
    starts = []
    for f, use_v2 in focals:
        Kinv = np.linalg.inv(np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]]))
        d1 = Kinv @ v1
        if d1[2] < 0:                             # +x: away from the camera, towards v1
            d1 = -d1
        d2 = Kinv @ v2 if (use_v2 and v2 is not None) else None
        probe = Kinv @ np.r_[mid, 1.0]
        R = _rotation_from_vps(d1, d2, probe)     # world -> camera (columns: world axes)
        tilt, roll, pan = _angles(R)
        x = {"f": f, "tilt": tilt, "roll": roll, "pan": pan, "h": 1.0, "cx": cx, "cy": cy,
             "x0": 0.0, "y0": 0.0, "k1": 0.0, "k2": 0.0}
        _, H = homography_from_params(**{k: x[k] for k in ("f", "tilt", "roll", "pan", "h", "cx",
                                                            "cy", "x0", "y0")})
        if len(prob.l_id):
            Lh = prob.lengths(H)
            ok = np.isfinite(Lh) & (Lh > 0)
            if ok.any():
                x["h"] = float(np.median(prob.l_len[ok] / Lh[ok]))
        elif len(prob.p_id):
            W = _to_world(H, prob.p_uv)
            if len(W) >= 2:
                dw = np.linalg.norm(W[1:] - W[0], axis=1)
                dx = np.linalg.norm(prob.p_xy[1:] - prob.p_xy[0], axis=1)
                ok = dw > 0
                if ok.any():
                    x["h"] = float(np.median(dx[ok] / dw[ok]))
            x["x0"], x["y0"] = (prob.p_xy - W * x["h"]).mean(0)
        if not np.isfinite(x["h"]) or x["h"] <= 0:
            x["h"] = 10.0
        starts.append(np.array([x[n] for n in names], float))
    return starts


_LABEL = {"f": "focal_px", "tilt": "tilt", "roll": "roll", "pan": "pan", "h": "height_m",
          "cx": "cx (principal point)", "cy": "cy (principal point)", "x0": "x0_m", "y0": "y0_m",
          "k1": "k1 (radial distortion)", "k2": "k2 (radial distortion)"}


def _undetermined_hint(involved: list, seg: pd.DataFrame) -> str:
    """What is missing when the parameters ``involved`` are undetermined."""
    n_ac = int(((seg.kind == "across") | ((seg.kind == "length") & (seg.direction == "across"))).sum())
    n_len = int((seg.kind == "length").sum())
    undirected = seg.id[(seg.kind == "length") & (seg.direction == "none")].tolist()
    if "cx" in involved or "cy" in involved:
        return "the principal point is not determined by these constraints; keep it fixed (default)"
    if "k1" in involved or "k2" in involved:
        return ("the lens distortion is not determined: give the lines as polylines (column "
                "points: several clicks along each line, out to the image's edges), or fit "
                "without distortion (calibration.lines.distortion: none)")
    if "h" in involved and n_len == 0:
        return "no length and no point of known position: the scale is undetermined"
    if set(involved) & {"f", "tilt", "roll"} and n_ac == 0:
        msg = ("no across information (no across segments and no lengths with direction across"
               "); add across segments or across lengths (e.g. a lane width)")
        if undirected:
            msg += f"; the lengths without direction ({', '.join(undirected)}) cannot tell it"
        return msg
    return "the constraints are degenerate (e.g. all lines through one image point); add " \
           "constraints of another kind or at other places"


def fit_lines(segments: pd.DataFrame | Sequence[Mapping] | str | os.PathLike,
              image_size: Sequence[int], *, sigma_px: float = 1.0,
              principal_point: Sequence[float] | None = None,
              free_principal_point: bool = False, max_residual: float = 4.0,
              contradiction: str = "warn", source: str | None = None,
              distortion: str = "none") -> LineCalibration:
    """Fit the camera of the module docstring to a segments table.

    Parameters
    ----------
    segments : DataFrame, list of dicts or path
        The constraints (columns :data:`SEGMENT_COLUMNS`; a path is read by
        :func:`read_segments`).
    image_size : (w, h)
        Frame size (px): the outside-the-image check and the default principal point.
    sigma_px : float
        Default click sigma per endpoint (px) where a row has none.
    principal_point : (cx, cy), optional
        Fixed principal point (px); default the image centre ``(w/2, h/2)``; the start value
        with ``free_principal_point``.
    free_principal_point : bool
        Fit ``cx, cy`` too (needs strong constraints: lines in both directions spread over
        the image and lengths).
    max_residual : float
        A normalised residual beyond this many sigmas is contradictory (default 4).
    contradiction : ``"warn"`` | ``"raise"``
        What a contradictory residual does (:class:`CalibrationWarning` or
        :class:`CalibrationError`, naming the ids).
    source : str, optional
        Named in error messages (default the path, or ``<segments>``).
    distortion : ``"none"`` | ``"k1"`` | ``"k1k2"``
        Also fit the radial distortion of eq. (11) (start 0); needs lines given as
        polylines (``points``) reaching out into the image.

    Returns
    -------
    LineCalibration

    Raises
    ------
    CalibrationError
        Bad or missing inputs (see the module docstring), or a parameter the constraints
        cannot determine (named).
    """
    image_size = (int(image_size[0]), int(image_size[1]))
    if isinstance(segments, (str, os.PathLike)):
        source = source or str(segments)
        seg = read_segments(segments, image_size, sigma_px)
    else:
        source = source or "<segments>"
        seg = validate_segments(segments, source, image_size, sigma_px)
    n_along = int(((seg.kind == "along") | ((seg.kind == "length") & (seg.direction == "along"))).sum())
    n_len, n_pts = int((seg.kind == "length").sum()), int((seg.kind == "point").sum())
    if n_along < 2:
        raise CalibrationError(f"{source}: road direction undetermined: {n_along} along segment(s) "
                               "(kind along, or length with direction along); need >= 2")
    if n_len == 0 and n_pts < 2:
        raise CalibrationError(f"{source}: scale undetermined: no length and fewer than 2 points "
                               "of known world position (add a kind length row: tape, dash, lane width)")
    if contradiction not in ("warn", "raise"):
        raise CalibrationError(f"contradiction must be 'warn' or 'raise', got {contradiction!r}")
    if distortion not in DISTORTION:
        raise CalibrationError(f"distortion must be one of {', '.join(DISTORTION)}, got {distortion!r}")
    w, hgt = image_size
    cx, cy = (principal_point if principal_point is not None else (w / 2.0, hgt / 2.0))
    names = ["f", "tilt", "roll", "pan", "h"]
    fixed = {"cx": float(cx), "cy": float(cy), "x0": 0.0, "y0": 0.0, "k1": 0.0, "k2": 0.0}
    if free_principal_point:
        names += ["cx", "cy"]
    names += list(DISTORTION[distortion])
    if n_pts:
        names += ["x0", "y0"]
    for n in names:
        fixed.pop(n, None)
    prob = _Problem(seg, names, fixed)
    lo = np.full(len(names), -np.inf)
    hi = np.full(len(names), np.inf)
    lo[names.index("f")], lo[names.index("h")] = 1.0, 1e-3
    lo[names.index("tilt")], hi[names.index("tilt")] = -np.pi / 2, np.pi / 2
    for k in DISTORTION[distortion]:                # beyond: the model folds inside the frame
        lo[names.index(k)], hi[names.index(k)] = -1.0, 1.0

    def solve(x0):
        x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)
        prob.refresh_sigmas(x0)
        with np.errstate(all="ignore"):
            r0 = prob(x0)
        if not np.all(np.isfinite(r0)):
            return None
        try:
            res = least_squares(prob, x0, bounds=(lo, hi), x_scale="jac", method="trf",
                                max_nfev=200 * len(names))
            prob.refresh_sigmas(res.x)
            res = least_squares(prob, res.x, bounds=(lo, hi), x_scale="jac", method="trf",
                                jac="3-point", max_nfev=200 * len(names))
        except (ValueError, np.linalg.LinAlgError):
            return None
        if not np.all(np.isfinite(res.fun)) or not prob.in_front(res.x):
            return None            # a mirrored camera that sees the road behind it
        return res

    best = None
    starts = _start(prob, seg, {**fixed, "cx": cx, "cy": cy}, names, image_size)
    for x0 in starts:                               # no distortion to start with
        for k in DISTORTION[distortion]:
            x0[names.index(k)] = 0.0
    for k, x0 in enumerate(starts):
        res = solve(x0)
        if res is not None and (best is None or res.cost < best.cost - 1e-9):
            best = res
        # the start from both vanishing points comes first; the roll-0 focal guesses are
        # fallbacks, tried when it fails or leaves the residuals far beyond their sigmas
        if k == 0 and len(starts) % len(FOCAL_GUESSES) == 1 and best is not None and \
                2 * best.cost <= 4.0 * max(len(best.fun) - len(names), 1):
            break
    if best is None:
        raise CalibrationError(f"{source}: the fit failed from every start (no finite residuals "
                               "with the road in front of the camera); check the segments' "
                               "kinds and directions")
    prob.refresh_sigmas(best.x)
    x = best.x
    r = prob(x)
    J = best.jac
    # rank: unit-norm columns, smallest singular value relative to the largest
    cn = np.linalg.norm(J, axis=0)
    zero = cn <= 1e-12 * max(cn.max(), 1e-300)
    if zero.any():
        bad = [names[i] for i in np.flatnonzero(zero)]
        raise CalibrationError(f"{source}: {', '.join(_LABEL[n] for n in bad)} undetermined "
                               f"(no constraint depends on it): {_undetermined_hint(bad, seg)}")
    Jn = J / cn
    _, s, Vt = np.linalg.svd(Jn, full_matrices=False)
    if len(r) < len(names) or s[-1] < RANK_TOL * s[0]:
        v = np.abs(Vt[-1])
        order = np.argsort(-v)
        bad = [names[i] for i in order if v[i] >= 0.25 * v.max()]
        raise CalibrationError(f"{source}: {', '.join(_LABEL[n] for n in bad)} undetermined "
                               f"(rank-deficient Jacobian: {len(r)} residuals for {len(names)} "
                               f"parameters, relative singular value {s[-1] / s[0]:.1e}): "
                               f"{_undetermined_hint(bad, seg)}")
    cov_a = np.linalg.inv(Jn.T @ Jn) / np.outer(cn, cn)            # eq. (8)
    chi2 = float(r @ r)
    dof = len(r) - len(names) - len(prob.q_id)      # a polyline's centroid takes one (eq. 12)
    s02 = chi2 / dof if dof > 0 else float("nan")                  # eq. (9)
    cov = cov_a * (max(1.0, s02) if np.isfinite(s02) else 1.0)     # eq. (10)
    d = prob.full(x)
    G, H = prob.GH(x)
    table = prob.table(x)
    def wrap(a):                                                   # degrees in (-180, 180]
        return float(-((-np.degrees(a) + 180.0) % 360.0 - 180.0))

    params = {"focal_px": float(d["f"]), "tilt_deg": float(np.degrees(d["tilt"])),
              "roll_deg": wrap(d["roll"]), "pan_deg": wrap(d["pan"]),
              "height_m": float(d["h"]), "cx_px": float(d["cx"]), "cy_px": float(d["cy"]),
              "x0_m": float(d["x0"]), "y0_m": float(d["y0"]),
              "k1": float(d["k1"]), "k2": float(d["k2"]),
              "vp_along_px": (G[:2, 0] / G[2, 0]).tolist() if abs(G[2, 0]) > 1e-12 else None,
              "vp_across_px": (G[:2, 1] / G[2, 1]).tolist() if abs(G[2, 1]) > 1e-12 else None}
    cal = LineCalibration(H, params, list(names), x, cov_a, cov, s02, chi2, dof, table,
                          image_size, {k: v for k, v in fixed.items()})
    bad = table[np.abs(table["norm"]) > max_residual]
    if len(bad):
        msg = (f"{source}: contradictory constraint(s) beyond {max_residual:g} sigma: " +
               ", ".join(f"{i} ({t} {v:+.3g} = {n:+.1f} sigma)" for i, t, v, n in
                         zip(bad.id, bad.term, bad.value, bad.norm)) +
               f" (variance factor {s02:.3g})")
        if contradiction == "raise":
            raise CalibrationError(msg)
        warnings.warn(msg, CalibrationWarning, stacklevel=2)
    return cal

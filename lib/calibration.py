"""Camera calibration to the road plane: control points, homography fitting and selection,
residuals, leave-one-out check, Monte-Carlo uncertainty and JSON IO.

A static camera looking at a planar road maps the road plane to the image by a homography
``H`` (3x3). This module fits ``H`` (image pixels -> world metres) from control points
(``point_id,u,v`` plus world coordinates), by several methods, as in the reference study:

``lsq``          ``cv2.findHomography(src, dst, 0)`` (least squares on all points)
``dlt``          normalised DLT (Hartley normalisation + SVD), own implementation
``lmeds``        ``cv2.findHomography(..., cv2.LMEDS)``
``ransac``       ``cv2.findHomography(..., cv2.RANSAC, threshold)`` (threshold in METRES)
``dlt_refined``  DLT refined by ``scipy.optimize.least_squares`` minimising the geometric
                 error in metres on the road plane (optionally symmetric)
``ml``           maximum likelihood under the stated noise model: DLT refined by
                 ``scipy.optimize.least_squares`` minimising the Mahalanobis distance between
                 each clicked pixel and its surveyed point mapped into the image, with
                 covariance ``click_sigma_px^2 I + J survey_sigma_m^2 J^T`` (Hartley &
                 Zisserman 2004, sec. 4.2.6; ``J`` = d(pixel)/d(world) at the point)

Per-point residuals are reported in metres (world error of the projected image point), in
pixels (image error of the back-projected world point) and normalised by the noise model
(``err_norm``: the Mahalanobis distance above, in standard deviations) for each method. The
method with the lowest ``select_by`` figure is kept (ties within 0.1 % go to the simpler
method, in the order above): ``rms_norm`` (default) or the reference study's ``rms_m``.

Why not ``rms_m``: the click error is in pixels, and a pixel on a far point is decimetres on
the road, so the world error of the control points is dominated by the far points and is
smallest for the fits that minimise it (``lsq``, ``dlt_refined``), which bend ``H`` towards
the far points' click noise. On the 14 shipped scenes (50 noise draws each, true error along
the vehicles' paths) ``ml`` is the most accurate method in every scene, 4-42 % below ``lsq``
(``benchmarks/calibration_methods.py``).

With a lens model (``camera_matrix`` + ``dist_coeffs`` in params) the image points are
undistorted (``cv2.undistortPointsIter`` with ``P=K``, i.e. ideal pixel coordinates) before
fitting, and every projection applies the same model: ``H`` maps *undistorted* pixels.

Quality: leave-one-out check-point error per point (refit without the point, by the chosen
method); Monte-Carlo covariance of projected positions from the click error (px) and the
survey error (m) (parametric bootstrap: the control points are perturbed and ``H`` refitted
``n_monte_carlo`` times; the samples are kept and reused by :meth:`Calibration.covariance`);
a :class:`CalibrationWarning` when a point to project lies outside the convex hull of the
control points (extrapolation) or beyond the horizon.

Entry points: :func:`load_points`, :func:`fit`, :func:`calibrate`, :class:`Calibration`
(``save``/``load``, ``image_to_world``, ``world_to_image``, ``covariance``, ``inside_hull``),
and for picking points :func:`save_points`, :func:`write_points_template`,
:func:`export_pick_sheet`.
"""
from __future__ import annotations

import itertools
import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import pandas as pd

from . import paths, provenance
from .geodesy import GeodesyError, LocalFrame
from .params import section_params, section_schema, with_defaults

STAGE = "10-calibrate-camera"

#: All fitting methods, simplest first (ties in the selection figure go to the earlier one).
METHODS: tuple[str, ...] = ("lsq", "dlt", "lmeds", "ransac", "dlt_refined", "ml")

#: Figures a method can be chosen by (the lowest wins).
SELECT_BY: tuple[str, ...] = ("rms_norm", "rms_m")

#: Samples x points per block in :meth:`Calibration.covariance` (bounds memory, ~30 MB).
COV_CHUNK = 1_000_000

#: Relative tie tolerance on the selection figure when choosing the method (plus 1e-9).
TIE_REL = 1e-3

WORLD_GROUPS: dict[str, tuple[str, ...]] = {"xy": ("x", "y"), "latlon": ("lat", "lon"),
                                             "en": ("e", "n")}


class CalibrationError(ValueError):
    """Bad control points or calibration params; the message names the file and the problem."""


class CalibrationWarning(UserWarning):
    """A projection outside the control points' convex hull (extrapolation) or beyond the
    horizon, or a questionable but usable input."""


# ---------------------------------------------------------------------------------------------
# params helpers
# ---------------------------------------------------------------------------------------------

def section(params: Mapping | None) -> dict:
    """The calibration section with the schema defaults filled in
    (:func:`lib.params.section_params`), from full params or the section itself."""
    if params is None:
        params = {}
    if isinstance(params.get("calibration"), Mapping):
        params = params["calibration"]
    elif any(k in params for k in ("crossing", "clips", "description", "scene")):
        params = params.get("calibration") or {}        # full params without the section
    unknown = set(params) - set(section_schema("calibration")["properties"])
    if unknown:
        raise CalibrationError(f"calibration: unknown key(s) {sorted(unknown)}")
    return section_params("calibration", params)


def _camera(sec: Mapping) -> dict | None:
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


# ---------------------------------------------------------------------------------------------
# control points
# ---------------------------------------------------------------------------------------------

def read_points_table(path: str | os.PathLike) -> pd.DataFrame:
    """Read a control-point CSV as a text-tolerant table (lower-cased, stripped column names,
    ``point_id`` as string). Lines starting with ``#`` are comments. A file whose header is
    separated by ``;`` (spreadsheet export with a decimal comma) is read with ``sep=";"`` and
    ``decimal=","``."""
    p = Path(path)
    if not p.is_file():
        raise CalibrationError(f"{path}: control-point file not found")
    try:
        with open(p, encoding="utf-8-sig") as f:
            header = next((ln for ln in f if ln.strip() and not ln.lstrip().startswith("#")), "")
        kw = {"sep": ";", "decimal": ","} if ";" in header and "," not in header else {}
        df = pd.read_csv(p, dtype={"point_id": str}, skipinitialspace=True, comment="#",
                         keep_default_na=True, encoding="utf-8-sig", **kw)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: not a readable CSV table: {exc}") from exc
    df.columns = [str(c).strip().lower() for c in df.columns]
    return df


def _ids(df: pd.DataFrame, mask) -> list[str]:
    return [str(x) for x in df.loc[mask, "point_id"].tolist()]


def _frame_for(sec: Mapping, df: pd.DataFrame, primary: str, source: str
               ) -> tuple[LocalFrame, str]:
    """World frame for the chosen world columns and the params origin/crs."""
    origin = {k: v for k, v in (sec.get("origin") or {}).items() if v is not None}
    crs = sec.get("crs")
    has_ll = "lat" in origin and "lon" in origin
    has_en = "e" in origin and "n" in origin
    try:
        if primary == "xy":
            if has_ll:
                return LocalFrame.enu(origin["lat"], origin["lon"], origin.get("h", 0.0)), "params"
            if has_en:
                if not crs:
                    raise CalibrationError(f"{source}: calibration.crs: required with "
                                           "calibration.origin e,n")
                return LocalFrame.projected(crs, origin["e"], origin["n"]), "params"
            return LocalFrame(), "none"
        if primary == "latlon":
            if has_en and crs:
                return LocalFrame.projected(crs, origin["e"], origin["n"]), "params"
            if has_ll:
                return LocalFrame.enu(origin["lat"], origin["lon"], origin.get("h", 0.0)), "params"
            h0 = float(df["h"].mean()) if "h" in df else 0.0
            return (LocalFrame.enu(round(float(df["lat"].mean()), 7),
                                   round(float(df["lon"].mean()), 7), round(h0, 2)), "centroid")
        if primary == "en":
            if not crs:
                raise CalibrationError(f"{source}: calibration.crs: required for e,n columns "
                                       "(e.g. EPSG:5514)")
            if has_ll:
                return LocalFrame.enu(origin["lat"], origin["lon"], origin.get("h", 0.0)), "params"
            if has_en:
                return LocalFrame.projected(crs, origin["e"], origin["n"]), "params"
            return (LocalFrame.projected(crs, round(float(df["e"].mean()), 2),
                                         round(float(df["n"].mean()), 2)), "centroid")
    except GeodesyError as exc:
        raise CalibrationError(f"{source}: calibration.origin/crs: {exc}") from exc
    raise CalibrationError(f"{source}: calibration.world: unknown value {primary!r}")


def _to_local(frame: LocalFrame, df: pd.DataFrame, group: str, crs: str | None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    if group == "xy":
        return df["x"].to_numpy(float), df["y"].to_numpy(float), None
    if group == "latlon":
        h = df["h"].to_numpy(float) if "h" in df else None
        x, y, z = frame.from_wgs84(df["lat"].to_numpy(float), df["lon"].to_numpy(float), h)
        return x, y, z
    x, y = frame.from_projected(df["e"].to_numpy(float), df["n"].to_numpy(float), crs)
    return x, y, None


def _estimate_frame(df: pd.DataFrame, g: str, crs: str | None, source: str) -> LocalFrame:
    """Frame whose local coordinates of group ``g`` best match the ``x,y`` columns by a pure
    translation (axes east/north, resp. the projected axes)."""
    x, y = df["x"].to_numpy(float), df["y"].to_numpy(float)
    if g == "latlon":
        c0 = LocalFrame.enu(float(df["lat"].mean()), float(df["lon"].mean()),
                            float(df["h"].mean()) if "h" in df else 0.0)
        xe, ye, _ = _to_local(c0, df, "latlon", crs)
        t = np.array([np.mean(x - xe), np.mean(y - ye)])
        lat0, lon0, h0 = c0.to_wgs84(-t[0], -t[1], 0.0)
        return LocalFrame.enu(round(float(lat0), 9), round(float(lon0), 9), round(float(h0), 3))
    if not crs:
        raise CalibrationError(f"{source}: calibration.crs: required for e,n columns "
                               "(e.g. EPSG:5514)")
    return LocalFrame.projected(crs, round(float(np.mean(df["e"].to_numpy(float) - x)), 4),
                                round(float(np.mean(df["n"].to_numpy(float) - y)), 4))


def _collinear_groups(pts: np.ndarray, tol_rel: float) -> tuple[float, list[list[int]]]:
    """Largest subsets of points lying on one line (within ``tol_rel`` of the extent).

    Returns ``(extent, groups)`` where each group is a sorted list of indices with >= 3
    members (maximal per line through a pair of points).
    """
    n = len(pts)
    extent = float(np.max(np.linalg.norm(pts - pts.mean(0), axis=1))) * 2 or 1.0
    tol = tol_rel * extent
    groups: set[tuple[int, ...]] = set()
    pairs = itertools.combinations(range(n), 2)
    if n > 60:   # many points: lines through pairs of a sample (enough to find big groups)
        rng = np.random.default_rng(0)
        pairs = {tuple(sorted(rng.choice(n, 2, replace=False))) for _ in range(3000)}
    for i, j in pairs:
        d = pts[j] - pts[i]
        L = float(np.hypot(*d))
        if L == 0:
            continue
        dist = np.abs(d[0] * (pts[:, 1] - pts[i, 1]) - d[1] * (pts[:, 0] - pts[i, 0])) / L
        members = tuple(np.flatnonzero(dist <= tol).tolist())
        if len(members) >= 3:
            groups.add(members)
    return extent, [list(g) for g in sorted(groups, key=lambda g: (-len(g), g))]


def check_geometry(uv: np.ndarray, xy: np.ndarray, ids: Sequence[str], source: str,
                   collinear_tol: float = 1e-3) -> None:
    """Raise :class:`CalibrationError` when the points cannot define a homography.

    A homography needs 4 points of which no 3 are collinear; among ``n >= 4`` distinct points
    such a 4-subset exists unless ``n - 1`` or more of them lie on one line. Checked in the
    image and in the world, with a tolerance of ``collinear_tol`` times the point-set extent.
    """
    n = len(uv)
    if n < 4:
        raise CalibrationError(f"{source}: {n} control point(s); a homography needs at least 4 "
                               "(no 3 of them collinear)")
    for name, pts in (("image (u,v)", uv), ("world (x,y)", xy)):
        _, groups = _collinear_groups(np.asarray(pts, float), collinear_tol)
        if groups and len(groups[0]) == n:
            raise CalibrationError(f"{source}: all {n} control points are collinear in the "
                                   f"{name} plane; a homography needs points spread in 2-D")
        if groups and len(groups[0]) >= n - 1:
            bad = [str(ids[k]) for k in groups[0]]
            raise CalibrationError(
                f"{source}: points {', '.join(bad)} are collinear in the {name} plane, leaving "
                f"no 4 points with 3 non-collinear among the {n}; add points off that line")


def _check_duplicates(df: pd.DataFrame, cols: tuple[str, str], what: str, source: str,
                      tol: float) -> None:
    a = df[list(cols)].to_numpy(float)
    dup = []
    for i, j in itertools.combinations(range(len(a)), 2):
        if np.hypot(*(a[i] - a[j])) <= tol:
            dup.append((str(df["point_id"].iat[i]), str(df["point_id"].iat[j])))
    if dup:
        pairs = "; ".join(f"{p} = {q}" for p, q in dup)
        raise CalibrationError(f"{source}: duplicate {what} ({','.join(cols)}): {pairs}")


def validate_points(df: pd.DataFrame, params: Mapping | None = None,
                    source: str | os.PathLike = "<points>") -> pd.DataFrame:
    """Check a raw control-point table and convert its world coordinates to the local frame.

    Parameters
    ----------
    df : DataFrame
        Columns ``point_id,u,v`` and one or more world groups: ``x,y`` (local m),
        ``lat,lon[,h]`` (WGS84 deg, deg, m), ``e,n`` (m in ``calibration.crs``).
    params : dict
        Calibration section (or full params); uses ``world``, ``crs``, ``origin``,
        ``consistency_tol_m``, ``collinear_tol``.
    source : str
        File name used in error messages.

    Returns
    -------
    DataFrame
        ``point_id`` (str), ``u, v`` (px), ``x, y`` (local m) [, ``z``], then the original
        world columns; ``attrs["world_frame"]`` is the frame dict (``kind, origin, crs,
        origin_source, world_columns``) and ``attrs["source"]`` the file.

    Raises
    ------
    CalibrationError
        Missing columns, empty/non-numeric cells, duplicate ids/points, fewer than 4 points,
        collinear configurations, inconsistent duplicate world coordinates.
    """
    sec = section(params)
    source = str(source)
    df = df.copy()
    df.columns = [str(c).strip().lower() for c in df.columns]
    missing = [c for c in ("point_id", "u", "v") if c not in df.columns]
    if missing:
        raise CalibrationError(f"{source}: missing column(s) {', '.join(missing)} (need "
                               "point_id,u,v plus x,y or lat,lon[,h] or e,n)")
    present = [g for g, cols in WORLD_GROUPS.items() if all(c in df.columns for c in cols)]
    for g, cols in WORLD_GROUPS.items():
        have = [c for c in cols if c in df.columns]
        if have and len(have) < len(cols):
            lack = [c for c in cols if c not in df.columns]
            raise CalibrationError(f"{source}: missing column(s) {', '.join(lack)} "
                                   f"(column(s) {', '.join(have)} given)")
    world = sec["world"]
    if world == "auto":
        if not present:
            raise CalibrationError(f"{source}: missing world columns: need x,y (local m) or "
                                   "lat,lon[,h] (WGS84) or e,n (projected CRS)")
        primary = present[0]
    else:
        if world not in WORLD_GROUPS:
            raise CalibrationError(f"{source}: calibration.world: unknown value {world!r}")
        if world not in present:
            raise CalibrationError(f"{source}: missing column(s) {','.join(WORLD_GROUPS[world])} "
                                   f"required by calibration.world = {world}")
        primary = world
    used = ["u", "v"] + [c for g in present for c in WORLD_GROUPS[g]]
    if "h" in df.columns and "latlon" in present:
        used.append("h")

    # empty / non-numeric cells
    problems = []
    ids = df["point_id"].astype("string").str.strip()
    for i in range(len(df)):
        if pd.isna(ids.iat[i]) or ids.iat[i] == "":
            problems.append(f"row {i + 2}: point_id empty")
    df["point_id"] = ids.fillna("").astype(str)
    for c in used:
        num = pd.to_numeric(df[c], errors="coerce")
        bad = ~np.isfinite(num.to_numpy(float))
        for i in np.flatnonzero(bad):
            raw = df[c].iat[i]
            what = "empty" if (pd.isna(raw) or str(raw).strip() == "") else f"not a number ({raw!r})"
            problems.append(f"row {i + 2} (point_id {df['point_id'].iat[i] or '?'}) column {c}: {what}")
        df[c] = num
    if problems:
        raise CalibrationError(f"{source}: empty, NaN or non-numeric cells: " + "; ".join(problems))
    if len(df) == 0:
        raise CalibrationError(f"{source}: 0 control points; a homography needs at least 4")

    dup_id = df["point_id"].duplicated(keep=False)
    if dup_id.any():
        raise CalibrationError(f"{source}: duplicate point_id: "
                               f"{', '.join(sorted(set(_ids(df, dup_id))))}")
    for g in ("latlon",):
        if g in present:
            lat, lon = df["lat"], df["lon"]
            bad = (lat.abs() > 90) | (lon < -180) | (lon > 360)
            if bad.any():
                raise CalibrationError(f"{source}: lat/lon out of range (degrees) for points "
                                       f"{', '.join(_ids(df, bad))}")

    frame, origin_source = _frame_for(sec, df, primary, source)
    crs = sec.get("crs")
    geo = [g for g in present if g != "xy"]
    if "xy" in present and geo and origin_source in ("none", "centroid"):
        # x,y given beside geodetic coordinates but no origin in params: the x,y frame's
        # origin is estimated by a translation (x east, y north assumed), then checked
        g0 = primary if primary != "xy" else geo[0]
        frame = _estimate_frame(df, g0, crs, source)
        origin_source = f"estimated from x,y vs {','.join(WORLD_GROUPS[g0])} (translation)"
    try:
        x, y, z = _to_local(frame, df, primary, crs)
    except GeodesyError as exc:
        raise CalibrationError(f"{source}: {exc}") from exc

    # other world groups: must agree with the primary one
    tol = float(sec["consistency_tol_m"])
    for g in present:
        if g == primary:
            continue
        try:
            x2, y2, z2 = _to_local(frame, df, g, crs)
        except GeodesyError as exc:
            raise CalibrationError(f"{source}: {exc}") from exc
        if z is None and z2 is not None:
            z = z2
        d = np.hypot(x2 - x, y2 - y)
        bad = d > tol
        if bad.any():
            detail = ", ".join(f"{pid} ({dd:.3f} m)" for pid, dd in
                               zip(_ids(df, bad), d[bad]))
            raise CalibrationError(
                f"{source}: inconsistent world coordinates: {','.join(WORLD_GROUPS[primary])} "
                f"and {','.join(WORLD_GROUPS[g])} disagree by more than calibration."
                f"consistency_tol_m = {tol} m for points {detail}")

    out = pd.DataFrame({"point_id": df["point_id"].astype(str), "u": df["u"].astype(float),
                        "v": df["v"].astype(float), "x": np.asarray(x, float),
                        "y": np.asarray(y, float)})
    if z is not None:
        out["z"] = np.asarray(z, float)
    for c in ("lat", "lon", "h", "e", "n"):
        if c in df.columns and c not in out:
            out[c] = pd.to_numeric(df[c], errors="coerce")
    _check_duplicates(out, ("u", "v"), "image points", source, 1e-6)
    _check_duplicates(out, ("x", "y"), "world points", source, 1e-6)
    check_geometry(out[["u", "v"]].to_numpy(), out[["x", "y"]].to_numpy(),
                   out["point_id"].tolist(), source, float(sec["collinear_tol"]))
    wf = frame.to_dict()
    wf["origin_source"] = origin_source
    wf["world_columns"] = ",".join(WORLD_GROUPS[primary])
    out.attrs["world_frame"] = wf
    out.attrs["source"] = source
    if z is not None and np.ptp(out["z"]) > 1.0:
        warnings.warn(f"{source}: control points span {np.ptp(out['z']):.2f} m in height; the "
                      "road-plane homography assumes a plane", CalibrationWarning, stacklevel=2)
    return out


def load_points(path: str | os.PathLike, params: Mapping | None = None) -> pd.DataFrame:
    """Read and validate ``points.csv``; world coordinates converted to the local frame.

    See :func:`validate_points` for the returned columns and the errors.
    """
    df = read_points_table(path)
    out = validate_points(df, params, source=path)
    out.attrs["path"] = str(path)
    return out


# ---------------------------------------------------------------------------------------------
# homography primitives
# ---------------------------------------------------------------------------------------------

def apply_h(H: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply a homography to ``pts`` (N,2); returns ``(out (N,2), w (N,))`` with ``w`` the
    projective denominator (its sign tells which side of the horizon a point is on)."""
    pts = np.asarray(pts, float).reshape(-1, 2)
    q = pts @ H[:, :2].T + H[:, 2]
    w = q[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return q[:, :2] / w[:, None], w


def _norm_h(H: np.ndarray) -> np.ndarray:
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


# ---------------------------------------------------------------------------------------------
# lens model
# ---------------------------------------------------------------------------------------------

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


def undistort_px(uv: np.ndarray, camera: Mapping | None) -> np.ndarray:
    """Raw pixels -> ideal (undistorted) pixels with ``cv2.undistortPointsIter(P=K)``."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    if not camera or not camera.get("dist") or not np.any(camera["dist"]):
        return uv.copy()
    import cv2

    K = np.asarray(camera["K"], float)
    d = np.asarray(camera["dist"], float)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    out = cv2.undistortPointsIter(uv.reshape(-1, 1, 2), K, d, None, K, crit)
    return out.reshape(-1, 2)


def distort_px(uv: np.ndarray, camera: Mapping | None) -> np.ndarray:
    """Ideal (undistorted) pixels -> raw pixels (``cv2.projectPoints`` of the normalised rays)."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    if not camera or not camera.get("dist") or not np.any(camera["dist"]):
        return uv.copy()
    import cv2

    K = np.asarray(camera["K"], float)
    d = np.asarray(camera["dist"], float)
    xn = (uv - K[:2, 2]) @ np.linalg.inv(K[:2, :2]).T
    rays = np.column_stack([xn, np.ones(len(xn))]).reshape(-1, 1, 3)
    out, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, d)
    return out.reshape(-1, 2)


# ---------------------------------------------------------------------------------------------
# Calibration object
# ---------------------------------------------------------------------------------------------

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


def _nan_to_none(o):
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
        survey errors). ``point_sigma_px`` adds the first-order effect of an isotropic error
        of the projected point itself (e.g. a detector's box jitter), ``sigma^2 J J^T``.
        Without samples (``n_monte_carlo = 0``) the calibration part is zero.
        """
        uv = np.asarray(uv, float).reshape(-1, 2)
        if warn:
            self._warn_hull(uv)
        cov = np.zeros((len(uv), 2, 2))
        if self.H_samples is not None and len(self.H_samples) > 1:
            und = undistort_px(uv, self.camera)
            S = self.H_samples
            chunk = max(1, COV_CHUNK // len(S))           # bounded memory per block
            for a in range(0, len(und), chunk):
                b = min(a + chunk, len(und))
                u, v = und[a:b, 0], und[a:b, 1]
                # broadcasting instead of a batched matmul: (K,1) * (n,) -> (K,n)
                r = [S[:, i, 0:1] * u + S[:, i, 1:2] * v + S[:, i, 2:3] for i in range(3)]
                with np.errstate(divide="ignore", invalid="ignore"):
                    X = r[0] / r[2]                                 # (K,n)
                    Y = r[1] / r[2]
                ok = np.isfinite(X) & np.isfinite(Y)
                cnt = ok.sum(0)
                X = np.where(ok, X, np.nan)
                Y = np.where(ok, Y, np.nan)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)   # all-NaN columns
                    dx = np.where(ok, X - np.nanmean(X, 0), 0.0)
                    dy = np.where(ok, Y - np.nanmean(Y, 0), 0.0)
                den = np.maximum(cnt - 1, 1)
                cov[a:b, 0, 0] = np.sum(dx * dx, 0) / den
                cov[a:b, 1, 1] = np.sum(dy * dy, 0) / den
                cov[a:b, 0, 1] = cov[a:b, 1, 0] = np.sum(dx * dy, 0) / den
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
                       uncertainty=unc, H_samples=samples, provenance=d.get("provenance"))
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


# ---------------------------------------------------------------------------------------------
# fitting pipeline
# ---------------------------------------------------------------------------------------------

def _residuals(H: np.ndarray, pts: pd.DataFrame, und: np.ndarray, camera,
               sec: Mapping) -> list[dict]:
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
    v = np.array([np.nan if x is None else x for x in vals], float)
    v = v[np.isfinite(v)]
    return float(np.sqrt(np.mean(v ** 2))) if len(v) else float("nan")


def _loo(pts: pd.DataFrame, und: np.ndarray, method: str, sec: Mapping, camera) -> list[dict]:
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


def monte_carlo(pts: pd.DataFrame, method: str, H: np.ndarray, params: Mapping,
                camera: Mapping | None = None) -> np.ndarray | None:
    """Monte-Carlo homography samples (K,3,3): the control points perturbed by N(0,
    click_sigma_px^2) per pixel axis and N(0, survey_sigma_m^2) per world axis, refitted by
    ``method`` (dlt_refined warm-starts from ``H``). Seeded by ``params.seed``."""
    sec = section(params)
    n = int(sec["n_monte_carlo"])
    cs, ss = float(sec["click_sigma_px"]), float(sec["survey_sigma_m"])
    if n <= 0 or (cs == 0 and ss == 0):
        return None
    rng = np.random.default_rng(int(sec["seed"]))
    uv = pts[["u", "v"]].to_numpy(float)
    xy = pts[["x", "y"]].to_numpy(float)
    out = np.empty((n, 3, 3))
    for k in range(n):
        uvk = uv + rng.normal(0.0, cs, uv.shape)
        xyk = xy + rng.normal(0.0, ss, xy.shape)
        Hk, _ = fit_homography(undistort_px(uvk, camera), xyk, method, sec, H0=H,
                               rng_seed=int(sec["seed"]) + k)
        out[k] = Hk if Hk is not None else np.nan
    return out[np.isfinite(out).all(axis=(1, 2))]


def fit(points: pd.DataFrame, params: Mapping | None = None, loo: bool = True
        ) -> Calibration:
    """Fit the calibration from validated control points (:func:`load_points`).

    Every method in ``params.methods`` is fitted; per-point residuals (m, px, noise-normalised),
    ``rms_m``, ``rms_px``, ``rms_norm``, ``max_m`` and the leave-one-out RMS are recorded per
    method in ``methods``; the lowest ``params.select_by`` figure wins (``rms_norm`` by
    default, dimensionless; ties within 0.1 % to the simpler method). Then the leave-one-
    out table of the chosen method and the Monte-Carlo samples are computed.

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
    samples = monte_carlo(pts, chosen, H, sec, camera)
    hull = _convex_hull(pts[["u", "v"]].to_numpy(float))
    return Calibration(
        H=H, method=chosen, methods=methods, residuals=methods[chosen]["residuals"],
        rms_m=methods[chosen]["rms_m"], rms_px=methods[chosen]["rms_px"], loo=loo_rows,
        loo_rms_m=loo_rms, world_frame=wf, camera=camera,
        image_size=list(sec["image_size"]) if sec.get("image_size") else None,
        hull_uv=hull,
        uncertainty={"click_sigma_px": float(sec["click_sigma_px"]),
                     "survey_sigma_m": float(sec["survey_sigma_m"]),
                     "n_monte_carlo": int(sec["n_monte_carlo"]),
                     "n_samples": 0 if samples is None else int(len(samples)),
                     "seed": int(sec["seed"]), "method": chosen},
        H_samples=samples)


def points_path(crossing: str, params: Mapping | None = None) -> Path:
    """The control-point file of a crossing (``calibration.points_file`` relative to
    ``data/raw/<crossing>``)."""
    p = Path(section(params)["points_file"])
    return p if p.is_absolute() else paths.raw_dir(crossing) / p


def video_size(path: str | os.PathLike) -> list[int] | None:
    """``[width, height]`` of a video file, or ``None`` when it cannot be opened."""
    try:
        from . import video

        info = video.probe(path)
        return [int(info.width), int(info.height)]
    except Exception:  # noqa: BLE001 - any container problem: size unknown
        return None


def preview_video(crossing: str, params: Mapping) -> tuple[Path, float]:
    """Video file and time (s) of the preview frame (``calibration.frame_for_preview``)."""
    sec = section(params)
    fp = sec["frame_for_preview"]
    clips = list(params.get("clips") or with_defaults({})["clips"])
    clip = fp["clip"] or clips[0]
    return paths.video_file(crossing, clip), float(fp["t"])


def read_frame(path: str | os.PathLike, t: float = 0.0) -> np.ndarray:
    """The frame (H,W,3 uint8 **RGB**) nearest to video time ``t`` s (true time from the
    timestamps file or PTS, via :func:`lib.video.grab`)."""
    from . import video

    p = Path(path)
    if not p.is_file():
        raise CalibrationError(f"{path}: video not found")
    fr = video.grab(p, float(t))
    return np.ascontiguousarray(fr.image[:, :, ::-1])


def calibrate(crossing: str, params: Mapping, out: str | os.PathLike | None = None,
              params_file: str | os.PathLike | None = None) -> Calibration:
    """End-to-end stage: read ``points.csv``, fit, add provenance, write ``calibration.json``.

    Parameters
    ----------
    crossing : str
        Crossing name.
    params : dict
        Validated params (full, with ``calibration`` section) or the section.
    out : path, optional
        Output file (default ``data/interim/<crossing>/calibration.json``).
    params_file : path, optional
        Params file, hashed into the provenance record.

    Nothing is written when the inputs are invalid (the error is raised first).
    """
    sec = section(params)
    src = points_path(crossing, params)
    pts = load_points(src, sec)
    if not sec.get("image_size"):
        vid, _ = preview_video(crossing, params)
        size = video_size(vid) if vid.is_file() else None
        if size:
            sec = dict(sec, image_size=size)
    cal = fit(pts, sec)
    inputs = [src] + ([paths.resolve(params_file)] if params_file else [])
    cal.provenance = provenance.record(STAGE, {"crossing": crossing, "calibration": sec}, inputs)
    cal.save(out or paths.calibration_file(crossing))
    return cal


# ---------------------------------------------------------------------------------------------
# picking control points (notebook 01)
# ---------------------------------------------------------------------------------------------

POINT_COLUMNS = {"xy": ["point_id", "u", "v", "x", "y"],
                 "latlon": ["point_id", "u", "v", "lat", "lon", "h"],
                 "en": ["point_id", "u", "v", "e", "n"]}


def _guard_target(path: Path, overwrite: bool, allow_raw: bool) -> None:
    try:
        raw = paths.data_dir().resolve() / "raw"
        inside_raw = raw in path.resolve().parents
    except OSError:
        inside_raw = False
    if inside_raw and not allow_raw:
        raise CalibrationError(f"{path}: refusing to write under data/raw (raw inputs are "
                               "immutable); choose another target (calibration.pick_output) or "
                               "pass allow_raw=True explicitly")
    if path.exists() and not overwrite:
        raise CalibrationError(f"{path}: exists; pass overwrite=True to replace it")


def picked_points_path(crossing: str, params: Mapping | None = None) -> Path:
    """Where notebook 01 saves its points (``calibration.pick_output`` or
    ``data/interim/<crossing>/points.picked.csv``)."""
    p = section(params)["pick_output"]
    return paths.resolve(p) if p else paths.interim_dir(crossing) / "points.picked.csv"


def points_frame(rows: Iterable[Mapping], world: str = "xy") -> pd.DataFrame:
    """Control-point table from rows of dicts (clicked ``u,v`` plus typed world values);
    missing values become empty cells."""
    cols = POINT_COLUMNS.get(world, POINT_COLUMNS["xy"])
    df = pd.DataFrame(list(rows))
    for c in cols:
        if c not in df:
            df[c] = np.nan
    extra = [c for c in df.columns if c not in cols]
    return df[cols + extra]


def save_points(df: pd.DataFrame, path: str | os.PathLike, params: Mapping | None = None,
                overwrite: bool = False, allow_raw: bool = False, validate: bool = True
                ) -> Path:
    """Validate and write a control-point table (CSV, atomically).

    Refuses to write under ``data/raw`` unless ``allow_raw`` and to replace an existing file
    unless ``overwrite``; with ``validate`` (default) the table must pass
    :func:`validate_points` (so a saved file is always loadable), and nothing is written
    otherwise. Returns the path.
    """
    p = Path(path)
    _guard_target(p, overwrite, allow_raw)
    df = df.copy()
    df.columns = [str(c).strip().lower() for c in df.columns]
    if validate:
        validate_points(df, params, source=p)
    keep = [c for c in ("point_id", "u", "v", "x", "y", "lat", "lon", "h", "e", "n")
            if c in df.columns]
    df = df[keep].copy()
    for c in keep[1:]:
        df[c] = pd.to_numeric(df[c], errors="coerce")
    # 12 significant digits: 1e-7 deg of latitude and 0.1 mm of S-JTSK coordinates survive
    return provenance.write_csv(p, df, float_format="%.12g")


def write_points_template(path: str | os.PathLike, uv: np.ndarray | None = None,
                          world: str = "xy", n: int = 8, overwrite: bool = False,
                          allow_raw: bool = False, ids: Sequence[str] | None = None) -> Path:
    """Write a CSV template to fill in: ``point_id,u,v`` (given or empty) plus empty world
    columns of ``world`` (xy, latlon or en). Loading it before it is filled gives an error
    listing the empty cells."""
    p = Path(path)
    _guard_target(p, overwrite, allow_raw)
    if uv is not None:
        uv = np.asarray(uv, float).reshape(-1, 2)
        n = len(uv)
    ids = list(ids) if ids is not None else [f"P{i + 1}" for i in range(n)]
    rows = [{"point_id": ids[i], "u": None if uv is None else round(float(uv[i, 0]), 2),
             "v": None if uv is None else round(float(uv[i, 1]), 2)} for i in range(n)]
    return provenance.write_csv(p, points_frame(rows, world))


def export_pick_sheet(frame: np.ndarray, path: str | os.PathLike, grid_px: int = 50,
                      points: pd.DataFrame | None = None, dpi: int = 100) -> Path:
    """Headless fallback of point picking: save the frame as PNG at native resolution with a
    labelled pixel grid every ``grid_px`` px (and existing points, if given), so a user can
    read ``u,v`` off an image viewer and fill in the CSV template."""
    from matplotlib.figure import Figure   # no pyplot: leaves the session's backend alone

    h, w = frame.shape[:2]
    fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi)
    ax = fig.add_axes([0, 0, 1, 1])
    ax.imshow(frame, extent=(0, w, h, 0), interpolation="nearest")
    for u in range(0, w + 1, grid_px):
        ax.axvline(u, color="yellow", lw=0.4, alpha=0.6)
        ax.text(u + 2, 10, str(u), color="yellow", fontsize=6)
    for v in range(0, h + 1, grid_px):
        ax.axhline(v, color="yellow", lw=0.4, alpha=0.6)
        ax.text(2, v - 2, str(v), color="yellow", fontsize=6)
    if points is not None and len(points):
        ax.plot(points["u"], points["v"], "r+", ms=10)
        for _, r in points.iterrows():
            ax.text(r["u"] + 4, r["v"] - 4, str(r["point_id"]), color="red", fontsize=7)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.axis("off")
    p = Path(path)
    with provenance.atomic_path(p) as tmp:
        fig.savefig(tmp, dpi=dpi)
    return p


# ---------------------------------------------------------------------------------------------
# drawing helpers (used by notebook 10)
# ---------------------------------------------------------------------------------------------

def world_grid_lines(cal: Calibration, step_m: float = 5.0, n_seg: int = 60
                     ) -> list[np.ndarray]:
    """Lines of a metric grid over the control points' world extent (plus one step), as image
    polylines (each (n_seg,2) px, NaN beyond the horizon)."""
    xy = _none_to_nan([[r["x"], r["y"]] for r in cal.residuals])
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

    xy = _none_to_nan([[r["x"], r["y"]] for r in cal.residuals])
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

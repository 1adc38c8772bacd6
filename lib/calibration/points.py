"""Control points: reading ``points.csv`` (``point_id``, clicked ``u, v`` px, surveyed world
coordinates), validating it (columns, cells, duplicates, collinearity, agreement of several
world groups) and converting its world coordinates to the local frame."""
from __future__ import annotations

import itertools
import os
import warnings
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from ..geodesy import GeodesyError, LocalFrame
from .errors import CalibrationError, CalibrationWarning
from .frames import WORLD_GROUPS, _estimate_frame, _frame_for, _to_local
from .params import section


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
    """Point ids of the rows selected by ``mask``, as strings."""
    return [str(x) for x in df.loc[mask, "point_id"].tolist()]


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
    """Raise :class:`CalibrationError` naming every pair of points whose ``cols`` lie within
    ``tol`` of each other."""
    a = df[list(cols)].to_numpy(float)
    dup = []
    for i, j in itertools.combinations(range(len(a)), 2):
        if np.hypot(*(a[i] - a[j])) <= tol:
            dup.append((str(df["point_id"].iat[i]), str(df["point_id"].iat[j])))
    if dup:
        pairs = "; ".join(f"{p} = {q}" for p, q in dup)
        raise CalibrationError(f"{source}: duplicate {what} ({','.join(cols)}): {pairs}")


def _world_columns(df: pd.DataFrame, world: str, source: str
                   ) -> tuple[list[str], str, list[str]]:
    """The world column groups of a control-point table and the one the frame is built on.

    Parameters
    ----------
    df : DataFrame
        Control points with lower-case column names.
    world : str
        ``calibration.world``: ``auto`` (the first group present, in the order of
        :data:`WORLD_GROUPS`) or a group name (``xy``, ``latlon``, ``en``).
    source : str
        File name used in error messages.

    Returns
    -------
    present, primary, used
        The complete groups present, the primary group, and the numeric columns to check
        (``u, v``, every present group's columns, and ``h`` beside ``lat, lon``).

    Raises
    ------
    CalibrationError
        ``point_id, u, v`` missing, a group only partly present, no group, or the group named
        by ``world`` unknown or absent.
    """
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
    return present, primary, used


def _to_numbers(df: pd.DataFrame, used: Sequence[str], source: str) -> None:
    """Strip the point ids and convert the ``used`` columns to numbers, in place.

    Raises
    ------
    CalibrationError
        Listing every empty point id and every empty, NaN or non-numeric cell (by CSV row,
        the header being row 1).
    """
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


def _check_rows(df: pd.DataFrame, present: Sequence[str], source: str) -> None:
    """Raise :class:`CalibrationError` for an empty table, duplicate point ids, or latitudes /
    longitudes out of range (degrees)."""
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


def _local_coordinates(df: pd.DataFrame, sec: Mapping, present: Sequence[str], primary: str,
                       source: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None,
                                             LocalFrame, str]:
    """Local world coordinates of the control points from the primary world group.

    The frame comes from the params origin / crs (:func:`lib.calibration.frames._frame_for`);
    when ``x, y`` stand beside geodetic coordinates and the params give no origin, the ``x, y``
    frame's origin is estimated by a translation (x east, y north assumed). Every other world
    group must agree with the primary one within ``calibration.consistency_tol_m``.

    Returns
    -------
    x, y, z, frame, origin_source
        Local coordinates (m; ``z`` None without heights), the frame and where its origin
        came from.

    Raises
    ------
    CalibrationError
        A bad origin / crs, a failed conversion, or world groups that disagree.
    """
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
    return x, y, z, frame, origin_source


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
    present, primary, used = _world_columns(df, sec["world"], source)
    _to_numbers(df, used, source)
    _check_rows(df, present, source)
    x, y, z, frame, origin_source = _local_coordinates(df, sec, present, primary, source)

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

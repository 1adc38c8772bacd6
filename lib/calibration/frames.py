"""World frames of the control points: the local metric frame (``x, y`` m) that surveyed
coordinates are converted to, whether given as local ``x, y``, WGS84 ``lat, lon[, h]`` or
projected ``e, n`` (``calibration.crs``), with the origin from the params, the points' centroid,
or estimated from ``x, y`` given beside geodetic coordinates."""
from __future__ import annotations

from typing import Mapping

import numpy as np
import pandas as pd

from ..geodesy import GeodesyError, LocalFrame
from .errors import CalibrationError


WORLD_GROUPS: dict[str, tuple[str, ...]] = {"xy": ("x", "y"), "latlon": ("lat", "lon"),
                                             "en": ("e", "n")}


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
    """Local ``x, y`` (m) and ``z`` (m, or None) of the control points from world group
    ``group`` (``xy``, ``latlon`` or ``en``) in ``frame``."""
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

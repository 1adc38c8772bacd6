"""Geodetic frames: WGS84 / projected CRS (EPSG:5514 S-JTSK Krovak, UTM, ...) <-> the local
metric world frame of a crossing, via pyproj.

The world frame is a local right-handed frame on the road plane: x east-ish, y north-ish,
z up, metres. Three kinds:

``local``
    Coordinates are given directly in metres (no geodetic reference).
``enu``
    Local East-North-Up tangent plane about a WGS84 origin ``(lat, lon, h)``; conversion is
    the PROJ pipeline ``cart`` (geodetic -> ECEF) + ``topocentric`` (ECEF -> ENU), exact to
    numerical precision (no map projection scale error).
``projected``
    A projected CRS (``crs``, e.g. ``"EPSG:5514"``) shifted by an origin ``(e, n)``:
    ``x = e - e0``, ``y = n - n0``. EPSG:5514 has axes (easting, northing) = (-Y, -X) of the
    classic S-JTSK Krovak, both negative in Czechia; pyproj's ``always_xy=True`` order is used.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pyproj import CRS, Transformer


class GeodesyError(ValueError):
    """Invalid frame definition or coordinates."""


def _enu_pipeline(lat0: float, lon0: float, h0: float) -> str:
    return ("+proj=pipeline +step +proj=axisswap +order=2,1 +step +proj=unitconvert "
            "+xy_in=deg +xy_out=rad +step +proj=cart +ellps=WGS84 "
            f"+step +proj=topocentric +ellps=WGS84 +lat_0={lat0!r} +lon_0={lon0!r} +h_0={h0!r}")


@dataclass
class LocalFrame:
    """The local metric world frame of a crossing.

    Parameters
    ----------
    kind : {"local", "enu", "projected"}
        See the module docstring.
    origin : dict
        ``{"lat", "lon", "h"}`` (degrees, degrees, metres ellipsoidal) for ``enu``;
        ``{"e", "n"}`` (metres in ``crs``) for ``projected``; ignored for ``local``.
    crs : str, optional
        Projected CRS for ``projected`` (e.g. ``"EPSG:5514"``, ``"EPSG:32633"``).
    """

    kind: str = "local"
    origin: dict = field(default_factory=dict)
    crs: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("local", "enu", "projected"):
            raise GeodesyError(f"world_frame.kind: unknown frame kind {self.kind!r} "
                               "(expected local, enu or projected)")
        if self.kind == "enu":
            for k in ("lat", "lon"):
                if k not in self.origin or self.origin[k] is None:
                    raise GeodesyError(f"world_frame.origin.{k}: required for an enu frame")
            self.origin = {"lat": float(self.origin["lat"]), "lon": float(self.origin["lon"]),
                           "h": float(self.origin.get("h") or 0.0)}
            if not (-90 <= self.origin["lat"] <= 90 and -180 <= self.origin["lon"] <= 360):
                raise GeodesyError(f"world_frame.origin: lat/lon out of range: {self.origin}")
        if self.kind == "projected":
            if not self.crs:
                raise GeodesyError("world_frame.crs: required for a projected frame "
                                   "(e.g. EPSG:5514)")
            try:
                crs = CRS.from_user_input(self.crs)
            except Exception as exc:  # pyproj raises CRSError
                raise GeodesyError(f"world_frame.crs: unknown CRS {self.crs!r}: {exc}") from exc
            if not crs.is_projected:
                raise GeodesyError(f"world_frame.crs: {self.crs!r} is not a projected CRS")
            for k in ("e", "n"):
                if k not in self.origin or self.origin[k] is None:
                    raise GeodesyError(f"world_frame.origin.{k}: required for a projected frame")
            self.origin = {"e": float(self.origin["e"]), "n": float(self.origin["n"])}

    # -- constructors ---------------------------------------------------------------------
    @classmethod
    def enu(cls, lat: float, lon: float, h: float = 0.0) -> "LocalFrame":
        """ENU frame about a WGS84 origin (degrees, degrees, metres)."""
        return cls("enu", {"lat": lat, "lon": lon, "h": h})

    @classmethod
    def projected(cls, crs: str, e: float, n: float) -> "LocalFrame":
        """Projected-CRS frame shifted by the origin ``(e, n)`` metres."""
        return cls("projected", {"e": e, "n": n}, crs)

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> "LocalFrame":
        """Inverse of :meth:`to_dict` (``None`` -> a ``local`` frame)."""
        if not d:
            return cls()
        return cls(d.get("kind", "local"), dict(d.get("origin") or {}), d.get("crs"))

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable description, stored in ``calibration.json`` as ``world_frame``."""
        return {"kind": self.kind, "origin": dict(self.origin), "crs": self.crs}

    # -- transforms -----------------------------------------------------------------------
    def _enu(self) -> Transformer:
        o = self.origin
        return Transformer.from_pipeline(_enu_pipeline(o["lat"], o["lon"], o["h"]))

    def _proj_from_wgs84(self) -> Transformer:
        return Transformer.from_crs("EPSG:4326", self.crs, always_xy=True)

    def from_wgs84(self, lat, lon, h=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """WGS84 latitude, longitude (deg) and ellipsoidal height (m) -> local x, y, z (m).

        For a ``projected`` frame, z is the height unchanged; a ``local`` frame cannot
        take geodetic input.
        """
        lat = np.asarray(lat, dtype=float)
        lon = np.asarray(lon, dtype=float)
        h = np.zeros_like(lat) if h is None else np.asarray(h, dtype=float) * np.ones_like(lat)
        if self.kind == "enu":
            x, y, z = self._enu().transform(lat, lon, h)
            return np.asarray(x), np.asarray(y), np.asarray(z)
        if self.kind == "projected":
            e, n = self._proj_from_wgs84().transform(lon, lat)
            return np.asarray(e) - self.origin["e"], np.asarray(n) - self.origin["n"], h
        raise GeodesyError("world_frame: a 'local' frame has no geodetic reference; set "
                           "calibration.origin (lat/lon/h) or calibration.crs + origin e/n")

    def to_wgs84(self, x, y, z=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Local x, y, z (m) -> WGS84 latitude, longitude (deg), ellipsoidal height (m)."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        z = np.zeros_like(x) if z is None else np.asarray(z, dtype=float) * np.ones_like(x)
        if self.kind == "enu":
            lat, lon, h = self._enu().transform(x, y, z, direction="INVERSE")
            return np.asarray(lat), np.asarray(lon), np.asarray(h)
        if self.kind == "projected":
            lon, lat = self._proj_from_wgs84().transform(x + self.origin["e"], y + self.origin["n"],
                                                         direction="INVERSE")
            return np.asarray(lat), np.asarray(lon), z
        raise GeodesyError("world_frame: a 'local' frame has no geodetic reference")

    def from_projected(self, e, n, crs: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Projected coordinates (m, in ``crs``, default the frame's) -> local x, y (m)."""
        e = np.asarray(e, dtype=float)
        n = np.asarray(n, dtype=float)
        crs = crs or self.crs
        if crs is None:
            raise GeodesyError("calibration.crs: a CRS is required for e,n coordinates")
        if self.kind == "projected" and CRS.from_user_input(crs) == CRS.from_user_input(self.crs):
            return e - self.origin["e"], n - self.origin["n"]
        lon, lat = Transformer.from_crs(crs, "EPSG:4326", always_xy=True).transform(e, n)
        x, y, _ = self.from_wgs84(lat, lon)
        return x, y

    def to_projected(self, x, y, crs: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Local x, y (m) -> projected coordinates in ``crs`` (default the frame's)."""
        crs = crs or self.crs
        if self.kind == "projected" and (crs is None or
                                         CRS.from_user_input(crs) == CRS.from_user_input(self.crs)):
            return np.asarray(x, float) + self.origin["e"], np.asarray(y, float) + self.origin["n"]
        lat, lon, _ = self.to_wgs84(x, y)
        e, n = Transformer.from_crs("EPSG:4326", crs, always_xy=True).transform(lon, lat)
        return np.asarray(e), np.asarray(n)

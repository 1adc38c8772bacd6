"""NMEA 0183 writer for the simulated roof-antenna GNSS receiver (20 Hz GGA + RMC).

GGA altitude field = ellipsoidal height with geoid separation 0.0 (so ``alt + sep`` is the
WGS84 ellipsoidal height); fix quality 4 (RTK fixed); times are UTC with two decimals.
"""
from __future__ import annotations

import datetime as dt
import math
from functools import reduce

__all__ = ["checksum", "sentence", "gga", "rmc", "format_lat", "format_lon"]


def checksum(body: str) -> str:
    """XOR of the characters between ``$`` and ``*``, two hex digits."""
    return f"{reduce(lambda a, c: a ^ ord(c), body, 0):02X}"


def sentence(body: str) -> str:
    return f"${body}*{checksum(body)}"


def format_lat(lat: float) -> tuple[str, str]:
    """Latitude (deg) -> ``ddmm.mmmmmmmm``, hemisphere (8 decimals of minutes ~ 0.02 mm)."""
    h = "N" if lat >= 0 else "S"
    a = abs(lat)
    d = int(a)
    m = (a - d) * 60
    if round(m, 8) >= 60:
        d, m = d + 1, 0.0
    return f"{d:02d}{m:011.8f}", h


def format_lon(lon: float) -> tuple[str, str]:
    h = "E" if lon >= 0 else "W"
    a = abs(lon)
    d = int(a)
    m = (a - d) * 60
    if round(m, 8) >= 60:
        d, m = d + 1, 0.0
    return f"{d:03d}{m:011.8f}", h


def _hms(t: dt.datetime) -> str:
    cs = int(round(t.microsecond / 1e4))
    base = t.replace(microsecond=0)
    if cs == 100:
        base, cs = base + dt.timedelta(seconds=1), 0
    return f"{base:%H%M%S}.{cs:02d}"


def gga(t: dt.datetime, lat: float, lon: float, h: float, talker: str = "GN",
        quality: int = 4, nsat: int = 14, hdop: float = 0.7) -> str:
    la, ns = format_lat(lat)
    lo, ew = format_lon(lon)
    body = (f"{talker}GGA,{_hms(t)},{la},{ns},{lo},{ew},{quality},{nsat:02d},{hdop:.1f},"
            f"{h:.4f},M,0.0,M,1.0,0000")
    return sentence(body)


def rmc(t: dt.datetime, lat: float, lon: float, speed_ms: float, course_deg: float,
        talker: str = "GN") -> str:
    la, ns = format_lat(lat)
    lo, ew = format_lon(lon)
    kn = speed_ms / 0.514444444
    body = (f"{talker}RMC,{_hms(t)},A,{la},{ns},{lo},{ew},{kn:.4f},{course_deg % 360:.3f},"
            f"{t:%d%m%y},,,D")
    return sentence(body)


def course_from_heading(heading_rad: float) -> float:
    """World-frame heading (atan2, x = east) -> course over ground (deg from north, cw)."""
    return (90.0 - math.degrees(heading_rad)) % 360.0

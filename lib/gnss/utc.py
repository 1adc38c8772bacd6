"""UTC time of GNSS fixes: POSIX seconds <-> ISO-8601 strings, and GPS time (seconds since the
GPS epoch) -> POSIX UTC with the leap-second table."""
from __future__ import annotations

import datetime as _dt

import numpy as np
import pandas as pd


GPS_EPOCH_POSIX = 315964800.0  # 1980-01-06T00:00:00Z
#: (first UTC day the value applies, GPS - UTC in s)
GPS_UTC_LEAP = [(_dt.date(2006, 1, 1), 14), (_dt.date(2009, 1, 1), 15), (_dt.date(2012, 7, 1), 16),
                (_dt.date(2015, 7, 1), 17), (_dt.date(2017, 1, 1), 18)]


def utc_iso(t: float) -> str:
    """POSIX seconds -> ``YYYY-MM-DDTHH:MM:SS.ffffffZ``."""
    return _dt.datetime.fromtimestamp(float(t), _dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def parse_utc(s: str | float | None) -> float | None:
    """ISO-8601 UTC string (or POSIX seconds) -> POSIX seconds; ``None`` passes through."""
    if s is None:
        return None
    if isinstance(s, (int, float)):
        return float(s)
    ts = pd.Timestamp(str(s))
    if ts.tzinfo is None:
        ts = ts.tz_localize("UTC")
    return ts.value / 1e9


def gps_to_posix(t_gps) -> np.ndarray:
    """Seconds since the GPS epoch (GPS time scale) -> POSIX UTC seconds (leap table >= 2006)."""
    t_gps = np.asarray(t_gps, float)
    approx = GPS_EPOCH_POSIX + t_gps
    leap = np.full_like(approx, 13.0)
    for day, n in GPS_UTC_LEAP:
        start = _dt.datetime(day.year, day.month, day.day, tzinfo=_dt.timezone.utc).timestamp()
        leap = np.where(approx - n >= start, n, leap)
    return approx - leap

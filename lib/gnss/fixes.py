"""The fixes table every GNSS reader returns (:data:`FIX_COLUMNS`), the :class:`ReadReport` of
what a reader kept and dropped, and local world coordinates of the fixes."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Mapping

import numpy as np
import pandas as pd

from ..geodesy import LocalFrame
from .utc import utc_iso


@dataclass
class ReadReport:
    """What a reader found and what it dropped (all counts are lines or epochs as named).

    Attributes
    ----------
    file : str
    format : str
        ``nmea`` or ``csv``.
    n_lines : int
        Non-blank lines in the file.
    sentences : dict
        Valid sentences per type (``GGA``, ``RMC``, ``VTG``, ``GST``, others).
    dropped : dict
        Line-level: ``bad_checksum`` (checksum wrong or missing), ``not_nmea`` (line is not a
        ``$``/``!`` sentence), ``unparseable`` (pynmea2 could not parse), ``unsupported``
        (valid sentence of a type not used). Epoch-level: ``no_fix`` (quality 0 / not accepted,
        RMC status V, empty position), ``low_satellites``, ``high_hdop``, ``duplicate_time``
        (same UTC time as an earlier kept fix, or a sentence repeated within its
        epoch), ``time_backwards`` (earlier than the previous kept fix), ``no_time`` (CSV
        rows without a time).
    n_epochs : int
        Distinct fix epochs assembled from the sentences (before the epoch filters).
    n_fixes : int
        Fixes kept.
    rate_hz : float or None
        1 / median interval of the kept fixes.
    n_gaps : int
        Intervals longer than 5 x the median interval.
    midnight_rollovers : int
        UTC day changes inferred from the time of day (no RMC date for that epoch).
    messages : list of str
        Human-readable notes, each naming the file.
    """

    file: str
    format: str = "nmea"
    n_lines: int = 0
    sentences: dict = field(default_factory=dict)
    dropped: dict = field(default_factory=lambda: {
        "bad_checksum": 0, "not_nmea": 0, "unparseable": 0, "unsupported": 0,
        "no_fix": 0, "low_satellites": 0, "high_hdop": 0, "duplicate_time": 0,
        "time_backwards": 0, "no_time": 0})
    n_epochs: int = 0
    n_fixes: int = 0
    rate_hz: float | None = None
    t_first_utc: str | None = None
    t_last_utc: str | None = None
    n_gaps: int = 0
    midnight_rollovers: int = 0
    messages: list = field(default_factory=list)

    def note(self, msg: str) -> None:
        """Add a message, prefixed with the file name."""
        self.messages.append(f"{self.file}: {msg}")

    def to_dict(self) -> dict:
        """The report as a plain dict."""
        return asdict(self)

    def summary(self) -> str:
        """One line: fixes kept, epochs, lines, drops and rate."""
        drops = ", ".join(f"{k}={v}" for k, v in self.dropped.items() if v)
        return (f"{self.file}: {self.n_fixes} fixes kept of {self.n_epochs} epochs "
                f"({self.n_lines} lines; dropped: {drops or 'none'}; rate "
                f"{self.rate_hz:.2f} Hz)" if self.rate_hz else
                f"{self.file}: {self.n_fixes} fixes kept of {self.n_epochs} epochs "
                f"({self.n_lines} lines; dropped: {drops or 'none'})")


FIX_COLUMNS = ["t_utc", "lat", "lon", "h", "fix_quality", "n_sats", "hdop", "speed_ms",
               "course_deg", "std_lat_m", "std_lon_m", "std_h_m", "line"]


def _empty_fixes() -> pd.DataFrame:
    """A fixes table with no rows."""
    return pd.DataFrame({c: pd.Series(dtype=float) for c in FIX_COLUMNS})


def _finish_report(df: pd.DataFrame, rep: ReadReport) -> None:
    """Fill the report's fix count, rate, gap count and first / last UTC time from ``df``."""
    rep.n_fixes = int(len(df))
    if len(df) >= 2:
        dt = np.diff(df["t_utc"].to_numpy())
        med = float(np.median(dt))
        rep.rate_hz = 1.0 / med if med > 0 else None
        rep.n_gaps = int(np.sum(dt > 5 * med)) if med > 0 else 0
    if len(df):
        rep.t_first_utc = utc_iso(df["t_utc"].iloc[0])
        rep.t_last_utc = utc_iso(df["t_utc"].iloc[-1])


def to_local(fixes: pd.DataFrame, frame: LocalFrame | Mapping | None) -> pd.DataFrame:
    """Add local world coordinates ``x, y, z`` (m) to a fixes table.

    ``frame`` is a :class:`LocalFrame` or the ``world_frame`` dict of ``calibration.json``.
    """
    if not isinstance(frame, LocalFrame):
        frame = LocalFrame.from_dict(frame)
    out = fixes.copy()
    if "e" in out.columns and "lat" not in out.columns:
        x, y = frame.from_projected(out["e"].to_numpy(), out["n"].to_numpy(), fixes.attrs.get("crs"))
        z = out["h"].to_numpy(float)
    else:
        h = out["h"].to_numpy(float)
        x, y, z = frame.from_wgs84(out["lat"].to_numpy(), out["lon"].to_numpy(),
                                   np.where(np.isfinite(h), h, 0.0))
    out["x"], out["y"], out["z"] = x, y, z
    return out

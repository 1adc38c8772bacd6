"""GNSS reference drives: NMEA / CSV readers, local frame, lever arm, smoothing, clock offset,
track association and video-vs-GNSS comparison metrics.

The stage (``notebooks/50-align-gnss.ipynb``) validates the video measurement with a test
vehicle carrying a GNSS antenna, as the reference study did with a 20 Hz RTK receiver.

Time bases
----------
GNSS time is the receiver's **own** UTC time of each fix (the ``hhmmss.ss`` field of GGA / RMC
plus the RMC date), as POSIX seconds (float64, s since 1970-01-01 UTC). The time at which a
logger received a sentence is never used. Video time ``t`` is seconds from the clip's first frame.
The alignment maps one to the other::

    t_gnss_rel = t_utc - t_ref_utc           # t_ref_utc = params gnss.video_start_utc
                                              #             (or the first fix when null)
    t_gnss_rel = t_video + clock_offset_s     # the estimated clock offset

so ``clock_offset_s`` is how much the GNSS clock is *ahead* of the video's nominal start time.

Frames
------
Positions are converted to the crossing's local world frame with :class:`lib.geodesy.LocalFrame`
(the ``world_frame`` stored in ``calibration.json``): WGS84 -> local ENU about the origin, or
projected CRS (e.g. EPSG:5514) shifted by the origin.

Lever arm
---------
The antenna is not the reference point of the video measurement (the footprint centre of the
box). ``lever_arm = (along_m, across_m)`` is the antenna position relative to the reference
point, ``along`` forward along the heading, ``across`` to the LEFT of the heading (metres)::

    antenna = reference + along * (cos h, sin h) + across * (-sin h, cos h)

Smoothing
---------
GNSS positions are smoothed per gap-free segment with the project's smoothers
(:mod:`lib.smoothing`: ``savgol``, ``spline``, ``butterworth``, ``rts``; same parameters as the
trajectory stage) through :func:`fit_smoother` ``(t, x, y, method, **params) -> f(t, deriv)``,
which also evaluates between fixes (cubic Hermite on position/velocity). Speed is the norm of
the velocity and the acceleration is the tangential one ``a = (v . a_vec) / |v|`` (signed along
travel, negative while braking).
"""
from __future__ import annotations

import datetime as _dt
import json
import math
import os
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np
import pandas as pd

from .geodesy import LocalFrame
from .params import defaults, section_params, with_defaults

KNOT_MS = 1852.0 / 3600.0
GPS_EPOCH_POSIX = 315964800.0  # 1980-01-06T00:00:00Z
#: (first UTC day the value applies, GPS - UTC in s)
GPS_UTC_LEAP = [(_dt.date(2006, 1, 1), 14), (_dt.date(2009, 1, 1), 15), (_dt.date(2012, 7, 1), 16),
                (_dt.date(2015, 7, 1), 17), (_dt.date(2017, 1, 1), 18)]


class GnssError(ValueError):
    """Unusable GNSS input; the message names the file (and the params key when relevant).

    ``report`` holds the :class:`ReadReport` when the error comes from a reader."""

    def __init__(self, message: str, report: "ReadReport | None" = None):
        super().__init__(message)
        self.report = report


class AssociationError(GnssError):
    """No track, or more than one track, of a clip is plausibly the GNSS vehicle."""

    def __init__(self, message: str, table: pd.DataFrame | None = None):
        super().__init__(message)
        self.table = table


# =========================================================================================
# read report
# =========================================================================================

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
        self.messages.append(f"{self.file}: {msg}")

    def to_dict(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        drops = ", ".join(f"{k}={v}" for k, v in self.dropped.items() if v)
        return (f"{self.file}: {self.n_fixes} fixes kept of {self.n_epochs} epochs "
                f"({self.n_lines} lines; dropped: {drops or 'none'}; rate "
                f"{self.rate_hz:.2f} Hz)" if self.rate_hz else
                f"{self.file}: {self.n_fixes} fixes kept of {self.n_epochs} epochs "
                f"({self.n_lines} lines; dropped: {drops or 'none'})")


FIX_COLUMNS = ["t_utc", "lat", "lon", "h", "fix_quality", "n_sats", "hdop", "speed_ms",
               "course_deg", "std_lat_m", "std_lon_m", "std_h_m", "line"]


# =========================================================================================
# NMEA
# =========================================================================================

def nmea_checksum(body: str) -> str:
    """XOR checksum (two upper-case hex digits) of the characters between ``$`` and ``*``."""
    c = 0
    for ch in body:
        c ^= ord(ch)
    return f"{c:02X}"


def _tod(s: str) -> float | None:
    """``hhmmss[.sss]`` -> seconds of the UTC day (keeps all fractional digits)."""
    s = (s or "").strip()
    if not re.fullmatch(r"\d{6}(\.\d+)?", s):
        return None
    return int(s[0:2]) * 3600 + int(s[2:4]) * 60 + float(s[4:])


def _deg(value: str, hemi: str, ndeg: int) -> float | None:
    """``(d)ddmm.mmmmm`` + hemisphere -> signed degrees (full precision of the field)."""
    value = (value or "").strip()
    if not value:
        return None
    try:
        d = int(value[:ndeg]) + float(value[ndeg:]) / 60.0
    except ValueError:
        return None
    return -d if hemi in ("S", "W") else d


def _float(s) -> float:
    try:
        return float(s)
    except (TypeError, ValueError):
        return float("nan")


def read_nmea(path: str | os.PathLike, *, fix_qualities: Sequence[int] = (1, 2, 3, 4, 5),
              min_satellites: int = 4, max_hdop: float | None = None,
              date: str | None = None, strict: bool = True) -> tuple[pd.DataFrame, ReadReport]:
    """Read an NMEA 0183 log (GGA, RMC, VTG, GST) into one row per accepted fix.

    Parameters
    ----------
    path : path
        The log. Sentences of one epoch share the UTC time of day; VTG (no time field) joins
        the epoch of the sentence before it.
    fix_qualities : sequence of int
        Accepted GGA fix qualities (0 invalid, 1 GPS, 2 DGPS, 4 RTK fixed, 5 RTK float,
        6 dead reckoning, ...). An RMC with status ``V`` is always "no fix".
    min_satellites : int
        Minimum GGA satellite count (epochs without GGA are not filtered on it).
    max_hdop : float, optional
        Maximum GGA HDOP.
    date : str, optional
        ``YYYY-MM-DD`` used when the file has no RMC date (GGA-only logs).
    strict : bool
        Raise :class:`GnssError` when no fix remains (else return an empty frame).

    Returns
    -------
    fixes : DataFrame
        Columns :data:`FIX_COLUMNS`: ``t_utc`` POSIX s (from the fix's own UTC time + date),
        ``lat, lon`` deg, ``h`` ellipsoidal height m (GGA altitude + geoid separation; NaN
        when absent), ``fix_quality, n_sats, hdop``, ``speed_ms`` (RMC or VTG),
        ``course_deg``, ``std_lat_m, std_lon_m, std_h_m`` (GST), ``line`` (1-based line number).
    report : ReadReport
        Counts of everything dropped, with messages naming the file.

    Raises
    ------
    GnssError
        Missing file; with ``strict``: empty file, not an NMEA file, or no usable fix.
    """
    import pynmea2

    p = Path(path)
    rep = ReadReport(file=str(p), format="nmea")
    if not p.is_file():
        raise GnssError(f"{p}: GNSS file not found", rep)
    raw = p.read_bytes()
    text = raw.decode("ascii", errors="replace")
    lines = [(i + 1, ln.strip()) for i, ln in enumerate(text.splitlines()) if ln.strip()]
    rep.n_lines = len(lines)
    if not lines:
        rep.note("empty file (no lines); no fixes read")
        if strict:
            raise GnssError(f"{p}: empty GNSS file (0 lines): nothing to read", rep)
        return _empty_fixes(), rep

    epochs: list[dict] = []
    cur: dict | None = None
    for lineno, ln in lines:
        start = max(ln.find("$"), ln.find("!"))
        if start < 0:
            rep.dropped["not_nmea"] += 1
            continue
        ln = ln[start:]           # tolerate a logger prefix (e.g. arrival time) before '$'
        star = ln.rfind("*")
        if star < 0 or len(ln) < star + 3 or \
                nmea_checksum(ln[1:star]) != ln[star + 1:star + 3].upper():
            rep.dropped["bad_checksum"] += 1
            continue
        try:
            msg = pynmea2.parse(ln[:star + 3], check=True)
        except pynmea2.ParseError:
            rep.dropped["unparseable"] += 1
            continue
        st = getattr(msg, "sentence_type", "?")
        if st not in ("GGA", "RMC", "VTG", "GST"):
            rep.dropped["unsupported"] += 1
            rep.sentences[st] = rep.sentences.get(st, 0) + 1
            continue
        rep.sentences[st] = rep.sentences.get(st, 0) + 1
        if st == "VTG":
            if cur is not None:
                cur["vtg_kmh"] = _float(msg.spd_over_grnd_kmph)
                cur.setdefault("course", _float(msg.true_track))
            continue
        tod = _tod(msg.data[0])
        if tod is None:
            rep.dropped["unparseable"] += 1
            continue
        key = int(round(tod * 1000))
        if cur is None or cur["key"] != key:
            cur = {"key": key, "tod": tod, "line": lineno, "types": set()}
            epochs.append(cur)
        elif st in cur["types"]:          # the same sentence type twice in a row, same time
            rep.dropped["duplicate_time"] += 1
            continue
        cur["types"].add(st)
        d = msg.data
        if st == "GGA":
            cur["gga"] = True
            cur["lat"] = _deg(d[1], d[2], 2)
            cur["lon"] = _deg(d[3], d[4], 3)
            cur["quality"] = int(d[5]) if d[5].strip().isdigit() else 0
            cur["n_sats"] = int(d[6]) if d[6].strip().isdigit() else -1
            cur["hdop"] = _float(d[7])
            alt, sep = _float(d[8]), _float(d[10]) if len(d) > 10 else float("nan")
            cur["h"] = alt + (0.0 if math.isnan(sep) else sep)
        elif st == "RMC":
            cur["rmc_status"] = d[1].strip()
            if "lat" not in cur or cur.get("lat") is None:
                cur["rmc_lat"] = _deg(d[2], d[3], 2)
                cur["rmc_lon"] = _deg(d[4], d[5], 3)
            cur["rmc_kn"] = _float(d[6])
            cur["course"] = _float(d[7])
            ds = d[8].strip()
            if re.fullmatch(r"\d{6}", ds):
                yy = int(ds[4:6])
                cur["date"] = _dt.date(2000 + yy if yy < 80 else 1900 + yy, int(ds[2:4]),
                                       int(ds[0:2]))
            if len(d) > 11 and d[11].strip() == "N":   # NMEA 2.3 mode indicator: not valid
                cur["rmc_status"] = "V"
        elif st == "GST":
            cur["std_lat"] = _float(d[5]) if len(d) > 5 else float("nan")
            cur["std_lon"] = _float(d[6]) if len(d) > 6 else float("nan")
            cur["std_h"] = _float(d[7]) if len(d) > 7 else float("nan")

    if not epochs:
        n_s = sum(rep.sentences.values())
        if rep.dropped["not_nmea"] == rep.n_lines:
            first = lines[0][1][:60]
            rep.note(f"not an NMEA 0183 file: none of {rep.n_lines} lines is a '$' sentence "
                     f"(first line: {first!r})")
            if strict:
                raise GnssError(f"{p}: not an NMEA 0183 file: none of its {rep.n_lines} lines "
                                f"is a '$...*hh' sentence (first line: {first!r}); for CSV "
                                "exports use a .csv name and params gnss.csv", rep)
        else:
            rep.note(f"no timed GGA/RMC/GST sentence among {rep.n_lines} lines "
                     f"({n_s} valid sentences; dropped {rep.dropped})")
            if strict:
                raise GnssError(f"{p}: no usable GGA/RMC sentence ({rep.summary()})", rep)
        return _empty_fixes(), rep
    rep.n_epochs = len(epochs)

    # ---- dates: RMC date, else neighbour's date with midnight roll-over -----------------
    first_dated = next((i for i, e in enumerate(epochs) if e.get("date")), None)
    if first_dated is None:
        if date is None:
            rep.note("no RMC date in the file and no gnss.date given")
            raise GnssError(f"{p}: the file has no RMC sentence with a date, so UTC times cannot "
                            "be placed on a day; set params gnss.date (YYYY-MM-DD)", rep)
        d0 = _dt.date.fromisoformat(str(date))
        epochs[0]["date"] = d0
        first_dated = 0
    for i in range(first_dated + 1, len(epochs)):
        e, prev = epochs[i], epochs[i - 1]
        if not e.get("date"):
            e["date"] = prev["date"]
            if e["tod"] < prev["tod"] - 43200:
                e["date"] = prev["date"] + _dt.timedelta(days=1)
                rep.midnight_rollovers += 1
    for i in range(first_dated - 1, -1, -1):
        e, nxt = epochs[i], epochs[i + 1]
        e["date"] = nxt["date"]
        if e["tod"] > nxt["tod"] + 43200:
            e["date"] = nxt["date"] - _dt.timedelta(days=1)
            rep.midnight_rollovers += 1
    if rep.midnight_rollovers:
        rep.note(f"{rep.midnight_rollovers} UTC midnight roll-over(s) inferred from the time of day")

    # ---- epoch filters and time order ----------------------------------------------------
    accepted = set(int(q) for q in fix_qualities)
    rows = []
    last_t = -np.inf
    seen: set[int] = set()
    for e in epochs:
        t = (_dt.datetime(e["date"].year, e["date"].month, e["date"].day,
                          tzinfo=_dt.timezone.utc).timestamp() + e["tod"])
        lat = e.get("lat") if e.get("gga") else e.get("rmc_lat")
        lon = e.get("lon") if e.get("gga") else e.get("rmc_lon")
        if e.get("gga") and e.get("lat") is None:
            lat, lon = e.get("rmc_lat"), e.get("rmc_lon")
        no_fix = (lat is None or lon is None
                  or (e.get("gga") and e.get("quality", 0) not in accepted)
                  or e.get("rmc_status", "A") != "A")
        if no_fix:
            rep.dropped["no_fix"] += 1
            continue
        if e.get("gga") and 0 <= e.get("n_sats", -1) < min_satellites:
            rep.dropped["low_satellites"] += 1
            continue
        if max_hdop is not None and e.get("gga") and e.get("hdop", 0) > max_hdop:
            rep.dropped["high_hdop"] += 1
            continue
        tkey = int(round(t * 1000))
        if tkey in seen:
            rep.dropped["duplicate_time"] += 1
            continue
        if t < last_t:
            rep.dropped["time_backwards"] += 1
            continue
        seen.add(tkey)
        last_t = t
        spd = e.get("rmc_kn", float("nan")) * KNOT_MS
        if math.isnan(spd):
            spd = e.get("vtg_kmh", float("nan")) / 3.6
        rows.append((t, lat, lon, e.get("h", float("nan")), e.get("quality", -1),
                     e.get("n_sats", -1), e.get("hdop", float("nan")), spd,
                     e.get("course", float("nan")), e.get("std_lat", float("nan")),
                     e.get("std_lon", float("nan")), e.get("std_h", float("nan")), e["line"]))
    for k, what in [("no_fix", "epochs without a valid fix"),
                    ("low_satellites", f"epochs with fewer than {min_satellites} satellites"),
                    ("high_hdop", f"epochs with HDOP > {max_hdop}"),
                    ("duplicate_time", "epochs repeating an earlier UTC time"),
                    ("time_backwards", "epochs earlier than the previous fix"),
                    ("bad_checksum", "lines with a wrong or missing checksum"),
                    ("not_nmea", "lines that are not NMEA sentences"),
                    ("unparseable", "sentences pynmea2 could not parse")]:
        if rep.dropped[k]:
            rep.note(f"dropped {rep.dropped[k]} {what}")
    df = pd.DataFrame(rows, columns=FIX_COLUMNS)
    _finish_report(df, rep)
    if df.empty and strict:
        raise GnssError(f"{p}: no usable fix ({rep.summary()})", rep)
    return df, rep


def _empty_fixes() -> pd.DataFrame:
    return pd.DataFrame({c: pd.Series(dtype=float) for c in FIX_COLUMNS})


def _finish_report(df: pd.DataFrame, rep: ReadReport) -> None:
    rep.n_fixes = int(len(df))
    if len(df) >= 2:
        dt = np.diff(df["t_utc"].to_numpy())
        med = float(np.median(dt))
        rep.rate_hz = 1.0 / med if med > 0 else None
        rep.n_gaps = int(np.sum(dt > 5 * med)) if med > 0 else 0
    if len(df):
        rep.t_first_utc = utc_iso(df["t_utc"].iloc[0])
        rep.t_last_utc = utc_iso(df["t_utc"].iloc[-1])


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


def write_nmea(path: str | os.PathLike | None, t_utc, lat, lon, h=None, *, speed_ms=None,
               course_deg=None, quality: int = 4, n_sats: int = 12, hdop: float = 0.7,
               talker: str = "GN", vtg: bool = False, gst_sigma_m: float | None = None) -> str:
    """Write GGA + RMC (+ VTG, GST) sentences, 8 decimals of minutes (2e-5 m), ms times.

    Used by the tests (round trip) and for exporting; the simulator has its own writer.
    Returns the text; writes it atomically to ``path`` when given.
    """
    t_utc = np.atleast_1d(np.asarray(t_utc, float))
    lat, lon = np.atleast_1d(lat).astype(float), np.atleast_1d(lon).astype(float)
    h = np.zeros_like(lat) if h is None else np.broadcast_to(np.asarray(h, float), lat.shape)
    spd = np.zeros_like(lat) if speed_ms is None else np.broadcast_to(np.asarray(speed_ms, float), lat.shape)
    crs = np.zeros_like(lat) if course_deg is None else np.broadcast_to(np.asarray(course_deg, float), lat.shape)
    out = []

    def fmt(v, ndeg, pos, neg):
        a = abs(v)
        d = int(a)
        m = (a - d) * 60.0
        if round(m, 8) >= 60.0:
            d, m = d + 1, 0.0
        return f"{d:0{ndeg}d}{m:011.8f}", pos if v >= 0 else neg

    for i in range(len(t_utc)):
        ms = int(round(t_utc[i] * 1000))
        dt = _dt.datetime.fromtimestamp(ms // 1000, _dt.timezone.utc)
        hms = f"{dt:%H%M%S}.{ms % 1000:03d}"
        la, lah = fmt(lat[i], 2, "N", "S")
        lo, loh = fmt(lon[i], 3, "E", "W")
        body = (f"{talker}GGA,{hms},{la},{lah},{lo},{loh},{quality},{n_sats:02d},{hdop:.1f},"
                f"{h[i]:.4f},M,0.0000,M,,")
        out.append(f"${body}*{nmea_checksum(body)}")
        body = (f"{talker}RMC,{hms},A,{la},{lah},{lo},{loh},{spd[i] / KNOT_MS:.3f},"
                f"{crs[i] % 360:.2f},{dt:%d%m%y},,,D")
        out.append(f"${body}*{nmea_checksum(body)}")
        if vtg:
            body = f"{talker}VTG,{crs[i] % 360:.2f},T,,M,{spd[i] / KNOT_MS:.3f},N,{spd[i] * 3.6:.3f},K,D"
            out.append(f"${body}*{nmea_checksum(body)}")
        if gst_sigma_m is not None:
            s = gst_sigma_m
            body = f"{talker}GST,{hms},{s:.3f},{s:.3f},{s:.3f},0.0,{s:.3f},{s:.3f},{2 * s:.3f}"
            out.append(f"${body}*{nmea_checksum(body)}")
    text = "\r\n".join(out) + ("\r\n" if out else "")
    if path is not None:
        from .provenance import atomic_write
        with atomic_write(path, "w", newline="") as f:
            f.write(text)
    return text


# =========================================================================================
# CSV
# =========================================================================================

def read_csv(path: str | os.PathLike, mapping: Mapping[str, Any], *,
             strict: bool = True) -> tuple[pd.DataFrame, ReadReport]:
    """Read a receiver/controller CSV export with a column mapping (params ``gnss.csv``).

    Parameters
    ----------
    mapping : dict
        ``time`` (column), ``time_format`` (``iso`` | ``unix_s`` | ``unix_ms`` |
        ``gps_s`` (s since the GPS epoch, converted with the leap-second table)), and either
        ``lat, lon[, h]`` (WGS84 deg, m) or ``e, n`` with ``crs`` (EPSG code), optionally
        ``quality`` and ``min_quality``, and ``delimiter``.

    Returns
    -------
    fixes, report
        As :func:`read_nmea`; projected input gives columns ``e, n`` (and ``crs`` in
        ``fixes.attrs``) instead of ``lat, lon``.
    """
    p = Path(path)
    rep = ReadReport(file=str(p), format="csv")
    if not p.is_file():
        raise GnssError(f"{p}: GNSS file not found", rep)
    if p.stat().st_size == 0:
        rep.note("empty file")
        if strict:
            raise GnssError(f"{p}: empty GNSS CSV file", rep)
        return _empty_fixes(), rep
    mapping = {**defaults("gnss", "csv"), **mapping}
    try:
        df = pd.read_csv(p, sep=mapping["delimiter"])
    except Exception as exc:
        raise GnssError(f"{p}: cannot read as CSV: {exc}", rep) from exc
    rep.n_lines = len(df)
    tcol = mapping["time"]
    proj = bool(mapping["e"])
    need = [tcol] + ([mapping["e"], mapping["n"]] if proj else [mapping["lat"], mapping["lon"]])
    missing = [c for c in need if c not in df.columns]
    if missing:
        raise GnssError(f"{p}: column(s) {missing} not in the file (columns: {list(df.columns)}); "
                        "set params gnss.csv.time/lat/lon (or e/n)", rep)
    fmt = mapping["time_format"]
    tv = df[tcol]
    if fmt == "iso":
        ts = pd.to_datetime(tv, utc=True, errors="coerce")
        t = (ts - pd.Timestamp("1970-01-01", tz="UTC")).dt.total_seconds().to_numpy()
    elif fmt in ("unix_s", "unix_ms", "gps_s"):
        t = pd.to_numeric(tv, errors="coerce").to_numpy(float)
        if fmt == "unix_ms":
            t = t / 1000.0
        if fmt == "gps_s":
            t = gps_to_posix(t)
    else:
        raise GnssError(f"{p}: params gnss.csv.time_format: unknown {fmt!r}")
    out = pd.DataFrame({"t_utc": t})
    if proj:
        out["e"] = pd.to_numeric(df[mapping["e"]], errors="coerce")
        out["n"] = pd.to_numeric(df[mapping["n"]], errors="coerce")
        if not mapping["crs"]:
            raise GnssError(f"{p}: params gnss.csv.crs: an EPSG code is required for e,n columns")
        out.attrs["crs"] = mapping["crs"]
    else:
        out["lat"] = pd.to_numeric(df[mapping["lat"]], errors="coerce")
        out["lon"] = pd.to_numeric(df[mapping["lon"]], errors="coerce")
    hcol = mapping["h"]
    out["h"] = pd.to_numeric(df[hcol], errors="coerce") if hcol and hcol in df else np.nan
    qcol = mapping["quality"]
    out["fix_quality"] = pd.to_numeric(df[qcol], errors="coerce") if qcol and qcol in df else -1
    out["line"] = np.arange(len(df)) + 2
    rep.n_epochs = len(out)
    bad_t = ~np.isfinite(out["t_utc"].to_numpy())
    rep.dropped["no_time"] = int(bad_t.sum())
    pos = out[["e", "n"] if proj else ["lat", "lon"]].to_numpy()
    no_fix = ~bad_t & ~np.all(np.isfinite(pos), axis=1)
    if qcol and mapping["min_quality"] is not None:
        no_fix |= ~bad_t & (out["fix_quality"].to_numpy() < mapping["min_quality"])
    rep.dropped["no_fix"] = int(no_fix.sum())
    out = out[~bad_t & ~no_fix]
    keep, last, seen = [], -np.inf, set()
    for t in out["t_utc"].to_numpy():
        k = int(round(t * 1000))
        if k in seen:
            rep.dropped["duplicate_time"] += 1
            keep.append(False)
        elif t < last:
            rep.dropped["time_backwards"] += 1
            keep.append(False)
        else:
            seen.add(k)
            last = t
            keep.append(True)
    out = out[np.asarray(keep, bool)].reset_index(drop=True)
    for k, v in rep.dropped.items():
        if v:
            rep.note(f"dropped {v} rows ({k})")
    _finish_report(out, rep)
    if out.empty and strict:
        raise GnssError(f"{p}: no usable fix ({rep.summary()})", rep)
    return out, rep


def gps_to_posix(t_gps) -> np.ndarray:
    """Seconds since the GPS epoch (GPS time scale) -> POSIX UTC seconds (leap table >= 2006)."""
    t_gps = np.asarray(t_gps, float)
    approx = GPS_EPOCH_POSIX + t_gps
    leap = np.full_like(approx, 13.0)
    for day, n in GPS_UTC_LEAP:
        start = _dt.datetime(day.year, day.month, day.day, tzinfo=_dt.timezone.utc).timestamp()
        leap = np.where(approx - n >= start, n, leap)
    return approx - leap


def read_gnss(path: str | os.PathLike, gnss_params: Mapping[str, Any] | None = None, *,
              strict: bool = True) -> tuple[pd.DataFrame, ReadReport]:
    """Read an NMEA log or a CSV export (by suffix) with the params ``gnss`` section."""
    g = section_params("gnss", gnss_params)
    p = Path(path)
    if p.suffix.lower() == ".csv":
        return read_csv(p, g["csv"], strict=strict)
    return read_nmea(p, fix_qualities=g["fix_qualities"], min_satellites=g["min_satellites"],
                     max_hdop=g["max_hdop"], date=g["date"], strict=strict)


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


# =========================================================================================
# lever arm and heading
# =========================================================================================

def lever_offset(heading, along_m: float, across_m: float) -> tuple[np.ndarray, np.ndarray]:
    """World offset (dx, dy) of the antenna from the reference point for headings (rad)."""
    c, s = np.cos(heading), np.sin(heading)
    return along_m * c - across_m * s, along_m * s + across_m * c


def antenna_to_reference(x, y, heading, along_m: float = 0.0, across_m: float = 0.0):
    """Reference-point positions from antenna positions (m) and heading (rad)."""
    dx, dy = lever_offset(heading, along_m, across_m)
    return np.asarray(x) - dx, np.asarray(y) - dy


def reference_to_antenna(x, y, heading, along_m: float = 0.0, across_m: float = 0.0):
    """Antenna positions from reference-point positions (inverse of :func:`antenna_to_reference`)."""
    dx, dy = lever_offset(heading, along_m, across_m)
    return np.asarray(x) + dx, np.asarray(y) + dy


def heading_from_velocity(vx, vy, min_speed_ms: float = 0.5) -> np.ndarray:
    """atan2 heading (rad) of a velocity series; below ``min_speed_ms`` the last (or next)
    valid heading is held (a stopped car keeps its heading)."""
    vx, vy = np.asarray(vx, float), np.asarray(vy, float)
    hd = np.arctan2(vy, vx)
    ok = np.hypot(vx, vy) >= min_speed_ms
    if not ok.any():
        return np.zeros_like(hd)
    idx = np.where(ok, np.arange(len(hd)), -1)
    idx = np.maximum.accumulate(idx)
    first = int(np.argmax(ok))
    idx[idx < 0] = first
    return hd[idx]


# =========================================================================================
# smoothing (small interface; lib.smoothing may replace the implementations)
# =========================================================================================

def smoothing_from_params(sec: Mapping[str, Any] | None) -> dict:
    """params ``gnss.smoothing`` (``{method, <method>: {...}}``) -> ``{"method", **params}``
    with the method's parameters filled from the schema defaults of
    ``gnss.smoothing.<method>``; an already flat dict (``method`` and parameters) gives its
    parameters over those defaults; ``None`` or ``{}`` gives the defaults."""
    sec = dict(sec or {})
    flat = {k: v for k, v in sec.items() if k != "method" and not isinstance(v, Mapping)}
    sm = section_params("gnss", {"smoothing": {k: v for k, v in sec.items() if k not in flat}})
    method = sm["smoothing"]["method"]
    return {"method": method, **(sm["smoothing"].get(method) or {}), **flat}


SmoothFn = Callable[[np.ndarray, int], tuple[np.ndarray, np.ndarray]]


def fit_smoother(t, x, y, method: str = "spline", **kw) -> SmoothFn:
    """Fit a smoother to one gap-free segment; return ``f(t, deriv) -> (x, y)``.

    Parameters
    ----------
    t : (N,) s, strictly increasing (irregular sampling allowed)
    x, y : (N,) m
    method : str
        One of :data:`lib.smoothing.METHODS` (``savgol``, ``spline``, ``butterworth``, ``rts``;
        parameters and units as documented there, e.g. ``spline`` ``lam`` in s^4,
        ``butterworth`` ``cutoff_hz``), applied on the fix times; off-grid values come from a
        cubic Hermite interpolation of (position, velocity) and (velocity, acceleration).
        ``spline_analytic``: ``scipy.interpolate.make_smoothing_spline`` with ``lam_s3``
        (unweighted penalty, s^3), evaluated analytically (no lib.smoothing dependency).
    """
    t = np.asarray(t, float)
    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(t) < 5:
        raise GnssError(f"smoothing: a segment needs at least 5 fixes, got {len(t)}")
    if method in defaults("gnss", "smoothing"):
        kw = {**defaults("gnss", "smoothing", method), **kw}
    if method == "spline_analytic":
        from scipy.interpolate import make_smoothing_spline
        lam = kw["lam_s3"]
        sx = make_smoothing_spline(t, x, lam=lam)
        sy = make_smoothing_spline(t, y, lam=lam)
        ders = {0: (sx, sy)}

        def f(tt, deriv=0):
            if deriv not in ders:
                ders[deriv] = (sx.derivative(deriv), sy.derivative(deriv))
            a, b = ders[deriv]
            return a(tt), b(tt)
        return f
    from scipy.interpolate import CubicHermiteSpline
    from . import smoothing as S
    if method not in S.METHODS:
        raise GnssError(f"params gnss.smoothing.method: unknown smoother {method!r} (expected "
                        f"one of {', '.join(S.METHODS)} or spline_analytic)")
    try:
        xs, v, a = S.smooth(t, np.column_stack([x, y]), method, track="GNSS", **kw)
    except S.SmoothingError as exc:
        raise GnssError(f"params gnss.smoothing: {exc}") from exc
    hp = CubicHermiteSpline(t, xs, v, axis=0)
    hv = CubicHermiteSpline(t, v, a, axis=0)

    def f(tt, deriv=0):
        tt = np.asarray(tt, float)
        if deriv == 0:
            r = hp(tt)
        elif deriv == 1:
            r = hv(tt)
        else:
            r = np.column_stack([np.interp(tt, t, a[:, 0]), np.interp(tt, t, a[:, 1])])
        return r[..., 0], r[..., 1]
    return f


def segments(t, alpha: float = 5.0, min_gap_s: float = 0.5) -> np.ndarray:
    """Segment index per sample: a new segment where dt > max(alpha * median(dt), min_gap_s)."""
    t = np.asarray(t, float)
    if len(t) < 2:
        return np.zeros(len(t), int)
    dt = np.diff(t)
    thr = max(alpha * float(np.median(dt)), min_gap_s)
    return np.concatenate([[0], np.cumsum(dt > thr)])


class GnssTrack:
    """Smoothed GNSS trajectory of the vehicle's reference point, evaluable at any time.

    Parameters
    ----------
    t : (N,) s
        GNSS times (``t_utc - t_ref``).
    x, y : (N,) m
        Antenna positions in the local world frame.
    lever_arm : (along_m, across_m)
        Antenna position relative to the reference point (see the module docstring).
    smoothing : dict
        ``{"method": ..., **params}`` for :func:`fit_smoother`.
    gap_alpha : float
        Segment split factor on the median interval (never smooth across a gap).
    """

    def __init__(self, t, x, y, lever_arm: Sequence[float] = (0.0, 0.0),
                 smoothing: Mapping[str, Any] | None = None, gap_alpha: float = 5.0,
                 min_speed_ms: float = 0.5):
        sm = smoothing_from_params(smoothing)
        method = sm.pop("method")
        self.smoothing = {"method": method, **sm}
        t = np.asarray(t, float)
        x, y = np.asarray(x, float), np.asarray(y, float)
        self.t_raw, self.x_ant, self.y_ant = t, x, y
        self.lever_arm = (float(lever_arm[0]), float(lever_arm[1]))
        seg = segments(t, gap_alpha)
        self.bounds: list[tuple[float, float]] = []
        self.fns: list[SmoothFn] = []
        xr, yr = x.copy(), y.copy()
        for k in np.unique(seg):
            m = seg == k
            if m.sum() < 5:
                continue
            f = fit_smoother(t[m], x[m], y[m], method, **sm)
            if any(self.lever_arm):
                vx, vy = f(t[m], 1)
                hd = heading_from_velocity(vx, vy, min_speed_ms)
                xr[m], yr[m] = antenna_to_reference(x[m], y[m], hd, *self.lever_arm)
                f = fit_smoother(t[m], xr[m], yr[m], method, **sm)
            self.bounds.append((float(t[m][0]), float(t[m][-1])))
            self.fns.append(f)
        if not self.fns:
            raise GnssError("GNSS track: no segment with at least 5 fixes")
        self.x_ref_raw, self.y_ref_raw = xr, yr
        self.min_speed_ms = min_speed_ms
        # distance along the path: cumulative integral of speed on a fine grid per segment
        self._s_grid = []
        s0 = 0.0
        for (a, b), f in zip(self.bounds, self.fns):
            tg = np.linspace(a, b, max(int((b - a) / 0.01) + 1, 2))
            vx, vy = f(tg, 1)
            sp = np.hypot(vx, vy)
            s = s0 + np.concatenate([[0], np.cumsum(0.5 * (sp[1:] + sp[:-1]) * np.diff(tg))])
            self._s_grid.append((tg, s))
            s0 = s[-1]

    @property
    def t_start(self) -> float:
        return self.bounds[0][0]

    @property
    def t_end(self) -> float:
        return self.bounds[-1][1]

    def evaluate(self, t) -> pd.DataFrame:
        """Reference-point kinematics at times ``t`` (s, GNSS time base).

        Returns a DataFrame with ``t, x, y, vx, vy, ax, ay, v, a, s, heading, valid``; rows
        outside the GNSS coverage (or in a gap) are NaN with ``valid`` False.
        """
        t = np.atleast_1d(np.asarray(t, float))
        n = len(t)
        cols = {k: np.full(n, np.nan) for k in ("x", "y", "vx", "vy", "ax", "ay", "s")}
        valid = np.zeros(n, bool)
        for (a, b), f, (tg, sg) in zip(self.bounds, self.fns, self._s_grid):
            m = (t >= a) & (t <= b)
            if not m.any():
                continue
            valid |= m
            cols["x"][m], cols["y"][m] = f(t[m], 0)
            cols["vx"][m], cols["vy"][m] = f(t[m], 1)
            cols["ax"][m], cols["ay"][m] = f(t[m], 2)
            cols["s"][m] = np.interp(t[m], tg, sg)
        v = np.hypot(cols["vx"], cols["vy"])
        with np.errstate(invalid="ignore", divide="ignore"):
            a_t = (cols["vx"] * cols["ax"] + cols["vy"] * cols["ay"]) / v
        out = pd.DataFrame({"t": t, **cols, "v": v, "a": a_t})
        hd = np.full(n, np.nan)
        if valid.any():
            hd[valid] = heading_from_velocity(cols["vx"][valid], cols["vy"][valid], self.min_speed_ms)
        out["heading"] = hd
        out["valid"] = valid
        return out


# =========================================================================================
# clock offset, association, comparison
# =========================================================================================

def _track_arrays(track: pd.DataFrame) -> tuple[np.ndarray, ...]:
    tr = track.sort_values("t")
    return (tr["t"].to_numpy(float), tr["x"].to_numpy(float), tr["y"].to_numpy(float),
            tr["v"].to_numpy(float))


def _eval_lags(t, gtrack: GnssTrack, lags, keys=("x", "y", "v", "valid")):
    """GNSS evaluated at ``t + L`` for every lag: dict of (n_lags, n) arrays."""
    tt = (np.asarray(lags, float)[:, None] + t[None, :]).ravel()
    g = gtrack.evaluate(tt)
    shp = (len(lags), len(t))
    return {k: g[k].to_numpy().reshape(shp) for k in keys}


def _pos_rms_scan(t, x, y, gtrack: GnssTrack, lags, min_overlap_s: float):
    """RMS distance (m) and overlap (s) of the track vs the GNSS path for each lag."""
    G = _eval_lags(t, gtrack, lags)
    m = G["valid"] & np.isfinite(x)[None, :] & np.isfinite(y)[None, :]
    d2 = np.where(m, (x[None, :] - G["x"]) ** 2 + (y[None, :] - G["y"]) ** 2, 0.0)
    cnt = m.sum(axis=1)
    tmax = np.where(m, t[None, :], -np.inf).max(axis=1)
    tmin = np.where(m, t[None, :], np.inf).min(axis=1)
    ov = np.where(cnt > 0, tmax - tmin, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(d2.sum(axis=1) / cnt)
    rms[(cnt < 3) | (ov < min_overlap_s)] = np.inf
    return rms, ov


def _speed_xcorr(t, v, gtrack: GnssTrack, lags, min_overlap_s: float):
    """Normalised cross-correlation of the speed profiles for each lag (NaN when < overlap)."""
    G = _eval_lags(t, gtrack, lags)
    m = G["valid"] & np.isfinite(v)[None, :]
    cnt = m.sum(axis=1)
    tmax = np.where(m, t[None, :], -np.inf).max(axis=1)
    tmin = np.where(m, t[None, :], np.inf).min(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        va = np.where(m, v[None, :], 0.0)
        vb = np.where(m, G["v"], 0.0)
        ma, mb = va.sum(1) / cnt, vb.sum(1) / cnt
        a = np.where(m, va - ma[:, None], 0.0)
        b = np.where(m, vb - mb[:, None], 0.0)
        out = (a * b).sum(1) / np.sqrt((a * a).sum(1) * (b * b).sum(1))
    out[(cnt < 5) | (tmax - tmin < min_overlap_s)] = np.nan
    return out


def estimate_clock_offset(track: pd.DataFrame, gtrack: GnssTrack, *, initial_s: float = 0.0,
                          search_s: float = 5.0, coarse_step_s: float = 0.02,
                          refine_window_s: float = 1.0, min_overlap_s: float = 2.0,
                          min_speed_std_ms: float = 0.3, skip_first_s: float = 0.0,
                          robust: bool = True, fit_bias: bool = True) -> dict:
    """Clock offset ``L`` such that ``t_gnss = t_video + L``, with an uncertainty.

    1. Coarse: normalised cross-correlation of the speed profiles over
       ``initial_s +- search_s`` (step ``coarse_step_s``); when the video speed varies less than
       ``min_speed_std_ms`` (constant speed: the correlation is flat) the coarse value is the
       minimum of the position RMS instead.
    2. Refine: least squares on positions, ``min_L sum |p_video(t_i) - p_gnss(t_i + L) - b|^2``
       over ``coarse +- refine_window_s`` (bounded scalar minimisation). With ``fit_bias``
       (and a speed profile that varies, i.e. the coarse step was the speed correlation) the
       constant 2-D position bias ``b`` of the video (calibration, reference point: a few
       decimetres) is a free nuisance parameter (for each ``L`` its least-squares value, the
       mean residual); otherwise ``b = 0``. Without it an along-track bias ``b`` moves the
       clock by ``b / v`` (0.2 m at 12.5 m/s = 16 ms); with it the clock rests on the changes
       of velocity only, and the uncertainty says so.
       With ``robust``, samples whose distance exceeds ``max(3 * 1.4826 * MAD, 0.1 m)`` at the
       current estimate are left out and the minimisation repeated (twice): a track's entry
       into the image (truncated boxes) or a detector losing a slowing car must not pull the
       clock. ``skip_first_s`` drops the track's first seconds altogether (the comparison's
       rule: 1 s after first detection).
    3. Uncertainty: Gauss-Newton ``sigma_L^2 = s^2 / sum |v_gnss|^2`` (with the bias free:
       ``sum |v_gnss - mean v_gnss|^2``) with ``s^2`` the residual variance per coordinate,
       inflated by ``sqrt(N / N_eff)`` for residual autocorrelation
       (``N_eff = N (1 - rho1) / (1 + rho1)``, ``rho1`` lag-1 autocorrelation of the residuals).

    Parameters
    ----------
    track : DataFrame
        One video track: ``t`` (s, video time), ``x, y`` (m), ``v`` (m/s).
    gtrack : GnssTrack

    Returns
    -------
    dict
        ``offset_s, sigma_s, sigma_formal_s, coarse_s, coarse_method, xcorr_peak,
        position_rms_m`` (after the bias), ``bias_fitted, bias_x_m, bias_y_m, n, overlap_s``.
    """
    from scipy.optimize import minimize_scalar
    t, x, y, v = _track_arrays(track)
    if skip_first_s > 0 and len(t):
        keep = t >= t[0] + skip_first_s
        t, x, y, v = t[keep], x[keep], y[keep], v[keep]
    lags = np.arange(initial_s - search_s, initial_s + search_s + 1e-9, coarse_step_s)
    vv = v[np.isfinite(v)]
    method, peak = "speed_xcorr", None
    if len(vv) > 5 and float(np.std(vv)) >= min_speed_std_ms:
        xc = _speed_xcorr(t, v, gtrack, lags, min_overlap_s)
        if np.all(np.isnan(xc)):
            raise GnssError(f"clock offset: the track and the GNSS log overlap less than "
                            f"{min_overlap_s} s for every offset in {initial_s} +- {search_s} s "
                            "(params gnss.clock.initial_s / search_s)")
        i = int(np.nanargmax(xc))
        coarse, peak = float(lags[i]), float(xc[i])
        scan = xc
    else:
        method = "position_rms"
        rms, _ = _pos_rms_scan(t, x, y, gtrack, lags, min_overlap_s)
        if not np.isfinite(rms).any():
            raise GnssError(f"clock offset: no overlap of at least {min_overlap_s} s in "
                            f"{initial_s} +- {search_s} s (params gnss.clock)")
        coarse = float(lags[int(np.argmin(rms))])
        scan = rms

    use = np.isfinite(x) & np.isfinite(y)
    with_bias = bool(fit_bias) and method == "speed_xcorr"

    def resid(L, mask):
        """Residuals (video - GNSS - bias) at the samples of ``mask`` and the bias."""
        g = gtrack.evaluate(t + L)
        m = g["valid"].to_numpy() & mask
        rx = x[m] - g["x"].to_numpy()[m]
        ry = y[m] - g["y"].to_numpy()[m]
        b = (float(rx.mean()), float(ry.mean())) if with_bias and m.any() else (0.0, 0.0)
        return rx - b[0], ry - b[1], b, m, g

    def sse(L):
        rx, ry, _, m, _ = resid(L, use)
        if m.sum() < 3 or t[m][-1] - t[m][0] < min_overlap_s:
            return 1e12
        return float(np.mean(rx ** 2 + ry ** 2))

    def refine(center, half):
        # fine grid then bounded minimisation (guards against local minima)
        fine = np.arange(center - half, center + half + 1e-9, 0.01)
        vals = np.array([sse(L) for L in fine])
        j = int(np.argmin(vals))
        lo, hi = fine[max(j - 2, 0)], fine[min(j + 2, len(fine) - 1)]
        res = minimize_scalar(sse, bounds=(lo, hi), method="bounded", options={"xatol": 1e-5})
        return float(res.x), fine, vals

    L, fine, vals = refine(coarse, refine_window_s)
    n_out = 0
    if robust:
        for _ in range(2):
            _, _, b, _, g = resid(L, use)
            d = np.hypot(x - g["x"].to_numpy() - b[0], y - g["y"].to_numpy() - b[1])
            ok = np.isfinite(d) & np.isfinite(x)
            if ok.sum() < 10:
                break
            med = float(np.median(d[ok]))
            cut = max(med + 3 * 1.4826 * float(np.median(np.abs(d[ok] - med))), 0.1)
            new_use = np.isfinite(x) & np.isfinite(y) & ~(ok & (d > cut))
            if new_use.sum() < 10 or np.array_equal(new_use, use):
                break
            use = new_use
            L, _, _ = refine(L, min(refine_window_s, 0.3))
        n_out = int((np.isfinite(x) & ~use).sum())
    rx, ry, bias, m, g = resid(L, use)
    n = int(m.sum())
    s2 = float(np.sum(rx ** 2 + ry ** 2)) / max(2 * n - 1 - (2 if with_bias else 0), 1)
    gvx, gvy = g["vx"].to_numpy()[m], g["vy"].to_numpy()[m]
    if with_bias and n:
        gvx, gvy = gvx - gvx.mean(), gvy - gvy.mean()
    jj = float(np.sum(gvx ** 2 + gvy ** 2))
    sig_formal = math.sqrt(s2 / jj) if jj > 0 else float("inf")

    def rho1(r):
        r = r - r.mean()
        d = float(np.sum(r * r))
        return float(np.sum(r[1:] * r[:-1]) / d) if d > 0 else 0.0
    rho = max(0.0, min(0.99, 0.5 * (rho1(rx) + rho1(ry))))
    n_eff = max(n * (1 - rho) / (1 + rho), 1.0)
    return {"offset_s": L, "sigma_s": sig_formal * math.sqrt(n / n_eff),
            "sigma_formal_s": sig_formal, "coarse_s": coarse, "coarse_method": method,
            "xcorr_peak": peak, "position_rms_m": math.sqrt(float(np.mean(rx ** 2 + ry ** 2))),
            "bias_fitted": with_bias, "bias_x_m": bias[0], "bias_y_m": bias[1],
            "n": n, "n_eff": n_eff, "n_outliers": n_out,
            "overlap_s": float(t[m][-1] - t[m][0]) if n else 0.0,
            "_scan": pd.DataFrame({"lag_s": lags, "score": scan}),
            "_fine": pd.DataFrame({"lag_s": fine, "position_mse_m2": vals})}


def associate(kin: pd.DataFrame, gtrack: GnssTrack, *, initial_s: float = 0.0,
              search_s: float = 5.0, step_s: float = 0.05, max_rms_m: float = 2.0,
              ambiguity_ratio: float = 1.5, min_overlap_s: float = 2.0,
              source: str = "") -> tuple[int, pd.DataFrame]:
    """Find the track of a clip that is the GNSS vehicle.

    For each track: the RMS distance (m) between the track and the GNSS path over their common
    time, minimised over offsets ``initial_s +- search_s``. The best track must have RMS
    <= ``max_rms_m``, and the runner-up's RMS must be at least ``ambiguity_ratio`` times larger.

    Returns
    -------
    track_id, table
        The chosen track and the per-track table (``track_id, rms_m, best_offset_s,
        overlap_s, n``), sorted by RMS.

    Raises
    ------
    AssociationError
        No track close enough, or two equally plausible tracks (message lists the candidates).
    """
    lags = np.arange(initial_s - search_s, initial_s + search_s + 1e-9, step_s)
    rows = []
    for tid, tr in kin.groupby("track_id"):
        t, x, y, _ = _track_arrays(tr)
        if len(t) < 3 or t[-1] - t[0] < min_overlap_s:
            rows.append((int(tid), np.inf, np.nan, 0.0, len(t)))
            continue
        rms, ov = _pos_rms_scan(t, x, y, gtrack, lags, min_overlap_s)
        i = int(np.argmin(rms))
        rows.append((int(tid), float(rms[i]), float(lags[i]) if np.isfinite(rms[i]) else np.nan,
                     float(ov[i]), len(t)))
    table = pd.DataFrame(rows, columns=["track_id", "rms_m", "best_offset_s", "overlap_s", "n"])
    table = table.sort_values("rms_m").reset_index(drop=True)
    where = f"{source}: " if source else ""
    if table.empty or not np.isfinite(table["rms_m"].iloc[0]) or table["rms_m"].iloc[0] > max_rms_m:
        best = "none overlaps" if table.empty or not np.isfinite(table["rms_m"].iloc[0]) else \
            f"closest is track {int(table['track_id'].iloc[0])} at {table['rms_m'].iloc[0]:.2f} m RMS"
        raise AssociationError(
            f"{where}no track is within {max_rms_m} m RMS of the GNSS path over at least "
            f"{min_overlap_s} s for offsets {initial_s} +- {search_s} s ({best}; "
            f"{len(table)} tracks tried); check the world frame, gnss.video_start_utc, "
            "gnss.association.max_rms_m", table)
    if len(table) > 1 and np.isfinite(table["rms_m"].iloc[1]) and \
            table["rms_m"].iloc[1] < ambiguity_ratio * max(table["rms_m"].iloc[0], 1e-9) and \
            table["rms_m"].iloc[1] <= max_rms_m:
        a, b = table.iloc[0], table.iloc[1]
        raise AssociationError(
            f"{where}ambiguous: tracks {int(a.track_id)} ({a.rms_m:.2f} m RMS, offset "
            f"{a.best_offset_s:.2f} s) and {int(b.track_id)} ({b.rms_m:.2f} m RMS, offset "
            f"{b.best_offset_s:.2f} s) are equally plausible as the GNSS vehicle (ratio < "
            f"{ambiguity_ratio}); narrow gnss.clock.search_s or set gnss.association.track_id", table)
    return int(table["track_id"].iloc[0]), table


def _metrics(est: np.ndarray, ref: np.ndarray, t: np.ndarray, lag_fn=None) -> dict:
    m = np.isfinite(est) & np.isfinite(ref)
    if m.sum() < 2:
        return {"rmse": None, "nrmse": None, "bias": None, "range": None, "n": int(m.sum()),
                "lag_s": None}
    e = est[m] - ref[m]
    rmse = math.sqrt(float(np.mean(e ** 2)))
    rng = float(np.ptp(ref[m]))
    out = {"rmse": rmse, "nrmse": rmse / rng if rng > 0 else None, "bias": float(np.mean(e)),
           "range": rng, "n": int(m.sum()), "lag_s": None}
    if lag_fn is not None:
        out["lag_s"] = lag_fn(t[m], est[m])
    return out


def compare(track: pd.DataFrame, gtrack: GnssTrack, offset_s: float, *,
            skip_after_first_s: float = 1.0, max_lag_s: float = 1.0) -> tuple[dict, pd.DataFrame]:
    """Video vs GNSS distance, speed, acceleration (and position) on the video time base.

    Evaluated from ``skip_after_first_s`` after the track's first detection, where the GNSS
    covers ``t + offset_s``. Distance is the travelled distance since the start of the
    evaluation window for both. Per quantity: ``rmse, nrmse (= rmse / range of GNSS),
    bias (mean video - GNSS), lag_s`` (the residual shift, ``|lag| <= max_lag_s``, that
    minimises the mean squared difference: positive = video late).

    Returns
    -------
    metrics : dict
        ``{"position": {...}, "distance": {...}, "speed": {...}, "acceleration": {...},
        "t_start", "t_end", "n"}``.
    curves : DataFrame
        ``t, x_video, y_video, s_video, v_video, a_video, x_gnss, y_gnss, s_gnss, v_gnss, a_gnss``.
    """
    tr = track.sort_values("t")
    t = tr["t"].to_numpy(float)
    t0 = t[0] + skip_after_first_s
    g = gtrack.evaluate(t + offset_s)
    m = (t >= t0) & g["valid"].to_numpy()
    if m.sum() < 3:
        raise GnssError("compare: fewer than 3 video samples overlap the GNSS log after "
                        f"{skip_after_first_s} s from first detection")
    t = t[m]
    g = g[m].reset_index(drop=True)
    sv = tr["s"].to_numpy(float)[m] if "s" in tr else np.full(len(t), np.nan)
    fin = np.isfinite(sv)
    sv = sv - (sv[fin][0] if fin.any() else 0.0)
    curves = pd.DataFrame({
        "t": t, "x_video": tr["x"].to_numpy(float)[m], "y_video": tr["y"].to_numpy(float)[m],
        "s_video": sv, "v_video": tr["v"].to_numpy(float)[m],
        "a_video": tr["a"].to_numpy(float)[m] if "a" in tr else np.nan,
        "x_gnss": g["x"].to_numpy(), "y_gnss": g["y"].to_numpy(),
        "s_gnss": g["s"].to_numpy() - g["s"].to_numpy()[0], "v_gnss": g["v"].to_numpy(),
        "a_gnss": g["a"].to_numpy()})
    s_g0 = g["s"].to_numpy()[0]

    def lag_for(col):
        def fn(tt, est):
            lags = np.arange(-max_lag_s, max_lag_s + 1e-9, 0.01)
            G = _eval_lags(tt, gtrack, offset_s - lags, keys=(col, "valid"))
            ref = G[col] - (s_g0 if col == "s" else 0.0)
            mm = G["valid"] & np.isfinite(est)[None, :] & np.isfinite(ref)
            cnt = mm.sum(axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                mse = np.where(mm, (est[None, :] - ref) ** 2, 0.0).sum(axis=1) / cnt
            mse[cnt < 0.8 * len(tt)] = np.inf
            return float(lags[int(np.argmin(mse))]) if np.isfinite(mse).any() else None
        return fn
    d = np.hypot(curves["x_video"] - curves["x_gnss"], curves["y_video"] - curves["y_gnss"]).to_numpy()
    met = {
        "position": {"rmse": math.sqrt(float(np.nanmean(d ** 2))), "mean": float(np.nanmean(d)),
                     "max": float(np.nanmax(d)), "n": int(np.isfinite(d).sum())},
        "distance": _metrics(curves["s_video"].to_numpy(), curves["s_gnss"].to_numpy(), t, lag_for("s")),
        "speed": _metrics(curves["v_video"].to_numpy(), curves["v_gnss"].to_numpy(), t, lag_for("v")),
        "acceleration": _metrics(curves["a_video"].to_numpy(), curves["a_gnss"].to_numpy(), t, lag_for("a")),
        "t_start": float(t[0]), "t_end": float(t[-1]), "n": int(len(t)),
    }
    return met, curves


def drive_table(drives: Iterable[Mapping]) -> pd.DataFrame:
    """One row per drive: offset, track, and RMSE / NRMSE / bias / lag per quantity."""
    rows = []
    for d in drives:
        r = {"gnss_file": d.get("gnss_file"), "clip": d.get("clip"), "status": d.get("status"),
             "track_id": d.get("track_id")}
        co = d.get("clock_offset") or {}
        r["offset_s"], r["offset_sigma_s"] = co.get("offset_s"), co.get("sigma_s")
        met = d.get("metrics") or {}
        r["position_rmse_m"] = (met.get("position") or {}).get("rmse")
        for q, unit in [("distance", "m"), ("speed", "ms"), ("acceleration", "ms2")]:
            mq = met.get(q) or {}
            r[f"{q}_rmse_{unit}"] = mq.get("rmse")
            r[f"{q}_nrmse"] = mq.get("nrmse")
            r[f"{q}_bias_{unit}"] = mq.get("bias")
            r[f"{q}_lag_s"] = mq.get("lag_s")
        rows.append(r)
    return pd.DataFrame(rows)


def gnss_files(crossing: str, gnss_params: Mapping[str, Any]) -> list[Path]:
    """GNSS logs of a crossing: params ``gnss.files`` (names under ``raw/<c>/gnss`` or
    ``raw/<c>``, or absolute) or all
    ``*.nmea`` / ``*.csv`` files there, sorted."""
    from . import paths
    d = paths.gnss_dir(crossing)
    names = section_params("gnss", gnss_params)["files"]
    if names:
        def where(n):
            q = Path(n)
            if q.is_absolute():
                return q
            # names relative to raw/<c>/gnss, or to raw/<c> ("gnss/<id>.nmea")
            return d / q if (d / q).is_file() or not (paths.raw_dir(crossing) / q).is_file() \
                else paths.raw_dir(crossing) / q
        out = [where(n) for n in names]
        missing = [str(p) for p in out if not p.is_file()]
        if missing:
            raise GnssError(f"params gnss.files: file(s) not found: {missing}")
        return out
    if not d.is_dir():
        return []
    return sorted([p for p in d.iterdir() if p.suffix.lower() in (".nmea", ".csv")])


def align_drive(path: str | os.PathLike, kin: pd.DataFrame, frame: LocalFrame | Mapping | None,
                gnss_params: Mapping[str, Any], *, clip: str = "",
                t_ref_utc: float | None = None) -> dict:
    """The whole stage for one GNSS log and one clip: read, local frame, lever arm, smoothing,
    association, clock offset, comparison.

    Returns a JSON-serialisable dict (``status`` ``ok`` | ``no_match`` | ``ambiguous`` |
    ``unreadable``; ``message``; ``read_report``; ``association`` table; ``clock_offset``;
    ``metrics``) and, under the key ``_curves`` / ``_gtrack`` / ``_fixes``, the in-memory data for plots
    (removed by :func:`jsonable`).
    """
    g = section_params("gnss", gnss_params)
    out: dict[str, Any] = {"gnss_file": Path(path).name, "clip": clip, "status": "ok", "message": ""}
    try:
        fixes, rep = read_gnss(path, g)
    except GnssError as exc:
        out.update(status="unreadable", message=str(exc),
                   read_report=exc.report.to_dict() if exc.report else None)
        return out
    out["read_report"] = rep.to_dict()
    fixes = to_local(fixes, frame)
    t_ref = fixes["t_utc"].iloc[0] if t_ref_utc is None else t_ref_utc
    out["t_ref_utc"] = utc_iso(t_ref)
    la = g["lever_arm"]
    sm = smoothing_from_params(g["smoothing"])
    gtrack = GnssTrack(fixes["t_utc"].to_numpy() - t_ref, fixes["x"].to_numpy(), fixes["y"].to_numpy(),
                       lever_arm=(la["along_m"], la["across_m"]), smoothing=sm,
                       gap_alpha=g["gap_alpha"])
    out["_gtrack"], out["_fixes"] = gtrack, fixes
    ck = g["clock"]
    ac = g["association"]
    try:
        if ac["track_id"] is not None:
            tid = int(ac["track_id"])
            table = pd.DataFrame()
        else:
            tid, table = associate(kin, gtrack, initial_s=ck["initial_s"],
                                   search_s=ck["search_s"], max_rms_m=ac["max_rms_m"],
                                   ambiguity_ratio=ac["ambiguity_ratio"],
                                   min_overlap_s=ac["min_overlap_s"],
                                   source=f"{Path(path).name} vs clip {clip}")
    except AssociationError as exc:
        out.update(status="ambiguous" if "ambiguous" in str(exc) else "no_match", message=str(exc),
                   association=None if exc.table is None else exc.table.to_dict("records"))
        return out
    out["track_id"] = tid
    out["association"] = table.to_dict("records")
    track = kin[kin["track_id"] == tid]
    co = estimate_clock_offset(track, gtrack, initial_s=ck["initial_s"],
                               search_s=ck["search_s"], refine_window_s=ck["refine_window_s"],
                               min_overlap_s=ac["min_overlap_s"],
                               skip_first_s=g["skip_after_first_s"], robust=ck["robust"],
                               fit_bias=ck["fit_position_bias"])
    out["clock_offset"] = co
    met, curves = compare(track, gtrack, co["offset_s"],
                          skip_after_first_s=g["skip_after_first_s"])
    out["metrics"] = met
    out["_curves"] = curves
    return out


def run_alignment(crossing: str, P: Mapping[str, Any]) -> tuple[dict, list[dict]]:
    """Stage 50 for a crossing: every GNSS log x every clip (params ``gnss.clips`` or ``clips``).

    Inputs: ``data/interim/<c>/calibration.json`` (``world_frame``),
    ``data/processed/<c>/<clip>.kinematics.parquet``, ``data/raw/<c>/gnss/*.nmea|*.csv``.

    Returns
    -------
    doc : dict
        The content of ``gnss_alignment.json`` (without provenance): ``crossing``,
        ``t_ref_utc``, ``drives`` (one per file x clip, see :func:`align_drive`), ``table``
        (rows of :func:`drive_table` for the drives with status ok), ``n_files``, ``note``.
    drives : list of dict
        The same drives with their in-memory curves for plotting.
    """
    from . import paths
    P = with_defaults(P)
    g = P["gnss"]
    files = gnss_files(crossing, g)
    clips = g["clips"] or P["clips"]
    doc: dict[str, Any] = {"crossing": crossing, "n_files": len(files), "drives": [], "table": [],
                           "note": "", "t_ref_utc": None,
                           "convention": "t_gnss = t_utc - t_ref_utc = t_video + clock_offset_s"}
    if not files:
        doc["note"] = (f"no GNSS log in {paths.gnss_dir(crossing)} (params gnss.files): nothing "
                       "to align; this crossing has no GNSS reference drive")
        return doc, []
    cal = paths.calibration_file(crossing)
    if not cal.is_file():
        raise GnssError(f"{cal}: calibration.json not found; the GNSS stage needs its world_frame")
    with open(cal, encoding="utf-8") as f:
        wf = json.load(f).get("world_frame")
    if not wf or wf.get("kind") == "local":
        raise GnssError(f"{cal}: world_frame is {wf!r}: a geodetic reference (enu origin or "
                        "projected crs + origin) is needed to place GNSS positions; set "
                        "calibration.origin or calibration.crs in the params")
    frame = LocalFrame.from_dict(wf)
    t_ref = parse_utc(g["video_start_utc"])
    drives = []
    for fpath in files:
        for clip in clips:
            kf = paths.kinematics_file(crossing, clip)
            if not kf.is_file():
                raise GnssError(f"{kf}: kinematics of clip {clip!r} not found (stage 40)")
            kin = pd.read_parquet(kf)
            d = align_drive(fpath, kin, frame, g, clip=clip, t_ref_utc=t_ref)
            drives.append(d)
    doc["t_ref_utc"] = next((d.get("t_ref_utc") for d in drives if d.get("t_ref_utc")), None)
    if t_ref is None:
        doc["note"] = ("gnss.video_start_utc is null: offsets are relative to the first fix of "
                       "each log, not to the video's nominal start time")
    doc["drives"] = [jsonable(d) for d in drives]
    ok = [d for d in drives if d.get("status") == "ok"]
    doc["table"] = jsonable(drive_table(ok).to_dict("records")) if ok else []
    return doc, drives


def write_alignment(crossing: str, doc: Mapping[str, Any], P: Mapping[str, Any]) -> Path:
    """Write ``data/processed/<c>/gnss_alignment.json`` with a provenance record."""
    from . import paths, provenance
    P = with_defaults(P)
    g = P["gnss"]
    inputs = [paths.calibration_file(crossing)] + gnss_files(crossing, g) + \
        [paths.kinematics_file(crossing, c) for c in (g["clips"] or P["clips"])]
    out = dict(doc)
    out["provenance"] = provenance.record("50-align-gnss", {"gnss": g}, inputs)
    return provenance.write_json(paths.processed_file(crossing, "gnss_alignment.json"), jsonable(out))


def jsonable(obj: Any) -> Any:
    """Drop private keys (``_...``), turn NaN/inf into None and numpy scalars into Python."""
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items() if not str(k).startswith("_")}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


# =========================================================================================
# comma2k19 real-data check
# =========================================================================================

def comma2k19_check(folder: str | os.PathLike, *, smoothing: Mapping[str, Any] | None = None,
                    time_base: str = "fix", trim_s: float = 2.0,
                    ref_acc_window_s: float = 0.55, ref_acc_order: int = 2) -> dict:
    """GNSS-derived speed and acceleration vs the fused pose and CAN speed of a comma2k19 segment.

    u-blox fixes (lat, lon; ``live_gnss_ublox/value``) -> local ENU (pyproj) -> smoothing
    (:class:`GnssTrack`) -> speed, tangential acceleration, evaluated at the pose times
    (20 Hz) excluding ``trim_s`` at each end of the GNSS coverage.

    Time base: ``time_base="fix"`` uses the fix's UTC time (column 3, ms) mapped to the boot
    clock through the pose's ``frame_gps_times`` (GPS week, time of week) vs ``frame_times``
    (boot s): ``boot = utc - (GPS_epoch + week*604800 + tow - leap - frame_time)`` (a constant).
    ``time_base="arrival"`` uses the logger's arrival time ``t`` instead (for comparison).

    References: pose speed ``|frame_velocities|`` (ECEF, 3-D), its horizontal part (ENU), and its
    derivative: raw ``np.gradient`` and a Savitzky-Golay derivative (``ref_acc_window_s``,
    ``ref_acc_order``) because differencing a 20 Hz fused speed amplifies its noise; CAN speed
    interpolated to the pose times (RMSE and scale ``sum(v_can v_gnss)/sum(v_gnss^2)``).

    Returns
    -------
    dict of floats and the curves (``_curves`` DataFrame).
    """
    from scipy.signal import savgol_filter
    f = Path(folder)

    def ld(rel):
        return np.load(f / rel)
    val = ld("processed_log/GNSS/live_gnss_ublox/value")
    t_arr = ld("processed_log/GNSS/live_gnss_ublox/t")
    ft = ld("global_pose/frame_times")
    gt = ld("global_pose/frame_gps_times")
    vel = ld("global_pose/frame_velocities")
    pos = ld("global_pose/frame_positions")
    can_t = ld("processed_log/CAN/speed/t")
    can_v = ld("processed_log/CAN/speed/value").reshape(-1)
    # GPS time of each pose frame -> POSIX UTC; constant offset to the boot clock
    posix = gps_to_posix(gt[:, 0] * 604800.0 + gt[:, 1])
    boot_off = posix - ft
    off = float(np.mean(boot_off))
    t_fix_boot = val[:, 3] / 1000.0 - off
    t_gnss = t_fix_boot if time_base == "fix" else t_arr
    order = np.argsort(t_gnss, kind="stable")
    t_gnss = t_gnss[order]
    lat, lon, h = val[order, 0], val[order, 1], val[order, 4]
    keep = np.concatenate([[True], np.diff(t_gnss) > 0])
    frame = LocalFrame.enu(float(lat[0]), float(lon[0]), 0.0)
    x, y, _ = frame.from_wgs84(lat[keep], lon[keep], h[keep])
    gtrack = GnssTrack(t_gnss[keep], x, y, smoothing=smoothing_from_params(smoothing))
    m = (ft >= t_gnss[0] + trim_s) & (ft <= t_gnss[-1] - trim_s)
    tt = ft[m]
    g = gtrack.evaluate(tt)
    v_g, a_g = g["v"].to_numpy(), g["a"].to_numpy()
    sp = np.linalg.norm(vel, axis=1)
    lat0, lon0 = np.radians(lat[0]), np.radians(lon[0])
    east = np.array([-np.sin(lon0), np.cos(lon0), 0.0])
    north = np.array([-np.sin(lat0) * np.cos(lon0), -np.sin(lat0) * np.sin(lon0), np.cos(lat0)])
    sp_h = np.hypot(vel @ east, vel @ north)
    dt_pose = float(np.median(np.diff(ft)))
    win = int(round(ref_acc_window_s / dt_pose)) | 1
    a_ref_raw = np.gradient(sp, ft)
    a_ref_sg = savgol_filter(sp, win, ref_acc_order, deriv=1, delta=dt_pose)
    can = np.interp(tt, can_t, can_v)

    def rmse(a, b):
        return float(np.sqrt(np.mean((a - b) ** 2)))
    # residual lag of the GNSS speed vs pose speed (diagnostic; not applied)
    lags = np.arange(-0.5, 0.5001, 0.01)
    errs = [rmse(gtrack.evaluate(tt + L)["v"].to_numpy(), sp[m]) for L in lags]
    res = {
        "time_base": time_base, "smoothing": gtrack.smoothing, "trim_s": trim_s,
        "n_fixes": int(keep.sum()), "n_eval": int(m.sum()),
        "gnss_rate_hz": float(1.0 / np.median(np.diff(t_gnss))),
        "boot_to_utc_offset_s": off, "boot_to_utc_offset_ptp_s": float(np.ptp(boot_off)),
        "arrival_minus_fix_s": {"median": float(np.median(t_arr - t_fix_boot)),
                                "p5": float(np.percentile(t_arr - t_fix_boot, 5)),
                                "p95": float(np.percentile(t_arr - t_fix_boot, 95))},
        "speed_rmse_vs_pose_ms": rmse(v_g, sp[m]),
        "speed_bias_vs_pose_ms": float(np.mean(v_g - sp[m])),
        "speed_rmse_vs_pose_horizontal_ms": rmse(v_g, sp_h[m]),
        "acc_rmse_vs_pose_savgol_ms2": rmse(a_g, a_ref_sg[m]),
        "acc_rmse_vs_pose_raw_gradient_ms2": rmse(a_g, a_ref_raw[m]),
        "ref_acc_savgol": {"window_s": win * dt_pose, "order": ref_acc_order},
        "speed_rmse_vs_can_ms": rmse(v_g, can),
        "can_scale_vs_gnss": float(np.sum(can * v_g) / np.sum(v_g * v_g)),
        "speed_rmse_vs_can_after_scale_ms": rmse(v_g * float(np.sum(can * v_g) / np.sum(v_g * v_g)), can),
        "doppler_rmse_vs_pose_ms": rmse(np.interp(tt, t_gnss, val[order, 2]), sp[m]),
        "residual_lag_s": float(lags[int(np.argmin(errs))]),
        "speed_rmse_at_residual_lag_ms": float(np.min(errs)),
        "pose_path_m": float(np.sum(np.linalg.norm(np.diff(pos[m], axis=0), axis=1))),
        "gnss_path_m": float(g["s"].to_numpy()[-1] - g["s"].to_numpy()[0]),
    }
    res["_curves"] = pd.DataFrame({"t": tt, "v_gnss": v_g, "a_gnss": a_g, "v_pose": sp[m],
                                   "v_pose_horizontal": sp_h[m], "a_pose_raw": a_ref_raw[m],
                                   "a_pose_savgol": a_ref_sg[m], "v_can": can})
    return res

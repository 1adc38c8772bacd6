"""NMEA 0183 logs: the reader (GGA, RMC, VTG, GST sentences -> one row per accepted fix) and the
one writer of GGA + RMC (+ VTG, GST) sentences, used for exports, the tests' round trips and
the simulator's receiver."""
from __future__ import annotations

import datetime as _dt
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd

from .errors import GnssError
from .fixes import FIX_COLUMNS, ReadReport, _empty_fixes, _finish_report

#: Metres per second in a knot.
KNOT_MS = 1852.0 / 3600.0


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
    """A field as float, NaN when empty or not a number."""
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
    import pynmea2  # noqa: F401 - before any file check: a missing parser is reported first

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

    epochs = _epochs(lines, rep)
    if not epochs:
        _report_no_epochs(p, lines, rep, strict)
        return _empty_fixes(), rep
    rep.n_epochs = len(epochs)
    _date_epochs(epochs, date, rep, p)
    rows = _fix_rows(epochs, rep, fix_qualities, min_satellites, max_hdop)
    _note_drops(rep, min_satellites, max_hdop)
    df = pd.DataFrame(rows, columns=FIX_COLUMNS)
    _finish_report(df, rep)
    if df.empty and strict:
        raise GnssError(f"{p}: no usable fix ({rep.summary()})", rep)
    return df, rep


def _checked_sentence(ln: str, rep: ReadReport) -> str | None:
    """The sentence of a log line (``$...*hh``, any logger prefix before ``$`` / ``!`` cut off)
    when its checksum is right, else ``None`` (counted in ``rep.dropped`` as ``not_nmea`` or
    ``bad_checksum``)."""
    start = max(ln.find("$"), ln.find("!"))
    if start < 0:
        rep.dropped["not_nmea"] += 1
        return None
    ln = ln[start:]           # tolerate a logger prefix (e.g. arrival time) before '$'
    star = ln.rfind("*")
    if star < 0 or len(ln) < star + 3 or \
            nmea_checksum(ln[1:star]) != ln[star + 1:star + 3].upper():
        rep.dropped["bad_checksum"] += 1
        return None
    return ln[:star + 3]


def _epochs(lines: Sequence[tuple[int, str]], rep: ReadReport) -> list[dict]:
    """Group the valid GGA / RMC / VTG / GST sentences of a log into fix epochs.

    Parameters
    ----------
    lines : sequence of (line number, text)
        The log's non-blank lines (1-based numbers).
    rep : ReadReport
        Counts of valid sentences per type and of dropped lines, updated.

    Returns
    -------
    list of dict
        One dict per epoch (consecutive sentences with the same UTC time of day; VTG joins
        the epoch before it): ``key`` (ms of the day), ``tod`` (s of the UTC day), ``line``,
        ``types`` and the fields of :func:`_merge_fields`.
    """
    import pynmea2

    epochs: list[dict] = []
    cur: dict | None = None
    for lineno, ln in lines:
        sentence = _checked_sentence(ln, rep)
        if sentence is None:
            continue
        try:
            msg = pynmea2.parse(sentence, check=True)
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
        _merge_fields(cur, st, msg.data)
    return epochs


def _merge_fields(cur: dict, st: str, d: Sequence[str]) -> None:
    """Add the fields of one GGA, RMC or GST sentence (``d``: its data fields) to an epoch.

    GGA: ``lat, lon`` (deg), ``quality``, ``n_sats``, ``hdop``, ``h`` (altitude + geoid
    separation, m). RMC: ``rmc_status`` (``V`` also for the NMEA 2.3 mode ``N``), ``rmc_lat,
    rmc_lon`` when the epoch has no GGA position, ``rmc_kn`` (knots), ``course`` (deg), ``date``.
    GST: ``std_lat, std_lon, std_h`` (m).
    """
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


def _report_no_epochs(p: Path, lines: Sequence[tuple[int, str]], rep: ReadReport,
                      strict: bool) -> None:
    """Note in ``rep`` why a log gave no fix epoch; with ``strict`` raise :class:`GnssError`
    (not an NMEA file at all, or no timed GGA / RMC / GST sentence)."""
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


def _date_epochs(epochs: list[dict], date: str | None, rep: ReadReport, p: Path) -> None:
    """Give every epoch a UTC ``date``: its RMC date, else its neighbour's, one day later (or
    earlier) where the time of day jumps back (or forward) by more than 12 h (a midnight
    roll-over, counted in ``rep``); ``date`` (``YYYY-MM-DD``) when the log has no RMC date.

    Raises
    ------
    GnssError
        No RMC date in the log and no ``date`` given.
    """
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


def _fix_rows(epochs: Sequence[dict], rep: ReadReport, fix_qualities: Sequence[int],
              min_satellites: int, max_hdop: float | None) -> list[tuple]:
    """Rows of :data:`FIX_COLUMNS` for the epochs that pass the filters, in time order.

    Dropped (and counted in ``rep``): no valid fix (no position, GGA quality not in
    ``fix_qualities``, RMC status not ``A``), fewer than ``min_satellites``, HDOP above
    ``max_hdop``, a UTC time (ms) already kept, a time before the previous kept fix. The
    speed is the RMC speed (knots -> m/s), else the VTG speed (km/h -> m/s).
    """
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
    return rows


def _note_drops(rep: ReadReport, min_satellites: int, max_hdop: float | None) -> None:
    """One note in ``rep`` per kind of line or epoch that was dropped."""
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


@dataclass(frozen=True)
class NmeaStyle:
    """Number formats of the written sentences (the defaults: :func:`write_nmea`'s own).

    Attributes
    ----------
    time_decimals : int
        Decimals of the UTC seconds (3: milliseconds; the time is rounded to them).
    speed_decimals : int
        Decimals of the RMC / VTG speed (knots, and km/h in VTG).
    course_decimals : int
        Decimals of the course over ground (deg).
    geoid_separation : str
        GGA geoid-separation field (m): 0, so the altitude field is the ellipsoidal height.
    dgps_age, dgps_station : str
        GGA fields 13 and 14: age of the differential corrections (s) and the reference
        station id (empty: none).
    knot_ms : float
        Metres per second in a knot, for the speed fields.
    """

    time_decimals: int = 3
    speed_decimals: int = 3
    course_decimals: int = 2
    geoid_separation: str = "0.0000"
    dgps_age: str = ""
    dgps_station: str = ""
    knot_ms: float = KNOT_MS


def course_from_heading(heading_rad: float) -> float:
    """World-frame heading (rad, atan2 with x = east) -> course over ground (deg from north,
    clockwise)."""
    return (90.0 - math.degrees(heading_rad)) % 360.0


def _degrees_minutes(v: float, ndeg: int, pos: str, neg: str) -> tuple[str, str]:
    """Signed degrees -> ``(d)ddmm.mmmmmmmm`` (``ndeg`` degree digits, 8 decimals of minutes,
    about 2e-5 m) and the hemisphere letter (``pos`` for v >= 0, else ``neg``)."""
    a = abs(v)
    d = int(a)
    m = (a - d) * 60.0
    if round(m, 8) >= 60.0:
        d, m = d + 1, 0.0
    return f"{d:0{ndeg}d}{m:011.8f}", pos if v >= 0 else neg


def nmea_sentences(t_utc, lat, lon, h=None, *, speed_ms=None, course_deg=None,
                   quality: int = 4, n_sats: int = 12, hdop: float = 0.7, talker: str = "GN",
                   vtg: bool = False, gst_sigma_m: float | None = None,
                   style: NmeaStyle = NmeaStyle()) -> list[str]:
    """GGA + RMC (+ VTG, GST) sentences of fixes, one group per epoch, with checksums.

    Parameters
    ----------
    t_utc : array_like
        UTC times of the fixes, POSIX s.
    lat, lon : array_like
        WGS84 degrees.
    h : array_like, optional
        Ellipsoidal height, m (0 when not given).
    speed_ms, course_deg : array_like, optional
        Speed over ground (m/s) and course (deg from north, clockwise); 0 when not given.
    quality, n_sats, hdop : GGA fix quality (4 RTK fixed), satellites, HDOP.
    talker : str
        Talker id (``GN``: any constellation).
    vtg : bool
        Add a VTG sentence per epoch.
    gst_sigma_m : float, optional
        Add a GST sentence with this position standard deviation, m.
    style : NmeaStyle
        Number formats.

    Returns
    -------
    list of str
        The sentences ``$...*hh`` without line endings.
    """
    t_utc = np.atleast_1d(np.asarray(t_utc, float))
    lat, lon = np.atleast_1d(lat).astype(float), np.atleast_1d(lon).astype(float)
    h = np.zeros_like(lat) if h is None else np.broadcast_to(np.asarray(h, float), lat.shape)
    spd = np.zeros_like(lat) if speed_ms is None else np.broadcast_to(np.asarray(speed_ms, float), lat.shape)
    crs = np.zeros_like(lat) if course_deg is None else np.broadcast_to(np.asarray(course_deg, float), lat.shape)
    td, sd, cd = style.time_decimals, style.speed_decimals, style.course_decimals
    q = 10 ** td
    out = []
    for i in range(len(t_utc)):
        n = int(round(t_utc[i] * q))
        dt = _dt.datetime.fromtimestamp(n // q, _dt.timezone.utc)
        hms = f"{dt:%H%M%S}.{n % q:0{td}d}"
        la, lah = _degrees_minutes(lat[i], 2, "N", "S")
        lo, loh = _degrees_minutes(lon[i], 3, "E", "W")
        body = (f"{talker}GGA,{hms},{la},{lah},{lo},{loh},{quality},{n_sats:02d},{hdop:.1f},"
                f"{h[i]:.4f},M,{style.geoid_separation},M,{style.dgps_age},{style.dgps_station}")
        out.append(f"${body}*{nmea_checksum(body)}")
        body = (f"{talker}RMC,{hms},A,{la},{lah},{lo},{loh},{spd[i] / style.knot_ms:.{sd}f},"
                f"{crs[i] % 360:.{cd}f},{dt:%d%m%y},,,D")
        out.append(f"${body}*{nmea_checksum(body)}")
        if vtg:
            body = (f"{talker}VTG,{crs[i] % 360:.{cd}f},T,,M,{spd[i] / style.knot_ms:.{sd}f},N,"
                    f"{spd[i] * 3.6:.{sd}f},K,D")
            out.append(f"${body}*{nmea_checksum(body)}")
        if gst_sigma_m is not None:
            s = gst_sigma_m
            body = f"{talker}GST,{hms},{s:.3f},{s:.3f},{s:.3f},0.0,{s:.3f},{s:.3f},{2 * s:.3f}"
            out.append(f"${body}*{nmea_checksum(body)}")
    return out


def write_nmea(path: str | os.PathLike | None, t_utc, lat, lon, h=None, *, speed_ms=None,
               course_deg=None, quality: int = 4, n_sats: int = 12, hdop: float = 0.7,
               talker: str = "GN", vtg: bool = False, gst_sigma_m: float | None = None,
               style: NmeaStyle = NmeaStyle()) -> str:
    """Write GGA + RMC (+ VTG, GST) sentences (:func:`nmea_sentences`), CR LF line ends.

    Used for exporting, by the tests (round trip) and, through :func:`nmea_sentences`, by the
    simulator's receiver. By default 8 decimals of minutes (2e-5 m) and millisecond times.
    Returns the text; writes it atomically to ``path`` when given.
    """
    out = nmea_sentences(t_utc, lat, lon, h, speed_ms=speed_ms, course_deg=course_deg,
                         quality=quality, n_sats=n_sats, hdop=hdop, talker=talker, vtg=vtg,
                         gst_sigma_m=gst_sigma_m, style=style)
    text = "\r\n".join(out) + ("\r\n" if out else "")
    if path is not None:
        from ..provenance import atomic_write
        with atomic_write(path, "w", newline="") as f:
            f.write(text)
    return text

"""Receiver / controller CSV exports of GNSS fixes, read with the column mapping of params
``gnss.csv``."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

from ..params import defaults
from .errors import GnssError
from .fixes import ReadReport, _empty_fixes, _finish_report
from .utc import gps_to_posix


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

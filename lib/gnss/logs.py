"""A crossing's GNSS logs: which files (params ``gnss.files`` or every ``*.nmea`` / ``*.csv``
under ``raw/<c>/gnss``) and reading one by its suffix."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping

import pandas as pd

from ..params import section_params
from .csv_export import read_csv
from .errors import GnssError
from .fixes import ReadReport
from .nmea import read_nmea


def read_gnss(path: str | os.PathLike, gnss_params: Mapping[str, Any] | None = None, *,
              strict: bool = True) -> tuple[pd.DataFrame, ReadReport]:
    """Read an NMEA log or a CSV export (by suffix) with the params ``gnss`` section."""
    g = section_params("gnss", gnss_params)
    p = Path(path)
    if p.suffix.lower() == ".csv":
        return read_csv(p, g["csv"], strict=strict)
    return read_nmea(p, fix_qualities=g["fix_qualities"], min_satellites=g["min_satellites"],
                     max_hdop=g["max_hdop"], date=g["date"], strict=strict)


def gnss_files(crossing: str, gnss_params: Mapping[str, Any]) -> list[Path]:
    """GNSS logs of a crossing (:func:`log_files` of ``data/raw/<c>/gnss``)."""
    from .. import paths
    return log_files(paths.gnss_dir(crossing), gnss_params)


def log_files(folder: str | os.PathLike, gnss_params: Mapping[str, Any]) -> list[Path]:
    """GNSS logs in a crossing's GNSS folder (``data/raw/<c>/gnss``): params ``gnss.files``
    (names under the folder or under its parent ``raw/<c>``, or absolute) or all ``*.nmea`` /
    ``*.csv`` files there, sorted."""
    d = Path(folder)
    raw = d.parent
    names = section_params("gnss", gnss_params)["files"]
    if names:
        def where(n):
            q = Path(n)
            if q.is_absolute():
                return q
            # names relative to raw/<c>/gnss, or to raw/<c> ("gnss/<id>.nmea")
            return d / q if (d / q).is_file() or not (raw / q).is_file() else raw / q
        out = [where(n) for n in names]
        missing = [str(p) for p in out if not p.is_file()]
        if missing:
            raise GnssError(f"params gnss.files: file(s) not found: {missing}")
        return out
    if not d.is_dir():
        return []
    return sorted([p for p in d.iterdir() if p.suffix.lower() in (".nmea", ".csv")])

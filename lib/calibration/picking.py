"""Picking control points by hand (notebook 01): where picked points are saved, point tables
from clicked rows, validated saving, CSV templates to fill in, and a printable pick sheet."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np
import pandas as pd

from .. import paths, provenance
from .errors import CalibrationError
from .params import section
from .points import validate_points


POINT_COLUMNS = {"xy": ["point_id", "u", "v", "x", "y"],
                 "latlon": ["point_id", "u", "v", "lat", "lon", "h"],
                 "en": ["point_id", "u", "v", "e", "n"]}


def _guard_target(path: Path, overwrite: bool, allow_raw: bool) -> None:
    """Raise :class:`CalibrationError` for a target under ``data/raw`` (unless ``allow_raw``)
    or an existing file (unless ``overwrite``)."""
    try:
        raw = paths.data_dir().resolve() / "raw"
        inside_raw = raw in path.resolve().parents
    except OSError:
        inside_raw = False
    if inside_raw and not allow_raw:
        raise CalibrationError(f"{path}: refusing to write under data/raw (raw inputs are "
                               "immutable); choose another target (calibration.pick_output) or "
                               "pass allow_raw=True explicitly")
    if path.exists() and not overwrite:
        raise CalibrationError(f"{path}: exists; pass overwrite=True to replace it")


def picked_points_path(crossing: str, params: Mapping | None = None) -> Path:
    """Where notebook 01 saves its points (``calibration.pick_output`` or
    ``data/interim/<crossing>/points.picked.csv``)."""
    p = section(params).get("pick_output")
    return paths.resolve(p) if p else paths.interim_dir(crossing) / "points.picked.csv"


def points_frame(rows: Iterable[Mapping], world: str = "xy") -> pd.DataFrame:
    """Control-point table from rows of dicts (clicked ``u,v`` plus typed world values);
    missing values become empty cells."""
    cols = POINT_COLUMNS.get(world, POINT_COLUMNS["xy"])
    df = pd.DataFrame(list(rows))
    for c in cols:
        if c not in df:
            df[c] = np.nan
    extra = [c for c in df.columns if c not in cols]
    return df[cols + extra]


def save_points(df: pd.DataFrame, path: str | os.PathLike, params: Mapping | None = None,
                overwrite: bool = False, allow_raw: bool = False, validate: bool = True
                ) -> Path:
    """Validate and write a control-point table (CSV, atomically).

    Refuses to write under ``data/raw`` unless ``allow_raw`` and to replace an existing file
    unless ``overwrite``; with ``validate`` (default) the table must pass
    :func:`validate_points` (so a saved file is always loadable), and nothing is written
    otherwise. Returns the path.
    """
    p = Path(path)
    _guard_target(p, overwrite, allow_raw)
    df = df.copy()
    df.columns = [str(c).strip().lower() for c in df.columns]
    if validate:
        validate_points(df, params, source=p)
    keep = [c for c in ("point_id", "u", "v", "x", "y", "lat", "lon", "h", "e", "n")
            if c in df.columns]
    df = df[keep].copy()
    for c in keep[1:]:
        df[c] = pd.to_numeric(df[c], errors="coerce")
    # 12 significant digits: 1e-7 deg of latitude and 0.1 mm of S-JTSK coordinates survive
    return provenance.write_csv(p, df, float_format="%.12g")


def write_points_template(path: str | os.PathLike, uv: np.ndarray | None = None,
                          world: str = "xy", n: int = 8, overwrite: bool = False,
                          allow_raw: bool = False, ids: Sequence[str] | None = None) -> Path:
    """Write a CSV template to fill in: ``point_id,u,v`` (given or empty) plus empty world
    columns of ``world`` (xy, latlon or en). Loading it before it is filled gives an error
    listing the empty cells."""
    p = Path(path)
    _guard_target(p, overwrite, allow_raw)
    if uv is not None:
        uv = np.asarray(uv, float).reshape(-1, 2)
        n = len(uv)
    ids = list(ids) if ids is not None else [f"P{i + 1}" for i in range(n)]
    rows = [{"point_id": ids[i], "u": None if uv is None else round(float(uv[i, 0]), 2),
             "v": None if uv is None else round(float(uv[i, 1]), 2)} for i in range(n)]
    return provenance.write_csv(p, points_frame(rows, world))


def export_pick_sheet(frame: np.ndarray, path: str | os.PathLike, grid_px: int = 50,
                      points: pd.DataFrame | None = None, dpi: int = 100) -> Path:
    """Headless fallback of point picking: save the frame as PNG at native resolution with a
    labelled pixel grid every ``grid_px`` px (and existing points, if given), so a user can
    read ``u,v`` off an image viewer and fill in the CSV template."""
    from matplotlib.figure import Figure   # no pyplot: leaves the session's backend alone

    h, w = frame.shape[:2]
    fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi)
    ax = fig.add_axes([0, 0, 1, 1])
    ax.imshow(frame, extent=(0, w, h, 0), interpolation="nearest")
    for u in range(0, w + 1, grid_px):
        ax.axvline(u, color="yellow", lw=0.4, alpha=0.6)
        ax.text(u + 2, 10, str(u), color="yellow", fontsize=6)
    for v in range(0, h + 1, grid_px):
        ax.axhline(v, color="yellow", lw=0.4, alpha=0.6)
        ax.text(2, v - 2, str(v), color="yellow", fontsize=6)
    if points is not None and len(points):
        ax.plot(points["u"], points["v"], "r+", ms=10)
        for _, r in points.iterrows():
            ax.text(r["u"] + 4, r["v"] - 4, str(r["point_id"]), color="red", fontsize=7)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.axis("off")
    p = Path(path)
    with provenance.atomic_path(p) as tmp:
        fig.savefig(tmp, dpi=dpi)
    return p

"""A new real crossing in one command: raw folder, params file and the checks that go with them.

``python -m lib.crossing new NAME --video FILE [FILE ...] --points FILE [--crs EPSG:N]``
``python -m lib.crossing new NAME --video FILE [FILE ...] --segments FILE``

* copies every video to ``data/raw/NAME/videos/<its name>`` (the clip name is the file stem;
  MP4 only, each probed for frames first) and records its SHA-256, size, frame count, size in
  pixels and frame rate in ``data/raw/NAME/manifest.json``;
* writes the control points to ``data/raw/NAME/calibration/points.csv`` (``point_id, u, v``
  and ``e, n`` in the projected CRS, or ``lat, lon[, h]`` WGS84, or ``x, y`` local metres).
  The points file is a CSV (``point_id, u, v`` plus ``lat, lon[, h]``, ``x, y``, ``e, n`` or
  ``easting, northing``) or an OTVision ``.otrfpts`` (JSON: per point ``x_px, y_px`` and
  ``lon_utm, lat_utm`` = easting, northing in UTM ``zone_utm`` / ``hemisphere``);
* or, for a camera without a survey, copies the road-marking segments (``--segments``: lines
  along / across the road and segments of known length, the CSV of
  :mod:`lib.calibration.lines`) to ``data/raw/NAME/calibration/segments.csv`` and sets
  ``calibration.source: lines``; the camera is fitted once as a check (a constraint the fit
  cannot use, or parameters the segments leave undetermined, stop it here);
* writes ``params/NAME.yaml`` (schema-valid, commented): the clips, the calibration section
  (``world``, ``crs``), the CNN detector (``yolox``: on real footage background subtraction
  takes foliage and parked cars for vehicles, see ``benchmarks/real_detection.py``), every
  other section at its schema default.

Nothing is written unless every check passes (a missing, empty or unreadable video; fewer
than 4 points, duplicate ids, points outside the frame, collinear points; an unknown CRS, a
geographic CRS for projected coordinates or a UTM zone other than the points'; a name that is
not a plain identifier; an existing crossing): each is one line naming the file and field,
raised as :class:`CrossingError`. The raw folder is assembled in a temporary folder beside it
and renamed into place.

``python -m lib.crossing check NAME`` exits with one line when ``params/NAME.yaml`` is missing
(``make demo CROSSING=NAME`` runs it first).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd

from . import paths

__all__ = ["CrossingError", "read_points", "new_crossing", "check_configured", "main"]

#: Column spellings accepted for projected coordinates (renamed to ``e, n``).
_EN_ALIASES = {"easting": "e", "northing": "n", "east": "e", "north": "n"}


class CrossingError(ValueError):
    """A scaffold input that cannot make a crossing; the message names the file and field."""


def scaffold_hint(name: str = "NAME") -> str:
    return (f"python -m lib.crossing new {name} --video FILE.mp4 [FILE.mp4 ...] --points "
            "POINTS.csv|.otrfpts [--crs EPSG:N] (or --segments SEGMENTS.csv)")


def check_configured(name: str) -> Path:
    """``params/<name>.yaml`` if it exists, else :class:`CrossingError` with the scaffold
    command."""
    try:
        p = paths.params_file(name)
    except paths.InvalidName as exc:
        raise CrossingError(str(exc)) from exc
    if not p.is_file():
        known = sorted(q.stem for q in (paths.ROOT / "params").glob("*.yaml"))
        import difflib

        close = difflib.get_close_matches(name, known, n=3, cutoff=0.7)
        hint = f" (did you mean {', '.join(close[:3])}?)" if close else ""
        raise CrossingError(f"{p}: no such crossing{hint}; make one with: {scaffold_hint(name)}")
    return p


def _utm_epsg(zone: int, hemisphere: str) -> int:
    """EPSG code of WGS 84 / UTM ``zone`` in ``hemisphere`` (N: 326zz, S: 327zz)."""
    return (32600 if str(hemisphere).upper().startswith("N") else 32700) + int(zone)


def read_points(path: str | os.PathLike) -> tuple[pd.DataFrame, str | None]:
    """A control-point table with lower-case columns ``point_id, u, v`` and world columns, and
    the CRS the file itself states (an ``.otrfpts`` names its UTM zone) or None.

    Raises
    ------
    CrossingError
        Unreadable file, missing fields, mixed UTM zones.
    """
    p = Path(path)
    if not p.is_file():
        raise CrossingError(f"{p}: --points file not found")
    if p.suffix.lower() == ".otrfpts":
        try:
            raw = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise CrossingError(f"{p}: not an OTVision .otrfpts (JSON) file: {exc}") from exc
        if not isinstance(raw, dict) or not raw:
            raise CrossingError(f"{p}: no points (expected {{id: {{x_px, y_px, lon_utm, "
                                "lat_utm, zone_utm, hemisphere}}}})")
        rows, zones = [], set()
        for pid, q in raw.items():
            miss = [k for k in ("x_px", "y_px", "lon_utm", "lat_utm", "zone_utm") if k not in q]
            if miss:
                raise CrossingError(f"{p}: point {pid}: missing field(s) {', '.join(miss)}")
            zones.add((int(q["zone_utm"]), str(q.get("hemisphere", "N")).upper()[:1]))
            rows.append({"point_id": str(pid), "u": q["x_px"], "v": q["y_px"],
                         "e": q["lon_utm"], "n": q["lat_utm"]})
        if len(zones) > 1:
            raise CrossingError(f"{p}: points in several UTM zones {sorted(zones)}")
        (zone, hemi), = zones
        return pd.DataFrame(rows), f"EPSG:{_utm_epsg(zone, hemi)}"
    from .calibration import CalibrationError, read_points_table

    try:
        df = read_points_table(p)
    except CalibrationError as exc:
        raise CrossingError(str(exc)) from exc
    df = df.rename(columns={k: v for k, v in _EN_ALIASES.items() if k in df.columns})
    if "point_id" not in df.columns and "id" in df.columns:
        df = df.rename(columns={"id": "point_id"})
    return df, None


def _check_crs(crs: str | None, stated: str | None, has_en: bool, source: str) -> str | None:
    """The projected CRS to use: ``--crs`` (checked: known, projected, the same UTM zone as
    the file states) or the file's own; None without ``e, n`` columns and no ``--crs``."""
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    if crs is None:
        if has_en and stated is None:
            raise CrossingError(f"{source}: e,n (projected) coordinates need --crs EPSG:N "
                                "(e.g. EPSG:25832 for ETRS89 / UTM 32N)")
        return stated
    try:
        c = CRS.from_user_input(crs)
    except CRSError as exc:
        raise CrossingError(f"--crs {crs}: unknown CRS ({exc})") from exc
    if has_en and not c.is_projected:
        raise CrossingError(f"--crs {crs}: {c.name} is geographic (degrees); the e,n coordinates "
                            f"of {source} need a projected CRS in metres (e.g. EPSG:25832)")
    if stated is not None:
        s = CRS.from_user_input(stated)
        zs, zc = s.utm_zone, c.utm_zone
        if zs and zc and zs != zc:
            raise CrossingError(f"--crs {crs}: UTM zone {zc} but {source} gives its points in "
                                f"zone {zs} ({stated}); pass a CRS of zone {zs}")
    return c.to_string() if c.to_epsg() is None else f"EPSG:{c.to_epsg()}"


def _probe_video(p: Path) -> dict:
    from . import video

    if not p.is_file():
        raise CrossingError(f"{p}: --video file not found")
    if p.stat().st_size == 0:
        raise CrossingError(f"{p}: --video file is empty (0 bytes)")
    if p.suffix.lower() != ".mp4":
        raise CrossingError(f"{p}: --video must be an MP4 (clips are read as <clip>.mp4); "
                            f"remux it first: ffmpeg -i {p.name} -c copy {p.stem}.mp4")
    try:
        paths.check_name(p.stem, "clip")
    except paths.InvalidName as exc:
        raise CrossingError(f"{p}: {exc}; rename the file") from exc
    try:
        info = video.probe(p)
    except Exception as exc:  # PyAV raises its own error types for broken files
        raise CrossingError(f"{p}: --video cannot be read as a video ({type(exc).__name__}: "
                            f"{str(exc)[:160]})") from exc
    if not info.n_frames:
        raise CrossingError(f"{p}: --video has no frames")
    return {"clip": p.stem, "file": f"videos/{p.name}", "source": str(p.resolve()),
            "bytes": p.stat().st_size, "frames": int(info.n_frames),
            "width_px": int(info.width), "height_px": int(info.height),
            "fps": (float((info.n_frames - 1) / info.duration_s) if info.duration_s > 0 else None),
            "time_source": info.time_source}


def _params_text(name: str, clips: Sequence[str], world: str | None, crs: str | None,
                 description: str) -> str:
    """The commented params file; ``world`` None: calibration from segments (source lines)."""
    lines = [
        f"# {name}: a real crossing made by `python -m lib.crossing new` (raw files and hashes in",
        f"# data/raw/{name}/manifest.json). Every section not written here takes its schema",
        "# default (lib/schemas/<section>.json, listed in params/README.md); add a key to",
        "# change it. Run the whole DAG with: make demo CROSSING=" + name,
        f"crossing: {name}",
        f"clips: [{', '.join(clips)}]          # data/raw/{name}/videos/<clip>.mp4",
        f"description: {json.dumps(description)}",
        "calibration:",
    ]
    if world is None:
        lines += [
            "  source: lines      # no survey: a pinhole camera fitted to road markings",
            "  segments_file: calibration/segments.csv   # along/across lines, known lengths",
        ]
    else:
        lines += [
            "  points_file: calibration/points.csv   # point_id,u,v + world columns",
            f"  world: {world}                            # which world columns define the fit",
        ]
    if crs:
        lines.append(f"  crs: {crs}                    # projected CRS of the e,n columns")
    lines += [
        "detection:",
        "  backend: yolox   # CNN: real footage has swaying foliage and parked cars that",
        "                   # background subtraction (mog2) takes for vehicles",
        "",
    ]
    return "\n".join(lines)


def _checked_points(points: str | os.PathLike, crs: str | None,
                    sizes: set) -> tuple[pd.DataFrame, str, str | None]:
    """The control points, their world columns and CRS, every check of the module docstring
    passed (:class:`CrossingError` otherwise)."""
    from .calibration import CalibrationError, validate_points

    df, stated = read_points(points)
    src = str(points)
    has_en = {"e", "n"} <= set(df.columns)
    use_crs = _check_crs(crs, stated, has_en, src)
    world = "en" if has_en else ("latlon" if {"lat", "lon"} <= set(df.columns) else "xy")
    miss = [c for c in ("point_id", "u", "v") if c not in df.columns]
    if miss:
        raise CrossingError(f"{src}: missing column(s) {', '.join(miss)} (need point_id,u,v "
                            "plus lat,lon[,h], x,y or e,n / easting,northing)")
    if len(df) < 4:
        raise CrossingError(f"{src}: {len(df)} point(s); a homography needs at least 4")
    ids = df["point_id"].astype(str)
    if ids.duplicated().any():
        raise CrossingError(f"{src}: duplicate point_id {ids[ids.duplicated()].iloc[0]!r}")
    uv = df[["u", "v"]].apply(pd.to_numeric, errors="coerce").to_numpy(float)
    if not np.isfinite(uv).all():
        raise CrossingError(f"{src}: u,v: point {ids[~np.isfinite(uv).all(axis=1)].iloc[0]!r} "
                            "has an empty or non-numeric pixel coordinate")
    for w, h in sizes:
        out = (uv[:, 0] < 0) | (uv[:, 0] > w) | (uv[:, 1] < 0) | (uv[:, 1] > h)
        if out.any():
            k = int(np.flatnonzero(out)[0])
            raise CrossingError(f"{src}: point {ids.iloc[k]!r} at u,v = ({uv[k, 0]:g}, "
                                f"{uv[k, 1]:g}) px lies outside the {w}x{h} frame")
    sec = {"world": world, "crs": use_crs}
    try:
        validate_points(df, {"calibration": sec}, source=src)
    except CalibrationError as exc:
        raise CrossingError(str(exc)) from exc
    return df, world, use_crs


def _checked_segments(segments: str | os.PathLike, sizes: set) -> int:
    """Number of constraints in the segments file, after fitting the camera to it once as the
    calibration stage would with the schema's defaults (:func:`lib.calibration.fit_segments`,
    against the clips' frame size); :class:`CrossingError` names the file and the constraint
    otherwise."""
    import warnings

    from .calibration import CalibrationError, fit_segments, section

    p = Path(segments)
    if not p.is_file():
        raise CrossingError(f"{p}: --segments file not found")
    if len(sizes) != 1:
        raise CrossingError(f"{p}: the clips have different frame sizes {sorted(sizes)}; "
                            "one segments file calibrates clips of one camera")
    sec = dict(section({"source": "lines"}), image_size=list(next(iter(sizes))),
               n_monte_carlo=0)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")     # contradictions are the stage's to report
            cal = fit_segments(p, sec)
    except (CalibrationError, ValueError) as exc:
        msg = str(exc)
        raise CrossingError(msg if str(p) in msg else f"{p}: {msg}") from exc
    return int(cal.methods["lines"]["n_segments"])


def new_crossing(name: str, videos: Sequence[str | os.PathLike],
                 points: str | os.PathLike | None = None, crs: str | None = None,
                 description: str = "", segments: str | os.PathLike | None = None) -> dict:
    """Make ``data/raw/<name>/`` and ``params/<name>.yaml`` (see the module docstring).

    Exactly one of ``points`` (surveyed control points) and ``segments`` (road markings for
    ``calibration.source: lines``) is given.

    Returns a summary ``{"params", "raw", "clips", "points", "segments", "crs", "world"}``
    (``points`` / ``segments``: how many rows were written, 0 for the one not given;
    ``world`` None for segments).

    Raises
    ------
    CrossingError
        Any failed check; nothing is written then.
    """
    from . import params as P

    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", name) \
            or ".." in name:
        raise CrossingError(f"crossing name {name!r} is not a plain identifier: use letters, "
                            "digits, '_', '.' and '-' (no '/', '..' or spaces)")
    if (points is None) == (segments is None):
        raise CrossingError("give either --points (surveyed control points) or --segments "
                            "(road markings: lines along / across the road, known lengths)")
    pfile = paths.params_file(name)
    raw = paths.raw_dir(name)
    if pfile.exists():
        raise CrossingError(f"{pfile}: crossing {name!r} exists already; pick another name")
    if raw.exists():
        raise CrossingError(f"{raw}: raw folder of {name!r} exists already (data/raw is never "
                            "overwritten); pick another name")
    if not videos:
        raise CrossingError("--video: give at least one video file")
    clips = [_probe_video(Path(v)) for v in videos]
    names = [c["clip"] for c in clips]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise CrossingError(f"--video: two files with the clip name {dup[0]!r}; rename one")
    sizes = {(c["width_px"], c["height_px"]) for c in clips}

    if points is not None:
        df, world, use_crs = _checked_points(points, crs, sizes)
        n_points, n_segments = int(len(df)), 0
        what = f"{n_points} control points"
    else:
        if crs:
            raise CrossingError(f"--crs {crs}: segments give a local road frame (metres along "
                                "and across the road); --crs goes with --points")
        df, world, use_crs = None, None, None
        n_points, n_segments = 0, _checked_segments(segments, sizes)
        what = f"calibration from {n_segments} road-marking constraints"
    text = _params_text(name, names, world, use_crs,
                        description or f"real crossing {name}: {len(names)} clip(s), {what}")
    import yaml

    P.validate(yaml.safe_load(text), source=pfile)

    # every check passed: assemble the raw folder beside its place, then rename it in
    raw.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=raw.parent))
    try:
        (tmp / "videos").mkdir()
        (tmp / "calibration").mkdir()
        from .provenance import sha256

        for c, v in zip(clips, videos):
            dst = tmp / c["file"]
            shutil.copyfile(v, dst)
            c["sha256"] = sha256(dst)
        manifest = {"crossing": name, "clips": clips}
        if df is not None:
            cols = ["point_id", "u", "v"] + [c for c in ("e", "n", "lat", "lon", "h", "x", "y")
                                             if c in df.columns]
            df[cols].to_csv(tmp / "calibration" / "points.csv", index=False)
            manifest["points"] = {"source": str(Path(points).resolve()), "world": world,
                                  "crs": use_crs, "n": n_points}
        else:
            dst = tmp / "calibration" / "segments.csv"
            shutil.copyfile(segments, dst)          # as given, comments and all
            manifest["segments"] = {"source": str(Path(segments).resolve()),
                                    "sha256": sha256(dst), "n": n_segments}
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
        os.replace(tmp, raw)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    from .provenance import write_text

    write_text(pfile, text)
    return {"params": pfile, "raw": raw, "clips": names, "points": n_points,
            "segments": n_segments, "crs": use_crs, "world": world}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lib.crossing", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    n = sub.add_parser("new", help="scaffold data/raw/NAME and params/NAME.yaml")
    n.add_argument("name")
    n.add_argument("--video", nargs="+", required=True, help="MP4 clip(s); the stem is the clip")
    cal = n.add_mutually_exclusive_group(required=True)
    cal.add_argument("--points", help="control points: CSV or OTVision .otrfpts")
    cal.add_argument("--segments", help="no survey: road-marking segments CSV (lines along / "
                                        "across the road, known lengths; lib.calibration.lines)")
    n.add_argument("--crs", default=None, help="projected CRS of e,n / easting,northing, EPSG:N")
    n.add_argument("--description", default="")
    c = sub.add_parser("check", help="one line and exit 1 when params/NAME.yaml is missing")
    c.add_argument("name")
    a = ap.parse_args(argv)
    try:
        if a.cmd == "check":
            check_configured(a.name)
            return 0
        r = new_crossing(a.name, a.video, a.points, a.crs, a.description, a.segments)
    except CrossingError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if r["segments"]:
        cal = f"{r['segments']} road-marking constraints (calibration.source lines)"
    else:
        cal = (f"{r['points']} control points ({r['world']}"
               f"{', ' + r['crs'] if r['crs'] else ''})")
    print(f"crossing {a.name}: {len(r['clips'])} clip(s) ({', '.join(r['clips'])}), {cal}")
    print(f"  raw folder  {r['raw']}  (videos, calibration/"
          f"{'segments' if r['segments'] else 'points'}.csv, manifest.json)")
    print(f"  params      {r['params']}")
    print(f"next: make demo CROSSING={a.name}   (every stage to the report)")
    rel = r["params"].relative_to(paths.ROOT) if r["params"].is_relative_to(paths.ROOT) \
        else r["params"]
    if r["segments"]:
        print(f"      the fitted road grid over the frame and every constraint's residual: "
              f"{paths.processed_dir(a.name) / 'notebooks' / '10-calibrate-camera.html'} "
              "(after the run)")
    else:
        print(f"      look at the points on a frame first (notebook 01; in JupyterLab click to "
              f"correct them): .venv/bin/python -m papermill "
              f"notebooks/01-pick-control-points.ipynb out.ipynb -p params_file {rel} "
              f"-p crossing {a.name} -p interactive False  -> "
              f"data/interim/{a.name}/pick/frame-grid.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

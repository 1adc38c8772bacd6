"""The calibration stage (``10-calibrate-camera``): a crossing's control-point file and preview
frame, and :func:`calibrate`, which reads ``points.csv``, fits and writes ``calibration.json``
with a provenance record."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping

import numpy as np

from .. import paths, provenance
from ..params import with_defaults
from .errors import CalibrationError
from .fitting import fit
from .params import section
from .points import load_points
from .result import Calibration


STAGE = "10-calibrate-camera"


def points_path(crossing: str, params: Mapping | None = None) -> Path:
    """The control-point file of a crossing (``calibration.points_file`` relative to
    ``data/raw/<crossing>``)."""
    p = Path(section(params)["points_file"])
    return p if p.is_absolute() else paths.raw_dir(crossing) / p


def video_size(path: str | os.PathLike) -> list[int] | None:
    """``[width, height]`` of a video file, or ``None`` when it cannot be opened."""
    try:
        from .. import video

        info = video.probe(path)
        return [int(info.width), int(info.height)]
    except Exception:  # noqa: BLE001 - any container problem: size unknown
        return None


def preview_video(crossing: str, params: Mapping) -> tuple[Path, float]:
    """Video file and time (s) of the preview frame (``calibration.frame_for_preview``)."""
    sec = section(params)
    fp = sec["frame_for_preview"]
    clips = list(params.get("clips") or with_defaults({})["clips"])
    clip = fp["clip"] or clips[0]
    return paths.video_file(crossing, clip), float(fp["t"])


def read_frame(path: str | os.PathLike, t: float = 0.0) -> np.ndarray:
    """The frame (H,W,3 uint8 **RGB**) nearest to video time ``t`` s (true time from the
    timestamps file or PTS, via :func:`lib.video.grab`)."""
    from .. import video

    p = Path(path)
    if not p.is_file():
        raise CalibrationError(f"{path}: video not found")
    fr = video.grab(p, float(t))
    return np.ascontiguousarray(fr.image[:, :, ::-1])


def calibrate(crossing: str, params: Mapping, out: str | os.PathLike | None = None,
              params_file: str | os.PathLike | None = None) -> Calibration:
    """End-to-end stage: read ``points.csv``, fit, add provenance, write ``calibration.json``.

    Parameters
    ----------
    crossing : str
        Crossing name.
    params : dict
        Validated params (full, with ``calibration`` section) or the section.
    out : path, optional
        Output file (default ``data/interim/<crossing>/calibration.json``).
    params_file : path, optional
        Params file, hashed into the provenance record.

    Nothing is written when the inputs are invalid (the error is raised first).
    """
    sec = section(params)
    src = points_path(crossing, params)
    pts = load_points(src, sec)
    if not sec.get("image_size"):
        vid, _ = preview_video(crossing, params)
        size = video_size(vid) if vid.is_file() else None
        if size:
            sec = dict(sec, image_size=size)
    cal = fit(pts, sec)
    inputs = [src] + ([paths.resolve(params_file)] if params_file else [])
    cal.provenance = provenance.record(STAGE, {"crossing": crossing, "calibration": sec}, inputs)
    cal.save(out or paths.calibration_file(crossing))
    return cal

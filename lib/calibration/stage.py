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
    from ..stages import preview_clip

    P = with_defaults({"clips": params.get("clips") or with_defaults({})["clips"],
                       "calibration": section(params)})
    t = float(P["calibration"]["frame_for_preview"]["t"])
    return paths.video_file(crossing, preview_clip(P)), t


def read_frame(path: str | os.PathLike, t: float = 0.0) -> np.ndarray:
    """The frame (H,W,3 uint8 **RGB**) nearest to video time ``t`` s (true time from the
    timestamps file or PTS, via :func:`lib.video.grab`)."""
    from .. import video

    p = Path(path)
    if not p.is_file():
        raise CalibrationError(f"{path}: video not found")
    fr = video.grab(p, float(t))
    return np.ascontiguousarray(fr.image[:, :, ::-1])


def run_stage(inputs: Mapping, outputs: Mapping, params: Mapping | None, crossing: str = ""
              ) -> Calibration:
    """Stage 10 on named files: read ``inputs["points"]``, fit, add provenance, write
    ``outputs["calibration"]`` (``calibration.json``).

    Parameters
    ----------
    inputs : mapping
        ``points``: the control-point table; ``video``: the preview clip's video, whose frame
        size is the image size when the section gives no ``image_size`` (optional).
    outputs : mapping
        ``calibration``: the JSON to write.
    params : mapping
        The ``calibration`` section (missing keys take the schema defaults).
    crossing : str
        Crossing name, for the provenance record.

    Nothing is written when the inputs are invalid (the error is raised first).
    """
    sec = section(params)
    src = Path(inputs["points"])
    pts = load_points(src, sec)
    vid = inputs.get("video")
    if not sec["image_size"] and vid:
        size = video_size(vid) if Path(vid).is_file() else None
        if size:
            sec = dict(sec, image_size=size)
    cal = fit(pts, sec)
    cal.provenance = provenance.record(STAGE, {"crossing": crossing, "calibration": sec}, [src])
    cal.save(outputs["calibration"])
    return cal


def calibrate(crossing: str, params: Mapping, out: str | os.PathLike | None = None
              ) -> Calibration:
    """:func:`run_stage` on the crossing's files (``calibration.points_file`` under
    ``data/raw/<crossing>``, the preview clip's video) writing ``out`` (default
    ``data/interim/<crossing>/calibration.json``). ``params``: the crossing's params (or just
    its ``calibration`` section)."""
    video, _ = preview_video(crossing, params)
    return run_stage({"points": points_path(crossing, params), "video": video},
                     {"calibration": out or paths.calibration_file(crossing)},
                     section(params), crossing)

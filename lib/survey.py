"""Survey of real clips without truth: every detection backend + a tracker on each clip,
summarised the way a person would check it (how many vehicles, how long they are followed,
how often something is detected), next to what a person counts in the clip.

Used by ``notebooks/25-survey-real-clips.ipynb`` and ``benchmarks/real_clips.py`` on the real
traffic videos of ``../shared/data/videos`` (never copied into the repository).
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any, Mapping

import pandas as pd

__all__ = ["PERSON_COUNT", "shared_videos", "survey_clip"]

#: What a person counts in each shared clip (``../shared/data/README.md``).
PERSON_COUNT = {"intel-car-detection": "about 5-6 cars, one at a time",
                "arterial-dusk-topdown": "about 30 cars",
                "residential-street": "about 15 moving vehicles (+ parked cars)"}


def shared_videos(root: str | os.PathLike | None = None) -> Path:
    """Folder of the shared real videos: ``root`` or ``<project>/../shared/data/videos``
    (it may not exist: callers skip with a reason)."""
    from .paths import ROOT

    return Path(root) if root is not None else ROOT.parent / "shared" / "data" / "videos"


def survey_clip(video: str | os.PathLike, detection_params: Mapping[str, Any],
                tracking_params: Mapping[str, Any], max_frames: int | None = None
                ) -> tuple[dict, pd.DataFrame, pd.DataFrame]:
    """Detect and track one clip and summarise the result.

    Parameters
    ----------
    video : path
        The clip.
    detection_params, tracking_params : dict
        The ``detection`` and ``tracking`` params sections (backend included).
    max_frames : int, optional
        Only the first frames (quick looks, tests).

    Returns
    -------
    row : dict
        ``clip, backend, tracker, frames, frac_frames_with_det`` (share of frames with at least
        one detection), ``detections, confirmed_tracks, median_track_s`` (median duration of
        the confirmed tracks, s), ``tracks_over_1s, detect_fps, track_fps`` (frames per wall
        second of this run) and ``person_count`` (what a person counts, when known).
    detections, tracks : DataFrame
        The stage tables.
    """
    from . import detection, tracking
    from . import video as _video
    from .params import section_params

    vp = Path(video)
    t0 = time.perf_counter()
    det = detection.detect_video(vp, detection_params, max_frames=max_frames)
    t1 = time.perf_counter()
    tr = tracking.track_video(vp, det, tracking_params, max_frames=max_frames)
    t2 = time.perf_counter()
    n = len(_video.frame_times(vp)[:max_frames])
    s = tracking.track_summary(tr)
    row = {"clip": vp.stem, "backend": section_params("detection", detection_params)["backend"],
           "tracker": section_params("tracking", tracking_params)["backend"], "frames": n,
           "frac_frames_with_det": det.frame.nunique() / n if n else 0.0,
           "detections": len(det), "confirmed_tracks": len(s),
           "median_track_s": float(s.duration_s.median()) if len(s) else 0.0,
           "tracks_over_1s": int((s.duration_s > 1).sum()),
           "detect_fps": n / max(t1 - t0, 1e-9), "track_fps": n / max(t2 - t1, 1e-9),
           "person_count": PERSON_COUNT.get(vp.stem, "")}
    return row, det, tr

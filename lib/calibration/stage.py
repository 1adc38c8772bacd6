"""The calibration stage (``10-calibrate-camera``): a crossing's control-point (or segments)
file and preview frame, and :func:`calibrate`, which reads ``points.csv`` (``calibration.source:
points``) or ``segments.csv`` (``source: lines``, :mod:`lib.calibration.lines`), fits and writes
``calibration.json`` with a provenance record.

Both sources write the same ``calibration.json`` keys (``H_image_to_world``,
``H_world_to_image``, ``method``, ``world_frame``, ``hull_uv``, ``uncertainty.H_samples``, ...;
docs/architecture.md). For ``lines``: ``method`` is ``"lines"``; ``H_samples`` are
``n_monte_carlo`` homographies of camera parameters drawn from the fit's covariance (eq. 10 of
:mod:`lib.calibration.lines`) instead of refits of perturbed points; ``hull_uv`` is the convex
hull of the segments' endpoints (the measured region); ``residuals`` and ``loo`` are empty (no
control points); ``rms_m`` is the RMS of the length (and point) residuals in metres, ``rms_px``
that of the direction residuals (eq. 4) in pixels; ``lines`` holds the fitted camera and every
constraint's residual; ``world_frame`` is ``local`` with ``origin_source`` saying how its axes
are defined; with ``calibration.lines.distortion`` the fitted lens is ``camera`` ``{K, dist}``
(OpenCV ``k1, k2, 0, 0, 0``: every projection undistorts with it, as for the point methods'
lens block; each H sample carries its draw of the lens as well, eq. 13 of
:mod:`lib.calibration.lines`)."""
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


def segments_path(crossing: str, params: Mapping | None = None) -> Path:
    """The segments file of a crossing (``calibration.segments_file`` relative to
    ``data/raw/<crossing>``; read with ``calibration.source: lines``)."""
    p = Path(section(params)["segments_file"])
    return p if p.is_absolute() else paths.raw_dir(crossing) / p


def input_name(params: Mapping | None = None) -> str:
    """The stage's input key of its source: ``points`` or ``segments``."""
    return "segments" if section(params)["source"] == "lines" else "points"


def source_path(crossing: str, params: Mapping | None = None) -> Path:
    """The file the stage fits: :func:`points_path` or :func:`segments_path` by
    ``calibration.source``."""
    return (segments_path if input_name(params) == "segments" else points_path)(crossing, params)


def fit_segments(src: str | os.PathLike, sec: Mapping) -> Calibration:
    """``calibration.source: lines``: fit :func:`lib.calibration.lines.fit_lines` to the
    segments file ``src`` and wrap the camera in a :class:`Calibration` (module docstring).

    Parameters
    ----------
    src : path
        ``segments.csv``.
    sec : mapping
        The filled calibration section; ``image_size`` must be set (the stage fills it from
        the preview video); uses ``click_sigma_px`` (default endpoint sigma, px), ``lines``,
        ``n_monte_carlo``, ``seed``.

    Raises
    ------
    CalibrationError
        No image size; a bad segments file or an undetermined camera (the message names the
        file, the row id and the field, and what to add).
    """
    from ..geodesy import LocalFrame
    from .fitting import _convex_hull
    from .homography import orient
    from .lines import read_segments, fit_lines

    if not sec.get("image_size"):
        raise CalibrationError(f"{src}: calibration.image_size is needed by source lines (the "
                               "frame size of the segments' pixels); set calibration.image_size "
                               "[width, height] or provide the preview clip's video")
    lo = sec["lines"]
    if sec.get("camera_matrix") is not None or sec.get("dist_coeffs"):
        raise CalibrationError(f"{src}: calibration.camera_matrix / dist_coeffs are not used by "
                               "source lines; remove them and set calibration.lines.distortion "
                               "(k1 or k1k2) to fit the lens from the lines")
    seg = read_segments(src, sec["image_size"], float(sec["click_sigma_px"]))
    lc = fit_lines(seg, sec["image_size"], sigma_px=float(sec["click_sigma_px"]),
                   free_principal_point=bool(lo["free_principal_point"]),
                   max_residual=float(lo["max_residual"]), contradiction=lo["contradiction"],
                   source=str(src), distortion=lo["distortion"])
    is_pt = (seg.kind == "point").to_numpy()
    a = seg[["u1", "v1"]].to_numpy(float)
    b = seg[["u2", "v2"]].to_numpy(float)[~is_pt]
    ends = np.vstack([a, b])
    ends_u = lc.undistort(ends)                    # H maps undistorted pixels (eq. 11)
    H = orient(lc.H_image_to_world, ends_u)
    n = int(sec["n_monte_carlo"])
    samples = None
    if n > 0:
        samples = np.stack([orient(h, ends_u) for h in
                            lc.homography_samples(n, np.random.default_rng(int(sec["seed"])),
                                                     region_uv=ends)])
    res = lc.residuals
    metric = res[res.term.isin(["length", "x", "y"])]["value"].to_numpy(float)
    direc = res[res.term.isin(["direction", "straightness"])]["value"].to_numpy(float)

    def rms(v):
        return float(np.sqrt(np.mean(v ** 2))) if len(v) else float("nan")

    norm = res["norm"].to_numpy(float)
    summary = {"rms_m": rms(metric), "rms_px": rms(direc), "rms_norm": rms(norm),
               "max_norm": float(np.max(np.abs(norm))) if len(norm) else None,
               "variance_factor": lc.variance_factor, "chi2": lc.chi2, "dof": lc.dof,
               "n_segments": int(len(seg))}
    wf = LocalFrame().to_dict()
    wf["origin_source"] = ("points of known position in the segments file (x along the road)"
                           if is_pt.any() else
                           "lines: origin under the camera, x along the road towards the "
                           "vanishing point of the along lines, y to its left, z up")
    wf["world_columns"] = "x_m,y_m" if is_pt.any() else None
    return Calibration(
        H=H, method="lines", methods={"lines": summary}, residuals=[], rms_m=summary["rms_m"],
        rms_px=summary["rms_px"], loo=[], loo_rms_m=None, world_frame=wf, camera=lc.lens(),
        image_size=list(sec["image_size"]), hull_uv=_convex_hull(ends),
        uncertainty={"click_sigma_px": float(sec["click_sigma_px"]), "survey_sigma_m": None,
                     "n_monte_carlo": n, "n_samples": 0 if samples is None else int(len(samples)),
                     "seed": int(sec["seed"]), "method": "lines",
                     "model": "camera parameters drawn from the fit's covariance (eq. 10 of "
                              "lib.calibration.lines)"},
        H_samples=samples, lines=lc.to_dict())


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
    """Stage 10 on named files: read ``inputs["points"]`` (``calibration.source: points``) or
    ``inputs["segments"]`` (``source: lines``), fit, add provenance, write
    ``outputs["calibration"]`` (``calibration.json``).

    Parameters
    ----------
    inputs : mapping
        ``points``: the control-point table, or ``segments``: the segments table (by
        ``calibration.source``); ``video``: the preview clip's video, whose frame size is the
        image size when the section gives no ``image_size`` (optional; ``source: lines``
        needs one of the two).
    outputs : mapping
        ``calibration``: the JSON to write.
    params : mapping
        The ``calibration`` section (missing keys take the schema defaults).
    crossing : str
        Crossing name, for the provenance record.

    Nothing is written when the inputs are invalid (the error is raised first).
    """
    sec = section(params)
    key = input_name(sec)
    if key not in inputs:
        raise CalibrationError(f"calibration.source {sec['source']!r}: the stage needs the input "
                               f"{key!r} (the {sec[key + '_file']} file), got {sorted(inputs)}")
    src = Path(inputs[key])
    pts = load_points(src, sec) if key == "points" else None
    vid = inputs.get("video")
    if isinstance(vid, (list, tuple)):
        vid = vid[0] if vid else None
    if not sec["image_size"] and vid:
        size = video_size(vid) if Path(vid).is_file() else None
        if size:
            sec = dict(sec, image_size=size)
    cal = fit(pts, sec) if pts is not None else fit_segments(src, sec)
    cal.provenance = provenance.record(STAGE, {"crossing": crossing, "calibration": sec}, [src])
    cal.save(outputs["calibration"])
    return cal


def calibrate(crossing: str, params: Mapping, out: str | os.PathLike | None = None
              ) -> Calibration:
    """:func:`run_stage` on the crossing's files (``calibration.points_file`` or, with
    ``source: lines``, ``calibration.segments_file`` under ``data/raw/<crossing>``, the preview
    clip's video) writing ``out`` (default ``data/interim/<crossing>/calibration.json``).
    ``params``: the crossing's params (or just its ``calibration`` section)."""
    video, _ = preview_video(crossing, params)
    return run_stage({input_name(params): source_path(crossing, params), "video": video},
                     {"calibration": out or paths.calibration_file(crossing)},
                     section(params), crossing)

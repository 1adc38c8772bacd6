"""Thumbnails of braking events for the report: the vehicle at its braking onset.

For each event of ``events.csv`` (:data:`lib.events.EVENT_COLUMNS`) the video frame at
``frame_onset`` of its clip is cropped around the vehicle, its tracker box at that frame is
drawn (yellow) and the image path of the vehicle over the braking phase (the bottom centres
``((x1 + x2) / 2, y2)`` of its tracker boxes from ``t_onset_s`` to ``t_stop_s``, px) as a
magenta polyline ending in a dot at the standstill (:func:`crop_window`: the picture stays
close to the vehicle, so a long path leaves it on the side the vehicle went). A reader sees
which vehicle the numbers belong to and which way it drove to its stop.

Which tracker boxes are the event's vehicle
-------------------------------------------
An event's ``track_id`` is a *kinematics* track id. The trajectory stage may have joined two
tracker tracks into one (``trajectory.link_tracks``: the joined track keeps the first id) or
cut a segment out of a track and given it a new id above the tracker's largest
(``link_tracks.segments``), so the tracker rows with the same id are not always the vehicle's.
The kinematics table keeps, per sample, the tracker ``frame`` and the measured road-plane
position ``x_raw, y_raw`` (m) of the box it came from, but not the tracker id. So with the
kinematics and the calibration (:func:`event_boxes`), each of the event's samples over the
braking phase is projected back into the image (``H_world_to_image``, plus the lens
distortion when the calibration has one) and the tracker box of that frame that contains the
point is taken (of several: the one with the event's id, then the one whose centre is
nearest). Without them, the tracker rows with the event's id over ``[frame_onset,
frame_stop]`` are used.

Size: a thumbnail of 200 x 150 px is a JPEG of about 6 kB (8 kB as base64 in the HTML; the
demo's 32 add 0.25 MB); the report caps their number (``report.thumbnails_max_events``).
"""
from __future__ import annotations

import os
from typing import Any, Mapping

import numpy as np
import pandas as pd

from . import video as _video

__all__ = ["BOX_BGR", "PATH_BGR", "event_boxes", "crop_window", "thumbnail",
           "encode_image", "event_thumbnails"]

#: Colour of the onset box (BGR, OpenCV order): yellow.
BOX_BGR = (0, 230, 255)
#: Colour of the image path over the braking phase (BGR): magenta.
PATH_BGR = (255, 0, 255)


def _world_to_image(xy: np.ndarray, calibration: Mapping) -> np.ndarray:
    """Road-plane points ``(N, 2)`` (m) -> raw image pixels ``(N, 2)`` with the calibration's
    ``H_world_to_image`` and, where it has one, its lens distortion (``camera.dist``)."""
    H = np.asarray(calibration["H_world_to_image"], float)
    p = np.column_stack([xy, np.ones(len(xy))]) @ H.T
    uv = p[:, :2] / p[:, 2:3]
    cam = calibration.get("camera")
    if cam and cam.get("dist") and np.any(cam["dist"]):
        from .calibration.lens import distort_px

        uv = distort_px(uv, cam)
    return uv


def event_boxes(event: Mapping, tracks: pd.DataFrame, kinematics: pd.DataFrame | None = None,
                calibration: Mapping | None = None, margin: float = 0.15) -> pd.DataFrame:
    """The tracker boxes of an event's vehicle over its braking phase, one per frame.

    Parameters
    ----------
    event : mapping
        One row of ``events.csv``: ``track_id`` (kinematics id), ``t_onset_s``, ``t_stop_s``
        (s), ``frame_onset``, ``frame_stop`` (decoded-frame indices; -1 when unknown).
    tracks : DataFrame
        The clip's tracks table (:data:`lib.tracking.TRACK_COLUMNS`; boxes in px).
    kinematics : DataFrame, optional
        The clip's kinematics table (``track_id, t, frame, x_raw, y_raw``; s, m). With
        ``calibration``, the boxes are found per sample (module docstring), which follows a
        vehicle whose kinematics track joins several tracker ids.
    calibration : mapping, optional
        ``calibration.json`` as a dict (``H_world_to_image``, optional ``camera``).
    margin : float
        A box "contains" a projected sample within ``margin`` times its larger side plus 3 px
        (the reference point may lie on the box's bottom edge).

    Returns
    -------
    DataFrame
        Rows of ``tracks`` sorted by ``frame`` (one per frame), an empty frame when none is
        found.
    """
    tid = event["track_id"]
    t0, t1 = float(event["t_onset_s"]), float(event["t_stop_s"])
    f0, f1 = _int(event.get("frame_onset")), _int(event.get("frame_stop"))
    by_frame = f0 >= 0 and f1 >= f0

    def phase(df: pd.DataFrame) -> pd.Series:
        if by_frame:
            return (df["frame"] >= f0) & (df["frame"] <= f1)
        return (df["t"] >= t0) & (df["t"] <= t1)

    if kinematics is not None and calibration is not None and len(kinematics) and len(tracks) \
            and calibration.get("H_world_to_image") is not None:
        k = kinematics[(kinematics["track_id"] == tid) & phase(kinematics)]
        k = k[np.isfinite(k["x_raw"]) & np.isfinite(k["y_raw"])]
        if len(k):
            uv = _world_to_image(k[["x_raw", "y_raw"]].to_numpy(float), calibration)
            pts = pd.DataFrame({"frame": k["frame"].to_numpy(), "_u": uv[:, 0], "_v": uv[:, 1]})
            pts = pts.drop_duplicates("frame")
            c = tracks.reset_index(drop=True).reset_index(names="_row").merge(pts, on="frame")
            dx = np.maximum.reduce([c["x1"] - c["_u"], np.zeros(len(c)), c["_u"] - c["x2"]])
            dy = np.maximum.reduce([c["y1"] - c["_v"], np.zeros(len(c)), c["_v"] - c["y2"]])
            size = np.maximum(c["x2"] - c["x1"], c["y2"] - c["y1"])
            c = c.assign(_out=np.hypot(dx, dy), _other=(c["track_id"] != tid).astype(int),
                         _d=np.hypot((c["x1"] + c["x2"]) / 2 - c["_u"],
                                     (c["y1"] + c["y2"]) / 2 - c["_v"]) / np.maximum(size, 1.0))
            c = c[c["_out"] <= margin * size + 3.0]
            if len(c):
                c = c.sort_values(["frame", "_other", "_d"], kind="stable")
                c = c.drop_duplicates("frame")
                return tracks.iloc[c["_row"].to_numpy()].sort_values("frame", kind="stable")
    own = tracks[(tracks["track_id"] == tid) & phase(tracks)]
    return own.sort_values("frame", kind="stable").drop_duplicates("frame")


def _int(v: Any) -> int:
    """``v`` as an int, -1 when missing or not finite (``frame_onset`` of an events table
    made without a ``frame`` column)."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return -1
    return int(f) if np.isfinite(f) else -1


def crop_window(box: Any, path_uv: np.ndarray | None = None, aspect: float = 4 / 3,
                context: float = 3.0, max_context: float = 4.0, min_px: float = 48.0
                ) -> tuple[float, float, float, float]:
    """The image window of a thumbnail: around the vehicle's box, reaching along its path.

    The window is ``context`` times the box's larger side wide, wider (up to ``max_context``
    times) where the path needs it, and never narrower than ``min_px``; it is centred on box
    and path together, shifted only as far as keeps the whole box inside with a margin of
    half its larger side (at most a tenth of the window). So the vehicle stays large enough
    to recognise, and a long path leaves the window on the side it goes.

    Parameters
    ----------
    box : sequence of 4 float
        ``x1, y1, x2, y2`` (px).
    path_uv : ndarray (N, 2), optional
        Image path (px) the window reaches along.
    aspect : float
        Width / height of the window.
    context, max_context : float
        Smallest and largest window width, in multiples of the box's larger side.
    min_px : float
        Smallest window width (px).

    Returns
    -------
    (x0, y0, w, h) : tuple of float
        Top-left corner and size (px); it may reach outside the image (padded when cut).
    """
    x1, y1, x2, y2 = (float(v) for v in box)
    size = max(x2 - x1, y2 - y1, 1.0)
    lo, hi = np.array([x1, y1]), np.array([x2, y2])
    if path_uv is not None and len(path_uv):
        p = np.asarray(path_uv, float).reshape(-1, 2)
        p = p[np.isfinite(p).all(axis=1)]
        if len(p):
            lo, hi = np.minimum(lo, p.min(axis=0)), np.maximum(hi, p.max(axis=0))
    span = hi - lo
    need = max(1.15 * span[0], 1.15 * span[1] * aspect)
    w = max(min(max(need, context * size), max_context * size), min_px, 1.2 * (x2 - x1),
            1.2 * (y2 - y1) * aspect)
    h = w / aspect
    c = (lo + hi) / 2
    bc = np.array([(x1 + x2) / 2, (y1 + y2) / 2])
    # the box stays inside with half its larger side (at most a tenth of the window) around it
    pad = min(0.5 * size, 0.1 * w)
    room = np.array([w / 2 - (x2 - x1) / 2 - pad, h / 2 - (y2 - y1) / 2 - pad])
    c = np.clip(c, bc - np.maximum(room, 0), bc + np.maximum(room, 0))
    return c[0] - w / 2, c[1] - h / 2, w, h


def _extract(image: np.ndarray, x0: float, y0: float, w: float, h: float) -> np.ndarray:
    """The window of ``image`` (integer-rounded), padded with grey where it leaves the image."""
    H, W = image.shape[:2]
    xa, ya = int(np.floor(x0)), int(np.floor(y0))
    xb, yb = xa + max(int(round(w)), 1), ya + max(int(round(h)), 1)
    out = np.full((yb - ya, xb - xa) + image.shape[2:], 96, dtype=image.dtype)
    sx0, sy0, sx1, sy1 = max(xa, 0), max(ya, 0), min(xb, W), min(yb, H)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - ya:sy1 - ya, sx0 - xa:sx1 - xa] = image[sy0:sy1, sx0:sx1]
    return out


def thumbnail(image: np.ndarray, box: Any, path_uv: np.ndarray | None = None,
              width_px: int = 200, aspect: float = 4 / 3, context: float = 3.0,
              max_context: float = 4.0) -> tuple[np.ndarray, tuple[float, float, float]]:
    """A small picture of one vehicle: the window of :func:`crop_window` scaled to
    ``width_px``, with the box and the path drawn at the thumbnail's resolution.

    Parameters
    ----------
    image : ndarray (H, W, 3) uint8
        The full video frame (BGR).
    box : sequence of 4 float
        ``x1, y1, x2, y2`` of the vehicle in ``image`` (px).
    path_uv : ndarray (N, 2), optional
        Image path of the vehicle (px), drawn as a polyline with a dot at its last point.
    width_px : int
        Width of the thumbnail (px); its height is ``round(width_px / aspect)``.
    aspect, context, max_context : float
        See :func:`crop_window`.

    Returns
    -------
    (ndarray, (x0, y0, scale))
        The BGR thumbnail, and the mapping of frame pixels to it:
        ``thumb = (frame - (x0, y0)) * scale``.
    """
    import cv2

    x0, y0, w, h = crop_window(box, path_uv, aspect, context, max_context)
    win = _extract(image, x0, y0, w, h)
    x0, y0 = float(np.floor(x0)), float(np.floor(y0))
    th = max(int(round(width_px / aspect)), 1)
    s = width_px / win.shape[1]
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    out = cv2.resize(win, (int(width_px), th), interpolation=interp)
    sy = th / win.shape[0]

    def to_thumb(uv):
        uv = np.asarray(uv, float).reshape(-1, 2)
        return np.column_stack([(uv[:, 0] - x0) * s, (uv[:, 1] - y0) * sy])

    lw = 2 if width_px >= 150 else 1
    if path_uv is not None and len(path_uv) > 1:
        p = to_thumb(path_uv)
        p = p[np.isfinite(p).all(axis=1)]
        if len(p) > 1:
            q = np.round(p * 16).astype(np.int32).reshape(-1, 1, 2)  # 4 bits of sub-pixel
            cv2.polylines(out, [q], False, PATH_BGR, lw, cv2.LINE_AA, shift=4)
            end = np.round(p[-1]).astype(int)
            cv2.circle(out, (int(end[0]), int(end[1])), lw + 1, PATH_BGR, -1, cv2.LINE_AA)
    b = to_thumb(np.asarray(box, float).reshape(2, 2))
    cv2.rectangle(out, tuple(int(round(v)) for v in b[0]), tuple(int(round(v)) for v in b[1]),
                  BOX_BGR, lw, cv2.LINE_AA)
    return out, (x0, y0, s)


def encode_image(image: np.ndarray, fmt: str = "jpeg", quality: int = 80) -> bytes:
    """A BGR image as JPEG (``quality`` 0-100) or PNG bytes."""
    import cv2

    if fmt.lower() in ("jpeg", "jpg"):
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    elif fmt.lower() == "png":
        ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    else:
        raise ValueError(f"thumbnail format {fmt!r}: use 'jpeg' or 'png'")
    if not ok:
        raise ValueError("image could not be encoded")
    return buf.tobytes()


def event_thumbnails(events: pd.DataFrame, tracks_by_clip: Mapping[str, pd.DataFrame],
                     video_by_clip: Mapping[str, str | os.PathLike],
                     kinematics_by_clip: Mapping[str, pd.DataFrame] | None = None,
                     calibration: Mapping | None = None, width_px: int = 200,
                     max_events: int | None = None, fmt: str = "jpeg", quality: int = 80
                     ) -> dict[Any, bytes]:
    """Thumbnail of every event (or of the first ``max_events``): its vehicle at onset.

    Parameters
    ----------
    events : DataFrame
        ``events.csv`` (``event_id, clip, track_id, t_onset_s, t_stop_s, frame_onset,
        frame_stop``).
    tracks_by_clip : mapping clip -> DataFrame
        Tracks tables (px boxes).
    video_by_clip : mapping clip -> path
        The clips' videos (with their ``.timestamps.csv`` beside them, when there is one).
    kinematics_by_clip : mapping clip -> DataFrame, optional
        Kinematics tables; with ``calibration``, how an event's tracker boxes are found
        (:func:`event_boxes`).
    calibration : mapping, optional
        ``calibration.json`` as a dict.
    width_px : int
        Thumbnail width (px; 4:3).
    max_events : int, optional
        Only the first ``max_events`` rows of ``events`` get a thumbnail (``None``: all).
    fmt, quality : str, int
        Image format (``jpeg`` or ``png``) and JPEG quality (:func:`encode_image`).

    Returns
    -------
    dict event_id -> bytes
        Encoded thumbnails; an event whose clip has no video or tracks, or with no tracker
        box, has none.
    """
    ev = events if max_events is None else events.head(max(int(max_events), 0))
    kin = kinematics_by_clip or {}
    out: dict[Any, bytes] = {}
    for clip, g in ev.groupby("clip", sort=False):
        tracks = tracks_by_clip.get(clip)
        vid = video_by_clip.get(clip)
        if tracks is None or vid is None or not os.path.isfile(vid) or not len(tracks):
            continue
        todo: dict[int, list] = {}
        for _, e in g.iterrows():
            boxes = event_boxes(e, tracks, kin.get(clip), calibration)
            if not len(boxes):
                continue
            f0 = _int(e.get("frame_onset"))
            if f0 < 0:  # no frame column in the kinematics: the box nearest the onset time
                f0 = int(boxes["frame"].iloc[int(np.argmin(np.abs(boxes["t"].to_numpy()
                                                                  - float(e["t_onset_s"]))))])
            at = boxes.iloc[int(np.argmin(np.abs(boxes["frame"].to_numpy() - f0)))]
            box = at[["x1", "y1", "x2", "y2"]].to_numpy(float)
            path = np.column_stack([(boxes["x1"] + boxes["x2"]) / 2, boxes["y2"]])
            todo.setdefault(f0, []).append((e["event_id"], box, path))
        for fr in _video.frames_at(vid, todo):
            for eid, box, path in todo[fr.index]:
                img, _ = thumbnail(fr.image, box, path, width_px)
                out[eid] = encode_image(img, fmt, quality)
    return out

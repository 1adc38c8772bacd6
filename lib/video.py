"""Video frames with their true presentation times.

Every frame comes with ``t``, seconds from the clip's first frame, taken from

1. ``<clip>.timestamps.csv`` beside the video (columns ``frame,t``; ``frame`` = 0-based index
   of the decoded frame in the file) when that file exists -- it is preferred, because it
   carries the true capture times also when the container's clock is wrong; or
2. the container's presentation timestamps: ``t = (frame.pts - pts_first) * time_base``.

Never ``frame_index / round(fps)``: with variable frame rate, dropped frames or a fractional
rate (23.976, 29.97 fps) that is wrong.

Decoding uses PyAV (FFmpeg) with frame threading (``thread_type = "AUTO"``). Frames are BGR
``uint8`` arrays of shape ``(H, W, 3)`` (OpenCV convention), optionally downscaled by the
decoder's scaler (``width=``), which is much cheaper than converting at full size and
resizing afterwards.

Bad input raises :class:`VideoError` (a ``ValueError``) whose message names the file.
"""
from __future__ import annotations

import os
import queue
import threading
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Iterable, Iterator, NamedTuple

import numpy as np

__all__ = [
    "VideoError", "VideoInfo", "Frame", "timestamps_path", "read_timestamps_file", "probe",
    "frame_times", "iter_frames", "prefetch", "missing_ranges", "grab", "frames_at", "write_video", "median_frame_interval",
]


class VideoError(ValueError):
    """A video (or its timestamps file) is missing, unreadable, truncated, corrupt or empty.
    The message names the file."""


class Frame(NamedTuple):
    """One decoded frame.

    Attributes
    ----------
    index : int
        0-based index of the decoded frame in the file (presentation order).
    t : float
        Seconds from the clip's first frame (true time; see module docstring).
    image : ndarray, shape (H, W, 3), uint8
        BGR image (possibly downscaled, see ``iter_frames(width=...)``).
    """

    index: int
    t: float
    image: np.ndarray


@dataclass(frozen=True)
class VideoInfo:
    """Container facts of a clip (from the header; ``n_frames`` from demuxing)."""

    path: Path
    width: int            #: px
    height: int           #: px
    n_frames: int         #: number of video frames (packets with a PTS)
    nominal_fps: float    #: container's average rate (informative only; never used for t)
    duration_s: float     #: last frame time - first frame time, s
    codec: str
    time_source: str      #: "timestamps.csv" or "pts"


def timestamps_path(video: str | os.PathLike) -> Path:
    """``<clip>.timestamps.csv`` beside ``<clip>.mp4``."""
    p = Path(video)
    return p.with_name(p.stem + ".timestamps.csv")


def read_timestamps_file(path: str | os.PathLike) -> np.ndarray:
    """Read a ``frame,t`` timestamps file.

    Returns
    -------
    ndarray, shape (N,), float64
        ``t`` (s) of decoded frame ``0 .. N-1``.

    Raises
    ------
    VideoError
        Missing columns, non-consecutive ``frame`` column, or non-increasing ``t``.
    """
    import pandas as pd

    path = Path(path)
    try:
        df = pd.read_csv(path)
    except Exception as exc:  # noqa: BLE001 - any parse failure is a bad file
        raise VideoError(f"{path}: cannot read timestamps file: {exc}") from exc
    for col in ("frame", "t"):
        if col not in df.columns:
            raise VideoError(f"{path}: timestamps file lacks column '{col}' (need frame,t)")
    frame = df["frame"].to_numpy()
    t = df["t"].to_numpy(dtype=float)
    if len(frame) and not np.array_equal(frame, np.arange(len(frame))):
        raise VideoError(f"{path}: column 'frame' must be 0, 1, 2, ... (index of the decoded "
                         "frame in the video; dropped frames are simply absent)")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise VideoError(f"{path}: column 't' must be finite and strictly increasing")
    return t


def _open(path: Path):
    import av

    if not path.exists():
        raise VideoError(f"{path}: video file not found")
    if path.is_dir():
        raise VideoError(f"{path}: is a folder, not a video file")
    if path.stat().st_size == 0:
        raise VideoError(f"{path}: video file is empty (0 bytes)")
    try:
        container = av.open(str(path))
    except Exception as exc:  # av.error.InvalidDataError, FileNotFoundError, ...
        raise VideoError(f"{path}: cannot open video (corrupt, truncated or not a video): "
                         f"{exc}") from exc
    if not container.streams.video:
        container.close()
        raise VideoError(f"{path}: contains no video stream")
    return container


def _packet_pts(path: Path) -> tuple[np.ndarray, Fraction]:
    """Sorted PTS of all video packets (= presentation order of the decoded frames)."""
    container = _open(path)
    try:
        stream = container.streams.video[0]
        tb = stream.time_base
        pts = []
        try:
            for pk in container.demux(stream):
                if pk.pts is not None and pk.size > 0:
                    pts.append(pk.pts)
        except Exception as exc:
            raise VideoError(f"{path}: corrupt or truncated video while demuxing: {exc}") from exc
    finally:
        container.close()
    return np.sort(np.asarray(pts, dtype=np.int64)), tb


def frame_times(video: str | os.PathLike, timestamps: bool | str | os.PathLike = True
                ) -> np.ndarray:
    """True times of all frames without decoding them.

    Parameters
    ----------
    video : path
        Video file.
    timestamps : bool or path
        ``True``: use ``<clip>.timestamps.csv`` when present; ``False``: PTS only; a path: that
        timestamps file.

    Returns
    -------
    ndarray, shape (N,), float64
        Seconds from the first frame.
    """
    return _times_and_pts(Path(video), timestamps)[0]


def _times_and_pts(path: Path, timestamps: bool | str | os.PathLike = True
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Frame times (s, :func:`frame_times`) and packet PTS (stream ticks) of every frame."""
    pts, tb = _packet_pts(path)
    if len(pts) == 0:
        raise VideoError(f"{path}: video has zero frames")
    ts_file = _ts_file(path, timestamps)
    if ts_file is not None:
        t = read_timestamps_file(ts_file)
        if len(t) != len(pts):
            raise VideoError(f"{ts_file}: has {len(t)} rows but the video {path.name} has "
                             f"{len(pts)} frames; the timestamps file must list every frame")
        return t, pts
    return (pts - pts[0]).astype(np.float64) * float(tb), pts


def _ts_file(path: Path, timestamps) -> Path | None:
    if timestamps is True:
        p = timestamps_path(path)
        return p if p.is_file() else None
    if timestamps is False or timestamps is None:
        return None
    p = Path(timestamps)
    if not p.is_file():
        raise VideoError(f"{p}: timestamps file not found")
    return p


def probe(video: str | os.PathLike, timestamps: bool | str | os.PathLike = True) -> VideoInfo:
    """Header facts of a video and its frame count (demux only, no decoding)."""
    path = Path(video)
    t = frame_times(path, timestamps)
    container = _open(path)
    try:
        s = container.streams.video[0]
        cc = s.codec_context
        info = VideoInfo(path=path, width=int(cc.width), height=int(cc.height), n_frames=len(t),
                         nominal_fps=float(s.average_rate or 0.0),
                         duration_s=float(t[-1] - t[0]), codec=str(cc.name),
                         time_source="timestamps.csv" if _ts_file(path, timestamps) else "pts")
    finally:
        container.close()
    return info


def median_frame_interval(t: Iterable[float]) -> float:
    """Median of the positive frame-to-frame intervals (s); robust to dropped frames."""
    d = np.diff(np.asarray(list(t) if not isinstance(t, np.ndarray) else t, dtype=float))
    d = d[d > 0]
    if len(d) == 0:
        raise ValueError("need at least two frames with increasing times to get a frame interval")
    return float(np.median(d))


def _scaled_size(w: int, h: int, width: int | None) -> tuple[int, int]:
    if not width or width >= w:
        return w, h
    hh = int(round(h * width / w / 2.0)) * 2
    return int(width), max(2, hh)


def iter_frames(video: str | os.PathLike, timestamps: bool | str | os.PathLike = True,
                start: int = 0, stop: int | None = None, width: int | None = None,
                threads: bool = True, fmt: str = "bgr24", errors: str = "raise",
                faults: list | None = None) -> Iterator[Frame]:
    """Decode frames in presentation order with their true times.

    Parameters
    ----------
    video : path
        Video file (any FFmpeg-readable container; the workbench writes H.264 MP4).
    timestamps : bool or path
        ``True`` (default): prefer ``<clip>.timestamps.csv`` beside the video when present;
        ``False``: PTS only; a path: that file.
    start, stop : int
        Decoded-frame index range ``[start, stop)`` (``stop=None``: to the end). With
        ``start > 0`` the decoder seeks to the keyframe before frame ``start`` (each frame's
        index is the rank of its PTS among the demuxed packets), so a chunk late in a long
        recording costs the decoding of one group of pictures, not of the whole file before
        it.
    width : int, optional
        Output width in px; frames wider than this are downscaled by the decoder's scaler
        (aspect kept). ``None``: full size.
    threads : bool
        Use FFmpeg frame/slice threading.
    fmt : str
        PyAV pixel format of ``Frame.image`` (``"bgr24"``, ``"gray"``, ``"rgb24"``).
    errors : {"raise", "skip"}
        ``"raise"``: an undecodable frame raises :class:`VideoError`. ``"skip"``: packets are
        decoded one by one, a packet the decoder rejects is skipped, and every frame of
        ``[start, stop)`` that was not decoded is recorded in ``faults`` as a time range
        (:func:`missing_ranges`): a recording with a corrupt stretch is processed around it.
    faults : list, optional
        With ``errors="skip"``, receives one dict per run of undecodable frames (keys
        ``first_frame``, ``last_frame``, ``frames``, ``t_start_s``, ``t_end_s``, ``error``),
        appended when the iteration ends.

    Yields
    ------
    Frame
        ``(index, t, image)``.

    Raises
    ------
    VideoError
        Missing/empty/corrupt file, zero frames, decoding error (``errors="raise"``), a frame
        without PTS (and no timestamps file), or a timestamps file whose row count differs
        from the decoded frames (checked as soon as it is known: when a frame beyond the
        file's rows is decoded, or at the end of a full read).
    """
    if errors not in ("raise", "skip"):
        raise ValueError(f"errors must be 'raise' or 'skip', got {errors!r}")
    path = Path(video)
    if start > 0 or errors == "skip":
        yield from _iter_indexed(path, timestamps, start, stop, width, threads, fmt, errors,
                                 faults)
        return
    ts_file = _ts_file(path, timestamps)
    ts = read_timestamps_file(ts_file) if ts_file is not None else None
    container = _open(path)
    try:
        stream = container.streams.video[0]
        if threads:
            stream.thread_type = "AUTO"
        tb = float(stream.time_base)
        cc = stream.codec_context
        ow, oh = _scaled_size(int(cc.width), int(cc.height), width)
        scale = (ow, oh) != (int(cc.width), int(cc.height))
        pts0 = None
        n = 0
        try:
            for frame in container.decode(stream):
                idx = n
                n += 1
                if ts is not None:
                    if idx >= len(ts):
                        raise VideoError(f"{ts_file}: has {len(ts)} rows but the video "
                                         f"{path.name} has more frames; the timestamps file "
                                         "must list every decoded frame")
                    t = float(ts[idx])
                else:
                    if frame.pts is None:
                        raise VideoError(f"{path}: frame {idx} has no presentation timestamp; "
                                         f"provide {timestamps_path(path).name}")
                    if pts0 is None:
                        pts0 = frame.pts
                    t = (frame.pts - pts0) * tb
                if stop is not None and idx >= stop:
                    return
                yield Frame(idx, t, _image(frame, ow, oh, scale, fmt))
        except VideoError:
            raise
        except Exception as exc:  # av.error.InvalidDataError etc.
            raise VideoError(f"{path}: corrupt or truncated video (decoding failed after {n} "
                             f"frames): {exc}; chunked processing (video.chunk_s) skips "
                             "undecodable frames and reports their time range") from exc
        if n == 0:
            raise VideoError(f"{path}: video has zero frames (zero-length video)")
        declared = int(stream.frames or 0)
        if declared and n < declared:
            raise VideoError(f"{path}: truncated video: the container declares {declared} "
                             f"frames but only {n} could be decoded")
        if ts is not None and n != len(ts):
            raise VideoError(f"{ts_file}: has {len(ts)} rows but the video {path.name} has {n} "
                             "decoded frames; the timestamps file must list every frame")
    finally:
        container.close()


class _Raised(NamedTuple):
    exc: BaseException


_END = object()


def prefetch(frames: Iterable[Frame], depth: int = 4) -> Iterator[Frame]:
    """Decode ahead in a background thread: the frames of ``frames``, in the same order.

    FFmpeg's decoding and the BGR conversion release the GIL, as do OpenCV's MOG2, the
    morphology and the ONNX sessions, so the next frames are decoded while the caller works
    on this one: per frame the wall time becomes about ``max(decode, work)`` instead of
    ``decode + work`` (on 2 cores). The frames and their order are those of ``frames``; an
    exception raised while decoding is raised here, at the frame where it happened.

    Parameters
    ----------
    frames : iterable of Frame
        Typically :func:`iter_frames`; it is iterated by the background thread only, and
        closed (``frames.close()``, which closes the container) when this iterator ends or is
        closed.
    depth : int
        Frames decoded ahead (a 1920x1080 BGR frame is 6.2 MB). ``0``: no thread, ``frames``
        as they are.

    Yields
    ------
    Frame
    """
    if depth <= 0:
        yield from frames
        return
    q: queue.Queue = queue.Queue(maxsize=int(depth))
    halt = threading.Event()

    def put(item) -> bool:
        while not halt.is_set():
            try:
                q.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for fr in frames:
                if not put(fr):
                    return
        except BaseException as exc:  # re-raised in the caller's thread
            put(_Raised(exc))
            return
        put(_END)

    worker = threading.Thread(target=work, name="frame-prefetch", daemon=True)
    worker.start()
    try:
        while True:
            item = q.get()
            if item is _END:
                return
            if isinstance(item, _Raised):
                raise item.exc
            yield item
    finally:
        halt.set()
        worker.join()
        close = getattr(frames, "close", None)
        if close is not None:
            close()


def _image(frame, ow: int, oh: int, scale: bool, fmt: str) -> np.ndarray:
    return (frame.to_ndarray(width=ow, height=oh, format=fmt) if scale
            else frame.to_ndarray(format=fmt))


def _decode_packets(container, stream, rejected: list) -> Iterator:
    """Decoded frames of ``stream``, packet by packet; a packet the decoder rejects is
    skipped and ``(pts, message)`` appended to ``rejected``."""
    for packet in container.demux(stream):
        try:
            frames = packet.decode()
        except Exception as exc:  # av.error.InvalidDataError etc.
            rejected.append((packet.pts, str(exc)))
            continue
        yield from frames


def _iter_indexed(path: Path, timestamps, start: int, stop: int | None, width: int | None,
                  threads: bool, fmt: str, errors: str, faults: list | None
                  ) -> Iterator[Frame]:
    """:func:`iter_frames` by PTS rank: seek to ``start``, optionally skip bad packets."""
    times, pts = _times_and_pts(path, timestamps)
    n_all = len(pts)
    stop = n_all if stop is None else min(int(stop), n_all)
    start = max(0, int(start))
    if start >= stop:
        return
    index_of = {int(p): i for i, p in enumerate(pts)}
    done = np.zeros(stop - start, dtype=bool)
    last = -1
    rejected: list = []
    container = _open(path)
    try:
        stream = container.streams.video[0]
        if threads:
            stream.thread_type = "AUTO"
        cc = stream.codec_context
        ow, oh = _scaled_size(int(cc.width), int(cc.height), width)
        scale = (ow, oh) != (int(cc.width), int(cc.height))
        try:
            if start > 0:
                container.seek(int(pts[start]), stream=stream, backward=True, any_frame=False)
            src = (_decode_packets(container, stream, rejected) if errors == "skip"
                   else container.decode(stream))
            for frame in src:
                if frame.pts is None:
                    raise VideoError(f"{path}: a decoded frame has no presentation timestamp; "
                                     "cannot place it (decode from the start instead)")
                idx = index_of.get(int(frame.pts))
                if idx is None or idx < start or idx <= last:
                    continue      # before the range, or late (after an error a decoder may
                                  # flush frames out of order): frames go out in index order
                if idx >= stop:
                    break
                last = idx
                done[idx - start] = True
                yield Frame(idx, float(times[idx]), _image(frame, ow, oh, scale, fmt))
        except VideoError:
            raise
        except Exception as exc:  # av.error.InvalidDataError etc.
            raise VideoError(f"{path}: corrupt or truncated video (decoding failed after frame "
                             f"{start + int(done.sum())}): {exc}; chunked processing "
                             "(video.chunk_s) skips undecodable frames and reports their time "
                             "range") from exc
    finally:
        container.close()
    if done.all():
        return
    if errors == "raise":
        k = start + int(np.flatnonzero(~done)[0])
        raise VideoError(f"{path}: truncated or corrupt video: frame {k} (t = {times[k]:.3f} s) "
                         "could not be decoded")
    if faults is not None:
        msg = rejected[0][1] if rejected else "frames not produced by the decoder"
        faults.extend(missing_ranges(~done, start, times, msg))


def missing_ranges(missing: np.ndarray, start: int, times: np.ndarray, error: str = ""
                   ) -> list[dict]:
    """Runs of undecoded frames as time ranges.

    Parameters
    ----------
    missing : ndarray of bool, shape (n,)
        ``missing[i]``: frame ``start + i`` was not decoded.
    start : int
        Index of the first frame of ``missing``.
    times : ndarray, shape (N,)
        True times of all frames of the clip, s.
    error : str
        The decoder's message, recorded with every run.

    Returns
    -------
    list of dict
        One per run: ``first_frame``, ``last_frame`` (inclusive), ``frames``, ``t_start_s``,
        ``t_end_s`` (times of the first and last undecoded frame), ``error``.
    """
    idx = np.flatnonzero(np.asarray(missing, dtype=bool))
    if len(idx) == 0:
        return []
    cuts = np.flatnonzero(np.diff(idx) > 1) + 1
    out = []
    for run in np.split(idx, cuts):
        a, b = start + int(run[0]), start + int(run[-1])
        out.append({"first_frame": a, "last_frame": b, "frames": b - a + 1,
                    "t_start_s": float(times[a]), "t_end_s": float(times[b]), "error": error})
    return out


def grab(video: str | os.PathLike, t: float, timestamps: bool | str | os.PathLike = True,
         width: int | None = None) -> Frame:
    """The frame whose true time is nearest to ``t`` (s from the first frame).

    Seeks to the nearest keyframe before it and decodes forward, so it is cheap also in long
    clips.
    """
    path = Path(video)
    times = frame_times(path, timestamps)
    k = int(np.argmin(np.abs(times - float(t))))
    pts, tb = _packet_pts(path)
    target = int(pts[k])
    container = _open(path)
    try:
        stream = container.streams.video[0]
        cc = stream.codec_context
        ow, oh = _scaled_size(int(cc.width), int(cc.height), width)
        try:
            container.seek(target, stream=stream, backward=True, any_frame=False)
            for frame in container.decode(stream):
                if frame.pts is not None and frame.pts >= target:
                    img = (frame.to_ndarray(width=ow, height=oh, format="bgr24")
                           if (ow, oh) != (cc.width, cc.height) else frame.to_ndarray(format="bgr24"))
                    return Frame(k, float(times[k]), img)
        except Exception as exc:
            raise VideoError(f"{path}: cannot grab the frame at t={t} s: {exc}") from exc
    finally:
        container.close()
    raise VideoError(f"{path}: frame at t={t} s could not be decoded (truncated video?)")


def frames_at(video: str | os.PathLike, indices: Iterable[int],
              timestamps: bool | str | os.PathLike = True, width: int | None = None,
              max_skip: int = 64) -> Iterator[Frame]:
    """Decode only the frames of the given indices (e.g. one per braking event), in index
    order, each with its true time.

    The packets are demuxed once; for each wanted frame the decoder seeks to the keyframe
    before it and decodes forward, or, when the frame is at most ``max_skip`` frames after
    the last one decoded, simply decodes on. A few frames of a long clip cost a few seeks
    instead of a full decode.

    Parameters
    ----------
    video : path
        Video file.
    indices : iterable of int
        0-based decoded-frame indices (presentation order, the ``frame`` column of the
        detections, tracks and kinematics tables); duplicates are decoded once.
    timestamps : bool or path
        As :func:`iter_frames`.
    width : int, optional
        Output width in px (aspect kept; ``None``: full size).
    max_skip : int
        Largest forward step, in frames, decoded through instead of seeking.

    Yields
    ------
    Frame
        ``(index, t, image)`` for every distinct index, in increasing order.

    Raises
    ------
    VideoError
        Unreadable video, or an index outside ``0 .. n_frames - 1``.
    """
    path = Path(video)
    want = sorted({int(i) for i in indices})
    if not want:
        return
    times, pts = _times_and_pts(path, timestamps)
    bad = [k for k in want if k < 0 or k >= len(pts)]
    if bad:
        raise VideoError(f"{path}: frame index {bad[0]} outside 0 .. {len(pts) - 1}")
    index_of = {int(p): i for i, p in enumerate(pts)}
    container = _open(path)
    try:
        stream = container.streams.video[0]
        cc = stream.codec_context
        ow, oh = _scaled_size(int(cc.width), int(cc.height), width)
        scale = (ow, oh) != (int(cc.width), int(cc.height))
        decoder, last = None, None
        for k in want:
            target = int(pts[k])
            try:
                if decoder is None or last is None or k <= last or k - last > max_skip:
                    container.seek(target, stream=stream, backward=True, any_frame=False)
                    decoder = container.decode(stream)
                got = None
                for frame in decoder:
                    if frame.pts is None:
                        continue
                    last = index_of.get(int(frame.pts), last)
                    if frame.pts >= target:
                        got = (frame.to_ndarray(width=ow, height=oh, format="bgr24") if scale
                               else frame.to_ndarray(format="bgr24"))
                        break
            except VideoError:
                raise
            except Exception as exc:  # av.error.InvalidDataError etc.
                raise VideoError(f"{path}: cannot decode frame {k}: {exc}") from exc
            if got is None:
                raise VideoError(f"{path}: frame {k} could not be decoded (truncated video?)")
            yield Frame(k, float(times[k]), got)
    finally:
        container.close()


def write_video(path: str | os.PathLike, frames: Iterable[np.ndarray], times: Iterable[float],
                time_base: Fraction = Fraction(1, 90000), codec: str = "libx264",
                crf: int = 23, preset: str = "veryfast", fmt: str = "bgr24") -> Path:
    """Encode BGR frames to an MP4 whose PTS carry ``times`` exactly (atomic write).

    Parameters
    ----------
    path : path
        Output ``.mp4``.
    frames : iterable of ndarray (H, W, 3) uint8
        BGR images (even width and height for yuv420p).
    times : iterable of float
        Presentation time of each frame, s (strictly increasing; rounded to ``time_base``).
    time_base : Fraction
        Stream time base; choose one in which the times are exact (e.g. 1/30000 for 29.97 fps).
    """
    import av

    from .provenance import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        container = av.open(str(tmp), mode="w", format="mp4")
        try:
            stream = None
            for img, t in zip(frames, times):
                if stream is None:
                    h, w = img.shape[:2]
                    stream = container.add_stream(codec, rate=25)
                    stream.width, stream.height = w, h
                    stream.pix_fmt = "yuv420p"
                    stream.time_base = time_base
                    stream.codec_context.time_base = time_base
                    stream.options = {"crf": str(crf), "preset": preset}
                vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format=fmt)
                vf.pts = int(round(float(t) / time_base))
                vf.time_base = time_base
                for pk in stream.encode(vf):
                    container.mux(pk)
            if stream is not None:
                for pk in stream.encode(None):
                    container.mux(pk)
        finally:
            container.close()
    return path

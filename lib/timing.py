"""Frame-timing evidence of one clip: what the container declares, what the timestamps
measure, which frames are missing or repeated, and how uncertain each frame's time is.

Frame timing is the largest error source of a speed measured from video: a dropped frame
doubles one interval, a repeated (stalled) image shows the past at a later timestamp, a
variable frame rate or a jittery encoder clock puts every frame off its grid. The workbench
takes each frame's time from its true presentation timestamp (:mod:`lib.video`); this module
reports how trustworthy those times are.

:func:`analyse` returns a :class:`TimingSummary` and a per-frame DataFrame
(:data:`FRAME_COLUMNS`). The equations (times ``t_k`` of decoded frames ``k = 0 .. N-1`` in
seconds, ``tb`` the stream time base in seconds):

(1) interval                ``dt_k = t_k - t_(k-1)``
(2) nominal interval        ``T0 = median(dt_k > 0)``; ``n_k = round(dt_k / T0)``; over the
                            inliers ``|dt_k - n_k T0| <= inlier_ratio T0, n_k >= 1``:
                            ``T = sum(dt_k) / sum(n_k)`` (the mean interval per frame slot,
                            unbiased by drops); measured rate ``1 / T``
(3) dropped frames          ``dt_k >= drop_ratio T``: ``m_k = max(round(dt_k / T) - 1, 1)``
                            frames are missing before frame ``k``
(4) PTS duplicate           ``dt_k < pts_duplicate_ratio T`` (a repeated or near-repeated
                            timestamp)
(5) interval residual       ``r_k = dt_k - n_k T``, ``n_k = max(round(dt_k / T), 1)``;
                            spread ``s_r = sd(r_k)`` over the inliers
(6) timestamp resolution    ``q = g tb`` with ``g = gcd(pts_k - pts_0)`` (in ticks) when
                            ``g tb < T / 2`` (e.g. millisecond-rounded times remuxed into a
                            1/90000 time base: ``q = 1 ms``), else ``q = tb``
(7) jitter and VFR          per-timestamp jitter ``sigma_j = s_r / sqrt(2)`` (an interval is
                            the difference of two independently jittered times); the rate is
                            variable when ``s_r > vfr_factor q / sqrt(6)`` (the spread that
                            rounding to ``q`` alone gives, two uniform errors of sd
                            ``q / sqrt(12)``)
(8) timestamp sigma         ``sigma_t = max(sigma_j, q / sqrt(12))`` for every frame; a
                            repeated image (or PTS duplicate) ``m`` frames into a run of
                            repeats shows a capture ``m`` intervals older than its time:
                            ``sigma_t,k = sqrt(sigma_t^2 + (m T)^2)``
(9) image difference        ``d_k = mean |G_k - G_(k-1)|`` of the grey frames downscaled to
                            ``duplicates.width_px`` (grey levels), and ``b_k`` the largest
                            mean of ``|G_k - G_(k-1)|`` over a ``block_px`` square block (a
                            small mover changes few pixels a lot); local level
                            ``D_k = min(median(d_(k-W) .. d_(k-1)), median(d_(k+1) .. d_(k+W)))``
                            (``W = half_window``; the smaller side, so that a frame just
                            before motion starts or after it ends is compared with the
                            quiet side), ``B_k`` likewise of ``b``; clip level
                            ``D = median(d_k)``
(10) repeated image         ``static_k: D_k < static_ratio D`` (nothing changes around frame ``k``:
                            a repeat cannot be told from a still scene); repeat
                            ``d_k < ratio D_k`` and ``b_k < ratio B_k`` and not ``static_k``

What the times mean for a speed (used by the stage notebook and the verdict):

(11) speed from two frames  ``v = (s_b - s_a) / (t_b - t_a)`` over the baseline
                            ``dt = t_b - t_a`` has the relative error from the times alone
                            ``sigma_v / v = sqrt(sigma_t,a^2 + sigma_t,b^2) / dt``
                            (``sqrt(2) sigma_t / dt`` between ordinary frames)
(12) repeat lag             a repeated image ``m`` frames into its run shows a vehicle at
                            speed ``v`` a distance ``v m T`` behind where it is at its time

Every threshold is a key of the ``timing`` params section (``lib/schemas/timing.json``, its
defaults are the only ones). The thresholds of the image test are relative to the clip's own
frame-difference level (its noise and motion), not constants of one file.

Stage ``15-frame-timing`` (:func:`run_stage`, one run per clip) writes the summary as
``data/interim/<c>/<clip>.timing.json`` (:func:`lib.paths.timing_summary_file`: the
:class:`TimingSummary` keys, ``crossing``, ``clip``, ``verdict``, ``frames_file``,
``frames_sha256``, ``provenance``) and the per-frame table as ``<clip>.timing.csv``
(:func:`lib.paths.timing_file`, :data:`FRAME_COLUMNS`). Readers: :func:`frame_sigma` (each
frame's ``sigma_t_s``, for the kinematics and events), :func:`read_summary` and
:func:`report_table` (one row per clip, for the report).

Bad input raises :class:`lib.video.VideoError` naming the file; an unreadable stage file
:class:`TimingError` naming the file and the column or key. Command line:
``python -m lib.timing VIDEO ... [--pts] [--no-images] [--json F] [--frames-dir D]``.
"""
from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from . import params as _params
from . import video
from .video import VideoError

__all__ = ["TimingSummary", "TimingError", "FRAME_COLUMNS", "REPORT_COLUMNS", "STAGE",
           "section", "analyse", "container_facts", "interval_analysis", "image_differences",
           "duplicate_flags", "timestamp_sigma", "declared_rate", "verdict", "write_frames",
           "run_stage", "run_clip", "frame_sigma", "read_summary", "report_table", "main"]

#: Columns of the per-frame findings of :func:`analyse` (and of ``<clip>.timing.csv``).
FRAME_COLUMNS = ["frame", "t", "dt_s", "slots", "residual_s", "missing_before",
                 "pts_duplicate", "diff", "diff_ref", "block_diff", "static", "image_duplicate",
                 "repeat_run", "sigma_t_s"]

#: Columns of :func:`report_table`, one row per clip.
REPORT_COLUMNS = ["clip", "time source", "declared fps", "measured fps", "frames",
                  "dropped frames", "repeated images", "VFR", "jitter (ms)", "sigma_t (ms)",
                  "sigma_t max (ms)", "verdict"]

#: The stage notebook (``notebooks/15-frame-timing.ipynb``) recorded in the provenance.
STAGE = "15-frame-timing"

#: Keys of ``<clip>.timing.json`` that :func:`report_table` reads.
_REPORT_KEYS = ("clip", "time_source", "declared_guessed_fps", "declared_base_fps",
                "declared_average_fps", "measured_fps", "n_frames",
                "n_missing", "n_image_duplicates", "vfr", "jitter_sd_s", "sigma_t_s",
                "sigma_t_max_s", "verdict")


class TimingError(ValueError):
    """A stage-15 file (``<clip>.timing.csv`` / ``.json``) that cannot be read: the message
    names the file and the column or key."""


def section(sec: Mapping[str, Any] | None) -> dict:
    """The ``timing`` params section with the schema defaults filled in."""
    return _params.section_params("timing", sec)


@dataclass(frozen=True)
class TimingSummary:
    """Timing facts and findings of one clip (times in s, rates in frames/s).

    ``declared_*`` come from the container header (PyAV ``stream.average_rate``,
    ``guessed_rate``, ``base_rate``; ``None`` where absent), ``measured_fps`` from the
    timestamps (eq. 2). ``sigma_t_s`` is the timestamp uncertainty of an ordinary frame
    (eq. 8), ``sigma_t_max_s`` the largest of any frame.
    """

    path: str
    time_source: str                 #: "timestamps.csv" or "pts"
    container_format: str
    codec: str
    width: int                       #: px
    height: int                      #: px
    container_duration_s: float | None
    stream_duration_s: float | None
    time_base: str                   #: e.g. "1/90000"
    time_base_s: float
    declared_average_fps: float | None
    declared_guessed_fps: float | None
    declared_base_fps: float | None
    declared_frames: int | None      #: frame count in the header (None when not stored)
    n_frames: int                    #: frames with a timestamp
    span_s: float                    #: last minus first frame time
    nominal_interval_s: float        #: T (eq. 2)
    measured_fps: float              #: 1 / T
    mean_fps: float                  #: (n_frames - 1) / span_s (drops lower it)
    rate_mismatch: float | None      #: declared_average_fps * T - 1
    n_drop_gaps: int                 #: intervals with dropped frames (eq. 3)
    n_missing: int                   #: frames missing in them
    n_pts_duplicates: int            #: eq. 4
    n_image_duplicates: int          #: eq. 10
    n_static: int                    #: frames in still stretches (not tested for repeats)
    timestamp_resolution_s: float    #: q (eq. 6)
    interval_sd_s: float             #: s_r (eq. 5)
    quantisation_interval_sd_s: float  #: q / sqrt(6)
    jitter_sd_s: float               #: sigma_j (eq. 7)
    vfr: bool                        #: eq. 7
    sigma_t_s: float                 #: eq. 8, ordinary frame
    sigma_t_max_s: float             #: eq. 8, largest

    def to_dict(self) -> dict:
        return asdict(self)


def _rate(x) -> float | None:
    try:
        return float(x) if x else None
    except (TypeError, ZeroDivisionError):
        return None


def container_facts(path: str | os.PathLike) -> dict:
    """Header facts of a clip's first video stream (no decoding).

    Returns
    -------
    dict
        ``container_format, codec, width, height, container_duration_s, stream_duration_s,
        time_base, time_base_s, declared_average_fps, declared_guessed_fps,
        declared_base_fps, declared_frames`` (rates in frames/s, durations in s; ``None``
        where the header has none).
    """
    path = Path(path)
    c = video._open(path)
    try:
        s = c.streams.video[0]
        tb = s.time_base or Fraction(0)
        dur = c.duration
        sdur = s.duration
        return {
            "container_format": str(c.format.name), "codec": str(s.codec_context.name),
            "width": int(s.codec_context.width), "height": int(s.codec_context.height),
            "container_duration_s": float(dur) / 1e6 if dur else None,   # AV_TIME_BASE = 1 us
            "stream_duration_s": float(sdur * tb) if sdur and tb else None,
            "time_base": f"{tb.numerator}/{tb.denominator}" if tb else "0/1",
            "time_base_s": float(tb),
            "declared_average_fps": _rate(s.average_rate),
            "declared_guessed_fps": _rate(getattr(s, "guessed_rate", None)),
            "declared_base_fps": _rate(getattr(s, "base_rate", None)),
            "declared_frames": int(s.frames) if s.frames else None,
        }
    finally:
        c.close()


def _resolution(ticks: np.ndarray, tb: float, T: float) -> float:
    """Timestamp resolution q (eq. 6) from integer ticks of time base ``tb`` (s)."""
    rel = np.abs(ticks - ticks[0])
    g = int(np.gcd.reduce(rel[1:])) if len(rel) > 1 else 0
    if g > 0 and g * tb < T / 2:
        return g * tb
    return tb


def interval_analysis(t: np.ndarray, resolution_s: float, P: Mapping[str, Any] | None = None
                      ) -> dict:
    """Intervals, drops, PTS duplicates, jitter and VFR of frame times (eq. 1-7).

    Parameters
    ----------
    t : ndarray, shape (N,)
        Frame times, s, non-decreasing (N >= 3).
    resolution_s : float
        Timestamp resolution q, s (eq. 6).
    P : mapping, optional
        The ``timing`` params section (defaults filled here).

    Returns
    -------
    dict
        ``dt`` (N, NaN for frame 0), ``slots`` (n_k, 0 for frame 0 and PTS duplicates),
        ``residual`` (r_k, NaN outside the inliers), ``missing`` (m_k), ``pts_dup`` (bool),
        ``T``, ``interval_sd`` (s_r), ``jitter_sd`` (sigma_j), ``vfr`` (bool),
        ``quant_interval_sd`` (q / sqrt 6).
    """
    P = section(P)
    t = np.asarray(t, dtype=float)
    if len(t) < 3:
        raise ValueError(f"need at least 3 frames to analyse frame timing, got {len(t)}")
    d = np.diff(t)
    if np.any(d < 0):
        raise ValueError("frame times must be non-decreasing")
    pos = d[d > 0]
    if len(pos) == 0:
        raise ValueError("all frame times are equal: no frame interval")
    T0 = float(np.median(pos))
    rho = P["inlier_ratio"]
    n0 = np.rint(d / T0)
    inl = (n0 >= 1) & (np.abs(d - n0 * T0) <= rho * T0)
    T = float(d[inl].sum() / n0[inl].sum()) if inl.any() else T0            # eq. 2
    pts_dup = d < P["pts_duplicate_ratio"] * T                                # eq. 4
    n = np.maximum(np.rint(d / T), 1.0)
    gap = d >= P["drop_ratio"] * T
    missing = np.where(gap, np.maximum(n - 1, 1), 0).astype(np.int64)         # eq. 3
    r = d - n * T                                                             # eq. 5
    inl = ~pts_dup & (np.abs(r) <= rho * T)
    s_r = float(np.std(r[inl], ddof=1)) if inl.sum() >= 2 else 0.0
    q_sd = resolution_s / math.sqrt(6.0)
    vfr = bool(s_r > P["vfr_factor"] * q_sd)                                  # eq. 7
    pad = lambda a, v: np.concatenate([[v], a])                              # noqa: E731
    return {"dt": pad(d, np.nan), "slots": pad(np.where(pts_dup, 0, n), 0).astype(np.int64),
            "residual": pad(np.where(inl, r, np.nan), np.nan), "missing": pad(missing, 0),
            "pts_dup": pad(pts_dup, False), "T": T, "interval_sd": s_r,
            "jitter_sd": s_r / math.sqrt(2.0), "vfr": vfr, "quant_interval_sd": q_sd}


def image_differences(path: str | os.PathLike, width_px: int, block_px: int,
                      timestamps: bool | str | os.PathLike = True
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Grey-level differences of each frame and its predecessor (eq. 9).

    Frames are decoded as grey and downscaled by the decoder to ``width_px`` (aspect kept).

    Returns
    -------
    d : ndarray, shape (N,), float64
        ``d_k``: mean absolute difference over the frame, 8-bit grey levels; ``d_0 = NaN``.
    b : ndarray, shape (N,), float64
        ``b_k``: largest mean absolute difference of a ``block_px`` x ``block_px`` block
        (a small mover changes a few blocks a lot), grey levels; ``b_0 = NaN``.
    """
    n = len(video.frame_times(path, timestamps))
    d, b = np.full(n, np.nan), np.full(n, np.nan)
    prev, prev_k = None, -2
    # undecodable frames (a corrupt stretch; stage 20 reports it) are skipped: the frames
    # beside them have no predecessor to compare with (NaN)
    for fr in video.iter_frames(path, timestamps, width=width_px, fmt="gray", errors="skip"):
        g = fr.image.astype(np.int16)
        if prev is not None and fr.index == prev_k + 1:
            a = np.abs(g - prev)
            d[fr.index] = float(np.mean(a))
            h, w = (a.shape[0] // block_px) * block_px, (a.shape[1] // block_px) * block_px
            blocks = a[:h, :w].reshape(h // block_px, block_px, w // block_px, block_px)
            b[fr.index] = float(blocks.mean(axis=(1, 3)).max()) if h and w else d[fr.index]
        prev, prev_k = g, fr.index
    return d, b


def _local_level(x: np.ndarray, half_window: int) -> np.ndarray:
    """``min(median of the W values before, median of the W values after)`` (eq. 9)."""
    N = len(x)
    ref = np.full(N, np.nan)
    for k in range(1, N):
        sides = [np.median(w) for w in (x[max(1, k - half_window):k], x[k + 1:k + half_window + 1])
                 if len(w)]
        if sides:
            ref[k] = min(sides)
    return ref


def duplicate_flags(d: np.ndarray, ratio: float, static_ratio: float, half_window: int,
                    b: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Repeated images from frame differences (eq. 9, 10).

    Parameters
    ----------
    d : ndarray, shape (N,)
        ``d_k`` (grey levels; ``d_0`` NaN).
    ratio, static_ratio : float
        ``duplicates.ratio``, ``duplicates.static_ratio``.
    half_window : int
        ``duplicates.half_window``, frames.
    b : ndarray, shape (N,), optional
        ``b_k`` (largest block difference); when given, a repeat must also have
        ``b_k < ratio B_k`` (no block changed much either).

    Returns
    -------
    dup, static : ndarray of bool, shape (N,)
        Repeated image; still stretch (not tested).
    ref : ndarray, shape (N,)
        Local level ``D_k`` (grey levels; NaN for frame 0).
    """
    d = np.asarray(d, dtype=float)
    ref = _local_level(d, half_window)
    valid = np.isfinite(d)
    D = float(np.median(d[valid])) if valid.any() else 0.0
    with np.errstate(invalid="ignore"):
        static = valid & ((ref < static_ratio * D) | (D <= 0))
        dup = valid & ~static & (d < ratio * ref)
        if b is not None:
            b = np.asarray(b, dtype=float)
            dup &= b < ratio * _local_level(b, half_window)
    return dup, static, ref


def timestamp_sigma(repeat: np.ndarray, T: float, jitter_sd: float, resolution_s: float
                    ) -> tuple[np.ndarray, np.ndarray, float]:
    """Per-frame timestamp uncertainty (eq. 8).

    Parameters
    ----------
    repeat : ndarray of bool, shape (N,)
        Frames whose time does not date their image (repeated image or PTS duplicate).
    T, jitter_sd, resolution_s : float
        Nominal interval, jitter sd and timestamp resolution, s.

    Returns
    -------
    sigma : ndarray, shape (N,)
        ``sigma_t,k``, s.
    run : ndarray of int, shape (N,)
        ``m``: position of the frame in its run of repeats (0 = not a repeat).
    base : float
        ``sigma_t`` of an ordinary frame, s.
    """
    repeat = np.asarray(repeat, bool)
    run = np.zeros(len(repeat), np.int64)
    for k in range(len(repeat)):
        if repeat[k]:
            run[k] = (run[k - 1] if k else 0) + 1
    base = max(jitter_sd, resolution_s / math.sqrt(12.0))
    return np.sqrt(base ** 2 + (run * T) ** 2), run, base


def analyse(path: str | os.PathLike, P: Mapping[str, Any] | None = None,
            timestamps: bool | str | os.PathLike = True, images: bool = True
            ) -> tuple[TimingSummary, pd.DataFrame]:
    """Frame-timing analysis of one clip (eq. 1-10).

    Parameters
    ----------
    path : path
        Video file.
    P : mapping, optional
        The ``timing`` params section (schema defaults fill missing keys).
    timestamps : bool or path
        As in :func:`lib.video.frame_times`: ``True`` analyses the times the pipeline uses
        (``<clip>.timestamps.csv`` when present, else the PTS), ``False`` the container PTS.
    images : bool
        Decode the frames for the repeated-image test (eq. 9, 10); ``False``: timestamps only
        (no decoding; image columns NaN / False).

    Returns
    -------
    summary : TimingSummary
    frames : DataFrame
        :data:`FRAME_COLUMNS`, one row per frame: ``t`` and ``dt_s`` (s), ``slots``
        (``n_k``), ``residual_s`` (``r_k``, s), ``missing_before`` (``m_k``),
        ``pts_duplicate``, ``diff`` / ``diff_ref`` / ``block_diff`` (``d_k`` / ``D_k`` /
        ``b_k``, grey levels),
        ``static``, ``image_duplicate``, ``repeat_run`` (``m``), ``sigma_t_s`` (s).

    Raises
    ------
    VideoError
        Missing, empty, unreadable or corrupt file (the message names it), fewer than 3
        frames, or a decoded frame count that differs from the timestamps.
    """
    P = section(P)
    path = Path(path)
    facts = container_facts(path)
    t = video.frame_times(path, timestamps)
    source = "timestamps.csv" if video._ts_file(path, timestamps) is not None else "pts"
    if len(t) < 3:
        raise VideoError(f"{path}: {len(t)} frame(s): need at least 3 to analyse frame timing")
    tb = facts["time_base_s"]
    if source == "pts":
        pts, _ = video._packet_pts(path)
        ticks = pts - pts[0]
    else:
        ticks = np.rint(t / tb).astype(np.int64) if tb > 0 else np.zeros(len(t), np.int64)
    T0 = float(np.median(np.diff(t)[np.diff(t) > 0])) if np.any(np.diff(t) > 0) else 0.0
    q = _resolution(ticks, tb, T0) if tb > 0 else 0.0
    try:
        ia = interval_analysis(t, q, P)
    except ValueError as exc:
        raise VideoError(f"{path}: {exc}") from exc
    T = ia["T"]
    N = len(t)
    if images:
        dP = P["duplicates"]
        d, b = image_differences(path, dP["width_px"], dP["block_px"], timestamps)
        if len(d) != N:
            raise VideoError(f"{path}: decoded {len(d)} frames but has {N} timestamps")
        dup, static, ref = duplicate_flags(d, dP["ratio"], dP["static_ratio"],
                                           dP["half_window"], b)
    else:
        d = b = ref = np.full(N, np.nan)
        dup = static = np.zeros(N, bool)
    sig, run, base = timestamp_sigma(dup | ia["pts_dup"], T, ia["jitter_sd"], q)
    frames = pd.DataFrame({
        "frame": np.arange(N, dtype=np.int64), "t": t, "dt_s": ia["dt"],
        "slots": ia["slots"], "residual_s": ia["residual"], "missing_before": ia["missing"],
        "pts_duplicate": ia["pts_dup"], "diff": d, "diff_ref": ref, "block_diff": b,
        "static": static,
        "image_duplicate": dup, "repeat_run": run, "sigma_t_s": sig}, columns=FRAME_COLUMNS)
    span = float(t[-1] - t[0])
    avg = facts["declared_average_fps"]
    summary = TimingSummary(
        path=str(path), time_source=source, **facts, n_frames=N, span_s=span,
        nominal_interval_s=T, measured_fps=1.0 / T, mean_fps=(N - 1) / span,
        rate_mismatch=(avg * T - 1.0) if avg else None,
        n_drop_gaps=int((ia["missing"] > 0).sum()), n_missing=int(ia["missing"].sum()),
        n_pts_duplicates=int(ia["pts_dup"].sum()), n_image_duplicates=int(dup.sum()),
        n_static=int(static.sum()), timestamp_resolution_s=q,
        interval_sd_s=ia["interval_sd"], quantisation_interval_sd_s=ia["quant_interval_sd"],
        jitter_sd_s=ia["jitter_sd"], vfr=ia["vfr"], sigma_t_s=base,
        sigma_t_max_s=float(sig.max()))
    return summary, frames


def declared_rate(summary: Mapping[str, Any]) -> tuple[float | None, str | None]:
    """The frame rate the header states, as a player or a ``frame / fps`` calculation takes it.

    Returns
    -------
    fps : float or None
        frames/s: ``declared_guessed_fps`` (FFmpeg's guess from the stream's nominal rate,
        ``r_frame_rate``), else ``declared_base_fps``, else ``declared_average_fps`` (frames
        over the stream duration, which ends with the last frame's display time: good to one
        frame in ``N`` only, and lowered by drops); ``None`` when the header has none.
    source : str or None
        ``guessed_rate``, ``base_rate``, ``average_rate`` or ``None``.
    """
    for key, name in (("declared_guessed_fps", "guessed_rate"), ("declared_base_fps", "base_rate"),
                      ("declared_average_fps", "average_rate")):
        if summary.get(key):
            return float(summary[key]), name
    return None, None


def verdict(summary: Mapping[str, Any], P: Mapping[str, Any] | None = None) -> str:
    """The timing findings of one clip in words, for a reader of the report.

    Parameters
    ----------
    summary : mapping
        :meth:`TimingSummary.to_dict` (or the stage's ``<clip>.timing.json``).
    P : mapping, optional
        The ``timing`` section; ``rate_tolerance`` (fraction) decides when the declared rate
        is called wrong (defaults filled here).

    Returns
    -------
    str
        ``"clean: ..."`` when the rate is constant and no frame is dropped or repeated,
        else the findings separated by ``;`` -- dropped frames (eq. 3), repeated images
        (eq. 10) and timestamps (eq. 4), variable frame rate and jitter (eq. 7), a declared
        rate (:func:`declared_rate`) off the measured one by more than ``rate_tolerance``,
        frames in still stretches (not tested for repeats) -- ending with ``sigma_t`` (eq. 8)
        in ms.
    """
    P = section(P)
    s = summary
    ms = lambda x: f"{1000 * x:.3g} ms"                                      # noqa: E731
    plural = lambda n, word: f"{n} {word}{'' if n == 1 else 's'}"             # noqa: E731
    found = []
    if s["n_missing"]:
        found.append(f"{plural(s['n_missing'], 'dropped frame')} in "
                     f"{plural(s['n_drop_gaps'], 'gap')}")
    if s["n_image_duplicates"]:
        found.append(f"{plural(s['n_image_duplicates'], 'repeated image')} (shown after "
                     "their capture)")
    if s["n_pts_duplicates"]:
        found.append(plural(s["n_pts_duplicates"], "repeated timestamp"))
    if s["vfr"]:
        found.append(f"variable frame rate (timestamp jitter {ms(s['jitter_sd_s'])})")
    fps, _ = declared_rate(s)
    mm = fps * s["nominal_interval_s"] - 1 if fps else None
    if mm is not None and abs(mm) > P["rate_tolerance"]:
        found.append(f"declared {fps:.4g} fps is {abs(100 * mm):.2g} % "
                     f"{'below' if mm < 0 else 'above'} the measured {s['measured_fps']:.4g} fps "
                     "(frame / fps would be wrong)")
    if s["n_static"]:
        found.append(f"{plural(s['n_static'], 'frame')} in still stretches not tested for "
                     "repeats")
    sig = f"sigma_t {ms(s['sigma_t_s'])}"
    if s["sigma_t_max_s"] > s["sigma_t_s"] * (1 + 1e-9):
        sig += f", up to {ms(s['sigma_t_max_s'])}"
    if not any(f for f in found if "still stretches" not in f):
        rate = f"{s['measured_fps']:.4g} fps"
        return "; ".join([f"clean: constant {rate}, no dropped or repeated frames", *found, sig])
    return "; ".join([*found, sig])


def write_frames(path: str | os.PathLike, frames: pd.DataFrame) -> Path:
    """Write the per-frame table (:data:`FRAME_COLUMNS`) as CSV atomically; times to 10
    significant digits (0.1 us at 1000 s)."""
    from .provenance import write_csv

    if list(frames.columns) != FRAME_COLUMNS:
        raise ValueError(f"frame-timing table must have columns {FRAME_COLUMNS}")
    return write_csv(path, frames, float_format="%.10g")


def _as_list(v) -> list:
    return list(v) if isinstance(v, (list, tuple)) else [v]


def run_stage(inputs: Mapping[str, Any], outputs: Mapping[str, Any],
              params: Mapping[str, Any] | None = None, crossing: str | None = None,
              clip: str | None = None) -> tuple[TimingSummary, pd.DataFrame]:
    """Stage 15 on named files: analyse ``inputs["video"]`` (eq. 1-10) and write
    ``outputs["timing"]`` (the per-frame table, :data:`FRAME_COLUMNS`) and
    ``outputs["timing_summary"]`` (the summary JSON) atomically.

    Parameters
    ----------
    inputs : mapping
        ``video``: the clip's video, or ``[video, <clip>.timestamps.csv]``. The frame times
        are those :mod:`lib.video` reads for the detection stage (the timestamps file beside
        the video when present, else the PTS); a declared timestamps file that is not that
        one is an error.
    outputs : mapping
        ``timing`` (``<clip>.timing.csv``) and ``timing_summary`` (``<clip>.timing.json``).
    params : mapping, optional
        The ``timing`` section (schema defaults fill missing keys).
    crossing, clip : str, optional
        Written into the summary (``clip`` defaults to the video's stem).

    Returns
    -------
    summary : TimingSummary
    frames : DataFrame
        As :func:`analyse`.

    Raises
    ------
    VideoError
        As :func:`analyse`; nothing is written then.
    """
    from . import provenance

    P = section(params)
    files = [Path(p) for p in _as_list(inputs["video"])]
    vid = files[0]
    used = video._ts_file(vid, True)
    for ts in files[1:]:
        if used is None or used.resolve() != ts.resolve():
            raise VideoError(f"{ts}: declared as the frame times of {vid}, but lib.video reads "
                             f"{used if used is not None else 'the container PTS'} for it; "
                             "the timestamps file must lie beside the video as "
                             f"{video.timestamps_path(vid).name}")
    summary, frames = analyse(vid, P, timestamps=True, images=True)
    clip = clip or vid.stem
    write_frames(outputs["timing"], frames)
    doc = {"crossing": crossing, "clip": clip, **summary.to_dict(),
           "verdict": verdict(summary.to_dict(), P),
           "frames_file": Path(outputs["timing"]).name,
           "frames_sha256": provenance.sha256(outputs["timing"]),
           "provenance": provenance.record(STAGE, {"crossing": crossing, "clip": clip,
                                                   "timing": P}, files)}
    provenance.write_json(outputs["timing_summary"], doc)
    return summary, frames


def run_clip(crossing: str, clip: str, params: Mapping[str, Any] | None = None
             ) -> tuple[TimingSummary, pd.DataFrame]:
    """:func:`run_stage` on the clip's files as the DAG names them (:mod:`lib.stages`):
    ``data/raw/<crossing>/videos/<clip>.mp4`` -> ``data/interim/<crossing>/<clip>.timing.{csv,json}``;
    ``params``: the ``timing`` section."""
    from . import stages

    ins, outs = stages.files(STAGE, crossing, clip)
    return run_stage(ins, outs, params, crossing, clip)


def frame_sigma(path: str | os.PathLike) -> pd.Series:
    """Each frame's timestamp sigma from a clip's stage-15 table (eq. 8).

    Parameters
    ----------
    path : path
        ``data/interim/<c>/<clip>.timing.csv`` (:func:`lib.paths.timing_file`; the stage-70
        input ``timing``), with at least the columns ``frame`` and ``sigma_t_s``.

    Returns
    -------
    Series
        Index ``frame`` (int64: the 0-based decoded frame number, the ``frame`` of the
        detections, tracks and kinematics), values ``sigma_t_s`` (float64, s): the standard
        deviation of that frame's time as a time of its image (a repeated image's includes
        its lag, eq. 8). Sorted by frame; named ``sigma_t_s``.

    Raises
    ------
    TimingError
        The file is missing, empty or not CSV, lacks a column, has a frame number that is not
        a whole number >= 0 or repeats one, or a sigma that is not a finite number >= 0 (the
        message names the file, the column and the first bad line).
    """
    path = Path(path)
    if not path.is_file():
        raise TimingError(f"{path}: frame-timing table not found (run stage {STAGE} for "
                          "this clip first)")
    try:
        df = pd.read_csv(path, dtype=str, keep_default_na=False)   # the text, for messages
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise TimingError(f"{path}: not a frame-timing table ({exc})") from None
    for col in ("frame", "sigma_t_s"):
        if col not in df.columns:
            raise TimingError(f"{path}: no column {col!r} (columns: {', '.join(map(str, df.columns))})")
    if not len(df):
        raise TimingError(f"{path}: frame-timing table has no rows")

    def bad(col: str, mask: np.ndarray, what: str):
        k = int(np.flatnonzero(mask)[0])
        raise TimingError(f"{path}: column {col!r}, line {k + 2}: {df[col].iloc[k]!r} is not "
                          f"{what}")

    frame = pd.to_numeric(df["frame"], errors="coerce").to_numpy(dtype=float)
    ok = np.isfinite(frame) & (frame >= 0) & (frame == np.round(frame))
    if not ok.all():
        bad("frame", ~ok, "a frame number (a whole number >= 0)")
    dup = pd.Series(frame).duplicated().to_numpy()
    if dup.any():
        bad("frame", dup, "a new frame number (it repeats an earlier row's)")
    sig = pd.to_numeric(df["sigma_t_s"], errors="coerce").to_numpy(dtype=float)
    ok = np.isfinite(sig) & (sig >= 0)
    if not ok.all():
        bad("sigma_t_s", ~ok, "a timestamp sigma (a finite number of seconds >= 0)")
    out = pd.Series(sig, index=pd.Index(frame.astype(np.int64), name="frame"), name="sigma_t_s")
    return out.sort_index()


def read_summary(path: str | os.PathLike) -> dict:
    """A clip's stage-15 summary (``<clip>.timing.json``, :func:`lib.paths.timing_summary_file`)
    as a dict; :class:`TimingError` naming the file when it is missing, not JSON, or lacks a
    key :func:`report_table` reads (naming the key)."""
    import json

    path = Path(path)
    if not path.is_file():
        raise TimingError(f"{path}: frame-timing summary not found (run stage {STAGE} for "
                          "this clip first)")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise TimingError(f"{path}: not a frame-timing summary ({exc})") from None
    if not isinstance(doc, dict):
        raise TimingError(f"{path}: not a frame-timing summary (a JSON object expected)")
    for k in _REPORT_KEYS:
        if k not in doc:
            raise TimingError(f"{path}: no key {k!r} (not written by stage {STAGE}?)")
    return doc


def report_table(json_paths: Sequence[str | os.PathLike]) -> pd.DataFrame:
    """The frame timing of a crossing's clips as a report-ready table, one row per clip.

    Parameters
    ----------
    json_paths : sequence of path
        The clips' ``<clip>.timing.json`` (stage 15; the report's input ``timing_summary``),
        in the order of the rows.

    Returns
    -------
    DataFrame
        :data:`REPORT_COLUMNS`: ``clip``; ``time source`` (``timestamps.csv`` or ``pts``);
        ``declared fps`` (the header's rate, :func:`declared_rate`; NaN when it has none) and
        ``measured fps`` (eq. 2), frames/s to 4 decimals; ``frames`` (decoded);
        ``dropped frames`` (missing frames, eq. 3); ``repeated images`` (eq. 10); ``VFR``
        (``yes`` / ``no``, eq. 7); ``jitter (ms)`` (sigma_j, eq. 7), ``sigma_t (ms)`` (an
        ordinary frame's timestamp sigma) and ``sigma_t max (ms)`` (the largest, eq. 8), ms
        to 4 decimals; ``verdict`` (the findings in words, :func:`verdict`).

    Raises
    ------
    TimingError
        A file that is missing or lacks a key (:func:`read_summary`).
    """
    rows = []
    for p in json_paths:
        d = read_summary(p)
        fps, _ = declared_rate(d)
        rows.append([
            d["clip"], d["time_source"], round(fps, 4) if fps else np.nan,
            round(d["measured_fps"], 4), int(d["n_frames"]), int(d["n_missing"]),
            int(d["n_image_duplicates"]), "yes" if d["vfr"] else "no",
            round(1000 * d["jitter_sd_s"], 4), round(1000 * d["sigma_t_s"], 4),
            round(1000 * d["sigma_t_max_s"], 4), d["verdict"]])
    return pd.DataFrame(rows, columns=REPORT_COLUMNS)


def main(argv=None) -> int:
    """``python -m lib.timing VIDEO [VIDEO ...] [--pts] [--no-images] [--json F]
    [--frames-dir D]``: print each clip's timing summary; ``--json`` writes the summaries,
    ``--frames-dir`` each clip's per-frame findings as ``<clip>.timing.csv``."""
    import argparse
    import json
    import sys

    ap = argparse.ArgumentParser(prog="python -m lib.timing",
                                 description="frame-timing evidence of video clips")
    ap.add_argument("videos", nargs="+", type=Path)
    ap.add_argument("--pts", action="store_true",
                    help="analyse the container PTS even when <clip>.timestamps.csv exists")
    ap.add_argument("--no-images", action="store_true",
                    help="timestamps only: do not decode frames (no repeated-image test)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--frames-dir", type=Path, default=None)
    a = ap.parse_args(argv)
    out = {}
    for v in a.videos:
        try:
            s, fr = analyse(v, None, timestamps=not a.pts, images=not a.no_images)
        except VideoError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        out[str(v)] = s.to_dict()
        declared = f"{s.declared_average_fps:.4f}" if s.declared_average_fps else "no"
        print(f"{v.name}: {s.n_frames} frames, declared {declared} fps, measured "
              f"{s.measured_fps:.4f} fps, {s.n_missing} missing in {s.n_drop_gaps} gaps, "
              f"{s.n_image_duplicates} repeated images, {s.n_pts_duplicates} PTS duplicates, "
              f"VFR {s.vfr}, jitter {1000 * s.jitter_sd_s:.3f} ms, resolution "
              f"{1000 * s.timestamp_resolution_s:.4f} ms, sigma_t {1000 * s.sigma_t_s:.3f} ms "
              f"(max {1000 * s.sigma_t_max_s:.3f} ms)")
        if a.frames_dir is not None:
            a.frames_dir.mkdir(parents=True, exist_ok=True)
            write_frames(a.frames_dir / f"{v.stem}.timing.csv", fr)
    if a.json is not None:
        from .provenance import write_text

        write_text(a.json, json.dumps(out, indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

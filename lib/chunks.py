"""Chunked clips: a long recording detected and tracked in overlapping chunks, then stitched.

A recording of hours is cut *logically* (no re-encoding: each job seeks in the same file)
into chunks of ``video.chunk_s`` seconds of frame time. Chunk ``k`` **owns** the frames with

.. math::  k L \\le t < (k + 1) L                                                     (1)

(``L = chunk_s``; the last chunk also owns the remainder) and is **processed** over

.. math::  k L - O/2 \\le t < (k + 1) L + O/2                                          (2)

(``O = overlap_s``), so that neighbouring chunks both see the ``O`` seconds around each
border ``b_k = k L``. Detection (stage 20) and tracking (stage 30) run once per chunk, as
separate Snakemake jobs; memory per job is bounded by the chunk. Frame indices and times stay
the clip's own (the container's PTS or ``<clip>.timestamps.csv``) in every chunk.

**Stitching** (:func:`stitch`). At border ``b_k`` the tracks of chunk ``k-1`` and chunk ``k``
are compared on their matched boxes inside the overlap ``[b_k - O/2, b_k + O/2)``. For each
pair ``(a, b)`` with ``n_ab`` common frames and per-frame IoU values ``IoU_f``,

.. math::  s_{ab} = \\operatorname{median}_f \\mathrm{IoU}_f, \\quad
           \\text{candidate if } n_{ab} \\ge n_{min} \\text{ and } s_{ab} \\ge s_{min}   (3)

and a one-to-one assignment maximising ``sum s_ab`` (Hungarian,
:func:`scipy.optimize.linear_sum_assignment`) joins them: the joined track takes ``a``'s rows
before ``b_k`` and ``b``'s rows from ``b_k`` on. A track with no partner keeps only the rows
its chunk owns (1), so that no vehicle is counted twice in an overlap. Joined chains get new
ids, numbered by their first frame (deterministic), and fragment linking and the minimum track
duration of ``tracking`` are applied again over the stitched clip, as in an unchunked run.

A frame the decoder cannot decode (a corrupt stretch of the file) is skipped in a chunk job,
and the chunk's decode log records its time range (:func:`lib.video.iter_frames`,
``errors="skip"``); the rest of the recording is processed.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import pandas as pd

from . import paths

__all__ = ["Chunk", "ChunkError", "plan", "clip_duration", "clip_chunks", "frame_range",
           "detect_chunk", "track_chunk", "gather_detections", "stitch", "chunk_log",
           "write_clip_log", "chunk_files", "decode_table"]

#: the kinds of per-chunk files (``paths.chunk_file``)
KINDS = {"detections": "detections.parquet", "decode": "decode.json",
         "tracks": "tracks.parquet"}


class ChunkError(ValueError):
    """A chunk plan or a chunk's files are not usable; the message names the file or key."""


@dataclass(frozen=True)
class Chunk:
    """One chunk of a clip (times in s of the clip's frame time).

    Attributes
    ----------
    index : int
        0-based chunk number; :attr:`name` is ``c000``, ``c001``, ...
    own_start_s, own_end_s : float
        The frames the chunk owns, ``own_start_s <= t < own_end_s`` (eq. 1; the first chunk
        starts at ``-inf``, the last ends at ``+inf``).
    start_s, end_s : float
        The frames it processes, ``start_s <= t < end_s`` (eq. 2).
    """

    index: int
    own_start_s: float
    own_end_s: float
    start_s: float
    end_s: float

    @property
    def name(self) -> str:
        return f"c{self.index:03d}"


def plan(duration_s: float, chunk_s: float, overlap_s: float) -> list[Chunk]:
    """The chunks of a clip ``duration_s`` long (eq. 1-2).

    ``ceil(duration_s / chunk_s)`` chunks, except that a last remainder shorter than
    ``overlap_s`` (or one frame) is owned by the chunk before it instead of forming a chunk of
    its own.

    Parameters
    ----------
    duration_s : float
        Time of the clip's last frame, s (the first is 0).
    chunk_s : float
        Chunk length ``L``, s (> 0).
    overlap_s : float
        Overlap ``O`` between neighbouring chunks, s (>= 0, below ``chunk_s``).

    Returns
    -------
    list of Chunk
    """
    if not (chunk_s > 0):
        raise ChunkError(f"video.chunk_s must be positive, got {chunk_s}")
    if not (0 <= overlap_s < chunk_s):
        raise ChunkError(f"video.overlap_s must be >= 0 and below video.chunk_s ({chunk_s} s), "
                         f"got {overlap_s}")
    n = max(1, math.ceil(duration_s / chunk_s))
    if n > 1 and duration_s - (n - 1) * chunk_s < max(overlap_s, 1e-6):
        n -= 1
    half = overlap_s / 2.0
    out = []
    for k in range(n):
        own0 = -math.inf if k == 0 else k * chunk_s
        own1 = math.inf if k == n - 1 else (k + 1) * chunk_s
        out.append(Chunk(k, own0, own1, own0 - half if k else -math.inf,
                         own1 + half if k < n - 1 else math.inf))
    return out


def clip_duration(c: str, clip: str, P: Mapping) -> float:
    """Duration of a clip, s: from its video when it exists (demux only, no decoding), else
    the scene's ``duration_s`` (a synthetic crossing not rendered yet)."""
    from . import video as _video

    vp = paths.video_file(c, clip)
    if vp.is_file():
        t = _video.frame_times(vp)
        return float(t[-1] - t[0])
    scene = P.get("scene") or {}
    if "duration_s" in scene:
        return float(scene["duration_s"])
    raise ChunkError(f"{vp}: video not found, so the chunks of clip {clip!r} are unknown "
                     f"(video.chunk_s is set in {paths.params_file(c)}); put the video there")


def clip_chunks(c: str, clip: str, P: Mapping) -> list[Chunk]:
    """The clip's chunks by its validated params ``P`` (``video`` section), or ``[]`` when the
    clip is not chunked (``video.chunk_s`` null)."""
    v = P["video"]
    if v["chunk_s"] is None:
        return []
    return plan(clip_duration(c, clip, P), float(v["chunk_s"]), float(v["overlap_s"]))


def chunk_files(c: str, clip: str, chunks: Iterable[Chunk], kind: str) -> list[Path]:
    """Per-chunk files of one ``kind`` (``detections``, ``decode``, ``tracks``), in chunk
    order."""
    return [paths.chunk_file(c, clip, ch.name, KINDS[kind]) for ch in chunks]


def frame_range(times: np.ndarray, chunk: Chunk) -> tuple[int, int]:
    """Decoded-frame index range ``[i0, i1)`` a chunk processes (eq. 2)."""
    t = np.asarray(times, dtype=float)
    i0 = 0 if chunk.start_s == -math.inf else int(np.searchsorted(t, chunk.start_s, "left"))
    i1 = len(t) if chunk.end_s == math.inf else int(np.searchsorted(t, chunk.end_s, "left"))
    return i0, i1


def owned(t: np.ndarray | pd.Series, chunk: Chunk) -> np.ndarray:
    """Mask of the times a chunk owns (eq. 1)."""
    t = np.asarray(t, dtype=float)
    return (t >= chunk.own_start_s) & (t < chunk.own_end_s)


def _json_chunk(ch: Chunk) -> dict:
    d = asdict(ch)
    d["name"] = ch.name
    return {k: (None if isinstance(v, float) and math.isinf(v) else v) for k, v in d.items()}


# ---------------------------------------------------------------------------------------------
# per-chunk jobs
# ---------------------------------------------------------------------------------------------

def detect_chunk(video: str | Path, chunk: Chunk, params: Mapping[str, Any],
                 out_detections: str | Path, out_decode: str | Path,
                 inputs: Sequence[str | Path] = (), warmup_s: float = 0.0) -> pd.DataFrame:
    """Detect over one chunk (stage 20, scatter) and write its detections and decode log.

    Undecodable frames are skipped and their time ranges recorded (``faults`` of the decode
    log). A stateful detector (MOG2) starts from the background the whole clip starts from
    (``mog2.init_background_s`` at the clip's start) and runs ``warmup_s`` before the chunk's
    first frame as in a continuous run (its selective update included: a vehicle standing in
    the warm-up is held, not learned), so that at the chunk's start its model is close to that
    of one continuous run.

    Parameters
    ----------
    video : path
        The clip.
    chunk : Chunk
    params : dict
        ``detection`` section.
    out_detections, out_decode : path
        ``<clip>.<chunk>.detections.parquet`` and ``<clip>.<chunk>.decode.json``.
    inputs : sequence of path
        Files recorded in the provenance (the video and its timestamps file).
    warmup_s : float
        ``video.warmup_s``: a stateful detector (MOG2) is run over this many seconds before
        the chunk's first frame without keeping their detections, so that its background
        model at the chunk's start is close to that of a continuous run, s.
    """
    from . import detection as D
    from . import video as _video
    from .provenance import write_json

    times = _video.frame_times(video)
    i0, i1 = frame_range(times, chunk)
    w0 = i0
    if warmup_s > 0 and i0 > 0 and D.detector_class(params).stateful:
        w0 = int(np.searchsorted(times, times[i0] - warmup_s, "left"))
    faults: list[dict] = []
    if i1 > i0:
        # every chunk starts from the background the whole clip starts from (MOG2's initial
        # background of the clip's first seconds, where no queue has formed yet): a background
        # estimated at a busy moment inside a long recording takes in the dark parts that the
        # vehicles queuing at a stop line share, and keeps them as a ghost for minutes; the
        # warm-up then adapts it to the chunk's own light as a continuous run would (with the
        # selective update: learned freely, the car standing at the stop line in the warm-up
        # became such a ghost, and the cars queuing after it merged with it)
        det = D.detect_video(video, params, start=w0, stop=i1, errors="skip", faults=faults,
                             record_from=i0, background_from=0)
    else:
        det = D.detections_frame([])
    # each undecodable frame is reported once: by the chunk that owns it (eq. 1)
    o0, o1 = (int(np.searchsorted(times, x, "left")) if np.isfinite(x) else (0 if x < 0 else
              len(times)) for x in (chunk.own_start_s, chunk.own_end_s))
    faults = [dict(f, first_frame=a, last_frame=b, frames=b - a + 1,
                   t_start_s=float(times[a]), t_end_s=float(times[b]))
              for f in faults
              for a, b in [(max(f["first_frame"], o0), min(f["last_frame"], o1 - 1))] if a <= b]
    D.write_detections(out_detections, det, params, list(inputs) or [video])
    write_json(out_decode, {"chunk": _json_chunk(chunk), "first_frame": i0, "stop_frame": i1,
                            "frames": i1 - i0,
                            "decoded": i1 - i0 - sum(f["frames"] for f in faults),
                            "faults": faults})
    return det


def track_chunk(video: str | Path, detections: str | Path, chunk: Chunk,
                params: Mapping[str, Any], out_tracks: str | Path,
                inputs: Sequence[str | Path] = ()) -> pd.DataFrame:
    """Track one chunk's detections (stage 30, scatter) and write its tracks (ids local to the
    chunk; :func:`stitch` joins them)."""
    from . import tracking as TR
    from . import video as _video

    dp = Path(detections)
    if not dp.is_file():
        raise ChunkError(f"{dp}: chunk detections not found (run the chunk's detection first)")
    det = pd.read_parquet(dp)
    times = _video.frame_times(video)
    i0, i1 = frame_range(times, chunk)
    if i1 - i0 < 2:
        tracks = TR.empty_tracks()
    else:
        tracks = TR.track_video(video, det, params, start=i0, stop=i1, errors="skip")
    TR.write_tracks(out_tracks, tracks, params, [video, dp, *inputs])
    return tracks


# ---------------------------------------------------------------------------------------------
# gather
# ---------------------------------------------------------------------------------------------

def _read_chunk_table(path: str | Path, what: str) -> pd.DataFrame:
    p = Path(path)
    if not p.is_file():
        raise ChunkError(f"{p}: chunk {what} not found (rerun the DAG: the chunk's job is redone)")
    return pd.read_parquet(p)


def gather_detections(files: Sequence[str | Path], chunks: Sequence[Chunk]) -> pd.DataFrame:
    """The clip's detections: each frame's from the chunk that owns it (eq. 1)."""
    if len(files) != len(chunks):
        raise ChunkError(f"{len(files)} chunk detection files for {len(chunks)} chunks")
    parts = []
    for f, ch in zip(files, chunks):
        d = _read_chunk_table(f, "detections")
        parts.append(d[owned(d["t"], ch)])
    out = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()
    return out.sort_values(["frame"], kind="stable").reset_index(drop=True)


def chunk_log(decode_files: Sequence[str | Path], chunks: Sequence[Chunk], chunk_s: float | None,
              overlap_s: float, n_frames: int) -> dict:
    """The clip's chunk log: the plan and each chunk's decode log (undecodable time ranges
    under ``faults``, also pooled)."""
    logs = []
    for f in decode_files:
        p = Path(f)
        try:
            logs.append(json.loads(p.read_text()))
        except FileNotFoundError:
            raise ChunkError(f"{p}: chunk decode log not found (rerun the DAG)") from None
        except json.JSONDecodeError as exc:
            raise ChunkError(f"{p}: not valid JSON ({exc}); delete it and rerun") from None
    faults = [dict(fl, chunk=lg["chunk"]["name"]) for lg in logs for fl in lg["faults"]]
    return {"chunked": chunk_s is not None, "chunk_s": chunk_s, "overlap_s": overlap_s,
            "frames": int(n_frames), "chunks": logs, "faults": faults,
            "undecodable_frames": int(sum(fl["frames"] for fl in faults))}


def write_clip_log(path: str | Path, log: Mapping) -> Path:
    """Write the clip's chunk log (``<clip>.chunks.json``) atomically."""
    from .provenance import write_json

    return write_json(path, dict(log))


def decode_table(files: Sequence[str | Path]) -> pd.DataFrame:
    """The clips' chunking and undecodable stretches as a report table, one row per clip.

    Parameters
    ----------
    files : sequence of path
        The clips' ``<clip>.chunks.json`` (stage 20; the report's input ``chunks``).

    Returns
    -------
    DataFrame
        ``clip``, ``jobs`` (``one`` or ``N chunks of L s``), ``undecodable frames`` and
        ``undecodable stretches`` (each as ``t_start-t_end s``, or ``none``).
    """
    rows = []
    for f in files:
        p = Path(f)
        try:
            d = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ChunkError(f"{p}: cannot read the chunk log ({exc}); rerun stage 20") from None
        clip = p.name[: -len(".chunks.json")] if p.name.endswith(".chunks.json") else p.stem
        jobs = (f"{len(d['chunks'])} chunks of {d['chunk_s']:g} s" if d.get("chunked")
                else "one")
        where = ", ".join(f"{fl['t_start_s']:.2f}-{fl['t_end_s']:.2f} s" for fl in d["faults"])
        rows.append([clip, jobs, int(d["undecodable_frames"]), where or "none"])
    return pd.DataFrame(rows, columns=["clip", "jobs", "undecodable frames",
                                       "undecodable stretches"])


# ---------------------------------------------------------------------------------------------
# stitch
# ---------------------------------------------------------------------------------------------

def _pair_scores(a: pd.DataFrame, b: pd.DataFrame, min_frames: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Track ids of ``a`` and ``b`` and the median IoU (eq. 3) of every pair with at least
    ``min_frames`` common frames (``nan`` otherwise)."""
    from .tracking import box_iou

    ia = np.unique(a["track_id"].to_numpy())
    ib = np.unique(b["track_id"].to_numpy())
    s = np.full((len(ia), len(ib)), np.nan)
    if not len(ia) or not len(ib):
        return ia, ib, s
    ra = {k: i for i, k in enumerate(ia)}
    rb = {k: j for j, k in enumerate(ib)}
    cols = ["x1", "y1", "x2", "y2"]
    ious: dict[tuple[int, int], list[float]] = {}
    bf = {f: g for f, g in b.groupby("frame", sort=False)}
    for f, ga in a.groupby("frame", sort=False):
        gb = bf.get(f)
        if gb is None:
            continue
        m = box_iou(ga[cols].to_numpy(float), gb[cols].to_numpy(float))
        ta, tb = ga["track_id"].to_numpy(), gb["track_id"].to_numpy()
        for i, j in zip(*np.nonzero(m > 0)):
            ious.setdefault((ra[ta[i]], rb[tb[j]]), []).append(float(m[i, j]))
    for (i, j), v in ious.items():
        if len(v) >= min_frames:
            s[i, j] = float(np.median(v))
    return ia, ib, s


def stitch(parts: Sequence[pd.DataFrame], chunks: Sequence[Chunk], tracking: Mapping[str, Any],
           min_iou: float = 0.5, min_frames: int = 5) -> tuple[pd.DataFrame, dict]:
    """Join the chunks' tracks into the clip's tracks (module docstring, eq. 3).

    Parameters
    ----------
    parts : sequence of DataFrame
        Each chunk's tracks table (clip frame indices and times; ids local to the chunk).
    chunks : sequence of Chunk
        The plan, in the order of ``parts``.
    tracking : dict
        ``tracking`` section: its ``link`` and ``min_track_s`` are applied again over the
        stitched clip.
    min_iou, min_frames : float, int
        ``video.stitch_min_iou`` and ``video.stitch_min_frames``.

    Returns
    -------
    tracks : DataFrame
        Tracks table of the clip (contract columns), ids ``1..n`` by first frame.
    report : dict
        Per border: time, tracks of each side in the overlap, pairs joined and their median
        IoU; and the number of tracks before and after.
    """
    from scipy.optimize import linear_sum_assignment

    from .params import section_params
    from .tracking import TRACK_COLUMNS, empty_tracks, link_fragments

    if len(parts) != len(chunks):
        raise ChunkError(f"{len(parts)} chunk track tables for {len(chunks)} chunks")
    tp = section_params("tracking", tracking)
    prv: dict[tuple[int, int], tuple[int, int]] = {}   # (chunk, id) -> its partner before
    borders = []
    for k in range(1, len(chunks)):
        b_t = chunks[k].own_start_s
        lo, hi = chunks[k].start_s, chunks[k - 1].end_s
        A, B = parts[k - 1], parts[k]
        A = A[A["matched"] & (A["t"] >= lo) & (A["t"] < hi)]
        B = B[B["matched"] & (B["t"] >= lo) & (B["t"] < hi)]
        ia, ib, s = _pair_scores(A, B, min_frames)
        joined = []
        ok = np.isfinite(s) & (s >= min_iou)
        if ok.any():
            cost = np.where(ok, -np.nan_to_num(s), 1.0)
            for i, j in zip(*linear_sum_assignment(cost)):
                if ok[i, j]:
                    prv[(k, int(ib[j]))] = (k - 1, int(ia[i]))
                    joined.append(float(s[i, j]))
        borders.append({"border_s": b_t, "tracks_before": int(len(ia)),
                        "tracks_after": int(len(ib)), "joined": len(joined),
                        "median_iou": float(np.median(joined)) if joined else None})
    rows, n_parts = [], 0
    for k, (df, ch) in enumerate(zip(parts, chunks)):
        for tid, g in df.groupby("track_id", sort=True):
            n_parts += 1
            key = (k, int(tid))
            # every track keeps the rows its chunk owns (eq. 1): where a partner was joined
            # it takes over at the border, and an unjoined track is not counted twice
            keep = owned(g["t"].to_numpy(float), ch)
            gg = g[keep]
            if len(gg):
                rows.append((key, gg))
    # chain heads and the chain of each key
    chain: dict[tuple[int, int], tuple[int, int]] = {}
    for key, _ in rows:
        head = key
        while head in prv:
            head = prv[head]
        chain[key] = head
    if not rows:
        return empty_tracks(), {"borders": borders, "chunk_tracks": n_parts, "tracks": 0}
    frames = []
    for key, g in rows:
        g = g.copy()
        g["_head_chunk"], g["_head_id"] = chain[key]
        frames.append(g)
    df = pd.concat(frames, ignore_index=True)
    first = df.groupby(["_head_chunk", "_head_id"])["frame"].min().reset_index()
    first = first.sort_values(["frame", "_head_chunk", "_head_id"], kind="stable")
    new_id = {(int(a), int(b)): i + 1 for i, (a, b) in
              enumerate(zip(first["_head_chunk"], first["_head_id"]))}
    df["track_id"] = [new_id[(int(a), int(b))] for a, b in zip(df["_head_chunk"], df["_head_id"])]
    df = df.drop(columns=["_head_chunk", "_head_id"])[TRACK_COLUMNS]
    df = df.astype({"track_id": "int64"})
    lk = tp["link"]
    if lk["enabled"] and len(chunks) > 1:
        df = link_fragments(df, float(lk["max_gap_s"]), float(lk["min_iou"]),
                            float(lk["max_size_ratio"]), float(lk["velocity_window_s"]))
    if float(tp["min_track_s"]) > 0 and len(df):
        m = df[df.matched].groupby("track_id")["t"].agg(lambda s: s.max() - s.min())
        df = df[df.track_id.isin(m.index[m >= float(tp["min_track_s"])])]
    df = df.sort_values(["track_id", "frame"], kind="stable").reset_index(drop=True)
    return df, {"borders": borders, "chunk_tracks": n_parts,
                "tracks": int(df["track_id"].nunique()) if len(df) else 0}


# ---------------------------------------------------------------------------------------------
# command line: one chunk job of the DAG
# ---------------------------------------------------------------------------------------------

def _chunk_by_name(c: str, clip: str, name: str, P: Mapping) -> Chunk:
    chunks = clip_chunks(c, clip, P)
    for ch in chunks:
        if ch.name == name:
            return ch
    raise ChunkError(f"{paths.params_file(c)}: clip {clip!r} has no chunk {name!r} under "
                     f"video.chunk_s = {P['video']['chunk_s']} (chunks: "
                     f"{', '.join(ch.name for ch in chunks) or 'none'})")


def main(argv: list[str] | None = None) -> int:
    """``python -m lib.chunks detect|track CROSSING CLIP CHUNK --io JSON``: one chunk job (the
    Snakefile's ``detect_chunk`` / ``track_chunk`` rules)."""
    from . import params as lp

    ap = argparse.ArgumentParser(prog="python -m lib.chunks", description=main.__doc__)
    ap.add_argument("step", choices=["detect", "track"])
    ap.add_argument("crossing")
    ap.add_argument("clip")
    ap.add_argument("chunk")
    ap.add_argument("--io", required=True, help="the rule's {input} / {output} as JSON")
    a = ap.parse_args(argv)
    io = json.loads(a.io)
    P = lp.load(paths.params_file(a.crossing))
    ch = _chunk_by_name(a.crossing, a.clip, a.chunk, P)
    ins, outs = io["input"], io["output"]
    vids = ins["video"] if isinstance(ins["video"], list) else [ins["video"]]
    try:
        if a.step == "detect":
            det = detect_chunk(vids[0], ch, P["detection"], outs["detections"], outs["decode"],
                               vids, float(P["video"]["warmup_s"]))
            print(f"{a.crossing}/{a.clip} {ch.name}: {len(det)} detections")
        else:
            tr = track_chunk(vids[0], ins["detections"], ch, P["tracking"], outs["tracks"],
                             vids[1:])
            print(f"{a.crossing}/{a.clip} {ch.name}: {tr['track_id'].nunique()} tracks")
    except (OSError, ValueError) as exc:   # WriteError, VideoError, ChunkError, ...
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        print(f"error: {a.step} {a.crossing}/{a.clip} {a.chunk}: {where}"
              f"{exc.strerror if isinstance(exc, OSError) and exc.strerror else exc}",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

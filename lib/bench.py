"""Throughput benchmarks of the detection + tracking stages (``python -m lib.bench``).

On a synthetic 1920x1080 25 fps clip (moving box "vehicles" on a textured road, made by
:func:`synthetic_clip`; no dependency on the scene simulator) it measures

* decode-only fps (PyAV, BGR conversion at full size, as the pipeline does),
* ``mog2`` + ``deepsort`` fps (decode, detect, embed, track),
* ``yolox`` + ``deepsort`` and ``ssd-mobilenet-coco`` + ``deepsort`` fps,
* one YOLOX-Nano network pass through ``cv2.dnn`` and through ``onnxruntime`` (the runtime
  the ``yolox`` backend uses; :func:`yolox_runtimes`),

prints each with its ratio to decode-only speed and a cProfile summary of where the time
goes. A CNN finds nothing on the box "vehicles", so its tracker has no work there: with
``--real CLIP`` (default ``../shared/data/videos/residential-street.mp4`` when present) the
CNN + DeepSORT rows are timed again on that real clip scaled to the same frame size
(:func:`scaled_clip`), with real cars to detect, embed and track. ``--quick`` uses a shorter clip. Results depend on the machine and on other load.

:func:`synthetic_clip` is also used by the unit tests (small sizes) to make clips with exact
timestamps, optional dropped frames and truth boxes.
"""
from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import tempfile
import time
from fractions import Fraction
from pathlib import Path

import numpy as np
import pandas as pd

from . import video as _video

__all__ = ["synthetic_clip", "scaled_clip", "run_pipeline", "yolox_runtimes", "main"]


#: Throughput targets (frames per second on 2 cores at 1920x1080, 25 fps; issue 17): a row
#: meets its target when its measured fps is at least this.
TARGETS_FPS = {"mog2+deepsort": 50.0, "mog2+bytetrack": 100.0, "yolox+deepsort": 15.0,
               "ssd-mobilenet-coco+deepsort": 10.0}


def synthetic_clip(path: str | os.PathLike, width: int = 320, height: int = 180,
                   fps: float = 25.0, duration_s: float = 4.0, n_vehicles: int = 2,
                   drop_prob: float = 0.0, seed: int = 0, noise_sigma: float = 2.0,
                   write_timestamps: bool = True, vehicles: bool = True,
                   time_base: Fraction | None = None) -> pd.DataFrame:
    """Write a small synthetic traffic clip (H.264 MP4) and return its truth boxes.

    Vehicles are textured boxes (body panels + darker window band) moving at constant speed along
    horizontal lanes on a textured static background with Gaussian sensor noise.

    Parameters
    ----------
    path : path
        Output ``.mp4``; ``<stem>.timestamps.csv`` is written beside it when
        ``write_timestamps``.
    width, height : int
        Frame size, px (even).
    fps : float
        Nominal rate (may be fractional, e.g. ``30000/1001``).
    duration_s : float
        Length, s.
    n_vehicles : int
        Number of vehicles (alternating directions, staggered entry).
    drop_prob : float
        Probability that a frame is missing (the kept frames keep their true times).
    seed : int
        Seed of the ``numpy.random.Generator`` (background, colours, noise, drops).
    vehicles : bool
        ``False``: an empty road (no moving objects).
    time_base : Fraction, optional
        Stream time base; default ``1/90000`` for integer rates, ``1/numerator`` of the rate
        as a fraction otherwise (1/30000 for 30000/1001), so that every PTS is exact.

    Returns
    -------
    DataFrame
        Truth: ``frame, t, vehicle_id, x1, y1, x2, y2, visibility`` (frame = index of the
        decoded frame in the file).
    """
    rng = np.random.default_rng(seed)
    path = Path(path)
    n_nominal = int(np.floor(duration_s * fps))
    k = np.arange(n_nominal)
    keep = rng.random(n_nominal) >= drop_prob
    keep[0] = True
    k = k[keep]
    if time_base is None:
        fr = Fraction(fps).limit_denominator(100000)
        time_base = Fraction(1, fr.numerator) if fr.denominator > 1 else Fraction(1, 90000)
    t = np.array([float(Fraction(int(i)) / Fraction(fps).limit_denominator(100000)) for i in k])
    # background: smooth shading + texture + lane markings
    yy, xx = np.mgrid[0:height, 0:width]
    base = 90 + 30 * np.sin(xx / width * 3.1) * np.cos(yy / height * 2.3)
    tex = rng.normal(0, 6, (height // 4 + 1, width // 4 + 1))
    tex = np.kron(tex, np.ones((4, 4)))[:height, :width]
    bg = np.clip(base + tex, 0, 255)
    bg = np.dstack([bg * 0.95, bg, bg * 1.05])
    lanes = [int(height * f) for f in (0.45, 0.72)]
    for v in lanes:
        bg[v - 1:v + 1, ::16][:, :, :] = 200
    bg = bg.astype(np.float32)
    # vehicles
    L, H = int(width * 0.16), int(height * 0.13)
    vs = []
    for i in range(n_vehicles if vehicles else 0):
        d = 1 if i % 2 == 0 else -1
        speed = width * (0.28 + 0.06 * rng.random())        # px/s
        enter = 0.8 + i * (duration_s - 0.8) / max(1, n_vehicles + 1) * 0.6   # after MOG2 start-up
        lane = lanes[i % 2] - H // 2 - (i // 2) % 2 * 2
        # strong body colours (BGR): white, red, blue, yellow, dark grey, green
        palette = [(235, 235, 235), (40, 40, 210), (200, 80, 30), (40, 210, 230), (25, 25, 25),
                   (60, 180, 60)]
        col = np.array(palette[(i + seed) % len(palette)], dtype=np.float32)
        # body texture that moves with the vehicle (panels, lights): MOG2 and the appearance
        # embedder see structure, not a flat patch
        tex_v = col * (0.75 + 0.5 * rng.random((H, L, 1))).astype(np.float32)
        tex_v[:, :: max(2, L // 6)] *= 0.6
        tex_v[H // 5:H // 5 + H // 4, L // 4:L - L // 4] = col * 0.45
        vs.append((i + 1, d, speed, enter, lane, np.clip(tex_v, 0, 255)))
    rows = []

    def frames():
        for fi, ti in enumerate(t):
            img = bg.copy()
            for vid, d, speed, enter, top, col in vs:
                x0 = -L + (ti - enter) * speed if d > 0 else width - (ti - enter) * speed
                x1, x2 = int(round(x0)), int(round(x0)) + L
                if x2 <= 0 or x1 >= width or ti < enter:
                    continue
                a, b = max(0, x1), min(width, x2)
                img[top:top + H, a:b] = col[:, a - x1:b - x1]
                img[top + H - 2:top + H, a:b] = 20
                vis = (b - a) / L
                rows.append((fi, ti, vid, float(a), float(top), float(b), float(top + H), vis))
            img += rng.normal(0, noise_sigma, img.shape).astype(np.float32)
            yield np.clip(img, 0, 255).astype(np.uint8)

    _video.write_video(path, frames(), t, time_base=time_base)
    if write_timestamps:
        from .provenance import write_csv

        write_csv(_video.timestamps_path(path), pd.DataFrame({"frame": np.arange(len(t)), "t": t}))
    return pd.DataFrame(rows, columns=["frame", "t", "vehicle_id", "x1", "y1", "x2", "y2",
                                       "visibility"])


def decode_fps(path, max_frames=None) -> tuple[float, float]:
    """(wall-clock fps, CPU-seconds per frame) of decoding + BGR conversion."""
    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    for _ in _video.iter_frames(path, stop=max_frames):
        n += 1
    return n / (time.perf_counter() - t0), (time.process_time() - c0) / max(1, n)


def run_pipeline(path, det_params: dict, trk_params: dict, max_frames: int | None = None
                 ) -> tuple[float, pd.DataFrame, dict]:
    """Decode + detect + track in one pass (as the two stages do together; frames decoded
    ahead in a thread, :func:`lib.video.prefetch`, and detected as the detection stage does,
    :func:`lib.detection.detect_frames`: YOLOX detects ``detection.threads`` frames at once).

    Returns (wall-clock fps, tracks table, per-frame ms {detect: wall clock waiting for the
    next detected frame (decode included), track: wall clock; cpu: CPU time of this
    process, all threads})."""
    from . import detection, tracking

    det = detection.make_detector(det_params)
    times = _video.frame_times(path)
    tr = tracking.make_tracker(trk_params, _video.median_frame_interval(times))
    parts = {"detect": 0.0, "track": 0.0}
    n = 0
    t_start, c_start = time.perf_counter(), time.process_time()
    it = detection.detect_frames(det, _video.prefetch(_video.iter_frames(path, stop=max_frames)))
    while True:
        a = time.perf_counter()
        try:
            fr, d = next(it)
        except StopIteration:
            break
        c = time.perf_counter()
        tr.update(fr.index, fr.t, d.boxes, d.scores, d.classes, fr.image)
        e = time.perf_counter()
        parts["detect"] += c - a
        parts["track"] += e - c
        n += 1
    fps = n / (time.perf_counter() - t_start)
    parts = {k: v / max(1, n) * 1000 for k, v in parts.items()}
    parts["cpu"] = (time.process_time() - c_start) / max(1, n) * 1000
    return fps, tr.result(), parts


def _profile(fn, top=12) -> str:
    pr = cProfile.Profile()
    pr.enable()
    fn()
    pr.disable()
    s = io.StringIO()
    pstats.Stats(pr, stream=s).sort_stats("tottime").print_stats(top)
    lines = [ln for ln in s.getvalue().splitlines() if ln.strip()]
    start = next(i for i, ln in enumerate(lines) if "ncalls" in ln)
    return "\n".join(lines[start:start + top + 1])


def yolox_runtimes(clip: str | os.PathLike, sizes: tuple[int, ...] = (416,), repeat: int = 20,
                   threads: int = 2) -> dict[int, tuple[float, float, float]]:
    """Time one YOLOX-Nano pass on the first frame of ``clip`` through ``cv2.dnn`` and through
    ``onnxruntime`` (the runtime :class:`lib.detection.YoloxDetector` uses), both on
    ``threads`` threads; returns ``{input_px: (cv2_ms, onnxruntime_ms, max_abs_output_diff)}``
    (median of ``repeat`` passes each, after one warm-up)."""
    import cv2

    from .detection import YoloxDetector, yolox_model_file
    from .params import validate

    frame = next(_video.iter_frames(clip))[2]
    out = {}
    for px in sizes:
        det = YoloxDetector(validate({"crossing": "bench", "detection": {
            "backend": "yolox", "threads": threads, "yolox": {"input_px": px}}})["detection"])
        blob, _ = det._letterbox(frame)
        # one pass on ``threads`` intra-op threads (the detector itself runs one thread per
        # frame and several frames at once: detect_frames)
        sess = det._session(det.model_file, threads)
        cv2.setNumThreads(threads)
        net = cv2.dnn.readNetFromONNX(str(yolox_model_file()))

        def run_cv():
            net.setInput(blob)
            return net.forward()

        def run_ort():
            return sess.run(None, {det.input_name: blob})[0]

        res = []
        for f in (run_cv, run_ort):
            f()
            ts = []
            for _ in range(repeat):
                t0 = time.perf_counter()
                y = f()
                ts.append(time.perf_counter() - t0)
            res.append((1000 * float(np.median(ts)), y))
        out[px] = (res[0][0], res[1][0], float(np.abs(res[0][1] - res[1][1]).max()))
    return out


def scaled_clip(src: str | os.PathLike, dst: str | os.PathLike, width: int, height: int,
                duration_s: float) -> Path:
    """The first ``duration_s`` seconds of video ``src`` resized to ``width x height`` (px,
    aspect not kept) and written to ``dst`` with the source's frame times."""
    import cv2

    def frames():
        for fr in _video.iter_frames(src):
            if fr.t - t0[0] > duration_s:
                return
            yield cv2.resize(fr.image, (width, height), interpolation=cv2.INTER_LINEAR)

    t = _video.frame_times(src)
    t0 = [float(t[0])]
    times = [float(x) for x in t if x - t[0] <= duration_s]
    return _video.write_video(dst, frames(), times, crf=18)


def main(argv=None) -> int:
    from . import params as _params

    ap = argparse.ArgumentParser(prog="python -m lib.bench", description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=12.0, help="clip length (s)")
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1080)
    ap.add_argument("--fps", type=float, default=25.0)
    ap.add_argument("--vehicles", type=int, default=4)
    ap.add_argument("--no-profile", action="store_true")
    ap.add_argument("--quick", action="store_true", help="4 s clip")
    ap.add_argument("--real", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"
                                          / "videos" / "residential-street.mp4"),
                    help="real clip for the CNN + tracker rows (scaled to --width x --height); "
                         "'' = none")
    a = ap.parse_args(argv)
    if a.quick:
        a.duration = 4.0
    P = _params.validate({"crossing": "bench"})
    with tempfile.TemporaryDirectory() as tmp:
        clip = Path(tmp) / "bench.mp4"
        t0 = time.perf_counter()
        synthetic_clip(clip, a.width, a.height, a.fps, a.duration, a.vehicles, seed=1,
                       noise_sigma=1.5)
        print(f"synthetic clip {a.width}x{a.height} {a.fps:g} fps {a.duration:g} s "
              f"({_video.probe(clip).n_frames} frames) written in {time.perf_counter() - t0:.1f} s"
              f"; cores {os.cpu_count()}, load {os.getloadavg()[0]:.2f}")
        dec, dec_cpu = decode_fps(clip)
        print(f"decode-only (PyAV, BGR, threads AUTO): {dec:7.1f} fps  [cpu {dec_cpu * 1000:.1f} ms "
              "per frame]")
        results = {"decode": dec}
        for px, (t_cv, t_ort, diff) in yolox_runtimes(clip).items():
            print(f"YOLOX-Nano pass at {px} px: cv2.dnn {t_cv:6.1f} ms, onnxruntime {t_ort:6.1f} ms "
                  f"({t_cv / t_ort:.2f} x), outputs agree to {diff:.1e}")
        cfgs = [("mog2+deepsort", dict(P["detection"], backend="mog2"), P["tracking"]),
                ("yolox+deepsort", dict(P["detection"], backend="yolox"), P["tracking"]),
                ("ssd-mobilenet-coco+deepsort", dict(P["detection"], backend="ssd-mobilenet-coco"),
                 P["tracking"]),
                ("mog2+bytetrack", dict(P["detection"], backend="mog2"),
                 dict(P["tracking"], backend="bytetrack"))]
        blind = set()
        for name, dp, tp in cfgs:
            fps, tracks, parts = run_pipeline(clip, dp, tp)
            results[name] = fps
            part = ", ".join(f"{k} {v:.1f} ms" for k, v in parts.items())
            n = tracks.track_id.nunique()
            if n == 0:
                blind.add(name)     # a CNN sees no vehicle in the box clip: the tracker idles
            print(f"{name:28s}: {fps:7.1f} fps  ratio to decode {fps / dec:5.2f}  "
                  f"[{part} per frame; {n} tracks"
                  f"{': nothing detected, not a measure (see the real-clip row)' if n == 0 else ''}]")
        if a.real and Path(a.real).is_file():
            real = scaled_clip(a.real, Path(tmp) / "real.mp4", a.width, a.height, a.duration)
            print(f"\nreal clip {Path(a.real).name} scaled to {a.width}x{a.height}, "
                  f"{_video.probe(real).n_frames} frames:")
            for name, dp, tp in cfgs[:3]:
                fps, tracks, parts = run_pipeline(real, dp, tp)
                results[name + " (real)"] = fps
                part = ", ".join(f"{k} {v:.1f} ms" for k, v in parts.items())
                print(f"{name + ' (real)':28s}: {fps:7.1f} fps  [{part} per frame; "
                      f"{tracks.track_id.nunique()} tracks]")
        if not a.no_profile:
            for name, dp, tp in cfgs[:2]:
                print(f"\n--- cProfile of {name} (first 100 frames, by own time) ---")
                print(_profile(lambda: run_pipeline(clip, dp, tp, max_frames=100)))
        print(f"load average after the runs: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores "
              "(other processes share the cores: fps are lower bounds; cpu ms/frame is this "
              "process's own CPU time, 2 cores = 2000 ms of CPU per wall second)")
        tgt = dict(TARGETS_FPS)
        tgt.update({k + " (real)": tgt[k] for k in list(tgt) if k + " (real)" in results})
        tgt = {k: v for k, v in tgt.items() if k not in blind}
        print("\ntargets:", ", ".join(f"{k} >= {v:g} fps: {'met' if results[k] >= v else 'NOT met'}"
                                      f" ({results[k]:.1f})" for k, v in tgt.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

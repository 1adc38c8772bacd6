"""Render speed of the simulator: a 20 s 1920x1080 scene with three vehicles must render
(video + truth + points + GNSS) in under 60 s on 2 cores.

    python benchmarks/bench_render.py [--duration 20] [--res 1920x1080]

Prints the wall time of the whole ``lib.simulate.simulate`` call, and a split of the
per-frame time into rendering and encoding.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lib.simulate import VideoWriter, build_scene, frame_times, simulate  # noqa: E402


def spec(duration: float, res) -> dict:
    return {
        "name": "bench-render", "seed": 1, "duration_s": duration, "fps": 25,
        "resolution": list(res),
        "camera": {"height_m": 12, "distance_m": 30, "yaw_deg": 60, "focal_px": 1400},
        "occluders": [{"type": "tree", "x": 5.0, "y": -14.0, "radius_m": 2.5, "height_m": 6}],
        "vehicles": [
            {"lane": 0, "enter_s": 0.0, "s0_m": 40, "v0_kmh": 50, "profile": "brake",
             "brake_at_s": 3.0, "decel_ms2": 4.0, "gnss": True},
            {"lane": 2, "enter_s": 0.0, "s0_m": 50, "v0_kmh": 50, "profile": "constant"},
            {"lane": 1, "enter_s": 2.0, "s0_m": 40, "v0_kmh": 45, "profile": "constant",
             "cls": "van"},
        ],
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--res", default="1920x1080")
    a = ap.parse_args()
    res = tuple(int(x) for x in a.res.split("x"))
    sp = spec(a.duration, res)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        simulate(sp, Path(d) / "raw", write_params=False)
        total = time.perf_counter() - t0
        # split: render only, then encode only
        sc = build_scene(sp)
        t, keep = frame_times(sc.spec)
        t = t[keep][:150]
        t1 = time.perf_counter()
        frames = []
        for k, _, img, _ in sc.frames(t):
            if k % 3 == 0:
                frames.append(img)
        tr = (time.perf_counter() - t1) / len(t)
        vw = VideoWriter(Path(d) / "x.mp4", res, 25.0)
        t2 = time.perf_counter()
        for i, tk in enumerate(t):
            vw.write(frames[i // 3], tk)
        vw.close()
        te = (time.perf_counter() - t2) / len(t)
    n = int(a.duration * 25)
    print(f"simulate {a.res} {a.duration:.0f} s ({n} frames, 3 vehicles): {total:.1f} s total "
          f"({total / n * 1000:.1f} ms/frame); render {tr * 1000:.1f} ms/frame, encode "
          f"{te * 1000:.1f} ms/frame; target < 60 s: {'PASS' if total < 60 else 'FAIL'}")


if __name__ == "__main__":
    main()

"""Throughput of the smoothers.

Smooths ``--tracks`` (10,000) synthetic 2-D tracks of ``--samples`` (300) samples with each
smoother in one batched call (``t`` shape (m, n), ``x`` shape (m, n, 2)) and prints tracks per
second. Two sampling cases:

* ``regular``: 25 fps, each track with its own start time (the common case);
* ``irregular``: 25 fps with 5 % dropped frames and +-4 ms jitter, so every track has its own
  time base (resampling paths; the spline then fits one track per call).

Usage::

    .venv/bin/python benchmarks/bench_smoothing.py [--tracks 10000] [--samples 300] [--methods rts savgol]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lib import smoothing  # noqa: E402
from lib import params as lp  # noqa: E402


def make_tracks(m: int, n: int, irregular: bool, rng: np.random.Generator):
    k = np.arange(n, dtype=float)
    if irregular:
        # 5 % dropped frames: index gaps of 2 frames, plus jitter
        steps = 1 + (rng.random((m, n)) < 0.05)
        steps[:, 0] = 0
        k = np.cumsum(steps, axis=1).astype(float)
    t = rng.uniform(0, 100, (m, 1)) + k / 25.0 + (rng.uniform(-0.004, 0.004, (m, n)) if irregular else 0)
    if irregular:
        t = np.sort(t, axis=1)
    tt = t - t[:, :1]
    v0 = rng.uniform(8, 22, (m, 1))
    d = rng.uniform(2, 5, (m, 1))
    tb = rng.uniform(2, 6, (m, 1))
    tau = np.clip(tt - tb, 0, v0 / d)
    s = v0 * np.minimum(tt, tb) + v0 * tau - 0.5 * d * tau ** 2
    ang = rng.uniform(0, 2 * np.pi, (m, 1))
    x = np.stack([s * np.cos(ang), s * np.sin(ang)], axis=-1) + rng.normal(0, 0.05, (m, n, 2))
    return t, x


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tracks", type=int, default=10_000)
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--methods", nargs="*", default=list(smoothing.METHODS))
    ap.add_argument("--cases", nargs="*", default=["regular", "irregular"])
    a = ap.parse_args(argv)
    rng = np.random.default_rng(1)
    params = {m: lp.defaults("trajectory", m) for m in smoothing.METHODS}
    print(f"{a.tracks} tracks x {a.samples} samples x 2 axes; parameters = trajectory defaults")
    print(f"{'case':10s} {'smoother':12s} {'seconds':>8s} {'tracks/s':>10s}  params")
    for case in a.cases:
        t, x = make_tracks(a.tracks, a.samples, case == "irregular", rng)
        for m in a.methods:
            t0 = time.perf_counter()
            xs, v, acc = smoothing.smooth(t, x, m, **params[m])
            dt = time.perf_counter() - t0
            assert xs.shape == x.shape and np.isfinite(acc).all()
            print(f"{case:10s} {m:12s} {dt:8.2f} {a.tracks / dt:10.0f}  {params[m]}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Which homography method is most accurate where the vehicles drive? (shipped scenes)

For every shipped scene (``params/sim-*.yaml``; no rendering: ``lib.simulate.build_scene``
gives the true camera, the control points and the vehicles' paths) this script draws
``--draws`` independent sets of noisy control points (the scene's ``click_sigma_px`` on the
pixels, ``--survey-sigma`` m on the world coordinates, ``rng = default_rng([seed, draw])``),
fits every method of ``lib.calibration`` (``fit_homography``; ``ml`` with the same sigmas
the calibration section would give it) and measures the TRUE calibration error: the true
footprint centres of all vehicles, every 0.2 s while on the road and inside the image, are
projected with the true camera (noise-free pixels) and mapped back by each fitted ``H``.

It also reports which method each selection rule would have chosen (``rms_m``: the reference
study's lowest world error on the control points; ``rms_norm``: the lowest noise-normalised
residual) and the true error of that choice.

Run:  .venv/bin/python benchmarks/calibration_methods.py [--draws 50] [--out FILE]
"""
from __future__ import annotations

import argparse
import glob
import json
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lib import calibration as C  # noqa: E402
from lib.simulate import build_scene  # noqa: E402


def true_paths(sc, step_s: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """World (N,2) and true pixel (N,2) positions of every vehicle's footprint centre."""
    t = np.arange(0.0, float(sc.spec["duration_s"]), step_s)
    xy = []
    for v in sc.vehicles:
        s = v.state(t)
        xy.append(np.column_stack([s["x"], s["y"]])[s["present"]])
    xy = np.concatenate(xy) if xy else np.zeros((0, 2))
    uv = sc.camera.project(np.column_stack([xy, np.zeros(len(xy))]))
    w, h = sc.camera.image_size
    ok = np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] <= w) & (uv[:, 1] >= 0) \
        & (uv[:, 1] <= h)
    return xy[ok], uv[ok]


def run_scene(params_file: str, draws: int, survey_sigma: float) -> dict:
    P = yaml.safe_load(Path(params_file).read_text())
    sc = build_scene(P["scene"], source=params_file)
    click = float(sc.spec["noise"]["click_sigma_px"])
    sec = {"click_sigma_px": click, "survey_sigma_m": survey_sigma, "n_monte_carlo": 0}
    xy_true, uv_path = true_paths(sc)
    uv0 = sc.marker_uv
    xy0 = sc.markers[:, :2]
    ids = [f"P{i + 1:02d}" for i in range(len(xy0))]

    def path_error(H) -> float:
        w, _ = C.apply_h(np.asarray(H, float), uv_path)
        return float(np.sqrt(np.mean(np.sum((w - xy_true) ** 2, axis=1))))

    err = {m: [] for m in C.METHODS}
    chosen = {k: [] for k in C.SELECT_BY}
    for k in range(draws):
        rng = np.random.default_rng([int(sc.spec["seed"]), 1000 + k])
        uv = uv0 + rng.normal(0.0, click, uv0.shape)
        xy = xy0 + rng.normal(0.0, survey_sigma, xy0.shape)
        pts = pd.DataFrame({"point_id": ids, "u": uv[:, 0], "v": uv[:, 1],
                            "x": xy[:, 0], "y": xy[:, 1]})
        for key in C.SELECT_BY:
            # lib.calibration.fit itself fits every method and applies the selection rule
            cal = C.fit(pts, {**sec, "select_by": key}, loo=False)
            chosen[key].append((cal.method, path_error(cal.H)))
        for m in C.METHODS:
            H = cal.methods[m].get("H")
            err[m].append(np.nan if H is None else path_error(H))
    out = {"scene": P["crossing"], "n_markers": int(len(xy0)), "n_path_points": int(len(xy_true)),
           "click_sigma_px": click, "survey_sigma_m": survey_sigma, "methods": {}, "select": {}}
    for m, e in err.items():
        e = np.asarray(e, float)
        out["methods"][m] = {"mean_m": float(np.nanmean(e)), "median_m": float(np.nanmedian(e)),
                             "p90_m": float(np.nanquantile(e, 0.9))}
    for key, rows in chosen.items():
        e = np.array([r[1] for r in rows], float)
        picks = pd.Series([r[0] for r in rows]).value_counts().to_dict()
        out["select"][key] = {"mean_m": float(np.nanmean(e)), "median_m": float(np.nanmedian(e)),
                              "picks": {str(a): int(b) for a, b in picks.items()}}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--draws", type=int, default=50, help="noise draws per scene")
    ap.add_argument("--survey-sigma", type=float, default=0.02, help="survey noise, m per axis")
    ap.add_argument("--scenes", nargs="*", default=None,
                    help="params files (default params/sim-*.yaml)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "out" / "calibration_methods.json"))
    a = ap.parse_args(argv)
    files = a.scenes or sorted(glob.glob(str(ROOT / "params" / "sim-*.yaml")))
    t0 = time.perf_counter()
    res = [run_scene(f, a.draws, a.survey_sigma) for f in files]
    ms = list(C.METHODS)
    print(f"True calibration error along the vehicles' paths, RMS over path points, mean over "
          f"{a.draws} noise draws [m] (survey sigma {a.survey_sigma} m)")
    print(f"{'scene':20s} " + " ".join(f"{m:>11s}" for m in ms)
          + " | chosen by rms_m  chosen by rms_norm")
    for r in res:
        best = min(ms, key=lambda m: r["methods"][m]["mean_m"])
        cells = [f"{r['methods'][m]['mean_m']:10.3f}{'*' if m == best else ' '}" for m in ms]
        print(f"{r['scene']:20s} " + " ".join(cells)
              + f" | {r['select']['rms_m']['mean_m']:14.3f}  {r['select']['rms_norm']['mean_m']:17.3f}")
    n_best = sum(min(ms, key=lambda m: r["methods"][m]["mean_m"]) == "ml" for r in res)
    print(f"ml has the lowest mean error in {n_best} of {len(res)} scenes; "
          f"({time.perf_counter() - t0:.0f} s)")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    from lib.provenance import write_json
    write_json(a.out, {"draws": a.draws, "scenes": res})
    print(f"results: {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

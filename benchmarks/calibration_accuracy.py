"""Calibration-stage accuracy and uncertainty coverage on a synthetic
pinhole camera (independent of the simulator).

Camera: 1920x1080 px, f = 1200 px, principal point at the centre, no distortion; mounted
12 m above the road plane at (0, -12, 12) m, looking along +y and pitched down so that the
optical axis meets the road 25 m ahead. Eight well-spread ground control points (the corners
and edge midpoints of a 24 m x 36 m area 16-52 m ahead of the camera, jittered by up to 1 m,
all inside the image) are projected and given
0.5 px Gaussian click noise per axis; their world coordinates are exact (survey_sigma_m = 0,
unless --survey-sigma is given, which then perturbs the world points too). The calibration is
fitted with lib.calibration.fit (all methods, the lowest select_by figure kept). 50 independent ground
points drawn uniformly inside the control points' convex hull are projected with their TRUE
(noise-free) pixels, so their error is the calibration error alone, which is what the
Monte-Carlo covariance (Calibration.covariance) describes.

Reported, pooled over seeds:
- RMS of the 2-D position error (m) of the 50 points (target: < 0.05 m);
- per-axis coverage: fraction of |err_x| < sigma_x and |err_y| < sigma_y (Gaussian: 68.3 %);
- ellipse coverage: fraction with Mahalanobis d^2 = e^T C^-1 e < 1 (2-D Gaussian: 39.3 %);
- chi-square view: mean d^2 (expect 2), fraction d^2 < 5.991 (expect 95 %).
Errors of the 50 points of one seed are strongly correlated (one homography), so coverage is
only meaningful pooled over many seeds.

Run:  .venv/bin/python benchmarks/calibration_accuracy.py [--seeds 40] [--mc 500]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lib import calibration as C  # noqa: E402

IMAGE_SIZE = (1920, 1080)


def camera(height: float = 12.0, f: float = 1200.0, back: float = 12.0, aim: float = 25.0):
    """Pinhole camera ``(K, R, t)`` with x_cam = R X + t, looking along +y, pitched down."""
    K = np.array([[f, 0, IMAGE_SIZE[0] / 2], [0, f, IMAGE_SIZE[1] / 2], [0, 0, 1.0]])
    C0 = np.array([0.0, -back, height])
    target = np.array([0.0, aim, 0.0])
    z = target - C0
    z /= np.linalg.norm(z)                       # optical axis
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)                       # image right
    y = np.cross(z, x)                           # image down
    R = np.vstack([x, y, z])
    t = -R @ C0
    return K, R, t


def project(K, R, t, xy: np.ndarray) -> np.ndarray:
    """Ground points (N,2) m -> pixels (N,2)."""
    X = np.column_stack([xy, np.zeros(len(xy))])
    c = X @ R.T + t
    p = c @ K.T
    return p[:, :2] / p[:, 2:3]


def control_points(rng: np.random.Generator) -> np.ndarray:
    """Eight well-spread ground points: corners and edge midpoints of x in [-12, 12],
    y in [4, 40] m (16 to 52 m ahead of the camera), each jittered by up to 1 m."""
    base = np.array([[-12, 4], [0, 4], [12, 4], [12, 22], [12, 40], [0, 40], [-12, 40],
                     [-12, 22]], float)
    return base + rng.uniform(-1, 1, base.shape)


def inside_polygon(poly: np.ndarray, pts: np.ndarray) -> np.ndarray:
    from matplotlib.path import Path as MPath

    return MPath(poly).contains_points(pts)


def trial(seed: int, n_mc: int = 500, click_sigma: float = 0.5, survey_sigma: float = 0.0,
          n_test: int = 50, methods=None) -> dict:
    """One calibration + 50 check points; returns errors, covariances and summaries."""
    rng = np.random.default_rng(seed)
    K, R, t = camera()
    xy = control_points(rng)
    uv_true = project(K, R, t, xy)
    uv = uv_true + rng.normal(0, click_sigma, uv_true.shape)
    xy_obs = xy + (rng.normal(0, survey_sigma, xy.shape) if survey_sigma > 0 else 0.0)
    pts = pd.DataFrame({"point_id": [f"P{i + 1}" for i in range(len(xy))], "u": uv[:, 0],
                        "v": uv[:, 1], "x": xy_obs[:, 0], "y": xy_obs[:, 1]})
    params = {"click_sigma_px": click_sigma, "survey_sigma_m": survey_sigma,
              "n_monte_carlo": n_mc, "seed": seed, "image_size": list(IMAGE_SIZE)}
    if methods:
        params["methods"] = list(methods)
    pts = C.validate_points(pts, params, source=f"synthetic seed {seed}")
    cal = C.fit(pts, params, loo=False)
    # 50 independent ground points inside the hull (world hull <-> image hull)
    hull_w = C._convex_hull(xy)
    test = np.empty((0, 2))
    lo, hi = xy.min(0), xy.max(0)
    while len(test) < n_test:
        cand = rng.uniform(lo, hi, (4 * n_test, 2))
        cand = cand[inside_polygon(hull_w, cand)]
        # the image hull is that of the (noisy) clicked points: keep points inside it too
        cand = cand[cal.inside_hull(project(K, R, t, cand))]
        test = np.vstack([test, cand])
    test = test[:n_test]
    uv_test = project(K, R, t, test)
    with warnings.catch_warnings():
        warnings.simplefilter("error", C.CalibrationWarning)
        est = cal.image_to_world(uv_test)
        cov = cal.covariance(uv_test)
    err = est - test
    sig = np.sqrt(np.stack([cov[:, 0, 0], cov[:, 1, 1]], axis=1))
    d2 = np.einsum("ni,nij,nj->n", err, np.linalg.inv(cov), err)
    return {"seed": seed, "method": cal.method, "err": err, "sig": sig, "d2": d2,
            "rms_m": float(np.sqrt(np.mean(np.sum(err ** 2, 1)))),
            "ctrl_rms_m": cal.rms_m, "ctrl_rms_px": cal.rms_px}


def summarise(trials: list[dict]) -> dict:
    err = np.concatenate([t["err"] for t in trials])
    sig = np.concatenate([t["sig"] for t in trials])
    d2 = np.concatenate([t["d2"] for t in trials])
    per_seed = np.array([t["rms_m"] for t in trials])
    return {
        "n_seeds": len(trials), "n_points": int(len(err)),
        "rms_m": float(np.sqrt(np.mean(np.sum(err ** 2, 1)))),
        "rms_m_per_seed_median": float(np.median(per_seed)),
        "rms_m_per_seed_max": float(per_seed.max()),
        "seeds_rms_below_0.05": float(np.mean(per_seed < 0.05)),
        "coverage_per_axis": float(np.mean(np.abs(err) < sig)),
        "coverage_per_axis_x": float(np.mean(np.abs(err[:, 0]) < sig[:, 0])),
        "coverage_per_axis_y": float(np.mean(np.abs(err[:, 1]) < sig[:, 1])),
        "coverage_ellipse_1sigma": float(np.mean(d2 < 1.0)),
        "chi2_mean_d2": float(np.mean(d2)),
        "coverage_chi2_95": float(np.mean(d2 < 5.991)),
        "methods_chosen": pd.Series([t["method"] for t in trials]).value_counts().to_dict(),
        "expected": {"coverage_per_axis": 0.683, "coverage_ellipse_1sigma": 0.393,
                     "chi2_mean_d2": 2.0, "coverage_chi2_95": 0.95},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=40, help="number of independent seeds")
    ap.add_argument("--mc", type=int, default=500, help="Monte-Carlo samples per calibration")
    ap.add_argument("--click-sigma", type=float, default=0.5, help="click noise, px")
    ap.add_argument("--survey-sigma", type=float, default=0.0, help="survey noise, m")
    ap.add_argument("--json", type=str, default=None, help="also write the summary here")
    a = ap.parse_args(argv)
    t0 = time.time()
    trials = [trial(s, a.mc, a.click_sigma, a.survey_sigma) for s in range(a.seeds)]
    s = summarise(trials)
    s["seconds"] = round(time.time() - t0, 1)
    s["config"] = {"click_sigma_px": a.click_sigma, "survey_sigma_m": a.survey_sigma,
                   "n_monte_carlo": a.mc, "camera": "1920x1080, f=1200 px, 12 m high"}
    print(json.dumps(s, indent=2))
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(s, indent=2) + "\n")
    ok = s["rms_m"] < 0.05
    print(f"accuracy: RMS {s['rms_m']:.4f} m (< 0.05: {'PASS' if ok else 'FAIL'}); "
          f"per-axis 1-sigma coverage {100 * s['coverage_per_axis']:.1f} % (expect 68.3); "
          f"ellipse {100 * s['coverage_ellipse_1sigma']:.1f} % (expect 39.3); "
          f"mean d2 {s['chi2_mean_d2']:.2f} (expect 2)")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

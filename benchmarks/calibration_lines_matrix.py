"""Lane lines only vs surveyed points: road-position error on the 12 validation-matrix scenes.

For every scene ``params/sim-{const50,brake4,brake7649}-{0,30,60,90}.yaml`` (no rendering:
``lib.simulate.build_scene`` gives the true camera, the road, its markings and the markers)
and each of ``--draws`` noise draws ``d`` (``rng = default_rng([seed, 100 + d])`` for the
points, ``default_rng([seed, 200 + d])`` for the segments; draw 0 is what the simulator
writes, ``[seed, 6]`` / ``[seed, 8]``):

- **points**: the stage's point fit (``lib.calibration.fit`` on
  ``Scene.points_table(rng)``, the scene's calibration section: every method, selection by
  ``rms_norm``, no Monte-Carlo);
- **lines**: ``lib.calibration.lines.fit_lines`` on ``Scene.segments_table(rng)`` only (the
  lane dividers, road edges and centre line as ``along`` segments, the dashes, gaps and lane
  widths as ``length`` segments, endpoints with the same click noise; sigma_px = the scene's
  ``click_sigma_px``).

Score: noise-free pixels of true road points (the camera's projection) mapped back by each
calibration; error = distance (m) to the true point. Two regions:

``grid``  road points every 1 m along x and 0.5 m across y over the carriageway
          (``|y| <= half``), inside the frame, in front of the camera and no deeper than the
          clickable depth of the markings (``f * 0.15 m / 1 px``, the rule of
          ``Scene.marking_segments``);
``paths`` the vehicles' true footprint centres every 0.2 s while inside the frame (the
          region where the stages measure; ``benchmarks/calibration_methods.py``).

The lines calibration has its own frame (origin under the camera, x along the road towards
the along vanishing point): its positions are put into the scene frame by the camera's
TRUE foot ``(C_x, C_y)`` and the road axis ``+-x`` (the sign the fit's pan implies, or for a
camera looking across the road the better of the two), i.e. no parameter is fitted to the
truth (``lines``). ``lines_rigid`` / ``points_rigid`` are after the best rigid 2-D alignment
to the truth (Kabsch; what distances and speeds see). ``ratio`` = RMS(lines) / RMS(points)
over all draws of a scene, ``ratio_rigid`` the same after the alignment (the target: <= 2).
The in-frame figure carries the error of the lines frame's origin (the fitted camera foot,
some 30 m from the road: a relative height or tilt error moves it), which no distance sees.

``--k1``: lens distortion from the lines (plumb line) instead. The cameras of
``sim-brake4-{0,30,60,90}`` (the four geometries of the matrix) with ``camera.k1`` set to
-0.05 and -0.15 (the renderer's model); ``Scene.segments_table`` then writes every line as an
8-click polyline; ``fit_lines(distortion="k1")`` on ``--draws`` noise draws
(``default_rng([seed, 300 + d])``). Reported per camera and k1: median and largest relative
error of k1, the share within 10 %, the empirical sd of k1 over the draws and the median
reported sigma.

Run:  .venv/bin/python benchmarks/calibration_lines_matrix.py [--draws 20] [--json FILE] [--k1]
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lib import calibration as C  # noqa: E402
from lib.calibration.lines import fit_lines  # noqa: E402
from lib.simulate import LINE_WIDTH_M, build_scene  # noqa: E402

SCENES = [f"sim-{k}-{y}" for k in ("const50", "brake4", "brake7649") for y in (0, 30, 60, 90)]


def grid_points(sc, step_x: float = 1.0, step_y: float = 0.5) -> np.ndarray:
    """Road points (N, 2) m of the ``grid`` region (module docstring)."""
    road, cam = sc.road, sc.camera
    x = np.arange(-road.length / 2, road.length / 2 + 1e-9, step_x)
    y = np.arange(-road.half, road.half + 1e-9, step_y)
    X, Y = np.meshgrid(x, y)
    xy = np.column_stack([X.ravel(), Y.ravel()])
    return xy[visible(sc, xy)]


def in_frame(sc, xy: np.ndarray) -> np.ndarray:
    """Road points (N, 2) m that the true camera projects inside the image."""
    cam = sc.camera
    uv = cam.project(np.column_stack([xy, np.zeros(len(xy))]))
    w, h = cam.image_size
    ok = np.isfinite(uv).all(1)
    with np.errstate(invalid="ignore"):
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] <= w) & (uv[:, 1] >= 0) & (uv[:, 1] <= h)
    return ok


def visible(sc, xy: np.ndarray) -> np.ndarray:
    """In the frame and no deeper than where a lane line is 1 px wide."""
    cam = sc.camera
    X = np.column_stack([xy, np.zeros(len(xy))])
    return in_frame(sc, xy) & (cam.depth(X) < cam.K[0, 0] * LINE_WIDTH_M / 1.0)


def path_points(sc, step_s: float = 0.2) -> np.ndarray:
    """The vehicles' true footprint centres (N, 2) m every ``step_s`` inside the frame."""
    t = np.arange(0.0, float(sc.spec["duration_s"]), step_s)
    xy = [np.column_stack([s["x"], s["y"]])[s["present"]]
          for s in (v.state(t) for v in sc.vehicles)]
    xy = np.concatenate(xy) if xy else np.zeros((0, 2))
    return xy[in_frame(sc, xy)]


def kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a`` (N, 2) moved by the rotation + translation that best fits it to ``b``."""
    ca, cb = a.mean(0), b.mean(0)
    U, _, Vt = np.linalg.svd((a - ca).T @ (b - cb))
    D = np.diag([1.0, np.sign(np.linalg.det(U @ Vt))])
    R = (U @ D @ Vt).T
    return (a - ca) @ R.T + cb


def to_scene(xy_lines: np.ndarray, sc, pan_deg: float, truth: np.ndarray) -> np.ndarray:
    """Lines-frame positions in the scene frame by the true camera foot and the road axis
    (module docstring)."""
    C0 = sc.camera.center[:2]
    cands = []
    for s in (1.0, -1.0):
        cands.append(C0 + s * xy_lines)
    # the fit's +x points towards the along vanishing point, in front of the camera: its
    # sign in the scene is that of the camera's forward direction along x
    fwd_x = sc.camera.R[2, 0]
    if abs(fwd_x) > 0.05:
        return cands[0] if fwd_x > 0 else cands[1]
    err = [np.nanmean(np.linalg.norm(c - truth, axis=1)) for c in cands]
    return cands[int(np.argmin(err))]


def rms(e: np.ndarray) -> float:
    e = e[np.isfinite(e)]
    return float(np.sqrt(np.mean(e ** 2))) if len(e) else float("nan")


def run_scene(name: str, draws: int) -> dict:
    pf = ROOT / "params" / f"{name}.yaml"
    P = yaml.safe_load(pf.read_text())
    sc = build_scene(P["scene"], source=str(pf))
    seed = int(sc.spec["seed"])
    click = float(sc.spec["noise"]["click_sigma_px"])
    sec = C.section(dict(P.get("calibration") or {}, n_monte_carlo=0,
                         image_size=list(sc.camera.image_size)))
    regions = {"grid": grid_points(sc), "paths": path_points(sc)}
    uv = {k: sc.camera.project(np.column_stack([v, np.zeros(len(v))])) for k, v in regions.items()}
    err = {k: {m: [] for m in ("points", "lines", "points_rigid", "lines_rigid")} for k in regions}
    methods, notes = [], []
    n_seg = None
    for d in range(draws):
        rp = np.random.default_rng([seed, 6] if d == 0 else [seed, 100 + d])
        rs = np.random.default_rng([seed, 8] if d == 0 else [seed, 200 + d])
        pts = C.validate_points(sc.points_table(rp), sec)
        cal = C.fit(pts, sec, loo=False)
        methods.append(cal.method)
        seg = sc.segments_table(rs)
        n_seg = len(seg)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", C.CalibrationWarning)
            lc = fit_lines(seg, sc.camera.image_size, sigma_px=click, source=name)
        notes += [str(w.message) for w in caught]
        for k, truth in regions.items():
            wp = cal.image_to_world(uv[k], warn=False)
            wl = to_scene(lc.image_to_world(uv[k]), sc, lc.params["pan_deg"], truth)
            err[k]["points"].append(np.linalg.norm(wp - truth, axis=1))
            err[k]["lines"].append(np.linalg.norm(wl - truth, axis=1))
            ok = np.isfinite(wp).all(1) & np.isfinite(wl).all(1)
            err[k]["points_rigid"].append(np.linalg.norm(kabsch(wp[ok], truth[ok]) - truth[ok], axis=1))
            err[k]["lines_rigid"].append(np.linalg.norm(kabsch(wl[ok], truth[ok]) - truth[ok], axis=1))
    out = {"scene": name, "yaw_deg": float(sc.spec["camera"]["yaw_deg"]), "draws": draws,
           "n_markers": int(len(sc.markers)), "n_segments": int(n_seg),
           "point_methods": {m: methods.count(m) for m in sorted(set(methods))},
           "n_warnings": len(notes), "warning_example": notes[0] if notes else None}
    for k, truth in regions.items():
        r = {m: rms(np.concatenate(v)) for m, v in err[k].items()}
        r["n_points"] = int(len(truth))
        r["depth_max_m"] = float(sc.camera.depth(np.column_stack([truth, np.zeros(len(truth))])).max()) \
            if len(truth) else None
        r["ratio"] = r["lines"] / r["points"]
        r["ratio_rigid"] = r["lines_rigid"] / r["points_rigid"]
        out[k] = r
    return out


K1_SCENES = [f"sim-brake4-{y}" for y in (0, 30, 60, 90)]
K1_VALUES = (-0.05, -0.15)


def run_k1(name: str, k1: float, draws: int) -> dict:
    """k1 recovery on one camera (module docstring, ``--k1``)."""
    pf = ROOT / "params" / f"{name}.yaml"
    P = yaml.safe_load(pf.read_text())
    spec = copy.deepcopy(P["scene"])
    spec["camera"]["k1"] = k1
    sc = build_scene(spec, source=str(pf))
    click = float(sc.spec["noise"]["click_sigma_px"])
    est, sig, vf = [], [], []
    for d in range(draws):
        seg = sc.segments_table(np.random.default_rng([int(sc.spec["seed"]), 300 + d]))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", C.CalibrationWarning)
            lc = fit_lines(seg, sc.camera.image_size, sigma_px=click, distortion="k1", source=name)
        est.append(lc.params["k1"])
        sig.append(lc.to_dict()["param_sigma"]["k1"])
        vf.append(lc.variance_factor)
    e = (np.asarray(est) - k1) / abs(k1)
    return {"scene": name, "yaw_deg": float(sc.spec["camera"]["yaw_deg"]), "k1": k1,
            "draws": draws, "median_abs_rel": float(np.median(np.abs(e))),
            "max_abs_rel": float(np.max(np.abs(e))), "mean_rel": float(np.mean(e)),
            "share_within_10pct": float(np.mean(np.abs(e) <= 0.10)),
            "sd_k1": float(np.std(est, ddof=1)) if draws > 1 else None,
            "median_sigma_k1": float(np.median(sig)), "median_variance_factor": float(np.median(vf))}


def main_k1(a) -> int:
    t0 = time.perf_counter()
    rows = []
    print(f"{'scene':16s} {'k1':>6s} {'med|e|':>7s} {'max|e|':>7s} {'<=10%':>6s} {'sd':>8s} "
          f"{'sigma':>8s} {'s0^2':>5s}")
    for name in K1_SCENES:
        for k1 in K1_VALUES:
            r = run_k1(name, k1, a.draws)
            rows.append(r)
            print(f"{name:16s} {k1:6.2f} {100 * r['median_abs_rel']:6.1f}% {100 * r['max_abs_rel']:6.1f}% "
                  f"{100 * r['share_within_10pct']:5.0f}% {r['sd_k1'] or float('nan'):8.4f} "
                  f"{r['median_sigma_k1']:8.4f} {r['median_variance_factor']:5.2f}", flush=True)
    res = {"draws": a.draws, "k1": rows, "runtime_s": time.perf_counter() - t0}
    print(f"{res['runtime_s']:.0f} s")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--draws", type=int, default=20, help="noise draws per scene")
    ap.add_argument("--scenes", nargs="*", default=SCENES)
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--k1", action="store_true", help="lens distortion recovery instead")
    a = ap.parse_args(argv)
    if a.k1:
        return main_k1(a)
    t0 = time.perf_counter()
    rows = []
    print(f"{'scene':20s} {'region':6s} {'points':>8s} {'lines':>8s} {'ratio':>6s} "
          f"{'pts_rig':>8s} {'lin_rig':>8s} {'ratio':>6s}   n")
    for name in a.scenes:
        r = run_scene(name, a.draws)
        rows.append(r)
        for k in ("grid", "paths"):
            g = r[k]
            print(f"{name:20s} {k:6s} {g['points']:8.4f} {g['lines']:8.4f} {g['ratio']:6.2f} "
                  f"{g['points_rigid']:8.4f} {g['lines_rigid']:8.4f} {g['ratio_rigid']:6.2f} "
                  f"{g['n_points']:5d}", flush=True)
    worst = {k: max(r[k]["ratio"] for r in rows) for k in ("grid", "paths")}
    worst_r = {k: max(r[k]["ratio_rigid"] for r in rows) for k in ("grid", "paths")}
    res = {"draws": a.draws, "scenes": rows, "worst_ratio": worst, "worst_ratio_rigid": worst_r,
           "target_met_rigid": bool(all(v <= 2.0 for v in worst_r.values())),
           "target_met_frame": bool(all(v <= 2.0 for v in worst.values())),
           "runtime_s": time.perf_counter() - t0}
    for tag, w, ok in (("in the lines frame (origin: the fitted camera foot)", worst,
                        res["target_met_frame"]),
                       ("after rigid alignment (distances, speeds)", worst_r,
                        res["target_met_rigid"])):
        print(f"worst ratio lines/points {tag}: grid {w['grid']:.2f}, paths {w['paths']:.2f} "
              f"(target <= 2: {'met' if ok else 'NOT met'})")
    print(f"{res['runtime_s']:.0f} s")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

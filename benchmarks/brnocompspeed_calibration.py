"""Calibration on real frames: BrnoCompSpeed calibrated from what a person could click, scored
by the calibration-only speed error against the LiDAR speeds.

For every video folder under ``--data`` (default ``../shared/data/brnocompspeed``) holding a
``screen.png`` and a ``gt_data.pkl`` (research only, read in place, never copied):

1. the constraints a person could click on ``screen.png``, taken from ``gt_data.pkl`` and
   nothing else of it: each of the ``laneDivLines`` (image lines ``a x + b y + c = 0``) clipped
   to the road area (``video_mask.png``, else the whole frame; the longest run of the line
   inside it) is an ``along`` segment (click sigma ``--sigma-px`` per endpoint); each
   ``distanceMeasurement`` ``{p1, p2, distance, toVP1}`` is a ``length`` of ``distance`` m
   (sigma ``--sigma-m``; its endpoints are clicks too) with direction ``along`` (toVP1) or
   ``across``;
2. :func:`lib.calibration.lines.fit_lines` (principal point at the image centre) ->
   ``OUT/<video>/calibration.json`` (``H_image_to_world``, parameters, sigmas, residuals);
3. the calibration-only speed error (:func:`speed_errors`): for every valid car (``valid``
   true, lane not in ``invalidLanes``, crossing the first and the last measurement line) the
   road-plane distance between the first and the last measurement line along its lane -- from
   the midpoint of the lane's two divider intersections with the first line to that with the
   last line -- divided by the car's crossing-time difference, minus the LiDAR ``speed``::

       v = 3.6 |W(m_last) - W(m_first)| / |t_last - t_first|   (km/h; W: pixels -> m)   (1)

   the same with the data set's optimal calibration (``system_dubska_optimal_calib.json``
   through :class:`lib.calibration.VanishingPointCalibration`) where that file exists: the
   ``reference``;
4. leave-one-out: each known length predicted by a calibration fitted without its row, the
   relative error ``(L_pred - L) / L`` per segment, its median absolute value per video and
   pooled.

JSON (``--json F``)::

    {"settings": {...}, "videos": {NAME: {n, mean_abs_kmh, median_abs_kmh, p95_abs_kmh,
      bias_kmh, params, param_sigma, variance_factor, chi2, dof, warnings,
      dropped_constraints, loo: {segments: [...], median_abs_rel}} or {..., error}},
     "pooled": {...}, "per_video_mean_abs_kmh": x, "reference": {NAME: {...}},
     "reference_pooled": {...},
     "loo_pooled": {median_abs_rel, n}}

Usage::

    .venv/bin/python benchmarks/brnocompspeed_calibration.py --out /tmp/brno_cal --json /tmp/brno_cal.json
"""
from __future__ import annotations

import argparse
import json
import pickle
import sys
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

SIGMA_PX = 1.0     # click sigma per endpoint (px)
SIGMA_M = 0.05     # sigma of a stated length (m): standard markings and lane widths


def read_gt(folder: Path) -> dict:
    """``gt_data.pkl`` (Python-2 pickle) with the keys this benchmark needs checked."""
    with open(folder / "gt_data.pkl", "rb") as f:
        gt = pickle.load(f, encoding="latin1")
    for k in ("measurementLines", "laneDivLines", "distanceMeasurement", "cars"):
        if k not in gt:
            raise SystemExit(f"{folder / 'gt_data.pkl'}: missing key {k!r}")
    return gt


def image_and_mask(folder: Path) -> tuple[tuple[int, int], np.ndarray]:
    """Frame size ``(w, h)`` of ``screen.png`` and the road mask (bool, ``video_mask.png``
    where present, else all True)."""
    import cv2

    img = cv2.imread(str(folder / "screen.png"), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise SystemExit(f"{folder / 'screen.png'}: not a readable image")
    h, w = img.shape
    mask = np.ones((h, w), bool)
    mp = folder / "video_mask.png"
    if mp.is_file():
        m = cv2.imread(str(mp), cv2.IMREAD_GRAYSCALE)
        if m is not None and m.shape == (h, w):
            mask = m > 127
    return (w, h), mask


def clip_line(line, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Endpoints (px) of the longest run of the image line ``a x + b y + c = 0`` inside
    ``mask`` (sampled every pixel along its longer image axis), or None."""
    a, b, c = (float(x) for x in line)
    h, w = mask.shape
    if abs(b) >= abs(a):            # sample x
        xs = np.arange(0, w, dtype=float)
        ys = -(a * xs + c) / b
    else:
        ys = np.arange(0, h, dtype=float)
        xs = -(b * ys + c) / a
    ok = (xs >= 0) & (xs <= w - 1) & (ys >= 0) & (ys <= h - 1)
    ins = np.zeros(len(xs), bool)
    ins[ok] = mask[np.round(ys[ok]).astype(int), np.round(xs[ok]).astype(int)]
    if ins.sum() < 2:
        return None
    # longest run of consecutive True
    d = np.diff(np.r_[0, ins.astype(int), 0])
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1
    k = int(np.argmax(ends - starts))
    i, j = starts[k], ends[k]
    if j - i < 2:
        return None
    return np.array([xs[i], ys[i]]), np.array([xs[j], ys[j]])


def segments_from_gt(gt: dict, mask: np.ndarray, sigma_px: float = SIGMA_PX,
                     sigma_m: float = SIGMA_M) -> pd.DataFrame:
    """The clickable constraints of one video as a segments table (module docstring, 1).
    A divider line that misses the road area and a measured segment with an endpoint outside
    the frame (nobody could click it) are left out; ``df.attrs["dropped"]`` names them."""
    h, w = mask.shape
    rows, dropped = [], []
    for i, l in enumerate(gt["laneDivLines"]):
        seg = clip_line(np.asarray(l, float), mask)
        if seg is None:
            dropped.append(f"lane{i}: does not cross the road area")
            continue
        (u1, v1), (u2, v2) = seg
        rows.append({"id": f"lane{i}", "kind": "along", "u1": u1, "v1": v1, "u2": u2, "v2": v2,
                     "sigma_px": sigma_px})
    for i, d in enumerate(gt["distanceMeasurement"]):
        p1 = np.asarray(d["p1"], float)
        p2 = np.asarray(d["p2"], float)
        p1, p2 = p1[:2] / p1[2], p2[:2] / p2[2]
        if not all(0 <= p[0] <= w and 0 <= p[1] <= h for p in (p1, p2)):
            dropped.append(f"dist{i}: an endpoint is outside the frame")
            continue
        rows.append({"id": f"dist{i}", "kind": "length", "u1": p1[0], "v1": p1[1], "u2": p2[0],
                     "v2": p2[1], "length_m": float(d["distance"]), "sigma_m": sigma_m,
                     "direction": "along" if d["toVP1"] else "across", "sigma_px": sigma_px})
    df = pd.DataFrame(rows)
    df.attrs["dropped"] = dropped
    return df


def _meet(l1, l2) -> np.ndarray:
    p = np.cross(np.asarray(l1, float), np.asarray(l2, float))
    return p[:2] / p[2]


def lane_gate_points(gt: dict, lane: int) -> tuple[np.ndarray, np.ndarray]:
    """Image points (px) of lane ``lane`` on the first and the last measurement line: the
    midpoints of the lane's two divider intersections with each line."""
    ml, L = gt["measurementLines"], gt["laneDivLines"]
    pts = [0.5 * (_meet(m, L[lane]) + _meet(m, L[lane + 1])) for m in (ml[0], ml[-1])]
    return pts[0], pts[1]


def speed_errors(gt: dict, image_to_world) -> pd.DataFrame:
    """Per valid car: lane, LiDAR speed, calibration speed (eq. 1), error (km/h).

    Parameters
    ----------
    gt : dict
        ``measurementLines, laneDivLines, cars`` (+ ``invalidLanes``) of ``gt_data.pkl``.
    image_to_world : callable
        Pixels (N, 2) -> road-plane metres (N, 2).
    """
    n_last = len(gt["measurementLines"]) - 1
    invalid = set(gt.get("invalidLanes") or ())
    dist = {}
    rows = []
    for car in gt["cars"]:
        if not car.get("valid") or not car.get("laneIndex"):
            continue
        lane = int(next(iter(car["laneIndex"])))
        if lane in invalid or lane + 1 >= len(gt["laneDivLines"]) or lane < 0:
            continue
        tg = {int(i["measurementLineId"]): float(i["videoTime"]) for i in car["intersections"]}
        if 0 not in tg or n_last not in tg or tg[n_last] == tg[0]:
            continue
        if lane not in dist:
            a, b = lane_gate_points(gt, lane)
            w = image_to_world(np.vstack([a, b]))
            dist[lane] = float(np.linalg.norm(w[1] - w[0]))
        v = 3.6 * dist[lane] / abs(tg[n_last] - tg[0])
        rows.append({"car": car.get("carId"), "lane": lane, "gt_kmh": float(car["speed"]),
                     "speed_kmh": v, "err_kmh": v - float(car["speed"]),
                     "zone_m": dist[lane]})
    return pd.DataFrame(rows, columns=["car", "lane", "gt_kmh", "speed_kmh", "err_kmh", "zone_m"])


def summary(err) -> dict:
    """``n, mean_abs_kmh, median_abs_kmh, p95_abs_kmh, bias_kmh`` of errors (km/h)."""
    e = np.asarray(err, float)
    e = e[np.isfinite(e)]
    if not len(e):
        return {"n": 0, "mean_abs_kmh": None, "median_abs_kmh": None, "p95_abs_kmh": None,
                "bias_kmh": None}
    a = np.abs(e)
    return {"n": int(len(e)), "mean_abs_kmh": float(a.mean()), "median_abs_kmh": float(np.median(a)),
            "p95_abs_kmh": float(np.percentile(a, 95)), "bias_kmh": float(e.mean())}


def leave_one_out(seg: pd.DataFrame, image_size, **kw) -> list[dict]:
    """Each ``length`` row predicted by a fit without that row: ``{id, length_m, pred_m,
    rel_err}`` (``error`` when the reduced fit fails)."""
    from lib.calibration import CalibrationError
    from lib.calibration.lines import fit_lines

    out = []
    for i, r in seg[seg.kind == "length"].iterrows():
        rest = seg.drop(index=i)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                cal = fit_lines(rest, image_size, **kw)
        except CalibrationError as exc:
            out.append({"id": r["id"], "length_m": float(r.length_m), "pred_m": None,
                        "rel_err": None, "error": str(exc)})
            continue
        pred = float(cal.distance([r.u1, r.v1], [r.u2, r.v2])[0][0])
        out.append({"id": r["id"], "length_m": float(r.length_m), "pred_m": pred,
                    "rel_err": (pred - float(r.length_m)) / float(r.length_m)})
    return out


def calibrate_video(folder: Path, out_dir: Path | None, sigma_px: float, sigma_m: float,
                    loo: bool = True) -> dict:
    """Fit, score, leave-one-out and (with ``out_dir``) write ``calibration.json`` of one video."""
    from lib.calibration.lines import fit_lines
    from lib.provenance import write_json

    gt = read_gt(folder)
    size, mask = image_and_mask(folder)
    seg = segments_from_gt(gt, mask, sigma_px, sigma_m)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cal = fit_lines(seg, size, sigma_px=sigma_px, source=f"{folder.name}")
    warns = [str(w.message) for w in caught]
    errs = speed_errors(gt, cal.image_to_world)
    res = {**summary(errs.err_kmh), "params": cal.params,
           "param_sigma": cal.to_dict()["param_sigma"],
           "variance_factor": cal.variance_factor, "chi2": cal.chi2, "dof": cal.dof,
           "n_segments": {k: int(v) for k, v in seg.kind.value_counts().items()},
           "warnings": warns, "dropped_constraints": seg.attrs.get("dropped", [])}
    if loo:
        L = leave_one_out(seg, size, sigma_px=sigma_px)
        rel = [abs(x["rel_err"]) for x in L if x["rel_err"] is not None]
        res["loo"] = {"segments": L, "median_abs_rel": float(np.median(rel)) if rel else None}
    if out_dir is not None:
        d = cal.to_dict()
        d.update({"video": folder.name, "speed_score": summary(errs.err_kmh),
                  "settings": {"sigma_px": sigma_px, "sigma_m": sigma_m}})
        write_json(Path(out_dir) / folder.name / "calibration.json", d)
    res["_errors"] = errs
    return res


def reference_video(folder: Path) -> pd.DataFrame | None:
    """Speed errors with the data set's optimal calibration, or None without the file."""
    from lib.calibration import VanishingPointCalibration

    p = folder / "system_dubska_optimal_calib.json"
    if not p.is_file():
        return None
    c = json.loads(p.read_text())["camera_calibration"]
    size, _ = image_and_mask(folder)
    cal = VanishingPointCalibration(c["vp1"], c["vp2"], c["pp"], c["scale"], size)
    return speed_errors(read_gt(folder), cal.image_to_world)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "brnocompspeed")
    ap.add_argument("--out", type=Path, default=None, help="folder for <video>/calibration.json")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--sigma-px", type=float, default=SIGMA_PX)
    ap.add_argument("--sigma-m", type=float, default=SIGMA_M)
    ap.add_argument("--no-loo", action="store_true")
    a = ap.parse_args(argv)
    if not a.data.is_dir():
        print(f"skipped: {a.data} not present (see shared/data/README.md)")
        return 0
    folders = sorted(f for f in a.data.iterdir()
                     if (f / "screen.png").is_file() and (f / "gt_data.pkl").is_file())
    out = {"settings": {"sigma_px": a.sigma_px, "sigma_m": a.sigma_m}, "videos": {},
           "reference": {}}
    ours, ref, loo = [], [], []
    print(f"{'video':18s} {'n':>4s} {'mean':>6s} {'median':>6s} {'p95':>6s} {'bias':>6s} "
          f"{'f px':>7s} {'h m':>6s} {'s0^2':>6s} {'LOO':>6s} | ref mean / bias")
    from lib.calibration import CalibrationError

    for f in folders:
        rr = reference_video(f)
        rs = None
        if rr is not None:
            rs = summary(rr.err_kmh)
            out["reference"][f.name] = rs
            ref.append(rr.err_kmh.to_numpy())
        try:
            r = calibrate_video(f, a.out, a.sigma_px, a.sigma_m, loo=not a.no_loo)
        except CalibrationError as exc:      # the clickable constraints do not suffice
            out["videos"][f.name] = {**summary([]), "error": str(exc)}
            print(f"{f.name:18s} calibration failed: {exc}")
            continue
        e = r.pop("_errors")
        ours.append(e.err_kmh.to_numpy())
        out["videos"][f.name] = r
        if "loo" in r:
            loo += [abs(x["rel_err"]) for x in r["loo"]["segments"] if x["rel_err"] is not None]
        m = r["loo"]["median_abs_rel"] if "loo" in r and r["loo"]["median_abs_rel"] is not None else np.nan
        print(f"{f.name:18s} {r['n']:4d} {r['mean_abs_kmh']:6.2f} {r['median_abs_kmh']:6.2f} "
              f"{r['p95_abs_kmh']:6.2f} {r['bias_kmh']:+6.2f} {r['params']['focal_px']:7.0f} "
              f"{r['params']['height_m']:6.2f} {r['variance_factor']:6.2f} {100 * m:5.2f}% | "
              + (f"{rs['mean_abs_kmh']:.2f} / {rs['bias_kmh']:+.2f}" if rs else "-")
              + (f"  [{len(r['warnings'])} warning(s)]" if r["warnings"] else ""))
    if ours:
        out["pooled"] = summary(np.concatenate(ours))
        p = out["pooled"]
        print(f"{'pooled':18s} {p['n']:4d} {p['mean_abs_kmh']:6.2f} {p['median_abs_kmh']:6.2f} "
              f"{p['p95_abs_kmh']:6.2f} {p['bias_kmh']:+6.2f}")
    done = [v["mean_abs_kmh"] for v in out["videos"].values() if v.get("mean_abs_kmh") is not None]
    if done:                 # every video weighs the same (the pooled figure counts cars)
        out["per_video_mean_abs_kmh"] = float(np.mean(done))
    if ref:
        out["reference_pooled"] = summary(np.concatenate(ref))
    if loo:
        out["loo_pooled"] = {"median_abs_rel": float(np.median(loo)), "n": len(loo)}
        print(f"leave-one-out length error: median {100 * np.median(loo):.2f} % over {len(loo)}")
    for name, r in out["videos"].items():
        for w in r["warnings"]:
            print(f"warning {name}: {w}")
    if a.json:
        from lib.provenance import write_json

        print(f"written {write_json(a.json, out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

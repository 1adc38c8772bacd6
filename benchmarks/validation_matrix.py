"""The reference study's simulation table on the 12 scenes.

For every validation-matrix scene (``params/sim-<profile>-<yaw>.yaml``) this script

1. renders the scene with ``lib.simulate`` into a temporary data root (``$WORKBENCH_DATA``),
2. calibrates the camera from the scene's noisy clicked points (``lib.calibration``),
3. obtains tracks either from the real detection + tracking stages (``--boxes detect``:
   ``lib.detection`` + ``lib.tracking`` with the params file's backends, mog2 + deepsort by
   default) or from the simulator's truth boxes with Gaussian pixel noise on every edge as
   "perfect detections" (``--boxes truth``; isolates the trajectory stage),
4. builds kinematics for each reference point (``center``, ``bottom_center``, ``footprint``)
   with the params' trajectory section, and evaluates them against truth
   (``lib.validation``: from 1 s after first detection and after each profile change),

then prints our table beside the study's, the reference-point comparison (distance and
position RMSE), and per braking vehicle the mean deceleration (estimated vs true) and the
onset lag. Results are also written as JSON (``--out``).

Usage::

    .venv/bin/python benchmarks/validation_matrix.py --boxes truth
    .venv/bin/python benchmarks/validation_matrix.py --boxes detect --jobs 2
    .venv/bin/python benchmarks/validation_matrix.py --boxes truth --scenes params/sim-brake4-30.yaml
    .venv/bin/python benchmarks/validation_matrix.py --boxes truth --set calibration.source=lines
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import tempfile
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def run_scene(params_file: str, boxes: str, noise_px: float, data_root: str, seed: int,
              reuse: bool = False, sets: tuple = (),
              ref_points=("center", "bottom_center", "footprint")) -> dict:
    os.environ["WORKBENCH_DATA"] = data_root
    from lib import calibration, paths, params as params_mod, trajectory, validation
    from lib.simulate import simulate

    t0 = time.perf_counter()
    P = params_mod.load(params_file)
    if sets:
        P = params_mod.validate(params_mod.apply_overrides(P, list(sets)),
                                f"{params_file} with --set")
    name = P["crossing"]
    clip = P["clips"][0]
    timing = {}
    if not paths.raw_dir(name).exists():
        simulate(params_file, out=paths.raw_dir(name), write_params=False)
    timing["simulate_s"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    cal = calibration.calibrate(name, P)
    truth = validation.read_truth(paths.truth_file(name, clip))
    if boxes == "truth":
        tracks = validation.truth_as_tracks(truth, noise_px, np.random.default_rng(seed), 0.5)
    else:
        from lib import detection, tracking

        if not (reuse and paths.tracks_file(name, clip).is_file()):
            detection.run_clip(name, clip, P["detection"])
            tracking.run_clip(name, clip, P["tracking"])
        tracks = pd.read_parquet(paths.tracks_file(name, clip))
    timing["calib_detect_track_s"] = time.perf_counter() - t1
    case = validation.study_case(P)
    out = {"scene": name, "params_file": params_file, "boxes": boxes, "case": case,
           "calibration_rms_m": cal.rms_m, "n_tracks": int(tracks["track_id"].nunique()),
           "trajectory": {k: v for k, v in trajectory.section(P).items()}, "ref": {}}
    for ref in ref_points:
        t2 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            kin = trajectory.build_kinematics(tracks, cal, {**P["trajectory"], "ref_point": ref})
        ev = validation.evaluate(kin, truth, tracks, P)
        ev["row"] = validation.table_row(ev["metrics"], case)
        ev["time_s"] = time.perf_counter() - t2
        out["ref"][ref] = ev
        if ref == P["trajectory"]["ref_point"]:
            out["events"] = scene_events(name, P, kin, truth)
    out["timing"] = timing
    return out


def scene_events(name: str, P: dict, kin: pd.DataFrame, truth: pd.DataFrame) -> dict:
    """The events stage on the scene's kinematics (the params' reference point), matched to
    the simulator's exact stops: per stop the deceleration error and whether the 95 %
    intervals of ``mean_decel_ms2`` and ``v0_ms`` hold the truth."""
    import yaml

    from lib import events, paths, validation

    from lib import stages, timing as frame_timing

    clip = P["clips"][0]
    region, _ = events.resolve_region(P["events"], paths.calibration_file(name))
    noise = events.noise_model(paths.calibration_file(name), P)
    ins, outs = stages.files("15-frame-timing", name, clip, P)
    frame_timing.run_stage(ins, outs, P["timing"], name, clip)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ev, rj = events.detect_events(kin, P["events"], region, clip=clip, noise=noise,
                                      timing=frame_timing.frame_sigma(outs["timing"]))
    scene = yaml.safe_load(paths.scene_file(name).read_text())
    m = validation.match_stops(ev, validation.scene_stops(scene, truth))
    return {"summary": validation.stop_summary(m), "intervals": validation.interval_coverage(m),
            "stops": json.loads(m.to_json(orient="records")),
            "rejected": rj["reason"].value_counts().to_dict() if len(rj) else {}}


def fmt(x, nd=2):
    return "  -  " if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{nd}f}"


def report(results: list[dict], main_ref: str = "footprint") -> str:
    lines = []
    mode = results[0]["boxes"] if results else "?"
    lines.append(f"Validation matrix -- tracks from: {'TRUTH BOXES + noise (perfect detections)' if mode == 'truth' else 'REAL DETECTION + TRACKING'}; reference point {main_ref}")
    lines.append(f"{'scene':18s} {'yaw':>3s} {'profile':>11s} | {'s RMSE (NRMSE)':>16s} {'study':>12s} | "
                 f"{'v RMSE (NRMSE)':>16s} {'study':>12s} | {'a RMSE (NRMSE)':>16s} {'study':>12s} | all<study")
    for r in sorted(results, key=lambda r: (r["case"] or (0, ""))[::-1]):
        row = r["ref"][main_ref]["row"]
        cells = []
        allb = True
        for q in "sva":
            ours = f"{fmt(row[f'{q}_rmse'])} ({fmt(row[f'{q}_nrmse'], 3)})"
            st = row.get(f"{q}_rmse_study")
            sn = row.get(f"{q}_nrmse_study")
            stud = f"{fmt(st)} ({fmt(sn)})" if st is not None else "-"
            allb &= bool(row.get(f"{q}_better", False))
            cells.append(f"{ours:>16s} {stud:>12s}")
        yaw = row.get("yaw_deg", "?")
        prof = row.get("profile", "?")
        lines.append(f"{r['scene']:18s} {yaw!s:>3s} {prof:>11s} | " + " | ".join(cells) + f" | {allb}")
    lines.append("")
    lines.append("Reference point: distance RMSE s [m] / position RMSE [m] (vs truth footprint centre)")
    refs = list(results[0]["ref"]) if results else []
    lines.append(f"{'scene':18s} " + " ".join(f"{ref:>22s}" for ref in refs))
    for r in sorted(results, key=lambda r: (r["case"] or (0, ""))[::-1]):
        cells = []
        for ref in refs:
            m = r["ref"][ref]["metrics"]
            cells.append(f"{fmt(m['s']['rmse'], 3):>10s} / {fmt(m['pos']['rmse'], 3):>9s}")
        lines.append(f"{r['scene']:18s} " + " ".join(f"{c:>22s}" for c in cells))
    lines.append("")
    lines.append("Braking vehicles (reference point %s): mean decel over the true braking phase, est vs true; onset lag" % main_ref)
    lines.append(f"{'scene':18s} {'veh':>5s} {'true':>6s} {'est':>6s} {'err':>6s} | {'est(eval)':>9s} {'err(eval)':>9s} | {'lag xcorr':>9s} {'lag 50%':>8s} covered")
    for r in sorted(results, key=lambda r: (r["case"] or (0, ""))[::-1]):
        for b in r["ref"][main_ref]["braking"]:
            lines.append(f"{r['scene']:18s} {b['vehicle_id']!s:>5s} {fmt(b['mean_decel_true_ms2']):>6s} "
                         f"{fmt(b['mean_decel_est_ms2']):>6s} {fmt(b['mean_decel_err_ms2'], 3):>6s} | "
                         f"{fmt(b['mean_decel_est_eval_ms2']):>9s} {fmt(b['mean_decel_err_eval_ms2'], 3):>9s} | "
                         f"{fmt(b['onset_lag_xcorr_s'], 3):>9s} {fmt(b['onset_lag_half_s'], 3):>8s} {b['phase_covered']}")
    from lib import validation

    stops = [x for r in results for x in (r.get("events") or {}).get("stops", [])]
    for q, c in (validation.interval_coverage(pd.DataFrame(stops)).items() if stops else ()):
        share = f" ({100 * c['share']:.0f} %)" if c["n"] else ""
        lines.append(f"events: 95 % intervals of {q} hold the truth for {c['covered']} of "
                     f"{c['n']} found stops{share}, median half-width "
                     f"{c['median_half_width']:.3f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--boxes", choices=["truth", "detect"], default="truth")
    ap.add_argument("--scenes", nargs="*", default=None,
                    help="params files (default params/sim-{const50,brake4,brake7649}-{0,30,60,90}.yaml)")
    ap.add_argument("--noise-px", type=float, default=1.0, help="truth-box edge noise (px), --boxes truth")
    ap.add_argument("--data-root", default=None, help="data root to render into (default: a temp dir; "
                    "reused when given, so scenes render once)")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--set", dest="sets", action="append", default=[],
                    help="override a param, e.g. calibration.source=lines (repeatable; YAML "
                         "value)")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--out", default=None, help="JSON results file")
    ap.add_argument("--reuse", action="store_true",
                    help="--boxes detect: reuse tracks already in the data root (re-score only)")
    a = ap.parse_args(argv)
    scenes = a.scenes or sorted(glob.glob(str(ROOT / "params" / "sim-*-*.yaml")))
    scenes = [s for s in scenes if Path(s).stem.split("-")[1] in ("const50", "brake4", "brake7649")] \
        if not a.scenes else scenes
    if not scenes:
        print("no validation-matrix params files found (params/sim-<profile>-<yaw>.yaml)")
        return 1
    root = a.data_root or tempfile.mkdtemp(prefix="vm-data-")
    t0 = time.perf_counter()
    out = a.out or str(ROOT / "data" / "processed" / f"validation_matrix.{a.boxes}.json")
    from lib.provenance import write_json

    res = []
    args = [scenes, [a.boxes] * len(scenes), [a.noise_px] * len(scenes), [root] * len(scenes),
            [a.seed] * len(scenes), [a.reuse] * len(scenes), [tuple(a.sets)] * len(scenes)]
    ex = ProcessPoolExecutor(a.jobs) if a.jobs > 1 else None
    it = ex.map(run_scene, *args) if ex else map(run_scene, *args)
    for r in it:                      # results are written after every scene (partial runs)
        res.append(r)
        write_json(out, res)
        m = r["ref"]["footprint"]["metrics"]
        print(f"[{time.perf_counter() - t0:6.0f} s] {r['scene']}: s {m['s']['rmse']:.3f} "
              f"v {m['v']['rmse']:.3f} a {m['a']['rmse']:.3f}", flush=True)
    if ex:
        ex.shutdown()
    print(report(res))
    print(f"\n{len(res)} scenes in {time.perf_counter() - t0:.0f} s (data root {root})")
    print(f"results: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

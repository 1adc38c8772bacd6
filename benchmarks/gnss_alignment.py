"""Synthetic GNSS clock offset, association and video-vs-GNSS
agreement on a simulated scene with a GNSS-equipped car.

For the scene (``params/sim-gnss-60.yaml`` when present, else the built-in spec below: a GNSS car
braking at 4 m/s^2 among 9+ vehicles, camera yaw 30 deg, GNSS clock offset 2.37 s,
20 Hz RTK-like noise 0.015 m) this script

1. renders it with ``lib.simulate`` into a temporary data root (``$WORKBENCH_DATA``),
2. calibrates the camera from the scene's noisy clicked points (``lib.calibration``),
3. obtains the video tracks from one of
   ``--tracks detect``      the real detection + tracking + trajectory stages
                            (``lib.detection``, ``lib.tracking``, ``lib.trajectory``),
   ``--tracks truth-boxes`` the simulator's truth boxes + N(0, noise_px) per edge, one track
                            per vehicle, through the real trajectory stage (isolates stage 40),
   ``--tracks truth``       the simulator's truth kinematics (x, y, s, v, a of the footprint
                            centre) used directly as the "video" track: measures the GNSS stage
                            alone (no video error at all),
4. runs stage 50 (``lib.gnss.run_alignment``: read NMEA, local frame from calibration.json,
   lever arm, smoothing, association, clock offset, comparison) with the clock's prior at 0 s
   and a +-5 s search,

and prints the recovered offset (target 2.37 s within 0.02 s), the associated track (must be
the GNSS car), the position and speed RMSE (targets <= 0.15 m and <= 0.15 m/s at yaw >= 30).

Usage::

    .venv/bin/python benchmarks/gnss_alignment.py --tracks truth
    .venv/bin/python benchmarks/gnss_alignment.py --tracks truth-boxes
    .venv/bin/python benchmarks/gnss_alignment.py --tracks detect
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

OFFSET_S = 2.37

BUILTIN = {
    "crossing": "bench-gnss-30",
    "clips": ["cam1"],
    "description": "GNSS benchmark: GNSS car among 9 vehicles, yaw 30, clock offset 2.37 s",
    "scene": {
        "name": "bench-gnss-30", "seed": 11, "duration_s": 16, "fps": 25,
        "resolution": [1280, 720],
        "camera": {"height_m": 12, "distance_m": 30, "yaw_deg": 30, "focal_px": 1000},
        "noise": {"gnss_sigma_m": 0.015, "gnss_clock_offset_s": OFFSET_S},
        "vehicles": [
            {"id": "gnss", "lane": 0, "enter_s": -2.0, "s0_m": 50, "v0_kmh": 50, "profile": "brake",
             "brake_at_s": 5.0, "decel_ms2": 4.0, "gnss": True, "antenna_m": [-0.4, 0.0]},
            {"lane": 1, "enter_s": -1.0, "s0_m": 55, "v0_kmh": 45, "profile": "constant"},
            {"lane": 1, "enter_s": 3.0, "s0_m": 40, "v0_kmh": 55, "profile": "constant"},
            {"lane": 0, "enter_s": 9.0, "s0_m": 40, "v0_kmh": 30, "profile": "constant"},
            {"lane": 2, "enter_s": -1.0, "s0_m": 50, "v0_kmh": 50, "profile": "constant"},
            {"lane": 2, "enter_s": 4.0, "s0_m": 45, "v0_kmh": 40, "profile": "constant", "cls": "van"},
            {"lane": 3, "enter_s": 0.0, "s0_m": 60, "v0_kmh": 35, "profile": "constant"},
            {"lane": 3, "enter_s": 6.0, "s0_m": 45, "v0_kmh": 50, "profile": "brake",
             "brake_at_s": 9.0, "decel_ms2": 3.0},
            {"lane": 1, "enter_s": 8.0, "s0_m": 40, "v0_kmh": 50, "profile": "constant"},
        ],
    },
}


def truth_kinematics(truth: pd.DataFrame) -> pd.DataFrame:
    """Truth footprint-centre kinematics as a kinematics table (one track per vehicle)."""
    ids = {v: i + 1 for i, v in enumerate(sorted(truth["vehicle_id"].unique()))}
    t = truth.copy()
    return pd.DataFrame({"track_id": t["vehicle_id"].map(ids).to_numpy(np.int64),
                         "t": t["t"].to_numpy(float), "frame": t["frame"].to_numpy(np.int64),
                         "segment": 0, "x_raw": t["x"], "y_raw": t["y"], "x": t["x"], "y": t["y"],
                         "s": t["s"], "v": t["v"], "a": t["a"], "heading": t["heading"],
                         "matched": True, "smoother": "truth", "smoother_params": "{}",
                         "ref_point": "footprint"})


def geodetic_origin(spec: dict) -> dict:
    """The scene's geodetic origin (spec value or the simulator's default)."""
    from lib.simulate.spec import SCENE_SCHEMA
    o = dict(spec.get("geodetic_origin") or {})
    props = SCENE_SCHEMA["properties"]["geodetic_origin"].get("properties", {})
    return {k: float(o.get(k, props.get(k, {}).get("default", 0.0))) for k in ("lat", "lon", "h")}


def with_user_knowledge(P: dict, spec: dict, params_file: str) -> dict:
    """What a user of a real crossing knows and puts in the params: the camera's nominal start
    time (``gnss.video_start_utc``), the antenna position on the car (``gnss.lever_arm``) and
    the geodetic origin of the surveyed local frame (``calibration.origin``). Values already in
    the params file win."""
    from lib import params as params_mod
    gveh = [v for v in spec.get("vehicles", []) if v.get("gnss")]
    ant = (gveh[0].get("antenna_m") if gveh else None) or [-0.4, 0.0]
    g = dict(P["gnss"])
    if not g.get("video_start_utc"):
        g["video_start_utc"] = spec.get("start_utc", "2026-05-12T08:00:00Z")
    if not any((g.get("lever_arm") or {}).values()):
        g["lever_arm"] = {"along_m": float(ant[0]), "across_m": float(ant[1])}
    c = dict(P["calibration"])
    if not c.get("origin") or c["origin"].get("lat") is None:
        c["origin"] = geodetic_origin(spec)
    return params_mod.validate({**P, "gnss": g, "calibration": c}, source=params_file)


def run(params_file: str, tracks_from: str, noise_px: float, data_root: str, seed: int,
        reuse_tracks: bool = False) -> dict:
    os.environ["WORKBENCH_DATA"] = data_root
    from lib import calibration, gnss, paths, params as params_mod, provenance, trajectory
    from lib import validation as V
    from lib.simulate import simulate

    t0 = time.perf_counter()
    P = params_mod.load(params_file)
    name, clip = P["crossing"], P["clips"][0]
    spec = P["scene"] or {}
    P = with_user_knowledge(P, spec, params_file)
    if not paths.raw_dir(name).exists():
        simulate(params_file, out=paths.raw_dir(name), write_params=False)
    timing = {"simulate_s": time.perf_counter() - t0}
    t1 = time.perf_counter()
    cal = calibration.calibrate(name, P)
    truth = pd.read_csv(paths.truth_file(name, clip))
    if tracks_from == "truth":
        kin = truth_kinematics(truth)
    else:
        if tracks_from == "truth-boxes":
            tracks = V.truth_as_tracks(truth, noise_px, np.random.default_rng(seed))
        else:
            from lib import detection, tracking
            if not (reuse_tracks and paths.tracks_file(name, clip).is_file()):
                detection.run_clip(name, clip, P["detection"])
                tracking.run_clip(name, clip, P["tracking"])
            tracks = pd.read_parquet(paths.tracks_file(name, clip))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            kin = trajectory.build_kinematics(tracks, cal, P["trajectory"])
    provenance.write_parquet(paths.kinematics_file(name, clip), kin)
    timing["tracks_s"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    doc, drives = gnss.run_alignment(name, P)
    gnss.write_alignment(name, doc, P)
    timing["align_s"] = time.perf_counter() - t2
    true_off = float((spec.get("noise") or {}).get("gnss_clock_offset_s", 0.0))
    out = {"scene": name, "params_file": params_file, "tracks_from": tracks_from,
           "yaw_deg": (spec.get("camera") or {}).get("yaw_deg"),
           "n_vehicles": int(truth["vehicle_id"].nunique()), "n_tracks": int(kin["track_id"].nunique()),
           "calibration_rms_m": cal.rms_m, "true_offset_s": true_off, "drives": []}
    for d in drives:
        r = {"gnss_file": d["gnss_file"], "status": d["status"], "message": d.get("message", "")}
        if d["status"] == "ok":
            tid = d["track_id"]
            tr = kin[kin["track_id"] == tid]
            # which vehicle is that track? nearest truth vehicle over the track's frames
            m = truth.merge(tr[["frame", "x", "y"]], on="frame", suffixes=("", "_k"))
            m["d"] = np.hypot(m["x"] - m["x_k"], m["y"] - m["y_k"])
            veh = m.groupby("vehicle_id")["d"].median().idxmin()
            co, met = d["clock_offset"], d["metrics"]
            tab = pd.DataFrame(d["association"])
            r.update(track_id=tid, vehicle=veh, gnss_vehicle=Path(d["gnss_file"]).stem,
                     right_vehicle=bool(veh == Path(d["gnss_file"]).stem),
                     offset_s=co["offset_s"], offset_err_s=co["offset_s"] - true_off,
                     offset_sigma_s=co["sigma_s"], coarse_method=co["coarse_method"],
                     runner_up_rms_m=float(tab["rms_m"].iloc[1]) if len(tab) > 1 else None,
                     best_rms_m=float(tab["rms_m"].iloc[0]),
                     position_rmse_m=met["position"]["rmse"],
                     distance=met["distance"], speed=met["speed"], acceleration=met["acceleration"])
        out["drives"].append(r)
    out["timing"] = timing
    return out


def report(r: dict) -> str:
    L = [f"scene {r['scene']} (yaw {r['yaw_deg']} deg, {r['n_vehicles']} vehicles, "
         f"{r['n_tracks']} tracks), video tracks from: "
         + {"truth": "SIMULATOR TRUTH KINEMATICS (no video error)",
            "truth-boxes": "TRUTH BOXES + noise -> trajectory stage",
            "detect": "REAL DETECTION + TRACKING + TRAJECTORY"}[r["tracks_from"]]]
    for d in r["drives"]:
        if d["status"] != "ok":
            L.append(f"  {d['gnss_file']}: {d['status']}: {d['message']}")
            continue
        ok_off = abs(d["offset_err_s"]) <= 0.02
        L.append(f"  {d['gnss_file']}: track {d['track_id']} = vehicle {d['vehicle']} "
                 f"({'RIGHT' if d['right_vehicle'] else 'WRONG'}; RMS {d['best_rms_m']:.3f} m vs "
                 f"runner-up {d['runner_up_rms_m'] if d['runner_up_rms_m'] is None else round(d['runner_up_rms_m'], 2)} m)")
        L.append(f"    clock offset {d['offset_s']:.4f} ± {d['offset_sigma_s']:.4f} s (true {r['true_offset_s']}; "
                 f"error {d['offset_err_s'] * 1000:+.1f} ms; {'<= 20 ms OK' if ok_off else '> 20 ms FAIL'}; coarse by {d['coarse_method']})")
        L.append(f"    position RMSE {d['position_rmse_m']:.3f} m ({'OK' if d['position_rmse_m'] <= 0.15 else 'FAIL'} <= 0.15)")
        for q, u, lim in [("distance", "m", None), ("speed", "m/s", 0.15), ("acceleration", "m/s^2", None)]:
            m = d[q]
            tag = "" if lim is None else (" OK" if m["rmse"] <= lim else " FAIL") + f" <= {lim}"
            L.append(f"    {q:12s} RMSE {m['rmse']:.3f} {u} (NRMSE {m['nrmse']:.4f}), bias {m['bias']:+.3f}, "
                     f"lag {m['lag_s']:+.2f} s{tag}")
    L.append(f"  timing: {json.dumps({k: round(v, 1) for k, v in r['timing'].items()})}")
    return "\n".join(L)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tracks", choices=["truth", "truth-boxes", "detect"], default="detect")
    ap.add_argument("--params", default=None,
                    help="scene params file (default params/sim-gnss-60.yaml, else the built-in spec)")
    ap.add_argument("--noise-px", type=float, default=1.0, help="truth-box edge noise (px)")
    ap.add_argument("--data-root", default=None, help="data root (default: a temp dir; reused when given)")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--out", default=None, help="JSON results file")
    ap.add_argument("--reuse-tracks", action="store_true",
                    help="--tracks detect: reuse <clip>.tracks.parquet of the data root when present")
    a = ap.parse_args(argv)
    root = a.data_root or tempfile.mkdtemp(prefix="gnss-bench-")
    Path(root).mkdir(parents=True, exist_ok=True)
    pf = a.params
    if pf is None:
        shipped = ROOT / "params" / "sim-gnss-60.yaml"
        if shipped.is_file():
            pf = str(shipped)
        else:
            pf = str(Path(root) / "bench-gnss-30.yaml")
            Path(pf).write_text(yaml.safe_dump(BUILTIN, sort_keys=False))
    res = run(pf, a.tracks, a.noise_px, root, a.seed, a.reuse_tracks)
    print(report(res))
    out = a.out or str(Path(root) / f"gnss_alignment_bench.{a.tracks}.json")
    from lib.gnss import jsonable
    from lib.provenance import write_json
    write_json(out, jsonable(res))
    print(f"results: {out} (data root {root})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

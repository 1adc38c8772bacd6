"""Frame-timing evidence (lib.timing) against simulator truth, and on the real clips.

(a) Simulated clips (320x180, a few seconds, continuous traffic, several seeds,
``timestamp_jitter_s`` 0 and 2 ms; variant ``base``: 25 fps, CRF 20, ``scene.frame_dup_prob``
and ``frame_drop_prob`` 0.05; ``hard``: 29.97 fps, CRF 28, 0.10 each):
precision and recall of the repeated-image detector and of the dropped-frame detector against
``truth/cam1.timing.csv`` (a drop is a frame with ``missing_before > 0``; its count must match
too), the jitter sd recovered against the sd drawn, and the calibration of the per-frame
timestamp sigma: ``z = (t_written - t_capture) / sigma_t`` should have sd ~ 1.

(b) The three real clips in ``../shared/data/videos`` and both Radeberg clips in
``../shared/data/otvision-radeberg``: declared vs measured rate, drops, repeats, VFR, jitter,
timestamp sigma (skipped with a message when ``../shared`` is absent).

    python benchmarks/frame_timing.py [--seeds 8] [--duration 4] [--json out.json]
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

#: Base scene: a small camera over a two-lane-per-direction road with traffic in view for
#: the whole clip (a repeated image is undetectable, and harmless, while nothing moves).
BASE = {
    "duration_s": 4.0, "fps": 25, "resolution": [320, 180],
    "camera": {"height_m": 15, "distance_m": 25, "yaw_deg": 60, "focal_px": 200},
    "noise": {"sensor_sigma": 2.0},
}


#: The clips the detectors are scored on: ``base`` as the brief asks (25 fps, x264 CRF 20,
#: 5 % repeats and drops), ``hard`` at a fractional rate, heavier compression (CRF 28: more
#: of the noise coded away, so repeats and still frames look alike) and 10 % of each.
VARIANTS = {
    "base": {"fps": 25, "crf": 20, "dup": 0.05, "drop": 0.05},
    "hard": {"fps": 29.97, "crf": 28, "dup": 0.10, "drop": 0.10},
}


def scene(seed: int, duration: float, dup: float, drop: float, jitter: float,
          fps: float = 25, crf: int = 20) -> dict:
    rng = np.random.default_rng([seed, 99])
    vehicles = []
    for i in range(int(np.ceil(duration)) + 3):
        lane = int(rng.integers(0, 4))
        v = float(rng.uniform(25, 50))
        # start near the view so that every vehicle is seen soon after it enters
        s0 = float(rng.uniform(70, 95))
        vehicles.append({"lane": lane, "enter_s": float(i * 0.9 - 1.5), "s0_m": s0,
                         "v0_kmh": v, "cls": "car" if rng.random() < 0.8 else "van"})
    spec = copy.deepcopy(BASE)
    spec.update(name=f"timing-{seed}", seed=seed, duration_s=duration, frame_dup_prob=dup,
                frame_drop_prob=drop, timestamp_jitter_s=jitter, vehicles=vehicles, fps=fps)
    spec["noise"] = dict(spec["noise"], crf=crf)
    return spec


def _ext(f, x) -> float:
    return float(f(x)) if len(x) else float("nan")


def _pr(tp: int, fp: int, fn: int) -> dict:
    return {"tp": tp, "fp": fp, "fn": fn,
            "precision": tp / (tp + fp) if tp + fp else 1.0,
            "recall": tp / (tp + fn) if tp + fn else 1.0}


def simulated(seeds: int, duration: float, jitters=(0.0, 0.002), variant: str = "base") -> dict:
    from lib import simulate, timing

    P = timing.section(None)
    var = VARIANTS[variant]
    dup, drop = var["dup"], var["drop"]
    rows, z_all = [], []
    with tempfile.TemporaryDirectory(prefix="frame-timing-") as tmp:
        for jit in jitters:
            for seed in range(1, seeds + 1):
                spec = scene(seed, duration, dup, drop, jit, var["fps"], var["crf"])
                out = simulate.simulate(spec, Path(tmp) / f"{variant}-{seed}-{jit}",
                                        write_params=False)
                truth = pd.read_csv(out / "truth" / "cam1.timing.csv")
                t0 = time.perf_counter()
                summ, fr = timing.analyse(out / "videos" / "cam1.mp4")
                dt = time.perf_counter() - t0
                td, dd = truth["duplicate"].to_numpy(bool), fr["image_duplicate"].to_numpy()
                tg, dg = truth["missing_before"].to_numpy(), fr["missing_before"].to_numpy()
                err = truth["t_written"].to_numpy() - truth["t_capture"].to_numpy()
                z = err / fr["sigma_t_s"].to_numpy()
                z_all.append(z[1:])
                # eq. 10 as one number: the larger of the two ratios (a repeat needs both
                # below duplicates.ratio)
                b = fr["block_diff"].to_numpy()
                ratio = np.fmax((fr["diff"] / fr["diff_ref"]).to_numpy(),
                                b / timing._local_level(b, P["duplicates"]["half_window"]))
                tested = ~fr["static"].to_numpy()
                tested[0] = False
                rows.append({
                    "seed": seed, "jitter_s": jit, "frames": len(fr), "analyse_s": dt,
                    "dup_true": int(td.sum()), "dup_tp": int((td & dd).sum()),
                    "dup_fp": int((~td & dd).sum()), "dup_fn": int((td & ~dd).sum()),
                    "dup_fn_static": int((td & ~dd & fr["static"].to_numpy()).sum()),
                    "static_frames": int(fr["static"].sum()),
                    "drop_true": int((tg > 0).sum()), "drop_tp": int(((tg > 0) & (dg > 0)).sum()),
                    "drop_fp": int(((tg == 0) & (dg > 0)).sum()),
                    "drop_fn": int(((tg > 0) & (dg == 0)).sum()),
                    "drop_count_exact": int(((tg > 0) & (dg == tg)).sum()),
                    "missing_true": int(tg.sum()), "missing_found": int(dg.sum()),
                    "jitter_true_sd_s": float(np.std(truth["jitter_s"].to_numpy()[1:], ddof=1)),
                    "jitter_est_sd_s": summ.jitter_sd_s, "vfr": summ.vfr,
                    "measured_fps": summ.measured_fps, "z_sd": float(np.std(z[1:])),
                    # margins of eq. 10: d_k / D_k of the true repeats (below ratio) and of the
                    # other tested frames (above it)
                    "dup_ratio_max": _ext(np.max, ratio[td & tested]),
                    "other_ratio_min": _ext(np.min, ratio[~td & tested]),
                })
                print(variant, {k: (round(v, 5) if isinstance(v, float) else v)
                                for k, v in rows[-1].items()}, flush=True)
    df = pd.DataFrame(rows)
    res = {"settings": {"seeds": seeds, "duration_s": duration, "fps": var["fps"],
                        "crf": var["crf"], "resolution": BASE["resolution"],
                        "frame_dup_prob": dup, "frame_drop_prob": drop,
                        "timestamp_jitter_s": list(jitters)},
           "per_clip": rows}
    for jit, g in df.groupby("jitter_s"):
        z = np.concatenate([zz for zz, j in zip(z_all, df["jitter_s"]) if j == jit])
        res[f"jitter_{jit * 1000:g}ms"] = {
            "duplicates": {**_pr(int(g.dup_tp.sum()), int(g.dup_fp.sum()), int(g.dup_fn.sum())),
                           "missed_in_still_stretches": int(g.dup_fn_static.sum())},
            "drops": {**_pr(int(g.drop_tp.sum()), int(g.drop_fp.sum()), int(g.drop_fn.sum())),
                      "count_exact": int(g.drop_count_exact.sum()),
                      "missing_true": int(g.missing_true.sum()),
                      "missing_found": int(g.missing_found.sum())},
            "jitter_true_sd_ms": 1000 * float(g.jitter_true_sd_s.mean()),
            "jitter_est_sd_ms": 1000 * float(g.jitter_est_sd_s.mean()),
            "jitter_est_sd_ms_range": [1000 * float(g.jitter_est_sd_s.min()),
                                       1000 * float(g.jitter_est_sd_s.max())],
            "vfr_flagged": int(g.vfr.sum()), "clips": len(g),
            "dup_ratio_max": float(g.dup_ratio_max.max()),
            "other_ratio_min": float(g.other_ratio_min.min()),
            "ratio_threshold": P["duplicates"]["ratio"],
            "z_sd": float(np.std(z)), "z_within_2": float(np.mean(np.abs(z) <= 2)),
        }
    return res


def real_clips() -> dict:
    from lib import timing

    shared = ROOT.parent / "shared" / "data"
    files = sorted((shared / "videos").glob("*.mp4")) + \
        sorted((shared / "otvision-radeberg").glob("*.mp4"))
    if not files:
        print(f"real clips skipped: {shared} (videos/, otvision-radeberg/) not present")
        return {"skipped": f"{shared} not present"}
    out = {}
    for f in files:
        s, fr = timing.analyse(f)
        d = s.to_dict()
        d["path"] = f.name
        d["image_duplicate_frames"] = fr.loc[fr.image_duplicate, "frame"].tolist()
        d["drop_frames"] = fr.loc[fr.missing_before > 0, "frame"].tolist()
        out[f.name] = d
    cols = ["declared_average_fps", "declared_guessed_fps", "measured_fps", "mean_fps",
            "n_frames", "n_missing", "n_image_duplicates", "n_pts_duplicates", "vfr",
            "timestamp_resolution_s", "jitter_sd_s", "sigma_t_s", "sigma_t_max_s"]
    tab = pd.DataFrame(out).T[cols]
    pd.set_option("display.width", 250)
    print(tab.to_string())
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--duration", type=float, default=4.0, help="simulated clip length, s")
    ap.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    res = {"simulated": {v: simulated(a.seeds, a.duration, variant=v) for v in a.variants}}
    for var, r in res["simulated"].items():
        for k, v in r.items():
            if k.startswith("jitter_"):
                print(var, k, json.dumps(v))
    res["real"] = real_clips()
    res["runtime_s"] = time.perf_counter() - t0
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=1, default=str))
    print(f"done in {res['runtime_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

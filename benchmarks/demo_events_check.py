"""Acceptance check of the braking-events and statistics stages on a synthetic crossing.

Compares ``data/processed/<crossing>/events.csv`` with the simulator's truth
(``data/raw/<crossing>/truth/<clip>.csv`` and the braking-study draws in ``scene.yaml``) and
prints: share of generated stops found, false events, recovered mean / sd of the deceleration
against the generated sample's, and whether the Shapiro-Wilk verdicts agree.

Usage::

    python benchmarks/demo_events_check.py demo [--quantity mean_decel_ms2] [--json out.json]
    python benchmarks/demo_events_check.py demo --truth-boxes

``--truth-boxes`` isolates stages 40/70 from detection and tracking: it builds perfect tracks
from the truth boxes (``truth/<clip>.csv`` rows with visibility >= 0.3), runs the real
trajectory stage (calibration.json + params) and the events detector in memory (nothing is
written), and checks those events instead of ``events.csv``.

Exit status 0 when every criterion above holds, 1 otherwise, 2 when an
input is missing. Evaluation only: the pipeline never reads truth or scene.yaml.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lib import events as E, params as lp, paths, provenance  # noqa: E402
from lib import stats as S  # noqa: E402

FOUND_MIN = 0.90     # share of generated stops found
MEAN_TOL = 0.10      # |recovered mean - generated sample mean|, m/s^2
SD_TOL = 0.08        # |recovered sd - generated sample sd|, m/s^2


def truth_box_events(crossing: str, P: dict) -> pd.DataFrame:
    """Events from perfect tracks made of the truth boxes (see module docstring)."""
    import warnings

    from lib import calibration, trajectory

    cal = calibration.Calibration.load(paths.calibration_file(crossing))
    region, _ = E.resolve_region(P["events"], paths.calibration_file(crossing))
    evs = []
    for clip in P["clips"]:
        tr = pd.read_csv(paths.truth_file(crossing, clip))
        tr = tr[tr["visibility"] >= 0.3]
        ids = {v: i + 1 for i, v in enumerate(sorted(tr["vehicle_id"].unique()))}
        tracks = pd.DataFrame({
            "frame": tr["frame"].astype("int64"), "t": tr["t"].astype(float),
            "track_id": tr["vehicle_id"].map(ids).astype("int64"),
            "class": tr["cls"].replace({"van": "car"}), "score": 1.0,
            "x1": tr["x1"], "y1": tr["y1"], "x2": tr["x2"], "y2": tr["y2"], "matched": True,
        }).sort_values(["frame", "track_id"]).reset_index(drop=True)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            kin = trajectory.build_kinematics(tracks, cal, P)
        evs.append(E.detect_events(kin, P["events"], region, clip=clip)[0])
    return pd.concat(evs, ignore_index=True)


def check(crossing: str, quantity: str = "mean_decel_ms2", truth_boxes: bool = False) -> dict:
    """All figures of the check (see module docstring)."""
    try:
        P = lp.load(paths.params_file(crossing))
        clips = P["clips"]
    except lp.ParamsError:
        P, clips = None, ["cam1"]
    if truth_boxes:
        if P is None:
            raise FileNotFoundError(f"{paths.params_file(crossing)}: params needed for --truth-boxes")
        ev = truth_box_events(crossing, P)
    else:
        ev = E.read_events(paths.processed_file(crossing, "events.csv"))
    scene_f = paths.scene_file(crossing)
    if not scene_f.is_file():
        raise FileNotFoundError(f"{scene_f}: scene.yaml not found (synthetic crossings only)")
    with open(scene_f, encoding="utf-8") as f:
        scene = yaml.safe_load(f)
    gen = E.generated_braking_table(scene)
    draws = gen["decel_ms2"].to_numpy(float) if len(gen) else E.generated_braking_sample(scene)
    out: dict = {"crossing": crossing, "quantity": quantity,
                 "events_from": "truth boxes -> trajectory -> events" if truth_boxes else "events.csv",
                 "n_generated": int(len(draws))}
    pairs, n_true, n_false, missed = [], 0, 0, []
    for clip in clips:
        tf = paths.truth_file(crossing, clip)
        if not tf.is_file():
            continue
        m = E.match_events_to_truth(ev, pd.read_csv(tf), clip=clip)
        n_true += m["n_true"]
        n_false += m["false_events"]
        pairs.append(m["pairs"].assign(clip=clip))
        missed.append(m["missed"].assign(clip=clip))
    pairs_df = pd.concat(pairs, ignore_index=True) if pairs else pd.DataFrame()
    missed_df = pd.concat(missed, ignore_index=True) if missed else pd.DataFrame()
    n_found = len(pairs_df)
    if len(gen) and len(pairs_df):
        study_ids = set(gen["vehicle_id"])
        n_found_study = int(pairs_df["vehicle_id"].isin(study_ids).sum())
    else:
        n_found_study = n_found
    denom = len(draws) if len(draws) else n_true
    x = ev[quantity].to_numpy(float)
    x = x[np.isfinite(x)]
    out.update({
        "n_true_stops_in_truth": n_true, "n_events": int(len(ev)), "n_matched": n_found,
        "n_found_of_generated": n_found_study,
        "found_share": n_found_study / denom if denom else float("nan"),
        "false_events": int(n_false),
        "generated_mean": float(np.mean(draws)) if len(draws) else None,
        "generated_sd": float(np.std(draws, ddof=1)) if len(draws) > 1 else None,
        "recovered_mean": float(np.mean(x)) if len(x) else None,
        "recovered_sd": float(np.std(x, ddof=1)) if len(x) > 1 else None,
    })
    ng = S.normality(draws)
    nr = S.normality(x)
    out["generated_shapiro"] = ng["shapiro"]
    out["recovered_shapiro"] = nr["shapiro"]
    alpha = ng["alpha"]
    vg = ng["shapiro"]["p"] >= alpha if isinstance(ng["shapiro"], dict) else None
    vr = nr["shapiro"]["p"] >= alpha if isinstance(nr["shapiro"], dict) else None
    out["generated_sw_verdict"] = None if vg is None else ("normal" if vg else "not normal")
    out["recovered_sw_verdict"] = None if vr is None else ("normal" if vr else "not normal")
    if len(pairs_df):
        for q in ("mean_decel_ms2", "mfdd_decel_ms2"):
            err = pairs_df[q] - pairs_df["true_decel_ms2"]
            out[f"paired_bias_{q}"] = float(err.mean())
            out[f"paired_rmse_{q}"] = float(np.sqrt(np.mean(err ** 2)))
            out[f"paired_max_abs_{q}"] = float(err.abs().max())
        out["onset_lag_mean_s"] = float(pairs_df["dt_onset_s"].mean())
        out["stop_lag_mean_s"] = float(pairs_df["dt_stop_s"].mean())
    if out["recovered_mean"] is not None and out["generated_mean"] is not None:
        out["mean_diff"] = out["recovered_mean"] - out["generated_mean"]
    if out["recovered_sd"] is not None and out["generated_sd"] is not None:
        out["sd_diff"] = out["recovered_sd"] - out["generated_sd"]
    out["pass"] = {
        "found >= 90 %": bool(out["found_share"] >= FOUND_MIN),
        "no false events": out["false_events"] == 0,
        "mean within 0.10": bool(abs(out.get("mean_diff", np.inf)) <= MEAN_TOL),
        "sd within 0.08": bool(abs(out.get("sd_diff", np.inf)) <= SD_TOL),
        "SW verdict agrees": vg is not None and vg == vr,
    }
    from lib import validation

    cover = {}
    for clip in clips:
        tf = paths.truth_file(crossing, clip)
        if tf.is_file():
            stops = validation.scene_stops(scene, pd.read_csv(tf))
            mc = validation.match_stops(ev[ev["clip"] == clip], stops)
            for q, c in validation.interval_coverage(mc).items():
                d = cover.setdefault(q, {"n": 0, "covered": 0})
                d["n"] += c["n"]
                d["covered"] += c["covered"]
    for q, d in cover.items():
        half = (ev[f"{q}_hi"] - ev[f"{q}_lo"]).to_numpy(float) / 2
        d["share"] = d["covered"] / d["n"] if d["n"] else float("nan")
        d["median_half_width"] = float(np.nanmedian(half)) if len(half) else float("nan")
    out["intervals"] = cover
    cq = S.summarise(ev, P["stats"] if P else None)["quantities"].get(quantity, {})
    cor = cq.get("corrected")
    if isinstance(cor, dict) and out["generated_sd"] is not None:
        out["corrected_sd"] = cor["sd"]
        out["corrected_sd_diff"] = cor["sd"] - out["generated_sd"]
    out["_pairs"] = pairs_df
    out["_missed"] = missed_df
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("crossing")
    ap.add_argument("--quantity", default="mean_decel_ms2",
                    help="events.csv column compared with the draws (default mean_decel_ms2)")
    ap.add_argument("--json", help="also write the figures to this JSON file")
    ap.add_argument("--pairs", action="store_true", help="print the matched pairs")
    ap.add_argument("--truth-boxes", action="store_true",
                    help="events from perfect tracks made of the truth boxes (in memory)")
    a = ap.parse_args(argv)
    try:
        res = check(a.crossing, a.quantity, a.truth_boxes)
    except (FileNotFoundError, E.EventsError) as exc:
        print(exc, file=sys.stderr)
        return 2
    pairs, missed = res.pop("_pairs"), res.pop("_missed")
    for k, v in res.items():
        if k != "pass":
            print(f"{k:28s} {v:.4f}" if isinstance(v, float) else f"{k:28s} {v}")
    if a.pairs and len(pairs):
        print(pairs.round(3).to_string(index=False))
    if len(missed):
        print("missed true stops:\n" + missed.round(2).to_string(index=False))
    for k, ok in res["pass"].items():
        print(f"{'PASS' if ok else 'FAIL'}  {k}")
    if a.json:
        provenance.write_json(a.json, res)
    return 0 if all(res["pass"].values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())

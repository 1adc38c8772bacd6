"""Acceptance: MOG2 + DeepSORT tracking accuracy on the synthetic validation-matrix scenes.

For each scene params file (default: the 12 ``params/sim-<profile>-<yaw>.yaml`` plus
``params/sim-occlusion-60.yaml``) the scene is rendered with ``lib.simulate`` into a temporary
data root (or reused from ``--data``), detected with ``detection`` params (file section or
defaults), tracked, and compared with ``truth/cam1.csv`` with py-motmetrics (IoU 0.5):

* MOTA, IDF1, precision, recall, identity switches (all truth rows),
* identity switches of vehicles while their visibility is >= 50 % (truth rows below 50 %
  visibility are left out of that count),
* for the occlusion scene: whether the occluded car keeps its track id after reappearing,
* the detector's own recall (a detection with IoU >= 0.5) of truth boxes at least
  ``--min-px`` tall and at least 50 % visible (``det_recall``): whether the detector sees the
  rendered vehicles at all (a CNN trained on real images may not).

Cached detections and tracks of another detector or tracker backend are recomputed.

Usage::

    python benchmarks/tracking_accuracy.py [--data DIR] [--scenes sim-brake4-60 ...]
        [--backend mog2|yolox|...] [--tracker deepsort] [--min-px 30]
        [--out benchmarks/out/tracking_accuracy.csv]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

MATRIX = [f"sim-{p}-{y}" for p in ("const50", "brake4", "brake7649") for y in (0, 30, 60, 90)]


def occlusion_id_kept(tracks: pd.DataFrame, truth: pd.DataFrame, vehicle: str, iou: float = 0.3,
                      hidden_below: float = 0.2, window: int = 25) -> dict:
    """Does ``vehicle`` keep its track id across its occlusion?

    The occlusion is the longest run of frames with ``visibility < hidden_below``; the track
    matched (IoU >= ``iou``; partly hidden boxes are smaller than the truth box) most often in
    the last ``window`` frames with visibility >= 50 % before it is compared with the one
    matched most often in the first ``window`` such frames after it.
    """
    from lib.tracking import box_iou

    g = truth[truth.vehicle_id == vehicle].sort_values("frame")
    low = (g.visibility < hidden_below).to_numpy()
    if not low.any():
        return {"occluded_frames": 0, "kept": None}
    # longest run of low visibility
    best, cur, start, best_start = 0, 0, 0, 0
    for i, v in enumerate(low):
        if v:
            if cur == 0:
                start = i
            cur += 1
            if cur > best:
                best, best_start = cur, start
        else:
            cur = 0
    f0 = g.frame.iloc[best_start]
    f1 = g.frame.iloc[best_start + best - 1]
    m = tracks[tracks.matched]

    def ids(rows):
        out = []
        for _, r in rows.iterrows():
            h = m[m.frame == r.frame]
            if len(h):
                j = box_iou(np.array([[r.x1, r.y1, r.x2, r.y2]]),
                            h[["x1", "y1", "x2", "y2"]].to_numpy())[0]
                if j.max() >= iou:
                    out.append(int(h.track_id.iloc[int(j.argmax())]))
        return out

    # the id right before the occlusion vs right after it (first/last `window` visible frames);
    # later switches (e.g. blobs merging with another vehicle) are counted by the MOT metrics
    before = ids(g[(g.frame < f0) & (g.visibility >= 0.5)].tail(window))
    after = ids(g[(g.frame > f1) & (g.visibility >= 0.5)].head(window))
    dom_b = max(set(before), key=before.count) if before else None
    dom_a = max(set(after), key=after.count) if after else None
    t = g.set_index("frame").t
    return {"occluded_frames": int(best), "occluded_s": float(t[f1] - t[f0]),
            "id_before": dom_b, "id_after": dom_a,
            "kept": bool(dom_b is not None and dom_b == dom_a)}


def detection_recall(det: pd.DataFrame, truth: pd.DataFrame, min_px: float = 30.0,
                     min_visibility: float = 0.5, iou: float = 0.5) -> tuple[int, int]:
    """(found, total) truth boxes at least ``min_px`` tall and ``min_visibility`` visible that
    a detection of the same frame overlaps with IoU >= ``iou``."""
    from lib.tracking import box_iou

    gt = truth[(truth.visibility >= min_visibility) & ((truth.y2 - truth.y1) >= min_px)]
    by_frame = dict(tuple(det.groupby("frame")))
    hit = 0
    for f, g in gt.groupby("frame"):
        d = by_frame.get(f)
        if d is not None and len(d):
            m = box_iou(g[["x1", "y1", "x2", "y2"]].to_numpy(float),
                        d[["x1", "y1", "x2", "y2"]].to_numpy(float))
            hit += int((m.max(axis=1) >= iou).sum())
    return hit, len(gt)


def _cached(path: Path, key: str, value: str) -> bool:
    """A cached stage table whose provenance params say ``key == value``."""
    from lib import provenance

    if not path.is_file():
        return False
    rec = provenance.read_parquet_provenance(path) or {}
    return (rec.get("params") or {}).get(key) == value


def evaluate_scene(name: str, data: Path, det_backend: str, tracker: str, jobs_log=print,
                   sets: list[str] | None = None, raw: Path | None = None,
                   min_px: float = 30.0) -> dict:
    from lib import detection, params, paths, tracking

    os.environ["WORKBENCH_DATA"] = str(data)
    pf = ROOT / "params" / f"{name}.yaml"
    P = params.load(pf)
    if sets:
        P = params.validate(params.apply_overrides(P, sets), f"{pf} with --set")
    if (raw is not None and (raw / name).is_dir() and not paths.raw_dir(name).exists()
            and not paths.raw_dir(name).is_symlink()):
        # link an already rendered scene; one missing from --raw is rendered below
        paths.raw_dir(name).parent.mkdir(parents=True, exist_ok=True)
        paths.raw_dir(name).symlink_to((raw / name).resolve())
    raw = paths.raw_dir(name)
    t0 = time.perf_counter()
    if not paths.video_file(name, "cam1").is_file():
        from lib import simulate

        simulate.simulate(P["scene"], raw, write_params=False)
    t_sim = time.perf_counter() - t0
    dp = dict(P["detection"], backend=det_backend)
    tp = dict(P["tracking"], backend=tracker)
    vp = paths.video_file(name, "cam1")
    # detections and tracks are cached in the data root (reused when present)
    dfile, tfile = paths.detections_file(name, "cam1"), paths.tracks_file(name, "cam1")
    t0 = time.perf_counter()
    fresh = not _cached(dfile, "backend", det_backend)
    if not fresh:
        det = pd.read_parquet(dfile)
    else:
        det = detection.detect_video(vp, dp)
        detection.write_detections(dfile, det, dp, [vp])
    t_det = time.perf_counter() - t0
    t0 = time.perf_counter()
    if not fresh and _cached(tfile, "backend", tracker):
        tr = pd.read_parquet(tfile)
    else:
        tr = tracking.track_video(vp, det, tp)
        tracking.write_tracks(tfile, tr, tp, [vp, dfile])
    t_trk = time.perf_counter() - t0
    truth = pd.read_csv(paths.truth_file(name, "cam1"))
    hit, tot = detection_recall(det, truth, min_px)
    mm_all = tracking.mot_metrics(tr, truth, iou=0.5)
    sw = tracking.id_switches_per_truth(tr, truth, iou=0.5, min_visibility=0.5)
    row = {"scene": name, "mota": mm_all["mota"], "idf1": mm_all["idf1"],
           "precision": mm_all["precision"], "recall": mm_all["recall"],
           "id_switches": mm_all["num_switches"],
           "id_switches_vis50": int(sw.switches.sum()),
           "det_recall": hit / tot if tot else float("nan"), "det_boxes": tot,
           "vehicles": int(truth.vehicle_id.nunique()), "tracks": int(tr.track_id.nunique()),
           "t_sim_s": round(t_sim, 1), "t_detect_s": round(t_det, 1), "t_track_s": round(t_trk, 1)}
    mm50 = tracking.mot_metrics(tr, truth, iou=0.5, min_visibility=0.5)
    row.update({"mota_vis50": mm50["mota"], "idf1_vis50": mm50["idf1"]})
    if "occlusion" in name:
        occ = occlusion_id_kept(tr, truth, "v01")
        row.update({f"occ_{k}": v for k, v in occ.items()})
    jobs_log(" ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}"
                      for k, v in row.items()))
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=None,
                    help="data root holding raw/<scene> (rendered when missing) and cached "
                         "interim/<scene> detections/tracks (delete them to recompute); "
                         "default: a temporary folder")
    ap.add_argument("--scenes", nargs="*", default=MATRIX + ["sim-occlusion-60"])
    ap.add_argument("--backend", default="mog2")
    ap.add_argument("--tracker", default="deepsort")
    ap.add_argument("--min-px", type=float, default=30.0,
                    help="truth boxes at least this tall (px) count in det_recall")
    ap.add_argument("--set", dest="sets", action="append", default=[],
                    help="override a detection/tracking param, e.g. "
                         "detection.mog2.freeze_max_frames=250 (repeatable; YAML value)")
    ap.add_argument("--raw", type=Path, default=None,
                    help="folder holding already rendered raw/<scene> folders to link to")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "out" /
                    "tracking_accuracy.csv")
    a = ap.parse_args(argv)
    tmp = None
    data = a.data
    if data is None:
        tmp = tempfile.TemporaryDirectory()
        data = Path(tmp.name)
    rows = []
    for name in a.scenes:
        rows.append(evaluate_scene(name, data, a.backend, a.tracker, sets=a.sets, raw=a.raw,
                                   min_px=a.min_px))
    df = pd.DataFrame(rows)
    cols = ["scene", "det_recall", "mota", "idf1", "precision", "recall", "id_switches",
            "id_switches_vis50", "mota_vis50", "idf1_vis50", "vehicles", "tracks"]
    pd.set_option("display.width", 200)
    print(df[[c for c in cols if c in df]].to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    mat = df[df.scene.isin(MATRIX)]
    yaw = mat.scene.str.extract(r"-(\d+)$")[0].astype(int)
    ok = mat[yaw >= 30]
    if len(ok):
        print(f"\nyaw >= 30: min MOTA {ok.mota.min():.3f}, min IDF1 {ok.idf1.min():.3f}, "
              f"ID switches (vis >= 50 %) {int(ok.id_switches_vis50.sum())}; target MOTA >= 0.90, "
              "IDF1 >= 0.90, 0 switches")
    if len(mat):
        print(f"{a.backend} recall of truth boxes >= {a.min_px:g} px tall (>= 50 % visible) over "
              f"the matrix scenes: {(mat.det_recall * mat.det_boxes).sum() / mat.det_boxes.sum():.3f}"
              f" of {int(mat.det_boxes.sum())}")
    if "occ_kept" in df:
        for _, r in df[df.occ_kept.notna()].iterrows():
            print(f"{r.scene}: occluded car v01 hidden {r.get('occ_occluded_s', float('nan')):.2f} s "
                  f"(visibility < 0.2); id before {r.occ_id_before}, after {r.occ_id_after}: "
                  f"{'KEPT' if r.occ_kept else 'NOT kept'}")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    df.to_csv(a.out, index=False)
    print(f"\nwritten {a.out}")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

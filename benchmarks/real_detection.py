"""Detection on real frames: precision, recall and F1 of every backend against labelled boxes.

The labels (``benchmarks/real_detection_labels.csv``: ``source, frame, x1, y1, x2, y2, class,
occluded``; px, ``occluded`` 1 when another object or the frame edge hides part of the
vehicle) were drawn by looking at each frame with a pixel grid and checked on an overlay
picture; no detector output was used or edited. ``benchmarks/real_detection_frames.csv`` lists
every labelled frame, also those with no vehicle (two BrnoCompSpeed views). Sources are paths
under ``--data`` (``../shared/data``): the three clips of ``videos/``, both Radeberg clips and
the BrnoCompSpeed ``screen.png`` frames (research-only: their overlays are written under
``benchmarks/out/``, never committed).

Scoring (:func:`lib.validation.score_detections`): one-to-one matching at IoU >= ``--iou``
(0.5); labels at least ``--min-px`` (20) tall and 16 px wide are scored, smaller ones and
bicycles are ignored (neither misses nor false boxes). Per backend the table gives TP, FP, FN,
precision, recall and F1 per source and pooled. ``mog2`` needs the clip's history: it runs over
each video from its first frame (schema defaults) and is scored on the labelled frames; it
cannot run on the single BrnoCompSpeed frames, so its pooled figure covers the videos only (the
JSON says so). CNN backends run frame by frame with the schema defaults (``--set`` overrides,
e.g. ``detection.yolox.tiles=[2,2]``).

Target (issue "Real footage", YOLOX-Nano): pooled recall >= 0.80 and precision >= 0.85.

Usage::

    .venv/bin/python benchmarks/real_detection.py --data ../shared/data --json benchmarks/out/real_detection.json
    .venv/bin/python benchmarks/real_detection.py --backends yolox --set detection.yolox.tiles=[2,1]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

LABELS = ROOT / "benchmarks" / "real_detection_labels.csv"
FRAMES = ROOT / "benchmarks" / "real_detection_frames.csv"
LABEL_COLUMNS = ["source", "frame", "x1", "y1", "x2", "y2", "class", "occluded"]
TARGET = {"recall": 0.80, "precision": 0.85}


def read_labels(path: Path = LABELS, frames: Path = FRAMES) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The label and frame tables, checked (a bad file names itself and the field)."""
    lab = pd.read_csv(path)
    miss = [c for c in LABEL_COLUMNS if c not in lab.columns]
    if miss:
        raise SystemExit(f"{path}: missing column(s) {', '.join(miss)}")
    bad = lab[(lab.x2 <= lab.x1) | (lab.y2 <= lab.y1)]
    if len(bad):
        raise SystemExit(f"{path}: row {int(bad.index[0]) + 2}: x2 <= x1 or y2 <= y1")
    fr = pd.read_csv(frames)
    if list(fr.columns) != ["source", "frame"]:
        raise SystemExit(f"{frames}: columns must be source, frame")
    orphan = lab.merge(fr, on=["source", "frame"], how="left", indicator=True)
    if (orphan["_merge"] != "both").any():
        r = orphan[orphan["_merge"] != "both"].iloc[0]
        raise SystemExit(f"{path}: frame {r.source} {r.frame} is not listed in {frames}")
    return lab, fr


def source_frames(path: Path, wanted: list[int]):
    """``(frame, BGR image)`` of the wanted frames of a video, or frame 0 of a picture."""
    import cv2

    from lib import video

    if path.suffix.lower() == ".png":
        img = cv2.imread(str(path))
        if img is None:
            raise SystemExit(f"{path}: cannot read the picture")
        yield 0, img
        return
    want = set(wanted)
    for fr in video.iter_frames(path, stop=max(wanted) + 1):
        if fr.index in want:
            yield fr.index, fr.image


def run_backend(backend: str, P: dict, data: Path, frames: pd.DataFrame
                ) -> tuple[pd.DataFrame, dict, dict]:
    """Detections of ``backend`` on every labelled frame it can run on; also the sources it
    could not run on (reason) and its time per frame (ms)."""
    from lib import detection

    dp = dict(P["detection"], backend=backend)
    rows, skipped, times = [], {}, []
    det = None
    for src, g in frames.groupby("source", sort=True):
        path = data / src
        if not path.is_file():
            skipped[src] = f"{path} not present"
            continue
        wanted = sorted(int(f) for f in g.frame)
        if backend == "mog2":
            if path.suffix.lower() == ".png":
                skipped[src] = "single frame: background subtraction needs the video"
                continue
            t0 = time.perf_counter()
            d = detection.detect_video(path, dp, max_frames=max(wanted) + 1)
            times.append((time.perf_counter() - t0) * 1000 / (max(wanted) + 1))
            d = d[d.frame.isin(wanted)]
            rows.append(d.assign(source=src))
            continue
        if det is None:
            det = detection.make_detector(dp)
        for f, img in source_frames(path, wanted):
            t0 = time.perf_counter()
            d = det.detect(img)
            times.append((time.perf_counter() - t0) * 1000)
            rows.append(pd.DataFrame({"source": src, "frame": f, "x1": d.boxes[:, 0],
                                      "y1": d.boxes[:, 1], "x2": d.boxes[:, 2],
                                      "y2": d.boxes[:, 3], "score": d.scores,
                                      "class": d.classes}))
    cols = ["source", "frame", "x1", "y1", "x2", "y2", "score", "class"]
    out = pd.concat([r[cols] for r in rows], ignore_index=True) if rows else \
        pd.DataFrame(columns=cols)
    return out, skipped, {"ms_per_frame": float(np.median(times)) if times else float("nan")}


def write_overlays(out: Path, backend: str, data: Path, frames: pd.DataFrame,
                   labels: pd.DataFrame, det: pd.DataFrame, min_px: float) -> int:
    """One PNG per labelled frame: labels green (scored) / grey (ignored), detections red."""
    import cv2

    d = out / backend
    d.mkdir(parents=True, exist_ok=True)
    n = 0
    for src, g in frames.groupby("source"):
        path = data / src
        if not path.is_file():
            continue
        for f, img in source_frames(path, sorted(int(x) for x in g.frame)):
            lab = labels[(labels.source == src) & (labels.frame == f)]
            for x1, y1, x2, y2, c in lab[["x1", "y1", "x2", "y2", "class"]].to_numpy():
                ok = y2 - y1 >= min_px and c != "bicycle"
                cv2.rectangle(img, (int(x1), int(y1)), (int(x2), int(y2)),
                              (0, 200, 0) if ok else (160, 160, 160), 1)
            for r in det[(det.source == src) & (det.frame == f)].itertuples():
                cv2.rectangle(img, (int(r.x1), int(r.y1)), (int(r.x2), int(r.y2)), (0, 0, 255), 1)
            name = src.replace("/", "_").rsplit(".", 1)[0]
            cv2.imwrite(str(d / f"{name}_{f:04d}.png"), img)
            n += 1
    return n


def main(argv=None) -> int:
    from lib import params, validation

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--backends", nargs="*", default=["mog2", "ssd-mobilenet-coco", "yolox"])
    ap.add_argument("--iou", type=float, default=0.5)
    ap.add_argument("--min-px", type=float, default=20.0)
    ap.add_argument("--set", dest="sets", action="append", default=[],
                    help="override a detection param, e.g. detection.yolox.tiles=[2,2]")
    ap.add_argument("--overlays", type=Path, default=ROOT / "benchmarks" / "out" / "real_detection")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    if not a.data.is_dir():
        print(f"skipped: {a.data} not present (see shared/data/README.md)")
        return 0
    labels, frames = read_labels()
    P = params.apply_overrides({"crossing": "real"}, a.sets)
    P = params.validate(P, "--set")
    veh = labels[labels["class"].isin(validation.VEHICLE_CLASSES)]
    print(f"labels: {len(labels)} boxes ({len(veh)} vehicles, "
          f"{int(((veh.y2 - veh.y1) >= a.min_px).sum())} at least {a.min_px:g} px tall) on "
          f"{len(frames)} frames of {frames.source.nunique()} sources")
    result = {"labels": {"boxes": int(len(labels)), "vehicles": int(len(veh)),
                         "frames": int(len(frames)), "sources": int(frames.source.nunique())},
              "iou": a.iou, "min_px": a.min_px, "sets": a.sets, "backends": {}}
    for b in a.backends:
        det, skipped, timing = run_backend(b, P, a.data, frames)
        res = {"sources": {}, "skipped": skipped, **timing}
        for src in sorted(frames.source.unique()):
            if src in skipped:
                continue
            res["sources"][src] = validation.score_detections(
                labels[labels.source == src], det[det.source == src], a.iou, a.min_px)
        ran = [s for s in frames.source.unique() if s not in skipped]
        res["pooled"] = validation.score_detections(labels[labels.source.isin(ran)],
                                                    det[det.source.isin(ran)], a.iou, a.min_px)
        res["pooled_over"] = sorted(ran)
        res["overlays"] = write_overlays(a.overlays, b, a.data, frames[frames.source.isin(ran)],
                                         labels, det, a.min_px)
        result["backends"][b] = res
        print(f"\n{b}  ({timing['ms_per_frame']:.0f} ms per frame; overlays in {a.overlays / b})")
        print(f"  {'source':68s} {'TP':>4s} {'FP':>4s} {'FN':>4s} {'prec':>6s} {'recall':>6s} {'F1':>6s}")
        for src, s in list(res["sources"].items()) + [("pooled", res["pooled"])]:
            print(f"  {src:68s} {s['tp']:4d} {s['fp']:4d} {s['fn']:4d} {s['precision']:6.3f} "
                  f"{s['recall']:6.3f} {s['f1']:6.3f}")
        for src, why in skipped.items():
            print(f"  {src:68s} not run: {why}")
    if "yolox" in result["backends"]:
        p = result["backends"]["yolox"]["pooled"]
        met = p["recall"] >= TARGET["recall"] and p["precision"] >= TARGET["precision"]
        result["target"] = {**TARGET, "met": bool(met)}
        print(f"\nyolox pooled recall {p['recall']:.3f} (target >= {TARGET['recall']}), precision "
              f"{p['precision']:.3f} (target >= {TARGET['precision']}): {'met' if met else 'NOT met'}")
    if a.json:
        from lib.provenance import write_json

        print(f"written {write_json(a.json, result)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Acceptance: every detection backend + tracker on the three real clips in ../shared/data/videos.

Prints per clip and backend: frames, fraction of frames with >= 1 detection, number of
confirmed tracks, median track duration (s), tracks longer than 1 s, and frames/s; writes
contact sheets to benchmarks/out/real-<clip>-<backend>.png. ``yolo`` runs only when
``--yolo-weights`` is given.

    python benchmarks/real_clips.py [--tracker deepsort] [--max-frames N] [--yolo-weights W.onnx]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import pandas as pd  # noqa: E402


def main(argv=None) -> int:
    from lib import params, survey, tracking

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tracker", default="deepsort")
    ap.add_argument("--backends", nargs="*", default=["mog2", "yolox"])
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--yolo-weights", default=None)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "out")
    a = ap.parse_args(argv)
    vids = survey.shared_videos()
    if not vids.is_dir():
        print(f"skipped: {vids} not present")
        return 0
    P = params.validate({"crossing": "real"})
    backends = list(a.backends) + (["yolo"] if a.yolo_weights else [])
    rows = []
    a.out.mkdir(parents=True, exist_ok=True)
    for vp in sorted(vids.glob("*.mp4")):
        for b in backends:
            dp = dict(P["detection"], backend=b)
            if b == "yolo":
                dp["yolo"] = dict(dp["yolo"], weights=a.yolo_weights)
            tp = dict(P["tracking"], backend=a.tracker)
            row, det, tr = survey.survey_clip(vp, dp, tp, a.max_frames)
            rows.append(row)
            print(rows[-1], flush=True)
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt

            sheet = tracking.contact_sheet(vp, tr, n=6, width=480)
            plt.imsave(a.out / f"real-{vp.stem}-{b}.png", sheet)
    df = pd.DataFrame(rows)
    pd.set_option("display.width", 220)
    print(df.drop(columns=["person_count"]).to_string(index=False, float_format=lambda v: f"{v:.2f}"))
    df.to_csv(a.out / "real_clips.csv", index=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Can a CNN see the rendered vehicles? Detector recall on rendered validation-matrix frames.

For each scene (default: the 12 ``params/sim-<profile>-<yaw>.yaml``) ``--frames`` instants are
rendered with ``lib.simulate`` (no video is encoded), optionally with the vehicles and their
cast shadows composited onto another background image (``--background PATH``: any photograph,
resized to the frame; the vehicles keep their rendered pixels and exact truth boxes, the
shadows darken the photograph by ``lib.simulate.render.SHADOW``), and run through the detector
(``--backend``, default yolox, schema defaults). Recall = truth boxes at least ``--min-px``
tall and at least 50 % visible with a detection at IoU >= 0.5.

Usage::

    python benchmarks/render_detectability.py [--vehicle-model blocks|detailed]
        [--background ../shared/data/brnocompspeed/session0_right/screen.png] [--grey]
        [--frames 6] [--json F]

Evaluation only. A background photograph from ``../shared`` is read at run time and never
written anywhere.
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

MATRIX = [f"sim-{p}-{y}" for p in ("const50", "brake4", "brake7649") for y in (0, 30, 60, 90)]


def composite(renderer, states, background: np.ndarray) -> np.ndarray:
    """The vehicles of ``states`` and their cast shadows drawn over ``background`` (BGR, the
    frame's size), then the renderer's sensor model (:meth:`Renderer.post`)."""
    from lib.simulate.render import SHADOW

    frame = renderer.bg.copy()
    geo = renderer._draw_shadows(frame, states)
    shadow = np.any(frame != renderer.bg, axis=2)
    renderer._paint(frame, renderer._depth_order(states), geo)
    vehicle = (renderer.idbuf > 0) & (renderer.idbuf < 255)
    renderer.idbuf[:] = 0
    out = background.copy()
    out[shadow] = (background[shadow] * SHADOW).astype(np.uint8)
    out[vehicle] = frame[vehicle]
    return renderer.post(out)


def scene_recall(name: str, det, n_frames: int, model: str, background, min_px: float) -> dict:
    """Hits and truth boxes of one scene."""
    import cv2

    from lib import params
    from lib.simulate import build_scene
    from lib.tracking import box_iou

    P = params.load(ROOT / "params" / f"{name}.yaml")
    spec = copy.deepcopy(P["scene"])
    spec["vehicle_model"] = model
    sc = build_scene(spec)
    T = float(sc.spec["duration_s"])
    times = np.linspace(0.3, T - 0.3, n_frames)
    bg = None
    if background is not None:
        bg = cv2.resize(background, tuple(sc.camera.image_size), interpolation=cv2.INTER_AREA)
    st = sc.states(times)
    hit = tot = 0
    for k, tk, img, rows in sc.frames(times):
        if bg is not None:
            states = [(v, st[v.vid]["x"][k], st[v.vid]["y"][k], st[v.vid]["heading"][k])
                      for v in sc.vehicles if st[v.vid]["present"][k]]
            img = composite(sc.renderer, states, bg)
        g = [r for r in rows if r["visibility"] >= 0.5 and r["y2"] - r["y1"] >= min_px]
        if not g:
            continue
        D = det.detect(img)
        tb = np.array([[r["x1"], r["y1"], r["x2"], r["y2"]] for r in g])
        ok = box_iou(tb, D.boxes).max(1) >= 0.5 if len(D) else np.zeros(len(g), bool)
        hit += int(ok.sum())
        tot += len(g)
    return {"scene": name, "hits": hit, "boxes": tot, "recall": hit / tot if tot else None}


def main(argv=None) -> int:
    import cv2

    from lib import detection, params

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", nargs="*", default=MATRIX)
    ap.add_argument("--frames", type=int, default=6, help="instants per scene")
    ap.add_argument("--backend", default="yolox")
    ap.add_argument("--vehicle-model", default="detailed", choices=["blocks", "detailed"])
    ap.add_argument("--background", default=None, help="photograph to composite onto")
    ap.add_argument("--grey", action="store_true", help="the photograph in greyscale")
    ap.add_argument("--min-px", type=float, default=30.0)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    bg = None
    if a.background:
        bg = cv2.imread(a.background)
        if bg is None:
            print(f"error: {a.background}: not a readable image", file=sys.stderr)
            return 2
        if a.grey:
            bg = cv2.cvtColor(cv2.cvtColor(bg, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
    det = detection.make_detector(params.section_params("detection", {"backend": a.backend}))
    rows = []
    for s in a.scenes:
        r = scene_recall(s, det, a.frames, a.vehicle_model, bg, a.min_px)
        rows.append(r)
        print(f"{s:18s} {r['hits']:4d} / {r['boxes']:4d}  recall "
              f"{'-' if r['recall'] is None else format(r['recall'], '.3f')}", flush=True)
    H, N = sum(r["hits"] for r in rows), sum(r["boxes"] for r in rows)
    pooled = H / N if N else float("nan")
    where = f"on {a.background}{' (grey)' if a.grey else ''}" if a.background else \
        "on the rendered background"
    print(f"pooled {H} / {N}: {a.backend} recall {pooled:.3f} ({a.vehicle_model} vehicles {where}; "
          f"boxes >= {a.min_px:g} px, >= 50 % visible)")
    if a.json:
        Path(a.json).write_text(json.dumps({"scenes": rows, "pooled": pooled,
                                            "vehicle_model": a.vehicle_model,
                                            "background": a.background, "grey": a.grey,
                                            "backend": a.backend}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

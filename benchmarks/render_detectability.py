"""Can a CNN see the rendered vehicles? Detector recall on rendered validation-matrix frames.

For each scene (default: the 12 ``params/sim-<profile>-<yaw>.yaml``) ``--frames`` instants are
rendered with ``lib.simulate`` (no video is encoded), optionally with the vehicles and their
cast shadows composited onto another background image (``--background PATH``: any photograph,
resized to the frame; the vehicles keep their rendered pixels and exact truth boxes, the
shadows darken the photograph by ``lib.simulate.render.SHADOW``), and run through the detector
(``--backend``, default yolox, schema defaults). Recall = truth boxes at least ``--min-px``
tall and at least 50 % visible with a detection at IoU >= 0.5.

The other way round, ``--real-vehicles DATA`` (the shared data folder) measures the scene's
share: the hand-labelled real vehicles of ``benchmarks/real_detection_labels.csv`` (at least
``--min-px`` tall, not occluded, no bicycles), each cut out with a margin of ``--margins`` px of
its own surroundings (feathered, Gaussian sigma margin / 3) and pasted at its own place onto the
static rendered background of a matrix scene (scaled to the real frame; the matrix's twelve in
turn), and onto a flat grey (``FLAT_GREY``) as a control, beside their recall on the real frames
themselves (the figures: README, Benchmarks). If the pasted real vehicles fare on the rendered
background no better than on flat grey, the renders need a road and surroundings that look real
to the CNN as much as vehicles that do.

Usage::

    python benchmarks/render_detectability.py [--vehicle-model blocks|detailed]
        [--background ../shared/data/brnocompspeed/session0_right/screen.png] [--grey]
        [--frames 6] [--json F]
    python benchmarks/render_detectability.py --real-vehicles ../shared/data [--margins 0 8 20 40]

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


def detected(det, img: np.ndarray, boxes: np.ndarray) -> int:
    """How many of the truth ``boxes`` (N, 4) px the detector finds in ``img``: a detection
    at IoU >= 0.5."""
    from lib.tracking import box_iou

    D = det.detect(img)
    return int((box_iou(boxes, D.boxes).max(1) >= 0.5).sum()) if len(D) else 0


def scene_recall(name: str, det, n_frames: int, model: str, background, min_px: float) -> dict:
    """Hits and truth boxes of one scene."""
    import cv2

    from lib import params
    from lib.simulate import build_scene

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
        hit += detected(det, img, np.array([[r["x1"], r["y1"], r["x2"], r["y2"]] for r in g]))
        tot += len(g)
    return {"scene": name, "hits": hit, "boxes": tot, "recall": hit / tot if tot else None}


#: Grey level of the flat control background of ``--real-vehicles`` (about the rendered asphalt).
FLAT_GREY = 110.0


def paste_mask(shape: tuple[int, int], boxes: np.ndarray, margin: float) -> np.ndarray:
    """Blend weight (h, w) float32 of pasted boxes: 1 inside each box grown by ``margin`` px,
    then a Gaussian fall-off (sigma ``margin / 3``, at least 1 px) outside it; ``margin`` 0 is
    the hard box."""
    import cv2

    h, w = shape
    m = np.zeros((h, w), np.float32)
    g = int(round(margin))
    for x1, y1, x2, y2 in np.asarray(boxes, float):
        m[max(0, int(y1) - g):max(0, int(np.ceil(y2)) + g),
          max(0, int(x1) - g):max(0, int(np.ceil(x2)) + g)] = 1.0
    if margin > 0:
        hard = m.copy()
        m = np.clip(np.maximum(cv2.GaussianBlur(m, (0, 0), max(1.0, margin / 3.0)), hard), 0, 1)
    return m


def real_vehicles_recall(det, data: Path, scenes: list[str], margins: list[float],
                         min_px: float) -> dict:
    """Recall of the labelled real vehicles on their own frames and pasted (with ``margins``
    px of their surroundings) onto the rendered backgrounds of ``scenes`` (one per frame, in
    turn). Labelled frames whose source is absent are skipped."""
    import cv2

    from lib import params
    from lib.simulate import build_scene

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from real_detection import read_labels, source_frames

    lab, fr = read_labels()
    bgs = [build_scene(copy.deepcopy(params.load(ROOT / "params" / f"{n}.yaml")["scene"])
                       ).renderer.bg for n in scenes]
    hits = {"own frame": 0, **{f"margin {m:g} px": 0 for m in margins},
            **{f"flat grey, margin {m:g} px": 0 for m in margins}}
    tot, k, skipped = 0, 0, set()

    for src, g in fr.groupby("source"):
        path = data / src
        if not path.is_file():
            skipped.add(src)
            continue
        for f, img in source_frames(path, sorted(int(x) for x in g.frame)):
            L = lab[(lab.source == src) & (lab.frame == f)]
            L = L[(L.y2 - L.y1 >= min_px) & (L["class"] != "bicycle") & (L.occluded == 0)]
            if not len(L):
                continue
            tb = L[["x1", "y1", "x2", "y2"]].to_numpy(float)
            tot += len(tb)
            hits["own frame"] += detected(det, img, tb)
            bg = cv2.resize(bgs[k % len(bgs)], (img.shape[1], img.shape[0]),
                            interpolation=cv2.INTER_AREA).astype(np.float32)
            k += 1
            flat = np.full_like(bg, FLAT_GREY)
            for m in margins:
                a = paste_mask(img.shape[:2], tb, m)[:, :, None]
                for key, under in ((f"margin {m:g} px", bg), (f"flat grey, margin {m:g} px", flat)):
                    pasted = np.clip(img * a + under * (1 - a) + 0.5, 0, 255).astype(np.uint8)
                    hits[key] += detected(det, pasted, tb)
    return {"vehicles": tot, "recall": {key: (v / tot if tot else None)
                                        for key, v in hits.items()},
            "skipped_sources": sorted(skipped)}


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
    ap.add_argument("--real-vehicles", default=None, metavar="DATA",
                    help="the shared data folder: paste its labelled real vehicles onto the "
                         "rendered backgrounds instead")
    ap.add_argument("--margins", nargs="*", type=float, default=[0.0, 8.0, 20.0, 40.0],
                    help="px of each real vehicle's own surroundings kept (--real-vehicles)")
    a = ap.parse_args(argv)
    if a.real_vehicles:
        data = Path(a.real_vehicles)
        if not (data / "videos").is_dir() and not (data / "brnocompspeed").is_dir():
            print(f"error: {data}: not the shared data folder (no videos/ or brnocompspeed/)",
                  file=sys.stderr)
            return 2
        det = detection.make_detector(params.section_params("detection",
                                                            {"backend": a.backend}))
        r = real_vehicles_recall(det, data, a.scenes, a.margins, a.min_px)
        for key, v in r["recall"].items():
            print(f"{key:26s} {a.backend} recall "
                  f"{'-' if v is None else format(v, '.3f')} of {r['vehicles']} real vehicles "
                  f">= {a.min_px:g} px" + ("" if key == "own frame" or key.startswith("flat")
                                           else " on the rendered background"))
        if r["skipped_sources"]:
            print("skipped (absent): " + ", ".join(r["skipped_sources"]))
        if a.json:
            Path(a.json).write_text(json.dumps(dict(r, backend=a.backend, scenes=a.scenes),
                                               indent=1))
        return 0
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

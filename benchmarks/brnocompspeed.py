"""Kinematics on real tracks: BrnoCompSpeed system tracks scored against LiDAR speeds.

For every video folder under ``--data`` (default ``../shared/data/brnocompspeed``) that holds a
``system_dubska_optimal_calib.json`` and a ``gt_data.pkl`` (see that folder's README; research
only, read in place, never copied):

1. the road plane from the data set's optimal calibration (``vp1, vp2, pp, scale``;
   :class:`lib.calibration.VanishingPointCalibration`),
2. the published system tracks (an image point of each car per frame, ``t = frame / fps``)
   turned into road-plane positions and kinematics by the pipeline's own functions with the
   schema defaults (``lib.trajectory.project_tracks``, ``lib.trajectory.kinematics``: gap
   segments, the default smoother, speed),
3. the data set's protocol: a system car is kept when it has more than 5 samples and samples
   on both sides of the first and the last measurement line; its crossing time of each line is
   interpolated between the two samples on either side; each valid ground-truth car is matched
   to the kept system car in its lane (from the lane-divider lines at the first line's
   crossing) whose first-line crossing is nearest, if within 0.2 s (one to one),
4. per matched car the speed (km/h):
   ``zone`` -- only the samples from the last one before the first measurement line to the
   first one after the last line are smoothed; the speed is the time average of the smoothed
   speed ``v`` between the two line crossings (what the LiDAR gates measure);
   a car the tracker lost inside the zone (a gap before the last line, or its last sample on
   the image border) is averaged over the part its kinematics cover when that is at least
   half of the zone (``n_partial_zone`` counts them), else it is dropped with that reason;
   ``track`` -- the whole track is smoothed, then the same time average between the gates;
   ``baseline`` -- the data set's style, on the same samples as the chosen segment: the median
   of road-plane speeds over 5-sample spans, ``|X(i+5) - X(i)| / (t(i+5) - t(i))``.

A matched car that gets no speed is counted under a named reason in ``dropped`` (e.g. the
kinematics skipped it: too short for ``trajectory.min_track_s``), never silently.

JSON (``--json F``)::

    {"segment": "zone", "videos": {NAME: {n_valid, n_matched, n_scored, mean_abs_kmh,
      median_abs_kmh, p95_abs_kmh, bias_kmh, n_partial_zone, dropped: {reason: n},
      baseline: {...}}},
     "pooled": {...}, "baseline": {...}}

Usage::

    .venv/bin/python benchmarks/brnocompspeed.py --segment zone --json benchmarks/out/brno_zone.json
    .venv/bin/python benchmarks/brnocompspeed.py --segment track --set trajectory.min_track_s=0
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

MAX_MATCH_S = 0.2       # protocol: a system car's first-line crossing within 0.2 s of the truth
MIN_SAMPLES = 6         # protocol: more than 5 samples
SPAN = 5                # baseline: speeds over 5-sample spans
MIN_ZONE_COVER = 0.5    # a car lost inside the zone is scored on the covered part if >= half


def read_video(folder: Path) -> tuple[dict, dict]:
    """``gt_data.pkl`` (Python-2 pickle) and ``system_dubska_optimal_calib.json``."""
    with open(folder / "gt_data.pkl", "rb") as f:
        gt = pickle.load(f, encoding="latin1")
    sysj = json.loads((folder / "system_dubska_optimal_calib.json").read_text())
    for k in ("fps", "measurementLines", "laneDivLines", "cars"):
        if k not in gt:
            raise SystemExit(f"{folder / 'gt_data.pkl'}: missing key {k!r}")
    return gt, sysj


def side(line: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Signed value ``a x + b y + c`` of points ``(N, 2)`` for the image line ``[a, b, c]``."""
    return xy @ np.asarray(line, float)[:2] + float(line[2])


def crossing(t: np.ndarray, xy: np.ndarray, line: np.ndarray) -> tuple[float, int] | None:
    """Time (s) at which the track crosses ``line`` (linear between the samples on either
    side of the first sign change) and the index of the sample before it, or None."""
    s = side(line, xy)
    ch = np.flatnonzero(np.sign(s[:-1]) * np.sign(s[1:]) < 0)
    if not len(ch):
        return None
    k = int(ch[0])
    w = s[k] / (s[k] - s[k + 1])
    return float(t[k] + w * (t[k + 1] - t[k])), k


def lane_of(lines: list, xy: np.ndarray) -> int | None:
    """Lane index of an image point: between lane-divider lines ``i`` and ``i + 1`` (the lines
    are ordered across the road), or None outside them."""
    s = np.array([side(l, xy[None, :])[0] for l in lines])
    for i in range(len(s) - 1):
        if np.sign(s[i]) != np.sign(s[i + 1]):
            return i
    return None


def baseline_speed(t: np.ndarray, xy: np.ndarray) -> float:
    """Median road-plane speed (m/s) over ``SPAN``-sample spans; NaN when too short."""
    if len(t) <= SPAN:
        return float("nan")
    d = np.hypot(*(xy[SPAN:] - xy[:-SPAN]).T)
    return float(np.median(d / (t[SPAN:] - t[:-SPAN])))


def zone_speed(kin: pd.DataFrame, t0: float, t1: float, min_cover: float = 1.0) -> float:
    """Time average (m/s) of the smoothed speed ``v`` over ``[t0, t1]`` (the gate crossings;
    ``v`` linear between samples, trapezoid rule on the samples inside plus both ends); NaN
    when the kinematics cover less than ``min_cover`` of the interval. With ``min_cover`` < 1
    the average is over the covered part (a car the tracker lost just before the last gate).
    The speed the pipeline reports, averaged as the LiDAR gates average it."""
    if len(kin) < 2:
        return float("nan")
    tk, vk = kin.t.to_numpy(float), kin.v.to_numpy(float)
    a, b = max(t0, tk[0]), min(t1, tk[-1])
    if b <= a or (b - a) < min_cover * (t1 - t0) - 1e-9:
        return float("nan")
    inner = (tk > a) & (tk < b)
    tt = np.r_[a, tk[inner], b]
    vv = np.interp(tt, tk, vk)
    return float(np.sum(0.5 * (vv[1:] + vv[:-1]) * np.diff(tt)) / (b - a))


def evaluate_video(folder: Path, P: dict, segment: str) -> dict:
    from lib import trajectory
    from lib.calibration import VanishingPointCalibration

    gt, sysj = read_video(folder)
    fps = float(gt["fps"])
    c = sysj["camera_calibration"]
    cal = VanishingPointCalibration(c["vp1"], c["vp2"], c["pp"], c["scale"], (1920, 1080))
    lines = [np.asarray(l, float) for l in gt["measurementLines"]]
    first, last = lines[0], lines[-1]
    lanes = [np.asarray(l, float) for l in gt["laneDivLines"]]
    # system cars kept by the protocol, with their line crossings and lane
    cand = []
    for car in sysj["cars"]:
        fr = np.asarray(car["frames"], float)
        xy = np.column_stack([car["posX"], car["posY"]]).astype(float)
        if len(fr) < MIN_SAMPLES:
            continue
        t = fr / fps
        a, b = crossing(t, xy, first), crossing(t, xy, last)
        if a is None or b is None:
            continue
        lane = lane_of(lanes, xy[a[1]])
        cand.append({"id": int(car["id"]), "t": t, "frame": fr.astype(np.int64), "xy": xy,
                     "t_first": a[0], "t_last": b[0], "k_first": a[1], "k_last": b[1],
                     "lane": lane})
    valid = [g for g in gt["cars"] if g.get("valid")]
    # one-to-one matching by first-line crossing time within the lane
    pairs = []
    for gi, g in enumerate(valid):
        tg = {int(i["measurementLineId"]): float(i["videoTime"]) for i in g["intersections"]}
        if 0 not in tg:
            continue
        lane = next(iter(g["laneIndex"])) if g.get("laneIndex") else None
        for ci, s in enumerate(cand):
            if s["lane"] == lane and abs(s["t_first"] - tg[0]) <= MAX_MATCH_S:
                pairs.append((abs(s["t_first"] - tg[0]), gi, ci))
    pairs.sort()
    used_g, used_c, matched = set(), set(), []
    for _, gi, ci in pairs:
        if gi not in used_g and ci not in used_c:
            used_g.add(gi)
            used_c.add(ci)
            matched.append((valid[gi], cand[ci]))
    rows, dropped = [], {}
    for g, s in matched:
        lo, hi = (max(0, min(s["k_first"], s["k_last"])), max(s["k_first"], s["k_last"]) + 2) \
            if segment == "zone" else (0, len(s["t"]))
        t, xy, fr = s["t"][lo:hi], s["xy"][lo:hi], s["frame"][lo:hi]
        tracks = pd.DataFrame({"frame": fr, "t": t, "track_id": s["id"], "class": "car",
                               "x1": xy[:, 0], "y1": xy[:, 1], "x2": xy[:, 0], "y2": xy[:, 1],
                               "matched": True})
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            pos = trajectory.project_tracks(tracks, cal, P["trajectory"], ref_point="bottom_center")
            kin = trajectory.kinematics(pos, P["trajectory"])
        t0, t1 = sorted((s["t_first"], s["t_last"]))
        v = zone_speed(kin, t0, t1) if len(kin) else float("nan")
        partial = False
        if not np.isfinite(v) and len(kin) and kin.segment.nunique() == 1:
            # the tracker lost the car inside the zone (a gap before the last gate, or the
            # last sample on the image border): its speed over the covered part
            v = zone_speed(kin, t0, t1, MIN_ZONE_COVER)
            partial = bool(np.isfinite(v))
        if not len(kin):
            reason = ("shorter than trajectory.min_track_s"
                      if t[-1] - t[0] < P["trajectory"]["min_track_s"] else "no kinematics")
        elif kin.segment.nunique() > 1 and not np.isfinite(v):
            reason = "gap inside the zone"
        elif not np.isfinite(v):
            reason = f"kinematics cover less than {MIN_ZONE_COVER:g} of the zone"
        else:
            reason = None
        b = (baseline_speed(pos["t"].to_numpy(float), pos[["x_raw", "y_raw"]].to_numpy(float))
             if len(pos) else np.nan)
        rows.append({"gt_speed_kmh": float(g["speed"]), "speed_kmh": 3.6 * v,
                     "baseline_kmh": 3.6 * b, "samples": int(len(t)),
                     "zone_s": float(t1 - t0), "partial": partial, "reason": reason})
        if reason:
            dropped[reason] = dropped.get(reason, 0) + 1
    df = pd.DataFrame(rows)
    return {"n_valid": len(valid), "n_candidates": len(cand), "n_matched": len(matched),
            "table": df, "dropped": dropped, "fps": fps}


def summary(df: pd.DataFrame, col: str) -> dict:
    ok = df[np.isfinite(df[col])] if len(df) else df
    e = (ok[col] - ok["gt_speed_kmh"]).to_numpy(float) if len(ok) else np.zeros(0)
    a = np.abs(e)
    f = (lambda x: float(x)) if len(e) else (lambda x: float("nan"))
    return {"n_scored": int(len(e)), "mean_abs_kmh": f(a.mean() if len(a) else 0),
            "median_abs_kmh": f(np.median(a) if len(a) else 0),
            "p95_abs_kmh": f(np.percentile(a, 95) if len(a) else 0),
            "bias_kmh": f(e.mean() if len(e) else 0)}


def main(argv=None) -> int:
    from lib import params

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "brnocompspeed")
    ap.add_argument("--segment", choices=["zone", "track"], default="zone")
    ap.add_argument("--set", dest="sets", action="append", default=[],
                    help="override a param, e.g. trajectory.min_track_s=0")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    if not a.data.is_dir():
        print(f"skipped: {a.data} not present (see shared/data/README.md)")
        return 0
    P = params.apply_overrides({"crossing": "brnocompspeed"}, a.sets)
    P = params.validate(P, "--set")
    folders = sorted(f for f in a.data.iterdir() if (f / "system_dubska_optimal_calib.json").is_file()
                     and (f / "gt_data.pkl").is_file())
    out = {"segment": a.segment, "sets": a.sets, "videos": {}}
    tables = []
    print(f"segment: {a.segment}; smoother {P['trajectory']['smoother']}, min_track_s "
          f"{P['trajectory']['min_track_s']} s")
    print(f"{'video':18s} {'valid':>5s} {'match':>5s} {'scored':>6s} {'mean':>6s} {'median':>6s} "
          f"{'p95':>6s} {'bias':>6s} | base mean/median   dropped")
    for f in folders:
        r = evaluate_video(f, P, a.segment)
        df = r["table"]
        s, b = summary(df, "speed_kmh"), summary(df, "baseline_kmh")
        n_part = int(df["partial"].sum()) if len(df) else 0
        out["videos"][f.name] = {"n_valid": r["n_valid"], "n_matched": r["n_matched"], **s,
                                 "n_partial_zone": n_part, "dropped": r["dropped"],
                                 "baseline": b}
        tables.append(df.assign(video=f.name))
        print(f"{f.name:18s} {r['n_valid']:5d} {r['n_matched']:5d} {s['n_scored']:6d} "
              f"{s['mean_abs_kmh']:6.2f} {s['median_abs_kmh']:6.2f} {s['p95_abs_kmh']:6.2f} "
              f"{s['bias_kmh']:+6.2f} | {b['mean_abs_kmh']:5.2f} / {b['median_abs_kmh']:5.2f}   "
              f"{r['dropped'] or ''}{f'  ({n_part} on part of the zone)' if n_part else ''}")
    allt = pd.concat(tables, ignore_index=True) if tables else pd.DataFrame()
    if len(allt):
        out["pooled"] = {"n_valid": sum(v["n_valid"] for v in out["videos"].values()),
                         "n_matched": int(len(allt)), **summary(allt, "speed_kmh")}
        out["baseline"] = summary(allt, "baseline_kmh")
        p, b = out["pooled"], out["baseline"]
        print(f"{'pooled':18s} {p['n_valid']:5d} {p['n_matched']:5d} {p['n_scored']:6d} "
              f"{p['mean_abs_kmh']:6.2f} {p['median_abs_kmh']:6.2f} {p['p95_abs_kmh']:6.2f} "
              f"{p['bias_kmh']:+6.2f} | {b['mean_abs_kmh']:5.2f} / {b['median_abs_kmh']:5.2f}")
    if a.json:
        from lib.provenance import write_json

        print(f"written {write_json(a.json, out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

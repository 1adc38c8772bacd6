"""The camera-geometry sweep: braking-study scenes under many camera geometries.

The validation matrix varies the yaw of one camera; real cameras also vary in height, focal
length, resolution, frame rate (with dropped frames), where in the view the vehicles stop and how
large they are there, neighbouring traffic and the braking law. The sweep table
(``benchmarks/stop_sweep.yaml``) lists one row of such factors per scene;
:func:`scene_params` turns a row into a complete, schema-valid params mapping (a braking study of
``n`` stops at a stop line), choosing the two free placement values so that the stops are what
the row asks for:

* ``camera.distance_m`` (the camera's horizontal distance from the world origin, which it looks
  at) and
* ``road.stop_line_x_m`` (where on the approach lane the vehicles stop),

such that the box of a car standing at the stop line is ``stop_px`` pixels tall (within
``tol``) and the approach lane is in full view over at least ``approach_m`` metres before the
stop (the braking distance plus the time a stop must be seen before its onset). Among the
feasible placements the one whose box height is closest to ``stop_px`` (in steps of 2 %) is
taken, ties broken by the longer visible approach. The clip lasts until the last stop's
vehicle drives off; ``events.region`` is the stopping lanes over the visible approach (the
region a user studying these stops would draw; far stops lie beyond the control points that
can be clicked). Deterministic: the same row gives the same params.

Evaluation only (``benchmarks/stop_sweep.py``); no stage reads this module.
"""
from __future__ import annotations

import copy
import math
from typing import Any, Mapping

import numpy as np

from ..camera import PinholeCamera
from .scene import DIMS
from .spec import SpecError

__all__ = ["car_box", "visible_approach", "place", "scene_params", "LAWS"]

#: Braking laws of the sweep: braking_study keys per law name.
LAWS: dict[str, dict] = {
    "constant": {},
    "ramp": {"jerk_ms3": [3.0, 8.0]},
    "ease": {"ease_s": [0.6, 1.5], "ease_ratio": [0.3, 0.7]},
    "ramp_ease": {"jerk_ms3": [3.0, 8.0], "ease_s": [0.6, 1.5], "ease_ratio": [0.3, 0.7]},
}


def car_box(cam: PinholeCamera, x: np.ndarray, y: float, heading: float = 0.0,
            dims=DIMS["car"]) -> np.ndarray:
    """Image boxes ``(N, 4)`` (x1, y1, x2, y2 px) of a car cuboid with footprint centres
    ``(x[i], y)`` m and heading (rad); NaN where a corner is behind the camera."""
    L, W, H = dims
    loc = np.array([[sx * L / 2, sy * W / 2, z] for sx in (-1, 1) for sy in (-1, 1)
                    for z in (0.0, H)])
    c, s = math.cos(heading), math.sin(heading)
    x = np.atleast_1d(np.asarray(x, float))
    X = x[:, None] + c * loc[None, :, 0] - s * loc[None, :, 1]
    Y = np.broadcast_to(y + s * loc[None, :, 0] + c * loc[None, :, 1], X.shape)
    P = np.stack([X, Y, np.broadcast_to(loc[None, :, 2], X.shape)], -1).reshape(-1, 3)
    uv = cam.project(P).reshape(len(x), -1, 2)
    return np.column_stack([uv[..., 0].min(1), uv[..., 1].min(1), uv[..., 0].max(1),
                            uv[..., 1].max(1)])


def visible_approach(cam: PinholeCamera, x_stop: float, y: float, margin_px: float = 4.0,
                     max_m: float = 200.0, step_m: float = 0.5) -> float:
    """Length (m) of lane before ``x_stop`` (travel +x) over which a car's box is entirely in
    the image (``margin_px`` from every edge), contiguous back from the stop; 0 when the car at
    the stop itself is not in full view."""
    w, h = cam.image_size
    xs = x_stop - np.arange(0.0, max_m + 1e-9, step_m)
    b = car_box(cam, xs, y)
    ok = (np.isfinite(b).all(1) & (b[:, 0] >= margin_px) & (b[:, 1] >= margin_px)
          & (b[:, 2] <= w - margin_px) & (b[:, 3] <= h - margin_px))
    if not ok[0]:
        return 0.0
    bad = np.flatnonzero(~ok)
    n = int(bad[0]) if bad.size else len(xs)
    return float((n - 1) * step_m)


def _camera(row: Mapping, distance_m: float) -> PinholeCamera:
    return PinholeCamera.from_spec({"height_m": float(row["height_m"]), "distance_m": float(distance_m),
                             "yaw_deg": float(row["yaw_deg"]), "pitch_deg": None,
                             "roll_deg": float(row.get("roll_deg", 0.0)),
                             "focal_px": float(row["focal_px"]), "k1": 0.0},
                            row["resolution"])


def place(row: Mapping, lane_y: float, approach_m: float, tol: float = 0.12
          ) -> tuple[float, float, float, float]:
    """Camera distance and stop-line position for a sweep row.

    Parameters
    ----------
    row : mapping
        ``height_m, focal_px, yaw_deg, resolution, stop_px`` (and optional ``roll_deg``).
    lane_y : float
        World y (m) of the approach lane's centre line.
    approach_m : float
        Visible approach needed before the stop (m).
    tol : float
        Relative tolerance on the box height at the stop.

    Returns
    -------
    distance_m, x_stop_m, box_height_px, visible_m : float

    Raises
    ------
    SpecError
        No placement on the search grid meets both conditions (the message gives the best
        visible approach found for the asked box height).
    """
    target = float(row["stop_px"])
    best, best_any = None, (0.0, None)
    for d in np.arange(4.0, 160.0 + 1e-9, 2.0):
        cam = _camera(row, d)
        for xs in np.arange(-120.0, 120.0 + 1e-9, 2.0):
            b = car_box(cam, np.array([xs]), lane_y)[0]
            if not np.isfinite(b).all():
                continue
            bh = float(b[3] - b[1])
            if abs(bh / target - 1.0) > tol:
                continue
            vis = visible_approach(cam, xs, lane_y)
            if vis > best_any[0]:
                best_any = (vis, (d, xs))
            if vis < approach_m:
                continue
            key = (-round(abs(bh / target - 1.0), 2), vis)
            if best is None or key > best[0]:
                best = (key, (float(d), float(xs), bh, vis))
    if best is None:
        raise SpecError(f"sweep row {row.get('name')}: no camera distance / stop position gives "
                        f"a {target:g} px car with {approach_m:.0f} m of visible approach (best "
                        f"{best_any[0]:.0f} m)")
    return best[1]


def scene_params(row: Mapping, defaults: Mapping) -> dict:
    """Complete params mapping (``crossing, clips, description, scene, calibration``) of one
    sweep row (see the module docstring); ``defaults`` holds the table's shared values
    (``braking_study``, ``noise``, ``duration_s``, ``approach_s``...)."""
    d = copy.deepcopy(dict(defaults))
    r = {**d.get("row_defaults", {}), **dict(row)}
    lanes = 2 if r.get("beside") in ("stop", "traffic") else 1
    w = float(d.get("lane_width_m", 3.5))
    lane_y = -(lanes - 0.5) * w
    bs = {**d["braking_study"], **LAWS[r.get("law", "constant")], **r.get("braking_study", {})}
    # the typical stop (mid-range speed, mean deceleration; 25 % more for build-up and
    # release) in view for approach_s before its onset
    v_mid = float(np.mean(bs["v0_kmh"])) / 3.6
    need = v_mid * float(d.get("approach_s", 2.0)) + 1.25 * v_mid ** 2 / (2 * bs["decel_mean_ms2"])
    dist, x_stop, bh, vis = place(r, lane_y, need)
    gap = float(bs.get("stop_gap_m", 1.0))
    line_x = round(x_stop + DIMS["car"][0] / 2 + gap, 2)
    beside = r.get("beside") or "none"
    if beside == "stop":           # a second study lane: vehicles stop side by side
        bs["lanes"] = [0, 1]
        bs["other_lane_per_min"] = 0.0
    elif beside == "traffic":      # moving traffic passes in the lane beside the stops
        bs["lane"] = 0
        bs["other_lane_per_min"] = float(r.get("beside_per_min", 8.0))
    else:
        bs["other_lane_per_min"] = 0.0
    fps = float(r["fps"])
    scene = {
        "name": r["name"], "seed": int(r["seed"]), "duration_s": 3600.0,
        "fps": fps, "frame_drop_prob": float(r.get("drop", 0.0)),
        "resolution": list(r["resolution"]),
        "camera": {"height_m": float(r["height_m"]), "distance_m": float(dist),
                   "yaw_deg": float(r["yaw_deg"]), "pitch_deg": None,
                   "roll_deg": float(r.get("roll_deg", 0.0)),
                   "focal_px": float(r["focal_px"]), "k1": 0.0},
        "noise": dict(d.get("noise", {})),
        "road": {"length_m": float(d.get("road_length_m", 400.0)), "lanes_per_direction": lanes,
                 "lane_width_m": w, "stop_line_x_m": line_x, "zebra_x_m": round(line_x + 3.5, 2),
                 "cross_x_m": None},
        "occluders": [], "vehicles": [],
        "braking_study": bs,
    }
    scene["duration_s"] = _duration(scene, r["name"])
    desc = (f"stop sweep {r['name']}: camera {r['height_m']} m high, f {r['focal_px']} px, yaw "
            f"{r['yaw_deg']} deg, {r['resolution'][0]}x{r['resolution'][1]} at {fps:g} fps "
            f"({100 * float(r.get('drop', 0)):g} % dropped), car {bh:.0f} px tall at the stop "
            f"({vis:.0f} m of approach in view), { {'stop': 'two lanes stopping side by side', 'traffic': 'traffic passing in the lane beside'}.get(r.get('beside'), 'one lane') }, "
            f"braking law {r.get('law', 'constant')}")
    # the measurement region a user studying these stops would draw: the stopping lanes
    # over the visible approach up to 2 m past the stop line (world metres)
    ys = [-(lanes - 0.5 - k) * w for k in (bs.get("lanes") or [bs.get("lane", 0)])]
    y0, y1 = min(ys) - w / 2 - 0.1, max(ys) + w / 2 + 0.1
    x0, x1 = round(line_x - vis - 5.0, 1), round(line_x + 2.0, 1)
    sections = copy.deepcopy(d.get("sections", {}))
    sections.setdefault("events", {})["region"] = [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
    return {"crossing": r["name"], "clips": ["cam1"], "description": desc, "scene": scene,
            "calibration": {"points_file": "calibration/points.csv", "world": "xy"},
            **sections}


def _duration(scene: Mapping, name: str) -> float:
    """Clip length (s): until the last study vehicle has driven off (its stop + wait + 2 s)."""
    from .scene import Road, build_vehicles
    from .spec import validate_spec

    spec = validate_spec(copy.deepcopy(dict(scene)), f"sweep row {name}")
    vs = [v for v in build_vehicles(spec, Road(spec["road"])) if v.source == "braking_study"]
    end = max(v.meta["t_stop"] + v.meta["wait_s"] for v in vs)
    return float(math.ceil(end + 2.0))

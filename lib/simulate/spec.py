"""Scene spec of the synthetic crossing generator: JSON Schema, defaults, semantic checks.

A spec is either a *bare spec* file (top-level ``name``, ``seed``, ``camera`` ...) or a params
file whose ``scene`` key holds the spec (then ``name`` defaults to the params' ``crossing``).
Every problem is reported as :class:`SpecError` naming the file and the key path, e.g.
``params/x.yaml: scene.vehicles[0].v0_kmh: -5 is less than the minimum of 0``.

The schema lives here (not in ``lib/schemas/``, which holds params *sections* only).
"""
from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any

import yaml
from jsonschema import Draft202012Validator

__all__ = ["SpecError", "StudyOverflow", "SCENE_SCHEMA", "validate_spec", "load_spec",
           "is_params_file"]


class SpecError(ValueError):
    """Invalid scene spec; the message names the file and the key path."""


class StudyOverflow(SpecError):
    """A braking study with more stops than fit in the clip; ``fitted`` = how many fit."""

    def __init__(self, message: str, fitted: int):
        super().__init__(message)
        self.fitted = int(fitted)


def _num(default, desc, **kw):
    return {"type": "number", "default": default, "description": desc, **kw}


def _numn(default, desc, **kw):
    return {"type": ["number", "null"], "default": default, "description": desc, **kw}


VEHICLE_SCHEMA: dict = {
    "type": "object",
    "additionalProperties": False,
    "properties": {
        "id": {"type": ["string", "null"], "default": None, "pattern": r"^[A-Za-z0-9_.-]+$",
               "description": "vehicle id (null = v01, v02, ... in order of the vehicles list, "
                              "then the braking-study vehicles)"},
        "road": {"enum": ["main", "cross"], "default": "main",
                 "description": "main road (along world x) or the cross road (along world y, "
                                "needs road.cross_x_m)"},
        "lane": {"type": "integer", "minimum": 0, "default": 0,
                 "description": "lane index: 0..n-1 travel +x (+y on the cross road), 0 = kerb "
                                "lane; n..2n-1 travel -x (-y), n = kerb lane; n = lanes_per_direction"},
        "cls": {"enum": ["car", "van", "bus"], "default": "car",
                "description": "body type: car 4.6x1.8x1.45 m, van 5.4x2.0x2.3 m, bus 12x2.55x3.1 m"},
        "enter_s": _num(0.0, "scene time (s) at which the vehicle is at s0_m (it appears then)"),
        "s0_m": _num(0.0, "position along the lane at enter_s, m from the lane start "
                          "(footprint centre)", minimum=0),
        "v0_kmh": _num(50.0, "speed at enter_s, km/h (accelerate: target speed)", minimum=0),
        "profile": {"enum": ["constant", "brake", "accelerate", "stop_go"], "default": "constant",
                    "description": "constant | brake (constant deceleration to a stop, optional "
                                   "jerk_ms3 onset ramp) | accelerate (from rest at go_at_s) | "
                                   "stop_go (brake to a stop, wait wait_s, accelerate to v0)"},
        "brake_at_s": _numn(None, "brake/stop_go: scene time (s) of braking onset; null = "
                                  "derived from stop_at_m"),
        "stop_at_m": _numn(None, "brake/stop_go: lane position (m, footprint centre) where the "
                                 "vehicle comes to rest; used when brake_at_s is null", minimum=0),
        "decel_ms2": _num(4.0, "brake/stop_go: deceleration magnitude, m/s^2", exclusiveMinimum=0,
                          maximum=12),
        "jerk_ms3": _numn(None, "brake/stop_go: onset jerk magnitude, m/s^3 (deceleration ramps "
                                "from 0 to decel_ms2); null = step onset", exclusiveMinimum=0),
        "ease_s": _num(0.0, "brake/stop_go: release phase before standstill, s: the "
                            "deceleration falls linearly from decel_ms2 to ease_ratio * "
                            "decel_ms2 over the last ease_s (0 = none)", minimum=0, maximum=10),
        "ease_ratio": _num(0.5, "brake/stop_go: deceleration at standstill as a fraction of "
                                "decel_ms2 when ease_s > 0", minimum=0, maximum=1),
        "accel_ms2": _num(2.0, "accelerate/stop_go: acceleration, m/s^2", exclusiveMinimum=0,
                          maximum=8),
        "go_at_s": _numn(None, "accelerate: scene time (s) the vehicle starts from rest "
                               "(null = enter_s)"),
        "wait_s": _num(2.0, "stop_go: standstill duration, s", minimum=0),
        "gnss": {"type": "boolean", "default": False,
                 "description": "write gnss/<id>.nmea of the roof antenna (20 Hz GGA+RMC)"},
        "antenna_m": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2,
                      "default": [-0.4, 0.0],
                      "description": "roof-antenna offset from the footprint centre, m "
                                     "[along heading (+ forward), across (+ left)]"},
        "color": {"type": ["array", "null"], "items": {"type": "integer", "minimum": 0,
                                                       "maximum": 255},
                  "minItems": 3, "maxItems": 3, "default": None,
                  "description": "body colour [R, G, B] 0-255 (null = seeded random)"},
    },
}

SCENE_SCHEMA: dict = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "scene",
    "type": "object",
    "additionalProperties": False,
    "properties": {
        "name": {"type": ["string", "null"], "default": None, "pattern": r"^[A-Za-z0-9_.-]+$",
                 "description": "scene name = crossing name (null = the params' crossing or the "
                                "spec file stem)"},
        "seed": {"type": "integer", "minimum": 0, "default": 0,
                 "description": "seed of every random draw (colours, noise, study, clicks, GNSS)"},
        "duration_s": _num(12.0, "clip duration, s", exclusiveMinimum=0, maximum=3600),
        "fps": _num(25.0, "nominal frame rate, frames/s (may be fractional, e.g. 29.97)",
                    exclusiveMinimum=0, maximum=240),
        "frame_drop_prob": _num(0.0, "probability that a frame is missing from the file "
                                     "(timestamps keep the true times)", minimum=0, maximum=0.9),
        "frame_dup_prob": _num(0.0, "probability that a frame repeats the previous frame's "
                                    "image (the capture stalled) while its timestamp still "
                                    "advances; frame 0 never repeats; truth/<clip>.timing.csv "
                                    "lists them", minimum=0, maximum=0.9),
        "timestamp_jitter_s": _num(0.0, "sd of Gaussian jitter added to the written frame times "
                                        "(PTS and videos/<clip>.timestamps.csv; frame 0 keeps "
                                        "t = 0), s; truth keeps the true capture times",
                                   minimum=0, maximum=0.1),
        "resolution": {"type": "array", "items": {"type": "integer", "minimum": 16,
                                                  "maximum": 8192},
                       "minItems": 2, "maxItems": 2, "default": [1920, 1080],
                       "description": "[width, height], pixels"},
        "start_utc": {"type": "string", "default": "2026-05-12T08:00:00Z",
                      "description": "UTC time of video t = 0 (ISO 8601); GNSS epochs are "
                                     "start_utc + t + gnss_clock_offset_s"},
        "camera": {
            "type": "object", "additionalProperties": False, "default": {},
            "description": "true pinhole camera",
            "properties": {
                "height_m": _num(12.0, "camera height above the road plane, m"),
                "distance_m": _num(30.0, "horizontal distance from the road centre point "
                                         "(world origin) to the camera, m", minimum=0),
                "yaw_deg": _num(60.0, "angle between the optical axis (horizontal) and the road "
                                      "axis, deg: 0 = looking along +x, 90 = perpendicular "
                                      "(camera on the -y side)", minimum=-180, maximum=180),
                "pitch_deg": _numn(None, "downward tilt of the optical axis, deg; null = aim "
                                         "at the road centre point", minimum=-89, maximum=89),
                "roll_deg": _num(0.0, "roll about the optical axis, deg", minimum=-45,
                                 maximum=45),
                "focal_px": _num(1400.0, "focal length, pixels", exclusiveMinimum=0),
                "k1": _num(0.0, "radial distortion coefficient k1 (OpenCV model on "
                                "normalised coordinates)", minimum=-1, maximum=1),
            },
        },
        "vehicle_model": {
            "enum": ["blocks", "detailed"], "default": "blocks",
            "description": "how vehicles are drawn: blocks = two shaded boxes with wheels and "
                           "lamps (what MOG2 sees is the silhouette; every validated figure so "
                           "far); detailed = a side-profile body with hood and trunk, a "
                           "glasshouse with windscreen, side windows between pillars and rear "
                           "window, lamps, grille, plates, wheel arches, tyres and rims. A "
                           "COCO CNN finds detailed vehicles far more often in a real scene "
                           "(YOLOX-Nano recall 0.38 -> 0.63 composited on a real frame), but "
                           "on the rendered background neither is found: a plain background "
                           "suppresses it"},
        "noise": {
            "type": "object", "additionalProperties": False, "default": {},
            "description": "noise of the rendered image, clicks and GNSS",
            "properties": {
                "sensor_sigma": _num(2.0, "Gaussian sensor noise, 8-bit grey levels", minimum=0),
                "blur_px": _num(0.0, "Gaussian blur sigma, pixels (0 = none)", minimum=0),
                "click_sigma_px": _num(0.5, "control-point click noise, pixels per axis",
                                       minimum=0),
                "gnss_sigma_m": _num(0.015, "GNSS position noise, m per axis (E, N, U)",
                                     minimum=0),
                "gnss_clock_offset_s": _num(0.0, "GNSS time minus video time, s (beyond "
                                                 "start_utc)"),
                "crf": {"type": "integer", "minimum": 0, "maximum": 51, "default": 20,
                        "description": "x264 constant rate factor (compression)"},
            },
        },
        "geodetic_origin": {
            "type": "object", "additionalProperties": False, "default": {},
            "description": "WGS84 position of the world origin (road centre point); the world "
                           "frame is the local ENU frame there (x = east = road axis)",
            "properties": {
                "lat": _num(50.0341, "latitude, deg", minimum=-90, maximum=90),
                "lon": _num(15.7733, "longitude, deg", minimum=-180, maximum=180),
                "h": _num(220.0, "ellipsoidal height, m"),
            },
        },
        "road": {
            "type": "object", "additionalProperties": False, "default": {},
            "description": "road layout (world frame: main road along x centred on y = 0)",
            "properties": {
                "length_m": _num(200.0, "main-road length, m (x from -length/2 to +length/2)",
                                 minimum=20),
                "lanes_per_direction": {"type": "integer", "minimum": 1, "maximum": 4,
                                        "default": 2, "description": "lanes per direction"},
                "lane_width_m": _num(3.5, "lane width, m", minimum=2, maximum=6),
                "sidewalk_m": _num(3.0, "sidewalk width beside each kerb, m", minimum=0),
                "zebra_x_m": _numn(8.0, "x of the zebra-crossing centre, m (null = none)"),
                "stop_line_x_m": _numn(None, "x of the stop line across the +x lanes, m "
                                             "(null = none)"),
                "cross_x_m": _numn(None, "x of the cross-road axis, m (null = no cross road)"),
                "cross_lanes_per_direction": {"type": "integer", "minimum": 1, "maximum": 3,
                                              "default": 1,
                                              "description": "cross-road lanes per direction"},
                "cross_length_m": _num(120.0, "cross-road length, m (y from -l/2 to +l/2)",
                                       minimum=20),
                "n_markers": {"type": "integer", "minimum": 6, "maximum": 40, "default": 10,
                              "description": "number of painted calibration markers"},
            },
        },
        "occluders": {
            "type": "array", "default": [],
            "description": "static occluders",
            "items": {
                "type": "object", "additionalProperties": False,
                "required": ["x", "y"],
                "properties": {
                    "type": {"enum": ["tree"], "default": "tree", "description": "kind"},
                    "x": {"type": "number", "description": "trunk x, m"},
                    "y": {"type": "number", "description": "trunk y, m"},
                    "radius_m": _num(2.5, "crown radius, m", exclusiveMinimum=0, maximum=15),
                    "height_m": _num(6.0, "tree height (top of crown), m", exclusiveMinimum=0,
                                     maximum=40),
                    "trunk_radius_m": _num(0.2, "trunk radius, m", exclusiveMinimum=0),
                },
            },
        },
        "vehicles": {"type": "array", "default": [], "items": VEHICLE_SCHEMA,
                     "description": "explicitly scheduled vehicles"},
        "braking_study": {
            "type": ["object", "null"], "default": None, "additionalProperties": False,
            "description": "n stop_go stops at the stop line with decelerations ~ N(mean, sd)",
            "properties": {
                "n": {"type": "integer", "minimum": 1, "maximum": 500, "default": 30,
                      "description": "number of stops"},
                "decel_mean_ms2": _num(2.89, "mean deceleration, m/s^2", exclusiveMinimum=0),
                "decel_sd_ms2": _num(0.22, "sd of the deceleration, m/s^2", minimum=0),
                "v0_kmh": {"type": "array", "items": {"type": "number", "minimum": 1},
                           "minItems": 2, "maxItems": 2, "default": [40, 60],
                           "description": "approach speed range, km/h (uniform)"},
                "lane": {"type": "integer", "minimum": 0, "default": 0,
                         "description": "approach lane (main road, +x direction)"},
                "lanes": {"type": ["array", "null"], "items": {"type": "integer", "minimum": 0},
                          "minItems": 1, "default": None,
                          "description": "approach lanes (+x); each stop draws one (uniform), "
                                         "so vehicles stop side by side; null = [lane]"},
                "jerk_ms3": {"type": ["array", "null"], "items": {"type": "number",
                                                                  "exclusiveMinimum": 0},
                             "minItems": 2, "maxItems": 2, "default": None,
                             "description": "build-up jerk range, m/s^3 (uniform): the "
                                            "deceleration ramps from 0 to its level; null = "
                                            "step onset"},
                "ease_s": {"type": ["array", "null"], "items": {"type": "number", "minimum": 0},
                           "minItems": 2, "maxItems": 2, "default": None,
                           "description": "release-phase duration range before standstill, s "
                                          "(uniform; see vehicles[].ease_s); null = none"},
                "ease_ratio": {"type": "array", "items": {"type": "number", "minimum": 0,
                                                          "maximum": 1},
                               "minItems": 2, "maxItems": 2, "default": [0.3, 0.7],
                               "description": "deceleration at standstill over the level "
                                              "(uniform) when ease_s is given"},
                "ease_share": _num(1.0, "share of the stops that ease off when ease_s is given",
                                   minimum=0, maximum=1),
                "start_s": _num(0.0, "earliest enter time of the first stop, s"),
                "anchors": {
                    "type": "array", "default": [],
                    "description": "scene times a stop must span: the first stop whose "
                                   "earliest schedule comes within ANCHOR_LOOKAHEAD_S of "
                                   "t_s is delayed so that its standstill (or braking) phase "
                                   "is centred on t_s (e.g. chunk borders)",
                    "items": {
                        "type": "object", "additionalProperties": False, "required": ["t_s"],
                        "properties": {
                            "t_s": {"type": "number", "description": "scene time, s"},
                            "phase": {"enum": ["standstill", "braking"],
                                      "default": "standstill",
                                      "description": "the phase that spans t_s"},
                        },
                    },
                },
                "stop_gap_m": _num(1.0, "front bumper to stop line at rest, m", minimum=0),
                "wait_s": {"type": "array", "items": {"type": "number", "minimum": 0},
                           "minItems": 2, "maxItems": 2, "default": [0.8, 1.5],
                           "description": "standstill range, s (uniform)"},
                "accel_ms2": {"type": "array", "items": {"type": "number", "exclusiveMinimum": 0},
                              "minItems": 2, "maxItems": 2, "default": [2.0, 3.0],
                              "description": "departure acceleration range, m/s^2 (uniform)"},
                "min_gap_m": _num(6.0, "smallest bumper-to-bumper gap to the previous study "
                                       "vehicle at any time, m", minimum=0),
                "cruise_before_s": _num(2.5, "least cruise time on the lane before braking, s",
                                        minimum=0),
                "opposite_per_min": _num(0.0, "constant-speed vehicles per minute in the -x "
                                              "lanes", minimum=0),
                "other_lane_per_min": _num(0.0, "constant-speed vehicles per minute in the "
                                                "other +x lanes", minimum=0),
                "cross_per_min": _num(0.0, "constant-speed vehicles per minute on the cross "
                                           "road (only where they clear the junction)",
                                      minimum=0),
                "traffic_v_kmh": {"type": "array", "items": {"type": "number", "minimum": 1},
                                  "minItems": 2, "maxItems": 2, "default": [35, 55],
                                  "description": "speed range of the other traffic, km/h"},
                "van_share": _num(0.1, "share of vans among the other traffic", minimum=0,
                                  maximum=1),
                "bus_share": _num(0.03, "share of buses among the other traffic", minimum=0,
                                  maximum=1),
            },
        },
    },
}


def _fill(instance: Any, sch: dict) -> Any:
    """Fill schema defaults recursively (objects, arrays of objects)."""
    if isinstance(instance, dict) and "properties" in sch:
        out = dict(instance)
        for k, sub in sch["properties"].items():
            if k not in out and "default" in sub:
                out[k] = copy.deepcopy(sub["default"])
            if k in out:
                out[k] = _fill(out[k], sub)
        return out
    if isinstance(instance, list) and isinstance(sch.get("items"), dict):
        return [_fill(x, sch["items"]) for x in instance]
    return instance


def _path(prefix: str, parts) -> str:
    s = prefix
    for p in parts:
        s += f"[{p}]" if isinstance(p, int) else (f".{p}" if s else str(p))
    return s or "<top level>"


def validate_spec(spec: Any, source: str = "<spec>", prefix: str = "") -> dict:
    """Validate a spec mapping, fill defaults and run the semantic checks.

    Parameters
    ----------
    spec : dict
        Parsed spec.
    source : str
        File name for messages.
    prefix : str
        Key prefix for messages (``"scene"`` when the spec sits in a params file).

    Returns
    -------
    dict
        The spec with every default filled in.

    Raises
    ------
    SpecError
        ``<source>: <key path>: <problem>`` for every problem found.
    """
    if not isinstance(spec, dict):
        raise SpecError(f"{source}: {prefix or '<top level>'}: expected a mapping, got "
                        f"{type(spec).__name__}")
    errs = sorted(Draft202012Validator(SCENE_SCHEMA).iter_errors(spec),
                  key=lambda e: [str(p) for p in e.absolute_path])
    if errs:
        lines = []
        for e in errs:
            msg = e.message
            path = list(e.absolute_path)
            if e.validator == "additionalProperties":
                extra = sorted(set(e.instance) - set(e.schema.get("properties", {})))
                for k in extra:
                    lines.append(f"{source}: {_path(prefix, path + [k])}: unknown key")
                continue
            lines.append(f"{source}: {_path(prefix, path)}: {msg}")
        raise SpecError("invalid scene spec\n  " + "\n  ".join(lines))
    s = _fill(spec, SCENE_SCHEMA)
    _semantic_checks(s, source, prefix)
    return s


def _semantic_checks(s: dict, source: str, prefix: str) -> None:
    def err(path, msg):
        raise SpecError(f"{source}: {_path(prefix, path)}: {msg}")

    cam = s["camera"]
    if cam["height_m"] <= 0:
        err(["camera", "height_m"], f"{cam['height_m']} m puts the camera on or below the "
            "road plane (must be > 0)")
    road = s["road"]
    n = road["lanes_per_direction"]
    if s["road"]["cross_x_m"] is not None and abs(road["cross_x_m"]) > road["length_m"] / 2 - 10:
        err(["road", "cross_x_m"], "cross road outside the main road")
    for i, v in enumerate(s["vehicles"]):
        nl = road["cross_lanes_per_direction"] if v["road"] == "cross" else n
        if v["road"] == "cross" and road["cross_x_m"] is None:
            err(["vehicles", i, "road"], "a cross-road vehicle needs road.cross_x_m")
        if v["lane"] >= 2 * nl:
            err(["vehicles", i, "lane"], f"lane {v['lane']} does not exist ({2 * nl} lanes)")
        if v["profile"] in ("brake", "stop_go"):
            if v["brake_at_s"] is None and v["stop_at_m"] is None:
                err(["vehicles", i, "brake_at_s"], "brake/stop_go needs brake_at_s or stop_at_m")
            if v["brake_at_s"] is not None and v["brake_at_s"] < v["enter_s"]:
                err(["vehicles", i, "brake_at_s"], f"braking onset {v['brake_at_s']} s is "
                    f"before the vehicle enters ({v['enter_s']} s)")
            if v["v0_kmh"] <= 0:
                err(["vehicles", i, "v0_kmh"], "a braking vehicle needs a positive speed")
    bs = s["braking_study"]
    if bs is not None:
        if bs["lane"] >= n:
            err(["braking_study", "lane"], f"lane {bs['lane']} is not a +x lane (0..{n - 1})")
        for k, ln in enumerate(bs["lanes"] or []):
            if ln >= n:
                err(["braking_study", "lanes", k], f"lane {ln} is not a +x lane (0..{n - 1})")
        for key in ("jerk_ms3", "ease_s", "ease_ratio"):
            if bs[key] is not None and bs[key][0] > bs[key][1]:
                err(["braking_study", key], "range must be [low, high]")
        if road["stop_line_x_m"] is None:
            err(["road", "stop_line_x_m"], "a braking_study needs a stop line")
        if bs["v0_kmh"][0] > bs["v0_kmh"][1]:
            err(["braking_study", "v0_kmh"], "range must be [low, high]")
        if bs["cross_per_min"] > 0 and road["cross_x_m"] is None:
            err(["braking_study", "cross_per_min"], "cross traffic needs road.cross_x_m")
        for k, an in enumerate(bs["anchors"]):
            if not 0 < an["t_s"] < s["duration_s"]:
                err(["braking_study", "anchors", k, "t_s"], f"{an['t_s']} s is not inside the "
                    f"clip (0 .. {s['duration_s']} s)")


def is_params_file(data: dict) -> bool:
    """True when ``data`` looks like a params file (has ``crossing`` or ``scene``)."""
    return isinstance(data, dict) and ("crossing" in data or "scene" in data)


def load_spec(path: str | os.PathLike) -> tuple[dict, dict | None]:
    """Read a bare spec or a params file and return ``(spec, params_or_None)``.

    Raises
    ------
    SpecError
        When the file is missing, not YAML, has no ``scene`` (params file) or is invalid.
    """
    from ..params import read_yaml

    data = read_yaml(path, SpecError, "spec file")
    if is_params_file(data):
        if not isinstance(data.get("scene"), dict):
            raise SpecError(f"{path}: scene: a params file needs a scene spec mapping under "
                            "'scene' to be simulated")
        spec = dict(data["scene"])
        if spec.get("name") is None:
            spec["name"] = data.get("crossing")
        if spec.get("name") != data.get("crossing"):
            raise SpecError(f"{path}: scene.name: {spec.get('name')!r} differs from crossing "
                            f"{data.get('crossing')!r}")
        return validate_spec(spec, str(path), "scene"), data
    spec = dict(data)
    if spec.get("name") is None:
        spec["name"] = Path(path).stem
    return validate_spec(spec, str(path), ""), None

"""Synthetic crossing generator: scene spec -> rendered video + exact truth + GNSS + control
points (the raw-data contract of every later stage).

Usage::

    python -m lib.simulate SPEC.yaml --out data/raw/<name> [--force]

``SPEC.yaml`` is a bare spec (top-level ``name, seed, duration_s, ...``) or a params file with
the spec under ``scene``. Output folder (written atomically as a whole: built in a temporary
folder beside it, then renamed; an existing folder is refused unless ``--force``)::

    videos/cam1.mp4               H.264 (libx264, yuv420p), PTS = true frame times (1/90000 s)
    videos/cam1.timestamps.csv    frame,t  (frame = index of the decoded frame in the file)
    truth/cam1.csv                frame,t,vehicle_id,cls,x,y,antenna_x,antenna_y,heading,s,v,a,
                                  x1,y1,x2,y2,visibility,phase
    truth/cam1.timing.csv         frame,slot,t_slot,t_capture,t_written,jitter_s,missing_before,
                                  duplicate  (frame-timing truth, :func:`timing_truth`)
    calibration/points.csv        point_id,u,v,x,y,lat,lon,h  (u,v with click noise)
    calibration/segments.csv      id,kind,u1,v1,u2,v2,length_m,sigma_m,direction,sigma_px
                                  (lane lines along, dash / gap / lane-width lengths; endpoints
                                  with click noise; calibration.source: lines)
    gnss/<vehicle_id>.nmea        20 Hz GGA + RMC of the roof antenna (vehicles with gnss: true)
    scene.yaml                    filled spec + true camera {K, R, t, dist, image_size} + markers
                                  + vehicles (evaluation only)

World frame: the local ENU frame at ``geodetic_origin`` (x = east = main-road axis, y = north,
z up, metres); see :mod:`lib.simulate.scene` for lanes and
:meth:`lib.camera.PinholeCamera.from_spec` for the camera placement (the true pinhole camera,
its projection and road-plane homography are :class:`lib.camera.PinholeCamera`).

Submodules: ``spec`` (schema, validation, :class:`SpecError`), ``kinematics`` (analytic
profiles), ``scene`` (road, lanes, vehicles, braking-study scheduling, markers), ``render``
(OpenCV renderer), ``preview`` (figures for notebook 05), ``shipped`` (writes the shipped
params files), ``sweep`` (the camera-geometry sweep's scenes, evaluation only). The GNSS logs
are written by :func:`lib.gnss.nmea.nmea_sentences` in the format :data:`RECEIVER_NMEA`.
"""
from __future__ import annotations

import datetime as dt
import math
import os
import shutil
import sys
import tempfile
import time
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml

from .. import paths
from ..camera import PinholeCamera
from ..geodesy import LocalFrame
from ..gnss.nmea import NmeaStyle, course_from_heading, nmea_sentences
from . import kinematics
from .render import Renderer
from .scene import DIMS, Road, Vehicle, build_vehicles, choose_markers
from .spec import SCENE_SCHEMA, SpecError, StudyOverflow, load_spec, validate_spec

__all__ = ["SpecError", "SCENE_SCHEMA", "Scene", "build_scene", "load_spec", "validate_spec",
           "simulate", "frame_times", "PinholeCamera", "kinematics", "TRUTH_COLUMNS", "CLIP",
           "VideoWriter", "params_for", "gnss_section", "timing_truth",
           "TIMING_TRUTH_COLUMNS", "StudyOverflow", "study_capacity"]

CLIP = "cam1"
TRUTH_COLUMNS = ["frame", "t", "vehicle_id", "cls", "x", "y", "antenna_x", "antenna_y",
                 "heading", "s", "v", "a", "x1", "y1", "x2", "y2", "visibility", "phase"]
GNSS_RATE_HZ = 20
#: Sentence format of the simulated receiver (20 Hz GGA + RMC, fix quality 4 = RTK fixed, 14
#: satellites): UTC times to the centisecond, speed to 4 and course to 3 decimals, geoid
#: separation 0.0 (so the GGA altitude is the WGS84 ellipsoidal height), DGPS age 1.0 s from
#: station 0000, speed converted with 0.514444444 m/s per knot.
RECEIVER_NMEA = NmeaStyle(time_decimals=2, speed_decimals=4, course_decimals=3,
                          geoid_separation="0.0", dgps_age="1.0", dgps_station="0000",
                          knot_ms=0.514444444)


def frame_times(spec: dict) -> tuple[np.ndarray, np.ndarray]:
    """Nominal frame times ``k / fps`` (s) over ``duration_s`` and the keep mask (frames not
    dropped; frame 0 is never dropped so that t is measured from the first frame)."""
    fps = float(spec["fps"])
    n = int(math.floor(spec["duration_s"] * fps + 1e-9))
    n = max(n, 1)
    t = np.arange(n) / fps
    keep = np.ones(n, bool)
    p = spec["frame_drop_prob"]
    if p > 0:
        keep = np.random.default_rng([spec["seed"], 2]).random(n) >= p
        keep[0] = True
    return t, keep


TIMING_TRUTH_COLUMNS = ["frame", "slot", "t_slot", "t_capture", "t_written", "jitter_s",
                        "missing_before", "duplicate"]


def timing_truth(spec: dict) -> pd.DataFrame:
    """Frame-timing truth of the clip (``truth/<clip>.timing.csv``), one row per frame in the
    file.

    Columns: ``frame`` (index in the file), ``slot`` (index k of the nominal frame slot,
    ``t_slot = k / fps``, s), ``t_capture`` (true capture time of the image the frame shows, s:
    ``t_slot``, or for a repeated frame the capture time of the image it repeats),
    ``t_written`` (time written to the PTS and ``videos/<clip>.timestamps.csv``, s:
    ``t_slot`` + jitter, rounded to the 1/90000 s time base when jittered), ``jitter_s``
    (``t_written - t_slot``), ``missing_before`` (slots dropped between the previous frame
    and this one, ``scene.frame_drop_prob``), ``duplicate`` (the image repeats the previous
    frame's, ``scene.frame_dup_prob``: the capture stalled while the clock ran on).

    Dropped slots come from :func:`frame_times`; repeats from ``default_rng([seed, 10])``,
    jitter from ``default_rng([seed, 11])`` (frame 0 neither repeats nor is jittered, so t is
    measured from it). With both options 0 the written times are the slot times exactly.

    Raises
    ------
    SpecError
        The jitter makes the written times non-increasing (``timestamp_jitter_s`` too large for
        the frame interval).
    """
    t_all, keep = frame_times(spec)
    slot = np.flatnonzero(keep)
    t = t_all[keep]
    n = len(t)
    dup = np.zeros(n, bool)
    p = spec["frame_dup_prob"]
    if p > 0:
        dup = np.random.default_rng([spec["seed"], 10]).random(n) < p
        dup[0] = False
    src = np.where(dup, 0, np.arange(n))
    src = np.maximum.accumulate(src)             # index of the frame whose image is shown
    written = t.copy()
    sig = spec["timestamp_jitter_s"]
    if sig > 0:
        jit = np.random.default_rng([spec["seed"], 11]).normal(0.0, sig, n)
        jit[0] = 0.0
        written = np.round((t + jit) * 90000) / 90000
        if np.any(np.diff(written) <= 0):
            raise SpecError(f"scene.timestamp_jitter_s: {sig} s makes the written frame times "
                            f"non-increasing (frame interval {1 / spec['fps']:.4g} s); use a "
                            "smaller jitter")
    missing = np.diff(slot, prepend=slot[0] - 1) - 1
    return pd.DataFrame({"frame": np.arange(n), "slot": slot, "t_slot": t,
                         "t_capture": t[src], "t_written": written,
                         "jitter_s": written - t, "missing_before": missing,
                         "duplicate": dup})


class Scene:
    """A built scene: camera, road, vehicles, markers and (lazily) the renderer."""

    def __init__(self, spec: dict, source: str = "<spec>", prefix: str = ""):
        self.spec = spec
        self.source = source
        self.camera = PinholeCamera.from_spec(spec["camera"], spec["resolution"])
        self.road = Road(spec["road"])
        self.vehicles: list[Vehicle] = build_vehicles(spec, self.road, source, prefix)
        o = spec["geodetic_origin"]
        self.frame = LocalFrame.enu(o["lat"], o["lon"], o["h"])
        self._renderer: Renderer | None = None
        # markers avoid trees: build a static occluder test from a marker-less renderer
        probe = Renderer(spec, self.camera, self.road, np.zeros((0, 2)))
        smask = probe.static_mask()
        w, h = self.camera.image_size

        def blocked(uv):
            iu = np.clip(uv[:, 0].astype(int), 0, w - 1)
            iv = np.clip(uv[:, 1].astype(int), 0, h - 1)
            r = max(3, int(0.01 * w))
            out = np.zeros(len(uv), bool)
            for du in (-r, 0, r):
                for dv in (-r, 0, r):
                    out |= smask[np.clip(iv + dv, 0, h - 1), np.clip(iu + du, 0, w - 1)]
            return out

        avoid = []
        zx = spec["road"]["zebra_x_m"]
        if zx is not None:
            avoid.append((zx - 2.5, zx + 2.5))
        sx = spec["road"]["stop_line_x_m"]
        if sx is not None:
            avoid.append((sx - 1.0, sx + 1.0))
        try:
            self.markers = choose_markers(self.road, self.camera, spec["road"]["n_markers"],
                                          blocked, avoid)
        except SpecError as exc:
            raise SpecError(f"{source}: {prefix + '.' if prefix else ''}{exc}") from None
        self.marker_uv = self.camera.project(self.markers)
        self._blocked = blocked

    @property
    def renderer(self) -> Renderer:
        if self._renderer is None:
            self._renderer = Renderer(self.spec, self.camera, self.road, self.markers)
        return self._renderer

    def states(self, t: np.ndarray) -> dict[str, dict]:
        """``{vehicle_id: state arrays}`` at times ``t`` (see :meth:`Vehicle.state`)."""
        return {v.vid: v.state(t) for v in self.vehicles}

    def frames(self, t: np.ndarray):
        """Yield ``(k, t_k, frame BGR uint8, truth rows)`` for the given times."""
        st = self.states(t)
        R = self.renderer
        for k, tk in enumerate(t):
            present = [(v, st[v.vid]) for v in self.vehicles if st[v.vid]["present"][k]]
            states = [(v, s["x"][k], s["y"][k], s["heading"][k]) for v, s in present]
            img, boxes = R.render(states)
            rows = []
            for (v, s), b in zip(present, boxes):
                if b is None:
                    continue
                rows.append({"t": float(tk), "vehicle_id": v.vid, "cls": v.cls,
                             "x": s["x"][k], "y": s["y"][k], "antenna_x": s["antenna_x"][k],
                             "antenna_y": s["antenna_y"][k], "heading": s["heading"][k],
                             "s": s["s"][k], "v": s["v"][k], "a": s["a"][k],
                             "x1": b["x1"], "y1": b["y1"], "x2": b["x2"], "y2": b["y2"],
                             "visibility": b["visibility"], "phase": s["phase"][k]})
            yield k, float(tk), img, rows

    def points_table(self, rng: np.random.Generator | None = None) -> pd.DataFrame:
        """Control points: ``point_id,u,v,x,y,lat,lon,h`` (u, v with click noise)."""
        if rng is None:
            rng = np.random.default_rng([self.spec["seed"], 6])
        sig = self.spec["noise"]["click_sigma_px"]
        uv = self.marker_uv + rng.normal(0, sig, self.marker_uv.shape)
        lat, lon, h = self.frame.to_wgs84(self.markers[:, 0], self.markers[:, 1],
                                          np.zeros(len(self.markers)))
        return pd.DataFrame({"point_id": [f"P{i + 1:02d}" for i in range(len(self.markers))],
                             "u": uv[:, 0], "v": uv[:, 1], "x": self.markers[:, 0],
                             "y": self.markers[:, 1], "lat": lat, "lon": lon, "h": h})

    def marking_segments(self) -> list[dict]:
        """The painted markings a user would click for ``calibration.source: lines``, without
        noise: ``[{id, kind, p1, p2 (world (x, y) m), length_m, sigma_m, direction}]``.

        The markings are those :class:`lib.simulate.render.Renderer` paints: edge lines at
        ``y = +-(half - 0.2)``, the double centre line at ``y = +-0.12``, dashed lane
        dividers at ``y = +-k w`` (dashes :data:`DASH_M` long every :data:`DASH_PERIOD_M`),
        cut at the zebra and the junction. A point is clickable (:func:`_clickable`) where it
        projects inside the image (5 % margin, the markers' rule), not under a static
        occluder, and no deeper than ``f LINE_WIDTH_M / 1 px`` (the 0.15 m paint at least a
        pixel wide, as the markers must be 4 px wide). Constraints:

        - ``along``: every line between its first and last clickable painted point;
        - ``length`` (direction along): each fully clickable dash (:data:`DASH_M`) and the gap
          after it (:data:`DASH_PERIOD_M` - :data:`DASH_M`), at most
          :data:`MAX_LENGTHS_PER_LINE` of each per divider, spread near to far;
        - ``length`` (direction along): the dashes counted, from the first fully clickable
          dash's start to the last one's (``k`` periods, sigma ``sqrt(k)`` times
          :data:`LENGTH_SIGMA_M`);
        - ``length`` (direction across): the width between neighbouring lines of one
          carriageway at the centres of up to :data:`MAX_LENGTHS_PER_LINE` dashes;
        - the zebra (when clickable): the two lines through its stripes' ends (``across``),
          its width from the first stripe's edge to the last one's (``length`` across) and
          up to :data:`MAX_LENGTHS_PER_LINE` stripe lengths (``length`` along); the stop
          line (``across``).

        Lengths are the scene's true ones, with the user's stated ``sigma_m``
        (:data:`LENGTH_SIGMA_M`).
        """
        road, cam = self.road, self.camera
        half, n, w = road.half, road.n, road.w
        f = float(cam.K[0, 0])
        max_depth = f * LINE_WIDTH_M / 1.0
        gaps = []
        zx = road.cfg["zebra_x_m"]
        if zx is not None:
            gaps.append((zx - 2.2, zx + 2.2))
        if road.cross_x is not None:
            gaps.append((road.cross_x - road.cross_half - 0.2,
                         road.cross_x + road.cross_half + 0.2))

        def painted_cont(x):
            ok = np.ones(len(x), bool)
            for g0, g1 in gaps:
                ok &= ~((x > g0) & (x < g1))
            return ok

        def clickable(xy):
            return _clickable(cam, xy, max_depth, self._blocked)

        xs = np.arange(-road.length / 2 - 300.0, road.length / 2 + 300.0, 0.25)
        rows: list[dict] = []
        lines = [("edge_r", -half + 0.2), ("centre_r", -0.12), ("centre_l", 0.12),
                 ("edge_l", half - 0.2)]
        divs = [(f"div{'r' if s < 0 else 'l'}{k}", s * k * w) for k in range(1, n) for s in (-1, 1)]
        x0d = -road.length / 2 - 300.0                 # first dash start, as rendered
        for name, y in lines + divs:
            dashed = name.startswith("div")
            if dashed:
                ph = np.mod(xs - x0d, DASH_PERIOD_M)
                paint = (ph >= 0) & (ph <= DASH_M) & painted_cont(xs)
            else:
                paint = painted_cont(xs)
            ok = paint & clickable(np.column_stack([xs, np.full(len(xs), y)]))
            if ok.sum() < 2:
                continue
            xa, xb = xs[ok].min(), xs[ok].max()
            if xb - xa < 2 * DASH_PERIOD_M:
                continue
            rows.append({"id": name, "kind": "along", "p1": (xa, y), "p2": (xb, y),
                         "length_m": None, "sigma_m": None, "direction": "none"})
            if not dashed:
                continue
            starts = x0d + DASH_PERIOD_M * np.arange(
                np.ceil((xa - x0d) / DASH_PERIOD_M), np.floor((xb - x0d) / DASH_PERIOD_M) + 1)
            full = [x for x in starts if clickable(np.array([[x, y], [x + DASH_M, y]])).all()
                    and painted_cont(np.array([x, x + DASH_M])).all()]
            if len(full) >= 3:
                # the dashes counted: from the first clickable dash's start to the last one's,
                # k periods (the stated sigma of one period, independent per period)
                k = int(round((full[-1] - full[0]) / DASH_PERIOD_M))
                rows.append({"id": f"{name}_run", "kind": "length", "p1": (full[0], y),
                             "p2": (full[-1], y), "length_m": k * DASH_PERIOD_M,
                             "sigma_m": LENGTH_SIGMA_M * np.sqrt(k), "direction": "along"})
            pick = _spread(full, MAX_LENGTHS_PER_LINE)
            for j, x in enumerate(pick):
                rows.append({"id": f"{name}_dash{j}", "kind": "length", "p1": (x, y),
                             "p2": (x + DASH_M, y), "length_m": DASH_M, "sigma_m": LENGTH_SIGMA_M,
                             "direction": "along"})
                x2 = x + DASH_PERIOD_M
                if clickable(np.array([[x + DASH_M, y], [x2, y]])).all() and \
                        painted_cont(np.array([x + DASH_M, x2])).all():
                    rows.append({"id": f"{name}_gap{j}", "kind": "length",
                                 "p1": (x + DASH_M, y), "p2": (x2, y),
                                 "length_m": DASH_PERIOD_M - DASH_M, "sigma_m": LENGTH_SIGMA_M,
                                 "direction": "along"})
        # the zebra: its stripes (ZEBRA_STRIPE_M across every ZEBRA_PERIOD_M, ZEBRA_LENGTH_M
        # along) end on two across lines; each stripe's length, and the width from the first
        # stripe's edge to the last one's (the stripes counted) are known
        if zx is not None:
            yk = [-half + 0.25]
            while yk[-1] + ZEBRA_PERIOD_M + ZEBRA_STRIPE_M <= half - 0.2:
                yk.append(yk[-1] + ZEBRA_PERIOD_M)
            ya, yb = yk[0], yk[-1] + ZEBRA_STRIPE_M
            for tag, xe in (("near", zx - ZEBRA_LENGTH_M / 2), ("far", zx + ZEBRA_LENGTH_M / 2)):
                ends = [y for y in (ya, yb) if clickable(np.array([[xe, y]]))[0]]
                if len(ends) == 2:
                    rows.append({"id": f"zebra_{tag}", "kind": "across", "p1": (xe, ya),
                                 "p2": (xe, yb), "length_m": None, "sigma_m": None,
                                 "direction": "none"})
                    if tag == "near":
                        rows.append({"id": "zebra_width", "kind": "length", "p1": (xe, ya),
                                     "p2": (xe, yb), "length_m": round(yb - ya, 6),
                                     "sigma_m": LENGTH_SIGMA_M, "direction": "across"})
            ok = [y + ZEBRA_STRIPE_M / 2 for y in yk
                  if clickable(np.array([[zx - ZEBRA_LENGTH_M / 2, y + ZEBRA_STRIPE_M / 2],
                                         [zx + ZEBRA_LENGTH_M / 2, y + ZEBRA_STRIPE_M / 2]])).all()]
            for j, y in enumerate(_spread(ok, MAX_LENGTHS_PER_LINE)):
                rows.append({"id": f"zebra_stripe{j}", "kind": "length",
                             "p1": (zx - ZEBRA_LENGTH_M / 2, y), "p2": (zx + ZEBRA_LENGTH_M / 2, y),
                             "length_m": ZEBRA_LENGTH_M, "sigma_m": LENGTH_SIGMA_M,
                             "direction": "along"})
        sx = road.cfg["stop_line_x_m"]
        if sx is not None:
            a, b = (sx, -half + 0.2), (sx, -0.2)
            if clickable(np.array([a, b])).all():
                rows.append({"id": "stop_line", "kind": "across", "p1": a, "p2": b,
                             "length_m": None, "sigma_m": None, "direction": "none"})
        # lane widths between neighbouring lines of each carriageway, at dash centres (where
        # every line is painted)
        ys = sorted([y for _, y in lines] + [y for _, y in divs])
        pairs = [(a, b) for a, b in zip(ys[:-1], ys[1:]) if not (a < 0 < b)]   # not across the centre
        centres = x0d + DASH_PERIOD_M * np.arange(int(np.ceil((road.length + 600) / DASH_PERIOD_M))) \
            + DASH_M / 2
        if n == 1:
            centres = xs[::12]
        centres = centres[painted_cont(centres)]
        for a, b in pairs:
            ok = [x for x in centres if clickable(np.array([[x, a], [x, b]])).all()]
            for j, x in enumerate(_spread(ok, MAX_LENGTHS_PER_LINE)):
                rows.append({"id": f"width{a:+.2f}_{b:+.2f}_{j}", "kind": "length", "p1": (x, a),
                             "p2": (x, b), "length_m": round(b - a, 6), "sigma_m": LENGTH_SIGMA_M,
                             "direction": "across"})
        return rows

    def segments_table(self, rng: np.random.Generator | None = None) -> pd.DataFrame:
        """``calibration/segments.csv`` (:mod:`lib.calibration.lines`): the
        :meth:`marking_segments` with their endpoints projected through the true camera
        (lens distortion included) plus the click noise of :meth:`points_table`
        (``noise.click_sigma_px`` per axis; generator ``default_rng([seed, 8])``), clipped to
        the image; ``sigma_px`` = that click sigma; segments shorter than
        :data:`MIN_SEGMENT_PX` in the image are left out. With lens distortion (``camera.k1``) the
        lines (``along`` / ``across``) bend in the image and are written as polylines: the
        ``points`` column holds :data:`POLYLINE_POINTS` - 2 more clicks between the
        endpoints, evenly spaced along the imaged line (``u v; u v; ...``)."""
        if rng is None:
            rng = np.random.default_rng([self.spec["seed"], 8])
        sig = float(self.spec["noise"]["click_sigma_px"])
        cam = self.camera
        w, h = cam.image_size
        out = []
        for r in self.marking_segments():
            a, b = np.asarray(r["p1"], float), np.asarray(r["p2"], float)
            if cam.k1 and r["kind"] in ("along", "across"):
                t = np.linspace(0.0, 1.0, 401)
                q = cam.project(a + t[:, None] * (b - a))
                arc = np.r_[0.0, np.cumsum(np.hypot(*np.diff(q, axis=0).T))]
                tk = np.interp(np.linspace(0.0, arc[-1], POLYLINE_POINTS), arc, t)
                uv = cam.project(a + tk[:, None] * (b - a))
            else:
                uv = cam.project(np.array([a, b]))
            if np.hypot(*(uv[-1] - uv[0])) < MIN_SEGMENT_PX:      # too short to click
                continue
            uv = np.clip(uv + rng.normal(0, sig, uv.shape), 0, [w, h])
            pts = "; ".join(f"{u:.3f} {v:.3f}" for u, v in uv[1:-1])
            out.append({"id": r["id"], "kind": r["kind"], "u1": uv[0, 0], "v1": uv[0, 1],
                        "u2": uv[-1, 0], "v2": uv[-1, 1], "length_m": r["length_m"],
                        "sigma_m": r["sigma_m"], "direction": r["direction"],
                        "sigma_px": sig if sig > 0 else None, "points": pts})
        cols = ["id", "kind", "u1", "v1", "u2", "v2", "length_m", "sigma_m", "direction",
                "sigma_px"]
        df = pd.DataFrame(out, columns=cols + ["points"])
        return df if cam.k1 else df[cols]

    def start_utc(self) -> dt.datetime:
        s = self.spec["start_utc"].replace("Z", "+00:00")
        t = dt.datetime.fromisoformat(s)
        if t.tzinfo is None:
            t = t.replace(tzinfo=dt.timezone.utc)
        return t.astimezone(dt.timezone.utc)

    def gnss_lines(self, veh: Vehicle, rng: np.random.Generator) -> list[str]:
        """NMEA sentences (GGA + RMC at 20 Hz) of a vehicle's roof antenna over its time on
        the road (clipped to [-30 s, duration + 30 s] of video time)."""
        off = self.spec["noise"]["gnss_clock_offset_s"]
        sig = self.spec["noise"]["gnss_sigma_m"]
        dur = self.spec["duration_s"]
        t0 = max(veh.motion.t_enter, -30.0)
        t1 = min(veh.t_exit(), dur + 30.0)
        k0 = math.ceil((t0 + off) * GNSS_RATE_HZ - 1e-9)
        k1 = math.floor((t1 + off) * GNSS_RATE_HZ + 1e-9)
        ks = np.arange(k0, k1 + 1)
        u = ks / GNSS_RATE_HZ              # GNSS (UTC) seconds since start_utc
        tv = u - off                        # video time of each epoch
        st = veh.state(tv)
        n = len(tv)
        ex, ey, ez = (rng.normal(0, sig, n) for _ in range(3))
        z = np.full(n, veh.dims[2]) + ez
        lat, lon, h = self.frame.to_wgs84(st["antenna_x"] + ex, st["antenna_y"] + ey, z)
        course = [course_from_heading(hd) for hd in st["heading"]]
        return nmea_sentences(self.start_utc().timestamp() + u, lat, lon, h, speed_ms=st["v"],
                              course_deg=course, n_sats=14, style=RECEIVER_NMEA)

    def scene_dict(self, n_frames: int, n_kept: int) -> dict:
        """Content of scene.yaml (evaluation only)."""
        vs = []
        for v in self.vehicles:
            m = v.motion
            vs.append({"id": v.vid, "cls": v.cls, "dims_m": list(v.dims), "road": v.lane.road,
                       "lane": int(v.lane.index), "source": v.source, "gnss": bool(v.gnss),
                       "antenna_m": list(v.antenna), "antenna_height_m": float(v.dims[2]),
                       "color_bgr": list(v.color), "t_enter": float(m.t_enter),
                       "segments": [{"t0": float(a), "s0": float(b), "v0": float(c),
                                     "a0": float(d), "jerk": float(e), "phase": f}
                                    for a, b, c, d, e, f in zip(m.t0, m.s0, m.v0, m.a0, m.j,
                                                                m.phase)],
                       "lane_p0": v.lane.p0.tolist(), "lane_dir": v.lane.d.tolist(),
                       "lane_length_m": float(v.lane.length),
                       **{k: (float(x) if isinstance(x, (float, np.floating)) else x)
                          for k, x in v.meta.items()}})
        return {
            "note": "simulator truth for evaluation only; no stage may read it to do its job",
            "spec": self.spec,
            "camera": self.camera.to_dict(),
            "world_frame": self.frame.to_dict(),
            "markers": [{"point_id": f"P{i + 1:02d}", "x": float(p[0]), "y": float(p[1]),
                         "u": float(q[0]), "v": float(q[1])}
                        for i, (p, q) in enumerate(zip(self.markers, self.marker_uv))],
            "homography_world_to_image": self.camera.homography().tolist(),
            "vehicles": vs,
            "frames": {"nominal": int(n_frames), "kept": int(n_kept),
                       "fps": float(self.spec["fps"])},
            "gnss": {"rate_hz": GNSS_RATE_HZ, "start_utc": self.spec["start_utc"],
                     "clock_offset_s": float(self.spec["noise"]["gnss_clock_offset_s"]),
                     "clock_offset_meaning": "NMEA UTC = start_utc + video t + clock_offset_s",
                     "geoid_separation_m": 0.0},
        }


#: Painted line width (m) and the dashed dividers' dash length and period (m), as
#: :class:`lib.simulate.render.Renderer` paints them.
LINE_WIDTH_M = 0.15
DASH_M = 3.0
DASH_PERIOD_M = 9.0
#: The zebra's stripes as painted: ZEBRA_STRIPE_M wide across every ZEBRA_PERIOD_M,
#: ZEBRA_LENGTH_M long along the road (m).
ZEBRA_STRIPE_M = 0.5
ZEBRA_PERIOD_M = 1.0
ZEBRA_LENGTH_M = 4.0
#: 1-sigma (m) a user states for a known marking length (dash, gap, lane width).
LENGTH_SIGMA_M = 0.05
#: Shortest segment written (image px between its endpoints, before the click noise).
MIN_SEGMENT_PX = 3.0
#: Clicks per line (endpoints included) of a polyline when the lens distorts.
POLYLINE_POINTS = 8
#: Most dash / gap / width lengths written per line.
MAX_LENGTHS_PER_LINE = 4


def _clickable(cam: PinholeCamera, xy: np.ndarray, max_depth: float, blocked=None) -> np.ndarray:
    """Road points (N, 2) m a user can click: in front of the camera and at most
    ``max_depth`` m deep, imaged inside the frame with the markers' 5 % margin, not under a
    static occluder (``blocked(uv)``)."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    X = np.column_stack([xy, np.zeros(len(xy))])
    uv = cam.project(X)
    w, h = cam.image_size
    ok = np.isfinite(uv).all(1)
    ok &= cam.depth(X) < max_depth
    mx, my = 0.05 * w, 0.05 * h
    with np.errstate(invalid="ignore"):
        ok &= (uv[:, 0] > mx) & (uv[:, 0] < w - mx) & (uv[:, 1] > my) & (uv[:, 1] < h - my)
    if blocked is not None and ok.any():
        ok[ok] &= ~blocked(uv[ok])
    return ok


def _spread(vals, k: int) -> list:
    """At most ``k`` of the sorted values, evenly spread from the first to the last."""
    vals = sorted(vals)
    if len(vals) <= k:
        return vals
    idx = np.unique(np.round(np.linspace(0, len(vals) - 1, k)).astype(int))
    return [vals[i] for i in idx]


def build_scene(spec: dict | str | os.PathLike, source: str | None = None) -> Scene:
    """Build a :class:`Scene` from a spec dict (validated here) or a spec/params file."""
    if isinstance(spec, (str, os.PathLike)):
        s, params = load_spec(spec)
        return Scene(s, str(spec), "scene" if params else "")
    s = validate_spec(spec, source or "<spec>")
    return Scene(s, source or "<spec>")


def study_capacity(spec: dict, source: str = "<spec>") -> int:
    """How many stops of the spec's ``braking_study`` fit in its clip.

    The study is scheduled with the schema's largest ``n``; the stops before the first that
    would end less than 0.5 s before ``duration_s`` fit. A stop's draws and schedule do not
    depend on ``n``, so the spec with ``n`` set to the result keeps the same stops.

    Parameters
    ----------
    spec : dict
        Bare scene spec (not validated yet) with a ``braking_study``.
    source : str
        Name in error messages.

    Returns
    -------
    int
        The number of stops that fit (at most the schema's maximum of ``n``).

    Raises
    ------
    SpecError
        When the spec is invalid or an anchor cannot be spanned.
    """
    s = dict(spec)
    n_max = SCENE_SCHEMA["properties"]["braking_study"]["properties"]["n"]["maximum"]
    s["braking_study"] = {**(spec.get("braking_study") or {}), "n": n_max}
    s = validate_spec(s, source)
    try:
        build_vehicles(s, Road(s["road"]), source)
    except StudyOverflow as exc:
        return exc.fitted
    return n_max


class VideoWriter:
    """H.264 writer (PyAV, libx264, yuv420p) with PTS = true frame times (time base 1/90000).

    x264 runs single-threaded by default: its threaded modes (sliced/frame threads with
    lookahead threads) were observed to give run-to-run different bitstreams, which breaks the
    "same spec + seed -> identical frames" guarantee; on 2 busy cores it is no slower.
    """

    def __init__(self, path: Path, size, fps: float, crf: int = 20, preset: str = "veryfast",
                 threads: int = 1, x264_params: str | None = None):
        import av
        import cv2

        self._cv2 = cv2
        self.path = path
        self.c = av.open(str(path), "w", format="mp4")
        rate = Fraction(fps).limit_denominator(1001)
        self.s = self.c.add_stream("libx264", rate=rate)
        self.s.width, self.s.height = int(size[0]), int(size[1])
        self.s.pix_fmt = "yuv420p"
        self.tb = Fraction(1, 90000)
        self.s.codec_context.time_base = self.tb
        self.s.time_base = self.tb
        opts = {"crf": str(crf), "preset": preset}
        if x264_params is None:
            x264_params = os.environ.get("SIM_X264_PARAMS", "")
        if x264_params:
            opts["x264-params"] = x264_params
        self.s.options = opts
        self.s.codec_context.thread_count = threads
        self._av = av

    def write(self, img: np.ndarray, t: float) -> None:
        yuv = self._cv2.cvtColor(img, self._cv2.COLOR_BGR2YUV_I420)
        f = self._av.VideoFrame.from_ndarray(yuv, format="yuv420p")
        f.pts = int(round(t * 90000))
        f.time_base = self.tb
        for p in self.s.encode(f):
            self.c.mux(p)

    def close(self) -> None:
        for p in self.s.encode():
            self.c.mux(p)
        self.c.close()


def _yaml_dump(obj: Any) -> str:
    def conv(o):
        if isinstance(o, dict):
            return {str(k): conv(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [conv(v) for v in o]
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return conv(o.tolist())
        return o
    return yaml.safe_dump(conv(obj), sort_keys=False, default_flow_style=None, width=100)


def params_for(spec_raw: dict, name: str, scene: "Scene | None" = None) -> dict:
    """A ready-to-run params mapping for a simulated crossing: ``crossing, clips, scene,
    calibration`` and, when ``lib/schemas/gnss.json`` exists and the scene has GNSS cars,
    ``gnss: {files, video_start_utc, lever_arm}``."""
    p: dict[str, Any] = {"crossing": name, "clips": [CLIP],
                         "description": f"synthetic scene {name} (lib.simulate)",
                         "scene": spec_raw,
                         "calibration": {"points_file": "calibration/points.csv", "world": "xy"}}
    p.update(gnss_section(scene.spec if scene else validate_spec(dict(spec_raw)),
                          scene.vehicles if scene else None))
    return p


def gnss_section(spec: dict, vehicles: list | None = None) -> dict:
    """``{"gnss": {...}}`` for a spec with GNSS cars (empty when none or no gnss schema)."""
    gn = Path(__file__).resolve().parents[1] / "schemas" / "gnss.json"
    if not gn.is_file():
        return {}
    import json

    props = json.loads(gn.read_text()).get("properties", {})
    if vehicles is None:
        vehicles = build_vehicles(spec, Road(spec["road"]))
    cars = [v for v in vehicles if v.gnss]
    if not cars:
        return {}
    g: dict[str, Any] = {}
    if "files" in props:
        g["files"] = [f"gnss/{v.vid}.nmea" for v in cars]
    if "video_start_utc" in props:
        g["video_start_utc"] = spec["start_utc"]
    if "lever_arm" in props:
        g["lever_arm"] = {"along_m": float(cars[0].antenna[0]),
                          "across_m": float(cars[0].antenna[1])}
    return {"gnss": g}


def simulate(spec: dict | str | os.PathLike, out: str | os.PathLike | None = None,
             force: bool = False, write_params: bool | str | os.PathLike = True,
             verbose: bool = False) -> Path:
    """Render a scene and write its raw folder.

    Parameters
    ----------
    spec : dict or path
        Spec mapping (bare) or a bare-spec / params YAML file.
    out : path, optional
        Raw folder to create (default ``data/raw/<name>``).
    force : bool
        Replace an existing raw folder.
    write_params : bool or path
        For a bare spec, write ``params/<name>.yaml`` (or the given path) when absent.
    verbose : bool
        Print progress and timing to stderr.

    Returns
    -------
    Path
        The raw folder.
    """
    t_start = time.perf_counter()
    raw_spec, params = None, None
    if isinstance(spec, (str, os.PathLike)):
        src = str(spec)
        with open(spec, encoding="utf-8") as f:
            raw = yaml.safe_load(f) or {}
        s, params = load_spec(spec)
        raw_spec = dict(raw["scene"]) if params else dict(raw)
        sc = Scene(s, src, "scene" if params else "")
    else:
        raw_spec = dict(spec)
        sc = build_scene(spec)
    name = sc.spec["name"]
    raw_spec["name"] = name
    out = Path(out) if out is not None else paths.raw_dir(name)
    if out.is_dir() and not any(f.is_file() or f.is_symlink() for f in out.rglob("*")):
        # a folder holding no file (e.g. the output folders Snakemake creates before the
        # simulate rule runs) holds no raw data
        shutil.rmtree(out)
    if out.exists() and not force:
        raise FileExistsError(f"{out}: raw folder exists; raw data is immutable (use --force "
                              "to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        _write_raw(sc, tmp, verbose)
        if out.exists():
            old = out.parent / f".{out.name}.old-{os.getpid()}"
            os.rename(out, old)
            os.rename(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if params is None and write_params:
        pf = paths.params_file(name) if write_params is True else Path(write_params)
        if not pf.exists():
            from ..provenance import write_text

            write_text(pf, "# written by lib.simulate from a bare spec; edit freely\n"
                       + _yaml_dump(params_for(raw_spec, name, sc)))
    if verbose:
        print(f"lib.simulate: {name}: wrote {out} in {time.perf_counter() - t_start:.1f} s",
              file=sys.stderr)
    return out


def _write_raw(sc: Scene, d: Path, verbose: bool = False) -> None:
    spec = sc.spec
    for sub in ("videos", "truth", "calibration", "gnss"):
        (d / sub).mkdir(parents=True, exist_ok=True)
    t_all, keep = frame_times(spec)
    timing = timing_truth(spec)
    t = timing["t_written"].to_numpy()
    dup = timing["duplicate"].to_numpy()
    vw = VideoWriter(d / "videos" / f"{CLIP}.mp4", spec["resolution"], spec["fps"],
                     spec["noise"]["crf"])
    rows: list[dict] = []
    t0 = time.perf_counter()
    prev = None
    try:
        for k, tk, img, fr in sc.frames(timing["t_capture"].to_numpy()):
            if dup[k]:
                img = prev                       # the capture stalled: the same image again
            prev = img
            vw.write(img, t[k])
            for r in fr:
                r["frame"] = k
            rows.extend(fr)
            if verbose and k % 250 == 0:
                print(f"  frame {k}/{len(t)} ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    finally:
        vw.close()
    pd.DataFrame({"frame": np.arange(len(t)), "t": t}).to_csv(
        d / "videos" / f"{CLIP}.timestamps.csv", index=False)
    truth = pd.DataFrame(rows, columns=TRUTH_COLUMNS)
    truth = truth.astype({"frame": "int64"})
    truth.to_csv(d / "truth" / f"{CLIP}.csv", index=False)
    timing.to_csv(d / "truth" / f"{CLIP}.timing.csv", index=False)
    sc.points_table().to_csv(d / "calibration" / "points.csv", index=False)
    sc.segments_table().to_csv(d / "calibration" / "segments.csv", index=False)
    grng = np.random.default_rng([spec["seed"], 7])
    for v in sc.vehicles:
        if v.gnss:
            lines = sc.gnss_lines(v, grng)
            with open(d / "gnss" / f"{v.vid}.nmea", "w", encoding="ascii", newline="") as f:
                f.write("\r\n".join(lines) + "\r\n")
    with open(d / "scene.yaml", "w", encoding="utf-8") as f:
        f.write(_yaml_dump(sc.scene_dict(len(t_all), len(t))))

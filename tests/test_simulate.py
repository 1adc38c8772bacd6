"""Tests of the synthetic crossing generator (lib.simulate), scene spec, render,
truth and determinism on small scenes (320x180, a few seconds)."""
from __future__ import annotations

import copy
import datetime as dt

import cv2
import numpy as np
import pandas as pd
import pytest
import yaml

from lib import simulate
from lib.geodesy import LocalFrame
from lib.simulate import SpecError, build_scene, kinematics as kin, validate_spec

SMALL = {
    "name": "t-small", "seed": 5, "duration_s": 3.0, "fps": 25, "resolution": [320, 180],
    "camera": {"height_m": 15, "distance_m": 25, "yaw_deg": 60, "focal_px": 200},
    "noise": {"sensor_sigma": 1.0, "gnss_sigma_m": 0.015, "gnss_clock_offset_s": 0.5},
    "occluders": [{"x": 40.0, "y": 16.0, "radius_m": 2.0, "height_m": 5.0}],
    "vehicles": [
        {"lane": 0, "enter_s": 0.0, "s0_m": 85.0, "v0_kmh": 36, "profile": "brake",
         "brake_at_s": 0.5, "decel_ms2": 5.0, "gnss": True},
        {"lane": 2, "enter_s": 0.0, "s0_m": 95.0, "v0_kmh": 30, "profile": "constant",
         "cls": "van", "gnss": True},
    ],
}


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "raw" / "t-small"
    simulate.simulate(copy.deepcopy(SMALL), out, write_params=False)
    return out


# -- geometry ----------------------------------------------------------------------------

def _dlt(src, dst):
    """Normalised DLT homography src -> dst (Hartley)."""
    def norm(p):
        c = p.mean(0)
        s = np.sqrt(2) / np.mean(np.linalg.norm(p - c, axis=1))
        return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1]])
    Ts, Td = norm(src), norm(dst)
    a = np.column_stack([src, np.ones(len(src))]) @ Ts.T
    b = np.column_stack([dst, np.ones(len(dst))]) @ Td.T
    rows = []
    for (x, y, _), (u, v, _) in zip(a, b):
        rows.append([-x, -y, -1, 0, 0, 0, u * x, u * y, u])
        rows.append([0, 0, 0, -x, -y, -1, v * x, v * y, v])
    H = np.linalg.svd(np.array(rows))[2][-1].reshape(3, 3)
    H = np.linalg.inv(Td) @ H @ Ts
    return H / H[2, 2]


def test_markers_project_exactly_and_homography_maps_footprints(raw):
    sc = yaml.safe_load((raw / "scene.yaml").read_text())
    K, R, t = (np.array(sc["camera"][k]) for k in ("K", "R", "t"))
    mk = pd.DataFrame(sc["markers"])
    assert len(mk) >= 6
    X = np.column_stack([mk.x, mk.y, np.zeros(len(mk))])
    p = (X @ R.T + t) @ K.T
    uv = p[:, :2] / p[:, 2:]
    assert np.abs(uv - mk[["u", "v"]].to_numpy()).max() < 1e-6
    w, h = sc["camera"]["image_size"]
    assert ((uv > 0) & (uv < [w, h])).all()
    # well spread, not collinear
    c = uv - uv.mean(0)
    sv = np.linalg.svd(c, compute_uv=False)
    assert sv[1] / sv[0] > 0.2
    # noisy clicks in points.csv: within 5 sigma of the true projection
    pts = pd.read_csv(raw / "calibration" / "points.csv")
    assert list(pts.columns) == ["point_id", "u", "v", "x", "y", "lat", "lon", "h"]
    err = pts[["u", "v"]].to_numpy() - uv
    assert np.abs(err).max() < 5 * 0.5 and np.abs(err).max() > 0
    # homography fitted to the noise-free points maps footprint centres to truth
    H = _dlt(uv, X[:, :2])
    tr = pd.read_csv(raw / "truth" / "cam1.csv")
    g = tr[["x", "y"]].to_numpy()
    Hw2i = np.array(sc["homography_world_to_image"])
    q = np.column_stack([g, np.ones(len(g))]) @ Hw2i.T
    uv_f = q[:, :2] / q[:, 2:]
    r = np.column_stack([uv_f, np.ones(len(g))]) @ H.T
    assert np.abs(r[:, :2] / r[:, 2:] - g).max() < 1e-6
    # lat/lon of the points agree with the ENU frame
    o = sc["spec"]["geodetic_origin"]
    x, y, _ = LocalFrame.enu(o["lat"], o["lon"], o["h"]).from_wgs84(pts.lat, pts.lon, pts.h)
    assert np.abs(x - pts.x).max() < 1e-6 and np.abs(y - pts.y).max() < 1e-6


def test_camera_project_matches_homography_and_distortion():
    s = validate_spec({"camera": {"height_m": 10, "distance_m": 20, "yaw_deg": 30,
                                  "focal_px": 900, "k1": -0.1}, "resolution": [640, 360]})
    cam = simulate.PinholeCamera.from_spec(s["camera"], s["resolution"])
    X = np.array([[0.0, 0, 0], [5, -3, 0], [-4, 2, 0]])
    H = cam.homography()
    q = np.column_stack([X[:, :2], np.ones(3)]) @ H.T
    assert np.allclose(q[:, :2] / q[:, 2:], cam.project(X, distort=False), atol=1e-9)
    # the origin is on the optical axis (pitch null aims at the road centre)
    assert np.allclose(cam.project(X[:1]), [[320, 180]], atol=1e-9)
    # distortion agrees with OpenCV's model
    rv, _ = cv2.Rodrigues(cam.R)
    uv_cv, _ = cv2.projectPoints(X, rv, cam.t, cam.K, np.array(cam.dist))
    assert np.abs(uv_cv.reshape(-1, 2) - cam.project(X)).max() < 1e-6
    assert np.allclose(cam.image_to_world(cam.project(X, distort=False)), X[:, :2], atol=1e-9)


# -- truth self-consistency ---------------------------------------------------------------

def _d4(f, t, h=1e-3):
    return (f(t - 2 * h) - 8 * f(t - h) + 8 * f(t + h) - f(t + 2 * h)) / (12 * h)


@pytest.mark.parametrize("m", [
    kin.constant(0.0, 3.0, 13.9),
    kin.brake(0.0, 0.0, 22.2, 1.0, 7.649),
    kin.brake(0.0, 0.0, 13.9, 1.0, 4.0, J=8.0),
    kin.stop_go(0.0, 0.0, 12.0, 0.5, 3.0, 1.0, 2.0, J=10.0),
    kin.accelerate(0.0, 0.0, 1.0, 2.5, 13.9),
])
def test_truth_v_and_a_are_derivatives(m):
    t = np.linspace(0.01, 9.99, 2001)
    bp = m.breakpoints
    t = t[np.min(np.abs(t[:, None] - bp[None, :]), axis=1) > 0.01]
    s, v, a, _ = m.evaluate(t)
    assert np.abs(_d4(lambda x: m.evaluate(x)[0], t) - v).max() < 1e-9
    assert np.abs(_d4(lambda x: m.evaluate(x)[1], t) - a).max() < 1e-9
    # continuity of s and v at the breakpoints
    for b in bp[1:]:
        lo, hi = m.evaluate(np.array([b - 1e-9, b + 1e-9]))[:2]
        assert abs(lo[1] - lo[0]) < 1e-6 and abs(hi[1] - hi[0]) < 1e-6


def test_braking_stops_where_v0_squared_over_2a_predicts(raw):
    v0, D = 36 / 3.6, 4.0
    m = kin.brake(0.0, 10.0, v0, 2.0, D)
    s_end = m.evaluate(np.array([100.0]))[0][0]
    assert abs((s_end - (10.0 + v0 * 2.0)) - v0 ** 2 / (2 * D)) < 1e-9
    assert abs(kin.braking_distance(v0, D) - v0 ** 2 / (2 * D)) < 1e-12
    # the same in the written truth: v01 brakes at 0.5 s from 10 m/s at 5 m/s^2
    D = 5.0
    tr = pd.read_csv(raw / "truth" / "cam1.csv")
    v1 = tr[tr.vehicle_id == "v01"].sort_values("t")
    on = v1[v1.t <= 0.5 + 1e-12].iloc[-1]
    stopped = v1[v1.phase == "stopped"]
    assert len(stopped) > 0
    s_on = on.s + v0 * (0.5 - on.t)
    assert abs(stopped.s.iloc[0] - s_on - v0 ** 2 / (2 * D)) < 1e-9
    assert (stopped.v == 0).all() and (stopped.a == 0).all()
    assert set(v1.phase) == {"cruise", "brake", "stopped"}
    brk = v1[v1.phase == "brake"]
    assert np.allclose(brk.a, -D) and np.allclose(np.diff(brk.v), -D * 0.04, atol=1e-9)


@pytest.mark.parametrize("v0, D, J", [(13.9, 4.0, 8.0), (22.2, 7.649, 20.0), (2.0, 6.0, 2.0)])
def test_jerk_limited_braking_distance(v0, D, J):
    m = kin.brake(0.0, 0.0, v0, 1.0, D, J)
    s_end, v_end, a_end, ph = m.evaluate(np.array([1.0 + kin.braking_duration(v0, D, J), 60.0]))
    assert abs(s_end[1] - v0 - kin.braking_distance(v0, D, J)) < 1e-9
    assert abs(s_end[0] - s_end[1]) < 1e-9 and abs(v_end[0]) < 1e-9 and ph[1] == "stopped"
    assert kin.braking_distance(v0, D, J) > kin.braking_distance(v0, D)


def test_truth_file_contract(raw):
    tr = pd.read_csv(raw / "truth" / "cam1.csv")
    assert list(tr.columns) == simulate.TRUTH_COLUMNS
    ts = pd.read_csv(raw / "videos" / "cam1.timestamps.csv")
    assert list(ts.columns) == ["frame", "t"] and len(ts) == 75
    assert (tr.x2 > tr.x1).all() and (tr.y2 > tr.y1).all()
    assert tr.x1.min() >= 0 and tr.x2.max() <= 320 and tr.y2.max() <= 180
    assert tr.visibility.between(0, 1).all()
    m = tr.merge(ts, on="frame", suffixes=("", "_ts"))
    assert np.allclose(m.t, m.t_ts, atol=0)


def test_video_pts_and_dropped_frames(tmp_path):
    import av

    spec = copy.deepcopy(SMALL)
    spec.update(fps=29.97, frame_drop_prob=0.05, duration_s=2.0, seed=9)
    out = simulate.simulate(spec, tmp_path / "raw", write_params=False)
    ts = pd.read_csv(out / "videos" / "cam1.timestamps.csv")
    n_nominal = int(2.0 * 29.97)
    assert len(ts) < n_nominal  # some frames dropped
    with av.open(str(out / "videos" / "cam1.mp4")) as c:
        times = [float(f.pts * f.time_base) for f in c.decode(video=0)]
    assert len(times) == len(ts)
    assert np.abs(np.array(times) - ts.t.to_numpy()).max() < 1e-3
    k = np.rint(ts.t.to_numpy() * 29.97)
    assert np.allclose(ts.t, k / 29.97, atol=1e-12)


def test_deterministic(raw, tmp_path):
    """Two renders of the same spec and seed give byte-identical raw folders.

    Both renders run as the pipeline runs them, ``python -m lib.simulate`` in a process of
    its own: inside a process that has already decoded video with PyAV's threaded decoder,
    libx264 was seen to emit a different (equally valid) bitstream for identical frames.
    The truth files are identical in every case (compared below against the in-process render
    of the fixture), and so are the rendered frames before encoding.
    """
    import subprocess
    import sys

    spec = tmp_path / "spec.yaml"
    spec.write_text(yaml.safe_dump(copy.deepcopy(SMALL)))
    outs = []
    for k in range(2):
        out = tmp_path / f"again{k}"
        r = subprocess.run([sys.executable, "-m", "lib.simulate", str(spec), "--out", str(out),
                            "--no-params", "-q"], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        outs.append(out)
    files = ("truth/cam1.csv", "calibration/points.csv", "calibration/segments.csv",
             "gnss/v01.nmea", "scene.yaml", "videos/cam1.timestamps.csv", "videos/cam1.mp4")
    for f in files:
        assert (outs[0] / f).read_bytes() == (outs[1] / f).read_bytes(), f
    for f in ("truth/cam1.csv", "calibration/points.csv", "calibration/segments.csv",
              "gnss/v01.nmea", "videos/cam1.timestamps.csv"):  # scene.yaml names its spec source, so not here
        assert (outs[0] / f).read_bytes() == (raw / f).read_bytes(), f
    import av

    def planes(p):  # raw decoded YUV planes (no colour conversion)
        with av.open(str(p)) as c:
            return [b"".join(bytes(pl) for pl in f.planes) for f in c.decode(video=0)]
    assert len(planes(outs[0] / "videos/cam1.mp4")) == len(planes(raw / "videos/cam1.mp4"))
    import hashlib

    def frames_digest():
        h = hashlib.sha256()
        t = np.arange(0, SMALL["duration_s"], 1 / SMALL["fps"])
        for _, _, img, _ in simulate.build_scene(copy.deepcopy(SMALL)).frames(t):
            h.update(img.tobytes())
        return h.hexdigest()
    assert frames_digest() == frames_digest()  # the rendered frames, in this same process


def test_raw_folder_not_overwritten(raw):
    with pytest.raises(FileExistsError, match="--force"):
        simulate.simulate(copy.deepcopy(SMALL), raw, write_params=False)


# -- GNSS ----------------------------------------------------------------------------------

def test_gnss_nmea_parses_and_matches_antenna_truth(raw):
    import pynmea2

    sc = yaml.safe_load((raw / "scene.yaml").read_text())
    o = sc["spec"]["geodetic_origin"]
    frame = LocalFrame.enu(o["lat"], o["lon"], o["h"])
    start = dt.datetime.fromisoformat(sc["gnss"]["start_utc"].replace("Z", "+00:00"))
    off = sc["gnss"]["clock_offset_s"]
    sig = sc["spec"]["noise"]["gnss_sigma_m"]
    scene = build_scene(copy.deepcopy(SMALL))
    for vid in ("v01", "v02"):
        lines = (raw / "gnss" / f"{vid}.nmea").read_text().splitlines()
        gga, rmc = [], []
        for ln in lines:
            msg = pynmea2.parse(ln, check=True)  # raises on a bad checksum
            (gga if msg.sentence_type == "GGA" else rmc).append(msg)
        assert len(gga) == len(rmc) > 20
        ts = np.array([(dt.datetime.combine(r.datestamp, r.timestamp).replace(
            tzinfo=dt.timezone.utc) - start).total_seconds() for r in rmc])
        assert np.allclose(np.diff(ts), 0.05, atol=1e-6)  # 20 Hz, fractional seconds
        lat = np.array([g.latitude for g in gga])
        lon = np.array([g.longitude for g in gga])
        h = np.array([float(g.altitude) + float(g.geo_sep) for g in gga])
        x, y, z = frame.from_wgs84(lat, lon, h)
        st = next(v for v in scene.vehicles if v.vid == vid).state(ts - off)
        ex, ey = x - st["antenna_x"], y - st["antenna_y"]
        assert np.abs(ex).max() < 4 * sig and np.abs(ey).max() < 4 * sig
        assert 0.5 * sig < np.std(ex) < 1.5 * sig
        spd = np.array([r.spd_over_grnd for r in rmc]) * 0.514444444
        assert np.abs(spd - st["v"]).max() < 1e-3


def test_gnss_sentence_format(raw):
    """The simulated receiver's sentences, written by lib.gnss.nmea, to the byte."""
    lines = (raw / "gnss" / "v01.nmea").read_bytes().split(b"\r\n")
    assert lines[0] == (b"$GNGGA,080000.50,5002.04316736,N,01546.38510102,E,4,14,0.7,221.4688,"
                        b"M,0.0,M,1.0,0000*5B")
    assert lines[1] == (b"$GNRMC,080000.50,A,5002.04316736,N,01546.38510102,E,19.4384,90.000,"
                        b"120526,,,D*7F")
    assert lines[-1] == b""


def test_gnss_round_trip_without_noise(tmp_path):
    import pynmea2

    spec = copy.deepcopy(SMALL)
    spec["noise"] = {"gnss_sigma_m": 0.0, "sensor_sigma": 0.0}
    spec["duration_s"] = 1.0
    sc = build_scene(spec)
    veh = sc.vehicles[0]
    lines = sc.gnss_lines(veh, np.random.default_rng(0))
    gga = [pynmea2.parse(s, check=True) for s in lines[::2]]
    x, y, _ = sc.frame.from_wgs84([g.latitude for g in gga], [g.longitude for g in gga],
                                  [float(g.altitude) for g in gga])
    k0 = int(np.ceil(veh.motion.t_enter * 20 - 1e-9))
    st = veh.state((k0 + np.arange(len(gga))) / 20)
    assert np.hypot(x - st["antenna_x"], y - st["antenna_y"]).max() < 1e-3


# -- boxes vs a MOG2 foreground mask ------------------------------------------------------

@pytest.mark.parametrize("model", ["blocks", "detailed"])
def test_truth_box_matches_mog2_foreground(model):
    spec = {"name": "t-mog2", "seed": 2, "duration_s": 4.0, "fps": 25, "resolution": [320, 180],
            "vehicle_model": model,
            "camera": {"height_m": 15, "distance_m": 25, "yaw_deg": 70, "focal_px": 260},
            "noise": {"sensor_sigma": 1.0},
            "vehicles": [{"lane": 0, "enter_s": 0.0, "s0_m": 60.0, "v0_kmh": 40,
                          "color": [200, 40, 30]}]}
    sc = build_scene(spec)
    t, _ = simulate.frame_times(sc.spec)
    # the reference study's MOG2 settings
    mog = cv2.createBackgroundSubtractorMOG2(history=200, varThreshold=100, detectShadows=True)
    bg = sc.renderer.post(sc.renderer.bg.copy())
    for _ in range(30):
        mog.apply(bg, learningRate=0.05)
    ious = []
    for k, tk, img, rows in sc.frames(t):
        fg = mog.apply(img, learningRate=0.0)
        r = [r for r in rows if r["vehicle_id"] == "v01"]
        if not r or r[0]["visibility"] < 0.999:
            continue
        r = r[0]
        m = cv2.morphologyEx((fg == 255).astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3)))
        n, lab, stats, _ = cv2.connectedComponentsWithStats(m)
        if n < 2:
            continue
        j = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        x, y, w, h = stats[j, :4]
        bx = (x, y, x + w, y + h)
        ix = max(0, min(bx[2], r["x2"]) - max(bx[0], r["x1"]))
        iy = max(0, min(bx[3], r["y2"]) - max(bx[1], r["y1"]))
        inter = ix * iy
        union = (bx[2] - bx[0]) * (bx[3] - bx[1]) + (r["x2"] - r["x1"]) * (r["y2"] - r["y1"]) - inter
        ious.append(inter / union)
    assert len(ious) > 30
    assert np.median(ious) > 0.8 and np.mean(np.array(ious) > 0.8) > 0.9


@pytest.mark.parametrize("cls", ["car", "van", "bus"])
def test_detailed_vehicle_is_drawn_inside_its_truth_box_with_its_parts(cls):
    """``vehicle_model: detailed``: every pixel the vehicle paints (id buffer) lies in its truth
    box, and the parts (body shades, glass, tyres, rims, lamps, plates) give it many more
    colours than the two boxes of ``blocks``."""
    def colours_and_box(model):
        spec = {"name": "t-det", "seed": 4, "duration_s": 1.0, "fps": 25,
                "resolution": [640, 360], "vehicle_model": model,
                "camera": {"height_m": 8, "distance_m": 14, "yaw_deg": 50, "focal_px": 420},
                "noise": {"sensor_sigma": 0.0},
                "vehicles": [{"lane": 0, "enter_s": 0.0, "s0_m": 97.0, "v0_kmh": 20,
                              "cls": cls, "color": [30, 60, 170]}]}
        sc = build_scene(spec)
        R = sc.renderer
        st = sc.states(np.array([0.5]))
        v = sc.vehicles[0]
        states = [(v, st[v.vid]["x"][0], st[v.vid]["y"][0], st[v.vid]["heading"][0])]
        frame = R.bg.copy()
        geo = R._draw_shadows(frame, states)
        R._paint(frame, R._depth_order(states), geo)
        ys, xs = np.nonzero(R.idbuf == 1)
        R.idbuf[:] = 0
        (_, _, _, rows), = sc.frames(np.array([0.5]))
        box = rows[0]
        assert len(xs) > 500
        assert xs.min() >= box["x1"] - 1.5 and xs.max() + 1 <= box["x2"] + 1.5  # rasterised
        assert ys.min() >= box["y1"] - 1.5 and ys.max() + 1 <= box["y2"] + 1.5
        return len(np.unique(frame[ys, xs], axis=0))

    assert colours_and_box("detailed") >= colours_and_box("blocks") + 4


def test_visibility_drops_behind_a_tree():
    spec = {"name": "t-occ", "seed": 1, "duration_s": 4.0, "fps": 10, "resolution": [320, 180],
            "camera": {"height_m": 15, "distance_m": 25, "yaw_deg": 90, "focal_px": 200},
            "noise": {"sensor_sigma": 0.0},
            "occluders": [{"x": 0.0, "y": -14.0, "radius_m": 3.0, "height_m": 9.5}],
            "vehicles": [{"lane": 0, "enter_s": 0.0, "s0_m": 85.0, "v0_kmh": 30}]}
    sc = build_scene(spec)
    t, _ = simulate.frame_times(sc.spec)
    vis = [r["visibility"] for _, _, _, rows in sc.frames(t) for r in rows]
    assert min(vis) < 0.2 and max(vis) > 0.95


# -- bad specs -----------------------------------------------------------------------------

@pytest.mark.parametrize("patch, key", [
    ({"colour": 1}, "colour"),
    ({"camera": {"height_m": 12, "zoom": 2}}, "camera.zoom"),
    ({"vehicles": [{"lane": 0, "v0_kmh": -5}]}, "vehicles[0].v0_kmh"),
    ({"vehicles": [{"lane": 0, "v0_kmh": 50, "profile": "brake", "brake_at_s": 3.0,
                    "decel_ms2": 0.5}]}, "vehicles[0].decel_ms2"),
    ({"camera": {"height_m": -2}}, "camera.height_m"),
    ({"camera": {"height_m": 0}}, "camera.height_m"),
    ({"vehicles": [{"lane": 9}]}, "vehicles[0].lane"),
    ({"vehicles": [{"profile": "brake"}]}, "vehicles[0].brake_at_s"),
    ({"road": {"stop_line_x_m": 20.0}, "braking_study": {"n": 40}}, "braking_study.n"),
    ({"braking_study": {"n": 2}}, "road.stop_line_x_m"),
])
def test_bad_spec_names_the_key(patch, key):
    spec = {"name": "bad", "duration_s": 2, "resolution": [320, 180],
            "camera": {"height_m": 15, "distance_m": 25, "yaw_deg": 60, "focal_px": 200}}
    spec.update(patch)
    with pytest.raises(SpecError) as ei:
        build_scene(spec, source="spec.yaml")
    assert "spec.yaml" in str(ei.value) and key in str(ei.value)


def test_bad_params_file_names_file_and_scene_key(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump({"crossing": "bad", "scene": {"seed": 1, "speed": 3}}))
    with pytest.raises(SpecError) as ei:
        simulate.load_spec(p)
    assert str(p) in str(ei.value) and "scene.speed: unknown key" in str(ei.value)


def test_bare_spec_writes_params_file(tmp_path):
    spec = copy.deepcopy(SMALL)
    spec["duration_s"] = 0.4
    f = tmp_path / "t-bare.yaml"
    f.write_text(yaml.safe_dump(spec))
    pf = tmp_path / "params" / f"{spec['name']}.yaml"
    simulate.simulate(f, tmp_path / "raw" / "t-bare", write_params=pf)
    from lib import params

    p = params.load(pf)
    assert p["crossing"] == spec["name"]
    assert p["clips"] == ["cam1"] and p["scene"]["seed"] == 5
    assert p["calibration"]["points_file"] == "calibration/points.csv"


def test_bare_spec_takes_its_name_from_the_file(tmp_path):
    from lib.simulate.spec import load_spec

    f = tmp_path / "my-scene.yaml"
    f.write_text(yaml.safe_dump({"seed": 1, "duration_s": 1, "resolution": [160, 90],
                                 "vehicles": []}))
    spec, params = load_spec(f)
    assert spec["name"] == "my-scene" and params is None
    (tmp_path / "bad.yaml").write_text("seed: [1\n")
    with pytest.raises(simulate.SpecError, match="bad.yaml: not valid YAML"):
        load_spec(tmp_path / "bad.yaml")
    with pytest.raises(simulate.SpecError, match="spec file not found"):
        load_spec(tmp_path / "none.yaml")


# -- braking laws, side-by-side stops, the camera-geometry sweep -------------------------

def _study_spec(**bs):
    return {"name": "t-study", "seed": 3, "duration_s": 400.0, "fps": 25,
            "resolution": [640, 360],
            "camera": {"height_m": 15, "distance_m": 30, "yaw_deg": 60, "focal_px": 500},
            "road": {"lanes_per_direction": 2, "stop_line_x_m": 20.0, "zebra_x_m": 24.0},
            "braking_study": {"n": 8, "v0_kmh": [40, 50], "start_s": 0.0,
                              "other_lane_per_min": 6.0, **bs}}


def test_braking_study_laws_and_lanes():
    """Build-up jerk, release and two stopping lanes are drawn per stop; the stop's pieces
    follow the law, its mean deceleration is v0 / duration, no traffic uses a study lane."""
    sc = build_scene(_study_spec(jerk_ms3=[3.0, 8.0], ease_s=[0.6, 1.5], ease_ratio=[0.3, 0.7],
                                 lanes=[0, 1]))
    study = [v for v in sc.vehicles if v.source == "braking_study"]
    assert {v.lane.index for v in study} == {0, 1}
    assert all(v.lane.index not in (0, 1) for v in sc.vehicles if v.source == "traffic")
    for v in study:
        m, meta = v.motion, v.meta
        k = m.phase.index("brake")
        assert m.a0[k] == 0.0 and m.j[k] == pytest.approx(-meta["jerk_ms3"])   # build-up
        assert m.j[m.phase.index("stopped") - 1] > 0                          # release
        t_on, t_st = meta["t_on"], meta["t_stop"]
        assert m.t0[k] == pytest.approx(t_on) and m.t0[m.phase.index("stopped")] == pytest.approx(t_st)
        assert meta["mean_decel_ms2"] == pytest.approx(meta["v0_ms"] / (t_st - t_on))
        assert meta["mean_decel_ms2"] < meta["decel_ms2"]
        s_stop = m.evaluate(np.array([t_st]))[0][0]
        assert s_stop == pytest.approx(meta["s_stop"], abs=1e-6)
    # without the new keys the scene (and its random stream) is what it was
    plain = [v for v in build_scene(_study_spec()).vehicles if v.source == "braking_study"]
    assert {v.lane.index for v in plain} == {0} and "jerk_ms3" not in plain[0].meta


def test_sweep_row_places_the_stop_as_asked():
    from lib import params as lp
    from lib.simulate import sweep
    from lib.camera import PinholeCamera

    table = yaml.safe_load(open("benchmarks/stop_sweep.yaml"))
    defaults = table["defaults"]
    row = next(r for r in table["scenes"] if r["beside"] == "stop" and r["law"] == "ramp_ease")
    p = sweep.scene_params(row, defaults)
    lp.validate(p, "sweep row")
    sc = p["scene"]
    cam = PinholeCamera.from_spec(validate_spec(copy.deepcopy(sc))["camera"], sc["resolution"])
    x_stop = sc["road"]["stop_line_x_m"] - 1.0 - 2.3
    b = sweep.car_box(cam, np.array([x_stop]), -5.25)[0]
    assert abs((b[3] - b[1]) / row["stop_px"] - 1) <= 0.12
    assert sweep.visible_approach(cam, x_stop, -5.25) >= 50
    assert sc["braking_study"]["lanes"] == [0, 1] and sc["braking_study"]["jerk_ms3"]
    assert sc["fps"] == row["fps"] and sc["frame_drop_prob"] == row["drop"]
    assert p["events"]["region"][0][0] < x_stop < p["events"]["region"][1][0]
    with pytest.raises(SpecError, match="no camera distance"):
        sweep.scene_params({**row, "stop_px": 400, "yaw_deg": 90}, defaults)


def test_scene_stops_observability_and_matching():
    """Exact stops from the motion pieces; a stop is observable only when the vehicle is in
    view from 1.5 s before its onset; events match by stop time and place."""
    from lib import validation

    scene = {"camera": {"image_size": [640, 360]}, "vehicles": [
        {"id": "v1", "lane": 0, "lane_p0": [-100.0, 0.0], "lane_dir": [1.0, 0.0],
         "segments": [{"t0": 0.0, "s0": 0.0, "v0": 12.0, "a0": 0.0, "jerk": 0.0, "phase": "cruise"},
                      {"t0": 4.0, "s0": 48.0, "v0": 12.0, "a0": -3.0, "jerk": 0.0, "phase": "brake"},
                      {"t0": 8.0, "s0": 72.0, "v0": 0.0, "a0": 0.0, "jerk": 0.0, "phase": "stopped"}]},
        {"id": "v2", "lane": 0, "lane_p0": [-100.0, 0.0], "lane_dir": [1.0, 0.0],
         "segments": [{"t0": 0.0, "s0": 0.0, "v0": 10.0, "a0": -2.0, "jerk": 0.0, "phase": "brake"},
                      {"t0": 5.0, "s0": 25.0, "v0": 0.0, "a0": 0.0, "jerk": 0.0, "phase": "stopped"}]}]}
    t = np.arange(0, 10, 0.04)
    rows = [{"frame": k, "t": tk, "vehicle_id": v, "x1": 10, "y1": 10, "x2": 60, "y2": 40,
             "visibility": 1.0} for k, tk in enumerate(t) for v in ("v1", "v2")
            if not (v == "v1" and tk < 3.0)]
    truth = pd.DataFrame(rows)
    st = validation.scene_stops(scene, truth)
    s1 = st.set_index("vehicle_id").loc["v1"]
    assert s1.t_onset_s == 4.0 and s1.t_stop_s == 8.0 and s1.true_decel_ms2 == 3.0
    assert s1.x_stop_m == -28.0 and bool(s1.observable) is False       # seen from 3.0 s only
    assert bool(st.set_index("vehicle_id").loc["v2"].observable) is False  # onset at 0 s
    truth2 = pd.DataFrame([r for r in rows] + [{"frame": k, "t": tk, "vehicle_id": "v1",
                                                "x1": 10, "y1": 10, "x2": 60, "y2": 40,
                                                "visibility": 1.0}
                                               for k, tk in enumerate(t) if tk < 3.0])
    st2 = validation.scene_stops(scene, truth2)
    assert bool(st2.set_index("vehicle_id").loc["v1"].observable)
    ev = pd.DataFrame({"event_id": ["e1", "e2"], "t_stop_s": [8.05, 30.0], "t_onset_s": [3.98, 27],
                       "x_stop_m": [-28.2, 0.0], "y_stop_m": [0.1, 0.0], "v0_ms": [12.1, 9.0],
                       "mean_decel_ms2": [2.95, 2.0]})
    m = validation.match_stops(ev, st2)
    r1 = m[m.vehicle_id == "v1"].iloc[0]
    assert r1.event_id == "e1" and r1.err_decel_ms2 == pytest.approx(-0.05)
    assert r1.dt_onset_s == pytest.approx(-0.02) and r1.dt_stop_s == pytest.approx(0.05)
    s = validation.stop_summary(m)
    assert s["observable"] == 1 and s["found"] == 1 and s["false"] == 1


def test_braking_study_anchors_span_the_given_times():
    """A stop stands still (or brakes) across every anchor time; the stops before the first
    anchored one keep their schedule; too many stops raise StudyOverflow with the count that
    fits, which study_capacity returns."""
    from lib.simulate import StudyOverflow, study_capacity
    from lib.simulate.scene import Road, build_vehicles

    anchors = [{"t_s": 40.0}, {"t_s": 75.0, "phase": "braking"}]
    base = _study_spec(n=12, other_lane_per_min=0.0)
    base["duration_s"] = 100.0
    n_fit = study_capacity(base)
    spec = copy.deepcopy(base)
    spec["braking_study"]["anchors"] = anchors
    n_anch = study_capacity(spec)
    assert 0 < n_anch <= n_fit
    spec["braking_study"]["n"] = n_anch
    study = [v for v in build_scene(spec).vehicles if v.source == "braking_study"]
    assert len(study) == n_anch
    for an in anchors:
        key = f"anchor_{an.get('phase', 'standstill')}_s"
        (v,) = [v for v in study if v.meta.get(key) == an["t_s"]]
        t_on, t_st = v.meta["t_on"], v.meta["t_stop"]
        lo, hi = (t_on, t_st) if key == "anchor_braking_s" else (t_st, t_st + v.meta["wait_s"])
        assert lo <= an["t_s"] <= hi
    plain = [v for v in build_scene(dict(base, braking_study={**base["braking_study"], "n": n_fit}))
             .vehicles if v.source == "braking_study"]
    first = min(v.meta["study_index"] for v in study if any(k.startswith("anchor") for k in v.meta))
    for a, b in zip(plain[:first], study[:first]):
        assert a.meta["t_on"] == b.meta["t_on"] and a.meta["decel_ms2"] == b.meta["decel_ms2"]
    s = validate_spec(dict(spec, braking_study={**spec["braking_study"], "n": n_anch + 1}))
    with pytest.raises(StudyOverflow) as ei:
        build_vehicles(s, Road(s["road"]))
    assert ei.value.fitted == n_anch
    with pytest.raises(SpecError, match=r"braking_study.anchors\[0\].t_s"):
        build_scene(dict(spec, braking_study={**spec["braking_study"], "anchors": [{"t_s": 120.0}]}))
    with pytest.raises(SpecError, match="no stop left"):
        build_scene(dict(spec, braking_study={**spec["braking_study"], "n": 2}))

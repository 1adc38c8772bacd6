"""lib.calibration.lines (a pinhole camera fitted to lines and lengths, no survey) and the
scoring of benchmarks/brnocompspeed_calibration.py."""
from __future__ import annotations

import sys
import warnings

import numpy as np
import pandas as pd
import pytest

from lib import paths
from lib.calibration import CalibrationError, CalibrationWarning
from lib.calibration.lines import fit_lines, read_segments, validate_segments
from lib.camera import PinholeCamera
from tests.conftest import require_shared

sys.path.insert(0, str(paths.ROOT / "benchmarks"))
import brnocompspeed_calibration as B  # noqa: E402

SIZE = (1920, 1080)
CAM = {"height_m": 8.0, "distance_m": 30.0, "yaw_deg": 20.0, "roll_deg": 1.5, "focal_px": 1600.0}
LANES = (-3.5, 0.0, 3.5, 7.0)         # lane lines y (m)


def camera(**kw) -> PinholeCamera:
    return PinholeCamera.from_spec({**CAM, **kw}, SIZE)


def scene(cam: PinholeCamera, rng=None, noise_px: float = 0.0, lengths: str = "both",
          across_lines: bool = False, sigma_m: float = 0.01, lanes=LANES, xs=(0.0, 50.0),
          dash_x=(2.0, 16.0, 32.0), width_x=(4.0, 30.0)) -> list[dict]:
    """Segments of a road seen by ``cam``: lane lines (along), 6 m dashes on two lane lines
    (lengths along), two road widths (lengths across), optional across lines (stop lines);
    endpoints perturbed by ``noise_px`` (px)."""
    rows = []

    def add(rid, kind, A, Bp, **extra):
        uv = cam.project(np.array([A, Bp], float))
        if rng is not None and noise_px:
            uv = uv + rng.normal(0, noise_px, uv.shape)
        rows.append({"id": rid, "kind": kind, "u1": uv[0, 0], "v1": uv[0, 1], "u2": uv[1, 0],
                     "v2": uv[1, 1], "sigma_px": max(noise_px, 0.05), **extra})

    for i, y in enumerate(lanes):
        add(f"lane{i}", "along", (xs[0], y), (xs[1], y))
    if lengths in ("both", "along", "undirected"):
        d = "none" if lengths == "undirected" else "along"
        for j, x in enumerate(dash_x):
            for y in (lanes[1], lanes[2]):
                add(f"dash{j}_{y:g}", "length", (x, y), (x + 6, y), length_m=6.0,
                    sigma_m=sigma_m, direction=d)
    if lengths == "both":
        w = lanes[-1] - lanes[0]
        for j, x in enumerate(width_x):
            add(f"width{j}", "length", (x, lanes[0]), (x, lanes[-1]), length_m=w,
                sigma_m=sigma_m, direction="across")
    if across_lines:
        for j, x in enumerate((10.0, 40.0)):
            add(f"stop{j}", "across", (x, lanes[0]), (x, lanes[-1]))
    return rows


def road_error(cal, cam, pts) -> float:
    """Largest error (m) of the calibration's road positions relative to the first point
    (the world origins differ: the fit puts it under the camera)."""
    uv = cam.project(pts)
    w = cal.image_to_world(uv)
    return float(np.max(np.linalg.norm((w - w[0]) - (pts - pts[0]), axis=1)))


GRID = np.array([[x, y] for x in (0.0, 15.0, 30.0, 45.0) for y in (-3.5, 0.0, 7.0)])


def test_exact_data_recover_the_camera():
    cam = camera()
    cal = fit_lines(scene(cam), SIZE)
    p = cal.params
    C = cam.center
    assert p["focal_px"] == pytest.approx(1600.0, rel=1e-6)
    assert p["height_m"] == pytest.approx(8.0, rel=1e-6)
    assert p["roll_deg"] == pytest.approx(1.5, abs=1e-5)
    assert p["tilt_deg"] == pytest.approx(np.degrees(np.arctan2(8.0, 30.0)), abs=1e-5)
    assert p["pan_deg"] == pytest.approx(20.0, abs=1e-5)
    assert road_error(cal, cam, GRID) < 1e-5
    assert cal.chi2 < 1e-8
    # the fitted camera is a PinholeCamera one can use; its foot is the world origin
    assert np.allclose(cal.camera().center, [0, 0, C[2]], atol=1e-6)
    w = cal.image_to_world(cam.project(GRID))
    assert np.allclose(cal.world_to_image(w), cam.project(GRID), atol=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noisy_clicks_recover_camera_and_road_positions(seed):
    """0.5 px click noise: f within 3 %, height 2 %, angles 0.3 deg, road positions within 2 %
    of the 45 m extent (the distance sigma there is about 0.35 m: far points), and every
    distance from the first grid point within 4 of its reported sigmas."""
    rng = np.random.default_rng(seed)
    cam = camera()
    cal = fit_lines(scene(cam, rng, noise_px=0.5, sigma_m=0.02, across_lines=True), SIZE)
    p = cal.params
    assert p["focal_px"] == pytest.approx(1600.0, rel=0.03)
    assert p["height_m"] == pytest.approx(8.0, rel=0.02)
    assert p["roll_deg"] == pytest.approx(1.5, abs=0.3)
    assert p["tilt_deg"] == pytest.approx(np.degrees(np.arctan2(8.0, 30.0)), abs=0.3)
    assert p["pan_deg"] == pytest.approx(20.0, abs=0.3)
    assert road_error(cal, cam, GRID) < 0.02 * 45.0
    uv = cam.project(GRID)
    d, s = cal.distance(np.repeat(uv[:1], len(uv) - 1, 0), uv[1:])
    assert np.all(np.abs(d - np.linalg.norm(GRID[1:] - GRID[0], axis=1)) < 4 * s)
    sig = cal.to_dict()["param_sigma"]
    assert abs(p["focal_px"] - 1600.0) < 4 * sig["focal_px"]
    assert abs(p["height_m"] - 8.0) < 4 * sig["height_m"]
    assert 0.2 < cal.variance_factor < 3.0
    assert set(cal.residuals.id) >= {"lane0", "dash0_0", "width1", "stop0"}


def test_without_across_lines_focal_guess_start():
    """Only along lines and lengths (no across lines): the roll-0 focal-guess starts."""
    cam = camera(roll_deg=0.0)
    rows = scene(cam)
    cal = fit_lines([r for r in rows if not r["id"].startswith("width")] +
                    [r for r in rows if r["id"] == "width0"], SIZE)
    assert cal.params["focal_px"] == pytest.approx(1600.0, rel=1e-5)
    assert road_error(cal, cam, GRID) < 1e-4


def test_position_covariance_and_homography_samples():
    """The stage-facing pieces: position covariances (N, 2, 2) and H samples agree with the
    distance sigma of the delta method."""
    rng = np.random.default_rng(7)
    cam = camera()
    cal = fit_lines(scene(cam, rng, noise_px=0.5, sigma_m=0.02), SIZE)
    uv = cam.project(np.array([[5.0, 0.0], [45.0, 3.5]]))
    C = cal.covariance(uv, point_sigma_px=0.5)
    assert C.shape == (2, 2, 2) and np.all(np.linalg.eigvalsh(C) > 0)
    Hs = cal.homography_samples(400, rng=1)
    assert Hs.shape == (400, 3, 3)
    q = np.einsum("nij,kj->nki", Hs, np.column_stack([uv, np.ones(2)]))
    w = q[..., :2] / q[..., 2:]
    dd = np.linalg.norm(w[:, 1] - w[:, 0], axis=1)
    d, s = cal.distance(uv[:1], uv[1:])
    assert np.std(dd) == pytest.approx(s[0], rel=0.15)
    assert np.mean(dd) == pytest.approx(d[0], abs=0.2 * s[0])


def test_points_of_known_position_fix_the_origin():
    cam = camera()
    rows = scene(cam)
    for j, P in enumerate(([5.0, 0.0], [40.0, 3.5])):
        u, v = cam.project(np.array([P]))[0]
        rows.append({"id": f"pt{j}", "kind": "point", "u1": u, "v1": v, "x_m": P[0],
                     "y_m": P[1], "sigma_m": 0.01})
    cal = fit_lines(rows, SIZE)
    w = cal.image_to_world(cam.project(GRID))
    assert np.allclose(w, GRID, atol=1e-4)            # the world frame is the points' one
    assert "x0" in cal.param_names


def test_csv_reader_and_its_errors(tmp_path):
    cam = camera()
    df = pd.DataFrame(scene(cam))
    p = tmp_path / "segments.csv"
    df[["id", "kind", "u1", "v1", "u2", "v2", "length_m", "sigma_m", "direction"]].to_csv(p, index=False)
    seg = read_segments(p, SIZE)
    assert set(seg.kind) == {"along", "length"} and (seg.sigma_px == 1.0).all()
    cal = fit_lines(p, SIZE)
    assert cal.params["focal_px"] == pytest.approx(1600.0, rel=1e-4)
    bad = df.copy()
    bad["length_m"] = bad["length_m"].astype(object)
    bad.loc[5, "length_m"] = "six"
    bad.to_csv(p, index=False)
    with pytest.raises(CalibrationError, match=r"segments\.csv: id dash0_3\.5: field length_m: 'six'"):
        read_segments(p, SIZE)
    bad = df.copy()
    bad.loc[0, "kind"] = "diagonal"
    bad.to_csv(p, index=False)
    with pytest.raises(CalibrationError, match="id lane0: field kind: 'diagonal'"):
        read_segments(p, SIZE)
    with pytest.raises(CalibrationError, match="not found"):
        read_segments(tmp_path / "missing.csv")


def test_bad_inputs_name_the_constraint():
    cam = camera()
    rows = scene(cam)
    lanes = [r for r in rows if r["kind"] == "along"]
    with pytest.raises(CalibrationError, match="scale undetermined: no length"):
        fit_lines(lanes, SIZE)
    with pytest.raises(CalibrationError, match="road direction undetermined"):
        fit_lines([lanes[0]] + [r for r in rows if r.get("direction") == "across"], SIZE)
    out = [dict(r) for r in rows]
    out[3]["u2"] = 2500.0
    with pytest.raises(CalibrationError, match=r"id lane3: field u2 = 2500 px is outside the image"):
        fit_lines(out, SIZE)
    out = [dict(r) for r in rows]
    out[4]["sigma_m"] = 0.0
    with pytest.raises(CalibrationError, match=f"id {out[4]['id']}: field sigma_m must be > 0"):
        fit_lines(out, SIZE)
    with pytest.raises(CalibrationError, match="a along line has no length_m"):
        fit_lines([{**lanes[0], "length_m": 3.0}] + rows[1:], SIZE)


def test_all_lines_parallel_without_across_information_leaves_focal_undetermined():
    """Camera looking square across the road (pan 90 deg, road direction parallel to the image
    plane): the along lines are parallel in the image; without across information the focal
    length is not determined; the message names it and the undirected lengths."""
    cam = camera(yaw_deg=90.0, roll_deg=0.0, distance_m=25.0)
    kw = {"xs": (-12.0, 12.0), "dash_x": (-10.0, -2.0, 5.0), "width_x": (-8.0, 6.0)}
    with pytest.raises(CalibrationError, match="focal_px.* undetermined.*no across information"):
        fit_lines(scene(cam, lengths="along", **kw), SIZE)
    with pytest.raises(CalibrationError, match=r"lengths without direction \(dash0_0"):
        fit_lines(scene(cam, lengths="undirected", **kw), SIZE)
    # a lane width across fixes it
    cal = fit_lines(scene(cam, lengths="both", **kw), SIZE)
    assert cal.params["focal_px"] == pytest.approx(1600.0, rel=1e-4)


def test_free_principal_point_undetermined_is_named():
    cam = camera()
    with pytest.raises(CalibrationError, match="principal point"):
        fit_lines(scene(cam), SIZE, free_principal_point=True)


def test_contradictory_length_warns_or_raises_with_its_id():
    cam = camera()
    rows = scene(cam, sigma_m=0.02)
    rows[6] = {**rows[6], "length_m": 7.0}           # a dash said to be 7 m, truly 6
    rid = rows[6]["id"]
    with pytest.warns(CalibrationWarning, match=f"contradictory constraint.*{rid} \\(length"):
        cal = fit_lines(rows, SIZE)
    assert cal.variance_factor > 10
    assert not np.allclose(cal.cov, cal.cov_apriori)     # eq. 10: inflated, both reported
    with pytest.raises(CalibrationError, match=rid):
        fit_lines(rows, SIZE, contradiction="raise")


def test_distance_sigma_coverage_monte_carlo():
    """The covariance's 1-sigma interval of a projected road distance holds the truth in
    60-76 % of 240 noise draws (68 % expected): with the a-priori covariance (eq. 8; 67.5 %
    with this seed) and with the one reported, inflated when s0^2 > 1 (eq. 10; 72.5 %)."""
    cam = camera()
    truth = scene(cam, sigma_m=0.03)
    a, b = cam.project(np.array([[5.0, 0.0], [45.0, 3.5]]))
    d_true = float(np.hypot(40.0, 3.5))
    rng = np.random.default_rng(12345)
    hit, hit_a, n = 0, 0, 240
    for _ in range(n):
        rows = []
        for r in truth:
            r = dict(r)
            for c in ("u1", "v1", "u2", "v2"):
                r[c] += rng.normal(0, 1.0)
            r["sigma_px"] = 1.0
            if r["kind"] == "length":
                r["length_m"] += rng.normal(0, r["sigma_m"])
            rows.append(r)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", CalibrationWarning)
            cal = fit_lines(rows, SIZE)
        d, s = cal.distance(a, b)
        hit += abs(d[0] - d_true) <= s[0]
        d, s = cal.distance(a, b, apriori=True)
        hit_a += abs(d[0] - d_true) <= s[0]
    assert 0.60 <= hit / n <= 0.76, hit / n
    assert 0.60 <= hit_a / n <= 0.76, hit_a / n


# ---- benchmark scoring --------------------------------------------------------------------
def tiny_gt() -> dict:
    """Image = road plane scaled 10 px/m (x_img = 10 y_road, y_img = 10 x_road); three lane
    dividers x_img = 100, 135, 170 (3.5 m lanes), measurement lines y_img = 200 and 600."""
    return {"measurementLines": [[0.0, 1.0, -200.0], [0.0, 1.0, -400.0], [0.0, 1.0, -600.0]],
            "laneDivLines": [[1.0, 0.0, -100.0], [1.0, 0.0, -135.0], [1.0, 0.0, -170.0]],
            "invalidLanes": {1},
            "cars": [
                # 40 m in 2 s -> 72 km/h; LiDAR says 71
                {"valid": True, "laneIndex": {0}, "speed": 71.0,
                 "intersections": [{"measurementLineId": 0, "videoTime": 10.0},
                                   {"measurementLineId": 2, "videoTime": 12.0}]},
                {"valid": True, "laneIndex": {0}, "speed": 36.0,     # 40 m in 4 s: exact
                 "intersections": [{"measurementLineId": 2, "videoTime": 5.0},
                                   {"measurementLineId": 0, "videoTime": 9.0}]},
                {"valid": False, "laneIndex": {0}, "speed": 0.0, "intersections": []},
                {"valid": True, "laneIndex": {1}, "speed": 50.0,     # invalid lane
                 "intersections": [{"measurementLineId": 0, "videoTime": 1.0},
                                   {"measurementLineId": 2, "videoTime": 2.0}]},
                {"valid": True, "laneIndex": {0}, "speed": 50.0,     # misses the last line
                 "intersections": [{"measurementLineId": 0, "videoTime": 1.0}]}],
            "distanceMeasurement": [{"p1": [100, 200, 1], "p2": [100, 270, 1], "distance": 7.0,
                                     "toVP1": True}]}


def test_benchmark_scoring_on_a_tiny_synthetic_case():
    gt = tiny_gt()

    def to_world(uv):
        uv = np.asarray(uv, float)
        return np.column_stack([uv[:, 1] / 10.0, uv[:, 0] / 10.0])

    e = B.speed_errors(gt, to_world)
    assert len(e) == 2 and (e.lane == 0).all()
    assert e.zone_m.iloc[0] == pytest.approx(40.0)
    assert e.err_kmh.tolist() == pytest.approx([1.0, 0.0])
    s = B.summary(e.err_kmh)
    assert s["n"] == 2 and s["mean_abs_kmh"] == pytest.approx(0.5) and s["bias_kmh"] == pytest.approx(0.5)
    # lane lines clipped to the road mask; distance segments as directed lengths
    mask = np.zeros((800, 300), bool)
    mask[150:700, 80:200] = True
    (p, q) = B.clip_line(gt["laneDivLines"][1], mask)
    assert p == pytest.approx([135, 150]) and q == pytest.approx([135, 699])
    seg = B.segments_from_gt(gt, mask)
    assert seg.kind.tolist() == ["along"] * 3 + ["length"]
    assert seg.direction.iloc[-1] == "along" and seg.length_m.iloc[-1] == 7.0
    validate_segments(seg, "tiny", image_size=(300, 800))


def test_benchmark_runs_on_an_unseen_synthetic_folder(tmp_path):
    """A folder of the data set's layout made from a known camera (exact clicks): the
    benchmark finds it, calibrates it from lines and lengths only and scores ~0 km/h."""
    import json
    import pickle

    import cv2

    cam = camera()
    d = tmp_path / "data" / "synthetic_video"
    d.mkdir(parents=True)
    cv2.imwrite(str(d / "screen.png"), np.zeros((SIZE[1], SIZE[0]), np.uint8))

    def image_line(A, Bp):
        uv = cam.project(np.array([A, Bp], float))
        l = np.cross(np.r_[uv[0], 1.0], np.r_[uv[1], 1.0])
        return (l / np.hypot(l[0], l[1])).tolist()

    rows = scene(cam)
    dm = [{"p1": [r["u1"], r["v1"], 1.0], "p2": [r["u2"], r["v2"], 1.0], "distance": r["length_m"],
           "toVP1": r["direction"] == "along"} for r in rows if r["kind"] == "length"]
    cars = []
    for k in range(30):
        v = 60.0 + k                                     # km/h
        t0 = 2.0 * k
        cars.append({"carId": k, "valid": True, "laneIndex": {k % 3}, "speed": v,
                     "intersections": [{"measurementLineId": 0, "videoTime": t0},
                                       {"measurementLineId": 1, "videoTime": t0 + 35.0 / (v / 3.6)}]})
    gt = {"fps": 50.0, "invalidLanes": set(), "cars": cars, "distanceMeasurement": dm,
          "measurementLines": [image_line((5, -5), (5, 10)), image_line((40, -5), (40, 10))],
          "laneDivLines": [image_line((0, y), (50, y)) for y in LANES]}
    with open(d / "gt_data.pkl", "wb") as f:
        pickle.dump(gt, f, protocol=2)
    out = tmp_path / "out"
    assert B.main(["--data", str(tmp_path / "data"), "--out", str(out), "--json",
                   str(tmp_path / "b.json")]) == 0
    r = json.loads((tmp_path / "b.json").read_text())
    v = r["videos"]["synthetic_video"]
    assert v["n"] == 30 and v["mean_abs_kmh"] < 0.01
    assert r["loo_pooled"]["median_abs_rel"] < 1e-4 and r["reference"] == {}
    cal = json.loads((out / "synthetic_video" / "calibration.json").read_text())
    assert np.asarray(cal["H_image_to_world"]).shape == (3, 3)
    assert cal["params"]["focal_px"] == pytest.approx(1600.0, rel=1e-4)


def test_benchmark_on_real_session0_left():
    d = require_shared("brnocompspeed", "session0_left")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        r = B.calibrate_video(d, None, B.SIGMA_PX, B.SIGMA_M, loo=False)
    assert r["n"] >= 80
    assert r["mean_abs_kmh"] < 1.0 and abs(r["bias_kmh"]) < 0.5
    ref = B.speed_errors(B.read_gt(d), lambda uv: _ref(d).image_to_world(uv))
    assert B.summary(ref.err_kmh)["mean_abs_kmh"] == pytest.approx(0.19, abs=0.01)  # the figure


def _ref(d):
    import json

    from lib.calibration import VanishingPointCalibration

    c = json.loads((d / "system_dubska_optimal_calib.json").read_text())["camera_calibration"]
    return VanishingPointCalibration(c["vp1"], c["vp2"], c["pp"], c["scale"], SIZE)


# --- the calibration stage with source: lines -------------------------------------------

def _lines_crossing(data_root, rows, name="x") -> "Path":
    """A tiny crossing folder: ``raw/<name>/calibration/segments.csv`` (no video)."""
    p = data_root / "raw" / name / "calibration" / "segments.csv"
    p.parent.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(rows).to_csv(p, index=False)
    return p


LINES_PARAMS = {"source": "lines", "image_size": list(SIZE), "n_monte_carlo": 200}


def test_stage_source_lines_writes_the_point_methods_keys(data_root):
    import json

    from lib import calibration as C
    from lib import events, stages
    from lib.params import validate

    cam = camera()
    src = _lines_crossing(data_root, scene(cam, np.random.default_rng(5), noise_px=0.5))
    with warnings.catch_warnings():
        warnings.simplefilter("error", CalibrationWarning)
        cal = C.calibrate("x", {"calibration": LINES_PARAMS})
    out = paths.calibration_file("x")
    d = json.loads(out.read_text())
    # every key the point methods write (and the readers of calibration.json use) is there
    ref = C.Calibration(H=np.eye(3), method="lsq").to_dict()
    assert set(ref) <= set(d) and d["method"] == "lines" and "lines" in d
    assert len(d["uncertainty"]["H_samples"]) == 200 and d["provenance"]["inputs"]
    assert str(src) in json.dumps(d["provenance"])
    back = C.Calibration.load(out)
    assert back.lines["params"]["focal_px"] == pytest.approx(cal.lines["params"]["focal_px"])
    # the stage's homography is fit_lines' on the same file (click sigma: click_sigma_px)
    lc = fit_lines(src, SIZE, sigma_px=0.5)
    uv = cam.project(GRID)
    assert np.allclose(back.image_to_world(uv, warn=False), lc.image_to_world(uv), atol=1e-6)
    assert road_error(lc, cam, GRID) < 0.02 * 45.0      # the tolerance of the noisy fit test
    # the uncertainty of the point methods' form: covariance from the samples, > 0, finite
    cov = back.covariance(uv, warn=False)
    assert np.all(np.isfinite(cov)) and np.all(np.linalg.eigvalsh(cov)[:, -1] > 0)
    # the hull of the endpoints is the measured region of the events stage
    hull = events.calibration_hull_world(out)
    assert hull is not None and len(hull) >= 3
    assert back.inside_hull(cam.project(np.array([[20.0, 1.0]]))).all()
    # the DAG's stage-10 input is the segments file
    P = validate({"crossing": "x", "calibration": LINES_PARAMS})
    ins = stages.inputs("10-calibrate-camera", "x", None, P)
    assert ins["segments"] == src and "points" not in ins
    assert stages.raw_files("x", P)["segments"] == src
    # the grid / bird's-eye helpers work without control points
    assert len(C.world_grid_lines(back, 10.0)) > 2


def test_stage_source_lines_errors_name_file_and_field(data_root):
    from lib import calibration as C

    with pytest.raises(CalibrationError, match=r"segments\.csv: segments file not found"):
        C.calibrate("x", {"calibration": LINES_PARAMS})
    rows = scene(camera())
    rows[0]["u1"] = "abc"
    src = _lines_crossing(data_root, rows)
    with pytest.raises(CalibrationError, match=r"id lane0: field u1: 'abc' is not a number") as ei:
        C.calibrate("x", {"calibration": LINES_PARAMS})
    assert str(src) in str(ei.value)
    _lines_crossing(data_root, scene(camera()))
    with pytest.raises(CalibrationError, match=r"calibration\.image_size is needed by source lines"):
        C.calibrate("x", {"calibration": {"source": "lines"}})
    with pytest.raises(CalibrationError, match=r"calibration\.lines: unknown key\(s\) \[.nope.\]"):
        C.calibrate("x", {"calibration": {"source": "lines", "lines": {"nope": 1}}})
    assert not paths.calibration_file("x").exists()
    with pytest.raises(CalibrationError, match=r"calibration\.source: 'survey' is not one of points, lines"):
        C.calibrate("x", {"calibration": {"source": "survey"}})


# --- synthetic scenes: the simulator's segments.csv ----------------------------------------

def _shipped_scene(name="sim-brake4-30"):
    import yaml

    from lib.simulate import build_scene

    P = yaml.safe_load((paths.ROOT / "params" / f"{name}.yaml").read_text())
    return build_scene(P["scene"], source=name)


def test_simulated_segments_are_the_painted_markings_with_click_noise():
    from lib.simulate import DASH_M, DASH_PERIOD_M

    sc = _shipped_scene()
    seg = sc.segments_table()
    assert seg.equals(sc.segments_table())                      # seeded: [seed, 8]
    v = validate_segments(seg, image_size=sc.camera.image_size)
    assert set(v.kind) == {"along", "across", "length"}
    assert {"edge_r", "divr1", "zebra_near", "zebra_width", "divl1_run"} <= set(v.id)
    rows = sc.marking_segments()
    sig = float(sc.spec["noise"]["click_sigma_px"])
    for r, t in zip(rows, v.itertuples()):
        uv = sc.camera.project(np.array([r["p1"], r["p2"]], float))
        e = np.abs(uv - [[t.u1, t.v1], [t.u2, t.v2]])
        assert r["id"] == t.id and e.max() < 5 * sig and e.max() > 0
        if r["kind"] == "length":                               # the scene's true length
            assert np.hypot(*np.subtract(r["p2"], r["p1"])) == pytest.approx(r["length_m"])
        if "_dash" in r["id"]:                                  # dash ends, as painted
            ph = np.mod(np.array([r["p1"][0], r["p2"][0]]) + sc.road.length / 2 + 300, DASH_PERIOD_M)
            assert np.allclose(ph, [0.0, DASH_M], atol=1e-9)


def test_simulated_scene_calibrated_from_lane_lines_only():
    """sim-brake4-30 from its segments.csv alone: f, height within 1 %, tilt and pan within
    0.3 deg, and road distances over the measured area within 0.3 m RMS."""
    sc = _shipped_scene()
    cam = sc.camera
    lc = fit_lines(sc.segments_table(), cam.image_size, sigma_px=sc.spec["noise"]["click_sigma_px"])
    p = cal_p = lc.params
    assert p["focal_px"] == pytest.approx(cam.K[0, 0], rel=0.01)
    assert p["height_m"] == pytest.approx(cam.center[2], rel=0.01)
    assert p["tilt_deg"] == pytest.approx(np.degrees(np.arctan2(20.0, 30.0)), abs=0.3)
    assert p["pan_deg"] == pytest.approx(30.0, abs=0.3)
    assert 0.2 < lc.variance_factor < 3.0 and cal_p["roll_deg"] == pytest.approx(0.0, abs=0.5)
    g = np.array([[x, y] for x in np.arange(-20.0, 60.0, 5.0) for y in (-5.0, -1.5, 1.5, 5.0)])
    assert road_error(lc, cam, g) < 0.6


def test_cheirality_rejects_the_mirrored_camera():
    from lib.calibration.lines import _Problem

    cam = camera()
    seg = validate_segments(scene(cam), image_size=SIZE)
    names = ["f", "tilt", "roll", "pan", "h"]
    prob = _Problem(seg, names, {"cx": SIZE[0] / 2, "cy": SIZE[1] / 2, "x0": 0.0, "y0": 0.0})
    lc = fit_lines(seg, SIZE)
    assert prob.in_front(lc.x)
    # the same image lines seen by the camera rolled half a turn and looking up: the road
    # behind it
    x = lc.x.copy()
    x[1], x[2] = -x[1], x[2] + np.pi
    assert not prob.in_front(x)


# --- lens distortion from the lines (plumb line) ------------------------------------------

def test_undistort_inverts_the_radial_model():
    from lib.calibration.lines import distort, undistort

    rng = np.random.default_rng(0)
    uv = rng.uniform([0, 0], SIZE, (200, 2))
    for k1, k2 in ((-0.05, 0.0), (-0.15, 0.0), (0.08, -0.01), (-0.1, 0.02)):
        d = distort(uv, 1000.0, 960.0, 540.0, k1, k2)
        assert np.abs(undistort(d, 1000.0, 960.0, 540.0, k1, k2) - uv).max() < 1e-6
    # the model of lib.camera.PinholeCamera
    cam = camera(k1=-0.1)
    X = np.array([[5.0, -3.0], [30.0, 6.0], [45.0, 0.0]])
    raw = cam.project(X)
    f, cx, cy = cam.K[0, 0], cam.K[0, 2], cam.K[1, 2]
    assert np.allclose(undistort(raw, f, cx, cy, -0.1), cam.project(X, distort=False), atol=1e-6)


def _distorted_scene(k1: float):
    import copy

    import yaml

    from lib.simulate import build_scene

    P = yaml.safe_load((paths.ROOT / "params" / "sim-brake4-30.yaml").read_text())
    spec = copy.deepcopy(P["scene"])
    spec["camera"]["k1"] = k1
    return build_scene(spec, source="sim-brake4-30 with k1")


def test_k1_from_polylines_and_the_stage_lens_block(data_root):
    """sim-brake4-30's camera with k1 = -0.05: the simulator writes polylines; the fit
    recovers k1 within 10 % (benchmarks/calibration_lines_matrix.py --k1 for the matrix), and
    the stage writes the lens as camera {K, dist} that Calibration's (OpenCV) projections use."""
    import json

    from lib import calibration as C

    sc = _distorted_scene(-0.05)
    seg = sc.segments_table()
    assert "points" in seg and (seg.points.str.len() > 0).sum() >= 4
    lc = fit_lines(seg, sc.camera.image_size, sigma_px=0.5, distortion="k1")
    assert lc.params["k1"] == pytest.approx(-0.05, rel=0.10)
    assert abs(lc.params["k1"] + 0.05) < 4 * lc.to_dict()["param_sigma"]["k1"]
    # without the lens term the same lines are bent: far worse chi-square
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        flat = fit_lines(seg, sc.camera.image_size, sigma_px=0.5)
    assert flat.variance_factor > 3 * lc.variance_factor
    src = _lines_crossing(data_root, seg)
    cal = C.calibrate("x", {"calibration": {"source": "lines", "n_monte_carlo": 50,
                                            "image_size": list(sc.camera.image_size),
                                            "lines": {"distortion": "k1"}}})
    d = json.loads(paths.calibration_file("x").read_text())
    assert d["camera"]["dist"][0] == pytest.approx(lc.params["k1"])
    assert d["pixel_model"].startswith("undistorted")
    g = np.array([[x, y] for x in (0.0, 20.0, 40.0) for y in (-5.0, 0.0, 5.0)])
    uv = sc.camera.project(g)
    assert np.allclose(cal.image_to_world(uv, warn=False), lc.image_to_world(uv), atol=1e-4)
    assert np.allclose(cal.world_to_image(lc.image_to_world(uv)), uv, atol=1e-3)
    assert str(src) in json.dumps(d["provenance"])


def test_homography_samples_carry_the_lens_draws():
    """With k1 fitted (sim-brake4-30's camera, k1 = -0.05), eq. (13): the spread of a distance
    over the H samples (pixels undistorted with the fitted lens, as every consumer does) is that
    of the reference -- the exact distance under each drawn parameter vector, its own lens
    included -- and of the delta method; the draws' own homographies with the lens held at its
    fit miss it by over 10 % here."""
    sc = _distorted_scene(-0.05)
    seg = sc.segments_table()
    lc = fit_lines(seg, sc.camera.image_size, sigma_px=0.5, distortion="k1")
    ends = np.vstack([seg[["u1", "v1"]].to_numpy(float), seg[["u2", "v2"]].dropna().to_numpy(float)])
    uv = sc.camera.project(np.array([[0.0, -5.0], [40.0, 5.0], [10.0, 6.0], [30.0, -6.0]]))
    pairs = ((0, 1), (2, 3))
    und = np.column_stack([lc.undistort(uv), np.ones(len(uv))])

    def spread(Hs):
        q = np.einsum("nij,kj->nki", Hs, und)
        w = q[..., :2] / q[..., 2:]
        return np.array([np.std(np.linalg.norm(w[:, b] - w[:, a], axis=1)) for a, b in pairs])

    X = np.random.default_rng(1).multivariate_normal(lc.x, lc.cov, size=400, method="eigh")
    exact = np.array([np.std([np.linalg.norm(lc._world(x, uv[[b]]) - lc._world(x, uv[[a]]))
                              for x in X]) for a, b in pairs])
    new = spread(lc.homography_samples(400, rng=1, region_uv=ends))
    held = spread(np.stack([lc._H(x) for x in X]))
    _, s = lc.distance(uv[[0, 2]], uv[[1, 3]])
    assert np.allclose(new, exact, rtol=0.08)
    assert np.allclose(new, s, rtol=0.15)
    assert np.all(np.abs(held / exact - 1) > 0.10)


def test_polyline_cells_are_checked():
    rows = scene(camera())
    rows[0]["points"] = "10 20; 30"
    with pytest.raises(CalibrationError, match=r"id lane0: field points: item 2 '30' is not 'u v'"):
        validate_segments(rows, image_size=SIZE)
    rows[0]["points"] = "10 20; 5000 30"
    with pytest.raises(CalibrationError, match=r"id lane0: field points: point 2 .* outside the image"):
        validate_segments(rows, image_size=SIZE)
    rows[0]["points"] = ""
    k = next(i for i, r in enumerate(rows) if r["kind"] == "length")
    rows[k]["points"] = "10 20"
    with pytest.raises(CalibrationError, match=r"only along / across lines can be polylines"):
        validate_segments(rows, image_size=SIZE)
    with pytest.raises(CalibrationError, match="distortion must be one of none, k1, k1k2"):
        fit_lines(scene(camera()), SIZE, distortion="k3")

"""Unit tests of lib.trajectory and lib.validation."""
from __future__ import annotations

import json
import warnings

import numpy as np
import pandas as pd
import pytest

from lib import params as params_mod
from lib import trajectory as T
from lib import validation as V

#: Nominal car [length, width, height] (m): the schema default of trajectory.vehicle_dims.car.
CAR_DIMS = params_mod.defaults("trajectory", "vehicle_dims")["car"]


def make_camera(yaw_deg=45.0, height=15.0, dist=40.0, f=900.0, size=(1920, 1080)):
    """Pinhole camera aimed at the world origin (same geometry as the simulator's)."""
    yaw = np.radians(yaw_deg)
    C = np.array([-dist * np.cos(yaw), -dist * np.sin(yaw), height])
    fwd = -C / np.linalg.norm(C)
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.vstack([right, down, fwd])
    K = np.array([[f, 0, size[0] / 2], [0, f, size[1] / 2], [0, 0, 1.0]])
    return T.PinholeCamera(K, R, -R @ C), size


def calib_of(cam, size):
    Hw2i = cam.K @ np.column_stack([cam.R[:, 0], cam.R[:, 1], cam.t])
    return T.HomographyCalibration(np.linalg.inv(Hw2i), image_size=list(size))


@pytest.fixture
def rng():
    return np.random.default_rng(5)


def braking_scene(cam, t, v0=13.9, tb=2.0, d=4.0, y=-1.75, x0=-25.0, noise_px=0.0, rng=None,
                  shape="sedan"):
    tau = np.clip(t - tb, 0, v0 / d)
    s = v0 * np.minimum(t, tb) + v0 * tau - 0.5 * d * tau ** 2
    v = np.where(t < tb, v0, np.maximum(v0 - d * (t - tb), 0))
    a = np.where((t >= tb) & (t < tb + v0 / d), -d, 0.0)
    x = x0 + s
    xy = np.column_stack([x, np.full_like(x, y)])
    boxes = T.cuboid_boxes(cam, xy, 0.0, CAR_DIMS, shape)
    if noise_px:
        boxes = boxes + rng.normal(0, noise_px, boxes.shape)
    phase = np.where(t < tb, "cruise", np.where(t < tb + v0 / d, "brake", "stopped"))
    tracks = pd.DataFrame({"frame": np.arange(t.size), "t": t, "track_id": 1, "class": "car",
                           "score": 1.0, "x1": boxes[:, 0], "y1": boxes[:, 1],
                           "x2": boxes[:, 2], "y2": boxes[:, 3], "matched": True})
    truth = pd.DataFrame({"frame": np.arange(t.size), "t": t, "vehicle_id": "v01", "cls": "car",
                          "x": x, "y": xy[:, 1], "s": s, "v": v, "a": a, "phase": phase,
                          "x1": boxes[:, 0], "y1": boxes[:, 1], "x2": boxes[:, 2],
                          "y2": boxes[:, 3], "visibility": 1.0})
    return tracks, truth


# ---- camera and reference points -----------------------------------------------------------

@pytest.mark.parametrize("yaw", [10.0, 30.0, 60.0, 80.0])
def test_camera_from_homography(yaw):
    cam, size = make_camera(yaw)
    rec = T.camera_of(calib_of(cam, size))
    assert rec.K[0, 0] == pytest.approx(900.0, rel=1e-6)
    np.testing.assert_allclose(rec.center, cam.center, atol=1e-6)
    X = np.array([[3.0, -2.0, 1.2], [-10.0, 4.0, 0.0]])
    np.testing.assert_allclose(rec.project(X), cam.project(X), atol=1e-6)


def test_camera_needs_principal_point():
    cam, size = make_camera(40)
    cal = calib_of(cam, size)
    cal.image_size = None
    with pytest.raises(T.TrajectoryError, match="image_size"):
        T.camera_of(cal)


def test_footprint_fit_recovers_centre():
    cam, size = make_camera(35)
    xy = np.array([[-12.0, -1.75], [0.0, 1.75], [15.0, -5.25]])
    head = np.array([0.0, np.pi, 0.0])
    dims = np.tile(CAR_DIMS, (3, 1))
    boxes = T.cuboid_boxes(cam, xy, head, dims, "sedan")
    init = xy + np.array([[2.0, 1.0], [-1.5, 0.5], [1.0, -1.0]])
    fit = T.fit_footprint(cam, boxes, head, dims, init, shape="sedan")
    np.testing.assert_allclose(fit, xy, atol=1e-3)


def test_footprint_on_line_recovers_positions_along_the_path():
    cam, size = make_camera(80, height=10.0, dist=60.0, f=1400.0)
    s = np.linspace(-30.0, 30.0, 25)
    u = np.array([1.0, 0.0])
    xy = np.column_stack([s, np.full_like(s, -1.75)])
    dims = np.tile(CAR_DIMS, (len(s), 1))
    boxes = T.cuboid_boxes(cam, xy, np.zeros(len(s)), dims, "sedan")
    p0 = np.column_stack([s + 1.5, np.full_like(s, -1.75)])   # start 1.5 m off, on the line
    fit = T.fit_footprint_on_line(cam, boxes, p0, u, dims, 1.0, shape="sedan")
    np.testing.assert_allclose(fit, xy, atol=1e-3)


def test_straight_path_keeps_a_lane_and_refuses_a_turn():
    rng = np.random.default_rng(7)
    s = np.linspace(0.0, 40.0, 200)
    lane = np.column_stack([s, 1.75 + rng.normal(0, 0.1, s.size)])
    whole = np.ones(s.size, dtype=bool)
    line = T.straight_path(lane, whole, 10.0, 0.35, 1.5)
    assert line is not None
    c, u = line
    assert abs(abs(u[0]) - 1.0) < 1e-3 and abs(c[1] - 1.75) < 0.03
    a = np.linspace(0.0, np.pi / 2, 200)                  # a right turn of radius 12 m
    turn = np.column_stack([12 * np.sin(a), 12 * (1 - np.cos(a))])
    assert T.straight_path(turn, whole, 10.0, 0.35, 1.5) is None
    change = lane.copy()                                   # a lane change of 3.5 m
    change[100:, 1] += 3.5
    assert T.straight_path(change, whole, 10.0, 0.35, 1.5) is None
    assert T.straight_path(lane[:20], whole[:20], 10.0, 0.35, 1.5) is None   # 3.5 m long


def test_footprint_on_line_is_deaf_to_vertical_edge_noise_along_the_road():
    """Side view 28 deg off the travel normal at 60 m: box top / bottom noise of 0.5 px moves
    a free footprint along the road by centimetres (along the line of sight); on the line it
    stays near the pixel-limited x-edge precision."""
    cam, size = make_camera(90, height=10.0, dist=62.0, f=1400.0)
    rng = np.random.default_rng(3)
    s = np.linspace(25.0, 35.0, 300)
    xy = np.column_stack([s, np.full_like(s, 1.75)])
    dims = np.tile(CAR_DIMS, (len(s), 1))
    head = np.zeros(len(s))
    boxes = T.cuboid_boxes(cam, xy, head, dims, "sedan")
    noisy = boxes.copy()
    noisy[:, [1, 3]] += rng.normal(0, 0.5, (len(s), 2))
    free = T.fit_footprint(cam, noisy, head, dims, xy, 1.0, shape="sedan")
    c, u = T.straight_path(free, np.ones(len(s), dtype=bool), 5.0, 0.35, 1.5)
    p0 = c + ((free - c) @ u)[:, None] * u[None, :]
    on = T.fit_footprint_on_line(cam, noisy, p0, u, dims, 1.0, shape="sedan")
    err_free = np.std(free[:, 0] - s)
    err_on = np.std(on[:, 0] - s)
    assert err_free > 0.03
    assert err_on < 0.2 * err_free


def test_reference_point_errors_footprint_best():
    """Noise-free boxes: footprint error ~0; centre and bottom-centre err by metres."""
    cam, size = make_camera(30)
    t = np.arange(0, 3, 0.04)
    tracks, truth = braking_scene(cam, t, tb=10.0)
    cal = calib_of(cam, size)
    err = {}
    for ref in T.REF_POINTS:
        pos = T.project_tracks(tracks, cal, {"ref_point": ref}).merge(truth, on="frame")
        assert len(pos) > 30
        err[ref] = float(np.median(np.hypot(pos.x_raw - pos.x, pos.y_raw - pos.y)))
    assert err["footprint"] < 0.01
    assert err["center"] > 0.5 and err["bottom_center"] > 0.5


# ---- kinematics -----------------------------------------------------------------------------

def test_build_kinematics_contract_and_accuracy(rng):
    cam, size = make_camera(45)
    t = np.arange(0, 7, 0.04)
    tracks, truth = braking_scene(cam, t, noise_px=0.5, rng=rng)
    kin = T.build_kinematics(tracks, calib_of(cam, size), {})
    assert list(kin.columns) == T.KINEMATICS_COLUMNS
    assert kin["track_id"].dtype == np.int64 and kin["frame"].dtype == np.int64
    assert len(kin) == len(tracks)
    np.testing.assert_array_equal(kin["t"].to_numpy(), t)       # same time base
    assert kin["smoother"].iloc[0] == "rts" and kin["ref_point"].iloc[0] == "footprint"
    assert not kin.isna().any().any()
    json.loads(kin["smoother_params"].iloc[0])
    assert (np.diff(kin["s"]) >= -1e-9).all()
    ev = V.evaluate(kin, truth, tracks)
    m = ev["metrics"]
    # a step of 4 m/s^2 placed one frame off costs ~0.35 m/s^2 of RMSE on this short track
    assert m["v"]["rmse"] < 0.15 and m["a"]["rmse"] < 0.5
    b = ev["braking"][0]
    assert abs(b["mean_decel_err_ms2"]) < 0.1
    assert abs(b["onset_lag_xcorr_s"]) < 0.1
    # heading along +x, acceleration signed along travel (negative while braking)
    assert np.allclose(kin["heading"].iloc[:40], 0.0, atol=0.05)
    assert kin.loc[(kin.t > 3) & (kin.t < 4.5), "a"].mean() < -3.5


@pytest.mark.parametrize("method", ["savgol", "spline", "butterworth"])
def test_second_pass_linear_smoothers(method, rng):
    cam, size = make_camera(60)
    t = np.arange(0, 6, 0.04)
    tracks, truth = braking_scene(cam, t, v0=10.0, tb=20.0, noise_px=0.5, rng=rng)   # constant speed
    P = T.with_smoother({}, method)
    kin = T.build_kinematics(tracks, calib_of(cam, size), P)
    assert kin["smoother"].iloc[0] == method
    m = V.evaluate(kin, truth, tracks)["metrics"]
    assert m["v"]["rmse"] < 0.15


def test_gap_segments_and_reference_points(rng):
    cam, size = make_camera(45)
    t = np.arange(0, 7, 0.04)
    tracks, truth = braking_scene(cam, t, v0=10.0, tb=20.0)
    gap = (tracks.t > 2.5) & (tracks.t < 4.5)      # 2 s gap
    kin = T.build_kinematics(tracks[~gap], calib_of(cam, size), {"ref_point": "center"})
    assert sorted(kin["segment"].unique()) == [0, 1]
    assert (kin["ref_point"] == "center").all()
    # s keeps increasing across the gap
    assert kin["s"].iloc[-1] > 60
    assert len(kin) == int((~gap).sum())


def test_bad_tracks(rng):
    cam, size = make_camera(45)
    cal = calib_of(cam, size)
    t = np.arange(0, 4, 0.04)
    tracks, _ = braking_scene(cam, t, v0=10.0, tb=20.0)
    dup = pd.concat([tracks, tracks.iloc[[10]].assign(frame=999)])
    with pytest.raises(T.TrajectoryError, match=r"track 1: duplicated or non-monotonic"):
        T.build_kinematics(dup, cal, {})
    short = pd.concat([tracks, tracks.iloc[:2].assign(track_id=7, t=[9.0, 9.04])])
    with pytest.warns(T.TrajectoryWarning, match=r"track 7 skipped: 2 sample"):
        kin = T.build_kinematics(short, cal, {})
    assert set(kin.track_id) == {1}
    nanbox = tracks.copy()
    nanbox.loc[5, "x1"] = np.nan
    with pytest.warns(T.TrajectoryWarning, match=r"1 row\(s\) with NaN box"):
        kin = T.build_kinematics(nanbox, cal, {})
    assert len(kin) == len(tracks) - 1
    with pytest.raises(T.TrajectoryError, match="trajectory.ref_point"):
        T.build_kinematics(tracks, cal, {"ref_point": "roof"})
    empty = T.build_kinematics(tracks.iloc[:0], cal, {})
    assert list(empty.columns) == T.KINEMATICS_COLUMNS and len(empty) == 0


def test_border_boxes_dropped():
    cam, size = make_camera(45)
    t = np.arange(0, 3, 0.04)
    tracks, _ = braking_scene(cam, t, v0=10.0, tb=20.0)
    tracks.loc[:4, "y2"] = size[1]                     # cut by the frame
    pos = T.project_tracks(tracks, calib_of(cam, size), {})
    assert len(pos) == len(tracks) - 5


def test_params_schema_sections(tmp_path):
    P = params_mod.validate({"crossing": "x"})
    assert P["trajectory"]["smoother"] == "rts" and P["trajectory"]["gap_alpha"] == 5.0
    assert P["validation"]["settle_s"] == 1.0 and P["sweep"]["score_weights"]["v"] == 1.0
    with pytest.raises(params_mod.ParamsError, match=r"trajectory.butterworth.cutoff_hz"):
        params_mod.validate({"crossing": "x", "trajectory": {"butterworth": {"cutoff_hz": -1}}})
    with pytest.raises(params_mod.ParamsError, match=r"unknown key"):
        params_mod.validate({"crossing": "x", "trajectory": {"smoothr": "rts"}})


# ---- validation ----------------------------------------------------------------------------

def test_validation_windows_and_lag():
    t = np.arange(0, 8, 0.04)
    tb, d, v0 = 3.0, 4.0, 13.9
    a_true = np.where((t >= tb) & (t < tb + v0 / d), -d, 0.0)
    phase = np.where(t < tb, "cruise", np.where(t < tb + v0 / d, "brake", "stopped"))
    truth = pd.DataFrame({"frame": np.arange(t.size), "t": t, "vehicle_id": "v01",
                          "x": t, "y": 0.0, "s": t, "v": 1.0, "a": a_true, "phase": phase})
    shift = 5                                          # estimate 0.2 s late
    a_est = np.r_[np.zeros(shift), a_true[:-shift]]
    kin = pd.DataFrame({"track_id": 3, "frame": np.arange(t.size), "t": t, "x": t, "y": 0.0,
                        "s": t, "v": 1.0, "a": a_est})
    assoc = V.associate(truth, kinematics=kin)
    assert assoc.iloc[0]["vehicle_id"] == "v01" and assoc.iloc[0]["method"] == "distance"
    j = V.join(kin, truth, assoc)
    ev = j["eval"].to_numpy()
    assert not ev[t < 1.0].any() and not ev[(t >= tb) & (t < tb + 1)].any() and ev[(t > 1.2) & (t < 2.9)].all()
    b = V.braking(j, truth)[0]
    assert b["onset_lag_xcorr_s"] == pytest.approx(0.2, abs=0.02)
    assert b["onset_lag_half_s"] == pytest.approx(0.2, abs=0.03)
    m = V.metrics(j)
    assert m["s"]["rmse"] == pytest.approx(0.0) and m["v"]["rmse"] == pytest.approx(0.0)
    row = V.table_row(m, (30, "brake4"))
    assert row["s_rmse_study"] == 1.25 and row["profile"] == "50, -4"


def test_sweep_and_recommend(rng):
    cam, size = make_camera(45)
    t = np.arange(0, 7, 0.04)
    tracks, truth = braking_scene(cam, t, noise_px=0.5, rng=rng)
    pos = T.project_tracks(tracks, calib_of(cam, size), {})
    assoc = V.associate(truth, tracks=tracks)
    sw = V.sweep(pos, truth, assoc, {}, {"methods": ["butterworth", "rts"],
                                         "grid": {"butterworth": {"cutoff_hz": [0.3, 1.0, 20.0], "order": [2]},
                                                  "rts": {"jerk_ms3": [0.3], "robust_jerk": [0.0, 2.0]}}})
    assert len(sw) == 5
    assert sw.loc[sw.cutoff_hz == 20.0, "error"].str.contains("Nyquist").all()
    rec = V.recommend(sw)
    assert set(rec["per_smoother"]) == {"butterworth", "rts"}
    assert rec["trajectory"]["smoother"] in ("butterworth", "rts")


# ---- stage entry points (notebooks 40, 45, 60) on a temporary data root --------------------

def test_stage_functions_write_artefacts(data_root, rng):
    import yaml

    from lib import calibration as C
    from lib import paths, provenance

    cam, size = make_camera(45)
    t = np.arange(0, 7, 0.04)
    tracks, truth = braking_scene(cam, t, noise_px=0.5, rng=rng)
    name = "unit-scene"
    cal = C.Calibration(H=calib_of(cam, size).H_image_to_world, method="dlt",
                        image_size=list(size))
    cal.save(paths.calibration_file(name))
    provenance.write_parquet(paths.tracks_file(name, "cam1"), tracks)
    paths.truth_file(name, "cam1").parent.mkdir(parents=True)
    truth.to_csv(paths.truth_file(name, "cam1"), index=False)
    P = params_mod.validate({
        "crossing": name,
        "validation": {"study_case": {"yaw_deg": 60, "profile": "brake4"},
                       "ref_points": ["center", "footprint"]},
        "sweep": {"methods": ["butterworth"],
                  "grid": {"butterworth": {"cutoff_hz": [0.5, 1.0], "order": [2]}}}})
    kin, msgs = T.run_clip(name, "cam1", P)
    stored = pd.read_parquet(paths.kinematics_file(name, "cam1"))
    assert list(stored.columns) == T.KINEMATICS_COLUMNS and len(stored) == len(kin)
    assert provenance.read_parquet_provenance(paths.kinematics_file(name, "cam1"))["stage"] == T.STAGE
    doc, joined = V.validate_crossing(name, P)
    saved = json.loads(paths.processed_file(name, "validation.json").read_text())
    row = saved["table_row"]
    assert row["yaw_deg"] == 60 and row["v_rmse_study"] == 0.62 and row["v_rmse"] < 0.15
    refs = saved["clips"]["cam1"]["ref_points"]
    assert refs["footprint"]["metrics"]["pos"]["rmse"] < refs["center"]["metrics"]["pos"]["rmse"]
    sw, rec = V.sweep_crossing(name, P)
    assert len(pd.read_csv(paths.processed_file(name, "smoothing_sweep.csv"))) == 2
    ry = yaml.safe_load(paths.processed_file(name, "smoothing.recommended.yaml").read_text())
    assert ry["trajectory"]["smoother"] == "butterworth"


def test_truth_as_tracks_contract():
    from lib import validation

    truth = pd.DataFrame({"frame": [0, 0, 1], "t": [0.0, 0.0, 0.04], "vehicle_id": ["v02", "v01", "v01"],
                          "cls": ["car"] * 3, "x1": [1.0, 10.0, 11.0], "y1": [2.0] * 3,
                          "x2": [5.0, 20.0, 21.0], "y2": [6.0] * 3, "visibility": [0.4, 1.0, 0.9]})
    tr = validation.truth_as_tracks(truth, 0.0, np.random.default_rng(0))
    assert list(tr["track_id"]) == [1, 1] and tr["matched"].all()      # v02 row hidden (0.4)
    assert tr["x1"].tolist() == [10.0, 11.0] and tr["frame"].dtype == np.int64
    noisy = validation.truth_as_tracks(truth, 1.0, np.random.default_rng(0), min_visibility=0.0)
    assert len(noisy) == 3 and not np.allclose(noisy["x1"], [1.0, 10.0, 11.0])


def test_bridge_standstills_only_where_the_vehicle_stood():
    """Two gaps: across the first the positions agree (the vehicle stood while lost: one
    segment), across the second the vehicle moved 4 m (a real gap: segments split)."""
    n = 30
    u = np.linspace(0, 1, n)
    xy = np.r_[np.c_[5 * (1 - (1 - u) ** 2), np.zeros(n)],          # braking to a stop
               np.c_[np.full(n, 5.02), np.zeros(n)],          # standing after gap 1
               np.c_[np.linspace(9, 12, n), np.zeros(n)]]     # moved 4 m in gap 2
    seg = np.repeat([0, 1, 2], n)
    out = T.bridge_standstills(xy, seg, np.full(xy.shape, 0.05))
    assert out.tolist() == [0] * (2 * n) + [1] * n
    # far from the camera (1 m noise) even the 4 m jump agrees within 3 sigma; the
    # displacement cap keeps it a gap
    out2 = T.bridge_standstills(xy, seg, np.full(xy.shape, 3.0))
    assert out2.tolist() == [0] * (2 * n) + [1] * n
    assert T.bridge_standstills(xy, seg, np.full(xy.shape, 3.0), max_disp_m=10).max() == 0


def standing_car():
    """Camera, times, tracks with ``split``/``edges`` columns (all whole boxes) and truth of a
    car braking from 10 m/s at 4 m/s^2 that stands from 3 s to 7 s."""
    cam, size = make_camera(60)
    t = np.arange(0, 7, 0.04)
    tracks, truth = braking_scene(cam, t, v0=10.0, tb=0.5, d=4.0)
    tracks["split"], tracks["edges"] = False, 15
    return cam, size, t, tracks, truth


def test_split_rows_without_a_measured_edge_are_not_measured():
    """A split part inside a blob (``edges == 0``: placed by the tracker's prediction alone)
    carries no measurement: the trajectory stage drops it like a Kalman-only row."""
    cam, size, t, tracks, truth = standing_car()
    none = (t >= 5.5) & (t < 5.8)
    tracks.loc[none, ["split", "edges"]] = [True, 0]
    tracks.loc[none, ["x1", "x2"]] += 30.0
    pos = T.project_tracks(tracks, calib_of(cam, size), {"ref_point": "footprint"})
    assert len(pos) == len(tracks) - int(none.sum())
    assert not pos["frame"].isin(tracks.loc[none, "frame"]).any()
    pos = pos.merge(truth[["frame", "x", "y"]], on="frame")
    assert float(np.hypot(pos.x_raw - pos.x, pos.y_raw - pos.y).max()) < 0.02


def test_partial_boxes_of_a_standing_car_keep_its_footprint():
    """A standing car whose box is split (only x1 and y2 measured, the other edges taken from
    the tracker's prediction, here 8-12 px off): the partial boxes keep the footprint of the
    whole ones, because their heading comes from the whole boxes' path (taken from their own
    footprints, the heading turned and moved them by decimetres)."""
    cam, size, t, tracks, truth = standing_car()
    part = (t >= 4.0) & (t < 5.0)
    tracks.loc[part, ["split", "edges"]] = [True, 9]
    tracks.loc[part, "x2"] += 12.0                                  # unmeasured edges
    tracks.loc[part, "y1"] -= 8.0
    pos = T.project_tracks(tracks, calib_of(cam, size), {"ref_point": "footprint"})
    assert len(pos) == len(tracks)
    pos = pos.merge(truth[["frame", "x", "y"]], on="frame")
    at_part = pos["frame"].isin(tracks.loc[part, "frame"]).to_numpy()
    err = np.hypot(pos.x_raw - pos.x, pos.y_raw - pos.y).to_numpy()
    assert float(err[at_part].max()) < 0.02
    assert float(err[~at_part].max()) < 0.02


def test_size_jumps_flag_merged_boxes_not_noise_or_growth():
    """A few boxes 40 % taller than their neighbours are flagged; a 20 % jump (edge noise of a
    background-subtraction box) is not, nor a 30 % jump on a 25 px box (within its edge
    noise), nor a slow change of the size ratio."""
    rng = np.random.default_rng(3)
    n = 100
    t = np.arange(n) * 0.04
    ratio = np.column_stack([np.full(n, 1.05), np.full(n, 0.97)]) * (1 + rng.normal(0, 0.01, (n, 2)))
    ratio[40:43, 1] *= 1.4
    meas = np.ones((n, 4), dtype=bool)
    big = np.tile([0.0, 0.0, 200.0, 100.0], (n, 1))
    flagged = T.size_jumps(np.ones(n, int), t, big, ratio, meas)
    assert np.flatnonzero(flagged).tolist() == [40, 41, 42]
    noisy = ratio.copy()
    noisy[40:43, 1] = 0.97 * 1.2
    assert not T.size_jumps(np.ones(n, int), t, big, noisy, meas).any()
    small = np.tile([0.0, 0.0, 50.0, 25.0], (n, 1))
    r2 = ratio.copy()
    r2[40:43, 1] = 0.97 * 1.3
    assert not T.size_jumps(np.ones(n, int), t, small, r2, meas).any()
    slow = np.column_stack([np.linspace(1.0, 1.3, n), np.ones(n)])
    assert not T.size_jumps(np.ones(n, int), t, big, slow, meas).any()
    # a dimension with an unmeasured edge is not judged
    meas[40:43, 1] = False
    assert not T.size_jumps(np.ones(n, int), t, big, ratio, meas).any()


def test_partial_sigma_ratio_is_the_along_track_sd_of_the_footprint_fit():
    """Eq. (1) against the full least-squares covariance: ``h^T (J^T W J)^-1 h`` with the
    Jacobian taken in world x / y; a whole box gives 1, a single measured edge does not fix
    the along-track position (inf), two edges fix it worse than four."""
    cam, _ = make_camera(160.0)
    xy = np.array([[-12.0, -1.75], [5.0, -1.75], [20.0, 1.75]])
    hd = np.array([0.0, 0.0, 0.3])
    meas = np.array([[True, True, True, True], [True, False, False, True],
                     [True, False, False, False]])
    r = T.partial_sigma_ratio(cam, xy, hd, CAR_DIMS, meas, top_weight=1.0)
    assert r[0] == pytest.approx(1.0)
    assert np.isinf(r[2])

    def var_h(i, m):
        eps = 1e-4
        def box(p):
            return T.cuboid_boxes(cam, p, hd[i], CAR_DIMS, "sedan")[0]

        J = np.column_stack([(box(xy[i:i + 1] + eps * e) - box(xy[i:i + 1] - eps * e)) / (2 * eps)
                             for e in (np.array([1.0, 0]), np.array([0, 1.0]))])
        A = J.T @ np.diag(m.astype(float)) @ J
        h = np.array([np.cos(hd[i]), np.sin(hd[i])])
        return float(h @ np.linalg.solve(A, h))

    ref = np.sqrt(var_h(1, meas[1]) / var_h(1, np.ones(4, bool)))
    assert r[1] == pytest.approx(ref, rel=1e-3)
    assert 1.0 < r[1] < 3.0


def test_partial_boxes_that_do_not_fix_the_along_track_position_are_not_measured():
    """A car coming towards the camera brakes while its box is split with only the left edge
    measured and the others from a constant-velocity prediction (a tracker running ahead):
    those rows are dropped, so no footprint runs ahead of the car (fitted to the measured edge
    alone with two free unknowns they lie up to metres ahead; on the track's straight path,
    where one unknown is left, they do not)."""
    cam, size = make_camera(160.0)
    t = np.arange(0, 6, 0.04)
    tracks, truth = braking_scene(cam, t, v0=10.0, tb=1.5, d=3.0, x0=-20.0)
    ahead, _ = braking_scene(cam, t, v0=10.0, tb=99.0, x0=-20.0)
    part = (t >= 2.0) & (t < 3.5)
    tracks["split"], tracks["edges"] = False, 15
    tracks.loc[part, ["split", "edges"]] = [True, 1]
    tracks.loc[part, ["y1", "x2", "y2"]] = ahead.loc[part, ["y1", "x2", "y2"]].to_numpy()
    calib = calib_of(cam, size)
    with pytest.warns(T.TrajectoryWarning, match="partial_sigma_ratio"):
        pos = T.project_tracks(tracks, calib, {"ref_point": "footprint"})
    assert not pos["frame"].isin(tracks.loc[part, "frame"]).any()
    assert len(pos) == len(tracks) - int(part.sum())
    pos = pos.merge(truth[["frame", "x", "y"]], on="frame")
    assert float(np.hypot(pos.x_raw - pos.x, pos.y_raw - pos.y).max()) < 0.02
    free = {"ref_point": "footprint", "partial_sigma_ratio": 0,
            "straight_path": {"enabled": False}}
    kept = T.project_tracks(tracks, calib, free).merge(truth[["frame", "x", "y"]], on="frame")
    assert float(np.hypot(kept.x_raw - kept.x, kept.y_raw - kept.y).max()) > 0.5
    # on the track's straight path the one measured edge is enough (one unknown per box)
    on = T.project_tracks(tracks, calib, {**free, "straight_path": {"enabled": True}})
    on = on.merge(truth[["frame", "x", "y"]], on="frame")
    assert float(np.hypot(on.x_raw - on.x, on.y_raw - on.y).max()) < 0.02


def test_a_short_miss_while_braking_is_bridged_not_split():
    """0.8 s without a measured box while the car brakes (a blob merged with the car ahead,
    dropped by box_gate) is longer than gap_s, but the car's own motion explains it
    (bridge_motion): the track stays one segment and the smoother carries the speed through
    the miss; without bridge_motion it splits, and a 2 s miss (> max_gap_s) splits."""
    cam, size = make_camera(45)
    t = np.arange(0, 7, 0.04)
    tracks, truth = braking_scene(cam, t, v0=12.0, tb=1.5, d=3.0)
    miss = (t > 2.4) & (t < 3.2)
    cal = calib_of(cam, size)
    kin = T.build_kinematics(tracks[~miss], cal, {})
    assert kin["segment"].nunique() == 1
    k = kin.merge(truth[["frame", "v"]], on="frame", suffixes=("", "_true"))
    around = (k.t > 2.0) & (k.t < 3.6)
    assert float(np.abs(k.v - k.v_true)[around].max()) < 0.3
    off = {"bridge_motion": {"enabled": False}}
    assert T.build_kinematics(tracks[~miss], cal, off)["segment"].nunique() == 2
    long = (t > 2.4) & (t < 4.4)
    assert T.build_kinematics(tracks[~long], cal, {})["segment"].nunique() == 2


@pytest.mark.parametrize("other", ["next_lane", "oncoming", "behind"])
def test_a_gap_where_the_tracker_switched_vehicles_is_kept(other):
    """The track follows one car, misses 1 s, then continues on another vehicle: one in the
    next lane at the same speed (3.5 m across), one coming the other way, or the car 15 m
    behind in the same lane. The motion does not explain the gap (eqs. 2-3 or the reversal
    test of bridge_motion), so the track stays split there."""
    t = np.arange(0, 6, 0.04)
    x = -30 + 10.0 * t
    y = np.full_like(t, -1.75)
    vx = np.full_like(t, 10.0)
    after = t >= 3.0
    if other == "next_lane":
        y[after] = 1.75
    elif other == "oncoming":
        x[after] = 40 - 10.0 * (t[after] - 3.0)
        vx[after] = -10.0
    else:
        x[after] -= 15.0
    xs = np.column_stack([x, y])
    vv = np.column_stack([vx, np.zeros_like(t)])
    miss = (t > 2.0) & (t < 3.0)
    keep = ~miss
    seg = (t[keep] >= 3.0).astype(np.int64)
    out = T.bridge_motion(t[keep], xs[keep], vv[keep], seg)
    assert out.max() == 1
    same = np.column_stack([-30 + 10.0 * t, np.full_like(t, -1.75)])
    assert T.bridge_motion(t[keep], same[keep], np.column_stack([np.full_like(t, 10.0),
                                                                  np.zeros_like(t)])[keep],
                           seg).max() == 0


def _pos(tid, t, x, y):
    return pd.DataFrame({"track_id": tid, "frame": np.round(t / 0.04).astype(int), "t": t,
                         "x_raw": x, "y_raw": y, "matched": True})


def test_link_tracks_joins_a_restarted_track_and_nothing_else():
    """A car braking at 3 m/s^2 is lost for 0.4 s and started again under id 2: joined to
    id 1. A car in the next lane (id 3) and an oncoming one (id 4) that start at the same
    time are not candidates; with a second plausible continuation (id 5, 1 m behind id 2)
    the tracker's ids are left alone."""
    t = np.arange(0, 6, 0.04)
    x = -30 + 12.0 * t - 1.5 * t ** 2
    a, b = t < 3.0, t >= 3.4
    pos = pd.concat([_pos(1, t[a], x[a], -1.75), _pos(2, t[b], x[b], -1.75),
                     _pos(3, t[b], x[b], 1.75), _pos(4, t[b], 20 - 12.0 * (t[b] - 3.4), 1.75)],
                    ignore_index=True)
    out, pairs = T.link_tracks(pos)
    assert pairs == [(1, 2)]
    assert sorted(out.track_id.unique()) == [1, 3, 4]
    assert (out[out.track_id == 1].t.diff().dropna() > 0).all()
    amb = pd.concat([pos, _pos(5, t[b], x[b] - 1.0, -1.75)], ignore_index=True)
    assert T.link_tracks(amb)[1] == []


def test_link_segments_undoes_a_tracker_swap():
    """Track 1 follows a car braking at 3 m/s^2 (X) until 3.0 s, misses it and takes the
    car behind (Y) from 5.0 s; track 2 follows a car that stands at the stop line (W) until
    2.0 s and takes X at 3.3 s. The kinematics cut track 1 at its 2 s gap and track 2 where
    it jumps 9 m back (segments of their own). link_segments joins X's two pieces
    (track 1 segment 0 -> track 2 segment 1) and leaves W and Y on tracks of their own."""
    t = np.arange(0, 8, 0.04)
    x = np.where(t < 4.0, -30 + 12.0 * t - 1.5 * t ** 2, -30 + 12.0 * 4 - 1.5 * 16)
    xy_y = -45 + 11.0 * t
    a, b, c, d = t < 3.0, t >= 5.0, t < 2.0, t >= 3.3
    pos = pd.concat([_pos(1, t[a], x[a], -1.75), _pos(1, t[b], xy_y[b], -1.75),
                     _pos(2, t[c], np.full(c.sum(), 27.0), -1.75),
                     _pos(2, t[d], x[d], -1.75)], ignore_index=True)
    pos = pos.sort_values(["track_id", "t"]).reset_index(drop=True)
    seg = np.r_[np.zeros(a.sum()), np.ones(b.sum()), np.zeros(c.sum()), np.ones(d.sum())]
    kin = pos.assign(segment=seg.astype(int))
    # rows the first pass dropped (not measured) while track 1 coasted after losing X: they
    # go with neither part (they overlap X's second piece in time)
    lost = (t >= 3.0) & (t < 3.6)
    pos = pd.concat([pos, _pos(1, t[lost], np.nan, np.nan)], ignore_index=True)
    out, pairs = T.link_segments(pos, kin)
    assert not out.duplicated(["track_id", "t"]).any()
    assert pairs == [((1, 0), (2, 1))]
    ids = {tid: g for tid, g in out.groupby("track_id")}
    assert sorted(ids) == [1, 2, 3]
    np.testing.assert_allclose(ids[1].x_raw, np.r_[x[a], x[d]])      # X, one track
    np.testing.assert_allclose(ids[2].x_raw, 27.0)                   # W
    assert set(ids[3].t) == set(t[b])                                # Y, a new id
    # a second car that could continue X as well: left alone
    amb = pd.concat([pos, _pos(5, t[d], x[d] - 1.0, -1.75)], ignore_index=True)
    kin2 = pd.concat([kin, _pos(5, t[d], x[d] - 1.0, -1.75).assign(segment=0)],
                     ignore_index=True)
    assert T.link_segments(amb, kin2)[1] == []


# ---- position jumps ---------------------------------------------------------------------

def _constant_track(rng, n=60, dt=0.04, v=20.0, noise=0.03):
    t = np.arange(n) * dt
    xy = np.column_stack([v * t, np.full(n, 2.0)]) + rng.normal(0, noise, (n, 2))
    return t, xy


def test_position_jump_found_and_stitched(rng):
    """A persistent 6 m jump at step 30 is found with its size; stitching restores the
    motion and keeps the longer run (here the samples before it) at its measured place."""
    t, xy = _constant_track(rng)
    xy[31:, 0] -= 6.0
    j = T.position_jumps(t, xy)
    assert np.flatnonzero(np.any(j != 0, axis=1)).tolist() == [30]
    np.testing.assert_allclose(j[30], [-6.0, 0.0], atol=0.25)   # noise-limited
    fixed = T.stitch_jumps(xy, j)
    np.testing.assert_array_equal(fixed[:31], xy[:31])
    step = np.diff(fixed[:, 0])
    assert np.abs(step - 20.0 * 0.04).max() < 0.2
    # the later run longer: it keeps its place and the first samples move
    t2, xy2 = _constant_track(rng)
    xy2[10:, 0] += 5.0
    f2 = T.stitch_jumps(xy2, T.position_jumps(t2, xy2))
    np.testing.assert_array_equal(f2[10:], xy2[10:])


def test_position_jumps_leave_noise_spikes_braking_and_standstill_alone(rng):
    t, xy = _constant_track(rng)
    spike = xy.copy()
    spike[20, 0] -= 3.0                           # one outlying sample: it jumps and comes back
    assert not np.any(T.position_jumps(t, spike))
    # hard braking (9 m/s^2) to a standstill at 5 frames/s, 0.1 m noise
    tt = np.arange(0, 6, 0.2)
    s = np.where(tt < 1, 20 * tt, 20 + 20 * np.minimum(tt - 1, 20 / 9) - 4.5 * np.minimum(tt - 1, 20 / 9) ** 2)
    xb = np.column_stack([s, np.zeros_like(s)]) + rng.normal(0, 0.1, (len(tt), 2))
    assert not np.any(T.position_jumps(tt, xb))
    still = rng.normal(0, 0.05, (80, 2))
    assert not np.any(T.position_jumps(np.arange(80) * 0.04, still))


def test_position_jumps_close_together_are_left_to_the_smoother(rng):
    """Two jumps three steps apart (a point flickering or a track in disorder): neither is
    removed; the same two jumps 20 steps apart are both removed, each with its own size."""
    t, xy = _constant_track(rng, n=50)
    near = xy.copy()
    near[21:, 0] += 5.0
    near[24:, 0] += 7.0
    assert not np.any(T.position_jumps(t, near))
    far = xy.copy()
    far[11:, 0] += 5.0
    far[31:, 0] += 7.0
    j = T.position_jumps(t, far)
    assert np.flatnonzero(np.any(j != 0, axis=1)).tolist() == [10, 30]
    np.testing.assert_allclose(j[[10, 30], 0], [5.0, 7.0], atol=0.25)
    fixed = T.stitch_jumps(far, j)
    assert np.abs(np.diff(fixed[:, 0]) - 0.8).max() < 0.2
    # across a segment boundary nothing is a jump
    seg = (np.arange(len(t)) >= 11).astype(int)
    only = T.position_jumps(t, far, seg)
    assert np.flatnonzero(np.any(only != 0, axis=1)).tolist() == [30]
    # far from the camera (per-sample noise 1 m) a 5 m step is within the noise
    assert not np.any(T.position_jumps(t, far, sigma=np.full((len(t), 2), 0.7)))


def test_kinematics_removes_a_jump_and_names_the_track(rng):
    t, xy = _constant_track(rng, n=100, noise=0.02)
    xy[50:, 0] += 7.0
    pos = pd.DataFrame({"track_id": 4, "frame": np.arange(len(t)), "t": t, "class": "car",
                        "matched": True, "x_raw": xy[:, 0], "y_raw": xy[:, 1],
                        "ref_point": "bottom_center"})
    with pytest.warns(T.TrajectoryWarning, match="track 4: 1 position jump"):
        kin = T.kinematics(pos, {})
    np.testing.assert_array_equal(kin["x_raw"].to_numpy(), xy[:, 0])    # raw stays raw
    assert np.abs(kin["v"] - 20.0).max() < 0.5 and np.abs(kin["a"]).max() < 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        off = T.kinematics(pos, {"jumps": {"enabled": False}})
    assert np.abs(off["a"]).max() > 5.0           # unremoved, the jump reads as braking


def test_position_outliers_flag_an_excursion_not_noise_braking_or_standstill(rng):
    """Three samples 3 m off the path that come back (a reference point that left the
    vehicle) are flagged, and only they; noise, hard braking at 5 frames/s and a standstill
    flag nothing."""
    t, xy = _constant_track(rng)
    assert not T.position_outliers(t, xy).any()
    off = xy.copy()
    off[20:23, 0] += 3.0
    assert np.flatnonzero(T.position_outliers(t, off)).tolist() == [20, 21, 22]
    tt = np.arange(0, 6, 0.2)
    s = np.where(tt < 1, 20 * tt, 20 + 20 * np.minimum(tt - 1, 20 / 9) - 4.5 * np.minimum(tt - 1, 20 / 9) ** 2)
    xb = np.column_stack([s, np.zeros_like(s)]) + rng.normal(0, 0.1, (len(tt), 2))
    assert not T.position_outliers(tt, xb).any()
    still = rng.normal(0, 0.05, (80, 2))
    assert not T.position_outliers(np.arange(80) * 0.04, still).any()
    # per-sample noise: far from the camera metres of box noise are no outliers
    assert not T.position_outliers(t, off, sigma=np.full((len(t), 2), 1.0)).any()
    # neighbours come from the sample's own segment only: a segment that starts 3 m away
    # (the vehicle seen again after a gap) is no outlier
    later = xy.copy()
    later[20:, 0] += 3.0
    assert not T.position_outliers(t, later, (np.arange(len(t)) >= 20).astype(int)).any()


def test_kinematics_drops_a_flickering_point_before_smoothing(rng):
    """A point that flickers between two places 2.5 m apart (as BrnoCompSpeed's tracked
    points do) before it settles on the second: the flicker is dropped and the settled jump
    stitched, so the speed stays that of the car; left in, the flicker reads as a speed
    spike."""
    t, xy = _constant_track(rng, n=100, noise=0.02)
    f = xy.copy()
    f[[40, 42, 44], 0] += 2.5                   # B, A, B, A, B, then B for good
    f[46:, 0] += 2.5
    pos = pd.DataFrame({"track_id": 7, "frame": np.arange(len(t)), "t": t, "class": "car",
                        "matched": True, "x_raw": f[:, 0], "y_raw": f[:, 1],
                        "ref_point": "bottom_center"})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", T.TrajectoryWarning)
        kin = T.kinematics(pos, {})
    said = " | ".join(str(w.message) for w in caught)
    assert "track 7:" in said and "outlying position" in said and "position jump" in said
    assert len(kin) < len(t) and np.abs(kin["v"] - 20.0).max() < 0.5
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        left = T.kinematics(pos, {"jumps": {"outlier_half_window": 0}})
    assert np.abs(left["v"] - 20.0).max() > 2.0

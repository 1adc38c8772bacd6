"""lib.calibration: fitting, validation, uncertainty, IO, picking helpers."""
from __future__ import annotations

import importlib.util
import json
import warnings

import numpy as np
import pandas as pd
import pytest

from lib import calibration as C
from lib import params as P
from lib import paths
from lib.geodesy import LocalFrame
from tests.conftest import require_shared

# the reference study's simulation case
H_STUDY = np.array([[0.3492052, 1.73713063, -119.63791686],
                    [-0.04197064, 1.558077, -68.04181827],
                    [-0.00002131, 0.01338669, 1]])
W_STUDY = np.array([(95.09, 86.56), (28.39, 13.96), (130.77, 4.19), (173.9, 55.53)])
FAST = {"n_monte_carlo": 50}


def _bench():
    spec = importlib.util.spec_from_file_location(
        "calibration_accuracy", paths.ROOT / "benchmarks" / "calibration_accuracy.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _study_points() -> pd.DataFrame:
    uv, _ = C.apply_h(np.linalg.inv(H_STUDY), W_STUDY)
    return pd.DataFrame({"point_id": ["A", "B", "C", "D"], "u": uv[:, 0], "v": uv[:, 1],
                         "x": W_STUDY[:, 0], "y": W_STUDY[:, 1]})


def _synthetic(n_noise: float = 0.0, seed: int = 3, dist=None):
    """8 control points of the benchmark camera (optionally with lens distortion)."""
    import cv2

    b = _bench()
    K, R, t = b.camera()
    rng = np.random.default_rng(seed)
    xy = b.control_points(rng)
    if dist is None:
        uv = b.project(K, R, t, xy)
    else:
        X = np.column_stack([xy, np.zeros(len(xy))])
        rvec, _ = cv2.Rodrigues(R)
        uv, _ = cv2.projectPoints(X, rvec, t, K, np.asarray(dist, float))
        uv = uv.reshape(-1, 2)
    uv = uv + rng.normal(0, n_noise, uv.shape) if n_noise else uv
    df = pd.DataFrame({"point_id": [f"P{i}" for i in range(len(xy))], "u": uv[:, 0],
                       "v": uv[:, 1], "x": xy[:, 0], "y": xy[:, 1]})
    return df, (K, R, t)


def _write_crossing(data_root, df_or_text, name="x"):
    p = data_root / "raw" / name / "calibration" / "points.csv"
    p.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(df_or_text, str):
        p.write_text(df_or_text)
    else:
        df_or_text.to_csv(p, index=False)
    return p


# --- the study case: homography recovered ----------------------------------------------

def test_study_case_four_points_reproduced():
    pts = C.validate_points(_study_points(), {})
    cal = C.fit(pts, FAST)
    uv = pts[["u", "v"]].to_numpy()
    assert np.abs(cal.image_to_world(uv) - W_STUDY).max() < 1e-4
    for name, m in cal.methods.items():
        assert m["rms_m"] < 1e-4, name
        Hm = np.asarray(m["H"])
        assert np.abs(C.apply_h(Hm, uv)[0] - W_STUDY).max() < 1e-4, name
    assert np.allclose(cal.H, H_STUDY, rtol=1e-6, atol=1e-9)
    assert cal.methods["dlt"]["rms_m"] < 1e-8          # own normalised DLT: exact
    assert np.abs(cal.world_to_image(W_STUDY) - uv).max() < 1e-4
    # 4 points: leave-one-out is not computable, and says so
    assert cal.loo_rms_m is None and all(r["err_m"] is None for r in cal.loo)


# --- accuracy (fast version; the benchmark averages many seeds) --------------------------

def test_synthetic_camera_accuracy_and_coverage():
    b = _bench()
    trials = [b.trial(s, n_mc=150) for s in range(6)]
    s = b.summarise(trials)
    assert s["rms_m"] < 0.06                              # benchmark: ~0.03 m, bound 0.05
    assert 0.5 < s["coverage_per_axis"] < 0.85            # Gaussian: 0.683
    assert 0.8 < s["coverage_chi2_95"] <= 1.0


# --- validation errors: message names file + problem, nothing written -------

GOOD = """point_id,u,v,x,y
A,100,400,0,0
B,900,410,20,0
C,850,150,20,30
D,200,140,0,30
E,500,250,10,15
"""

BAD_CASES = {
    "fewer_than_4": ("point_id,u,v,x,y\nA,100,400,0,0\nB,900,410,20,0\nC,850,150,20,30\n",
                     "at least 4"),
    "three_collinear_of_4": ("point_id,u,v,x,y\nA,100,400,0,0\nB,500,400,10,0\n"
                             "C,900,400,20,0\nD,500,100,10,30\n", "collinear"),
    "all_collinear": ("point_id,u,v,x,y\n" + "".join(
        f"P{i},{100 + 100 * i},{400 - 30 * i},{2 * i},{3 * i}\n" for i in range(6)),
        "all 6 control points are collinear"),
    "duplicate_id": (GOOD.replace("E,500", "D,500"), "duplicate point_id: D"),
    "duplicate_uv": (GOOD.replace("E,500,250", "E,850,150"), "duplicate image points"),
    "duplicate_world": (GOOD.replace("E,500,250,10,15", "E,500,250,20,30"),
                        "duplicate world points"),
    "empty_cell": (GOOD.replace("C,850,150,20,30", "C,850,,20,30"), "column v: empty"),
    "nan_cell": (GOOD.replace("C,850,150,20,30", "C,850,150,NaN,30"), "column x: empty"),
    "text_cell": (GOOD.replace("C,850,150,20,30", "C,850,150,twenty,30"), "not a number"),
    "missing_v": ("point_id,u,x,y\nA,1,0,0\n", "missing column(s) v"),
    "missing_world": ("point_id,u,v\nA,1,2\nB,3,4\nC,5,6\nD,7,8\n", "missing world columns"),
    "missing_y": ("point_id,u,v,x\nA,1,2,0\n", "missing column(s) y"),
    "empty_file": ("", "not a readable CSV"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input_raises_and_writes_nothing(data_root, case):
    text, needle = BAD_CASES[case]
    src = _write_crossing(data_root, text)
    with pytest.raises(C.CalibrationError) as ei:
        C.calibrate("x", {"calibration": FAST})
    msg = str(ei.value)
    assert str(src) in msg and needle in msg, msg
    assert not paths.calibration_file("x").exists()
    assert not paths.interim_dir("x").exists() or not any(paths.interim_dir("x").iterdir())


def test_inconsistent_xy_latlon_names_points(data_root):
    f = LocalFrame.enu(50.03, 15.77, 220.0)
    df = pd.read_csv(pd.io.common.StringIO(GOOD))
    lat, lon, _ = f.to_wgs84(df["x"], df["y"])
    df["lat"], df["lon"] = lat, lon
    df.loc[2, "lat"] += 1e-6        # 0.11 m off for point C
    src = _write_crossing(data_root, df)
    params = {"calibration": dict(FAST, origin={"lat": 50.03, "lon": 15.77, "h": 220.0})}
    with pytest.raises(C.CalibrationError, match=r"inconsistent world.*C \(0\.1") as ei:
        C.calibrate("x", params)
    assert str(src) in str(ei.value)
    assert not paths.calibration_file("x").exists()
    # within tolerance -> fine, and the frame is the params' ENU frame
    df.loc[2, "lat"] -= 1e-6
    _write_crossing(data_root, df)
    cal = C.calibrate("x", params)
    assert cal.world_frame["kind"] == "enu" and cal.world_frame["origin_source"] == "params"
    # without an origin in params: the origin is estimated by translation, still consistent
    cal = C.calibrate("x", {"calibration": FAST})
    assert cal.world_frame["kind"] == "enu"
    assert abs(cal.world_frame["origin"]["lat"] - 50.03) < 1e-7
    assert abs(cal.world_frame["origin"]["lon"] - 15.77) < 1e-7


def test_params_key_errors(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("clips: [cam1]\ncalibration:\n  click_sigma_px: 0.5\n")
    with pytest.raises(P.ParamsError, match=r"bad.yaml.*missing required key.*crossing"):
        P.load(p)
    p.write_text("crossing: bad\ncalibration:\n  click_sigma: 0.5\n")
    with pytest.raises(P.ParamsError, match=r"bad.yaml: calibration.*click_sigma"):
        P.load(p)
    p.write_text("crossing: bad\ncalibration:\n  ransac_reproj_threshold_m: -1\n")
    with pytest.raises(P.ParamsError, match=r"calibration.ransac_reproj_threshold_m"):
        P.load(p)
    p.write_text("crossing: bad\n")
    d = P.load(p)["calibration"]
    assert d["click_sigma_px"] == 0.5 and d["methods"] == list(C.METHODS)
    assert C.section({}) == d                            # the lib takes the schema defaults
    assert C.section({"crossing": "bad", "calibration": {"seed": 3}})["seed"] == 3


def test_en_without_crs_names_param(data_root):
    text = GOOD.replace("x,y", "e,n")
    src = _write_crossing(data_root, text)
    with pytest.raises(C.CalibrationError, match="calibration.crs") as ei:
        C.calibrate("x", {"calibration": FAST})
    assert str(src) in str(ei.value)


# --- world inputs ----------------------------------------------------------------------------

def test_latlon_and_sjtsk_inputs():
    df, _ = _synthetic()
    f = LocalFrame.enu(50.0341, 15.7733, 220.0)
    lat, lon, h = f.to_wgs84(df["x"], df["y"], 0.0)
    ll = df[["point_id", "u", "v"]].assign(lat=lat, lon=lon, h=h)
    pts = C.validate_points(ll, {})
    assert pts.attrs["world_frame"]["kind"] == "enu"
    assert pts.attrs["world_frame"]["origin_source"] == "centroid"
    cal = C.fit(pts, FAST)
    assert cal.rms_m < 1e-5           # noise-free: exact up to the plane's curvature
    # S-JTSK easting/northing, origin at the centroid
    from pyproj import Transformer

    e, n = Transformer.from_crs("EPSG:4326", "EPSG:5514", always_xy=True).transform(lon, lat)
    en = df[["point_id", "u", "v"]].assign(e=e, n=n)
    pts = C.validate_points(en, {"crs": "EPSG:5514"})
    wf = pts.attrs["world_frame"]
    assert wf["kind"] == "projected" and wf["crs"] == "EPSG:5514"
    assert abs(wf["origin"]["e"] - np.mean(e)) < 0.01
    cal = C.fit(pts, FAST)
    assert cal.rms_m < 1e-3           # Krovak scale ~0.9999 is a similarity: still a plane


# --- lens distortion -------------------------------------------------------------------------

def test_distortion_path():
    dist = [-0.25, 0.08, 0.0005, -0.0003, 0.0]
    df, (K, R, t) = _synthetic(dist=dist)
    params = dict(FAST, camera_matrix=K.tolist(), dist_coeffs=dist)
    pts = C.validate_points(df, params)
    cal = C.fit(pts, params)
    uv = df[["u", "v"]].to_numpy()
    xy = df[["x", "y"]].to_numpy()
    assert cal.rms_m < 1e-6 and cal.rms_px < 1e-5
    assert np.abs(cal.image_to_world(uv) - xy).max() < 1e-6
    assert np.abs(cal.world_to_image(xy) - uv).max() < 1e-5
    # ignoring the lens model leaves large residuals
    plain = C.fit(pts, FAST)
    assert plain.rms_m > 100 * cal.rms_m
    with pytest.raises(C.CalibrationError, match="calibration.dist_coeffs"):
        C.fit(pts, dict(FAST, dist_coeffs=dist))


# --- quality: LOO, covariance, hull ----------------------------------------------------------

def test_loo_hull_and_covariance():
    df, _ = _synthetic(n_noise=0.5, seed=5)
    pts = C.validate_points(df, {})
    cal = C.fit(pts, {"n_monte_carlo": 100, "seed": 1})
    assert len(cal.loo) == 8 and all(r["err_m"] is not None for r in cal.loo)
    assert cal.loo_rms_m > cal.rms_m                        # check points err more
    assert all("loo_rms_m" in m for m in cal.methods.values())
    uv = df[["u", "v"]].to_numpy()
    centre = uv.mean(0, keepdims=True)
    far = np.array([[5.0, 1075.0]])
    assert cal.inside_hull(centre).all() and not cal.inside_hull(far).any()
    assert cal.inside_hull(uv).all()                          # hull vertices count as inside
    with warnings.catch_warnings():
        warnings.simplefilter("error", C.CalibrationWarning)
        cal.image_to_world(centre)
    with pytest.warns(C.CalibrationWarning, match="convex hull"):
        cal.image_to_world(far)
    cov = cal.covariance(np.vstack([centre, uv]), warn=False)
    assert cov.shape == (9, 2, 2)
    assert np.allclose(cov, cov.transpose(0, 2, 1))
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    # more click noise -> larger covariance; point noise adds on top
    cal2 = C.fit(pts, {"n_monte_carlo": 100, "seed": 1, "click_sigma_px": 1.0}, loo=False)
    assert np.trace(cal2.covariance(centre, warn=False)[0]) > \
        2 * np.trace(cal.covariance(centre, warn=False)[0])
    assert np.trace(cal.covariance(centre, point_sigma_px=2.0, warn=False)[0]) > \
        np.trace(cal.covariance(centre, warn=False)[0])
    # deterministic given the seed
    again = C.fit(pts, {"n_monte_carlo": 100, "seed": 1}, loo=False)
    assert np.array_equal(again.H_samples, cal.H_samples)
    # beyond the horizon -> NaN and a warning
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        out = cal.image_to_world(np.array([[960.0, -3000.0]]))
    assert np.isnan(out).all()
    assert any("horizon" in str(w.message) for w in rec)


# --- JSON round trip -------------------------------------------------------------------------

def test_json_round_trip(data_root):
    df, _ = _synthetic(n_noise=0.5)
    _write_crossing(data_root, df)
    cal = C.calibrate("x", {"calibration": FAST, "clips": ["cam1"]})
    f = paths.calibration_file("x")
    text = f.read_text()
    d = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    for k in ("H_image_to_world", "H_world_to_image", "method", "methods", "residuals", "rms_m",
              "rms_px", "loo_rms_m", "loo", "world_frame", "camera", "image_size", "hull_uv",
              "uncertainty", "provenance"):
        assert k in d, k
    assert set(d["residuals"][0]) >= {"point_id", "u", "v", "x", "y", "err_x_m", "err_y_m",
                                      "err_m", "err_px"}
    assert d["method"] in d["methods"] and d["world_frame"]["kind"] == "local"
    assert any("points.csv" in k for k in d["provenance"]["inputs"])
    assert np.allclose(np.asarray(d["H_image_to_world"]) @ np.asarray(d["H_world_to_image"]),
                       np.eye(3) * (np.asarray(d["H_image_to_world"]) @
                                    np.asarray(d["H_world_to_image"]))[2, 2])
    back = C.Calibration.load(f)
    uv = df[["u", "v"]].to_numpy()
    assert np.allclose(back.image_to_world(uv), cal.image_to_world(uv), atol=1e-12)
    assert np.allclose(back.covariance(uv, warn=False), cal.covariance(uv, warn=False),
                       rtol=1e-9, atol=1e-15)
    assert back.method == cal.method and np.allclose(back.hull_uv, cal.hull_uv)
    # byte-identical on re-save
    back.save(f)
    assert f.read_text() == text
    with pytest.raises(C.CalibrationError, match="not found"):
        C.Calibration.load(data_root / "nope.json")


# --- picking helpers --------------------------------------------------------------------------

def test_save_points_and_template(data_root, tmp_path):
    df, _ = _synthetic(n_noise=0.5)
    raw_target = paths.points_file("x")
    with pytest.raises(C.CalibrationError, match="data/raw"):
        C.save_points(df, raw_target)
    assert not raw_target.exists()
    out = C.picked_points_path("x", {})
    assert out == paths.interim_dir("x") / "points.picked.csv"
    C.save_points(df, out)
    back = C.load_points(out)
    assert np.allclose(back[["u", "v", "x", "y"]].to_numpy(), df[["u", "v", "x", "y"]].to_numpy())
    with pytest.raises(C.CalibrationError, match="exists"):
        C.save_points(df, out)
    bad = df.iloc[:3]
    with pytest.raises(C.CalibrationError, match="at least 4"):
        C.save_points(bad, tmp_path / "bad.csv")
    assert not (tmp_path / "bad.csv").exists()
    # explicit permission is needed for raw
    C.save_points(df, raw_target, allow_raw=True)
    assert raw_target.exists()
    # template: clicked pixels, empty world cells -> a loadable file that lists what is missing
    tpl = C.write_points_template(tmp_path / "tpl.csv", uv=df[["u", "v"]].to_numpy())
    t = pd.read_csv(tpl)
    assert list(t.columns) == ["point_id", "u", "v", "x", "y"] and t["x"].isna().all()
    with pytest.raises(C.CalibrationError, match=r"tpl.csv: empty.*P1\) column x"):
        C.load_points(tpl)
    rows = [{"point_id": "A", "u": 1.0, "v": 2.0, "lat": 50.0}]
    assert list(C.points_frame(rows, "latlon").columns) == ["point_id", "u", "v", "lat", "lon", "h"]


def test_pick_sheet_and_frame(tmp_path):
    av = pytest.importorskip("av")
    frame = np.zeros((48, 64, 3), np.uint8)
    frame[:, 32:] = 200
    png = C.export_pick_sheet(frame, tmp_path / "sheet.png", grid_px=16)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a 3-frame video: read_frame returns the frame shown at t
    vid = tmp_path / "v.mp4"
    with av.open(str(vid), "w") as c:
        s = c.add_stream("libx264", rate=10)
        s.width, s.height, s.pix_fmt = 64, 48, "yuv420p"
        for k in range(3):
            img = np.full((48, 64, 3), 60 * k + 20, np.uint8)
            for pkt in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
    assert C.video_size(vid) == [64, 48]
    assert abs(int(C.read_frame(vid, 0.0).mean()) - 20) < 6
    assert abs(int(C.read_frame(vid, 0.12).mean()) - 80) < 6


def test_latlon_primary_with_xy_and_image_bounds(data_root):
    df, _ = _synthetic()
    f = LocalFrame.enu(50.0341, 15.7733, 220.0)
    lat, lon, h = f.to_wgs84(df["x"], df["y"], 0.0)
    both = df.assign(lat=lat, lon=lon, h=h)
    pts = C.validate_points(both, {"world": "latlon"})
    wf = pts.attrs["world_frame"]
    assert wf["kind"] == "enu" and wf["origin_source"].startswith("estimated")
    assert np.abs(pts[["x", "y"]].to_numpy() - df[["x", "y"]].to_numpy()).max() < 1e-3
    # a clicked point outside the image is an error naming it
    src = _write_crossing(data_root, df.assign(u=df["u"].where(df.index != 2, 5000.0)))
    with pytest.raises(C.CalibrationError, match=r"outside the 1920x1080 px image: P2") as ei:
        C.calibrate("x", {"calibration": dict(FAST, image_size=[1920, 1080])})
    assert str(src) in str(ei.value) and not paths.calibration_file("x").exists()


def test_covariance_many_points_chunked(monkeypatch):
    df, _ = _synthetic(n_noise=0.5)
    cal = C.fit(C.validate_points(df, {}), {"n_monte_carlo": 50}, loo=False)
    uv = np.random.default_rng(0).uniform([400, 300], [1500, 1000], (3_000, 2))
    full = cal.covariance(uv, warn=False)
    monkeypatch.setattr(C.uncertainty, "COV_CHUNK", 50 * 700)       # 700 points per block
    cov = cal.covariance(uv, warn=False)
    assert cov.shape == (3_000, 2, 2) and np.isfinite(cov).all()
    assert np.allclose(cov, full, rtol=1e-12, atol=0)
    # reference: plain sample covariance of the projected samples
    P = np.stack([C.apply_h(Hk, uv[:3])[0] for Hk in cal.H_samples])      # (K,3,2)
    ref = np.stack([np.cov(P[:, i].T) for i in range(3)])
    assert np.allclose(cov[:3], ref, rtol=1e-9)


def test_symmetric_refine_and_outlier_flagged_by_loo():
    df, _ = _synthetic(n_noise=0.5, seed=7)
    pts = C.validate_points(df, {})
    sym = C.fit(pts, {"n_monte_carlo": 0, "methods": ["dlt_refined"], "refine_symmetric": True})
    geo = C.fit(pts, {"n_monte_carlo": 0, "methods": ["dlt_refined"]})
    assert sym.method == "dlt_refined" and sym.H_samples is None
    assert geo.rms_m <= sym.rms_m * (1 + 1e-6)          # geometric-only minimises rms_m
    assert sym.rms_m < 1.5 * geo.rms_m
    # a mis-clicked point (30 px off): RANSAC (0.25 m) rejects it, LOO flags it
    bad = df.copy()
    bad.loc[4, "u"] += 30.0
    cal = C.fit(C.validate_points(bad, {}), {"n_monte_carlo": 0})
    assert cal.methods["ransac"]["n_inliers"] == 7
    loo = pd.DataFrame(cal.loo)
    assert loo.loc[loo["err_m"].idxmax(), "point_id"] == "P4"


def test_semicolon_decimal_comma_and_comments(tmp_path):
    p = tmp_path / "pts.csv"
    p.write_text("# surveyed 2026-05-12\npoint_id;u;v;x;y\nA;100,5;400;0;0\nB;900;410;20;0\n"
                 "C;850;150;20;30,25\nD;200;140;0;30\n")
    pts = C.load_points(p)
    assert pts["u"].iloc[0] == 100.5 and pts["y"].iloc[2] == 30.25


# --- maximum-likelihood fit and the selection rule --------------------------------------------
def test_normalised_residuals_reference():
    """Zero on exact points; with survey_sigma 0 the pixel residual over click_sigma (checked
    against an independent back-projection); survey noise only lowers the normalised error."""
    df, _ = _synthetic()
    uv, xy = df[["u", "v"]].to_numpy(), df[["x", "y"]].to_numpy()
    H = C.dlt(uv, xy)
    assert np.abs(C.normalised_residuals(H, uv, xy, 0.5, 0.02)).max() < 1e-6
    uvn = uv + np.array([[0.3, -0.4]] * len(uv))
    r = C.normalised_residuals(H, uvn, xy, 0.5, 0.0)
    back, _ = C.apply_h(np.linalg.inv(H), xy)
    np.testing.assert_allclose(r, (uvn - back) / 0.5, atol=1e-9)
    rs = C.normalised_residuals(H, uvn, xy, 0.5, 0.05)
    assert np.all(np.hypot(*rs.T) < np.hypot(*r.T))


def test_ml_exact_chosen_by_default_and_study_rule_available():
    df, _ = _synthetic()
    cal = C.fit(df, {"n_monte_carlo": 0})
    assert cal.methods["ml"]["rms_m"] < 1e-6 and cal.methods["ml"]["rms_norm"] < 1e-5
    noisy, _ = _synthetic(n_noise=0.5, seed=11)
    cal = C.fit(noisy, {"n_monte_carlo": 0})
    tab = cal.methods_table()
    assert cal.method == "ml"                                  # ml minimises rms_norm
    assert tab.loc["ml", "rms_norm"] == tab["rms_norm"].min()
    study = C.fit(noisy, {"n_monte_carlo": 0, "select_by": "rms_m"})
    assert study.method in ("lsq", "dlt_refined")              # they minimise rms_m
    assert study.rms_m <= cal.rms_m
    assert all("err_norm" in r for r in cal.residuals)
    with pytest.raises(C.CalibrationError, match="select_by"):
        C.fit(noisy, {"n_monte_carlo": 0, "select_by": "loo"})


def test_ml_more_accurate_than_world_error_fit_on_far_points():
    """The true error of H at noise-free pixels of road points spread over the control
    points' extent, pooled over 20 noise draws: ml (pixel noise weighted per point) beats lsq
    (world error in metres)."""
    df, (K, R, t) = _synthetic()
    b = _bench()
    xy0 = df[["x", "y"]].to_numpy()
    g = np.random.default_rng(0).uniform(xy0.min(0), xy0.max(0), (400, 2))
    uv_true = b.project(K, R, t, g)
    err = {"lsq": [], "ml": []}
    for k in range(20):
        rng = np.random.default_rng(100 + k)
        uv = df[["u", "v"]].to_numpy() + rng.normal(0, 0.5, (len(df), 2))
        for m in err:
            H, _ = C.fit_homography(uv, xy0, m, {"survey_sigma_m": 0.0})
            w, _ = C.apply_h(H, uv_true)
            err[m].append(np.sqrt(np.mean(np.sum((w - g) ** 2, axis=1))))
    assert np.mean(err["ml"]) < 0.95 * np.mean(err["lsq"])


def test_swapped_lat_lon_is_an_error_not_a_wrong_scale():
    """lat and lon exchanged fit exactly (8 free parameters) but mirror and stretch the road."""
    df, _ = _synthetic()
    f = LocalFrame.enu(50.0341, 15.7733, 220.0)
    lat, lon, h = f.to_wgs84(df["x"], df["y"], 0.0)
    good = C.validate_points(df[["point_id", "u", "v"]].assign(lat=lat, lon=lon, h=h), {})
    chk = C.pinhole_check(C.fit(good, FAST).H, good[["u", "v"]].to_numpy(float))
    assert not chk["mirrored"] and not chk["horizon_below"] and chk["anisotropy"] < 0.05
    swapped = C.validate_points(df[["point_id", "u", "v"]].assign(lat=lon, lon=lat, h=h), {})
    with pytest.raises(C.CalibrationError, match="mirrored.*swapped"):
        C.fit(swapped, FAST)


def test_stretched_or_upside_down_world_is_not_a_pinhole_camera():
    df, _ = _synthetic()
    uv = df[["u", "v"]].to_numpy(float)
    # a local x/y frame may be left-handed (allowed) ...
    mirrored = C.validate_points(df.assign(x=df["y"], y=df["x"]), {})
    assert C.pinhole_check(C.fit(mirrored, FAST).H, uv)["mirrored"]
    # ... but a road stretched 1.6 times along an oblique axis is no camera (a stretch along
    # or across the viewing direction is another focal length and tilt, not detectable)
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    a = df["x"] * c + df["y"] * s
    b = -df["x"] * s + df["y"] * c
    stretched = C.validate_points(df.assign(x=1.6 * a * c - b * s, y=1.6 * a * s + b * c), {})
    chk = C.pinhole_check(C.fit(stretched, dict(FAST, max_anisotropy=0)).H, uv)
    assert chk["anisotropy"] > 0.2
    with pytest.raises(C.CalibrationError, match="stretches the road"):
        C.fit(stretched, FAST)
    # points given in reverse order against their clicks: the world seen upside down
    flipped = C.validate_points(df.assign(u=df["u"].to_numpy()[::-1], v=df["v"].to_numpy()[::-1]), {})
    with pytest.raises(C.CalibrationError):
        C.fit(flipped, FAST)


# ---------------------------------------------------------------- vanishing points -----------

def _brno_reference(vp1, vp2, pp, p):
    """The BrnoCompSpeed evaluation code's road-plane point (computeCameraCalibration and
    getWorldCoordinagesOnRoadPlane), re-typed: the reference for VanishingPointCalibration."""
    vp1, vp2, pp, p = (np.r_[np.asarray(x, float)[:2], 1.0] for x in (vp1, vp2, pp, p))
    focal = np.sqrt(-np.dot(vp1[0:2] - pp[0:2], vp2[0:2] - pp[0:2]))
    vp1W = np.concatenate((vp1[0:2], [focal]))
    vp2W = np.concatenate((vp2[0:2], [focal]))
    ppW = np.concatenate((pp[0:2], [0]))
    vp3W = np.cross(vp1W - ppW, vp2W - ppW)
    vp3 = np.concatenate((vp3W[0:2] / vp3W[2] * focal + ppW[0:2], [1]))
    vp3Direction = np.concatenate((vp3[0:2], [focal])) - ppW
    roadPlane = np.concatenate((vp3Direction / np.linalg.norm(vp3Direction), [10]))
    pW = np.concatenate((p[0:2], [focal]))
    dirVec = pW - ppW
    t = -np.dot(roadPlane, np.concatenate((ppW, [1]))) / np.dot(roadPlane[0:3], dirVec)
    return ppW + t * dirVec, focal


def test_vanishing_point_calibration_matches_the_data_set_code_and_a_pinhole_camera():
    from lib.calibration import VanishingPointCalibration
    from lib.camera import PinholeCamera

    vp1, vp2, pp, scale = [144.737, 34.7794], [12183.58, 615.451], [960.5, 540.5], 0.0182259
    cal = VanishingPointCalibration(vp1, vp2, pp, scale, (1920, 1080))
    uv = np.array([[400.0, 700.0], [1500.0, 900.0], [960.0, 1000.0], [100.0, 1070.0]])
    ref = [_brno_reference(vp1, vp2, pp, p) for p in uv]
    assert cal.focal_px == pytest.approx(ref[0][1], rel=1e-12)
    for (X, _), q in zip(ref, cal.plane_points(uv)):
        np.testing.assert_allclose(q, X, rtol=1e-10)
    # distances in the plane are scale * 3-D distances (the data set's speed metric)
    w = cal.image_to_world(uv)
    for i, j in ((0, 1), (2, 3), (0, 3)):
        d3 = scale * np.linalg.norm(ref[i][0] - ref[j][0])
        assert np.hypot(*(w[i] - w[j])) == pytest.approx(d3, rel=1e-9)
    # the homography reproduces the ray-plane map
    p = np.column_stack([uv, np.ones(4)]) @ cal.H_image_to_world.T
    np.testing.assert_allclose(p[:, :2] / p[:, 2:], w, atol=1e-6)
    # a synthetic pinhole camera: its two vanishing points give back its focal length and the
    # road plane's metres once one known distance fixes the scale
    cam = PinholeCamera.from_spec({"height_m": 9.0, "distance_m": 20.0, "yaw_deg": 30.0,
                                   "focal_px": 1200.0}, (1920, 1080))
    v1, v2 = (cam.K @ cam.R @ d for d in (np.array([1.0, 0, 0]), np.array([0, 1.0, 0])))
    c2 = VanishingPointCalibration(v1[:2] / v1[2], v2[:2] / v2[2], [960.0, 540.0], 1.0)
    assert c2.focal_px == pytest.approx(1200.0, rel=1e-9)
    X = np.array([[0.0, 0, 0], [10.0, 0, 0], [10.0, 3.5, 0], [-20.0, -2.0, 0]])
    q = c2.image_to_world(cam.project(X, distort=False))
    k = 10.0 / np.hypot(*(q[1] - q[0]))
    for i, j in ((1, 2), (0, 3), (2, 3)):
        assert k * np.hypot(*(q[i] - q[j])) == pytest.approx(np.hypot(*(X[i] - X[j])[:2]),
                                                             rel=1e-9)
    with pytest.raises(C.CalibrationError, match="vanishing points"):
        VanishingPointCalibration([100, 100], [200, 120], [960, 540], 1.0)


def test_vanishing_point_calibration_on_the_tape_measured_brnocompspeed_segments():
    import json
    import pickle

    from lib.calibration import VanishingPointCalibration

    d = require_shared("brnocompspeed", "session0_left")
    with open(d / "gt_data.pkl", "rb") as f:
        gt = pickle.load(f, encoding="latin1")
    c = json.loads((d / "system_dubska_optimal_calib.json").read_text())["camera_calibration"]
    cal = VanishingPointCalibration(c["vp1"], c["vp2"], c["pp"], c["scale"], (1920, 1080))
    rel = [np.hypot(*(cal.image_to_world(m["p1"][:2]) - cal.image_to_world(m["p2"][:2]))[0])
           / m["distance"] - 1 for m in gt["distanceMeasurement"]]
    # the data set's optimal calibration reproduces its tape-measured distances to ~2 %
    assert len(rel) >= 10 and abs(np.mean(rel)) < 0.01 and np.std(rel) < 0.03


def test_variance_factor_scales_sigmas_only_when_the_residuals_reject_them():
    """Clicks at the stated 0.5 px: not scaled. Clicks at 4 px while 0.5 px is stated
    (eq. 1-3 of lib.calibration.uncertainty): the chi-square test rejects, the draws use
    sigmas near 8 x larger, and projected positions spread accordingly."""
    from lib.calibration.uncertainty import variance_factor

    ok = variance_factor(np.full(10, 1.0))               # chi2 = 10 on 12 dof
    assert ok["dof"] == 12 and not ok["scaled"] and ok["scale"] == 1.0
    bad = variance_factor(np.full(10, 5.0))
    assert bad["scaled"] and bad["variance_factor"] == pytest.approx(250 / 12)
    assert variance_factor(np.full(4, 3.0))["dof"] == 0          # 4 points: no test
    df_ok, _ = _synthetic(0.5, seed=5)
    df_bad, _ = _synthetic(4.0, seed=5)
    prm = {**FAST, "survey_sigma_m": 0.0, "methods": ["dlt"]}
    c_ok = C.fit(df_ok, prm, loo=False)
    c_bad = C.fit(df_bad, prm, loo=False)
    c_raw = C.fit(df_bad, {**prm, "sigma_scaling": "never"}, loo=False)
    assert not c_ok.uncertainty["variance_test"]["scaled"]
    vt = c_bad.uncertainty["variance_test"]
    assert vt["scaled"] and vt["p_value"] < 0.05
    assert c_bad.uncertainty["click_sigma_px"] == pytest.approx(0.5 * vt["scale"])
    assert 4 < vt["scale"] < 14
    uv = df_bad[["u", "v"]].to_numpy(float).mean(axis=0, keepdims=True)
    sd_bad = np.sqrt(np.trace(c_bad.covariance(uv)[0]))
    sd_raw = np.sqrt(np.trace(c_raw.covariance(uv)[0]))
    assert sd_bad == pytest.approx(vt["scale"] * sd_raw, rel=0.35)


# --- road markings: SegmentPicker and notebook 01 on a lines crossing ----------------------------

def _marking_scene():
    """A 640x360 frame and the road markings of a known camera (lib.calibration.lines'
    forward model): three lane lines 3.5 m apart, 3 m dashes, one lane width."""
    from lib.calibration import lines as LN

    G, _ = LN.homography_from_params(900.0, np.radians(35.0), 0.0, np.radians(-90.0), 20.0,
                                     320.0, 180.0)

    def img(x, y):                   # road (x, y) m, y = 0 the middle lane line, 30 m ahead
        p = G @ np.array([x, y - 30.0, 1.0])
        return p[:2] / p[2]

    frame = np.full((360, 640, 3), 90, np.uint8)
    return frame, img


def test_segment_picker_clicks_fits_and_saves(data_root, tmp_path):
    frame, img = _marking_scene()
    Q = P.validate({"crossing": "x", "calibration": {"source": "lines"}})
    sp = C.SegmentPicker(frame, Q, C.picked_segments_path("x"))
    for y in (-3.5, 0.0, 3.5):                       # three lane lines along the road
        assert sp.click(*img(-6.0, y)) is None       # first click is held
        assert sp.click(*img(6.0, y))["kind"] == "along"
    assert sp.validate().startswith("NOT VALID") and "length" in sp.validate()
    for x0, y in ((-5.0, 0.0), (2.0, 3.5)):          # two 3 m dashes
        sp.click(*img(x0, y), kind="length")
        sp.click(*img(x0 + 3.0, y), kind="length", length_m=3.0, sigma_m=0.05)
    sp.click(*img(0.0, -3.5), kind="length")          # a lane width, across
    sp.click(*img(0.0, 0.0), kind="length", length_m=3.5, sigma_m=0.05, direction="across")
    assert [r["id"] for r in sp.rows] == ["A1", "A2", "A3", "L1", "L2", "L3"]
    msg = sp.validate()
    assert msg.startswith("OK: 6 constraints") and "picked segments" not in msg
    cal = sp.fit()
    p = cal.lines["params"]
    assert p["focal_px"] == pytest.approx(900.0, rel=0.02)
    assert p["tilt_deg"] == pytest.approx(35.0, abs=0.5) and p["height_m"] == pytest.approx(20.0, rel=0.02)
    a, b = cal.image_to_world(np.array([img(-4.0, 0.0), img(4.0, 0.0)]), warn=False)
    assert np.hypot(*(b - a)) == pytest.approx(8.0, rel=0.01)     # metres along the road
    sp.remove_nearest(*img(0.0, -1.75))               # the lane width
    assert len(sp.rows) == 5
    assert sp.save(False).startswith("saved ")
    assert sp.save(False).startswith("NOT SAVED") and "exists" in sp.save(False)
    back = C.read_segments(C.picked_segments_path("x"), [640, 360], 0.5)
    assert list(back["id"]) == ["A1", "A2", "A3", "L1", "L2"]
    raw = C.SegmentPicker(frame, Q, paths.raw_dir("x") / "calibration" / "segments.csv")
    raw.rows = sp.rows
    assert "data/raw" in raw.save(True)               # raw inputs stay immutable
    again = C.SegmentPicker(frame, Q, tmp_path / "s.csv", existing=back)
    assert len(again.table()) == 5
    msg = again.validate()       # without the lane width the scale across the road is unknown
    assert msg.startswith("NOT VALID") and "undetermined" in msg and "lane width" in msg


def test_notebook_01_shows_the_road_markings_of_a_lines_crossing(data_root, tmp_path):
    import papermill as pm

    from lib.bench import synthetic_clip

    frame, img = _marking_scene()
    synthetic_clip(paths.video_file("marks", "cam1"), width=640, height=360, duration_s=0.4)
    rows = [("A1", "along", *img(-6, -3.5), *img(6, -3.5), "", "", ""),
            ("A2", "along", *img(-6, 3.5), *img(6, 3.5), "", "", ""),
            ("L1", "length", *img(-5, 0), *img(-2, 0), 3.0, 0.05, "along"),
            ("L2", "length", *img(1, -3.5), *img(1, 0), 3.5, 0.05, "across")]
    seg = paths.raw_dir("marks") / "calibration" / "segments.csv"
    seg.parent.mkdir(parents=True)
    pd.DataFrame(rows, columns=["id", "kind", "u1", "v1", "u2", "v2", "length_m", "sigma_m",
                                "direction"]).to_csv(seg, index=False)
    pf = tmp_path / "marks.yaml"
    pf.write_text("crossing: marks\nclips: [cam1]\ncalibration: {source: lines}\n")
    out = tmp_path / "01.ipynb"
    pm.execute_notebook(str(paths.ROOT / "notebooks" / "01-pick-control-points.ipynb"), str(out),
                        parameters={"params_file": str(pf), "crossing": "marks",
                                    "interactive": False},
                        cwd=str(paths.ROOT), kernel_name="python3", progress_bar=False)
    text = out.read_text()
    assert "OK: 4 constraints" in text and "existing segments: 4" in text
    png = paths.interim_dir("marks") / "pick" / "segments-grid.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not C.picked_segments_path("marks").exists()          # nothing saved headless


def test_picker_widgets_take_clicks(tmp_path):
    """The clicking UIs built without a browser: two clicks on the figure make a segment, one
    a point (Matplotlib events sent to the canvas)."""
    pytest.importorskip("ipywidgets")
    import matplotlib.pyplot as plt
    from matplotlib.backend_bases import MouseEvent

    def click(fig, u, v):
        ax = fig.axes[0]
        x, y = ax.transData.transform((u, v))
        fig.canvas.callbacks.process("button_press_event",
                                     MouseEvent("button_press_event", fig.canvas, x, y, button=1))

    frame = np.full((360, 640, 3), 90, np.uint8)
    sp = C.SegmentPicker(frame, P.validate({"crossing": "x", "calibration": {"source": "lines"}}),
                         tmp_path / "s.csv")
    ui = sp.widget()
    fig = plt.gcf()
    click(fig, 100, 100)
    assert sp.pending is not None and not sp.rows
    click(fig, 500, 110)
    assert [(r["id"], r["kind"], r["u1"], r["v2"]) for r in sp.rows] == [("A1", "along",
                                                                          pytest.approx(100.0),
                                                                          pytest.approx(110.0))]
    assert len(ui.children) == 5
    plt.close(fig)
    pp = C.PointPicker(frame, "xy", P.validate({"crossing": "x"}), tmp_path / "p.csv")
    pp.widget()
    fig = plt.gcf()
    click(fig, 50, 60)
    assert [(r["point_id"], r["u"], r["v"]) for r in pp.rows] == [("P1", pytest.approx(50.0),
                                                                    pytest.approx(60.0))]
    plt.close(fig)

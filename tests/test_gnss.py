"""lib.gnss: NMEA/CSV readers (bad input), frames, lever arm, round trip, clock offset,
association and comparison metrics on small synthetic drives."""
from __future__ import annotations

import datetime as dt
import math

import numpy as np
import pandas as pd
import pytest

from lib import gnss, params
from lib.geodesy import LocalFrame

FRAME = LocalFrame.enu(50.0341, 15.7733, 220.0)
T0 = dt.datetime(2024, 5, 14, 10, 0, 0, tzinfo=dt.timezone.utc).timestamp()


def sentence(body: str) -> str:
    return f"${body}*{gnss.nmea_checksum(body)}"


def gga(hms: str, q: int = 4, ns: int = 12, lat: str = "5002.04600000", lon: str = "01546.39800000"):
    return sentence(f"GNGGA,{hms},{lat},N,{lon},E,{q},{ns:02d},0.7,220.000,M,0.000,M,,")


def rmc(hms: str, date: str = "140524", status: str = "A", lat: str = "5002.04600000",
        lon: str = "01546.39800000"):
    return sentence(f"GNRMC,{hms},{status},{lat},N,{lon},E,10.000,90.00,{date},,,D")


def write(tmp_path, lines, name="car.nmea"):
    p = tmp_path / name
    p.write_text("\r\n".join(lines) + "\r\n")
    return p


def epochs(n=6, start=(10, 0, 0.0), step=0.05):
    h, m, s = start
    out = []
    for i in range(n):
        tt = h * 3600 + m * 60 + s + i * step
        hh, rem = divmod(tt, 3600)
        mm, ss = divmod(rem, 60)
        hms = f"{int(hh) % 24:02d}{int(mm):02d}{ss:06.3f}"
        out.append(hms)
    return out


# ------------------------------------------------------------------------------- readers

def test_clean_20hz_fractional_seconds(tmp_path):
    lines = []
    for hms in epochs(20):
        lines += [gga(hms), rmc(hms)]
    df, rep = gnss.read_nmea(write(tmp_path, lines))
    assert len(df) == 20 and rep.n_fixes == 20
    assert rep.rate_hz == pytest.approx(20.0, rel=1e-6)
    assert df["t_utc"].iloc[0] == pytest.approx(T0, abs=1e-6)
    assert np.allclose(np.diff(df["t_utc"]), 0.05, atol=1e-6)
    assert df["lat"].iloc[0] == pytest.approx(50 + 2.046 / 60, abs=1e-12)
    assert df["speed_ms"].iloc[0] == pytest.approx(10 * 1852 / 3600)
    assert not any(rep.dropped.values())
    assert rep.sentences == {"GGA": 20, "RMC": 20}


def test_bad_checksums_counted_and_never_used(tmp_path):
    hs = epochs(5)
    lines = [gga(h) for h in hs] + [rmc(hs[0])]
    good = lines[2]
    lines[2] = good[:-2] + ("00" if good[-2:] != "00" else "11")        # wrong checksum
    lines[3] = lines[3].split("*")[0]                                   # missing checksum
    df, rep = gnss.read_nmea(write(tmp_path, lines))
    assert rep.dropped["bad_checksum"] == 2
    assert len(df) == 3
    assert set(df["line"]) == {1, 2, 5}
    assert any("checksum" in m and "car.nmea" in m for m in rep.messages)


def test_no_fix_row_and_low_satellites(tmp_path):
    hs = epochs(6)
    lines = [rmc(hs[0]), gga(hs[0]), gga(hs[1], q=0), gga(hs[2], ns=3), gga(hs[3]),
             rmc(hs[4], status="V"), gga(hs[5], lat="", lon="")]
    df, rep = gnss.read_nmea(write(tmp_path, lines))
    assert rep.dropped["no_fix"] == 3          # quality 0, RMC status V, empty position
    assert rep.dropped["low_satellites"] == 1
    assert len(df) == 2
    assert any("without a valid fix" in m for m in rep.messages)
    # a stricter quality filter (RTK fixed only)
    lines2 = [rmc(hs[0]), gga(hs[0], q=4), gga(hs[1], q=5), gga(hs[2], q=1)]
    df2, rep2 = gnss.read_nmea(write(tmp_path, lines2, "q.nmea"), fix_qualities=[4])
    assert len(df2) == 1 and rep2.dropped["no_fix"] == 2


def test_duplicate_timestamp_and_time_backwards(tmp_path):
    hs = epochs(6)
    order = [0, 1, 2, 1, 3, 2, 4, 0, 5]       # 1 duplicated (non-adjacent), 2 and 0 again
    lines = [rmc(hs[0])] + [gga(hs[i]) for i in order]
    # plus a genuinely earlier time that was never seen
    lines.append(gga("095959.000"))
    lines.append(gga(hs[5].replace(".250", ".300")))
    lines.append(gga(hs[5].replace(".250", ".300")))     # adjacent repeat of the same sentence
    df, rep = gnss.read_nmea(write(tmp_path, lines))
    assert rep.dropped["duplicate_time"] == 4
    assert rep.dropped["time_backwards"] == 1
    assert np.all(np.diff(df["t_utc"]) > 0)
    assert len(df) == 7
    assert any("repeating an earlier UTC time" in m for m in rep.messages)
    assert any("earlier than the previous fix" in m for m in rep.messages)


def test_midnight_rollover(tmp_path):
    hs = epochs(6, start=(23, 59, 59.85), step=0.05)
    assert hs[3] == "000000.000"
    lines = [rmc(hs[0], date="311224")] + [gga(h) for h in hs]       # GGA-only after midnight
    df, rep = gnss.read_nmea(write(tmp_path, lines))
    t = df["t_utc"].to_numpy()
    assert np.allclose(np.diff(t), 0.05, atol=1e-6)
    assert gnss.utc_iso(t[3]) == "2025-01-01T00:00:00.000000Z"
    assert rep.midnight_rollovers == 1
    assert rep.dropped["time_backwards"] == 0
    # the RMC of the new day agrees with the inferred date
    lines2 = lines + [rmc(hs[5], date="010125")]
    df2, _ = gnss.read_nmea(write(tmp_path, lines2, "b.nmea"))
    assert np.allclose(df2["t_utc"], t)


def test_empty_file(tmp_path):
    p = tmp_path / "empty.nmea"
    p.write_text("")
    with pytest.raises(gnss.GnssError, match=r"empty\.nmea.*empty GNSS file \(0 lines\)") as ei:
        gnss.read_nmea(p)
    assert ei.value.report.n_fixes == 0
    df, rep = gnss.read_nmea(p, strict=False)
    assert df.empty and rep.n_lines == 0 and rep.messages


def test_other_format(tmp_path):
    p = tmp_path / "export.nmea"
    p.write_text("time,lat,lon\n2024-05-14T10:00:00Z,50.0,15.0\n2024-05-14T10:00:01Z,50.0,15.0\n")
    with pytest.raises(gnss.GnssError, match=r"export\.nmea: not an NMEA 0183 file: none of its 3 lines"):
        gnss.read_nmea(p)
    df, rep = gnss.read_nmea(p, strict=False)
    assert df.empty and rep.dropped["not_nmea"] == 3
    b = tmp_path / "ubx.nmea"
    b.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(gnss.GnssError, match="ubx.nmea"):
        gnss.read_nmea(b)


def test_missing_date_needs_param(tmp_path):
    lines = [gga(h) for h in epochs(3)]
    p = write(tmp_path, lines)
    with pytest.raises(gnss.GnssError, match="gnss.date"):
        gnss.read_nmea(p)
    df, _ = gnss.read_nmea(p, date="2024-05-14")
    assert df["t_utc"].iloc[0] == pytest.approx(T0)


def test_vtg_gst_and_logger_prefix(tmp_path):
    hs = epochs(3)
    lines = []
    for h in hs:
        lines += ["12345.678 " + gga(h),                       # logger arrival time prefix: ignored
                  sentence("GNVTG,45.00,T,,M,19.438,N,36.000,K,D"),
                  sentence(f"GNGST,{h},0.010,0.020,0.015,0.0,0.012,0.011,0.030")]
    lines.insert(0, rmc(hs[0]).replace("10.000", "").replace("*", "*"))
    lines[0] = sentence(f"GNRMC,{hs[0]},A,5002.04600000,N,01546.39800000,E,,,140524,,,D")
    df, rep = gnss.read_nmea(write(tmp_path, lines))
    assert len(df) == 3
    assert df["speed_ms"].iloc[1] == pytest.approx(10.0)
    assert df["std_lat_m"].iloc[0] == pytest.approx(0.012)
    assert df["t_utc"].iloc[0] == pytest.approx(T0)      # fix time, not the prefix


def test_csv_mapping_and_projected(tmp_path):
    lat, lon = 50.0341 + np.arange(5) * 1e-5, np.full(5, 15.7733)
    t = pd.date_range("2024-05-14T10:00:00Z", periods=5, freq="100ms")
    df = pd.DataFrame({"utc": t.strftime("%Y-%m-%dT%H:%M:%S.%fZ"), "B": lat, "L": lon, "H": 220.0})
    df.loc[2, "utc"] = df.loc[1, "utc"]                    # duplicate time
    p = tmp_path / "rx.csv"
    df.to_csv(p, index=False)
    fixes, rep = gnss.read_gnss(p, {"csv": {"time": "utc", "lat": "B", "lon": "L", "h": "H"}})
    assert len(fixes) == 4 and rep.dropped["duplicate_time"] == 1
    loc = gnss.to_local(fixes, FRAME)
    assert np.allclose(loc["y"].iloc[1] - loc["y"].iloc[0], 1e-5 * 111_250, rtol=2e-3)
    # projected e/n in EPSG:5514 via pyproj, back to the same local frame
    from pyproj import Transformer
    e, n = Transformer.from_crs("EPSG:4326", "EPSG:5514", always_xy=True).transform(lon, lat)
    pd.DataFrame({"t": np.arange(5) * 0.1 + T0, "E": e, "N": n}).to_csv(tmp_path / "k.csv", index=False)
    fx2, _ = gnss.read_gnss(tmp_path / "k.csv", {"csv": {"time": "t", "time_format": "unix_s",
                                                         "e": "E", "n": "N", "crs": "EPSG:5514"}})
    loc2 = gnss.to_local(fx2, FRAME)
    x, y, _ = FRAME.from_wgs84(lat, lon)
    # PROJ's WGS84 <-> S-JTSK datum shift does not invert exactly (~1.2 mm here)
    assert np.allclose(loc2["x"], x, atol=3e-3) and np.allclose(loc2["y"], y, atol=3e-3)
    with pytest.raises(gnss.GnssError, match=r"rx\.csv: column\(s\) \['time', 'lat', 'lon'\] not in the file"):
        gnss.read_csv(p, {})


# ----------------------------------------------------------------- round trip, lever arm

def test_round_trip_writer_reader_sub_mm(tmp_path):
    rng = np.random.default_rng(1)
    t = T0 + np.arange(200) * 0.05
    x = 10 + 12 * np.arange(200) * 0.05 + rng.uniform(-0.5, 0.5, 200)
    y = -5 + rng.uniform(-3, 3, 200)
    lat, lon, h = FRAME.to_wgs84(x, y, np.zeros(200))
    p = tmp_path / "rt.nmea"
    gnss.write_nmea(p, t, lat, lon, h, speed_ms=12.0, course_deg=90.0, vtg=True, gst_sigma_m=0.01)
    fixes, rep = gnss.read_nmea(p)
    loc = gnss.to_local(fixes, FRAME)
    err = np.hypot(loc["x"] - x, loc["y"] - y)
    assert err.max() < 1e-3
    assert np.allclose(fixes["t_utc"], t, atol=1e-6)
    assert rep.rate_hz == pytest.approx(20.0)


def test_lever_arm_inverse_and_direction():
    hd = np.array([0.0, math.pi / 2, 2.0])
    ax, ay = gnss.reference_to_antenna(np.zeros(3), np.zeros(3), hd, along_m=1.0, across_m=0.5)
    assert ax[0] == pytest.approx(1.0) and ay[0] == pytest.approx(0.5)      # ahead, to the left
    assert ax[1] == pytest.approx(-0.5) and ay[1] == pytest.approx(1.0)
    rx, ry = gnss.antenna_to_reference(ax, ay, hd, 1.0, 0.5)
    assert np.allclose(rx, 0) and np.allclose(ry, 0)
    h = gnss.heading_from_velocity([1, 0, 0, 0], [1, 0.1, 0, 1], min_speed_ms=0.5)
    assert np.allclose(h, [math.pi / 4, math.pi / 4, math.pi / 4, math.pi / 2])


# ------------------------------------------------------------- synthetic alignment scene

def profile(t, v0, t_brake=None, decel=0.0, t_enter=0.0):
    """Distance, speed, acceleration of a constant-speed-then-brake-to-stop profile."""
    tau = np.clip(t - t_enter, 0, None)
    if t_brake is None:
        return v0 * tau, np.full_like(t, v0), np.zeros_like(t)
    tb = t_brake - t_enter
    t_stop = tb + v0 / decel
    s = np.where(tau < tb, v0 * tau, v0 * tb + v0 * (np.minimum(tau, t_stop) - tb)
                 - 0.5 * decel * (np.minimum(tau, t_stop) - tb) ** 2)
    v = np.where(tau < tb, v0, np.maximum(v0 - decel * (tau - tb), 0.0))
    a = np.where((tau >= tb) & (tau < t_stop), -decel, 0.0)
    return s, v, a


def scene(n_vehicles=9, offset=2.37, lever=(-0.4, 0.2), seed=3, dur=14.0, fps=25.0,
          noise_m=0.05):
    """Video kinematics of n vehicles (truth + noise, smoothed) and the GNSS car's NMEA lines."""
    from lib import smoothing
    rng = np.random.default_rng(seed)
    tv = np.arange(0, dur, 1 / fps)
    rows = []
    gnss_truth = None
    for k in range(n_vehicles):
        lane_y = [-5.25, -1.75, 1.75, 5.25][k % 4]
        direction = 1 if lane_y < 0 else -1
        x0 = -60 * direction
        if k == 0:   # GNSS car: 50 km/h, brakes 4 m/s^2 at 4 s, curved approach
            s, v, a = profile(tv, 13.89, t_brake=4.0, decel=4.0)
        else:
            s, v, a = profile(tv, rng.uniform(8, 15), t_enter=rng.uniform(0, 4))
        x = x0 + direction * s
        y = np.full_like(x, lane_y) + (0.02 * s if k == 0 else 0)   # slight diagonal
        hd = np.arctan2(np.gradient(y), np.gradient(x))
        if k == 0:
            gnss_truth = (tv, x, y, hd)
        m = (np.abs(x) < 50)
        xn = x[m] + rng.normal(0, noise_m, m.sum())
        yn = y[m] + rng.normal(0, noise_m, m.sum())
        xs, vv, aa = smoothing.smooth(tv[m], np.column_stack([xn, yn]), "spline", lam=0.05)
        sp = np.hypot(vv[:, 0], vv[:, 1])
        ds = np.concatenate([[0], np.cumsum(np.hypot(np.diff(xs[:, 0]), np.diff(xs[:, 1])))])
        rows.append(pd.DataFrame({"track_id": 100 + k, "t": tv[m], "x": xs[:, 0], "y": xs[:, 1],
                                  "s": ds, "v": sp, "a": np.gradient(sp, tv[m]),
                                  "v_true": v[m], "a_true": a[m]}))
    kin = pd.concat(rows, ignore_index=True)
    # GNSS at 20 Hz, UTC = start + t_true + offset, antenna = reference + lever arm
    tg = np.arange(0, dur, 0.05)
    _, x, y, hd = gnss_truth
    xg, yg = np.interp(tg, tv, x), np.interp(tg, tv, y)
    hg = np.interp(tg, tv, hd)
    ax, ay = gnss.reference_to_antenna(xg, yg, hg, *lever)
    lat, lon, h = FRAME.to_wgs84(ax, ay, np.zeros_like(ax))
    text = gnss.write_nmea(None, T0 + tg + offset, lat, lon, h)
    return kin, text


@pytest.fixture(scope="module")
def synth():
    return scene()


def _params(**kw):
    g = {"video_start_utc": gnss.utc_iso(T0), "lever_arm": {"along_m": -0.4, "across_m": 0.2},
         "clock": {"initial_s": 0.0, "search_s": 4.0}}
    g.update(kw)
    return g


def test_align_drive_recovers_offset_track_and_metrics(tmp_path, synth):
    kin, text = synth
    p = tmp_path / "car0.nmea"
    p.write_text(text)
    d = gnss.align_drive(p, kin, FRAME, _params(), clip="cam1",
                         t_ref_utc=gnss.parse_utc(gnss.utc_iso(T0)))
    assert d["status"] == "ok", d["message"]
    assert d["track_id"] == 100
    co = d["clock_offset"]
    assert abs(co["offset_s"] - 2.37) < 0.02
    assert 0 < co["sigma_s"] < 0.02
    met = d["metrics"]
    assert met["position"]["rmse"] < 0.15
    assert met["speed"]["rmse"] < 0.15
    assert abs(met["speed"]["lag_s"]) <= 0.05
    assert met["t_start"] >= kin[kin.track_id == 100]["t"].min() + 1.0 - 1e-9
    out = gnss.jsonable(d)
    import json
    json.dumps(out)                       # serialisable
    tab = gnss.drive_table([d])
    assert tab.loc[0, "track_id"] == 100 and tab.loc[0, "speed_rmse_ms"] < 0.15


def test_without_lever_arm_position_error_shows(tmp_path, synth):
    kin, text = synth
    p = tmp_path / "car0.nmea"
    p.write_text(text)
    d = gnss.align_drive(p, kin, FRAME, _params(lever_arm={"along_m": 0.0, "across_m": 0.0}),
                         t_ref_utc=T0)
    assert d["status"] == "ok"
    assert d["metrics"]["position"]["rmse"] > 0.3       # |lever| = 0.45 m left uncorrected


def test_association_refuses_none_close_and_ambiguous(tmp_path, synth):
    kin, text = synth
    p = tmp_path / "car0.nmea"
    p.write_text(text)
    others = kin[kin.track_id != 100]
    d = gnss.align_drive(p, others, FRAME, _params(), clip="cam1", t_ref_utc=T0)
    assert d["status"] == "no_match"
    assert "car0.nmea vs clip cam1: no track is within 2.0 m" in d["message"]
    twin = kin[kin.track_id == 100].copy()
    twin["track_id"] = 999
    twin["x"] += 0.05
    d2 = gnss.align_drive(p, pd.concat([kin, twin]), FRAME, _params(), clip="cam1", t_ref_utc=T0)
    assert d2["status"] == "ambiguous"
    assert "100" in d2["message"] and "999" in d2["message"]


def test_clock_offset_free_position_bias(synth):
    """A constant 0.3 m along-track bias of the video (calibration, reference point) moves a
    positions-only clock by about b / v; with the bias as a free nuisance parameter the offset
    comes back within 5 ms, the bias is reported, and the uncertainty is larger than without a
    bias to fit (only the changes of velocity inform the clock then)."""
    kin, _ = synth
    tr = kin[kin.track_id == 100].copy()
    t = tr["t"].to_numpy()
    gt = gnss.GnssTrack(t + 1.5, tr["x"].to_numpy(), tr["y"].to_numpy())
    d = np.array([tr["x"].iloc[-1] - tr["x"].iloc[0], tr["y"].iloc[-1] - tr["y"].iloc[0]])
    bx, by = 0.3 * d / np.hypot(*d)                             # along the direction of travel
    biased = tr.assign(x=tr["x"] + bx, y=tr["y"] + by)
    free = gnss.estimate_clock_offset(biased, gt, search_s=3.0)
    fixed = gnss.estimate_clock_offset(biased, gt, search_s=3.0, fit_bias=False)
    assert free["bias_fitted"] and not fixed["bias_fitted"]
    assert abs(free["offset_s"] - 1.5) < 0.005
    assert abs(fixed["offset_s"] - 1.5) > 0.01                 # ~0.3 m / ~10 m/s
    assert abs(np.hypot(free["bias_x_m"], free["bias_y_m"]) - 0.3) < 0.05
    # same residuals, fewer informative samples: the free-bias fit's formal sigma is larger
    plain = gnss.estimate_clock_offset(tr, gt, search_s=3.0, fit_bias=False)
    assert free["sigma_formal_s"] > plain["sigma_formal_s"]


def test_constant_speed_uses_position_scan(synth):
    kin, _ = synth
    tr = kin[kin.track_id == 101]
    gt = gnss.GnssTrack(tr["t"].to_numpy() + 1.5, tr["x"].to_numpy(), tr["y"].to_numpy())
    co = gnss.estimate_clock_offset(tr, gt, initial_s=0.0, search_s=3.0)
    assert co["coarse_method"] == "position_rms"
    assert abs(co["offset_s"] - 1.5) < 0.01


def test_smoother_interface_and_errors():
    t = np.arange(0, 5, 0.1)
    x = 3 * t + 0.5 * -2 * t ** 2
    for m, kw in [("spline", {"lam": 0.01}), ("butterworth", {"cutoff_hz": 1.0}),
                  ("rts", {"jerk_ms3": 2.0, "meas_sigma_m": 0.05}), ("spline_analytic", {"lam_s3": 0.01})]:
        f = gnss.fit_smoother(t, x, 0 * x, m, **kw)
        tt = np.array([1.03, 2.57])
        assert np.allclose(f(tt, 0)[0], 3 * tt - tt ** 2, atol=0.05), m
        assert np.allclose(f(tt, 1)[0], 3 - 2 * tt, atol=0.1), m
    with pytest.raises(gnss.GnssError, match="gnss.smoothing.method"):
        gnss.fit_smoother(t, x, x, "magic")
    with pytest.raises(gnss.GnssError, match="cutoff_hz"):
        gnss.fit_smoother(t, x, x, "butterworth", cutoff_hz=20.0)
    # the given block over the schema defaults of gnss.smoothing.butterworth
    assert gnss.smoothing_from_params({"method": "butterworth", "butterworth": {"cutoff_hz": 1}}) == \
        {"method": "butterworth", **params.defaults("gnss", "smoothing", "butterworth"),
         "cutoff_hz": 1}
    assert gnss.smoothing_from_params(None) == \
        {"method": "spline", **params.defaults("gnss", "smoothing", "spline")}


def test_gap_splits_segments():
    t = np.concatenate([np.arange(0, 3, 0.1), np.arange(6, 9, 0.1)])
    x = np.where(t < 4, t, 100 + t)
    gt = gnss.GnssTrack(t, x, 0 * x)
    assert len(gt.bounds) == 2
    ev = gt.evaluate([1.0, 4.5, 7.0])
    assert ev["valid"].tolist() == [True, False, True]
    assert ev["v"].iloc[0] == pytest.approx(1.0, abs=0.01) and ev["v"].iloc[2] == pytest.approx(1.0, abs=0.01)


def test_gps_time_conversion():
    # 2018-08-02 (leap 18 s): GPS week 2012, TOW 404106.397 -> 1533226488.397 - ... (UTC)
    posix = gnss.gps_to_posix(2012 * 604800 + 404106.397)
    assert gnss.utc_iso(posix).startswith("2018-08-02T16:14:48.397")


def test_run_alignment_stage_writes_json(data_root, synth):
    import json
    from lib import paths, params
    kin, text = synth
    c = "gnsstest"
    gd = paths.gnss_dir(c)
    gd.mkdir(parents=True)
    (gd / "car0.nmea").write_text(text)
    cal = paths.calibration_file(c)
    cal.parent.mkdir(parents=True)
    cal.write_text(json.dumps({"world_frame": FRAME.to_dict()}))
    kf = paths.kinematics_file(c, "cam1")
    kf.parent.mkdir(parents=True)
    kin.to_parquet(kf)
    P = params.validate({"crossing": c, "gnss": _params()})
    doc, drives = gnss.run_alignment(c, P)
    assert len(doc["drives"]) == 1 and doc["drives"][0]["status"] == "ok"
    assert abs(doc["table"][0]["offset_s"] - 2.37) < 0.02
    out = gnss.write_alignment(c, doc, P)
    back = json.loads(out.read_text())
    assert back["table"][0]["track_id"] == 100 and "provenance" in back
    # the drive's figure: plan view, offset scan, and s / v / a with the metrics in the titles
    import matplotlib

    matplotlib.use("Agg")
    from lib.gnss import plots

    fig = plots.drive_figure(drives[0])
    assert len(fig.axes) == 5
    assert fig.axes[1].lines[0].get_xdata().size == len(drives[0]["clock_offset"]["_scan"])
    assert fig.axes[3].get_title().startswith("speed: RMSE")
    assert f"{doc['table'][0]['offset_s']:.3f}" in plots.drive_heading(drives[0])
    # a crossing without GNSS logs: an explicit note, no drives
    doc2, _ = gnss.run_alignment("nognss", params.validate({"crossing": "nognss"}))
    assert doc2["drives"] == [] and "no GNSS log" in doc2["note"]


def test_round_trip_simulator_nmea_within_1mm(tmp_path):
    """The simulator's NMEA (noise 0) read back lands within 1 mm of the
    antenna truth (and the sentences' UTC times give the video time back exactly)."""
    sim = pytest.importorskip("lib.simulate")
    spec = {"name": "rt", "seed": 1, "duration_s": 4, "fps": 25, "resolution": [320, 180],
            "start_utc": "2026-05-12T23:59:58Z",          # crosses midnight
            "camera": {"height_m": 10, "distance_m": 25, "yaw_deg": 60, "focal_px": 240},
            "noise": {"gnss_sigma_m": 0.0, "gnss_clock_offset_s": 0.0},
            "vehicles": [{"lane": 0, "enter_s": -1.0, "s0_m": 40, "v0_kmh": 50, "profile": "brake",
                          "brake_at_s": 1.0, "decel_ms2": 4.0, "gnss": True,
                          "antenna_m": [-0.4, 0.3]}]}
    sc = sim.build_scene(spec)
    veh = [v for v in sc.vehicles if v.gnss][0]
    p = tmp_path / f"{veh.vid}.nmea"
    p.write_text("\r\n".join(sc.gnss_lines(veh, np.random.default_rng(0))) + "\r\n")
    fixes, rep = gnss.read_nmea(p)
    assert rep.n_fixes > 40 and not any(rep.dropped.values()) and rep.midnight_rollovers == 0
    assert rep.rate_hz == pytest.approx(20.0)
    loc = gnss.to_local(fixes, sc.frame)
    t_video = fixes["t_utc"].to_numpy() - gnss.parse_utc(spec["start_utc"])
    st = veh.state(t_video)
    err = np.hypot(loc["x"] - st["antenna_x"], loc["y"] - st["antenna_y"])
    assert err.max() < 1e-3, err.max()
    # and the lever arm takes the antenna back to the footprint centre
    rx, ry = gnss.antenna_to_reference(loc["x"], loc["y"], st["heading"], -0.4, 0.3)
    assert np.hypot(rx - st["x"], ry - st["y"]).max() < 1e-3


def test_align_drive_unreadable_file_is_reported(tmp_path, synth):
    kin, _ = synth
    p = tmp_path / "broken.nmea"
    p.write_text("")
    d = gnss.align_drive(p, kin, FRAME, _params(), clip="cam1", t_ref_utc=T0)
    assert d["status"] == "unreadable" and "broken.nmea" in d["message"]
    assert d["read_report"]["n_lines"] == 0

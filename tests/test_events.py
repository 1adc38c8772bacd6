"""Braking-event detection on synthetic kinematics with analytic braking profiles + noise."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from lib import events as E

DT = 0.04  # 25 fps


def profile(t, v0, decel, t_brake, ramp_s=0.3):
    """Analytic speed / acceleration: cruise at v0, then deceleration building up linearly over
    ``ramp_s`` (jerk-limited onset) to ``decel`` and held until the stop. Returns (s, v, a)."""
    tt = np.asarray(t, float) - t_brake
    j = decel / ramp_s
    a = np.where(tt < 0, 0.0, np.where(tt < ramp_s, -j * tt, -decel))
    # speed: integrate analytically
    v = np.where(tt < 0, v0, np.where(tt < ramp_s, v0 - 0.5 * j * tt ** 2,
                                      v0 - 0.5 * j * ramp_s ** 2 - decel * (tt - ramp_s)))
    stopped = v <= 0
    v = np.where(stopped, 0.0, v)
    a = np.where(stopped, 0.0, a)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
    return s, v, a


def make_track(tid, t0, t1, v0, decel=None, t_brake=None, heading=0.0, x0=-80.0, y0=0.0,
               rng=None, v_sigma=0.03, a_sigma=0.08, yaw_rate=0.0):
    t = np.arange(t0, t1, DT)
    if decel is None:
        s, v, a = v0 * (t - t0), np.full_like(t, v0), np.zeros_like(t)
    else:
        s, v, a = profile(t, v0, decel, t_brake)
    hdg = heading + yaw_rate * (t - t0)
    x = x0 + np.concatenate([[0.0], np.cumsum(np.cos(hdg[:-1]) * np.diff(s))])
    y = y0 + np.concatenate([[0.0], np.cumsum(np.sin(hdg[:-1]) * np.diff(s))])
    if rng is not None:
        v = v + rng.normal(0, v_sigma, len(t))
        a = a + rng.normal(0, a_sigma, len(t))
    return pd.DataFrame({
        "track_id": tid, "t": t, "frame": np.round(t / DT).astype(int), "segment": 0,
        "x_raw": x, "y_raw": y, "x": x, "y": y, "s": s, "v": v, "a": a, "heading": hdg,
        "matched": True, "smoother": "analytic", "smoother_params": "{}", "ref_point": "center"})


PRM = E.section({})


def test_finds_every_stop_and_no_false_events():
    rng = np.random.default_rng(3)
    decels = [2.6, 2.9, 3.2, 4.5]
    tracks = [make_track(i + 1, 0.0, 14.0, v0=v0, decel=d, t_brake=3.0 + 0.3 * i, rng=rng)
              for i, (d, v0) in enumerate(zip(decels, [12.0, 14.0, 15.0, 16.5]))]
    tracks.append(make_track(10, 0.0, 10.0, v0=13.9, rng=rng))               # cruising
    tracks.append(make_track(11, 0.0, 12.0, v0=12.0, decel=1.5, t_brake=3.0, rng=rng)
                  .assign(v=lambda d: np.maximum(d.v, 3.0)))                  # slows, no stop
    slow = make_track(12, 0.0, 8.0, v0=3.0, decel=1.0, t_brake=2.0, rng=rng)  # never > v_min
    kin = pd.concat(tracks + [slow], ignore_index=True)
    ev, rj = E.detect_events(kin, PRM, region=None, clip="cam1")
    assert sorted(ev.track_id) == [1, 2, 3, 4]
    assert len(rj) == 0
    truth = dict(zip([1, 2, 3, 4], decels))
    v0s = dict(zip([1, 2, 3, 4], [12.0, 14.0, 15.0, 16.5]))
    for _, e in ev.iterrows():
        d, v0 = truth[e.track_id], v0s[e.track_id]
        t_on = 3.0 + 0.3 * (e.track_id - 1)
        # the profile: 0.3 s build-up, then d to standstill (exact positions, no noise)
        t_st = t_on + 0.3 + (v0 - d * 0.3 / 2) / d
        assert abs(e.mfdd_decel_ms2 - d) < 0.02 * d
        assert e.t_onset_s == pytest.approx(t_on, abs=0.03)
        assert e.t_stop_s == pytest.approx(t_st, abs=0.03)
        # the mean over the braking phase includes the build-up: v0 / (t_stop - t_onset) < d
        assert e.mean_decel_ms2 == pytest.approx(v0 / (t_st - t_on), rel=0.01)
        assert e.peak_decel_ms2 == pytest.approx(d, rel=0.02)
        assert e.onset_jerk_ms3 > 0
        assert e.heading_change_deg < 2
    assert (ev.filter(regex="_decel_ms2$") > 0).all().all()


def test_mfdd_analytic_constant_deceleration():
    d, v0 = 3.7, 50 / 3.6
    vb, ve = 0.8 * v0, 0.1 * v0
    sb, se = (v0 ** 2 - vb ** 2) / (2 * d), (v0 ** 2 - ve ** 2) / (2 * d)
    assert E.mfdd(vb, ve, sb, se) == pytest.approx(d, rel=1e-12)
    assert E.mfdd_kmh(vb * 3.6, ve * 3.6, sb, se) == pytest.approx(d, rel=1e-12)

    def stop(dt):
        """Kinematics of a noise-free constant-deceleration stop sampled every ``dt`` s."""
        t = np.arange(0, 10, dt)
        tt = np.clip(t - 2.0, 0, None)
        v = np.maximum(v0 - d * tt, 0)
        a = np.where((t >= 2.0) & (v > 0), -d, 0.0)
        s = np.where(t < 2.0, v0 * t, v0 * 2.0 + v0 * tt - 0.5 * d * tt ** 2)
        s = np.where(v > 0, s, v0 * 2.0 + v0 ** 2 / (2 * d))
        return pd.DataFrame({"track_id": 1, "t": t, "frame": np.arange(len(t)), "segment": 0,
                             "x": s, "y": 0.0, "s": s, "v": v, "a": a, "heading": 0.0,
                             "matched": True})

    # through the detector at a camera's 25 fps (the phase model is exact at any rate)
    kin = stop(0.04)
    ev, _ = E.detect_events(kin, PRM)
    assert len(ev) == 1
    assert ev.mfdd_decel_ms2[0] == pytest.approx(d, abs=1e-3)
    assert ev.mean_decel_ms2[0] == pytest.approx(d, abs=1e-3)
    assert ev.v0_ms[0] == pytest.approx(v0, abs=1e-6)
    # braking distance to the standstill, v0^2 / 2d
    assert ev.braking_distance_m[0] == pytest.approx(v0 ** 2 / (2 * d), abs=0.02)
    assert ev.t_stop_s[0] == pytest.approx(2.0 + v0 / d, abs=0.005)
    # the threshold method: the stop is where v falls below v_stop_ms (v_stop / d earlier);
    # its braking distance is read at a sample, so sampled every 5 ms
    prm = {**PRM, "phase": {**PRM["phase"], "method": "threshold"}}
    ev2, _ = E.detect_events(stop(0.005), prm)
    assert ev2.t_stop_s[0] == pytest.approx(2.0 + (v0 - prm["v_stop_ms"]) / d, abs=0.005)
    assert ev2.braking_distance_m[0] == pytest.approx((v0 ** 2 - prm["v_stop_ms"] ** 2) / (2 * d),
                                                      abs=0.05)


def _reason(kin, **kw):
    ev, rj = E.detect_events(kin, PRM, **kw)
    assert len(ev) == 0, ev
    assert len(rj) == 1, rj
    return rj.reason[0], rj.detail[0]


def test_rejects_gap():
    rng = np.random.default_rng(5)
    k = make_track(1, 0.0, 12.0, 14.0, 3.0, 3.0, rng=rng)
    drop = (k.t > 4.0) & (k.t < 4.6)                    # 0.6 s hole -> new segment
    k = k[~drop].copy()
    k.loc[k.t >= 4.6, "segment"] = 1
    assert _reason(k)[0] == "gap"


def test_rejects_occlusion():
    rng = np.random.default_rng(6)
    k = make_track(1, 0.0, 12.0, 14.0, 3.0, 3.0, rng=rng)
    k.loc[(k.t > 4.0) & (k.t < 4.8), "matched"] = False
    reason, detail = _reason(k)
    assert reason == "occlusion" and "0.8" in detail
    # one Kalman-only frame is tolerated (max_unmatched_s = 0.2 s)
    k2 = make_track(1, 0.0, 12.0, 14.0, 3.0, 3.0, rng=rng)
    k2.loc[(k2.t > 4.0) & (k2.t < 4.05), "matched"] = False
    assert len(E.detect_events(k2, PRM)[0]) == 1


def test_rejects_too_late_start():
    rng = np.random.default_rng(7)
    k = make_track(1, 2.5, 12.0, 14.0, 3.0, 3.0, rng=rng)          # 0.5 s before onset
    reason, detail = _reason(k)
    assert reason == "late_start" and "settle_s" in detail
    k = make_track(2, 4.0, 12.0, 14.0, 3.0, 3.0, rng=rng)          # starts while braking
    assert _reason(k)[0] == "late_start"


def test_rejects_turning_and_region():
    rng = np.random.default_rng(8)
    k = make_track(1, 0.0, 12.0, 14.0, 3.0, 3.0, rng=rng, yaw_rate=0.3)
    assert _reason(k)[0] == "turning"
    k = make_track(2, 0.0, 12.0, 14.0, 3.0, 3.0, rng=rng)          # stops near x = -10
    region = np.array([[-100, -5], [-30, -5], [-30, 5], [-100, 5]], float)
    reason, detail = _reason(k, region=region)
    assert reason == "outside_region" and "stop" in detail
    region_ok = np.array([[-100, -5], [0, -5], [0, 5], [-100, 5]], float)
    assert len(E.detect_events(k, PRM, region=region_ok)[0]) == 1


def test_empty_region_is_a_clear_error():
    with pytest.raises(E.EventsError, match="events.region.*empty"):
        E.resolve_region({"region": []}, None, "params/demo.yaml")
    with pytest.raises(E.EventsError, match="at least 3 vertices"):
        E.validate_region([[0, 0], [1, 1]], "params/demo.yaml")
    with pytest.raises(E.EventsError, match="zero area"):
        E.validate_region([[0, 0], [1, 1], [2, 2]], "params/demo.yaml")
    k = make_track(1, 0.0, 12.0, 14.0, 3.0, 3.0)
    far = [[1000, 1000], [1010, 1000], [1010, 1010]]
    with pytest.raises(E.EventsError, match="none of the"):
        E.detect_events(k, PRM, region=np.array(far, float), source="cam1.kinematics.parquet")
    # null region without calibration: no restriction
    region, note = E.resolve_region({"region": None}, None)
    assert region is None and "no restriction" in note


def test_no_candidates_gives_empty_tables_with_columns():
    k = make_track(1, 0.0, 5.0, 10.0)
    ev, rj = E.detect_events(k, PRM)
    assert list(ev.columns) == E.EVENT_COLUMNS and len(ev) == 0
    assert list(rj.columns) == E.REJECTED_COLUMNS and len(rj) == 0


def test_write_events_round_trip(data_root):
    k = make_track(1, 0.0, 12.0, 14.0, 3.0, 3.0, rng=np.random.default_rng(1))
    ev, rj = E.detect_events(k, PRM)
    from lib import stages

    out = E.write_events(stages.outputs("70-braking-events", "x"), ev, rj,
                         {"stage": "70-braking-events", "inputs": {}, "params": {}})
    assert pd.read_csv(out["events_csv"]).shape[0] == 1
    xl = pd.read_excel(out["xlsx"], sheet_name=None)
    assert set(xl) == {"events", "rejected", "units", "provenance"}
    assert xl["events"].mean_decel_ms2[0] == pytest.approx(ev.mean_decel_ms2[0], rel=1e-9)


def _truth_rows(vid, t, v, a, x, phase):
    return pd.DataFrame({"frame": np.round(t / DT).astype(int), "t": t, "vehicle_id": vid,
                         "cls": "car", "x": x, "y": 0.0, "v": v, "a": a, "phase": phase})


def test_match_events_to_truth():
    rng = np.random.default_rng(2)
    tracks, truth = [], []
    for i, (d, tb) in enumerate([(2.8, 3.0), (3.1, 20.0), (2.5, 40.0)]):
        t = np.arange(tb - 3.0, tb + 10.0, DT)
        s, v, a = profile(t, 13.0, d, tb, ramp_s=1e-6)
        x = -80 + s
        phase = np.where(t < tb, "cruise", np.where(v > 0, "brake", "stopped"))
        a = np.where(phase == "brake", -d, 0.0)
        truth.append(_truth_rows(f"veh{i}", t, v, a, x, phase))
        if i < 2:  # the third stop is not tracked
            tracks.append(make_track(i + 1, tb - 3.0, tb + 10.0, 13.0, d, tb, rng=rng)
                          .assign(x=lambda df: df.x + 1.0))  # box-centre offset 1 m
    tracks.append(make_track(9, 60.0, 75.0, 13.0, 3.0, 63.0, rng=rng))  # no true stop: false
    ev, _ = E.detect_events(pd.concat(tracks, ignore_index=True), PRM)
    assert len(ev) == 3
    m = E.match_events_to_truth(ev, pd.concat(truth, ignore_index=True), clip="cam1")
    assert (m["n_true"], m["n_events"], m["n_matched"], m["false_events"]) == (3, 3, 2, 1)
    assert m["recall"] == pytest.approx(2 / 3)
    assert list(m["missed"].vehicle_id) == ["veh2"]
    assert sorted(m["pairs"].vehicle_id) == ["veh0", "veh1"]
    assert (m["pairs"].true_decel_ms2 - [2.8, 3.1]).abs().max() < 1e-9
    scene = {"braking_study": {"n": 2, "draws": [2.8, 3.1]}}
    assert list(E.generated_braking_sample(scene)) == [2.8, 3.1]
    scene = {"vehicles": [{"profile": "brake", "decel_ms2": 3.0}, {"profile": "constant"}]}
    assert list(E.generated_braking_sample(scene)) == [3.0]
    # the simulator's scene.yaml layout: vehicles with source braking_study and decel_ms2
    scene = {"vehicles": [{"id": "v01", "source": "braking_study", "decel_ms2": 2.7},
                          {"id": "v02", "source": "traffic"},
                          {"id": "v03", "source": "braking_study", "decel_ms2": 3.05}]}
    assert list(E.generated_braking_sample(scene)) == [2.7, 3.05]
    assert list(E.generated_braking_table(scene).vehicle_id) == ["v01", "v03"]


def test_a_speed_spike_elsewhere_in_the_track_does_not_reject_a_clean_stop():
    """A merge artefact long before the braking (smoothed speed 40 m/s for 0.2 s in an earlier
    segment) sets the track's top speed, so the threshold figure of the developed deceleration
    (median -a between 80 % and 20 % of it) is about 0; the model-vs-smoothed consistency
    check carries the smoothed stop with the model's own deceleration and keeps the stop
    (with the threshold figure it put the smoothed stop 2 s late and rejected it as fit)."""
    k = make_track(1, 0.0, 14.0, v0=12.0, decel=3.0, t_brake=5.0, rng=np.random.default_rng(4))
    spike = (k.t >= 0.4) & (k.t < 0.6)
    k.loc[spike, "v"] = 40.0
    k.loc[k.t >= 1.0, "segment"] = 1
    ev, rj = E.detect_events(k, PRM)
    assert len(ev) == 1, rj.to_dict("records")
    t_stop = 5.0 + 0.3 + (12.0 - 0.5 * 3.0 * 0.3) / 3.0
    assert abs(float(ev.t_stop_s.iloc[0]) - t_stop) < 0.05
    assert abs(float(ev.developed_decel_ms2.iloc[0]) - 3.0) < 0.1


def test_events_carry_intervals_and_an_error_budget():
    """Every uncertain quantity gets lo < value < hi from its parts (eq. 15-16, the pooled
    build-up's among them, eq. 18 of lib.phase); the timing part is NaN without a timing
    analysis and positive with one; intervals hold the truth."""
    rng = np.random.default_rng(11)
    tracks = []
    for i, (d, v0) in enumerate([(2.8, 12.0), (3.4, 14.0)]):
        tr = make_track(i + 1, 0.0, 14.0, v0=v0, decel=d, t_brake=3.0, rng=rng)
        tr["x_raw"] = tr["x"] + rng.normal(0, 0.05, len(tr))
        tracks.append(tr)
    kin = pd.concat(tracks, ignore_index=True)
    noise = {"H": np.eye(3), "pixel_sigma_px": 0.05, "split_sigma_px": 0.05,
             "meas_sigma_m": 0.0, "H_samples": None}
    ev, _ = E.detect_events(kin, PRM, clip="cam1", noise=noise)
    assert len(ev) == 2
    timing = pd.Series(0.002, index=np.arange(0, 400))
    ev_t, _ = E.detect_events(kin, PRM, clip="cam1", noise=noise, timing=timing)
    for q in E.UNCERTAIN_QUANTITIES:
        assert (ev[f"{q}_lo"] < ev[q]).all() and (ev[q] < ev[f"{q}_hi"]).all(), q
        assert ev[f"{q}_sd_time"].isna().all()
        assert (ev_t[f"{q}_sd_time"] > 0).all(), q
        assert (ev[f"{q}_sd_calib"] == 0).all()
        assert (ev[f"{q}_sd_build_up"] >= 0).all(), q
        half = (ev[f"{q}_hi"] - ev[f"{q}_lo"]) / 2
        np.testing.assert_allclose(half, 1.959964 * np.hypot(ev[f"{q}_sd_track"],
                                                             ev[f"{q}_sd_build_up"]), rtol=1e-5)
    np.testing.assert_allclose(ev.mean_decel_sd_ms2, np.hypot(ev.mean_decel_ms2_sd_track,
                                                              ev.mean_decel_ms2_sd_build_up),
                               rtol=1e-9)
    for (_, e), v0 in zip(ev.iterrows(), (12.0, 14.0)):
        assert e.v0_ms_lo < v0 < e.v0_ms_hi
    # the cruise check (eq. 19): model and smoothed cruise agree, so it adds nothing
    assert (ev.v0_ms_sd_cruise == 0).all()
    np.testing.assert_allclose(ev.v0_pre_onset_ms, ev.v0_ms, atol=0.1)


def test_cruise_check_adds_a_missed_cruise_to_v0_only():
    """Eq. 19: a cruise speed off the smoothed speed before the onset by more than z sd is
    added to v0's sd, so the interval reaches the smoothed speed; within z sd nothing is added;
    too few samples: not assessed."""
    cfg = {"z": 1.96, "window_s": 0.8, "gap_s": 0.2, "min_samples": 3}
    t = np.arange(0.0, 6.0, 0.04)
    v = np.where(t < 3.0, 13.0, 13.0 - 3.0 * (t - 3.0))
    v_pre, c = E.cruise_part(t, v, 3.0, 12.9, 0.1, cfg)
    assert v_pre == pytest.approx(13.0) and c == 0.0          # 0.1 m/s = 1 sd: agrees
    v_pre, c = E.cruise_part(t, v, 3.0, 11.8, 0.1, cfg)
    assert c == pytest.approx(1.2)                            # gave up the cruise: flagged
    assert np.isnan(E.cruise_part(t[:5], v[:5], 3.0, 11.8, 0.1, cfg)).all()
    q = {"v0_ms": 11.8, "mean_decel_ms2": 3.0, "mfdd_decel_ms2": 3.0,
         "braking_distance_m": 23.0, "duration_s": 3.9, "t_onset_s": 3.0, "t_stop_s": 6.9}
    parts = {"calib": {k: 0.0 for k in q}, "track": {k: 0.1 for k in q},
             "time": {k: 0.0 for k in q}, "cruise": {"v0_ms": c}}
    out = E.error_budget(q, {}, parts, True)
    assert out["v0_ms_sd_cruise"] == pytest.approx(1.2)
    assert out["v0_ms_lo"] < v_pre < out["v0_ms_hi"]
    assert out["v0_ms_hi"] - q["v0_ms"] == pytest.approx(1.959964 * np.hypot(0.1, 1.2),
                                                             rel=1e-5)
    # the other quantities keep their own parts
    assert out["mean_decel_ms2_hi"] - 3.0 == pytest.approx(1.959964 * 0.1, rel=1e-5)


def test_frame_time_sigma_maps_frames_and_fills_gaps():
    ser = pd.Series([0.001, 0.002, 0.004], index=[0, 1, 3])
    out = E.frame_time_sigma(np.array([0, 1, 2, 3]), ser, 4)
    np.testing.assert_allclose(out, [0.001, 0.002, 0.002, 0.004])
    np.testing.assert_allclose(E.frame_time_sigma(None, ser, 2), [0.002, 0.002])


def test_interval_table_is_readable_with_and_without_intervals():
    ev = pd.DataFrame({"event_id": ["a", "b"], "v0_ms": [12.0, 13.0],
                       "mean_decel_ms2": [2.9, np.nan], "mean_decel_ms2_lo": [2.8, np.nan],
                       "mean_decel_ms2_hi": [3.0, np.nan], "mean_decel_ms2_sd_calib": [0.03, np.nan],
                       "mean_decel_ms2_sd_track": [0.04, np.nan],
                       "mean_decel_ms2_sd_time": [np.nan, np.nan]})
    t = E.interval_table(ev)
    assert t.loc[0, "mean_decel_ms2"] == "2.90 (2.80–3.00)"
    assert t.loc[0, "v0_ms"] == "12.00" and t.loc[1, "mean_decel_ms2"] == "–"
    assert t.iloc[0, -1] == "36 / 64 / – / –"          # no build-up column: not assessed
    ev["mean_decel_ms2_sd_build_up"] = [0.04, np.nan]
    assert E.interval_table(ev).iloc[0, -1] == "22 / 39 / – / 39"
    assert "nan" not in t.to_string().lower()

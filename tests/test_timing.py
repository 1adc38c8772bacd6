"""Tests of the frame-timing evidence (lib.timing) and of the simulator's timing options
(scene.frame_dup_prob, scene.timestamp_jitter_s, truth/cam1.timing.csv), on tiny clips."""
from __future__ import annotations

import copy
import math
from fractions import Fraction

import av
import numpy as np
import pandas as pd
import pytest

from lib import params, paths, simulate, timing, video
from lib.simulate import SpecError
from lib.video import VideoError

T = 0.04
W, H = 160, 90


def _frames(n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """A static textured background with sensor noise and a bright square crossing it."""
    bg = rng.integers(40, 200, (H, W, 3)).astype(np.int16)
    bg = np.repeat(np.repeat(bg[::6, ::6], 6, 0), 6, 1)[:H, :W]
    out = []
    for k in range(n):
        img = bg + rng.normal(0, 3, (H, W, 1)).astype(np.int16)
        x = 5 + (3 * k) % (W - 30)
        img[30:55, x:x + 25] = (250, 250, 250)
        out.append(np.clip(img, 0, 255).astype(np.uint8))
    return out


@pytest.fixture(scope="module")
def constructed(tmp_path_factory):
    """A 25 fps clip with known drops (slot 10; slots 25, 26) and repeated images (frames
    5, 17, 18 -- a run of two -- and 30); times exact in 1/90000."""
    rng = np.random.default_rng(11)
    slots = [s for s in range(48) if s not in (10, 25, 26)]
    imgs = _frames(len(slots), rng)
    for k in (5, 17, 18, 30):
        imgs[k] = imgs[k - 1]
    path = tmp_path_factory.mktemp("timing") / "clip.mp4"
    video.write_video(path, imgs, [s * T for s in slots])
    return path, np.array(slots)


def test_constructed_clip_drops_and_repeats_found_exactly(constructed):
    path, slots = constructed
    s, fr = timing.analyse(path)
    assert list(fr.columns) == timing.FRAME_COLUMNS and len(fr) == len(slots) == s.n_frames
    assert fr.index[fr.image_duplicate].tolist() == [5, 17, 18, 30]
    missing = np.diff(slots, prepend=slots[0] - 1) - 1
    assert fr["missing_before"].tolist() == missing.tolist()
    assert (s.n_drop_gaps, s.n_missing, s.n_image_duplicates, s.n_pts_duplicates) == (2, 3, 4, 0)
    assert s.nominal_interval_s == pytest.approx(T, abs=1e-9)
    assert s.measured_fps == pytest.approx(25.0, abs=1e-6) and not s.vfr
    assert s.mean_fps == pytest.approx((len(slots) - 1) / (slots[-1] * T))
    # a repeat m frames into its run dates its image m intervals late (eq. 8)
    assert fr.loc[[5, 17, 18, 30], "repeat_run"].tolist() == [1, 1, 2, 1]
    assert fr.loc[18, "sigma_t_s"] == pytest.approx(math.hypot(s.sigma_t_s, 2 * T))
    assert fr.loc[4, "sigma_t_s"] == s.sigma_t_s == pytest.approx(1 / 90000 / math.sqrt(12))
    assert s.time_base == "1/90000" and s.codec == "h264" and (s.width, s.height) == (W, H)


def test_clean_cfr_clip_reports_nothing(tmp_path):
    rng = np.random.default_rng(3)
    n = 40
    p = video.write_video(tmp_path / "cfr.mp4", _frames(n, rng),
                          [k * 1001 / 30000 for k in range(n)], time_base=Fraction(1, 30000))
    s, fr = timing.analyse(p)
    assert s.n_missing == s.n_image_duplicates == s.n_pts_duplicates == s.n_static == 0
    assert not s.vfr and s.jitter_sd_s == pytest.approx(0.0, abs=1e-12)
    assert s.measured_fps == pytest.approx(29.97003, rel=1e-6)
    assert s.timestamp_resolution_s == pytest.approx(1 / 30000)
    assert s.sigma_t_max_s == s.sigma_t_s == pytest.approx(1 / 30000 / math.sqrt(12))
    assert not fr["image_duplicate"].any() and (fr["missing_before"] == 0).all()


def test_jitter_sd_recovered():
    rng = np.random.default_rng(7)
    n, sig = 3000, 0.002
    t = np.arange(n) * T + np.r_[0.0, rng.normal(0, sig, n - 1)]
    drop = rng.random(n) < 0.05
    drop[0] = False
    ia = timing.interval_analysis(np.round(t[~drop] * 90000) / 90000, 1 / 90000)
    assert ia["jitter_sd"] == pytest.approx(sig, rel=0.08)
    assert ia["vfr"] and ia["T"] == pytest.approx(T, rel=1e-3)
    assert ia["missing"].sum() == np.diff(np.flatnonzero(~drop)).sum() - (~drop).sum() + 1


def test_jitter_on_a_clip(tmp_path):
    rng = np.random.default_rng(5)
    n, sig = 120, 0.002
    t = np.arange(n) * T + np.r_[0.0, rng.normal(0, sig, n - 1)]
    p = video.write_video(tmp_path / "jit.mp4", _frames(n, rng), t)
    s, fr = timing.analyse(p)
    assert s.vfr and s.jitter_sd_s == pytest.approx(sig, rel=0.25)
    assert s.sigma_t_s == s.jitter_sd_s and s.n_missing == s.n_image_duplicates == 0


def test_rate_change_is_vfr_not_drops():
    t = np.r_[np.arange(60) * T, 59 * T + np.arange(1, 61) / 30]    # 25 fps, then 30 fps
    ia = timing.interval_analysis(np.round(t * 90000) / 90000, 1 / 90000)
    assert ia["vfr"] and ia["missing"].sum() == 0 and not ia["pts_dup"].any()
    assert ia["interval_sd"] > 0.003


def test_pts_duplicates_and_coarse_timestamps():
    # a repeated timestamp is a PTS duplicate; it does not count as an interval
    t = np.r_[np.arange(10) * T, 9 * T, np.arange(10, 20) * T]
    ia = timing.interval_analysis(t, 1 / 90000)
    assert np.flatnonzero(ia["pts_dup"]).tolist() == [10] and ia["missing"].sum() == 0
    sig, run, base = timing.timestamp_sigma(ia["pts_dup"], ia["T"], ia["jitter_sd"], 1 / 90000)
    assert run[10] == 1 and sig[10] == pytest.approx(T, rel=1e-3)
    # 24 fps stamped to the millisecond in a 1/90000 time base (41 / 42 ms intervals): the
    # spread is the 1 ms rounding's, not a variable rate
    ticks = np.round(np.arange(200) / 24 * 1000).astype(np.int64) * 90
    q = timing._resolution(ticks, 1 / 90000, 1 / 24)
    assert q == pytest.approx(0.001)
    ia = timing.interval_analysis(ticks / 90000, q)
    assert not ia["vfr"] and ia["interval_sd"] < 1.5 * q / math.sqrt(6)


def test_duplicate_flags_skip_still_stretches():
    rng = np.random.default_rng(2)
    d = np.r_[np.nan, rng.uniform(0.8, 1.2, 30), rng.uniform(0.0, 0.02, 30),
              rng.uniform(0.8, 1.2, 30)]
    d[10] = 0.01                                    # one repeat while things move
    dup, static, _ = timing.duplicate_flags(d, 0.35, 0.1, 12)
    assert np.flatnonzero(dup).tolist() == [10]
    assert static[36:55].all() and not static[:25].any()


def test_bad_input_names_the_file(tmp_path):
    missing = tmp_path / "nope.mp4"
    with pytest.raises(VideoError, match="nope.mp4: video file not found"):
        timing.analyse(missing)
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"this is not a video" * 100)
    with pytest.raises(VideoError, match="junk.mp4"):
        timing.analyse(junk)
    short = video.write_video(tmp_path / "two.mp4", _frames(2, np.random.default_rng(0)),
                              [0.0, T])
    with pytest.raises(VideoError, match="two.mp4: 2 frame"):
        timing.analyse(short)


def test_command_line(constructed, tmp_path, capsys):
    import json

    path, _ = constructed
    assert timing.main([str(path), "--json", str(tmp_path / "t.json"),
                        "--frames-dir", str(tmp_path / "fr")]) == 0
    assert "3 missing in 2 gaps, 4 repeated images" in capsys.readouterr().out
    got = json.loads((tmp_path / "t.json").read_text())[str(path)]
    assert got["n_missing"] == 3 and got["n_image_duplicates"] == 4
    fr = pd.read_csv(tmp_path / "fr" / "clip.timing.csv")
    assert list(fr.columns) == timing.FRAME_COLUMNS
    assert timing.main([str(tmp_path / "nope.mp4")]) == 2
    assert "nope.mp4: video file not found" in capsys.readouterr().err


def test_params_section_is_the_schema():
    P = timing.section({"duplicates": {"ratio": 0.1}})
    assert P["duplicates"] == {**params.defaults("timing", "duplicates"), "ratio": 0.1}
    assert P["drop_ratio"] == params.defaults("timing")["drop_ratio"]


# -- simulator options -------------------------------------------------------------------

TINY = {
    "name": "t-timing", "seed": 4, "duration_s": 2.0, "fps": 25, "resolution": [W, H],
    "camera": {"height_m": 15, "distance_m": 25, "yaw_deg": 60, "focal_px": 200},
    "noise": {"sensor_sigma": 2.0}, "road": {"n_markers": 6},
    "frame_dup_prob": 0.1, "frame_drop_prob": 0.1, "timestamp_jitter_s": 0.002,
    "vehicles": [{"lane": ln, "enter_s": -0.5 + 0.4 * i, "s0_m": 80.0, "v0_kmh": 40}
                 for i, ln in enumerate([0, 2, 1, 3, 0, 2])],
}


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    out = tmp_path_factory.mktemp("simt") / "t-timing"
    simulate.simulate(copy.deepcopy(TINY), out, write_params=False)
    return out


def test_simulator_timing_truth_contract(sim):
    tt = pd.read_csv(sim / "truth" / "cam1.timing.csv")
    assert list(tt.columns) == simulate.TIMING_TRUTH_COLUMNS
    ts = pd.read_csv(sim / "videos" / "cam1.timestamps.csv")
    with av.open(str(sim / "videos" / "cam1.mp4")) as c:
        pts = np.array([float(f.pts * f.time_base) for f in c.decode(video=0)])
    assert len(tt) == len(ts) == len(pts)
    assert tt["frame"].tolist() == list(range(len(tt)))
    # the written times are the PTS and the timestamps file; the slots are the nominal grid
    assert np.allclose(tt.t_written, ts.t, atol=1e-9) and np.allclose(pts, ts.t, atol=1e-9)
    assert np.allclose(tt.t_slot, tt.slot / 25, atol=1e-12)
    assert np.allclose(tt.jitter_s, tt.t_written - tt.t_slot, atol=1e-12)
    assert tt.jitter_s[0] == 0 and 0.001 < tt.jitter_s[1:].std() < 0.003
    assert tt.slot.iloc[-1] < 2.0 * 25 and tt.slot.is_monotonic_increasing
    assert tt.missing_before.sum() + len(tt) == tt.slot.iloc[-1] + 1
    assert tt.missing_before.sum() > 0 and tt.duplicate.sum() > 0 and not tt.duplicate[0]
    # a repeat shows the previous frame's capture: its truth rows and image are that frame's
    dup = np.flatnonzero(tt.duplicate)
    assert np.allclose(tt.t_capture[dup], tt.t_capture[dup - 1])
    nd = np.flatnonzero(~tt.duplicate)
    assert np.allclose(tt.t_capture[nd], tt.t_slot[nd])
    truth = pd.read_csv(sim / "truth" / "cam1.csv")
    for k in dup:
        a = truth[truth.frame == k].drop(columns="frame").reset_index(drop=True)
        b = truth[truth.frame == k - 1].drop(columns="frame").reset_index(drop=True)
        pd.testing.assert_frame_equal(a, b)
    assert np.allclose(truth.groupby("frame").t.first(), tt.t_capture[truth.frame.unique()])


def test_timing_analysis_finds_the_simulated_truth(sim):
    tt = pd.read_csv(sim / "truth" / "cam1.timing.csv")
    s, fr = timing.analyse(sim / "videos" / "cam1.mp4")
    assert s.time_source == "timestamps.csv"
    assert fr["image_duplicate"].tolist() == tt["duplicate"].tolist()
    assert fr["missing_before"].tolist() == tt["missing_before"].tolist()
    assert s.vfr and s.jitter_sd_s == pytest.approx(tt.jitter_s[1:].std(), rel=0.35)


def test_simulator_timing_defaults_and_limits():
    spec = simulate.validate_spec({"name": "x", "duration_s": 1.0})
    tt = simulate.timing_truth(spec)
    assert not tt.duplicate.any() and (tt.missing_before == 0).all()
    assert (tt.t_written == tt.t_slot).all() and (tt.t_capture == tt.t_slot).all()
    with pytest.raises(SpecError, match="timestamp_jitter_s"):
        simulate.timing_truth(simulate.validate_spec({"name": "x", "timestamp_jitter_s": 0.05}))


# -- stage 15-frame-timing: the two files, their readers, the DAG declaration ----------------

def _stage_files(d, clip="clip"):
    return {"timing": d / f"{clip}.timing.csv", "timing_summary": d / f"{clip}.timing.json"}


def test_stage_writes_the_summary_and_the_frame_table(constructed, tmp_path):
    import dataclasses
    import json

    from lib import provenance

    path, slots = constructed
    outs = _stage_files(tmp_path)
    s, fr = timing.run_stage({"video": [path]}, outs, {}, "x", "clip")
    got = pd.read_csv(outs["timing"])
    assert list(got.columns) == timing.FRAME_COLUMNS and len(got) == len(slots)
    assert got["frame"].tolist() == list(range(len(slots)))
    assert np.allclose(got["t"], fr["t"], atol=1e-9, rtol=0)
    assert np.allclose(got["sigma_t_s"], fr["sigma_t_s"], rtol=1e-9, atol=0)
    assert got["image_duplicate"].dtype == bool and got.index[got.image_duplicate].tolist() == [5, 17, 18, 30]
    doc = json.loads(outs["timing_summary"].read_text())
    fields = {f.name for f in dataclasses.fields(timing.TimingSummary)}
    assert fields | {"crossing", "clip", "verdict", "frames_file", "frames_sha256",
                     "provenance"} == set(doc)
    assert {k: doc[k] for k in fields} == json.loads(provenance.dumps_json(s.to_dict()))
    assert (doc["crossing"], doc["clip"], doc["frames_file"]) == ("x", "clip", "clip.timing.csv")
    assert doc["frames_sha256"] == provenance.sha256(outs["timing"])
    assert doc["provenance"]["stage"] == "15-frame-timing"
    assert doc["provenance"]["params"]["timing"] == timing.section({})
    assert list(doc["provenance"]["inputs"].values()) == [provenance.sha256(path)]
    # the header's nominal 25 fps is right; its average rate (23.44) is lowered by the drops
    assert doc["verdict"] == ("3 dropped frames in 2 gaps; 4 repeated images (shown after their "
                              "capture); sigma_t 0.00321 ms, up to 80 ms")
    assert timing.declared_rate(doc) == (25.0, "guessed_rate")
    assert not list(tmp_path.glob(".*.tmp"))                  # written atomically


def test_stage_times_are_the_detection_stage_times(sim, tmp_path):
    """With ``<clip>.timestamps.csv`` declared, the frame times are lib.video's (the ones every
    detection gets); a timestamps file lib.video would not read is refused."""
    vid, ts = sim / "videos" / "cam1.mp4", sim / "videos" / "cam1.timestamps.csv"
    outs = _stage_files(tmp_path, "cam1")
    s, _ = timing.run_stage({"video": [vid, ts]}, outs, None, "t-timing", "cam1")
    got = pd.read_csv(outs["timing"])
    assert s.time_source == "timestamps.csv"
    assert np.allclose(got["t"], video.frame_times(vid), atol=1e-9, rtol=0)
    other = tmp_path / "elsewhere.timestamps.csv"
    other.write_bytes(ts.read_bytes())
    with pytest.raises(VideoError, match="elsewhere.timestamps.csv: declared as the frame times"):
        timing.run_stage({"video": [vid, other]}, _stage_files(tmp_path / "x", "cam1"))
    assert not (tmp_path / "x").exists()


def test_stage_declaration_and_the_events_input(data_root):
    from lib import stages

    P = params.validate({"crossing": "x", "clips": ["north", "south"]})
    ins, outs = stages.files("15-frame-timing", "x", "south", P)
    assert ins == {"video": [paths.video_file("x", "south")]}       # no timestamps file here
    assert outs == {"timing_summary": paths.timing_summary_file("x", "south"),
                    "timing": paths.timing_file("x", "south")}
    assert outs["timing"] == data_root / "interim" / "x" / "south.timing.csv"
    assert outs["timing_summary"] == data_root / "interim" / "x" / "south.timing.json"
    ts = paths.timestamps_file("x", "south")
    ts.parent.mkdir(parents=True)
    ts.write_text("frame,t\n")
    assert stages.inputs("15-frame-timing", "x", "south", P)["video"][1] == ts
    ev = stages.inputs("70-braking-events", "x", None, P)
    assert ev["timing"] == [paths.timing_file("x", "north"), paths.timing_file("x", "south")]
    assert ev["kinematics"] == [paths.kinematics_file("x", c) for c in ("north", "south")]
    rep = stages.inputs("90-report", "x", None, P)
    assert rep["timing_summary"] == [paths.timing_summary_file("x", c) for c in ("north", "south")]
    got = stages.parameters("15-frame-timing", "x", "south", P)
    assert set(got) == {"crossing", "clip", "timing", "inputs", "outputs"}
    assert got["timing"] == timing.section({})


def test_frame_sigma_reads_the_table(constructed, tmp_path):
    path, _ = constructed
    outs = _stage_files(tmp_path)
    _, fr = timing.run_stage({"video": path}, outs)
    sig = timing.frame_sigma(outs["timing"])
    assert sig.name == "sigma_t_s" and sig.index.name == "frame"
    assert sig.index.dtype == np.int64 and sig.dtype == np.float64
    assert sig.index.tolist() == fr["frame"].tolist()
    assert np.allclose(sig.to_numpy(), fr["sigma_t_s"].to_numpy(), rtol=1e-9, atol=0)
    assert sig[18] == pytest.approx(math.hypot(sig[4], 2 * T), rel=1e-9)
    # only frame and sigma_t_s are needed; rows in any order
    small = tmp_path / "small.csv"
    small.write_text("sigma_t_s,frame\n0.002,3\n0.001,1\n")
    assert timing.frame_sigma(small).to_dict() == {1: 0.001, 3: 0.002}


@pytest.mark.parametrize("text, match", [
    (None, "nope.timing.csv: frame-timing table not found"),
    ("", "bad.timing.csv: not a frame-timing table"),
    ("frame,t\n0,0.0\n", "bad.timing.csv: no column 'sigma_t_s'"),
    ("t,sigma_t_s\n0.0,0.001\n", "bad.timing.csv: no column 'frame'"),
    ("frame,sigma_t_s\n", "bad.timing.csv: frame-timing table has no rows"),
    ("frame,sigma_t_s\n0,0.001\n1.5,0.001\n", r"bad.timing.csv: column 'frame', line 3: '1.5' is not a frame number"),
    ("frame,sigma_t_s\n0,0.001\n0,0.001\n", r"column 'frame', line 3: .* repeats"),
    ("frame,sigma_t_s\n0,0.001\n1,x\n", r"column 'sigma_t_s', line 3: 'x' is not a timestamp sigma"),
    ("frame,sigma_t_s\n0,-0.001\n", r"column 'sigma_t_s', line 2: '-0.001'"),
])
def test_frame_sigma_bad_file_names_file_and_column(tmp_path, text, match):
    p = tmp_path / ("nope.timing.csv" if text is None else "bad.timing.csv")
    if text is not None:
        p.write_text(text)
    with pytest.raises(timing.TimingError, match=match):
        timing.frame_sigma(p)


def test_report_table_one_row_per_clip(constructed, tmp_path):
    import json

    path, _ = constructed
    rng = np.random.default_rng(3)
    clean = video.write_video(tmp_path / "clean.mp4", _frames(40, rng),
                              [k * 1001 / 30000 for k in range(40)], time_base=Fraction(1, 30000))
    jit = video.write_video(tmp_path / "jit.mp4", _frames(60, rng),
                            np.arange(60) * T + np.r_[0.0, rng.normal(0, 0.002, 59)])
    files = []
    for clip, v in (("cam2", clean), ("cam1", path), ("cam3", jit)):
        outs = _stage_files(tmp_path, clip)
        timing.run_stage({"video": v}, outs, {}, "x", clip)
        files.append(outs["timing_summary"])
    tab = timing.report_table(files)
    assert list(tab.columns) == timing.REPORT_COLUMNS
    assert tab["clip"].tolist() == ["cam2", "cam1", "cam3"]            # the order given
    r = tab.set_index("clip")
    assert r.loc["cam2", "measured fps"] == pytest.approx(29.97, abs=1e-4)
    assert r.loc["cam2", "verdict"] == ("clean: constant 29.97 fps, no dropped or repeated "
                                        "frames; sigma_t 0.00962 ms")
    assert r.loc["cam1", ["frames", "dropped frames", "repeated images"]].tolist() == [45, 3, 4]
    assert r.loc["cam1", "declared fps"] == 25.0
    assert r.loc["cam1", "sigma_t max (ms)"] == pytest.approx(80.0, abs=1e-3)
    assert r["VFR"].tolist() == ["no", "no", "yes"]
    assert 1.0 < r.loc["cam3", "jitter (ms)"] == r.loc["cam3", "sigma_t (ms)"] < 3.0
    assert "variable frame rate (timestamp jitter" in r.loc["cam3", "verdict"]
    assert (r["time source"] == "pts").all()
    doc = json.loads(files[0].read_text())
    del doc["verdict"]
    files[0].write_text(json.dumps(doc))
    with pytest.raises(timing.TimingError, match="cam2.timing.json: no key 'verdict'"):
        timing.report_table(files)
    with pytest.raises(timing.TimingError, match="none.timing.json: frame-timing summary not found"):
        timing.report_table([tmp_path / "none.timing.json"])


def test_verdict_rate_tolerance_is_the_schema_default():
    # a header stating 24 fps for a clip stamped at 24.04 fps (as the real residential-street.mp4)
    s = {"n_missing": 0, "n_drop_gaps": 0, "n_image_duplicates": 0, "n_pts_duplicates": 0,
         "vfr": False, "jitter_sd_s": 0.0, "declared_guessed_fps": None, "declared_base_fps": 24.0,
         "declared_average_fps": 24.013, "measured_fps": 24.0397, "nominal_interval_s": 1 / 24.0397,
         "n_static": 0, "sigma_t_s": 1e-5, "sigma_t_max_s": 1e-5}
    assert timing.declared_rate(s) == (24.0, "base_rate")
    assert abs(24.0 / 24.0397 - 1) > params.defaults("timing")["rate_tolerance"]
    assert "declared 24 fps is 0.17 % below the measured 24.04 fps" in timing.verdict(s)
    assert timing.verdict(s, {"rate_tolerance": 0.002}) == (
        "clean: constant 24.04 fps, no dropped or repeated frames; sigma_t 0.01 ms")
    assert timing.declared_rate({**s, "declared_base_fps": None}) == (24.013, "average_rate")
    assert timing.declared_rate({"declared_average_fps": None}) == (None, None)

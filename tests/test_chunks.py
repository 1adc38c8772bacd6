"""Chunked clips (lib.chunks): the plan, seeking and skipping undecodable frames
(lib.video.iter_frames), stitching tracks at chunk borders, a corrupt stretch reported with its
time range, a killed chunk job redone alone, and write errors that name the path."""
from __future__ import annotations

import errno
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from unittest import mock

import numpy as np
import pandas as pd
import pytest
import yaml

from lib import chunks as CH
from lib import paths, provenance, tracking as TR, video as V

FPS = 25.0


def _frames(n, w=320, h=160, seed=0):
    """A textured road with two cars driving across it in opposite directions (one textured,
    one painted), and sensor noise."""
    rng = np.random.default_rng(seed)
    road = (60 + rng.integers(0, 25, (h, w, 3))).astype(np.uint8)
    car1 = (150 + rng.integers(0, 100, (22, 36, 3))).astype(np.uint8)
    car2 = np.zeros((20, 32, 3), np.uint8)
    car2[:] = (30, 170, 230)
    car2[5:15, 6:26] = (20, 60, 90)
    out = []
    for i in range(n):
        img = road.copy()
        img += rng.integers(0, 4, img.shape, dtype=np.uint8)
        x = int(round(6 + i * 1.6))
        img[35:57, x:x + 36] = car1
        x2 = int(round(w - 40 - i * 1.1))
        img[100:120, x2:x2 + 32] = car2
        out.append(img)
    return out


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    d = tmp_path_factory.mktemp("chunkclip")
    p = d / "cam1.mp4"
    V.write_video(p, _frames(150), np.arange(150) / FPS)
    return p


def _corrupt(src: Path, dst: Path, t0: float, t1: float, seed=1) -> None:
    """Copy ``src`` with the packets of frames ``t0 <= t <= t1`` overwritten by noise."""
    import av

    c = av.open(str(src))
    s = c.streams.video[0]
    tb = float(s.time_base)
    pk = [(p.pts * tb, p.pos, p.size) for p in c.demux(s) if p.size]
    c.close()
    data = bytearray(src.read_bytes())
    rng = np.random.default_rng(seed)
    for t, pos, size in pk:
        if t0 - 1e-9 <= t <= t1 + 1e-9:
            data[pos:pos + size] = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
    dst.write_bytes(bytes(data))


# ---- the plan ------------------------------------------------------------------------------

def test_plan_owns_every_time_once_and_overlaps_by_half_the_overlap_each_side():
    ch = CH.plan(135.0, 60.0, 10.0)
    assert [c.name for c in ch] == ["c000", "c001", "c002"]
    assert ch[0].own_start_s == -math.inf and ch[-1].own_end_s == math.inf
    assert (ch[1].own_start_s, ch[1].own_end_s, ch[1].start_s, ch[1].end_s) == (60, 120, 55, 125)
    t = np.linspace(0, 135, 5001)
    owners = np.sum([CH.owned(t, c) for c in ch], axis=0)
    assert np.all(owners == 1)
    # a remainder shorter than the overlap belongs to the chunk before it
    assert len(CH.plan(129.0, 60.0, 10.0)) == 2 and len(CH.plan(130.0, 60.0, 10.0)) == 3
    assert len(CH.plan(120.0, 60.0, 10.0)) == 2
    assert len(CH.plan(30.0, 60.0, 10.0)) == 1
    with pytest.raises(CH.ChunkError, match="overlap_s"):
        CH.plan(100.0, 10.0, 10.0)


def test_frame_range_follows_the_frame_times():
    t = np.arange(100) / FPS
    c = CH.plan(t[-1], 1.0, 0.4)[1]
    i0, i1 = CH.frame_range(t, c)
    assert t[i0] >= c.start_s and t[i0 - 1] < c.start_s
    assert t[i1 - 1] < c.end_s <= t[i1]


# ---- seeking and skipping ------------------------------------------------------------------

def test_iter_frames_from_a_start_frame_seeks_and_returns_the_same_frames(clip):
    whole = list(V.iter_frames(clip))
    part = list(V.iter_frames(clip, start=90, stop=120))
    assert [f.index for f in part] == list(range(90, 120))
    for f in part:
        assert f.t == whole[f.index].t
        assert np.array_equal(f.image, whole[f.index].image)


def test_undecodable_frames_are_skipped_and_reported_with_their_time_range(clip, tmp_path):
    bad = tmp_path / "cam1.mp4"
    _corrupt(clip, bad, 2.4, 3.0)
    with pytest.raises(V.VideoError, match="chunk_s"):
        list(V.iter_frames(bad))
    faults: list = []
    got = [f.index for f in V.iter_frames(bad, errors="skip", faults=faults)]
    assert len(faults) == 1
    f = faults[0]
    # the corrupt packets' frames (60-75), and the few around them the decoder could not
    # rebuild without them or gave out of order: one run, well before the clip's end
    assert 56 <= f["first_frame"] <= 60 and 75 <= f["last_frame"] < 120
    assert f["frames"] == f["last_frame"] - f["first_frame"] + 1
    assert f["t_start_s"] <= 2.4 + 1e-9 and f["t_end_s"] >= 3.0 - 1e-9
    assert "Invalid data" in f["error"]
    assert got == [i for i in range(150) if not f["first_frame"] <= i <= f["last_frame"]]


# ---- stitching -----------------------------------------------------------------------------

def _track(tid, frames, x0, vx, matched=True):
    f = np.asarray(frames)
    x = x0 + vx * f
    return pd.DataFrame({"frame": f.astype("int64"), "t": f / FPS, "track_id": tid, "class": "car",
                         "score": 1.0, "x1": x, "y1": 10.0, "x2": x + 20.0, "y2": 30.0,
                         "matched": matched, "split": False, "edges": 15})[TR.TRACK_COLUMNS]


def test_stitch_joins_the_same_boxes_across_the_border_and_trims_the_unjoined():
    plan = CH.plan(10.0, 4.0, 2.0)          # borders at 4 and 8 s; overlap +-1 s
    assert len(plan) == 3
    # vehicle A: seen by chunk 0 until 5 s and by chunk 1 from 3 s (local ids 7 and 2)
    a0 = _track(7, range(0, 125), 0.0, 1.0)
    a1 = _track(2, range(75, 200), 0.0, 1.0)
    # vehicle B only in chunk 1's overlap before the border (chunk 0 missed it): trimmed
    b1 = _track(5, range(80, 95), 300.0, 0.0)
    c0, c1 = a0, pd.concat([a1, b1], ignore_index=True)
    parts = [c0, c1, TR.empty_tracks()]
    out, rep = CH.stitch(parts, plan, {"link": {"enabled": False}})
    assert rep["borders"][0]["joined"] == 1
    assert rep["borders"][0]["median_iou"] == pytest.approx(1.0)
    assert sorted(out.track_id.unique()) == [1]
    g = out[out.track_id == 1]
    assert g.frame.tolist() == list(range(0, 200))          # one vehicle, each frame once
    assert g.x1.tolist() == pytest.approx(np.arange(200, dtype=float))


def test_stitch_keeps_two_vehicles_apart_and_numbers_them_by_first_frame():
    plan = CH.plan(8.0, 4.0, 2.0)
    p0 = pd.concat([_track(1, range(50, 125), 0.0, 1.0), _track(2, range(10, 125), 0.0, 0.5)
                    .assign(y1=60.0, y2=80.0)], ignore_index=True)
    p1 = pd.concat([_track(1, range(75, 200), 0.0, 0.5).assign(y1=60.0, y2=80.0),
                    _track(9, range(75, 150), 0.0, 1.0)], ignore_index=True)
    out, rep = CH.stitch([p0, p1], plan, {"link": {"enabled": False}})
    assert rep["borders"][0]["joined"] == 2
    first = out.groupby("track_id").frame.min()
    assert first.to_dict() == {1: 10, 2: 50}
    assert out.groupby("track_id").frame.max().to_dict() == {1: 199, 2: 149}
    assert not out.duplicated(["track_id", "frame"]).any()


# ---- chunk jobs against one job -----------------------------------------------------------

MOG2 = {"backend": "mog2", "mog2": {"init_background_s": 6.0}}


def test_chunked_detection_equals_one_job_in_the_first_chunk_and_reports_a_corrupt_stretch(
        clip, tmp_path):
    from lib import detection as D

    whole = D.detect_video(clip, MOG2)
    plan = CH.plan(V.frame_times(clip)[-1], 2.0, 1.0)
    files, logs = [], []
    bad = tmp_path / "bad.mp4"
    _corrupt(clip, bad, 2.6, 3.2)
    for ch in plan:
        f, lg = tmp_path / f"{ch.name}.det.parquet", tmp_path / f"{ch.name}.decode.json"
        CH.detect_chunk(bad, ch, MOG2, f, lg, warmup_s=1.0)
        files.append(f)
        logs.append(lg)
    gathered = CH.gather_detections(files, plan)
    assert gathered.frame.is_monotonic_increasing
    log = CH.chunk_log(logs, plan, 2.0, 1.0, 150)
    assert [fl["chunk"] for fl in log["faults"]] == ["c001"]       # only the chunk owning it
    fl = log["faults"][0]
    assert 2.4 <= fl["t_start_s"] <= 2.6 + 1e-9 and 3.2 - 1e-9 <= fl["t_end_s"] < 4.0
    assert log["undecodable_frames"] == fl["frames"] >= 16
    # frames after the stretch were still detected, and none inside it
    assert gathered[(gathered.t > fl["t_end_s"]) & (gathered.t < 6.0)].frame.nunique() > 10
    assert gathered[(gathered.t >= fl["t_start_s"]) & (gathered.t <= fl["t_end_s"])].empty
    # on the intact file, the first chunk starts as the whole clip does: identical detections
    f0 = tmp_path / "clean.c000.parquet"
    CH.detect_chunk(clip, plan[0], MOG2, f0, tmp_path / "clean.c000.json", warmup_s=1.0)
    cols = ["frame", "x1", "y1", "x2", "y2"]
    a = CH.gather_detections([f0], plan[:1])[cols]
    a = a[a.frame < 50].reset_index(drop=True)
    b = whole[whole.frame < 50][cols].reset_index(drop=True)
    assert len(a) == 100
    pd.testing.assert_frame_equal(a, b)


def test_a_car_standing_in_a_chunks_warm_up_leaves_no_ghost(tmp_path):
    """A car stands on one spot through a chunk's warm-up, then drives off: the chunk's MOG2
    holds it as a continuous run does (learned freely in the warm-up, it became background
    and its spot a ghost blob once it had gone, which the next cars there merged with), so
    after it has gone the chunk finds nothing on the spot, and as many boxes as the whole
    clip."""
    from lib import detection as D

    rng = np.random.default_rng(7)
    w, h, n = 320, 160, 200
    road = (60 + rng.integers(0, 25, (h, w, 3))).astype(np.uint8)
    car = (150 + rng.integers(0, 100, (22, 36, 3))).astype(np.uint8)
    frames = []
    for i in range(n):
        t = i / FPS
        x = (-40 + 180 * t if t < 1.0 else 140 if t < 4.4 else 140 + 120 * (t - 4.4))
        img = road + rng.integers(0, 4, road.shape, dtype=np.uint8)
        x = int(round(x))
        if -36 < x < w:
            img[60:82, max(0, x):min(w, x + 36)] = car[:, max(0, -x):min(36, w - x)]
        frames.append(img)
    clip = tmp_path / "cam1.mp4"
    V.write_video(clip, frames, np.arange(n) / FPS)
    prm = {"backend": "mog2", "mog2": {"init_background_s": 0.9, "history": 20,
                                       "min_side_px": 4}}
    plan = CH.plan(V.frame_times(clip)[-1], 4.0, 1.0)
    ch = plan[1]
    assert ch.start_s < 4.0 and ch.start_s - 2.0 > 1.0      # the warm-up: the car stands
    f = tmp_path / "c001.parquet"
    CH.detect_chunk(clip, ch, prm, f, tmp_path / "c001.json", warmup_s=2.0)
    part = pd.read_parquet(f)
    whole = D.detect_video(clip, prm)
    whole = whole[whole.t >= ch.start_s - 1e-9]
    gone = part[part.t > 6.0]                                 # the car is out of view
    assert gone.empty, gone
    assert abs(len(part) - len(whole)) <= 2


def test_stage_30_stitches_chunk_tracks_into_the_clip_tracks(clip, tmp_path):
    """Chunk jobs (detect + track) then stage 30's stitch: the two boxes are two tracks over
    the whole clip, as one job finds them."""
    from lib import detection as D

    tp = {"backend": "bytetrack", "link": {"enabled": False}}
    vp = {"chunk_s": 2.0, "overlap_s": 1.0}
    plan = CH.plan(V.frame_times(clip)[-1], 2.0, 1.0)
    tfiles = []
    for ch in plan:
        f, lg, tf = (tmp_path / f"{ch.name}.{k}" for k in ("det.parquet", "decode.json",
                                                           "tracks.parquet"))
        CH.detect_chunk(clip, ch, MOG2, f, lg, warmup_s=1.0)
        CH.track_chunk(clip, f, ch, tp, tf)
        tfiles.append(tf)
    out = {"tracks": tmp_path / "tracks.parquet", "stitch": tmp_path / "stitch.json"}
    tracks = TR.run_stage({"detections": tmp_path / "unused", "video": clip,
                           "chunk_tracks": tfiles}, out, tp, video=vp)
    rep = json.loads(out["stitch"].read_text())
    assert rep["chunked"] and len(rep["borders"]) == len(plan) - 1
    assert all(b["joined"] == 2 for b in rep["borders"])
    whole = TR.track_video(clip, D.detect_video(clip, MOG2), tp)
    assert tracks.track_id.nunique() == whole.track_id.nunique() == 2
    span = tracks.groupby("track_id").frame.agg(["min", "max"]).sort_values("min")
    span1 = whole.groupby("track_id").frame.agg(["min", "max"]).sort_values("min")
    assert np.abs(span.to_numpy() - span1.to_numpy()).max() <= 2


# ---- write errors ----------------------------------------------------------------------------

def test_a_full_disk_or_a_forbidden_folder_names_the_output(tmp_path):
    target = tmp_path / "out" / "x.json"

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    with mock.patch("os.fsync", full), pytest.raises(provenance.WriteError) as e:
        provenance.write_json(target, {"a": 1})
    assert str(target) in str(e.value) and "no space left" in str(e.value)
    assert not target.exists() and not list(target.parent.glob(".*.tmp"))

    def denied(*a, **k):
        raise PermissionError(errno.EACCES, "Permission denied", str(tmp_path / "ro" / ".x.tmp"))

    with mock.patch("tempfile.mkstemp", denied), pytest.raises(provenance.WriteError) as e:
        provenance.write_parquet(tmp_path / "ro" / "x.parquet", pd.DataFrame({"a": [1]}))
    assert str(tmp_path / "ro" / "x.parquet") in str(e.value) and "permission" in str(e.value)


# ---- a killed chunk job ----------------------------------------------------------------------

def _snakemake():
    exe = shutil.which("snakemake", path=str(paths.ROOT / ".venv" / "bin")) or \
        shutil.which("snakemake")
    if exe is None:
        pytest.skip("snakemake not installed")
    return exe


def test_killing_the_dag_mid_chunk_and_rerunning_redoes_only_the_unfinished_chunks(clip, tmp_path):
    exe = _snakemake()
    root = tmp_path / "root"
    (root / "params").mkdir(parents=True)
    (root / "notebooks").symlink_to(paths.ROOT / "notebooks")
    (root / "params" / "tiny.yaml").write_text(yaml.safe_dump({
        "crossing": "tiny", "clips": ["cam1"], "detection": MOG2,
        "tracking": {"backend": "bytetrack"},
        "video": {"chunk_s": 2.0, "overlap_s": 0.5, "warmup_s": 0.5}}))
    vid = root / "data" / "raw" / "tiny" / "videos" / "cam1.mp4"
    vid.parent.mkdir(parents=True)
    shutil.copy(clip, vid)
    env = dict(os.environ, WORKBENCH_ROOT=str(root), WORKBENCH_DATA=str(root / "data"))
    plan = CH.plan(V.frame_times(vid)[-1], 2.0, 0.5)
    targets = [str(Path("data/interim/tiny/chunks") / f"cam1.{c.name}.detections.parquet")
               for c in plan]
    # --rerun-incomplete as in profiles/local and the Makefile: the job that was running
    # when the DAG was killed is redone (its output, written atomically, may or may not exist)
    cmd = [exe, *targets, "-s", str(paths.ROOT / "Snakefile"), "-d", str(root), "--cores", "1",
           "--rerun-incomplete", "--config", "crossings=tiny"]
    chunk_dir = root / "data" / "interim" / "tiny" / "chunks"
    outs = lambda: sorted(chunk_dir.glob("*.parquet")) if chunk_dir.is_dir() else []  # noqa: E731
    proc = subprocess.Popen(cmd, cwd=root, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 240
    while len(outs()) < 1 and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)        # the DAG and the chunk job it was running
    proc.wait()
    done = {p.name: p.stat().st_mtime_ns for p in outs()}
    assert 1 <= len(done) < len(plan), done
    # a killed Snakemake leaves its lock: --unlock (README, "When a run is killed"), then rerun
    u = subprocess.run(cmd + ["--unlock"], cwd=root, env=env, capture_output=True, text=True,
                       timeout=120)
    assert u.returncode == 0, u.stderr[-2000:]
    r = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    after = {p.name: p.stat().st_mtime_ns for p in outs()}
    assert len(after) == len(plan)
    rewritten = [k for k, v in done.items() if after[k] != v]
    assert len(rewritten) <= 1             # finished chunks were not redone (but the one job
    #                                        running at the kill, if it had just written)
    redone = [ln for ln in r.stderr.splitlines() if ln.strip().startswith("wildcards:")]
    assert len(redone) == len(plan) - len(done) + len(rewritten)   # only those jobs
    assert not list(chunk_dir.glob(".*.tmp"))                 # no temporary file left behind


def test_frame_timing_contact_sheets_and_the_report_table_survive_a_corrupt_stretch(clip, tmp_path):
    """Stage 15 and the notebooks' pictures decode around a corrupt stretch; the report's
    table names it."""
    from lib import timing

    bad = tmp_path / "cam1.mp4"
    _corrupt(clip, bad, 2.4, 3.0)
    summary, frames = timing.analyse(bad)
    assert summary.n_frames == 150 and summary.n_missing == 0
    sheet = TR.contact_sheet(bad, TR.empty_tracks(), n=6, width=160)
    assert sheet.ndim == 3
    log = tmp_path / "cam1.chunks.json"
    plan = CH.plan(V.frame_times(bad)[-1], 2.0, 1.0)
    for ch in plan:
        CH.detect_chunk(bad, ch, MOG2, tmp_path / f"{ch.name}.parquet",
                        tmp_path / f"{ch.name}.decode.json", warmup_s=1.0)
    CH.write_clip_log(log, CH.chunk_log([tmp_path / f"{ch.name}.decode.json" for ch in plan],
                                        plan, 2.0, 1.0, 150))
    tab = CH.decode_table([log])
    assert tab.loc[0, "clip"] == "cam1" and tab.loc[0, "jobs"] == "3 chunks of 2 s"
    assert tab.loc[0, "undecodable frames"] >= 16
    assert tab.loc[0, "undecodable stretches"].startswith("2.")


def test_a_chunk_job_that_cannot_write_says_which_file_in_its_last_line(clip, tmp_path, capsys,
                                                                        monkeypatch):
    """``python -m lib.chunks`` (a chunk job): a full disk ends with one line naming the output."""
    root = tmp_path / "root"
    (root / "params").mkdir(parents=True)
    (root / "params" / "tiny.yaml").write_text(yaml.safe_dump({
        "crossing": "tiny", "clips": ["cam1"], "detection": MOG2,
        "video": {"chunk_s": 2.0, "overlap_s": 0.5}}))
    vid = root / "data" / "raw" / "tiny" / "videos" / "cam1.mp4"
    vid.parent.mkdir(parents=True)
    shutil.copy(clip, vid)
    monkeypatch.setattr(paths, "ROOT", root)
    monkeypatch.setenv("WORKBENCH_DATA", str(root / "data"))
    out = paths.chunk_file("tiny", "cam1", "c001", "detections.parquet")
    io = {"input": {"video": [str(vid)]},
          "output": {"detections": str(out),
                     "decode": str(paths.chunk_file("tiny", "cam1", "c001", "decode.json"))}}

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    with mock.patch("pyarrow.parquet.write_table", full):
        rc = CH.main(["detect", "tiny", "cam1", "c001", "--io", json.dumps(io)])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert rc == 1
    assert err.startswith("error: detect tiny/cam1 c001: ") and str(out) in err
    assert "no space left" in err and not out.exists()

"""lib.video: true frame times (PTS / timestamps file), grabbing, bad input."""
from __future__ import annotations

from fractions import Fraction

import numpy as np
import pandas as pd
import pytest

from lib import video
from lib.bench import synthetic_clip
from tests.conftest import require_shared

FPS_2997 = 30000 / 1001


@pytest.fixture(scope="module")
def dropped_clip(tmp_path_factory):
    """29.97 fps, 5 % dropped frames, PTS exact (time base 1/30000), with timestamps file."""
    p = tmp_path_factory.mktemp("vid") / "drop.mp4"
    truth = synthetic_clip(p, fps=FPS_2997, duration_s=3.0, n_vehicles=1, drop_prob=0.05, seed=5)
    return p, truth


def _true_times(p):
    return pd.read_csv(video.timestamps_path(p))["t"].to_numpy()


def test_pts_times_with_dropped_frames_at_2997(dropped_clip):
    p, _ = dropped_clip
    t_true = _true_times(p)
    n_nominal = int(3.0 * FPS_2997)
    assert len(t_true) < n_nominal            # some frames were dropped
    # times from PTS only (timestamps file ignored): equal the true times
    t = np.array([f.t for f in video.iter_frames(p, timestamps=False)])
    assert len(t) == len(t_true)
    np.testing.assert_allclose(t, t_true, atol=1e-6)
    # frame/round(fps) would be wrong by whole frame intervals after the first drop
    naive = np.arange(len(t)) / round(FPS_2997)
    assert np.abs(naive - t_true).max() > 0.03
    np.testing.assert_allclose(video.frame_times(p, timestamps=False), t_true, atol=1e-6)


def test_timestamps_file_is_preferred(tmp_path):
    p = tmp_path / "c.mp4"
    synthetic_clip(p, fps=25, duration_s=1.0, n_vehicles=0, write_timestamps=False, seed=1)
    n = video.probe(p).n_frames
    t_file = np.arange(n) * 0.05 + 0.001 * np.arange(n) ** 1.5     # VFR, not the PTS clock
    pd.DataFrame({"frame": np.arange(n), "t": t_file}).to_csv(video.timestamps_path(p),
                                                              index=False)
    t = np.array([f.t for f in video.iter_frames(p)])
    np.testing.assert_allclose(t, t_file)
    assert video.probe(p).time_source == "timestamps.csv"
    # PTS-only still available
    np.testing.assert_allclose(video.frame_times(p, timestamps=False), np.arange(n) / 25, atol=1e-6)


def test_timestamps_row_count_mismatch_is_an_error(tmp_path):
    p = tmp_path / "c.mp4"
    synthetic_clip(p, fps=25, duration_s=1.0, n_vehicles=0, seed=1)
    ts = pd.read_csv(video.timestamps_path(p)).iloc[:-3]
    ts.to_csv(video.timestamps_path(p), index=False)
    with pytest.raises(video.VideoError, match=r"c\.timestamps\.csv.*rows"):
        list(video.iter_frames(p))
    with pytest.raises(video.VideoError, match="timestamps"):
        video.frame_times(p)
    ts.assign(frame=ts.frame * 2).to_csv(video.timestamps_path(p), index=False)
    with pytest.raises(video.VideoError, match="frame"):
        video.frame_times(p)


def test_grab_nearest_frame(dropped_clip):
    p, _ = dropped_clip
    t_true = _true_times(p)
    f = video.grab(p, t_true[40] + 0.004)
    assert f.index == 40 and f.t == pytest.approx(t_true[40])
    ref = next(fr for fr in video.iter_frames(p) if fr.index == 40)
    np.testing.assert_array_equal(f.image, ref.image)
    small = video.grab(p, 1.0, width=160)
    assert small.image.shape == (90, 160, 3)


def test_frames_at_decodes_only_the_wanted_frames(dropped_clip):
    """Frames by index, in index order (seeking back, decoding on, duplicates once), equal to
    the frames of a full decode; an index beyond the clip is an error naming it."""
    p, _ = dropped_clip
    t_true = _true_times(p)
    want = [60, 3, 41, 40, 3, len(t_true) - 1]
    got = list(video.frames_at(p, want))
    assert [f.index for f in got] == sorted(set(want))
    full = {fr.index: fr.image for fr in video.iter_frames(p) if fr.index in set(want)}
    for f in got:
        assert f.t == pytest.approx(t_true[f.index])
        np.testing.assert_array_equal(f.image, full[f.index])
    assert [f.image.shape for f in video.frames_at(p, [5], width=160)] == [(90, 160, 3)]
    assert list(video.frames_at(p, [])) == []
    with pytest.raises(video.VideoError, match="outside"):
        list(video.frames_at(p, [len(t_true)]))


def test_missing_file():
    with pytest.raises(video.VideoError, match=r"nope\.mp4.*not found"):
        list(video.iter_frames("/nonexistent/nope.mp4"))


def test_zero_byte_and_corrupt_and_truncated(tmp_path):
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    with pytest.raises(video.VideoError, match=r"empty\.mp4.*empty"):
        list(video.iter_frames(empty))
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(np.random.default_rng(0).integers(0, 255, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(video.VideoError, match=r"junk\.mp4"):
        list(video.iter_frames(junk))
    good = tmp_path / "good.mp4"
    synthetic_clip(good, fps=25, duration_s=1.0, n_vehicles=1, seed=2, write_timestamps=False)
    data = good.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(video.VideoError, match=r"cut\.mp4"):
        list(video.iter_frames(cut))


def test_zero_length_video(tmp_path):
    import av

    p = tmp_path / "zero.mp4"
    c = av.open(str(p), "w", format="mp4")
    s = c.add_stream("libx264", rate=25)
    s.width, s.height, s.pix_fmt = 64, 64, "yuv420p"
    c.close()
    with pytest.raises(video.VideoError, match=r"zero\.mp4"):
        list(video.iter_frames(p))
    with pytest.raises(video.VideoError, match=r"zero\.mp4"):
        video.frame_times(p)


def test_write_video_pts_roundtrip(tmp_path):
    t = np.array([0.0, 0.04, 0.1, 0.1333, 0.5])
    frames = [np.full((32, 48, 3), 10 * i, np.uint8) for i in range(len(t))]
    p = video.write_video(tmp_path / "w.mp4", frames, t, time_base=Fraction(1, 10000))
    np.testing.assert_allclose(video.frame_times(p), t, atol=1e-9)
    assert video.median_frame_interval(t) == pytest.approx(np.median(np.diff(t)))


def test_real_clip_fractional_rate():
    p = require_shared("videos", "arterial-dusk-topdown.mp4")
    t = np.array([f.t for f in video.iter_frames(p, stop=60)])
    assert len(t) == 60
    # 23.976 fps (24000/1001): not 24
    np.testing.assert_allclose(np.diff(t), 1001 / 24000, atol=1e-6)
    info = video.probe(p)
    assert (info.width, info.height, info.n_frames) == (640, 360, 480)


def test_prefetch_gives_the_same_frames_and_raises_where_decoding_failed(dropped_clip):
    p, _ = dropped_clip
    direct = list(video.iter_frames(p))
    ahead = list(video.prefetch(video.iter_frames(p), depth=3))
    assert [(f.index, f.t) for f in ahead] == [(f.index, f.t) for f in direct]
    assert all(np.array_equal(a.image, b.image) for a, b in zip(ahead, direct))
    assert [f.index for f in video.prefetch(iter(direct), depth=0)] == [f.index for f in direct]

    def failing():
        yield from direct[:5]
        raise video.VideoError("x.mp4: corrupt")

    got = []
    with pytest.raises(video.VideoError, match="x.mp4"):
        for fr in video.prefetch(failing(), depth=2):
            got.append(fr.index)
    assert got == [f.index for f in direct[:5]]


def test_prefetch_closed_early_closes_the_source():
    closed = []

    def source():
        try:
            for i in range(1000):
                yield video.Frame(i, i / 25.0, np.zeros((2, 2, 3), np.uint8))
        finally:
            closed.append(True)

    it = video.prefetch(source(), depth=2)
    assert [next(it).index for _ in range(3)] == [0, 1, 2]
    it.close()
    assert closed == [True]

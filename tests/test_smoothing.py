"""Unit tests of lib.smoothing: every smoother against reference implementations and known signals."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from lib import smoothing as S

FS = 25.0
A_TRUE = -4.0


def quadratic(t):
    return 2.0 + 14.0 * t + 0.5 * A_TRUE * t ** 2, 14.0 + A_TRUE * t


@pytest.fixture
def rng():
    return np.random.default_rng(20261214)


#: Smoother settings of the generic-signal tests: the schema defaults (trajectory.<method>),
#: except that rts runs as a plain Gaussian RTS (jerk 3 m/s^3, 0.15 m measurement noise): the
#: test signal reverses, which the vehicle prior's zero-velocity updates do not allow.
GENERIC = {"rts": {"jerk_ms3": 3.0, "meas_sigma_m": 0.15, "robust_jerk": 0.0, "robust_iter": 0,
                   "zupt_speed_ms": 0.0, "robust_window_s": 0.0}}


def smooth(t, x, method, **kw):
    """:func:`lib.smoothing.smooth` with the :data:`GENERIC` settings under ``kw``."""
    return S.smooth(t, x, method, **{**GENERIC.get(method, {}), **kw})


def rts(t, x, **kw):
    """:func:`lib.smoothing.rts` with the :data:`GENERIC` settings under ``kw``."""
    return S.rts(t, x, **S.check_params("rts", {**GENERIC["rts"], **kw}))


# bounds on a 10 s, 25 Hz track with 0.05 m white noise (stated in the docstring of each test):
# RMS acceleration error, max |acceleration error|, max |speed error| (m/s^2, m/s^2, m/s)
BOUNDS = {"savgol": (0.2, 0.5, 0.3), "spline": (0.2, 0.5, 0.3),
          "butterworth": (0.2, 0.6, 0.35), "rts": (0.2, 0.5, 0.3)}


@pytest.mark.parametrize("method", S.METHODS)
def test_quadratic_recovered(method, rng):
    """x = 2 + 14 t - 2 t^2 (a = -4 m/s^2) + N(0, 0.05 m): with the generic parameters the
    acceleration RMS error is < 0.2 m/s^2 and its max < 0.5-0.6 m/s^2, edges included."""
    t = np.arange(0, 10, 1 / FS)
    x, v = quadratic(t)
    z = x + rng.normal(0, 0.05, t.size)
    xs, vs, a = smooth(t, z, method)
    rms_bound, max_bound, v_bound = BOUNDS[method]
    assert np.sqrt(np.mean((a - A_TRUE) ** 2)) < rms_bound
    assert np.max(np.abs(a - A_TRUE)) < max_bound
    assert np.max(np.abs(vs - v)) < v_bound
    assert np.sqrt(np.mean((xs - x) ** 2)) < 0.05


@pytest.mark.parametrize("method", S.METHODS)
def test_same_length_and_time_base(method, rng):
    t = np.arange(0, 6, 1 / FS)
    x, _ = quadratic(t)
    xy = np.column_stack([x, 0.5 * x]) + rng.normal(0, 0.05, (t.size, 2))
    for arr in (xy[:, 0], xy):
        out = smooth(t, arr, method)
        assert len(out) == 3 and all(o.shape == arr.shape for o in out)
    # batch of tracks with their own time bases (t offsets), same shape back
    T = np.stack([t, t + 3.1, t + 0.37])
    X = np.stack([xy, xy + 1, xy - 2])
    out = smooth(T, X, method)
    assert all(o.shape == X.shape for o in out)
    # the batch gives the same result as one track at a time
    single = smooth(T[1], X[1], method)
    for o, s in zip(out, single):
        np.testing.assert_allclose(o[1], s, rtol=1e-7, atol=1e-7)


@pytest.mark.parametrize("method", S.METHODS)
def test_irregular_sampling(method, rng):
    """Jittered times with 10 % dropped frames: same length back, speed within 0.3 m/s and
    RMS acceleration error < 0.25 m/s^2 (the uniform resampling / exact discretisation)."""
    t = np.arange(0, 10, 1 / FS)
    t = t + rng.uniform(-0.008, 0.008, t.size)
    t = np.sort(t[rng.random(t.size) > 0.1])
    x, v = quadratic(t)
    z = x + rng.normal(0, 0.05, t.size)
    xs, vs, a = smooth(t, z, method)
    assert xs.shape == t.shape
    assert np.max(np.abs(vs - v)) < 0.3
    assert np.sqrt(np.mean((a - A_TRUE) ** 2)) < 0.25


@pytest.mark.parametrize("method", S.METHODS)
def test_gap_is_not_bridged(method, rng):
    """A 2 s gap splits the track; each side equals the side smoothed alone."""
    t1 = np.arange(0, 5, 1 / FS)
    t2 = np.arange(7, 12, 1 / FS)          # 2 s gap
    t = np.concatenate([t1, t2])
    x = np.concatenate([quadratic(t1)[0], 100.0 + 3.0 * (t2 - 7)])   # unrelated second side
    z = x + rng.normal(0, 0.05, t.size)
    xs, vs, a, seg = S.smooth_track(t, z, method, GENERIC.get(method), alpha=5)
    assert set(seg[: t1.size]) == {0} and set(seg[t1.size:]) == {1}
    left = smooth(t1, z[: t1.size], method)
    right = smooth(t2, z[t1.size:], method)
    for k in range(3):
        np.testing.assert_allclose((xs, vs, a)[k][: t1.size], left[k], rtol=0, atol=1e-9)
        np.testing.assert_allclose((xs, vs, a)[k][t1.size:], right[k], rtol=0, atol=1e-9)
    assert abs(np.mean(vs[t1.size:]) - 3.0) < 0.1


def test_split_segments():
    t = np.r_[np.arange(0, 1, 0.04), np.arange(1.5, 2, 0.04)]
    seg = S.split_segments(t, alpha=5)
    assert seg[0] == 0 and seg[-1] == 1 and len(np.unique(seg)) == 2
    assert len(np.unique(S.split_segments(t, alpha=20))) == 1


def test_rts_robust_recovers_braking_step(rng):
    """Constant speed then a 4 m/s^2 stop: the heavy-tailed jerk prior keeps the step sharp
    (acceleration within 0.3 m/s^2 from 0.5 s after the step; 50 % crossing within 0.1 s)."""
    t = np.arange(0, 8, 1 / FS)
    tb, v0, d = 3.0, 13.9, 4.0
    tau = np.clip(t - tb, 0, v0 / d)
    x = v0 * np.minimum(t, tb) + v0 * tau - 0.5 * d * tau ** 2
    a_true = np.where((t >= tb) & (t < tb + v0 / d), -d, 0.0)
    z = x + rng.normal(0, 0.03, t.size)
    robust = dict(jerk_ms3=0.1, robust_jerk=1.0, robust_iter=25, zupt_speed_ms=0.3)
    _, _, a = rts(t, z, meas_sigma_m=0.03, **robust)
    m = (t > tb + 0.5) & (t < tb + v0 / d - 0.5)
    assert np.max(np.abs(a[m] - a_true[m])) < 0.3
    k = np.flatnonzero(a < -d / 2)[0]
    assert abs(t[k] - tb) < 0.1
    # the plain Gaussian RTS (robust_jerk = 0) rounds the step off much more
    _, _, a0 = rts(t, z, meas_sigma_m=0.03, **{**robust, "robust_jerk": 0.0})
    assert np.sqrt(np.mean((a0 - a_true) ** 2)) > np.sqrt(np.mean((a - a_true) ** 2))


def test_rts_coarse_to_fine_jerk_test_frees_a_hidden_step():
    """Stop and go (3 m/s^2 to a stop, 2 s wait, 2 m/s^2 back to 12.5 m/s) receding from the
    camera: position noise growing from 0.05 to 0.6 m. The single-step reweighting stays on
    the ramp that the Gaussian first pass made of the end of the acceleration and keeps
    accelerating to the end; the coarse-to-fine test (robust_window_s) finds the step."""
    from lib.simulate.kinematics import stop_go

    t = np.arange(0, 17, 1 / FS)
    s, v, a, _ = stop_go(0.0, 0.0, 12.5, 2.0, 3.0, 2.0, 2.0).evaluate(t)
    sig = np.linspace(0.05, 0.6, t.size)
    end = t > 13
    err = {0.0: [], 0.5: []}
    for seed in range(5):
        z = s + np.random.default_rng(seed).normal(0, 1, t.size) * sig
        for w in err:
            _, vv, _ = rts(t, z, jerk_ms3=0.1, meas_sigma_m=sig, robust_jerk=1.0,
                           robust_iter=25, zupt_speed_ms=0.3, robust_window_s=w)
            err[w].append(np.sqrt(np.mean((vv[end] - v[end]) ** 2)))
    assert np.mean(err[0.5]) < 0.7 * np.mean(err[0.0])
    with pytest.raises(S.SmoothingError, match="robust_window_s"):
        rts(t, s, robust_jerk=1.0, robust_iter=2, robust_window_s=-1.0)


def test_jerk_residual_windows():
    """Single-step ratio without a window; a ramp of acceleration (change within the noise per
    sample) stands out at the wider scales."""
    T = np.arange(50)[None, :] * 0.04
    a = np.clip((np.arange(50) - 15) / 20.0, 0, 1)[None, :] * 2.0        # 2 m/s^2 over 0.8 s
    q = 0.1 ** 2
    dts = np.diff(T, axis=1)
    r1 = S._jerk_residual(T, dts, a, q)
    np.testing.assert_allclose(r1, np.abs(np.diff(a)) / np.sqrt(q * 0.04))
    rw = S._jerk_residual(T, dts, a, q, max_h=12)                        # 0.5 s at 25 Hz
    assert rw.shape == r1.shape and np.all(rw >= r1 - 1e-12)
    assert rw.max() > 2 * r1.max()


def test_rts_per_sample_noise(rng):
    t = np.arange(0, 6, 1 / FS)
    x, _ = quadratic(t)
    sig = np.linspace(0.02, 0.3, t.size)
    z = x + rng.normal(0, 1, t.size) * sig
    xs, v, a = rts(t, z, meas_sigma_m=sig)
    assert xs.shape == t.shape and np.sqrt(np.mean((a - A_TRUE) ** 2)) < 0.3
    with pytest.raises(S.SmoothingError, match="meas_sigma_m"):
        rts(t, z, meas_sigma_m=sig[:10])


# ---- bad input ------------------------------------------------------------------------------

@pytest.mark.parametrize("method", S.METHODS)
@pytest.mark.parametrize("n", [1, 2])
def test_too_few_samples(method, n):
    with pytest.raises(S.SmoothingError, match=r"track 42: .*sample"):
        S.smooth(np.arange(n) * 0.04, np.zeros(n), method, track=42)


@pytest.mark.parametrize("method", S.METHODS)
def test_bad_timestamps(method):
    t = np.arange(0, 2, 0.04)
    x = np.arange(t.size, dtype=float)
    td = t.copy()
    td[10] = td[9]
    with pytest.raises(S.SmoothingError, match="track 7: duplicated timestamps at index 10"):
        S.smooth(td, x, method, track=7)
    tb = t.copy()
    tb[10], tb[11] = tb[11], tb[10]
    with pytest.raises(S.SmoothingError, match="track 7: non-monotonic"):
        S.smooth(tb, x, method, track=7)


@pytest.mark.parametrize("method", S.METHODS)
def test_nan_positions(method):
    t = np.arange(0, 2, 0.04)
    x = np.arange(t.size, dtype=float)
    x[5] = np.nan
    with pytest.raises(S.SmoothingError, match=r"track 3: 1 non-finite .* index 5"):
        S.smooth(t, x, method, track=3)


def test_cutoff_above_nyquist():
    t = np.arange(0, 4, 0.04)   # Nyquist 12.5 Hz
    with pytest.raises(S.SmoothingError, match=r"cutoff_hz=13.0 Hz is at or above the Nyquist frequency 12.5 Hz"):
        S.butterworth(t, t.copy(), **S.check_params("butterworth", {"cutoff_hz": 13.0}), track=1)


def test_savgol_window_longer_than_segment():
    t = np.arange(0, 1, 0.04)   # 0.96 s
    with pytest.raises(S.SmoothingError, match=r"window_s=2.0 s is longer than the segment"):
        S.savgol(t, t.copy(), **S.check_params("savgol", {"window_s": 2.0}), track=5)


def test_short_segment_skipped_with_warning():
    """smooth_track's documented skip: a segment too short for the smoother -> NaN + warning
    naming the track and segment; the other segment is smoothed."""
    t = np.r_[np.arange(0, 3, 0.04), np.arange(6, 6.5, 0.04)]   # second segment 0.48 s
    x = 10.0 * t
    with pytest.warns(S.SegmentSkipped, match=r"track 9 segment 1 skipped: .*window_s=1.5"):
        xs, v, a, seg = S.smooth_track(t, x, "savgol", {"window_s": 1.5}, track=9)
    assert np.isnan(xs[seg == 1]).all() and np.isfinite(xs[seg == 0]).all()
    with pytest.warns(S.SegmentSkipped, match=r"track 9 segment 1 skipped: 2 sample"):
        S.smooth_track(np.r_[t[:75], 9.0, 9.04], np.r_[x[:75], 1.0, 2.0], "rts", track=9)


def test_unknown_method_and_param():
    t = np.arange(0, 2, 0.04)
    with pytest.raises(S.SmoothingError, match="unknown smoother 'kalman'"):
        S.smooth(t, t, "kalman")
    with pytest.raises(S.SmoothingError, match=r"trajectory.butterworth.cutof: unknown parameter"):
        S.smooth(t, t, "butterworth", cutof=1.0)

"""The braking-phase model (lib.phase) against the simulator's exact motion profiles."""
from __future__ import annotations

import numpy as np
import pytest

from lib import phase
from lib.simulate import kinematics as K


def _motion(v0, D, J=None, ease_s=0.0, ease_ratio=1.0, t_on=3.0):
    m = K.brake(0.0, 0.0, v0, t_on, D, J, ease_s, ease_ratio)
    t_st = m.t0[m.phase.index("stopped")]
    return m, t_on, t_st


@pytest.mark.parametrize("law", [dict(), dict(J=5.0), dict(ease_s=1.0, ease_ratio=0.4),
                                 dict(J=4.0, ease_s=0.8, ease_ratio=0.5)])
def test_model_reproduces_the_simulator_exactly(law):
    """Same law, same parameters -> the model's s, v, a equal the simulator's (eqs. 1-9)."""
    v0, D = 13.0, 3.1
    m, t_on, t_st = _motion(v0, D, **law)
    tau_r = D / law["J"] if law.get("J") else 0.0
    theta = [v0 * tau_r / 2, v0, t_on + tau_r / 2, tau_r, D, law.get("ease_s", 0.0),
             law.get("ease_ratio", 1.0)]
    t = np.linspace(0.0, t_st + 2, 2001)
    s_true, v_true, a_true, _ = m.evaluate(t)
    s, v, a = phase.evaluate(t, np.array(theta) + np.array([t_on * v0, 0, 0, 0, 0, 0, 0]))
    np.testing.assert_allclose(s, s_true, atol=1e-9)
    np.testing.assert_allclose(v, v_true, atol=1e-9)
    np.testing.assert_allclose(a[np.abs(t - t_on) > 1e-6], a_true[np.abs(t - t_on) > 1e-6],
                               atol=1e-9)
    q = phase.PhaseFit(np.array(theta), "x", np.zeros((7, 7)), 1.0, 0.0, 0).quantities()
    assert q["t_onset_s"] == pytest.approx(t_on)
    assert q["t_stop_s"] == pytest.approx(t_st)
    assert q["mean_decel_ms2"] == pytest.approx(v0 / (t_st - t_on))
    assert q["braking_distance_m"] == pytest.approx(K.braking_distance(v0, D, law.get("J"),
                                                                       law.get("ease_s", 0.0),
                                                                       law.get("ease_ratio", 1.0)))


def test_fit_recovers_onset_and_standstill_without_noise():
    for law in (dict(), dict(J=5.0), dict(ease_s=1.2, ease_ratio=0.4)):
        m, t_on, t_st = _motion(12.5, 2.9, **law)
        t = np.arange(t_on - 2.0, t_st + 1.5, 1 / 29.97)
        s = m.evaluate(t)[0]
        f = phase.fit_phase(t, s, 0.01, init={"v0": 12.0, "t_on": t_on + 0.2, "D": 3.2})
        q = f.quantities()
        assert q["t_onset_s"] == pytest.approx(t_on, abs=0.02), (law, f.variant)
        assert q["t_stop_s"] == pytest.approx(t_st, abs=0.02), (law, f.variant)
        assert q["mean_decel_ms2"] == pytest.approx(12.5 / (t_st - t_on), rel=0.01)


def _stops(rng, n, law, sigma):
    """``n`` simulated stops (29.97 fps, 3 % dropped frames, position noise ``sigma`` m):
    list of (t, s, truth onset, truth standstill, truth mean deceleration)."""
    out = []
    for _ in range(n):
        kw = law(rng)
        v0, D = rng.uniform(10, 15), rng.uniform(2.4, 3.6)
        m, t_on, t_st = _motion(v0, D, **kw)
        t = np.arange(t_on - 2.0, t_st + 1.5, 1 / 29.97)
        t = t[rng.random(len(t)) > 0.03]
        s = m.evaluate(t)[0] + rng.normal(0, sigma, len(t))
        out.append((t, s, t_on, t_st, v0 / (t_st - t_on), v0, D))
    return out


@pytest.mark.parametrize("law", ["step", "build_up"])
def test_pooled_phase_limits_have_no_lean(law):
    """16 stops of one law with 0.05 m noise, pooled (profile -> population -> posterior):
    the signed mean error of the mean deceleration is within 0.05 m/s^2 and the median onset
    and standstill errors within 0.08 s, for steps and for build-ups at 3-8 m/s^3 alike
    (threshold crossings of a smoothed series lean by +0.1 s at the onset and -0.2 s at the
    stop; selection by information criterion leans early on steps and late on build-ups)."""
    rng = np.random.default_rng(11 if law == "step" else 12)
    laws = {"step": lambda r: {}, "build_up": lambda r: {"J": r.uniform(3, 8)}}
    data = _stops(rng, 16, laws[law], 0.05)
    profs = [phase.profile(t, s, 0.05, init={"v0": v0 + 0.3, "t_on": t_on + 0.15, "D": D})
             for t, s, t_on, t_st, dm, v0, D in data]
    w = phase.population(profs)
    err, don, dst = [], [], []
    for p, (t, s, t_on, t_st, dm, v0, D) in zip(profs, data):
        q, sd, _ = phase.posterior(p, w)
        err.append(q["mean_decel_ms2"] - dm)
        don.append(q["t_onset_s"] - t_on)
        dst.append(q["t_stop_s"] - t_st)
    assert abs(np.mean(err)) < 0.05, err
    assert abs(np.median(don)) < 0.08 and abs(np.median(dst)) < 0.08, (don, dst)
    assert np.sqrt(np.mean(np.square(err))) < 0.1


def test_posterior_sd_is_the_total_variance_over_the_grid():
    """Eq. 12: the posterior variance adds each grid point's own variance (onset, level and
    speed fitted at a fixed build-up) to the spread between grid points; a posterior on one
    grid point keeps that point's sd instead of stating the stop exact."""
    q = [{"mean_decel_ms2": 3.0, "t_onset_s": 10.0}, {"mean_decel_ms2": 3.2, "t_onset_s": 9.8}]
    sd = [{"mean_decel_ms2": 0.05, "t_onset_s": 0.02}, {"mean_decel_ms2": 0.10, "t_onset_s": 0.04}]
    prof = phase.Profile([(0.0, 0.0), (0.5, 0.0)], np.array([0.0, np.log(3.0)]),
                         np.zeros((2, 7)), q, 100, 0.05, 1.0, sd=sd)
    m, s, p = phase.posterior(prof)                       # p = (3/4, 1/4)
    np.testing.assert_allclose(p, [0.75, 0.25])
    assert m["mean_decel_ms2"] == pytest.approx(3.05)
    var = 0.75 * 0.05 ** 2 + 0.25 * 0.10 ** 2 + 0.75 * 0.05 ** 2 + 0.25 * 0.15 ** 2
    assert s["mean_decel_ms2"] == pytest.approx(np.sqrt(var))
    one = phase.Profile(prof.grid, np.array([0.0, 800.0]), prof.theta, q, 100, 0.05, 1.0, sd=sd)
    assert phase.posterior(one)[1]["t_onset_s"] == pytest.approx(0.02)


def test_robust_parts_add_the_larger_risk_about_the_reported_value():
    """Eq. 18: the pooled posterior's parts are kept, and ``build_up`` is what the stop's own
    (uniform-prior) posterior's mean squared error about the reported value adds to them;
    0 where the stop's own data pin the grid point down."""
    q = [{"mean_decel_ms2": 3.0, "t_onset_s": 10.0}, {"mean_decel_ms2": 3.4, "t_onset_s": 9.6}]
    sd = [{"mean_decel_ms2": 0.05, "t_onset_s": 0.02}] * 2
    parts = [{"calib": {"mean_decel_ms2": 0.03, "t_onset_s": 0.01},
              "track": {"mean_decel_ms2": 0.04, "t_onset_s": 0.017},
              "time": {"mean_decel_ms2": 0.0, "t_onset_s": 0.0}}] * 2
    flat = phase.Profile([(0.0, 0.0), (0.8, 0.0)], np.zeros(2), np.zeros((2, 7)), q, 100,
                         0.05, 1.0, sd=sd, parts=parts)      # the data cannot tell the two
    p_pooled = np.array([0.98, 0.02])                          # the pooled prior decides
    centre = {k: sum(pi * x[k] for pi, x in zip(p_pooled, q)) for k in q[0]}
    rob = phase.robust_parts(flat, p_pooled, centre)
    pooled = phase.posterior_parts(flat, p_pooled)
    for k in q[0]:
        for part in phase.PARTS:
            assert rob[part][k] == pytest.approx(pooled[part][k])
        own = sum(parts[0][x][k] ** 2 for x in phase.PARTS) + \
            0.5 * (q[0][k] - centre[k]) ** 2 + 0.5 * (q[1][k] - centre[k]) ** 2
        tot = sum(rob[x][k] ** 2 for x in (*phase.PARTS, "build_up"))
        assert tot == pytest.approx(own)
        assert rob["build_up"][k] > 2 * pooled["track"][k]
    sharp = phase.Profile(flat.grid, np.array([0.0, 50.0]), flat.theta, q, 100, 0.05, 1.0,
                          sd=sd, parts=parts)                # the stop itself shows point 0
    rob = phase.robust_parts(sharp, p_pooled, centre)
    assert all(rob["build_up"][k] == pytest.approx(0.0, abs=1e-9) for k in q[0])


def test_contamination_class_risk_is_the_brute_force_supremum():
    """Eq. 18b against a brute-force reference: the posterior mean squared error about the
    reported value under priors (1 - eps) w + eps g, for the point masses and for 4000 random
    g on the grid, never exceeds the formula's value, and a point mass attains it; a stop
    the pooled prior predicts as well as any grid point keeps (about) its pooled variance."""
    rng = np.random.default_rng(3)
    K = 5
    q = [{"mean_decel_ms2": 3.0 + 0.1 * j} for j in range(K)]
    parts = [{"calib": {"mean_decel_ms2": 0.02}, "track": {"mean_decel_ms2": 0.03 + 0.01 * j},
              "time": {"mean_decel_ms2": 0.0}} for j in range(K)]
    sd = [{"mean_decel_ms2": float(np.hypot(0.02, 0.03 + 0.01 * j))} for j in range(K)]
    nll = np.array([0.0, 0.4, 1.5, 0.2, 3.0])
    prof = phase.Profile([(0.1 * j, 0.0) for j in range(K)], nll, np.zeros((K, 7)), q, 100,
                         0.05, 1.0, sd=sd, parts=parts)
    w = np.array([0.6, 0.25, 0.1, 0.04, 0.01])
    _, _, p = phase.posterior(prof, w)
    c = {"mean_decel_ms2": float(sum(pi * x["mean_decel_ms2"] for pi, x in zip(p, q)))}
    L = np.exp(-(nll - nll.min()))
    Vk = np.array([sd[j]["mean_decel_ms2"] ** 2 + (q[j]["mean_decel_ms2"] - c["mean_decel_ms2"]) ** 2
                   for j in range(K)])

    def risk(prior):
        post = prior * L / np.dot(prior, L)
        return float(np.dot(post, Vk))

    Vp = risk(w)
    for eps in (0.05, 0.1, 0.5):
        rob = phase.robust_parts(prof, p, c, w, eps)
        tot = sum(rob[x]["mean_decel_ms2"] ** 2 for x in (*phase.PARTS, "build_up"))
        brute = [risk((1 - eps) * w + eps * g) for g in np.eye(K)] + \
                [risk((1 - eps) * w + eps * g) for g in rng.dirichlet(np.ones(K) * 0.3, 4000)]
        assert tot == pytest.approx(max(brute), rel=1e-9)
        assert tot >= Vp - 1e-12
        assert rob["track"]["mean_decel_ms2"] == pytest.approx(
            phase.posterior_parts(prof, p, c)["track"]["mean_decel_ms2"])
    # the pooled distribution predicts the stop as well as its best grid point: little added
    sharp = phase.Profile(prof.grid, np.array([0.0, 60, 60, 60, 60.0]), prof.theta, q, 100,
                          0.05, 1.0, sd=sd, parts=parts)
    w1 = np.array([0.97, 0.01, 0.01, 0.005, 0.005])
    q1, _, p1 = phase.posterior(sharp, w1)
    rob = phase.robust_parts(sharp, p1, q1, w1, 0.1)
    assert rob["build_up"]["mean_decel_ms2"] < 0.2 * rob["track"]["mean_decel_ms2"]
    with pytest.raises(ValueError, match="contamination must be in"):
        phase.robust_parts(prof, p, c, w, 0.0)


def test_robust_intervals_hold_where_the_pooled_prior_decides_the_onset():
    """12 stops with a real build-up (3-6 m/s^3) in 0.3 m noise, too noisy to show it: the
    pooled distribution leans on the step prior and puts the onsets late; the pooled
    posterior's 95 % intervals of the mean deceleration miss the truth, the robust ones
    (eq. 18, the reported values unchanged) hold it for every stop."""
    rng = np.random.default_rng(14)
    data = _stops(rng, 12, lambda r: {"J": r.uniform(3, 6)}, 0.3)
    profs = [phase.profile(t, s, 0.3, init={"v0": v0 + 0.3, "t_on": t_on + 0.15, "D": D})
             for t, s, t_on, t_st, dm, v0, D in data]
    w = phase.population(profs)
    z = {"pooled": [], "robust": []}
    late = []
    for p, (t, s, t_on, t_st, dm, v0, D) in zip(profs, data):
        q, _, pk = phase.posterior(p, w)
        late.append(q["t_onset_s"] - t_on)
        for name, parts in (("pooled", phase.posterior_parts(p, pk)),
                            ("robust", phase.robust_parts(p, pk, q))):
            sd = np.sqrt(sum(v["mean_decel_ms2"] ** 2 for v in parts.values()))
            z[name].append(abs(q["mean_decel_ms2"] - dm) / sd)
    assert np.median(late) > 0.2, late                     # the step prior's late lean
    assert np.sum(np.array(z["pooled"]) > 1.96) >= 2, z["pooled"]
    assert np.all(np.array(z["robust"]) < 1.96), z["robust"]


def test_profile_states_each_grid_points_own_sd():
    rng = np.random.default_rng(5)
    (t, s, t_on, t_st, dm, v0, D), = _stops(rng, 1, lambda r: {}, 0.05)
    prof = phase.profile(t, s, 0.05, init={"v0": v0 + 0.3, "t_on": t_on + 0.15, "D": D})
    assert len(prof.sd) == len(prof.grid)
    k = int(np.argmin(prof.nll))
    step = phase.fit_phase(t, s, 0.05, init={"v0": v0 + 0.3, "t_on": t_on + 0.15, "D": D},
                           variants=("step",))
    # at the step grid point the profile's sd is that of the step fit (same model), inflated
    # by 1 / sqrt(temper) for the residuals' autocorrelation
    assert prof.grid[0] == (0.0, 0.0)
    assert prof.sd[0]["mean_decel_ms2"] == pytest.approx(
        step.sd["mean_decel_ms2"] / np.sqrt(prof.temper), rel=0.05)
    assert 0 < prof.sd[k]["t_onset_s"] < 0.05


def test_single_fit_sd_is_honest_on_steps():
    """One stop at a time (fit_phase, step variant): the stated sd of the mean deceleration
    matches the scatter of the errors over 30 draws (normalised errors' sd 0.6-1.6)."""
    rng = np.random.default_rng(13)
    z = []
    for t, s, t_on, t_st, dm, v0, D in _stops(rng, 30, lambda r: {}, 0.15):
        f = phase.fit_phase(t, s, 0.15, init={"v0": v0 + 0.3, "t_on": t_on + 0.15, "D": D},
                            variants=("step",))
        z.append((f.quantities()["mean_decel_ms2"] - dm) / f.sd["mean_decel_ms2"])
    assert 0.6 < np.std(z) < 1.6


def test_fit_reports_too_few_samples():
    f = phase.fit_phase(np.arange(5.0), np.arange(5.0))
    assert not f.ok and "need 8" in f.message


def test_calibration_covariance_against_a_direct_computation():
    """eq. 10's C_cal: Monte-Carlo homographies that shift the road plane by d_k along x
    give along-track deviations d_k cos h_i, so C_cal = var(d) cos h_i cos h_j."""
    rng = np.random.default_rng(3)
    H = np.array([[0.05, 0.001, -10.0], [0.0004, 0.08, -20.0], [1e-5, 2e-4, 1.0]])
    d = rng.normal(0.0, 0.3, 40)
    Hs = np.array([np.array([[1, 0, dk], [0, 1, 0], [0, 0, 1.0]]) @ H for dk in d])
    xy = np.column_stack([np.linspace(0, 30, 9), np.linspace(-2, 2, 9)])
    h = np.linspace(0.0, 1.2, 9)
    C = phase.calibration_covariance(xy, h, H, Hs)
    np.testing.assert_allclose(C, np.var(d, ddof=1) * np.outer(np.cos(h), np.cos(h)),
                               rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(phase.calibration_covariance(xy, h, H, np.repeat(H[None], 5, 0)),
                               0.0, atol=1e-18)


def test_whitener_makes_correlated_errors_white():
    """L^-1 r of draws from N(0, k^2 diag(sigma^2) + C) has unit covariance (eq. 10)."""
    rng = np.random.default_rng(5)
    t = np.linspace(0, 4, 60)
    sig = np.linspace(0.5, 0.05, 60)
    C = 0.04 * np.exp(-np.abs(t[:, None] - t[None, :]) / 1.0)
    w = phase.Whitener(sig, C, k=2.0)
    full = np.diag((2.0 * sig) ** 2) + C
    r = rng.multivariate_normal(np.zeros(60), full, size=4000)
    z = np.array([w(x) for x in r])
    np.testing.assert_allclose(np.cov(z.T), np.eye(60), atol=0.12)
    np.testing.assert_allclose(phase.Whitener(sig)(r[0]), r[0] / sig)


def test_drift_aware_fit_resists_spurious_build_ups():
    """Constant-deceleration stops whose positions carry a slowly drifting error (eq. 11,
    drawn from that process) besides white noise: a fit with independent errors finds long
    build-ups and early onsets; the drift-aware fit (sys_share 1) keeps the onset."""
    rng = np.random.default_rng(11)
    err_plain, err_gls = [], []
    for _ in range(8):
        v0, D = rng.uniform(10, 15), rng.uniform(2.4, 3.6)
        m, t_on, t_st = _motion(v0, D)
        t = np.arange(t_on - 2.0, t_st + 1.5, 1 / 25.0)
        sig = 0.03 + 0.3 * np.clip((t_st - t) / (t_st - t_on + 2), 0, 1)
        drift = sig * rng.multivariate_normal(
            np.zeros(len(t)), np.exp(-np.abs(t[:, None] - t[None, :]) / 1.0))
        s = m.evaluate(t)[0] + drift + rng.normal(0, 1, len(t)) * sig
        init = {"v0": v0, "t_on": t_on + 0.2, "D": 3.0}
        f0 = phase.fit_phase(t, s, sig, init)
        f1 = phase.fit_phase(t, s, sig, init, sys_share=1.0, sys_time_s=1.0)
        err_plain.append(f0.t_onset - t_on)
        err_gls.append(f1.t_onset - t_on)
    err_plain, err_gls = np.abs(err_plain), np.abs(err_gls)
    assert np.max(err_plain) > 0.3, err_plain         # the drift does fake build-ups
    assert np.max(err_gls) < 0.15, err_gls


def test_error_budget_track_part_is_the_fits_covariance_without_other_errors():
    """No calibration and no timing error: the track part of eq. 14 is the fit's own sd and
    the other parts are zero."""
    rng = np.random.default_rng(21)
    t, s, t_on, t_st, dm, v0, D = _stops(rng, 1, lambda r: {}, 0.05)[0]
    f = phase.fit_phase(t, s, 0.05, init={"v0": v0 + 0.3, "t_on": t_on + 0.15, "D": D},
                        variants=("step",))
    for k in ("v0_ms", "mean_decel_ms2", "duration_s", "braking_distance_m"):
        assert f.sd_parts["track"][k] == pytest.approx(f.sd[k], rel=1e-6)
        assert f.sd_parts["calib"][k] == 0.0
        assert f.sd_parts["time"][k] == 0.0


def test_time_part_matches_the_scatter_of_jittered_timestamps():
    """Timestamps off by N(0, 8 ms) while the positions are nearly exact: the stated time
    part (eq. 14) matches the scatter of v0 and the mean deceleration over 60 draws."""
    rng = np.random.default_rng(5)
    m, t_on, t_st = _motion(13.0, 3.0)
    t = np.arange(t_on - 2.0, t_st + 1.5, 1 / 25)
    sig_t = 0.008
    est, stated = [], []
    for _ in range(60):
        s = m.evaluate(t + rng.normal(0, sig_t, len(t)))[0] + rng.normal(0, 0.002, len(t))
        f = phase.fit_phase(t, s, 0.002, init={"v0": 13.3, "t_on": t_on + 0.15, "D": 3.0},
                            variants=("step",), time_sigma=sig_t)
        q = f.quantities()
        est.append((q["v0_ms"], q["mean_decel_ms2"]))
        stated.append((f.sd_parts["time"]["v0_ms"], f.sd_parts["time"]["mean_decel_ms2"]))
    scatter = np.std(np.array(est), axis=0, ddof=1)
    pred = np.sqrt(np.mean(np.array(stated) ** 2, axis=0))
    np.testing.assert_array_less(0.7 * pred, scatter)
    np.testing.assert_array_less(scatter, 1.4 * pred)


def test_calibration_part_is_the_shared_errors_effect():
    """A shared smooth position error (a scale error of the calibration, sd 1 %): its part
    of the budget matches the scatter of v0 that the scale error causes."""
    rng = np.random.default_rng(8)
    m, t_on, t_st = _motion(12.0, 3.0)
    t = np.arange(t_on - 2.0, t_st + 1.5, 1 / 25)
    s_true = m.evaluate(t)[0]
    x = s_true - s_true.mean()
    cov = 0.01 ** 2 * np.outer(x, x)               # s_obs = s_true (1 + e), e ~ N(0, 0.01)
    est, stated = [], []
    for _ in range(40):
        s = s_true + x * rng.normal(0, 0.01) + rng.normal(0, 0.01, len(t))
        f = phase.fit_phase(t, s, 0.01, init={"v0": 12.3, "t_on": t_on + 0.15, "D": 3.0},
                            variants=("step",), cov=cov)
        est.append(f.quantities()["v0_ms"])
        stated.append(np.hypot(f.sd_parts["calib"]["v0_ms"], f.sd_parts["track"]["v0_ms"]))
        assert f.sd_parts["calib"]["v0_ms"] > f.sd_parts["track"]["v0_ms"]
    scatter, pred = np.std(est, ddof=1), np.sqrt(np.mean(np.square(stated)))
    assert 0.6 * pred < scatter < 1.5 * pred


def test_posterior_parts_add_up_to_the_posterior_sd():
    rng = np.random.default_rng(3)
    t, s, t_on, t_st, dm, v0, D = _stops(rng, 1, lambda r: {"J": 5.0}, 0.05)[0]
    prof = phase.profile(t, s, 0.05, init={"v0": v0 + 0.3, "t_on": t_on + 0.15, "D": D},
                         time_sigma=0.001)
    q, sd, p = phase.posterior(prof)
    parts = phase.posterior_parts(prof, p)
    for k in ("v0_ms", "mean_decel_ms2", "t_onset_s"):
        tot = np.sqrt(sum(parts[x][k] ** 2 for x in phase.PARTS))
        assert tot == pytest.approx(sd[k], rel=0.05)
        assert parts["time"][k] > 0


def test_white_scale_with_negligible_timing_is_the_closed_form():
    rng = np.random.default_rng(1)
    m, t_on, t_st = _motion(12.0, 3.0)
    t = np.arange(t_on - 2.0, t_st + 1.5, 1 / 25)
    sig = np.linspace(0.02, 0.2, len(t))
    s = m.evaluate(t)[0] + rng.normal(0, 1, len(t)) * sig * 1.7
    th = phase.fit_phase(t, s, sig, {"v0": 12.2, "t_on": t_on, "D": 3.0}).theta
    k0 = phase.white_scale(t, s, sig, th)
    assert k0 == pytest.approx(1.7, rel=0.25)
    assert phase.white_scale(t, s, sig, th, np.full(len(t), 1e-12)) == pytest.approx(k0, rel=1e-6)

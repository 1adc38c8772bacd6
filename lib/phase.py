"""The braking phase as a physical model fitted to the raw positions.

Why a model: a smoother turns the corners of a stop into curves. At the onset a step (or a
ramp) of deceleration becomes an S-shaped rise whose crossing of any threshold depends on the
smoother's bandwidth and on the noise; at the standstill the kink ``v -> 0`` is rounded, so a
stop defined as ``v < v_stop`` comes ``v_stop / D`` s before the vehicle stands (0.17 s at
3 m/s^2 and 0.5 m/s) and later or earlier again by how the smoother spreads the kink. Both
move ``duration`` and so ``mean_decel = v0 / duration`` in one direction. A parametric stop
fitted to the *unsmoothed* positions has none of this: its onset and standstill are
parameters, estimated without a threshold.

The model (times t in s, along-track distance s in m, deceleration ``d = -a >= 0``)
----------------------------------------------------------------------------------
Three phases of a service stop (build-up, fully developed, release; e.g. Burckhardt,
*Reifentechnik*, and UN ECE R13-H's MFDD phases)::

    d(t) = 0                                             t <  t_on           (1) cruise, v = v0
         = D (t - t_on) / tau_r                          t_on <= t < t_1     (2) build-up
         = D                                             t_1 <= t < t_2      (3) plateau
         = D - (1 - r) D (t - t_2) / tau_e               t_2 <= t < t_st     (4) release
    v(t) = 0, s(t) = s(t_st)                             t >= t_st           (5) standstill

with ``t_1 = t_on + tau_r``, ``t_2 = t_st - tau_e`` and the standstill where the speed reaches
zero, ``v0 = D tau_r / 2 + D t_p + (1 + r) D tau_e / 2`` (6), i.e. the plateau lasts
``t_p = (v0 - D tau_r / 2 - (1 + r) D tau_e / 2) / D`` (7). Each piece has constant jerk, so
``v`` and ``s`` are exact polynomials (``s = s_k + v_k tau + a_k tau^2 / 2 + j_k tau^3 / 6``).
Parameters ``theta = (s_eq, v0, t_eq, tau_r, D, tau_e, r)``: the onset enters through the
*equivalent step onset* ``t_eq = t_on + tau_r / 2`` (8), where the plateau's speed line meets
``v0``, and ``s_eq = s(t_on) + v0 tau_r / 2`` (9), the cruise line at ``t_eq``. The data pin
``t_eq`` down well whatever the build-up; ``tau_r`` (and so ``t_on = t_eq - tau_r / 2``) only
through the shape of the corner, a few centimetres of position: the two are nearly
uncorrelated in this form, which keeps the fit well conditioned. When the speed is too low for
the whole release it is shortened (``t_p = 0``), as the simulator does.

Fit: weighted least squares of the along-track positions ``s_i`` with per-sample standard
deviations ``sigma_i`` (scaled by one factor estimated from the residuals) or, when the
positions' shared errors are given, generalised least squares with their covariance
(:class:`Whitener`, eq. 10: the calibration's error, the same smooth function of the road
position for every sample; :func:`error_whitener`, eq. 11: a box error that drifts slowly as
the vehicle's image grows). Why: the build-up changes the positions by only ``D tau_r^2 / 24``
(3 cm for 0.5 s at 3 m/s^2), less than these errors, which a fit with independent errors
would read as a build-up of a second. A soft-L1 loss
(outlying boxes), ``scipy.optimize.least_squares`` (trust-region reflective, bounds
``tau_r, tau_e in [0, 3] s``, ``r in [0, 1]``). Four nested variants are fitted (step onset or
build-up, with or without release) and the one with the lowest information criterion
``IC = sum rho(r_i / scale) + penalty k`` is kept (``k`` free parameters; ``penalty = 2`` is
Akaike's): a build-up or a release is only described when the data show it, so a clean step
is not blurred into a ramp by noise.

Derived quantities: ``t_onset = t_on``, ``t_stop = t_st``, ``duration = t_st - t_on``,
``mean_decel = v0 / duration`` (= time average of ``d`` over the phase), braking distance
``s(t_st) - s0``, MFDD from the model's ``s`` at ``0.8 v0`` and ``0.1 v0``, and standard
deviations of each from the fit's covariance ``(J^T J)^-1 s^2`` by the delta method.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

__all__ = ["PARAMS", "VARIANTS", "PARTS", "pieces", "evaluate", "PhaseFit", "fit_phase",
           "Whitener", "covariance_parts", "white_scale", "error_whitener",
           "calibration_covariance", "profile", "population", "posterior", "posterior_parts",
           "robust_parts"]

#: Parameter names, in the order of ``theta``.
PARAMS = ("s_eq", "v0", "t_eq", "tau_r", "D", "tau_e", "r")
#: Nested model variants: which of ``tau_r`` (build-up) and ``tau_e, r`` (release) are free.
VARIANTS = {"step": (), "build_up": ("tau_r",), "release": ("tau_e", "r"),
            "build_up_release": ("tau_r", "tau_e", "r")}
#: Value a parameter takes when its variant does not free it.
FIXED = {"tau_r": 0.0, "tau_e": 0.0, "r": 1.0}


def pieces(theta) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Constant-jerk pieces of the model, from the onset to the standstill.

    Returns
    -------
    t0, s0, v0, a0, j : ndarray (K + 1,)
        Start time, position, speed, acceleration (signed, m/s^2) and jerk of each piece; the
        last entry is the standstill (``v0 = a0 = j = 0``).
    """
    s0, v0, t_on, tau_r, D, tau_e, r = _onset_form(theta)
    D = max(D, 1e-6)
    r = min(max(r, 0.0), 1.0)
    tau_r, tau_e = max(tau_r, 0.0), (max(tau_e, 0.0) if r < 1.0 else 0.0)
    out = []          # (duration, a0, jerk)
    dv_r = D * tau_r / 2
    if tau_r > 0 and v0 <= dv_r:                       # too slow even for the build-up
        out.append((math.sqrt(2 * v0 * tau_r / D), 0.0, -D / tau_r))
    else:
        dv_e = (1 + r) * D * tau_e / 2
        if v0 - dv_r < dv_e:                           # shorten the release, no plateau
            tau_e = 2 * (v0 - dv_r) / ((1 + r) * D)
            dv_e = v0 - dv_r
        tp = max((v0 - dv_r - dv_e) / D, 0.0)
        if tau_r > 0:
            out.append((tau_r, 0.0, -D / tau_r))
        if tp > 0:
            out.append((tp, -D, 0.0))
        if tau_e > 0:
            out.append((tau_e, -D, (1 - r) * D / tau_e))
    t, s, v = t_on, s0, v0
    T, S, V, A, J = [], [], [], [], []
    for dt, a0, j in out:
        T.append(t), S.append(s), V.append(v), A.append(a0), J.append(j)
        s += v * dt + a0 * dt ** 2 / 2 + j * dt ** 3 / 6
        v += a0 * dt + j * dt ** 2 / 2
        t += dt
    T.append(t), S.append(s), V.append(0.0), A.append(0.0), J.append(0.0)
    return tuple(np.asarray(x, float) for x in (T, S, V, A, J))


def _onset_form(theta) -> tuple[float, ...]:
    """``(s0, v0, t_on, tau_r, D, tau_e, r)`` from ``theta`` (eqs. 8, 9)."""
    s_eq, v0, t_eq, tau_r, D, tau_e, r = (float(x) for x in theta)
    tau_r = max(tau_r, 0.0)
    return s_eq - v0 * tau_r / 2, v0, t_eq - tau_r / 2, tau_r, D, tau_e, r


def evaluate(t, theta) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Model position, speed and acceleration at times ``t`` (arrays, m, m/s, m/s^2)."""
    t = np.asarray(t, float)
    T, S, V, A, J = pieces(theta)
    s0, v0, t_on = _onset_form(theta)[:3]
    k = np.searchsorted(T, t, side="right") - 1
    kk = np.clip(k, 0, len(T) - 1)
    tau = t - T[kk]
    s = S[kk] + V[kk] * tau + A[kk] * tau ** 2 / 2 + J[kk] * tau ** 3 / 6
    v = V[kk] + A[kk] * tau + J[kk] * tau ** 2 / 2
    a = A[kk] + J[kk] * tau
    before = k < 0
    s = np.where(before, s0 + v0 * (t - t_on), s)
    v = np.where(before, v0, v)
    a = np.where(before, 0.0, a)
    return s, v, a


@dataclass
class PhaseFit:
    """Result of :func:`fit_phase` (SI units; ``sd`` holds standard deviations)."""

    theta: np.ndarray
    variant: str
    cov: np.ndarray
    scale: float                  # a-posteriori factor on the given sigmas (1)
    rms_m: float                  # weighted residual RMS, m
    n: int
    ok: bool = True
    message: str = ""
    sd: dict = field(default_factory=dict)
    averaged: dict = field(default_factory=dict)
    #: standard deviations of the quantities by error source (:data:`PARTS`, eq. 14)
    sd_parts: dict = field(default_factory=dict)

    @property
    def t_onset(self) -> float:
        return float(_onset_form(self.theta)[2])

    @property
    def t_stop(self) -> float:
        return float(pieces(self.theta)[0][-1])

    @property
    def v0(self) -> float:
        return float(self.theta[1])

    def quantities(self) -> dict:
        """Event quantities of the fitted model (see the module docstring)."""
        return _quantities(self.theta)


def _quantities(theta) -> dict:
    T, S, V, A, J = pieces(theta)
    s0, v0, t_on = _onset_form(theta)[:3]
    t_st = float(T[-1])
    dur = t_st - t_on
    vb, ve = 0.8 * v0, 0.1 * v0
    sb = float(evaluate([_time_at_speed(theta, vb)], theta)[0][0]) if v0 > 0 else float("nan")
    se = float(evaluate([_time_at_speed(theta, ve)], theta)[0][0]) if v0 > 0 else float("nan")
    a = A
    return {"t_onset_s": t_on, "t_stop_s": t_st, "duration_s": dur, "v0_ms": v0,
            "mean_decel_ms2": v0 / dur if dur > 0 else float("nan"),
            "braking_distance_m": float(S[-1] - s0),
            "mfdd_decel_ms2": (vb * vb - ve * ve) / (2 * (se - sb)) if se > sb else float("nan"),
            "peak_decel_ms2": float(max(-np.min(A + J * np.r_[np.diff(T), 0.0]), -np.min(A))),
            "mfdd_sb_m": sb - s0, "mfdd_se_m": se - s0}


def _time_at_speed(theta, v_target: float) -> float:
    """First time (s) the model's speed falls to ``v_target`` (exact: the root of the
    piece's quadratic ``V + A tau + J tau^2 / 2 = v_target``)."""
    T, S, V, A, J = pieces(theta)
    for k in range(len(T) - 1):
        d = T[k + 1] - T[k]
        v_end = V[k + 1]
        if V[k] >= v_target >= v_end:
            a, b, c = J[k] / 2, A[k], V[k] - v_target
            if abs(a) < 1e-12:
                tau = -c / b if b != 0 else 0.0
            else:
                disc = max(b * b - 4 * a * c, 0.0)
                roots = [(-b - np.sqrt(disc)) / (2 * a), (-b + np.sqrt(disc)) / (2 * a)]
                ok = [r for r in roots if -1e-9 <= r <= d + 1e-9]
                tau = min(ok) if ok else float(np.clip(roots[0], 0, d))
            return float(T[k] + min(max(tau, 0.0), d))
    return float(T[-1])


class Whitener:
    """Whitening of position residuals with independent and shared errors.

    The along-track positions of one stop carry an independent error per sample (box
    edges), standard deviation ``k sigma_i``, and errors that samples share: the
    calibration's, the same smooth function of the road position for every sample (a
    homography a little off stretches or compresses the far field: a cruise looks like a slow
    change of speed), and a slowly drifting box error (:func:`error_whitener`, eq. 11). With
    ``C_shared`` their covariance (m^2; the calibration's from its Monte-Carlo homographies,
    :func:`calibration_covariance`), the positions' covariance is (eq. 10)::

        C = k^2 diag(sigma_i^2) + C_shared

    and the residuals ``r`` are whitened as ``L^-1 r`` with ``C = L L^T`` (generalised least
    squares). ``k`` is the factor on the given sigmas, estimated from the first differences
    of a plain fit's whitened residuals (:func:`white_scale`; the smooth shared errors
    cancel there). Without ``cov`` this is the plain weighting ``r / sigma``.
    """

    def __init__(self, sigma, cov=None, k: float = 1.0, calib=None, tau=None, budget=None):
        self.sigma = np.asarray(sigma, float)
        self.k = float(k)
        self.L = None
        n = len(self.sigma)
        #: the calibration's share of ``cov`` (m^2), the rest is the boxes' (track) error
        self.calib = np.zeros((n, n)) if calib is None else np.asarray(calib, float)
        #: the timing error's variance of each position, ``(v_i sigma_t,i)^2`` (m^2, eq. 14)
        self.tau = np.zeros(n) if tau is None else np.asarray(tau, float)
        #: errors that enter only the error budget's track part, not the fit's weights (m^2)
        self.budget = None if budget is None else np.asarray(budget, float)
        if cov is None and tau is not None:
            cov = np.zeros((n, n))
        self.shared = None if cov is None else np.asarray(cov, float)
        if cov is not None:
            C = np.asarray(cov, float) + np.diag((float(k) * self.sigma) ** 2 + self.tau)
            try:
                self.L = np.linalg.cholesky(C)
            except np.linalg.LinAlgError:      # numerically singular: a relative jitter
                jit = 1e-9 * float(np.mean(np.diag(C))) + 1e-18
                self.L = np.linalg.cholesky(C + jit * np.eye(len(C)))

    def __call__(self, r):
        r = np.asarray(r, float)
        if self.L is None:
            return r / self.sigma
        from scipy.linalg import solve_triangular

        return solve_triangular(self.L, r, lower=True, check_finite=False)

    def track_cov(self) -> np.ndarray:
        """Covariance (m^2, relative to the fit's scale) of the boxes' errors: the
        independent ``k^2 diag(sigma_i^2)`` plus the drifting box error, i.e. eq. 10's ``C``
        without the calibration's part."""
        C = np.diag((self.k * self.sigma) ** 2)
        if self.shared is not None:
            C = C + self.shared - self.calib
        return C

    def time_cov(self) -> np.ndarray:
        """Covariance (m^2) of the timing errors: ``diag((v_i sigma_t,i)^2)`` (eq. 14)."""
        return np.diag(self.tau)

    def gain(self, jac, scale: float) -> np.ndarray:
        """Linearised generalised-least-squares gain ``B`` (p, n) of the fitted parameters on
        the positions: ``theta_hat - theta = B e`` for a position error ``e`` (m).

        With ``jac`` the Jacobian (n, p) of the residuals ``W (s_model - s) / scale``
        (``W = L^-1``, the whitener) the model's own Jacobian is ``J = L jac scale`` and
        (eq. 13)::

            B = (J^T C^-1 J)^-1 J^T C^-1 = (jac^T jac)^-1 jac^T W / scale

        so that ``B (scale^2 C) B^T = (jac^T jac)^-1``, the fit's covariance.
        """
        jac = np.asarray(jac, float)
        G = np.linalg.pinv(jac.T @ jac) @ jac.T                      # (p, n)
        if self.L is None:
            return G / (self.sigma[None, :] * float(scale))
        from scipy.linalg import solve_triangular

        # G W = (W^T G^T)^T = (L^-T G^T)^T
        return solve_triangular(self.L, G.T, lower=True, trans="T", check_finite=False).T \
            / float(scale)


#: The parts of a stop's error budget (:func:`covariance_parts`).
PARTS = ("calib", "track", "time")


def covariance_parts(w: "Whitener", jac, scale: float, idx, temper: float = 1.0) -> dict:
    """The parameter covariance (7, 7) of one fit split by the error's source (eq. 14).

    With the fit's gain ``B`` (:meth:`Whitener.gain`, eq. 13) on the positions, a position
    error of covariance ``C_x`` moves the parameters by covariance ``B C_x B^T``. The
    positions' error is the sum of three independent parts (the whitener's ``C``)::

        C_track = scale^2 (k^2 diag(sigma_i^2) + C_sys) / temper     boxes (eq. 10, 11)
                  + C_bias                       a box bias the track's samples share
        C_time  = scale^2 diag(tau_i),  tau_i = (v_i sigma_t,i)^2     a frame time off by
                                         dt_i puts the sample v_i dt_i off the track
        C_calib = C_cal                  the calibration's, shared by all samples       (14)

    ``scale`` is the fit's residual scale (1 when the whitener's noise model is right; the
    calibration's error and the box bias ``C_bias`` (:attr:`Whitener.budget`) are smooth and
    cannot show in the residuals, so they keep their own size), ``temper`` the
    residual-autocorrelation factor of :class:`Profile`. With
    ``temper = 1`` the three covariances add up to the fit's ``(jac^T jac)^-1``.

    Parameters
    ----------
    w : Whitener
        The fit's whitener (its parts ``w.calib``, ``w.tau``).
    jac : (n, len(idx)) array
        Jacobian of the whitened, scaled residuals at the solution.
    scale : float
        The residual scale the fit divided by.
    idx : sequence of int
        Indices of the free parameters in ``theta``.
    temper : float
        Factor (<= 1) by which correlated residuals shrink the box noise's information.

    Returns
    -------
    dict
        ``{"calib", "track", "time"}`` -> covariance (7, 7); NaN when the gain fails.
    """
    idx = list(idx)
    out = {p: np.zeros((7, 7)) for p in PARTS}
    try:
        B = w.gain(jac, scale)
    except (np.linalg.LinAlgError, ValueError):
        for p in PARTS:
            out[p][:] = np.nan
        return out
    sc2 = float(scale) ** 2
    Ct = sc2 / max(float(temper), 1e-9) * w.track_cov()
    if w.budget is not None:
        Ct = Ct + w.budget
    out["track"][np.ix_(idx, idx)] = B @ Ct @ B.T
    out["calib"][np.ix_(idx, idx)] = B @ w.calib @ B.T
    out["time"][np.ix_(idx, idx)] = (B * (sc2 * w.tau)) @ B.T
    return out


def white_scale(t, s, sigma, theta, tau=None) -> float:
    """Factor ``k`` on ``sigma`` of the independent box error from the first differences of
    the normalised residuals ``z_i = (s_model - s)_i / sigma_i`` of ``theta`` (differences
    remove an error shared by neighbouring samples). Without timing errors
    ``k = 1.4826 MAD(diff(z)) / sqrt(2)``. With the timing variances ``tau_i`` (m^2) of the
    positions ``k`` solves (bisection)::

        1.4826 MAD(d_i / sqrt(2 k^2 + tau_i / sigma_i^2 + tau_(i-1) / sigma_(i-1)^2)) = 1,
        d_i = z_i - z_(i-1)

    which is the closed form when every ``tau_i = 0``, so that the box noise is not credited
    with the scatter the timestamps cause (a floor of ``1e-3`` when the timing explains all
    of it)."""
    sig = np.asarray(sigma, float)
    d = np.diff((evaluate(t, theta)[0] - np.asarray(s, float)) / sig)
    if d.size < 3:
        return 1.0
    k0 = max(1.4826 * float(np.median(np.abs(d - np.median(d)))) / math.sqrt(2.0), 1e-9)
    if tau is None or not np.any(np.asarray(tau, float) > 0):
        return k0
    u = np.asarray(tau, float) / sig ** 2
    t2 = u[1:] + u[:-1]

    def spread(k):
        z = d / np.sqrt(2 * k * k + t2)
        return 1.4826 * float(np.median(np.abs(z - np.median(z))))

    lo, hi = 1e-3, max(2 * k0, 2e-3)
    if spread(lo) <= 1.0:
        return lo
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if spread(mid) > 1.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def error_whitener(t, s, sigma, init=None, cov=None, sys_share: float = 0.0,
                   sys_time_s: float = 1.0, time_sigma=None, budget=None) -> "Whitener":
    """The :class:`Whitener` of one stop's positions (eq. 10 with eq. 11 and the timing
    part of eq. 14).

    Besides the calibration's ``cov``, box positions carry an error that drifts slowly while
    the vehicle's image grows and turns (the fitted cuboid is not the vehicle, a mask edge
    follows the shading): neighbouring samples share it. It is modelled as a stationary
    process of standard deviation ``sys_share`` times the independent one, with exponential
    correlation over ``sys_time_s`` (eq. 11)::

        C_sys,ij = (a k sigma_i)(a k sigma_j) exp(-|t_i - t_j| / T)

    A timestamp off by ``dt_i`` (standard deviation ``time_sigma``, s) puts the sample
    ``v_i dt_i`` off the track: variance ``tau_i = (v_i sigma_t,i)^2`` on the diagonal, with
    ``v_i`` the speed of a first fit. ``k`` is :func:`white_scale` of that first fit (with
    build-up and release). Without ``cov``, ``sys_share = 0`` and ``time_sigma`` this is the
    plain ``1 / sigma`` weighting. ``budget`` (m^2): an error kept for the error budget only
    (:attr:`Whitener.budget`).
    """
    sig = np.asarray(sigma, float)
    if cov is None and not sys_share > 0 and time_sigma is None:
        return Whitener(sig, budget=budget)
    flex = fit_phase(t, s, sig, init, variants=("build_up_release",))
    tau = None
    if time_sigma is not None:
        v = evaluate(t, flex.theta)[1] if flex.ok else np.gradient(np.asarray(s, float), t)
        ts = np.broadcast_to(np.asarray(time_sigma, float), sig.shape)
        tau = np.where(np.isfinite(ts), (v * ts) ** 2, 0.0)
    k = white_scale(t, s, sig, flex.theta, tau) if flex.ok else 1.0
    C = np.zeros((len(sig), len(sig))) if cov is None else np.asarray(cov, float)
    calib = C.copy()
    if sys_share > 0:
        a = float(sys_share) * k * sig
        tt = np.asarray(t, float)
        C = C + np.outer(a, a) * np.exp(-np.abs(tt[:, None] - tt[None, :]) / float(sys_time_s))
    return Whitener(sig, C, k, calib=calib, tau=tau, budget=budget)


def calibration_covariance(xy, heading, H, H_samples) -> np.ndarray:
    """Covariance (m^2, ``(n, n)``) of the calibration error of along-track positions.

    Each road-plane position ``xy_i`` is mapped to its image point with ``H^-1`` (``H`` the
    calibration's image -> road homography) and back with every Monte-Carlo homography
    ``H_k``; the deviations ``d_ik = (H_k(u_i) - xy_i) . (cos h_i, sin h_i)`` along the
    direction of travel ``h_i`` give ``C_cal = cov_k(d_i, d_j)``.

    Parameters
    ----------
    xy : (n, 2) array
        Road-plane positions, m.
    heading : (n,) array
        Direction of travel, rad.
    H : (3, 3) array
        The calibration's image -> road homography.
    H_samples : (K, 3, 3) array
        Its Monte-Carlo draws (``uncertainty.H_samples`` of ``calibration.json``).
    """
    xy = np.asarray(xy, float).reshape(-1, 2)
    Hs = np.asarray(H_samples, float).reshape(-1, 3, 3)
    uv = np.column_stack([xy, np.ones(len(xy))]) @ np.linalg.inv(np.asarray(H, float)).T
    w = np.einsum("kij,nj->kni", Hs, uv)
    p = w[..., :2] / w[..., 2:3]                                  # (K, n, 2)
    h = np.column_stack([np.cos(heading), np.sin(heading)])
    d = np.einsum("kni,ni->kn", p - xy[None], h)
    d = d - d.mean(axis=0, keepdims=True)
    return d.T @ d / max(len(Hs) - 1, 1)


def _residual_fn(t, s_obs, w, free, base):
    idx = [PARAMS.index(p) for p in free]

    def f(x):
        th = base.copy()
        th[idx] = x
        return w(evaluate(t, th)[0] - s_obs)

    return f, idx


_BOUNDS = {"s_eq": (-np.inf, np.inf), "v0": (0.2, 80.0), "t_eq": (-np.inf, np.inf),
           "tau_r": (0.0, 3.0), "D": (0.1, 15.0), "tau_e": (0.0, 3.0), "r": (0.0, 1.0)}


def fit_phase(t, s, sigma=None, init: Mapping | None = None, variants=tuple(VARIANTS),
              penalty: float = 2.0, loss: str = "soft_l1", f_scale: float = 2.0,
              cov=None, sys_share: float = 0.0, sys_time_s: float = 1.0,
              whitener: "Whitener | None" = None, time_sigma=None,
              budget_cov=None) -> PhaseFit:
    """Fit the stop model to along-track positions.

    Parameters
    ----------
    t : (n,) array
        Sample times, s (strictly increasing; may have gaps).
    s : (n,) array
        Along-track positions, m (unsmoothed measurements).
    sigma : (n,) array or float, optional
        Relative standard deviation of each position, m (the fit estimates one common scale
        factor on it); default 1.
    init : mapping, optional
        Starting values ``v0, t_on, D`` (and optionally ``tau_r, tau_e, r``), e.g. from the
        smoothed kinematics (``t_on`` is taken as the equivalent step onset); missing ones
        are guessed from the data.
    variants : sequence of str
        Model variants to try (:data:`VARIANTS`); the lowest information criterion wins.
    penalty : float
        Criterion cost per free parameter: 2 = Akaike (AIC), ``ln n`` = Bayes (BIC). Raising
        it keeps the simpler variant (step onset, no release) unless the data show more.
    loss, f_scale : str, float
        Robust loss of ``scipy.optimize.least_squares`` on the whitened residuals;
        ``f_scale`` in standard deviations.
    cov : (n, n) array, optional
        Covariance (m^2) of an error the samples share, e.g. the calibration's
        (:func:`calibration_covariance`): the fit is then generalised least squares
        (:class:`Whitener`, eq. 10), and a smooth distortion of the positions that the
        calibration can explain is no evidence for a build-up or a release. With it ``sigma``
        must be in metres (its scale is estimated, :func:`white_scale`).
    sys_share, sys_time_s : float
        The slowly drifting box error of :func:`error_whitener` (eq. 11): its standard
        deviation relative to the independent one and its correlation time (s). Raising
        ``sys_share`` asks a build-up or release to show over more than the drift can fake.
    whitener : Whitener, optional
        A whitener already built for these (finite) samples by :func:`error_whitener`; it
        replaces ``cov``, ``sys_share`` and ``sys_time_s`` (a caller fitting the same stop
        again need not build it twice).
    time_sigma : (n,) array or float, optional
        Standard deviation of each sample's time stamp, s (:mod:`lib.timing`): the position
        error it causes is part of the whitener's noise (:func:`error_whitener`) and of the
        error budget ``sd_parts["time"]`` (eq. 14); ignored with ``whitener``.
    budget_cov : (n, n) array, optional
        Covariance (m^2) of a position error that enters only the error budget's track part
        (e.g. a box bias all samples share, :func:`lib.events.box_bias_covariance`), not the
        fit's weights; ignored with ``whitener``.

    Returns
    -------
    PhaseFit
        ``ok`` is False (with ``message``) when fewer than 8 samples are given or no variant
        converges.
    """
    from scipy.optimize import least_squares

    t = np.asarray(t, float)
    s = np.asarray(s, float)
    good = np.isfinite(t) & np.isfinite(s)
    sig = np.broadcast_to(np.asarray(1.0 if sigma is None else sigma, float), t.shape)
    good &= np.isfinite(sig) & (sig > 0)
    cv = None if cov is None else np.asarray(cov, float)[np.ix_(good, good)]
    tsig = None if time_sigma is None else np.broadcast_to(
        np.asarray(time_sigma, float), good.shape)[good]
    bcov = None if budget_cov is None else np.asarray(budget_cov, float)[np.ix_(good, good)]
    t, s, sig = t[good], s[good], sig[good]
    n = len(t)
    if n < 8:
        return PhaseFit(np.full(7, np.nan), "", np.full((7, 7), np.nan), np.nan, np.nan, n,
                        False, f"{n} samples (need 8)")
    ini = dict(init or {})
    v0 = float(ini.get("v0", np.polyfit(t[:max(3, n // 5)], s[:max(3, n // 5)], 1)[0]))
    D = float(ini.get("D", 3.0))
    t_on = float(ini.get("t_on", t[0] + (t[-1] - t[0]) / 3))
    s0 = float(np.interp(t_on, t, s))
    base0 = np.array([s0, max(v0, 0.5), t_on, ini.get("tau_r", 0.3), D,
                      ini.get("tau_e", 0.3), ini.get("r", 0.6)], float)
    w = whitener or error_whitener(t, s, sig, init, cv, sys_share, sys_time_s, tsig, bcov)
    fits = []
    for name in variants:
        free = ("s_eq", "v0", "t_eq", "D") + VARIANTS[name]
        base = base0.copy()
        for p, val in FIXED.items():
            if p not in free:
                base[PARAMS.index(p)] = val
        f, idx = _residual_fn(t, s, w, free, base)
        lo = np.array([_BOUNDS[p][0] for p in free])
        hi = np.array([_BOUNDS[p][1] for p in free])
        starts = [base[idx]]
        if "tau_r" in free:    # second start with a long build-up
            x = base[idx].copy()
            x[free.index("tau_r")] = 0.8
            starts.append(x)
        for x0 in starts:
            x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)
            try:
                # scale of the whitened residuals from a plain first pass, then the robust
                # pass with that scale
                r1 = least_squares(f, x0, bounds=(lo, hi), method="trf", x_scale="jac")
                sc = max(1.4826 * float(np.median(np.abs(r1.fun))), 1e-9)
                res = least_squares(lambda x, f=f, sc=sc: f(x) / sc, r1.x, bounds=(lo, hi),
                                    method="trf", loss=loss, f_scale=f_scale, x_scale="jac")
            except (ValueError, np.linalg.LinAlgError):
                continue
            fits.append((name, free, idx, base, res, sc, f))
    if not fits:
        return PhaseFit(np.full(7, np.nan), "", np.full((7, 7), np.nan), np.nan, np.nan, n,
                        False, "no model variant converged")
    # one residual scale for all variants (the most flexible one's), so their robust costs
    # are comparable: IC = sum rho(r_i / scale) + penalty k
    sc_c = min(x[5] for x in fits)

    def crit_of(x):
        z = (x[6](x[4].x) / sc_c / f_scale) ** 2
        rho = 2 * (np.sqrt(1 + z) - 1) if loss == "soft_l1" else z
        return float(f_scale ** 2 * np.sum(rho)) + len(x[1]) * penalty

    crit = np.array([crit_of(x) for x in fits])
    wts = np.exp(-(crit - crit.min()) / 2)
    wts /= wts.sum()
    qs = []
    for x in fits:
        th = x[3].copy()
        th[x[2]] = x[4].x
        qs.append(_quantities(th))
    averaged = {k: float(sum(w * q[k] for w, q in zip(wts, qs))) for k in qs[0]}
    averaged["mean_decel_ms2"] = averaged["v0_ms"] / averaged["duration_s"]
    name, free, idx, base, res, sc, _f = fits[int(np.argmin(crit))]
    theta = base.copy()
    theta[idx] = res.x
    resid = (evaluate(t, theta)[0] - s)
    J = res.jac * sc                         # Jacobian of the unscaled whitened residuals
    cov = np.full((7, 7), 0.0)
    try:
        cov[np.ix_(idx, idx)] = np.linalg.pinv(J.T @ J) * sc ** 2
    except np.linalg.LinAlgError:
        cov[np.ix_(idx, idx)] = np.nan
    out = PhaseFit(theta, name, cov, float(sc), float(np.sqrt(np.mean(resid ** 2))), n)
    out.sd = _delta_sd(theta, cov, idx)
    parts = covariance_parts(w, res.jac, sc, idx)
    out.sd_parts = _delta_parts(theta, parts, idx)
    out.averaged = averaged
    return out


def _delta_gradient(theta, idx, eps: float = 1e-5) -> tuple[list, np.ndarray]:
    """Numerical gradient (quantities x 7) of the derived quantities at ``theta``."""
    q0 = _quantities(theta)
    keys = ["t_onset_s", "t_stop_s", "duration_s", "v0_ms", "mean_decel_ms2",
            "braking_distance_m", "mfdd_decel_ms2"]
    G = np.zeros((len(keys), len(theta)))
    for i in idx:
        th = np.array(theta, float)
        h = eps * max(1.0, abs(th[i]))
        th[i] += h
        q1 = _quantities(th)
        G[:, i] = [(q1[k] - q0[k]) / h for k in keys]
    return keys, G


def _sd_of(keys, G, cov) -> dict:
    var = np.einsum("ij,jk,ik->i", G, cov, G)
    return {k: float(np.sqrt(v)) if v >= 0 else float("nan") for k, v in zip(keys, var)}


def _delta_sd(theta, cov, idx, eps: float = 1e-5) -> dict:
    """Standard deviations of the derived quantities (delta method, numerical gradient)."""
    return _sd_of(*_delta_gradient(theta, idx, eps), cov)


def _delta_parts(theta, covs: Mapping, idx) -> dict:
    """:func:`_delta_sd` of each covariance of ``covs`` (one gradient for all)."""
    keys, G = _delta_gradient(theta, idx)
    return {k: _sd_of(keys, G, c) for k, c in covs.items()}


# ----------------------------------------------------------------------------------------------
# pooled (empirical-Bayes) build-up and release
# ----------------------------------------------------------------------------------------------

#: Grid of build-up and release durations (s) of the profile likelihood.
TAU_R_GRID = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.65, 0.8, 1.0, 1.25, 1.5)
TAU_E_GRID = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5)
#: Deceleration at standstill over the level, of the releases on the grid (1).
RELEASE_RATIO = 0.5


@dataclass
class Profile:
    """Profile likelihood of one stop over the (build-up, release) grid.

    ``nll[k]``: tempered negative log-likelihood of grid point ``k`` (the other parameters
    fitted), ``q[k]``: its event quantities, ``theta[k]``: its parameters, ``sd[k]``: the
    standard deviations of its quantities with the build-up and release held at the grid
    point (delta method on the fit's covariance, inflated by ``1 / temper``). ``temper`` is the
    factor applied for correlated residuals (``(1 - rho_1) / (1 + rho_1)``, the lag-1
    autocorrelation of the best fit's residuals, clipped to [0.1, 1]).
    """

    grid: list
    nll: np.ndarray
    theta: np.ndarray
    q: list
    n: int
    scale: float
    temper: float
    ok: bool = True
    message: str = ""
    sd: list = field(default_factory=list)
    #: per grid point, the quantities' standard deviations by error source (eq. 14)
    parts: list = field(default_factory=list)


def profile(t, s, sigma=None, init: Mapping | None = None, tau_r_grid=TAU_R_GRID,
            tau_e_grid=TAU_E_GRID, loss: str = "soft_l1", f_scale: float = 2.0,
            cov=None, sys_share: float = 0.0, sys_time_s: float = 1.0,
            time_sigma=None, budget_cov=None) -> Profile:
    """Fit the stop model at every grid point of build-up ``tau_r`` and release ``tau_e``
    durations and return the profile of the robust negative log-likelihood
    ``sum rho(r_i / scale) / 2``.

    At each point ``s_eq, v0, t_eq, D`` are fitted (warm-started from the neighbour), with one
    residual scale for the whole grid from a first step fit (see :func:`fit_phase` for the
    model and the weights). The release on the grid eases off to zero (``r = 0``): a release
    from ``D`` to ``r D`` over ``tau`` lengthens the stop by ``(1 - r) tau / 2``, as the
    ``r = 0`` release over ``(1 - r) tau`` does, and its shape differs only at second order;
    with ``r`` free the grid would be degenerate (``r -> 1`` is no release at any ``tau_e``).
    ``cov, sys_share, sys_time_s``: the shared errors of the positions, as in
    :func:`fit_phase`; ``time_sigma`` (s): the samples' timestamp uncertainty (the
    whitener's timing part and the error budget ``Profile.parts``, :func:`covariance_parts`);
    ``budget_cov`` (m^2): an error only for the budget's track part, as in :func:`fit_phase`.
    """
    from scipy.optimize import least_squares

    t = np.asarray(t, float)
    s = np.asarray(s, float)
    sig = np.broadcast_to(np.asarray(1.0 if sigma is None else sigma, float), t.shape)
    ok = np.isfinite(t) & np.isfinite(s) & np.isfinite(sig) & (sig > 0)
    cv = None if cov is None else np.asarray(cov, float)[np.ix_(ok, ok)]
    tsig = None if time_sigma is None else np.broadcast_to(
        np.asarray(time_sigma, float), ok.shape)[ok]
    bcov = None if budget_cov is None else np.asarray(budget_cov, float)[np.ix_(ok, ok)]
    t, s, sig = t[ok], s[ok], sig[ok]
    n = len(t)
    if n < 8:
        return Profile([], np.zeros(0), np.zeros((0, 7)), [], n, np.nan, 1.0, False,
                       f"{n} samples (need 8)")
    w = error_whitener(t, s, sig, init, cv, sys_share, sys_time_s, tsig, bcov)
    first = fit_phase(t, s, sig, init, variants=("step",), whitener=w)
    if not first.ok:
        return Profile([], np.zeros(0), np.zeros((0, 7)), [], n, np.nan, 1.0, False,
                       first.message)
    r0 = w(evaluate(t, first.theta)[0] - s)
    sc = max(1.4826 * float(np.median(np.abs(r0))), 1e-9)
    grid, nll, thetas, qs, covs, jacs = [], [], [], [], [], []
    free = ("s_eq", "v0", "t_eq", "D")                 # fitted at each grid point
    free_idx = [PARAMS.index(p) for p in free]
    lo = np.array([_BOUNDS[p][0] for p in free])
    hi = np.array([_BOUNDS[p][1] for p in free])
    start = first.theta[free_idx].copy()
    for tr in tau_r_grid:
        x_row = start.copy()
        for te in tau_e_grid:
            def f(x, tr=tr, te=te):
                th = np.array([x[0], x[1], x[2], tr, x[3], te, RELEASE_RATIO if te > 0 else 1.0])
                return w(evaluate(t, th)[0] - s) / sc

            try:
                res = least_squares(f, np.clip(x_row, lo + 1e-9, hi - 1e-9), bounds=(lo, hi),
                                    method="trf", loss=loss, f_scale=f_scale, x_scale="jac")
            except (ValueError, np.linalg.LinAlgError):
                continue
            x = res.x
            th = np.array([x[0], x[1], x[2], tr, x[3], te, RELEASE_RATIO if te > 0 else 1.0])
            grid.append((tr, te))
            nll.append(float(res.cost))          # = sum rho / 2 at the common scale
            thetas.append(th)
            qs.append(_quantities(th))
            # residuals are whitened and divided by the common scale: unit variance
            cv = np.zeros((7, 7))
            try:
                cv[np.ix_(free_idx, free_idx)] = np.linalg.pinv(res.jac.T @ res.jac)
            except np.linalg.LinAlgError:
                cv[:] = np.nan
            covs.append(cv)
            jacs.append(res.jac)
            x_row = x
            if te == tau_e_grid[0]:
                start = x
    if not grid:
        return Profile([], np.zeros(0), np.zeros((0, 7)), [], n, sc, 1.0, False,
                       "no grid point converged")
    nll = np.asarray(nll)
    kb = int(np.argmin(nll))
    rb = w(evaluate(t, thetas[kb])[0] - s)
    rho1 = float(np.corrcoef(rb[:-1], rb[1:])[0, 1]) if n > 3 and np.std(rb) > 0 else 0.0
    temper = float(np.clip((1 - rho1) / (1 + rho1), 0.1, 1.0))
    sd = [_delta_sd(th, cv / temper, free_idx) for th, cv in zip(thetas, covs)]
    parts = []
    for th, jac in zip(thetas, jacs):
        cp = covariance_parts(w, jac, sc, free_idx, temper)
        parts.append(_delta_parts(th, cp, free_idx))
    return Profile(grid, nll * temper, np.asarray(thetas), qs, n, sc, temper, sd=sd,
                   parts=parts)


def population(profiles: list, alpha: float = 1.0, iterations: int = 300,
               alpha_step: float = 1.0) -> np.ndarray:
    """Shared distribution of (build-up, release) over the grid: the nonparametric maximum
    likelihood mixing weights ``w_k`` (Kiefer & Wolfowitz 1956) of the stops' profile
    likelihoods, by EM: ``p_ik = w_k L_ik / sum_k w_k L_ik``, ``w_k = (sum_i p_ik + a_k) /
    (N + sum_k a_k)`` with pseudo-stops ``a_k = alpha / K`` spread evenly over the grid (a
    grid point no stop supports keeps a little weight) plus ``alpha_step`` at the plain step
    without release (Occam: where the stops cannot tell a short build-up from none, the
    boundary ``tau >= 0`` would otherwise lean every onset early). Drivers at one camera share this distribution;
    a single stop's own evidence is then weighed against it (:func:`posterior`), so that a
    build-up or release that one noisy stop cannot show is taken at the rate the other stops
    show it, instead of at 0 (selection) or at what noise suggests (free fit)."""
    P = [p for p in profiles if p.ok and len(p.grid)]
    if not P:
        return np.zeros(0)
    K = len(P[0].grid)
    L = np.array([np.exp(-(p.nll - p.nll.min())) for p in P if len(p.grid) == K])
    prior = np.full(K, alpha / K)
    k0 = [i for i, g in enumerate(P[0].grid) if g == (0.0, 0.0)]
    if k0:
        prior[k0[0]] += alpha_step
    w = np.full(K, 1.0 / K)
    for _ in range(iterations):
        pk = L * w
        pk /= pk.sum(axis=1, keepdims=True)
        w = (pk.sum(axis=0) + prior) / (len(L) + prior.sum())
    return w


def posterior(prof: Profile, weights: np.ndarray | None = None) -> tuple[dict, dict, np.ndarray]:
    """Event quantities of one stop averaged over the grid with its posterior
    ``p_k ∝ w_k exp(-nll_k)`` (uniform ``w`` when None). Returns the posterior means, their
    posterior standard deviations and ``p``.

    The variance is the law of total variance over the grid (eq. 12)::

        Var q = sum_k p_k sd_k^2  +  sum_k p_k (q_k - E q)^2                              (12)

    the first term the quantity's uncertainty at a fixed build-up and release
    (``Profile.sd``: onset, level and speed fitted), the second the uncertainty of the
    build-up and release themselves. Without the first a stop whose posterior sits on one
    grid point would be stated exact."""
    K = len(prof.grid)
    w = np.full(K, 1.0 / K) if weights is None or len(weights) != K else np.asarray(weights)
    lp = np.log(np.maximum(w, 1e-300)) - (prof.nll - prof.nll.min())
    p = np.exp(lp - lp.max())
    p /= p.sum()
    keys = list(prof.q[0])
    mean = {k: float(sum(pi * q[k] for pi, q in zip(p, prof.q))) for k in keys}
    within = prof.sd if len(prof.sd) == K else [{} for _ in range(K)]
    sd = {}
    for k in keys:
        w2 = [d.get(k, 0.0) ** 2 for d in within]
        var = sum(pi * (wi if np.isfinite(wi) else 0.0) for pi, wi in zip(p, w2)) \
            + sum(pi * (q[k] - mean[k]) ** 2 for pi, q in zip(p, prof.q))
        sd[k] = float(np.sqrt(max(var, 0.0)))
    return mean, sd, p


def posterior_parts(prof: Profile, p: np.ndarray, centre: Mapping | None = None) -> dict:
    """The posterior standard deviations of :func:`posterior` split by error source (eq. 12
    per part of eq. 14)::

        Var_part q = sum_k p_k sd_part,k^2   (+ sum_k p_k (q_k - c)^2 for ``track``)

    with ``c = E q = sum_k p_k q_k`` (or ``centre[q]`` when given: the posterior mean
    squared error about a value reported from another posterior, eq. 18). The spread over
    the grid (the build-up and release themselves) is the boxes' noise failing to pin them
    down, so it is counted as ``track``. Returns ``{part: {quantity: sd}}``; empty without
    :attr:`Profile.parts`."""
    if len(prof.parts) != len(prof.grid) or not len(prof.grid):
        return {}
    keys = list(prof.q[0])
    out = {}
    for part in PARTS:
        out[part] = {}
        for k in keys:
            var = sum(pi * (d[part].get(k, 0.0) ** 2 if np.isfinite(d[part].get(k, 0.0))
                            else 0.0) for pi, d in zip(p, prof.parts))
            if part == "track":
                m = sum(pi * q[k] for pi, q in zip(p, prof.q)) if centre is None \
                    else float(centre[k])
                var += sum(pi * (q[k] - m) ** 2 for pi, q in zip(p, prof.q))
            out[part][k] = float(np.sqrt(max(var, 0.0)))
    return out


def robust_parts(prof: Profile, p: np.ndarray, centre: Mapping,
                 weights: np.ndarray | None = None, contamination: float | None = None) -> dict:
    """:func:`posterior_parts` plus a ``build_up`` part: what the intervals need to hold
    whichever build-up and release distribution the drivers at this camera have, within a
    class of priors around the pooled one.

    The reported values ``centre`` are the pooled posterior means (:func:`posterior` with
    the weights of :func:`population`). Those weights are an estimate from the crossing's
    stops, and the build-up moves the positions by only ``D tau_r^2 / 24`` (a few cm): where
    the stops cannot show it, each stop's own likelihood over ``tau_r`` is nearly flat (on
    the demo and on the sweep's ramp-law scenes alike, whatever the true build-up), the
    pooled distribution is set by the ``step_prior`` pseudo-stop and the stops' common
    lean, and its posterior is sure of an onset the data do not fix (far, small vehicles
    braking with a real build-up: onsets 0.1-0.4 s late inside stated onset sds of
    0.02-0.10 s).
    So each quantity's variance is the largest posterior mean squared error about ``centre``
    over a class of priors (a posterior-robust risk; Berger 1985, *Statistical Decision
    Theory and Bayesian Analysis*, sec. 4.7). With ``V_k = sd_k^2 + (q_k - centre_q)^2`` the
    squared error at grid point ``k``::

        V_pi  = sum_k pi_k V_k,    pi a posterior over the grid
        Var q = max_pi V_pi = V_p + sd_build_up^2                                       (18)

    ``contamination`` None: the class ``{pooled, uniform}``, ``pi in {p, u}`` with
    ``u_k ∝ exp(-nll_k)`` the stop's own (uniform-prior) posterior. ``contamination = eps``:
    the epsilon-contamination class ``{(1 - eps) w + eps g : g any distribution on the
    grid}`` around the pooled prior ``w`` (``weights``; Berger & Berliner 1986, Ann. Statist.
    14, 461). Its posterior under ``g`` mixes the pooled posterior ``p`` with ``g``'s; the
    risk is linear-fractional in ``g``, so its largest value is at a point mass ``g =
    delta_k``::

        a_k   = (1 - eps) m_p / ((1 - eps) m_p + eps L_k),   m_p = sum_j w_j L_j
        V_eps = max_k ( a_k V_p + (1 - a_k) V_k )                                      (18b)

    with ``L_k = exp(-(nll_k - min nll))`` the stop's likelihood at grid point ``k``. A grid
    point the stop's own data favour over the pooled prediction (``L_k`` above ``m_p``)
    takes weight from the pooled posterior; where the pooled distribution predicts the stop
    as well as any single grid point, ``V_eps`` stays near ``V_p``. Raising ``eps`` trusts
    the pooled distribution less (wider intervals); ``eps = 1`` is the largest ``V_k``.

    The parts of the pooled posterior are kept and the excess over ``V_p`` is the
    ``build_up`` part. It is shared: were the pooled distribution wrong, every stop of the
    crossing would lean the same way (like the calibration's error, not like the boxes'
    noise). Where the stop's own data pin the build-up down, ``sd_build_up`` is about 0.

    Parameters
    ----------
    prof : Profile
        The stop's profile over the (build-up, release) grid.
    p : ndarray, shape (K,)
        Its pooled posterior weights.
    centre : mapping
        The reported values (SI units), the pooled posterior means.
    weights : ndarray, shape (K,), optional
        The pooled prior ``w`` (:func:`population`); needed with ``contamination``.
    contamination : float in (0, 1], optional
        ``eps`` of eq. (18b); None: the class ``{pooled, uniform}``.

    Returns
    -------
    dict
        ``{part: {quantity: sd}}`` for the parts of :data:`PARTS` and ``build_up``; empty
        without :attr:`Profile.parts`.
    """
    pooled = posterior_parts(prof, p, centre)
    if not pooled:
        return pooled
    out = {part: dict(pooled[part]) for part in PARTS}
    out["build_up"] = {}
    if contamination is None:
        own = posterior_parts(prof, posterior(prof, None)[2], centre)
        for k in pooled[PARTS[0]]:
            v_p, v_u = (sum(d[part][k] ** 2 for part in PARTS) for d in (pooled, own))
            out["build_up"][k] = float(np.sqrt(max(v_u - v_p, 0.0)))
        return out
    eps = float(contamination)
    if not 0.0 < eps <= 1.0:
        raise ValueError(f"robust_parts: contamination must be in (0, 1], got {eps!r}")
    K = len(prof.grid)
    if weights is None or len(weights) != K:
        raise ValueError("robust_parts: the pooled prior weights are needed with contamination")
    L = np.exp(-(np.asarray(prof.nll, float) - float(np.min(prof.nll))))
    m_p = float(np.dot(np.asarray(weights, float), L))
    a = (1.0 - eps) * m_p / np.maximum((1.0 - eps) * m_p + eps * L, 1e-300)
    for k in pooled[PARTS[0]]:
        v_p = sum(pooled[part][k] ** 2 for part in PARTS)
        # V_k: the grid point's own variance (every part) plus its squared distance from centre
        v_k = np.array([sum(np.nan_to_num(prof.parts[j][part].get(k, 0.0)) ** 2
                            for part in PARTS) + (prof.q[j][k] - float(centre[k])) ** 2
                        for j in range(K)])
        v_eps = float(np.max(a * v_p + (1.0 - a) * v_k))
        out["build_up"][k] = float(np.sqrt(max(v_eps - v_p, 0.0)))
    return out

"""Smoothers for metric trajectories: Savitzky-Golay, smoothing spline, zero-phase Butterworth
and a Rauch-Tung-Striebel smoother with a constant-acceleration model.

Every smoother has the same signature::

    x_s, v, a = smoother(t, x, **params)

and returns the smoothed signal ``x_s``, its first derivative ``v`` and its second derivative
``a`` **on the time base it was given** (same shape as ``x``). Shapes:

=================  ======================  ==========================================
``t``              ``x``                   meaning
=================  ======================  ==========================================
``(n,)``           ``(n,)``                one track, one axis
``(n,)``           ``(n, d)``              one track, ``d`` axes (e.g. 2-D positions)
``(m, n)``         ``(m, n)``              batch of ``m`` tracks of ``n`` samples
``(m, n)``         ``(m, n, d)``           batch of ``m`` tracks, ``d`` axes
=================  ======================  ==========================================

Each track of a batch has its own time base (rows of ``t``), which may be irregular (dropped
frames, variable frame rate). Units: ``t`` in s, ``x`` in m (or any unit ``U``; then ``v`` is
in U/s and ``a`` in U/s^2).

The smoothers work on one **segment** (no gaps). :func:`split_segments` cuts a track where
``dt > alpha * median(dt)`` and :func:`smooth_track` smooths each segment on its own, so that
nothing is ever bridged across a gap.

Methods and parameters (all physical units)
-------------------------------------------
``savgol``
    ``window_s`` [s] window length, ``polyorder`` [-]. The segment is resampled linearly onto a
    uniform grid of the same number of samples spanning the same interval (identity for
    regular sampling); ``scipy.signal.savgol_filter`` with ``deriv=0,1,2`` and ``mode='interp'``
    (polynomial fit at the edges); results interpolated back to the given times.
``spline``
    ``lam`` [s^4] regularisation of ``scipy.interpolate.make_smoothing_spline`` with
    trapezoidal weights ``w_i = dt_i`` (so the data term approximates ``integral (x - f)^2 dt``
    and ``lam`` does not depend on the frame rate); ``lam = None`` selects it by generalised
    cross-validation (per track and axis). A cubic smoothing spline behaves like a low-pass
    filter of cut-off ``f_c ~= 1 / (2 pi lam**0.25)`` Hz (``lam = (2 pi f_c)**-4``; 0.5 Hz ->
    lam = 0.10 s^4, 0.15 Hz -> lam = 12.5 s^4). Derivatives are those of the spline.
``butterworth``
    ``cutoff_hz`` [Hz], ``order`` [-] (of the single pass; ``sosfiltfilt`` doubles it and has
    zero phase), ``padtype`` (``odd`` | ``even`` | ``constant`` | ``none``) and ``padlen_s`` [s]
    edge extension (``None``: one cut-off period ``1 / cutoff_hz``, capped at the segment
    length). Uniform resampling as for ``savgol``; derivatives by second-order central
    differences of the filtered signal. A cut-off at or above the Nyquist frequency of the
    (resampled) segment is an error.
``rts``
    ``jerk_ms3`` [m/s^3] standard deviation of the white-noise jerk driving a constant-
    acceleration model (spectral density ``q = jerk_ms3**2 * 1 s`` [m^2/s^5]),
    ``meas_sigma_m`` [m] standard deviation of the position measurements, ``init_v_sigma`` [m/s],
    ``init_a_sigma`` [m/s^2] prior standard deviations of the initial speed and acceleration.
    Kalman filter forward + Rauch-Tung-Striebel pass backward; exact discretisation for
    irregular ``dt``. Vectorised over tracks and axes (one NumPy step per time index).
    Options: a robust heavy-tailed jerk prior (``robust_jerk``, ``robust_iter``: iteratively
    reweighted passes, so braking onset and stop become sharp steps of ``a``), Huber
    measurement weights (``robust_meas``), per-sample ``meas_sigma_m`` arrays, and
    zero-velocity updates (``zupt_speed_ms``) for vehicles that stop and do not reverse.

Defaults
--------
The parameters' defaults are the schema's, ``trajectory.<method>`` in
``lib/schemas/trajectory.json`` (:func:`check_params` fills them; the smoother functions take
every parameter explicitly). For ``rts`` that is the vehicle prior (small jerk noise, robust
jerk prior, zero-velocity updates) which the smoothing sweep selected on the validation
matrix; the GNSS stage has its own defaults (``gnss.smoothing.<method>`` in
``lib/schemas/gnss.json``; for ``rts`` the plain Gaussian RTS).

Bad input
---------
Every smoother raises :class:`SmoothingError` (a ``ValueError``) naming the track and the
parameter key for: fewer than :data:`MIN_SAMPLES` samples, non-finite or non-increasing
(duplicated or backwards) times, non-finite positions, a Butterworth cut-off at or above
Nyquist, a Savitzky-Golay window longer than the segment or not longer than ``polyorder``.
:func:`smooth_track` turns the *segment-length* problems (too few samples, window longer than
the segment) into a documented skip: a :class:`SegmentSkipped` warning naming the track and
segment, and NaN outputs for those samples.
"""
from __future__ import annotations

import warnings
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from scipy import signal
from scipy.interpolate import make_smoothing_spline

#: Smoother names accepted by :func:`smooth` and params ``trajectory.smoother``.
METHODS = ("savgol", "spline", "butterworth", "rts")

#: Absolute minimum number of samples of a segment (any smoother).
MIN_SAMPLES = 3

class SmoothingError(ValueError):
    """Bad input to a smoother; the message names the track and the parameter key."""


class SegmentSkipped(UserWarning):
    """A segment was too short for the smoother and was skipped (outputs NaN)."""


# ----------------------------------------------------------------------------------------------
# input normalisation
# ----------------------------------------------------------------------------------------------

def _label(track: Any, row: int | None = None) -> str:
    if track is None:
        return "track" if row is None else f"track (batch row {row})"
    if isinstance(track, (list, tuple, np.ndarray)) and not isinstance(track, str):
        if row is None:
            return "tracks " + ", ".join(map(str, list(track)[:5])) + (" ..." if len(track) > 5 else "")
        return f"track {track[row]}"
    return f"track {track}"


def _prepare(t, x, track=None, min_samples: int = MIN_SAMPLES, method: str = ""):
    """Normalise to ``T (m, n)`` and ``X (m, n, d)``; validate; return a restore function."""
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    where = f"{method}: " if method else ""
    if t.ndim == 1:
        if x.ndim not in (1, 2) or x.shape[0] != t.shape[0]:
            raise SmoothingError(f"{where}{_label(track)}: x has shape {x.shape}, expected "
                                 f"({t.shape[0]},) or ({t.shape[0]}, d) to match t")
        T = t[None, :]
        X = x.reshape(1, x.shape[0], -1)
    elif t.ndim == 2:
        if x.ndim not in (2, 3) or x.shape[:2] != t.shape:
            raise SmoothingError(f"{where}{_label(track)}: x has shape {x.shape}, expected "
                                 f"{t.shape} or {t.shape + ('d',)} to match t")
        T = t
        X = x.reshape(t.shape[0], t.shape[1], -1)
    else:
        raise SmoothingError(f"{where}t must be 1-D (n,) or 2-D (m, n), got shape {t.shape}")
    m, n = T.shape
    if n < min_samples:
        raise SmoothingError(f"{where}{_label(track)}: {n} sample(s); this smoother needs at "
                             f"least {min_samples}")
    if not np.all(np.isfinite(T)):
        rows = np.unique(np.nonzero(~np.isfinite(T))[0])
        raise SmoothingError(f"{where}{_label(track, int(rows[0]))}: t has non-finite values")
    dt = np.diff(T, axis=1)
    if np.any(dt <= 0):
        r, k = np.argwhere(dt <= 0)[0]
        kind = "duplicated" if dt[r, k] == 0 else "non-monotonic (going backwards)"
        raise SmoothingError(f"{where}{_label(track, int(r) if m > 1 else None)}: {kind} "
                             f"timestamps at index {k + 1} (t={T[r, k]:.6g} then "
                             f"{T[r, k + 1]:.6g} s); t must be strictly increasing")
    if not np.all(np.isfinite(X)):
        r, k = np.argwhere(~np.isfinite(X).all(axis=2))[0]
        nbad = int((~np.isfinite(X).all(axis=2)).sum())
        raise SmoothingError(f"{where}{_label(track, int(r) if m > 1 else None)}: {nbad} "
                             f"non-finite (NaN/inf) position(s), first at index {k} "
                             f"(t={T[r, k]:.6g} s); drop or interpolate them before smoothing")

    def restore(arr: np.ndarray) -> np.ndarray:
        return arr.reshape(x.shape)

    return T, X, restore


# ----------------------------------------------------------------------------------------------
# batched uniform resampling
# ----------------------------------------------------------------------------------------------

def _uniform_grid(T: np.ndarray):
    """Uniform grid per row with the same number of samples and span: ``(g0 (m,), h (m,))``."""
    g0 = T[:, 0]
    h = (T[:, -1] - T[:, 0]) / (T.shape[1] - 1)
    return g0, h


def _is_uniform(T: np.ndarray, h: np.ndarray) -> bool:
    G = T[:, :1] + h[:, None] * np.arange(T.shape[1])
    return bool(np.all(np.abs(G - T) <= 1e-9 * np.maximum(1.0, np.abs(T))))


def _to_grid(T: np.ndarray, X: np.ndarray, g0: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``X (m, n, d)`` from irregular ``T`` onto the uniform grids."""
    m, n = T.shape
    G = g0[:, None] + h[:, None] * np.arange(n)
    G[:, -1] = T[:, -1]
    Tn = T - T[:, :1]
    Gn = G - T[:, :1]
    K = float(Tn[:, -1].max()) * 2.0 + 1.0
    off = K * np.arange(m)[:, None]
    flat = (Tn + off).ravel()
    idx = np.searchsorted(flat, (Gn + off).ravel(), side="right") - 1
    row0 = np.repeat(np.arange(m) * n, n)
    idx = np.clip(idx, row0, row0 + n - 2)
    t0 = flat[idx]
    t1 = flat[idx + 1]
    w = ((Gn + off).ravel() - t0) / (t1 - t0)
    Xf = X.reshape(m * n, -1)
    out = Xf[idx] * (1 - w)[:, None] + Xf[idx + 1] * w[:, None]
    return out.reshape(X.shape)


def _from_grid(Y: np.ndarray, T: np.ndarray, g0: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``Y (m, n, d)`` given on the uniform grids back to ``T``."""
    m, n = T.shape
    pos = (T - g0[:, None]) / h[:, None]
    i = np.clip(np.floor(pos).astype(np.int64), 0, n - 2)
    w = np.clip(pos - i, 0.0, 1.0)[:, :, None]
    rows = np.arange(m)[:, None]
    return Y[rows, i] * (1 - w) + Y[rows, i + 1] * w



def _poly_trend(T: np.ndarray, X: np.ndarray, deg: int):
    """Least-squares polynomial of degree ``deg`` per row and axis, and its first two
    derivatives, evaluated at ``T``: three arrays shaped like ``X (m, n, d)``."""
    m, n, d = X.shape
    if deg < 0:
        z = np.zeros_like(X)
        return z, z, z
    deg = min(int(deg), n - 1)
    t0 = T[:, :1]
    sc = np.maximum(T[:, -1:] - t0, 1e-12)
    u = (T - t0) / sc                                    # (m, n) in [0, 1]
    V = u[:, :, None] ** np.arange(deg + 1)              # (m, n, k)
    A = np.einsum("mnk,mnl->mkl", V, V)
    b = np.einsum("mnk,mnd->mkd", V, X)
    c = np.linalg.solve(A, b)                            # (m, k, d)
    p0 = np.einsum("mnk,mkd->mnd", V, c)
    ks = np.arange(deg + 1)
    V1 = np.where(ks >= 1, ks * u[:, :, None] ** np.maximum(ks - 1, 0), 0.0) / sc[:, :, None]
    V2 = np.where(ks >= 2, ks * (ks - 1) * u[:, :, None] ** np.maximum(ks - 2, 0), 0.0) \
        / (sc[:, :, None] ** 2)
    p1 = np.einsum("mnk,mkd->mnd", V1, c)
    p2 = np.einsum("mnk,mkd->mnd", V2, c)
    return p0, p1, p2

def _groups(values: np.ndarray):
    """Row indices grouped by identical value (small number of groups expected)."""
    uniq, inv = np.unique(values, return_inverse=True)
    return [(u, np.nonzero(inv == k)[0]) for k, u in enumerate(uniq)]


# ----------------------------------------------------------------------------------------------
# Savitzky-Golay
# ----------------------------------------------------------------------------------------------

def savgol(t, x, *, window_s: float, polyorder: int, track=None):
    """Savitzky-Golay smoother on a uniform resampling of each segment.

    The smoother parameters have no defaults here: :func:`smooth` fills missing ones from
    the schema (``trajectory.savgol`` in ``lib/schemas/trajectory.json``), as for every
    smoother below.

    Parameters
    ----------
    t : ndarray, shape (n,) or (m, n)
        Sample times [s], strictly increasing per row.
    x : ndarray, shape (n,), (n, d), (m, n) or (m, n, d)
        Signal (e.g. positions [m]).
    window_s : float
        Window length [s]; converted per track to the nearest odd number of samples of the
        resampled grid (at least ``polyorder + 2``).
    polyorder : int
        Order of the local polynomial (2 or 3 usual).
    track : label or sequence of labels, optional
        Track id(s) used in error messages.

    Returns
    -------
    x_s, v, a : ndarray, same shape as ``x``
        Smoothed signal, first and second time derivatives (x/s, x/s^2).

    Raises
    ------
    SmoothingError
        Bad input, ``window_s`` longer than the segment, or a window not longer than
        ``polyorder``.
    """
    if not np.isfinite(window_s) or window_s <= 0:
        raise SmoothingError(f"savgol: window_s={window_s!r} must be a positive number of seconds")
    polyorder = int(polyorder)
    if polyorder < 0:
        raise SmoothingError(f"savgol: polyorder={polyorder} must be >= 0")
    T, X, restore = _prepare(t, x, track, method="savgol")
    m, n = T.shape
    g0, h = _uniform_grid(T)
    span = T[:, -1] - T[:, 0]
    too_long = window_s > span + h * 0.5
    if np.any(too_long):
        r = int(np.nonzero(too_long)[0][0])
        raise SmoothingError(f"savgol: {_label(track, r if m > 1 else None)}: window_s="
                             f"{window_s} s is longer than the segment ({span[r]:.3g} s, {n} "
                             f"samples); shorten trajectory params window_s or skip the segment")
    w = np.round(window_s / h).astype(np.int64)
    w = np.where(w % 2 == 0, w + 1, w)
    w = np.minimum(w, n if n % 2 == 1 else n - 1)
    if np.any(w <= polyorder):
        r = int(np.nonzero(w <= polyorder)[0][0])
        raise SmoothingError(f"savgol: {_label(track, r if m > 1 else None)}: window of {w[r]} "
                             f"samples (window_s={window_s} s at dt={h[r]:.3g} s) must be longer "
                             f"than polyorder={polyorder}")
    U = X if _is_uniform(T, h) else _to_grid(T, X, g0, h)
    out = [np.empty_like(U) for _ in range(3)]
    for wl, rows in _groups(w):
        seg = U[rows]
        for k in range(3):
            if k > polyorder:
                out[k][rows] = 0.0
                continue
            y = signal.savgol_filter(seg, int(wl), polyorder, deriv=k, delta=1.0, axis=1,
                                     mode="interp")
            out[k][rows] = y / (h[rows, None, None] ** k)
    if U is not X:
        out = [_from_grid(o, T, g0, h) for o in out]
    return tuple(restore(o) for o in out)


# ----------------------------------------------------------------------------------------------
# smoothing spline
# ----------------------------------------------------------------------------------------------

def _trapezoid_weights(t: np.ndarray) -> np.ndarray:
    dt = np.diff(t)
    w = np.empty_like(t)
    w[0] = dt[0] / 2
    w[-1] = dt[-1] / 2
    w[1:-1] = (dt[:-1] + dt[1:]) / 2
    return w


def spline(t, x, *, lam: float | None, detrend: int, track=None):
    """Cubic smoothing spline (``scipy.interpolate.make_smoothing_spline``).

    Parameters
    ----------
    t, x, track
        As for :func:`savgol`.
    lam : float or None
        Regularisation [s^4] with trapezoidal weights (see module docstring; equivalent cut-off
        ``1 / (2 pi lam**0.25)`` Hz); ``None`` = generalised cross-validation per track/axis.
    detrend : int
        Degree of a least-squares polynomial removed per segment before the fit and added back
        (with its derivatives) after; ``-1`` = none. The natural spline forces ``a = 0`` at both
        ends of the segment; removing a quadratic trend first stops that from pulling the
        acceleration of a braking vehicle towards zero at the segment ends.

    Returns
    -------
    x_s, v, a : ndarray, same shape as ``x``
        Spline values and its first and second derivatives at ``t``.

    Notes
    -----
    Tracks whose time bases are identical up to an offset are fitted in one call (batched
    right-hand sides); otherwise one call per track.
    """
    if lam is not None and (not np.isfinite(lam) or lam < 0):
        raise SmoothingError(f"spline: lam={lam!r} must be >= 0 (s^4) or null for GCV")
    T, X, restore = _prepare(t, x, track, min_samples=5, method="spline")
    m, n, d = X.shape
    trend = _poly_trend(T, X, int(detrend))
    X = X - trend[0]
    out = [np.empty_like(X) for _ in range(3)]
    Tr = T - T[:, :1]
    keys = np.round(Tr / max(float(np.median(np.diff(Tr, axis=1))), 1e-12) * 1e6).astype(np.int64)
    # group rows with the same relative time base
    _, first, inv = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inv = np.asarray(inv).ravel()
    for g, r0 in enumerate(first):
        rows = np.nonzero(inv == g)[0]
        tt = Tr[r0]
        w = _trapezoid_weights(tt)
        w = w / w.mean()                       # scipy's data term: sum w_i r_i^2
        lam_s = None if lam is None else lam / float(np.mean(np.diff(tt)))
        Y = np.moveaxis(X[rows], 0, 1).reshape(n, -1)     # (n, len(rows)*d)
        try:
            spl = make_smoothing_spline(tt, Y, w=w, lam=lam_s)
        except ValueError as exc:
            raise SmoothingError(f"spline: {_label(track, int(r0) if m > 1 else None)}: "
                                 f"{exc}") from exc
        for k in range(3):
            val = spl(Tr[r0], nu=k) if k else spl(Tr[r0])
            out[k][rows] = np.moveaxis(val.reshape(n, len(rows), d), 1, 0)
    return tuple(restore(o + tr) for o, tr in zip(out, trend))


# ----------------------------------------------------------------------------------------------
# zero-phase Butterworth
# ----------------------------------------------------------------------------------------------

_PADTYPES = ("odd", "even", "constant", "none", None)


def butterworth(t, x, *, cutoff_hz: float, order: int, padtype: str | None,
                padlen_s: float | None, detrend: int, track=None):
    """Zero-phase Butterworth low-pass (``butter(output='sos')`` + ``sosfiltfilt``).

    Parameters
    ----------
    t, x, track
        As for :func:`savgol`.
    cutoff_hz : float
        -3 dB cut-off of the single pass [Hz] (the forward-backward pass attenuates it to
        -6 dB); must be below the Nyquist frequency ``1 / (2 dt)`` of the resampled segment.
    order : int
        Filter order of the single pass.
    padtype : {'odd', 'even', 'constant', 'none'}
        Edge extension of ``sosfiltfilt``; ``odd`` (point reflection) continues a linear trend,
        which suits positions of moving vehicles.
    padlen_s : float or None
        Extension length [s]; ``None`` = one cut-off period ``1 / cutoff_hz``; capped at the
        segment length minus one sample.
    detrend : int
        Degree of a least-squares polynomial removed per segment before filtering and added
        back (with its exact derivatives) after; ``-1`` = none. With ``2`` the edge extension
        only has to continue the residual, which removes most edge transients in ``a``.

    Returns
    -------
    x_s, v, a : ndarray, same shape as ``x``
        Filtered signal and its first and second derivatives (central differences on the
        uniform grid, interpolated back to ``t``).
    """
    if not np.isfinite(cutoff_hz) or cutoff_hz <= 0:
        raise SmoothingError(f"butterworth: cutoff_hz={cutoff_hz!r} must be a positive frequency in Hz")
    order = int(order)
    if order < 1:
        raise SmoothingError(f"butterworth: order={order} must be >= 1")
    if padtype not in _PADTYPES:
        raise SmoothingError(f"butterworth: padtype={padtype!r} must be one of odd, even, constant, none")
    if padlen_s is not None and (not np.isfinite(padlen_s) or padlen_s < 0):
        raise SmoothingError(f"butterworth: padlen_s={padlen_s!r} must be >= 0 s or null")
    T, X, restore = _prepare(t, x, track, method="butterworth")
    m, n = T.shape
    g0, h = _uniform_grid(T)
    nyq = 0.5 / h
    bad = cutoff_hz >= nyq
    if np.any(bad):
        r = int(np.nonzero(bad)[0][0])
        raise SmoothingError(f"butterworth: {_label(track, r if m > 1 else None)}: cutoff_hz="
                             f"{cutoff_hz} Hz is at or above the Nyquist frequency "
                             f"{nyq[r]:.4g} Hz of the segment (dt={h[r]:.4g} s)")
    trend = _poly_trend(T, X, int(detrend))
    X = X - trend[0]
    U = X if _is_uniform(T, h) else _to_grid(T, X, g0, h)
    Wn = cutoff_hz / nyq
    # group rows with equal normalised cut-off (quantised to 1e-4 relative)
    keys = np.round(np.log(Wn) * 1e4).astype(np.int64)
    out = [np.empty_like(U) for _ in range(3)]
    plen_s = (1.0 / cutoff_hz) if padlen_s is None else padlen_s
    pt = None if padtype in (None, "none") else padtype
    for key, rows in _groups(keys):
        wn = float(np.exp(key / 1e4))
        sos = signal.butter(order, min(wn, 0.999999), btype="low", output="sos")
        hh = float(np.median(h[rows]))
        padlen = 0 if pt is None else int(min(n - 1, round(plen_s / hh)))
        y = signal.sosfiltfilt(sos, U[rows], axis=1, padtype=pt, padlen=padlen)
        v = np.gradient(y, axis=1, edge_order=2) / h[rows, None, None]
        a = np.gradient(v, axis=1, edge_order=2) / h[rows, None, None]
        out[0][rows], out[1][rows], out[2][rows] = y, v, a
    if U is not X:
        out = [_from_grid(o, T, g0, h) for o in out]
    return tuple(restore(o + tr) for o, tr in zip(out, trend))


# ----------------------------------------------------------------------------------------------
# Rauch-Tung-Striebel, constant acceleration
# ----------------------------------------------------------------------------------------------

def _scalar_update(x: tuple, P: tuple, j: int, r, y) -> tuple[tuple, tuple]:
    """Kalman update of the constant-acceleration state by a scalar measurement of one of its
    components.

    Parameters
    ----------
    x : (x0, x1, x2)
        State: position (m), speed (m/s), acceleration (m/s^2), arrays (B,).
    P : (p00, p01, p02, p11, p12, p22)
        Upper triangle of the state covariance (SI units squared).
    j : int
        The measured component (0 position, 1 speed, 2 acceleration).
    r : float or array (B,)
        Measurement variance.
    y : array (B,)
        Innovation: measurement minus ``x[j]``.

    Returns
    -------
    x, P
        Updated state and covariance (``K = P e_j / S``, ``S = P_jj + r``, ``x + K y``,
        ``P - K K^T S``).
    """
    x0, x1, x2 = x
    p00, p01, p02, p11, p12, p22 = P
    c0, c1, c2 = ((p00, p01, p02), (p01, p11, p12), (p02, p12, p22))[j]
    S = (c0, c1, c2)[j] + r
    k0, k1, k2 = c0 / S, c1 / S, c2 / S
    return ((x0 + k0 * y, x1 + k1 * y, x2 + k2 * y),
            (p00 - k0 * k0 * S, p01 - k0 * k1 * S, p02 - k0 * k2 * S,
             p11 - k1 * k1 * S, p12 - k1 * k2 * S, p22 - k2 * k2 * S))


def rts(t, x, *, jerk_ms3: float, meas_sigma_m, init_v_sigma: float, init_a_sigma: float,
        robust_jerk: float, robust_meas: float, robust_iter: int, zupt_speed_ms: float,
        zupt_window_s: float, robust_window_s: float, track=None, chunk: int = 4096):
    """Kalman filter + Rauch-Tung-Striebel smoother, constant-acceleration model per axis.

    Parameters
    ----------
    t, x, track
        As for :func:`savgol`.
    jerk_ms3 : float
        Standard deviation of the white-noise jerk [m/s^3]; spectral density
        ``q = jerk_ms3**2 * 1 s`` [m^2/s^5]. Larger = follows faster changes, noisier.
    meas_sigma_m : float
        Measurement noise standard deviation [m] of the positions.
    init_v_sigma, init_a_sigma : float
        Prior standard deviations of the initial speed [m/s] and acceleration [m/s^2] (the
        initial speed mean is the slope over the first 0.5 s; initial acceleration 0).
    robust_jerk : float
        Scale ``c`` of a heavy-tailed (Cauchy / Student-t like) prior on the jerk, in standard
        deviations of the nominal model (``0`` = plain Gaussian RTS). Acceleration steps much
        larger than ``c`` sigma (braking onset, the stop) are allowed almost for free while
        small wiggles stay penalised quadratically, so piecewise-constant deceleration is
        recovered with sharp steps instead of the linear smoothers' ramps. Implemented by
        iteratively reweighted RTS: the process noise of step ``k`` is scaled by
        ``1 + (r_k / c)**2`` with ``r_k = (a_k - a_{k-1}) / sqrt(q dt_k)`` from the previous
        pass.
    robust_meas : float
        Huber threshold on the position residuals in units of ``meas_sigma_m`` (``0`` = off):
        outlying detections get a proportionally larger measurement variance.
        ``meas_sigma_m`` may also be an array broadcastable to ``x`` (per-sample noise, e.g.
        from the calibration's Jacobian: far points are noisier).
    robust_iter : int
        Number of reweighting passes (``0`` = plain RTS; 6-10 usual when a threshold is set).
    robust_window_s : float
        Coarse-to-fine jerk test [s] (``0`` = off): in the first half of the passes ``r_k`` is
        the largest of the single-step ratio and the ratios across windows of 2, 4, 8, ...
        samples up to ``robust_window_s`` (see :func:`_jerk_residual`); the later passes use
        the single-step ratio. At low signal-to-noise the Gaussian first pass spreads a step
        of the acceleration into a ramp whose per-sample change is within the noise, and the
        single-step reweighting then stays on that ramp (a local minimum of the heavy-tailed
        objective); the wider windows see the ramp and free the step.
    zupt_speed_ms, zupt_window_s : float
        Zero-velocity update (as in inertial navigation): a sample is "standing" when the
        raw positions' means over ``[t - w, t]`` and ``[t, t + w]`` (``w = zupt_window_s``)
        differ by less than ``zupt_speed_ms`` [m/s] x their time separation, and so is every
        sample within ``w`` of it (erosion, so the flag does not leak into the end of the
        braking); so is, after each robust pass, every sample whose smoothed velocity points
        backwards along the last direction of travel (vehicles do not reverse here). Standing
        samples get the extra measurements speed 0 (sd 0.02 m/s) and acceleration 0 (sd
        0.05 m/s^2). Stops the constant-acceleration model overshooting into reverse after a
        stop. ``0`` disables it.
    chunk : int
        Rows (track x axis) processed together (memory bound).

    Returns
    -------
    x_s, v, a : ndarray, same shape as ``x``
        Smoothed position, speed and acceleration states.
    """
    for key, val in (("jerk_ms3", jerk_ms3), ("init_v_sigma", init_v_sigma),
                     ("init_a_sigma", init_a_sigma)):
        if val is None or not np.isfinite(val) or val <= 0:
            raise SmoothingError(f"rts: {key}={val!r} must be a positive number")
    for key, val in (("robust_jerk", robust_jerk), ("robust_meas", robust_meas),
                     ("robust_iter", robust_iter), ("robust_window_s", robust_window_s)):
        if val is None or not np.isfinite(val) or val < 0:
            raise SmoothingError(f"rts: {key}={val!r} must be >= 0")
    ms = np.asarray(meas_sigma_m if meas_sigma_m is not None else np.nan, dtype=float)
    if not np.all(np.isfinite(ms)) or np.any(ms <= 0):
        raise SmoothingError(f"rts: meas_sigma_m must be positive (m), got {meas_sigma_m!r}")
    T, X, restore = _prepare(t, x, track, method="rts")
    m, n, d = X.shape
    try:
        MS = np.broadcast_to(ms.reshape(ms.shape) if ms.ndim else ms, np.asarray(x).shape)
    except ValueError:
        raise SmoothingError(f"rts: meas_sigma_m of shape {ms.shape} does not broadcast to x "
                             f"{np.asarray(x).shape}") from None
    MS = np.moveaxis(np.asarray(MS, float).reshape(m, n, d), 2, 1).reshape(m * d, n)
    # rows = (track, axis)
    Sb = None
    if zupt_speed_ms > 0:
        Sb = np.repeat(stationary_mask(T, X, zupt_window_s, zupt_speed_ms), d, axis=0)
    Tb = np.repeat(T, d, axis=0)                       # (m*d, n)
    Z = np.moveaxis(X, 2, 1).reshape(m * d, n)         # (m*d, n)
    out = np.empty((m * d, n, 3))
    q = float(jerk_ms3) ** 2
    chunk = max(d, (int(chunk) // d) * d)
    for s0 in range(0, m * d, chunk):
        sl = slice(s0, min(s0 + chunk, m * d))
        Ts, Zs = Tb[sl], Z[sl]
        qk = np.full((Zs.shape[0], n), q)
        R = MS[sl] ** 2
        Rk = R.copy()
        still = Sb[sl] if Sb is not None else None
        xs = _rts_rows(Ts, Zs, qk, Rk, init_v_sigma, init_a_sigma, still)
        iters = int(robust_iter) if (robust_jerk > 0 or robust_meas > 0) else 0
        dts = np.diff(Ts, axis=1)
        # coarse-to-fine window in samples (1 = consecutive samples only)
        max_h = (max(2, int(round(robust_window_s / float(np.median(dts)))))
                 if robust_window_s > 0 and dts.size else 1)
        for it in range(iters):
            if robust_jerk > 0:
                # coarse to fine: wide windows in the first passes find ramps that hide a
                # step, the later passes (consecutive samples) make the step sharp again
                r = _jerk_residual(Ts, dts, xs[:, :, 2], q, max_h if it < iters // 2 else 1)
                qk[:, 1:] = q * np.minimum(1.0 + (r / robust_jerk) ** 2, ROBUST_CAP)
            if robust_meas > 0:
                r = np.abs(Zs - xs[:, :, 0]) / np.sqrt(R)
                Rk = R * np.maximum(1.0, r / robust_meas)
            if zupt_speed_ms > 0:
                # a vehicle does not reverse: samples moving backwards along the last
                # direction of travel in the previous pass are standing too
                rev = np.repeat(_standing(xs[:, :, 1].reshape(-1, d, n), -0.02), d, axis=0)
                still = rev if Sb is None else (Sb[sl] | rev)
            xs = _rts_rows(Ts, Zs, qk, Rk, init_v_sigma, init_a_sigma, still)
        out[sl] = xs
    res = out.reshape(m, d, n, 3)
    return tuple(restore(np.moveaxis(res[..., k], 1, 2)) for k in range(3))


def _jerk_residual(T: np.ndarray, dts: np.ndarray, a: np.ndarray, q: float,
                   max_h: int = 1) -> np.ndarray:
    """Normalised change of the acceleration at each step ``k -> k+1`` (rows x (n-1)).

    ``r_k = |a_{k+1} - a_k| / sqrt(q dt_k)`` (``dts = diff(T)``); with ``max_h >= 2`` also the
    change across wider windows around the step, ``|a_{k+h} - a_{k+1-h}| / sqrt(q (t_{k+h} -
    t_{k+1-h}))`` for ``h = 2, 4, 8, ... <= max_h`` samples, and the largest is kept. Under the
    nominal (Gaussian) model each ratio is N(0, 1); a step of the acceleration that the
    previous pass spread into a ramp shows up at the wider scales, so the next pass may put it
    back into one step (the single-step ratio alone cannot see a ramp whose per-sample change
    is within the noise, and the reweighting then stays stuck on the ramp).
    """
    r = np.abs(np.diff(a, axis=1)) / np.sqrt(q * dts)
    n = a.shape[1]
    if max_h < 2 or n < 4:
        return r
    k = np.arange(n - 1)
    h = 2
    while h <= max_h and 2 * h - 1 <= n:
        hi = np.minimum(k + h, n - 1)
        lo = np.maximum(k + 1 - h, 0)
        span = np.maximum(T[:, hi] - T[:, lo], 1e-9)
        r = np.maximum(r, np.abs(a[:, hi] - a[:, lo]) / np.sqrt(q * span))
        h *= 2
    return r


#: Largest process-noise scale of the robust RTS (numerical safeguard; a step of the
#: acceleration then spreads over a few frames at most).
ROBUST_CAP = 1e5
ZUPT_SIGMA_V = 0.02   # m/s
ZUPT_SIGMA_A = 0.05   # m/s^2


def _standing(V: np.ndarray, speed_ms: float, moving_ms: float = 1.0) -> np.ndarray:
    """``(m, n)`` bool from velocities ``V (m, d, n)``: velocity along the last direction of
    travel (direction of the latest sample faster than ``moving_ms``) below ``speed_ms``."""
    sp = np.sqrt((V ** 2).sum(1))                                    # (m, n)
    moving = sp > moving_ms
    idx = np.where(moving, np.arange(V.shape[2])[None, :], -1)
    idx = np.maximum.accumulate(idx, axis=1)
    first = np.argmax(moving, axis=1)
    has = moving.any(axis=1)
    idx = np.where(idx < 0, first[:, None], idx)
    rows = np.arange(V.shape[0])[:, None]
    U = V[rows, :, idx]                                              # (m, n, d)
    U = U / np.maximum(np.linalg.norm(U, axis=-1, keepdims=True), 1e-12)
    along = (np.moveaxis(V, 1, 2) * U).sum(-1)
    return np.where(has[:, None], along < speed_ms, sp < speed_ms)


def stationary_mask(T: np.ndarray, X: np.ndarray, window_s: float, speed_ms: float) -> np.ndarray:
    """``(m, n)`` bool: the mean raw position over ``[t-w, t]`` and over ``[t, t+w]`` moved
    slower than ``speed_ms`` (at least 3 samples in each window)."""
    m, n, d = X.shape
    Tn = T - T[:, :1]
    K = float(Tn[:, -1].max()) * 2.0 + 10.0 * window_s + 1.0
    off = K * np.arange(m)[:, None]
    flat = (Tn + off).ravel()
    lo = np.searchsorted(flat, (Tn - window_s + off).ravel(), side="left").reshape(m, n)
    hi = np.searchsorted(flat, (Tn + window_s + off).ravel(), side="right").reshape(m, n)
    mid = (np.arange(m)[:, None] * n + np.arange(n)[None, :])
    lo = np.maximum(lo, (np.arange(m) * n)[:, None])
    hi = np.minimum(hi, (np.arange(m) * n + n)[:, None])
    cx = np.concatenate([np.zeros((1, d)), np.cumsum(X.reshape(m * n, d), axis=0)])
    ct = np.concatenate([[0.0], np.cumsum(Tn.ravel())])
    nb = mid + 1 - lo
    na = hi - mid
    mb = (cx[mid + 1] - cx[lo]) / np.maximum(nb, 1)[..., None]
    ma = (cx[hi] - cx[mid]) / np.maximum(na, 1)[..., None]
    tb = (ct[mid + 1] - ct[lo]) / np.maximum(nb, 1)
    ta = (ct[hi] - ct[mid]) / np.maximum(na, 1)
    sep = ta - tb
    disp = np.sqrt(((ma - mb) ** 2).sum(-1))
    ok = (nb >= 3) & (na >= 3) & (sep > 0)
    flag = ok & (disp < speed_ms * np.where(sep > 0, sep, 1.0))
    # erosion by the window: standing only if every sample within w is standing
    fl = flag.ravel().astype(np.int64)
    cf = np.concatenate([[0], np.cumsum(fl)])
    cnt = cf[hi.ravel()] - cf[lo.ravel()]
    full = (hi - lo).ravel()
    return (flag.ravel() & (cnt == full)).reshape(m, n)


def _rts_rows(T: np.ndarray, Z: np.ndarray, q: np.ndarray, R: np.ndarray, sv: float, sa: float,
              still: np.ndarray | None = None):
    """One Kalman + RTS pass; ``q (B, n)`` process noise density of the step *into* sample k,
    ``R (B, n)`` measurement variance per sample, ``still (B, n)`` zero-velocity updates.
    Returns smoothed states ``(B, n, 3)`` (position, velocity, acceleration).

    The 3x3 algebra is written out element-wise on ``(B,)`` arrays (symmetric covariances as
    their six entries): one vectorised step per time index over all rows."""
    B, n = Z.shape
    dt = np.diff(T, axis=1)
    k = np.clip(np.searchsorted(T[0] - T[0, 0], 0.5), 1, n - 1)
    x0 = Z[:, 0].copy()
    x1 = (Z[:, k] - Z[:, 0]) / (T[:, k] - T[:, 0])
    x2 = np.zeros(B)
    p00, p01, p02 = R[:, 0].copy(), np.zeros(B), np.zeros(B)
    p11, p12, p22 = np.full(B, sv ** 2), np.zeros(B), np.full(B, sa ** 2)
    XF = np.empty((n, 3, B))
    PF = np.empty((n, 6, B))
    XP = np.empty((n, 3, B))
    PP = np.empty((n, 6, B))
    zv = ZUPT_SIGMA_V ** 2
    za = ZUPT_SIGMA_A ** 2
    for i in range(n):
        if i > 0:
            d = dt[:, i - 1]
            h = 0.5 * d * d
            qq = q[:, i]
            x0 = x0 + d * x1 + h * x2
            x1 = x1 + d * x2
            a00 = p00 + d * p01 + h * p02
            a01 = p01 + d * p11 + h * p12
            a02 = p02 + d * p12 + h * p22
            a11 = p11 + d * p12
            a12 = p12 + d * p22
            d2 = d * d
            d3 = d2 * d
            p00 = a00 + d * a01 + h * a02 + qq * d3 * d2 / 20
            p01 = a01 + d * a02 + qq * d2 * d2 / 8
            p02 = a02 + qq * d3 / 6
            p11 = a11 + d * a12 + qq * d3 / 3
            p12 = a12 + qq * d2 / 2
            p22 = p22 + qq * d
        XP[i, 0], XP[i, 1], XP[i, 2] = x0, x1, x2
        P = (p00, p01, p02, p11, p12, p22)
        PP[i] = P
        # position measurement
        (x0, x1, x2), P = _scalar_update((x0, x1, x2), P, 0, R[:, i], Z[:, i] - x0)
        if still is not None and still[:, i].any():
            sel = still[:, i]
            # velocity = 0, then acceleration = 0
            N, Q = _scalar_update((x0, x1, x2), P, 1, zv, -x1)
            N, Q = _scalar_update(N, Q, 2, za, -N[2])
            x0, x1, x2 = (np.where(sel, a, b) for a, b in zip(N, (x0, x1, x2)))
            P = tuple(np.where(sel, a, b) for a, b in zip(Q, P))
        XF[i, 0], XF[i, 1], XF[i, 2] = x0, x1, x2
        PF[i] = P
        p00, p01, p02, p11, p12, p22 = P
    XS = np.empty_like(XF)
    XS[-1] = XF[-1]
    for i in range(n - 2, -1, -1):
        d = dt[:, i]
        h = 0.5 * d * d
        e0, e1, e2 = XS[i + 1] - XP[i + 1]
        a, b, c, dd, e, f = PP[i + 1]
        # w = inv(Pp) e  (adjugate of the symmetric matrix)
        A = dd * f - e * e
        Bc = c * e - b * f
        C = b * e - c * dd
        D = a * f - c * c
        E = b * c - a * e
        Fm = a * dd - b * b
        det = a * A + b * Bc + c * C
        w0 = (A * e0 + Bc * e1 + C * e2) / det
        w1 = (Bc * e0 + D * e1 + E * e2) / det
        w2 = (C * e0 + E * e1 + Fm * e2) / det
        # u = F^T w
        u0, u1, u2 = w0, d * w0 + w1, h * w0 + d * w1 + w2
        f00, f01, f02, f11, f12, f22 = PF[i]
        XS[i, 0] = XF[i, 0] + f00 * u0 + f01 * u1 + f02 * u2
        XS[i, 1] = XF[i, 1] + f01 * u0 + f11 * u1 + f12 * u2
        XS[i, 2] = XF[i, 2] + f02 * u0 + f12 * u1 + f22 * u2
    return np.transpose(XS, (2, 0, 1))


# ----------------------------------------------------------------------------------------------
# dispatch, segments
# ----------------------------------------------------------------------------------------------

SMOOTHERS: dict[str, Callable] = {"savgol": savgol, "spline": spline,
                                  "butterworth": butterworth, "rts": rts}


def check_params(method: str, params: Mapping[str, Any] | None) -> dict:
    """Validate the method name and fill missing parameters with the schema defaults of
    ``trajectory.<method>`` (:func:`lib.params.defaults`); unknown keys are errors."""
    from .params import defaults

    if method not in SMOOTHERS:
        raise SmoothingError(f"trajectory.smoother: unknown smoother {method!r}; "
                             f"choose one of {', '.join(METHODS)}")
    p = defaults("trajectory", method)
    for k, v in dict(params or {}).items():
        if k not in p:
            raise SmoothingError(f"trajectory.{method}.{k}: unknown parameter of smoother "
                                 f"{method!r}; known: {', '.join(p)}")
        p[k] = v
    return p


def smooth(t, x, method: str = "butterworth", track=None, **params):
    """Dispatch to a smoother by name: ``smooth(t, x, 'rts', jerk_ms3=2) -> (x_s, v, a)``."""
    p = check_params(method, params)
    return SMOOTHERS[method](t, x, track=track, **p)


def split_segments(t, alpha: float = 5.0, min_gap_s: float = 0.0) -> np.ndarray:
    """Segment index per sample: a new segment starts where
    ``dt > max(alpha * median(dt), min_gap_s)``.

    Parameters
    ----------
    t : ndarray, shape (n,)
        Strictly increasing times [s].
    alpha : float
        Gap factor (default 5).
    min_gap_s : float
        Gaps up to this long (s) never split (short misses of a detector, bridged by the
        smoother's motion model).

    Returns
    -------
    ndarray of int64, shape (n,)
        0, 0, ..., 1, 1, ... (segment number of each sample).
    """
    t = np.asarray(t, dtype=float)
    if t.size < 2:
        return np.zeros(t.size, dtype=np.int64)
    dt = np.diff(t)
    med = np.median(dt)
    cut = dt > max(alpha * med, float(min_gap_s))
    return np.concatenate([[0], np.cumsum(cut)]).astype(np.int64)


def min_samples(method: str, params: Mapping[str, Any], dt: float) -> int:
    """Fewest samples a segment needs for ``method`` with ``params`` at sample spacing ``dt``."""
    p = check_params(method, params)
    if method == "savgol":
        w = int(round(p["window_s"] / dt))
        w = w + 1 if w % 2 == 0 else w
        return max(MIN_SAMPLES, w, int(p["polyorder"]) + 2)
    if method == "spline":
        return 5
    if method == "butterworth":
        return max(MIN_SAMPLES, 2 * int(p["order"]) + 2)
    return MIN_SAMPLES


def smooth_track(t, x, method: str = "butterworth", params: Mapping[str, Any] | None = None,
                 alpha: float = 5.0, track=None, segments: np.ndarray | None = None):
    """Smooth one track segment by segment (never across a gap).

    Parameters
    ----------
    t : ndarray, shape (n,)
        Times [s], strictly increasing.
    x : ndarray, shape (n,) or (n, d)
        Positions [m].
    method, params
        Smoother name and its parameters (defaults filled in).
    alpha : float
        Gap factor for :func:`split_segments` (ignored when ``segments`` is given).
    track : label, optional
        Track id for messages.
    segments : ndarray of int, shape (n,), optional
        Precomputed segment ids.

    Returns
    -------
    x_s, v, a : ndarray, same shape as ``x``
        NaN for samples of skipped segments.
    segments : ndarray of int64, shape (n,)
        Segment id of each sample.

    Warns
    -----
    SegmentSkipped
        For each segment shorter than the smoother needs (names the track and segment).
    """
    p = check_params(method, params)
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    seg = split_segments(t, alpha) if segments is None else np.asarray(segments)
    outs = [np.full(x.shape, np.nan) for _ in range(3)]
    for s in np.unique(seg):
        idx = np.nonzero(seg == s)[0]
        ts = t[idx]
        n = idx.size
        dtm = float(np.median(np.diff(ts))) if n > 1 else np.nan
        need = min_samples(method, p, dtm) if n > 1 else MIN_SAMPLES
        span = ts[-1] - ts[0] if n > 1 else 0.0
        short = n < need or (method == "savgol" and p["window_s"] > span + 0.5 * dtm)
        if short:
            why = (f"{n} sample(s) over {span:.3g} s; {method} needs at least {need}"
                   + (f" and window_s={p['window_s']} s" if method == "savgol" else ""))
            warnings.warn(f"{_label(track)} segment {int(s)} skipped: {why}", SegmentSkipped,
                          stacklevel=2)
            continue
        ps = p
        if method == "rts" and np.ndim(p["meas_sigma_m"]) > 0 and np.shape(p["meas_sigma_m"])[0] == len(t):
            ps = {**p, "meas_sigma_m": np.asarray(p["meas_sigma_m"])[idx]}
        res = SMOOTHERS[method](ts, x[idx], track=f"{track} segment {int(s)}"
                                if track is not None else f"segment {int(s)}", **ps)
        for o, r in zip(outs, res):
            o[idx] = r
    return outs[0], outs[1], outs[2], seg

"""Braking-to-stop events in kinematics, and the per-event quantities of the braking study.

Input: the ``<clip>.kinematics.parquet`` tables of a crossing (columns ``track_id, t, frame,
segment, x, y, s, v, a, heading, matched, ...``; SI units, ``a`` signed along travel so that
braking is negative). Output: one row per accepted braking-to-stop manoeuvre
(:func:`detect_events`) and one row per rejected candidate with the reason.

Definitions (all thresholds are params keys of the ``events`` section; see params/README.md)
-------------------------------------------------------------------------------------------
candidate
    Within one track, the smoothed speed ``v`` rises above ``v_min_ms`` and later falls below
    ``v_stop_ms``. Each such fall is one candidate (a track may hold several stops).
onset ``t_onset`` and stop ``t_stop`` (``phase.method: fit``, the default)
    The start of the deceleration build-up and the standstill of a physical stop model
    (cruise, build-up, constant deceleration, release, standstill; :mod:`lib.phase`) fitted
    to the candidate's *raw* along-track positions (:func:`along_track_raw`) over
    :func:`fit_window`, weighted by their noise (:func:`noise_model`): independent box noise,
    a slowly drifting box error and the calibration's error, which all samples share
    (generalised least squares, :func:`lib.phase.error_whitener`). With ``phase.pooled``
    the build-up and release durations are pooled over the clip's stops (empirical Bayes,
    :func:`lib.phase.population`): each stop's figures are posterior means, with posterior
    standard deviations (``*_sd_*`` columns; :func:`lib.phase.posterior`, eq. 12: the fit's
    own uncertainty at each build-up / release plus their spread). Why not thresholds on the
    smoothed series: a smoother turns the step at the onset into an S-curve and rounds the
    kink at the standstill, so a threshold crossing leans one way (onset late, stop
    ``v_stop / D`` early) by an amount that depends on the bandwidth and the noise; the model
    has no threshold.
onset and stop (``phase.method: threshold``)
    ``t_stop``: the first time, after being above ``v_min_ms``, at which ``v`` falls below
    ``v_stop_ms`` (linear interpolation). ``t_onset``: the braking run is the stretch of
    samples with ``a <= -thr`` that contains the strongest deceleration of the fully
    developed phase (interruptions shorter than ``onset_hold_s`` bridged); ``t_onset`` is the
    interpolated down-crossing of ``a = -thr_on`` before it, ``thr_on = max(
    onset_threshold_ms2, onset_fraction * a_dev)`` with ``a_dev`` the developed deceleration
    (median of ``-a`` while ``v`` is between 80 % and 20 % of the highest speed before the
    stop). These limits are also the fit's starting values and window.
braking phase
    ``[t_onset, t_stop]``; ``duration_s = t_stop - t_onset``.
``v0_ms``
    Speed at onset (the model's cruise speed; threshold method: ``v(t_onset)``).
``mean_decel_ms2`` (the study's quantity)
    Mean deceleration over the braking phase, ``(v(t_onset) - v(t_stop)) / duration`` (with
    the model ``v(t_stop) = 0``). This equals the time average of ``-a`` over the phase
    (``integral a dt = delta v``) and, for a constant-deceleration stop, the deceleration
    itself; a build-up lowers it below the plateau level (``developed_decel_ms2``).
``mfdd_decel_ms2``
    Mean fully developed deceleration, UN ECE R13-H Annex 4:
    ``MFDD = (vb^2 - ve^2) / (25.92 (se - sb))`` with ``vb = 0.8 v0``, ``ve = 0.1 v0`` in km/h
    and ``sb, se`` the distances travelled (m) when ``vb`` and ``ve`` are reached. In SI units
    this is ``(vb^2 - ve^2) / (2 (se - sb))`` with speeds in m/s (``25.92 = 2 * 3.6^2``).
    ``sb``/``se`` are interpolated in ``s`` at the first crossings of ``vb``/``ve`` after onset.
    With the model, ``sb``/``se`` are the model's distances at those speeds (exact roots of
    its pieces), put on the track's path-length scale.
``peak_decel_ms2``
    ``max(-a)`` over the braking phase (the model's plateau level, threshold method: of the
    smoothed ``a``).
``onset_jerk_ms3``
    Rate at which deceleration builds up at the onset: minus the least-squares slope of the
    smoothed ``a`` over ``t_onset +/- jerk_window_s / 2`` (positive = braking harder), m/s^3.
``developed_decel_ms2``
    The model's plateau deceleration (threshold method: the median of ``-a`` while the speed
    is between 80 % and 20 % of the highest speed before the stop); ``onset_threshold_ms2``
    is the level of the threshold onset (the fit's starting value).
``braking_distance_m``
    ``s(t_stop) - s(t_onset)`` (the model's; to the standstill).
``heading_change_deg``
    Twice the angle between the chords of the first and second half (by distance) of the
    braking path, cut where ``v < heading_min_speed_ms``; for a constant-curvature turn this
    is the total heading change, and unlike sample headings it is insensitive to position
    noise of a nearly stopped vehicle.

Rejection reasons (``reason`` column of ``events.rejected.csv``; the first failing check wins,
``detail`` lists every failing check)
----------------------------------------------------------------------------------------------
``no_onset``        the speed fell without any deceleration reaching the threshold
``late_start``      braking was already under way when the track started, or the track starts
                    less than ``settle_s`` before onset (the study let the tracker settle 1 s)
``outside_region``  onset or stop position is outside the measurement region
``gap``             a segment change (time gap in the track) during the braking phase
``occlusion``       a run of unmatched (Kalman-only / occluded) samples longer than
                    ``max_unmatched_s`` during the braking phase
``turning``         heading change above ``max_heading_change_deg``
``fit``             the phase model could not be fitted (too few raw samples in its window), or
                    its onset or stop lies more than ``phase.max_shift_s`` (or a third of the
                    phase) from the smoothed series' (it fitted another manoeuvre)
``no_standstill``   the raw positions keep moving after the fitted standstill (a rolling
                    stop, not a stop)
``implausible``     mean deceleration above ``max_decel_ms2`` (beyond tyre grip)
``too_short``       braking phase shorter than ``min_duration_s``
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import pandas as pd

from . import paths, provenance
from .params import section_params, with_defaults
from .phase import PARTS

#: Columns of ``events.csv`` (in order).
EVENT_COLUMNS = [
    "event_id", "clip", "track_id", "t_onset_s", "t_stop_s", "duration_s", "frame_onset",
    "frame_stop", "v0_ms", "v0_kmh", "v_stop_ms", "braking_distance_m", "mean_decel_ms2",
    "mfdd_decel_ms2", "peak_decel_ms2", "developed_decel_ms2", "onset_threshold_ms2",
    "onset_jerk_ms3", "heading_change_deg",
    "tracked_before_onset_s", "x_onset_m", "y_onset_m", "x_stop_m", "y_stop_m",
    "mfdd_vb_ms", "mfdd_ve_ms", "mfdd_sb_m", "mfdd_se_m",
    "phase_model", "build_up_s", "release_s", "release_ratio", "fit_rms_m",
    "mean_decel_sd_ms2", "t_onset_sd_s", "t_stop_sd_s",
]
#: Quantities that carry a 95 % interval and an error budget (``events.intervals``).
UNCERTAIN_QUANTITIES = ("v0_ms", "mean_decel_ms2", "mfdd_decel_ms2", "braking_distance_m",
                        "duration_s")
#: Error sources of the budget: the phase fit's (calibration, boxes, timestamps) and the
#: pooled build-up's (:func:`lib.phase.robust_parts`).
ERROR_PARTS = PARTS + ("build_up",)
EVENT_COLUMNS += [f"{q}_{x}" for q in UNCERTAIN_QUANTITIES
                  for x in ("lo", "hi", *(f"sd_{p}" for p in ERROR_PARTS))]
#: The cruise check of ``v0_ms`` (:func:`cruise_part`, eq. 19): the smoothed speed before the
#: onset and the part of v0's sd it adds.
EVENT_COLUMNS += ["v0_pre_onset_ms", "v0_ms_sd_cruise"]
#: Columns of ``events.rejected.csv``.
REJECTED_COLUMNS = ["clip", "track_id", "t_onset_s", "t_stop_s", "v_max_ms", "reason", "detail"]

REASONS = ("no_onset", "late_start", "outside_region", "gap", "occlusion", "turning", "fit",
           "no_standstill", "implausible", "too_short")

REQUIRED_KINEMATICS = ["track_id", "t", "segment", "x", "y", "s", "v", "a", "heading"]


class EventsError(ValueError):
    """Bad input to the events stage; the message names the file and the params key."""


def section(prm: Mapping | None) -> dict:
    """The ``events`` params section with the schema defaults filled in, the ``phase`` block
    included (:func:`lib.params.section_params`)."""
    return section_params("events", prm)


# --------------------------------------------------------------------------------------------
# measurement region
# --------------------------------------------------------------------------------------------

def polygon_area(poly: np.ndarray) -> float:
    """Signed area (m^2) of a polygon given as (N, 2) vertices (shoelace formula)."""
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def validate_region(region: Any, source: str = "params") -> np.ndarray:
    """Check a measurement-region polygon and return it as an (N, 2) float array (m).

    Raises
    ------
    EventsError
        When the polygon is empty, has fewer than 3 vertices, non-finite vertices or zero area.
    """
    key = f"{source}: events.region"
    if region is None:
        raise EventsError(f"{key}: no measurement region given")
    arr = np.asarray(region, dtype=float) if len(region) else np.zeros((0, 2))
    if arr.size == 0:
        raise EventsError(f"{key}: the measurement region is empty; give a polygon of at least "
                          "3 [x, y] vertices in world metres (or null for the calibration hull)")
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise EventsError(f"{key}: expected a list of [x, y] vertices (world metres), got shape "
                          f"{arr.shape}")
    if len(arr) < 3:
        raise EventsError(f"{key}: the measurement region needs at least 3 vertices, got "
                          f"{len(arr)}")
    if not np.all(np.isfinite(arr)):
        raise EventsError(f"{key}: vertices must be finite numbers")
    if abs(polygon_area(arr)) < 1e-6:
        raise EventsError(f"{key}: the measurement region has zero area (collinear or repeated "
                          "vertices)")
    return arr


def points_in_polygon(xy: np.ndarray, poly: np.ndarray | None) -> np.ndarray:
    """Boolean mask of points (N, 2) inside ``poly`` (M, 2) (even-odd rule; ``None`` = all)."""
    xy = np.atleast_2d(np.asarray(xy, dtype=float))
    if poly is None:
        return np.ones(len(xy), dtype=bool)
    x, y = xy[:, 0][:, None], xy[:, 1][:, None]
    x1, y1 = poly[:, 0][None, :], poly[:, 1][None, :]
    x2, y2 = np.roll(poly[:, 0], -1)[None, :], np.roll(poly[:, 1], -1)[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        cond = (y1 > y) != (y2 > y)
        xint = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
        cross = cond & (x < xint)
    return (np.count_nonzero(cross, axis=1) % 2 == 1) & np.all(np.isfinite(xy), axis=1)


def calibration_hull_world(calibration_json: str | Path) -> np.ndarray | None:
    """The control-point convex hull (``hull_uv``) of ``calibration.json`` mapped to the world
    frame with ``H_image_to_world``: (N, 2) m, or ``None`` when unavailable."""
    p = Path(calibration_json)
    if not p.is_file():
        return None
    with open(p, encoding="utf-8") as f:
        cal = json.load(f)
    hull = cal.get("hull_uv")
    H = cal.get("H_image_to_world")
    if not hull or H is None:
        return None
    uv = np.asarray(hull, dtype=float)
    h = np.c_[uv, np.ones(len(uv))] @ np.asarray(H, dtype=float).T
    xy = h[:, :2] / h[:, 2:3]
    return xy if len(xy) >= 3 and abs(polygon_area(xy)) > 1e-6 else None


def resolve_region(events_params: Mapping, calibration_json: str | Path | None = None,
                   source: str = "params") -> tuple[np.ndarray | None, str]:
    """The measurement region to use and a sentence saying where it comes from.

    ``events.region`` given -> validated polygon (an empty list is an error, see
    :func:`validate_region`); ``null`` -> the calibration control-point hull in world
    coordinates when ``calibration.json`` has one, else no restriction (``None``).
    """
    region = section(events_params)["region"]
    if region is not None:
        return validate_region(region, source), "events.region from params"
    if calibration_json is not None:
        hull = calibration_hull_world(calibration_json)
        if hull is not None:
            return hull, "control-point hull of calibration.json (events.region is null)"
    return None, "no restriction (events.region is null and no calibration hull available)"


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------

def _cross_time(t0, t1, y0, y1, level):
    """Time at which the segment (t0, y0)-(t1, y1) crosses ``level`` (linear)."""
    if not (np.isfinite(y0) and np.isfinite(y1)) or y1 == y0:
        return float(t1)
    f = (level - y0) / (y1 - y0)
    return float(t0 + min(max(f, 0.0), 1.0) * (t1 - t0))


def _interp(tq, t, y):
    ok = np.isfinite(y)
    if ok.sum() < 2:
        return float("nan")
    return float(np.interp(tq, t[ok], y[ok]))


def _first_down_crossing(t, v, level, i0, i1):
    """Interpolated time of the first fall of ``v`` below ``level`` in samples i0..i1."""
    for i in range(max(i0, 1), i1 + 1):
        if v[i] < level <= v[i - 1]:
            return _cross_time(t[i - 1], t[i], v[i - 1], v[i], level)
    return float("nan")


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop_exclusive) index pairs of True runs."""
    m = np.r_[False, mask, False].astype(np.int8)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def find_candidates(v: np.ndarray, v_min: float, v_stop: float) -> list[tuple[int, int]]:
    """Stops of one track: ``(i_high, i_stop)`` with ``v[i_high] > v_min`` the last sample
    above ``v_min`` before ``v[i_stop] < v_stop`` (first such sample)."""
    out = []
    armed = False
    i_high = -1
    for i, vi in enumerate(v):
        if not np.isfinite(vi):
            continue
        if vi > v_min:
            armed, i_high = True, i
        elif armed and vi < v_stop:
            out.append((i_high, i))
            armed = False
    return out


# --------------------------------------------------------------------------------------------
# per-candidate analysis
# --------------------------------------------------------------------------------------------

def analyse_candidate(g: Mapping[str, np.ndarray], i_high: int, i_stop: int, w0: int,
                      prm: Mapping, region: np.ndarray | None,
                      sigma: np.ndarray | None = None, noise: Mapping | None = None
                      ) -> tuple[dict, list[tuple[str, str]]]:
    """Quantities and failed checks of one candidate stop.

    Parameters
    ----------
    g : mapping of column name -> array
        One track's samples sorted by time (``t, v, a, s, x, y, heading, segment, matched``;
        ``x_raw, y_raw`` for the phase-model fit).
    i_high, i_stop : int
        From :func:`find_candidates`.
    w0 : int
        First sample the onset search may reach (start of track or end of the previous stop).
    prm : mapping
        The ``events`` params section.
    region : (M, 2) array or None
        Measurement region polygon (m).
    sigma : (n,) array, optional
        Along-track standard deviation (m) of each raw position (relative weights of the
        phase-model fit; uniform when omitted).
    noise : mapping, optional
        The noise model of :func:`detect_events` (its calibration draws give the fit's
        calibration-error covariance).

    Returns
    -------
    (dict, list of (reason, detail))
        The event row (possibly partial) and the failed checks (empty when accepted).
    """
    row, fails, k = _threshold_limits(g, i_high, i_stop, w0, prm)
    if fails and fails[0][0] == "no_onset":
        return row, fails
    method = prm["phase"]["method"]
    if method == "fit":
        fit_fail = _fit_limits(g, row, w0, i_stop, prm, sigma, noise)
        if fit_fail:
            fails.append(fit_fail)
            if "v0_ms" not in row:      # the rejected row keeps the threshold figures
                _threshold_quantities(g, row, k, i_stop)
    else:
        _threshold_quantities(g, row, k, i_stop)
    _checks(g, row, fails, w0, prm, region)
    order = {r: i for i, r in enumerate(REASONS)}
    fails.sort(key=lambda f: order.get(f[0], 99))
    return row, fails


def _threshold_limits(g, i_high, i_stop, w0, prm) -> tuple[dict, list, int]:
    """Onset and stop by the thresholds of the module docstring (on the smoothed ``a`` and
    ``v``): the ``threshold`` method, and the starting values of the ``fit`` method.
    Returns the row (``t_onset_s, t_stop_s, v_max_ms, developed_decel_ms2,
    onset_threshold_ms2``), the failed checks so far and the index of the first braking
    sample."""
    t, v, a = g["t"], g["v"], g["a"]
    thr = float(prm["onset_threshold_ms2"])
    v_stop = float(prm["v_stop_ms"])
    fails: list[tuple[str, str]] = []
    row: dict[str, Any] = {}
    t_stop = _cross_time(t[i_stop - 1], t[i_stop], v[i_stop - 1], v[i_stop], v_stop) \
        if i_stop > 0 else float(t[i_stop])
    row["t_stop_s"] = t_stop
    row["v_max_ms"] = float(np.nanmax(v[w0:i_stop + 1]))
    # braking run containing the strongest deceleration between w0 and the stop
    aa = np.where(np.isfinite(a), a, 0.0)
    i_peak = w0 + int(np.argmin(aa[w0:i_stop + 1]))
    if aa[i_peak] > -thr:
        fails.append(("no_onset", f"speed fell to {v_stop} m/s but the deceleration never "
                      f"reached onset_threshold_ms2 = {thr} m/s^2"))
        return row, fails, i_peak
    # adaptive onset level: a fraction of the fully developed deceleration (median of -a
    # while the speed is between 80 % and 20 % of the highest speed before the stop)
    thr_on = thr
    frac = float(prm["onset_fraction"])
    v_ref = float(np.nanmax(v[w0:i_stop + 1]))
    core = np.arange(w0, i_stop + 1)
    core = core[(v[core] <= 0.8 * v_ref) & (v[core] >= 0.2 * v_ref) & np.isfinite(a[core])]
    if core.size >= 3:
        a_dev = float(np.median(-a[core]))
        row["developed_decel_ms2"] = a_dev
        if frac > 0:
            thr_on = max(thr, frac * a_dev)
        if aa[core].min() <= -thr:
            i_peak = int(core[np.argmin(aa[core])])
    row["onset_threshold_ms2"] = thr_on
    # the braking run: a <= -thr (the permissive level, robust to noise inside the phase),
    # holes shorter than onset_hold_s bridged, walked back from the peak
    brake = aa <= -thr
    k = i_peak
    hold = float(prm["onset_hold_s"])
    while k > w0:
        if brake[k - 1]:
            k -= 1
            continue
        j = k - 1                                   # look back across a short hole
        while j >= w0 and not brake[j]:
            j -= 1
        if j >= w0 and (t[k] - t[j]) <= hold + 1e-12:
            k = j
            continue
        break
    # onset: first down-crossing of -thr_on inside the run
    if thr_on > thr:
        kk = k + int(np.argmax(aa[k:i_peak + 1] <= -thr_on))
        if aa[kk] <= -thr_on:
            k = kk
    if k == w0 and (brake[w0] if thr_on <= thr else aa[w0] <= -thr_on):
        row["t_onset_s"] = float(t[w0])
        fails.append(("late_start", "braking already under way at the first sample of the "
                      f"search window (t = {t[w0]:.2f} s)"))
    else:
        row["t_onset_s"] = _cross_time(t[k - 1], t[k], aa[k - 1], aa[k], -thr_on)
    return row, fails, k


def _threshold_quantities(g, row, k, i_stop) -> None:
    """Event quantities of the ``threshold`` method (interpolated in the smoothed series)."""
    t, v, a, s = g["t"], g["v"], g["a"], g["s"]
    t_onset, t_stop = row["t_onset_s"], row["t_stop_s"]
    duration = t_stop - t_onset
    v0, v_end = _interp(t_onset, t, v), _interp(t_stop, t, v)
    row.update({"duration_s": duration, "v0_ms": v0, "v_stop_ms": v_end,
                "braking_distance_m": _interp(t_stop, t, s) - _interp(t_onset, t, s),
                "mean_decel_ms2": (v0 - v_end) / duration if duration > 0 else float("nan")})
    i_from = max(k - 1, 0)
    ph = slice(i_from, i_stop + 1)
    inside = (t[ph] >= t_onset - 1e-9) & (t[ph] <= t_stop + 1e-9)
    a_ph = a[ph][inside]
    row["peak_decel_ms2"] = float(-np.nanmin(a_ph)) if a_ph.size and np.isfinite(a_ph).any() \
        else float("nan")
    # MFDD (UN ECE R13-H): between vb = 0.8 v0 and ve = 0.1 v0
    vb, ve = 0.8 * v0, 0.1 * v0
    tb = _first_down_crossing(t, v, vb, i_from, i_stop)
    te = _first_down_crossing(t, v, ve, i_from, len(t) - 1)
    sb, se = _interp(tb, t, s), _interp(te, t, s)
    row.update({"mfdd_vb_ms": vb, "mfdd_ve_ms": ve, "mfdd_sb_m": sb, "mfdd_se_m": se,
                "mfdd_decel_ms2": mfdd(vb, ve, sb, se), "phase_model": "threshold"})


def along_track_raw(g: Mapping[str, np.ndarray]) -> np.ndarray:
    """Along-track position (m) of each *raw* sample: the smoothed path length ``s`` plus the
    raw position's offset from the smoothed one along the direction of travel,
    ``s_i + (x_raw_i - x_i) cos h_i + (y_raw_i - y_i) sin h_i``."""
    h = g["heading"]
    return g["s"] + (g["x_raw"] - g["x"]) * np.cos(h) + (g["y_raw"] - g["y"]) * np.sin(h)


def fit_window(g, t_on0: float, t_stop0: float, w0: int, prm: Mapping) -> np.ndarray:
    """Sample mask of the phase-model fit: from ``phase.pre_s`` before the first onset
    estimate (not before sample ``w0``) to ``phase.post_s`` after the first standstill
    estimate, ending ``phase.go_margin_s`` before the smoothed speed rises above ``v_stop_ms``
    again (the vehicle drives off: the model has no departure)."""
    ph = prm["phase"]
    t, v = g["t"], g["v"]
    t_a = max(float(t[w0]), t_on0 - float(ph["pre_s"]))
    t_b = t_stop0 + float(ph["post_s"])
    after = np.flatnonzero((t > t_stop0) & (v > float(prm["v_stop_ms"])))
    if after.size:
        t_b = min(t_b, max(float(t[after[0]]) - float(ph["go_margin_s"]),
                           t_stop0 + 0.1))
    m = (t >= t_a - 1e-9) & (t <= t_b + 1e-9)
    if "matched" in g:
        m &= np.asarray(g["matched"], dtype=bool)
    return m


def phase_problem(g, row, w0, prm, sigma, noise=None
                  ) -> tuple[dict | None, tuple[str, str] | None]:
    """The data of one candidate's phase-model fit: raw along-track positions, their sigmas,
    their shared errors (``errors``: the calibration-error covariance when
    ``phase.calibration_errors`` and ``noise`` holds the calibration's Monte-Carlo
    homographies, and the box drift of ``phase.drift_share`` / ``drift_time_s``; the keyword
    arguments of :func:`lib.phase.fit_phase`) and starting values over :func:`fit_window`, or a
    failed check (``fit``)."""
    from . import phase

    ph = prm["phase"]
    t, v = g["t"], g["v"]
    d0 = float(row.get("developed_decel_ms2") or 3.0)
    t_on0 = float(row["t_onset_s"])
    t_stop0 = float(row["t_stop_s"]) + float(prm["v_stop_ms"]) / max(d0, 0.5)
    m = fit_window(g, t_on0, t_stop0, w0, prm)
    if m.sum() < int(ph["min_samples"]):
        return None, ("fit", f"{int(m.sum())} raw samples between {t_on0 - 2:.2f} and "
                      f"{t_stop0:.2f} s (phase.min_samples = {ph['min_samples']})")
    sraw = along_track_raw(g)
    cov = bias = None
    if noise and noise.get("H") is not None and sigma is not None:
        xy = np.column_stack([g["x_raw"], g["y_raw"]])[m]
        if noise.get("H_samples") is not None and ph["calibration_errors"]:
            cov = phase.calibration_covariance(xy, g["heading"][m], noise["H"],
                                               noise["H_samples"])
        bias = box_bias_covariance(noise["H"], xy, g["heading"][m],
                                   float(prm["intervals"]["box_bias_px"]))
    errors = {"cov": cov, "sys_share": float(ph["drift_share"]),
              "sys_time_s": float(ph["drift_time_s"]),
              "time_sigma": g["sigma_t"][m] if "sigma_t" in g else None,
              "budget_cov": bias}
    return {"t": t[m], "s": sraw[m], "sigma": None if sigma is None else sigma[m],
            "init": {"v0": _interp(t_on0 - 0.3, t, v), "t_on": t_on0, "D": max(d0, 0.5)},
            "s_smooth": g["s"], "v_smooth": v, "t_all": t, "errors": errors}, None


def _standstill_check(prob: dict, t_stop: float, prm) -> tuple[str, str] | None:
    """The model stands still after ``t_stop``: the raw positions there must not keep
    moving (slope's lower 2-sigma bound below ``phase.max_creep_ms``)."""
    ph = prm["phase"]
    after = prob["t"] > t_stop + 0.1
    if after.sum() < 5:
        return None
    slope, cov = np.polyfit(prob["t"][after], prob["s"][after], 1, cov=True)
    creep = float(slope[0]) - 2.0 * float(np.sqrt(max(cov[0, 0], 0.0)))
    if creep > float(ph["max_creep_ms"]):
        return ("no_standstill", f"raw positions keep moving at {slope[0]:.2f} m/s after the "
                f"fitted standstill at {t_stop:.2f} s (phase.max_creep_ms = "
                f"{ph['max_creep_ms']})")
    return None


def _consistency_check(row: Mapping, q: Mapping, prm, decel: float) -> tuple[str, str] | None:
    """The model's limits must agree with the threshold limits of the smoothed series to
    within ``phase.max_shift_s`` (or a third of the braking phase): a model far from them fits
    a different manoeuvre (two vehicles in one track, a window cut by a gap). The smoothed
    speed's crossing of ``v_stop_ms`` is carried to the standstill with the model's own
    plateau deceleration ``decel`` (m/s^2): ``t_stop_s + v_stop_ms / decel`` (the threshold
    figure, the median deceleration between 80 % and 20 % of the track's top speed, is
    near 0 when a speed spike elsewhere in the track sets that top speed)."""
    ph = prm["phase"]
    d0 = float(row["t_stop_s"]) - float(row["t_onset_s"])
    tol = max(float(ph["max_shift_s"]), d0 / 3)
    t_stop0 = float(row["t_stop_s"]) + float(prm["v_stop_ms"]) / max(float(decel), 0.5)
    for name, a, b in (("onset", q["t_onset_s"], row["t_onset_s"]), ("stop", q["t_stop_s"], t_stop0)):
        if not abs(float(a) - float(b)) <= tol:
            return ("fit", f"phase model {name} {float(a):.2f} s is {float(a) - float(b):+.2f} s "
                    f"from the smoothed series' (phase.max_shift_s = {ph['max_shift_s']})")
    return None


def apply_phase(row: dict, prob: dict, q: Mapping, sd: Mapping, extra: Mapping,
                parts: Mapping | None = None, level: float = 0.95,
                cruise: Mapping | None = None) -> None:
    """Write the phase model's quantities ``q`` (see :func:`lib.phase.PhaseFit.quantities`),
    their standard deviations ``sd`` (by error source in ``parts``, :func:`error_budget`;
    with ``cruise``, the ``events.intervals.cruise_check`` section, also v0's cruise part,
    :func:`cruise_part`) and descriptive ``extra`` columns into ``row``; the MFDD distances are
    put on the track's (smoothed) path-length scale."""
    t = prob["t_all"]
    s_on = _interp(q["t_onset_s"], t, prob["s_smooth"])
    row.update({k: float(q[k]) for k in ("t_onset_s", "t_stop_s", "duration_s", "v0_ms",
                                         "mean_decel_ms2", "braking_distance_m",
                                         "mfdd_decel_ms2", "peak_decel_ms2")})
    vb, ve = 0.8 * q["v0_ms"], 0.1 * q["v0_ms"]
    row.update({"v_stop_ms": 0.0, "mfdd_vb_ms": vb, "mfdd_ve_ms": ve,
                "mfdd_sb_m": s_on + q["mfdd_sb_m"], "mfdd_se_m": s_on + q["mfdd_se_m"],
                **dict(extra)})
    timed = prob["errors"].get("time_sigma") is not None
    if cruise is not None and parts:
        v_pre, c = cruise_part(t, prob["v_smooth"], q["t_onset_s"], q["v0_ms"],
                               combined_sd("v0_ms", sd, parts, timed)[0], cruise)
        parts = {**parts, "cruise": {"v0_ms": c}}
        row["v0_pre_onset_ms"] = v_pre
    row.update(error_budget(q, sd, parts, timed, level))


def cruise_part(t, v, t_onset: float, v0: float, sd_v0: float, cfg: Mapping
                ) -> tuple[float, float]:
    """The cruise check of one event's ``v0_ms`` (``events.intervals.cruise_check``).

    The phase model holds the cruise speed ``v0`` constant up to the onset; the smoothed
    speed over the stretch before it says what the vehicle did there::

        v_pre = median{ v_k : t_on - gap - window <= t_k <= t_on - gap }
        sd_cruise = |v0 - v_pre|  if |v0 - v_pre| > z sd_v0,  else 0                  (19)

    ``sd_cruise`` joins eq. (15) in quadrature, so a flagged interval reaches ``v_pre``
    (``z sqrt(sd_v0^2 + d^2) > |d|``). A model that gave up part of the cruise (a robust fit
    on the noisy far positions of a small car) or took a slowing before the onset for the
    cruise is flagged; where the two agree within the stated sd nothing changes.

    Parameters
    ----------
    t, v : (n,) arrays
        The track's times (s) and smoothed speeds (m/s).
    t_onset, v0 : float
        The model's onset (s) and cruise speed (m/s).
    sd_v0 : float
        v0's standard deviation (m/s) from the other parts (eq. 15).
    cfg : mapping
        ``z``, ``window_s``, ``gap_s``, ``min_samples``.

    Returns
    -------
    v_pre, sd_cruise : float
        m/s; both NaN with fewer than ``min_samples`` finite speeds in the stretch.
    """
    t = np.asarray(t, float)
    v = np.asarray(v, float)
    b = float(t_onset) - float(cfg["gap_s"])
    sel = (t >= b - float(cfg["window_s"])) & (t <= b) & np.isfinite(v)
    if int(sel.sum()) < int(cfg["min_samples"]):
        return float("nan"), float("nan")
    v_pre = float(np.median(v[sel]))
    d = abs(float(v0) - v_pre)
    return v_pre, (d if d > float(cfg["z"]) * float(sd_v0) else 0.0)


def error_budget(q: Mapping, sd: Mapping, parts: Mapping | None, timed: bool,
                 level: float = 0.95) -> dict:
    """Interval and error budget columns of one event.

    For each quantity ``x`` of :data:`UNCERTAIN_QUANTITIES` (and the onset and stop times)
    the standard deviations by source (``parts[source][x]``, :func:`lib.phase.posterior_parts`
    / :attr:`lib.phase.PhaseFit.sd_parts`, eq. 14 of :mod:`lib.phase`) combine as
    independent errors::

        sd_x = sqrt(sd_calib^2 + sd_track^2 + sd_time^2 + sd_build_up^2)              (15)
        x_lo, x_hi = x -/+ z sd_x,   z = Phi^-1((1 + level) / 2)  (1.96 for 0.95)     (16)

    A part of ``parts`` beyond :data:`ERROR_PARTS` joins eq. (15) for the quantities it has
    (the cruise check's ``parts["cruise"]["v0_ms"]``, :func:`cruise_part`, eq. 19) and is
    written as ``<x>_sd_<part>`` (:func:`combined_sd`).

    ``sd_time`` is NaN (and left out of eq. 15) when the clip has no frame-timing analysis
    (``timed`` False); ``sd_build_up`` (eq. 18 of :mod:`lib.phase`) is NaN where it is not
    assessed (``events.intervals.prior: pooled``, or each stop fitted alone). Without
    ``parts`` (an older fit) the total ``sd`` is used and the parts are NaN.

    Parameters
    ----------
    q : mapping
        The event's quantities (SI units).
    sd : mapping
        Their total standard deviations from the fit.
    parts : mapping or None
        ``{"calib" | "track" | "time" | "build_up": {quantity: sd}}``.
    timed : bool
        Whether timestamp sigmas entered ``parts["time"]``.
    level : float
        Two-sided probability of the interval.

    Returns
    -------
    dict
        ``<x>_lo, <x>_hi, <x>_sd_calib, <x>_sd_track, <x>_sd_time, <x>_sd_build_up`` plus
        ``mean_decel_sd_ms2, t_onset_sd_s, t_stop_sd_s`` (eq. 15), and ``v0_ms_sd_cruise``
        with a cruise part.
    """
    from scipy.stats import norm

    z = float(norm.ppf(0.5 + float(level) / 2))
    out = {}
    for x in UNCERTAIN_QUANTITIES:
        tot, vals = combined_sd(x, sd, parts, timed)
        val = float(q.get(x, np.nan))
        out.update({f"{x}_lo": val - z * tot, f"{x}_hi": val + z * tot,
                    **{f"{x}_sd_{p}": v for p, v in vals.items()}})
    out["mean_decel_sd_ms2"] = combined_sd("mean_decel_ms2", sd, parts, timed)[0]
    out["t_onset_sd_s"] = combined_sd("t_onset_s", sd, parts, timed)[0]
    out["t_stop_sd_s"] = combined_sd("t_stop_s", sd, parts, timed)[0]
    return out


def combined_sd(x: str, sd: Mapping, parts: Mapping | None, timed: bool
                ) -> tuple[float, dict]:
    """Eq. (15) for one quantity ``x``: its total standard deviation and the parts it came
    from, ``{part: sd}`` -- every part of :data:`ERROR_PARTS` (NaN where ``parts`` lacks it;
    ``time`` NaN when not ``timed``) and any further part of ``parts`` that has ``x`` (the
    cruise check's, eq. 19, for ``v0_ms``). Without ``parts`` the fit's total ``sd[x]``."""
    if not parts:
        return float(sd.get(x, np.nan)), {p: np.nan for p in ERROR_PARTS}
    vals = {p: float(parts.get(p, {}).get(x, np.nan)) for p in ERROR_PARTS}
    if not timed:
        vals["time"] = np.nan
    vals.update({p: float(d[x]) for p, d in parts.items() if p not in ERROR_PARTS and x in d})
    fin = [v for v in vals.values() if np.isfinite(v)]
    return (float(np.sqrt(sum(v * v for v in fin))) if fin else np.nan), vals


def _fit_limits(g, row, w0, i_stop, prm, sigma, noise=None) -> tuple[str, str] | None:
    """Onset, standstill and quantities of one candidate from the phase model fitted on its
    own (:func:`lib.phase.fit_phase`, the variant by information criterion); writes them
    into ``row``. Returns a failed check (``fit``, ``no_standstill``) or None."""
    from . import phase

    ph = prm["phase"]
    prob, fail = phase_problem(g, row, w0, prm, sigma, noise)
    if fail:
        return fail
    f = phase.fit_phase(prob["t"], prob["s"], prob["sigma"], prob["init"],
                        variants=tuple(ph["variants"]),
                        penalty=float(ph["penalty"]), **prob["errors"])
    if not f.ok:
        return ("fit", f"phase model: {f.message}")
    q = f.quantities()
    fail = _standstill_check(prob, q["t_stop_s"], prm) or \
        _consistency_check(row, q, prm, float(f.theta[4]))
    if fail:
        return fail
    apply_phase(row, prob, q, f.sd, {
        "developed_decel_ms2": float(f.theta[4]), "phase_model": f.variant,
        "build_up_s": float(f.theta[3]), "release_s": float(f.theta[5]),
        "release_ratio": float(f.theta[6]), "fit_rms_m": f.rms_m}, f.sd_parts,
        float(prm["intervals"]["level"]), prm["intervals"]["cruise_check"])
    return None


def _pooled_limits(items: list, prm: Mapping) -> None:
    """Phase limits of every candidate of a clip with the build-up and release pooled over
    its stops (:func:`lib.phase.profile`, :func:`~lib.phase.population`,
    :func:`~lib.phase.posterior`); fills each item's row or appends its failed check."""
    from . import phase

    for it in items:
        it["prof"] = phase.profile(it["prob"]["t"], it["prob"]["s"], it["prob"]["sigma"],
                                   it["prob"]["init"], **it["prob"]["errors"])
    w = phase.population([it["prof"] for it in items],
                         alpha_step=float(prm["phase"]["step_prior"]))
    for it in items:
        pr = it["prof"]
        if not pr.ok:
            it["fails"].append(("fit", f"phase model: {pr.message}"))
            continue
        q, sd, pk = phase.posterior(pr, w)
        dev = float(sum(p * x[4] for p, x in zip(pk, pr.theta)))
        fail = _standstill_check(it["prob"], q["t_stop_s"], prm) or \
            _consistency_check(it["row"], q, prm, dev)
        if fail:
            it["fails"].append(fail)
            continue
        kb = int(np.argmax(pk))
        th = pr.theta[kb]
        res = (phase.evaluate(it["prob"]["t"], th)[0] - it["prob"]["s"])
        apply_phase(it["row"], it["prob"], q, sd, {
            "developed_decel_ms2": dev,
            "phase_model": "pooled", "build_up_s": float(sum(p * g[0] for p, g in
                                                             zip(pk, pr.grid))),
            "release_s": float(sum(p * g[1] for p, g in zip(pk, pr.grid))),
            "release_ratio": phase.RELEASE_RATIO, "fit_rms_m": float(np.sqrt(np.mean(res ** 2)))},
            phase.robust_parts(pr, pk, q, w, prm["intervals"]["contamination"])
            if prm["intervals"]["prior"] == "robust"
            else phase.posterior_parts(pr, pk), float(prm["intervals"]["level"]),
            prm["intervals"]["cruise_check"])


def _checks(g, row, fails, w0, prm, region) -> None:
    """Position, jerk and heading quantities at the final limits, then every check after
    the onset (late start, region, gap, occlusion, turning, too short)."""
    t, s, a = g["t"], g["s"], g["a"]
    t_onset, t_stop = row["t_onset_s"], row["t_stop_s"]
    i_on = max(int(np.searchsorted(t, t_onset, side="right")) - 1, 0)
    i_st = min(int(np.searchsorted(t, t_stop, side="left")), len(t) - 1)
    row.update({
        "frame_onset": int(g["frame"][min(i_on + 1, len(t) - 1)]) if "frame" in g else -1,
        "frame_stop": int(g["frame"][i_st]) if "frame" in g else -1,
        "x_onset_m": _interp(t_onset, t, g["x"]), "y_onset_m": _interp(t_onset, t, g["y"]),
        "x_stop_m": _interp(t_stop, t, g["x"]), "y_stop_m": _interp(t_stop, t, g["y"]),
        "tracked_before_onset_s": t_onset - float(t[w0]),
        "v0_kmh": row["v0_ms"] * 3.6,
    })
    jw = float(prm["jerk_window_s"])
    jm = (t >= t_onset - jw / 2) & (t <= t_onset + jw / 2) & np.isfinite(a)
    row["onset_jerk_ms3"] = float(-np.polyfit(t[jm], a[jm], 1)[0]) if jm.sum() >= 2 \
        else float("nan")
    row["heading_change_deg"] = _chord_heading_change(t, g["x"], g["y"], s, t_onset, t_stop,
                                                       float(prm["heading_min_speed_ms"]),
                                                       g["v"])
    settle = float(prm["settle_s"])
    if not any(r == "late_start" for r, _ in fails) and row["tracked_before_onset_s"] < settle - 1e-9:
        fails.append(("late_start", f"track starts {row['tracked_before_onset_s']:.2f} s before "
                      f"braking onset (< settle_s = {settle} s)"))
    if region is not None:
        pts = np.array([[row["x_onset_m"], row["y_onset_m"]], [row["x_stop_m"], row["y_stop_m"]]])
        ins = points_in_polygon(pts, region)
        if not ins.all():
            which = " and ".join(n for n, ok in zip(("onset", "stop"), ins) if not ok)
            fails.append(("outside_region", f"{which} position outside the measurement region"))
    seg = g["segment"][i_on:i_st + 1]
    if len(np.unique(seg)) > 1:
        fails.append(("gap", f"track gap during braking: segments {sorted(set(seg.tolist()))} "
                      f"between t = {t_onset:.2f} and {t_stop:.2f} s"))
    if "matched" in g:
        m = np.asarray(g["matched"][i_on:i_st + 1], dtype=bool)
        tt = t[i_on:i_st + 1]
        worst = 0.0
        for r0, r1 in _runs(~m):
            lo = tt[r0 - 1] if r0 > 0 else tt[r0]
            hi = tt[r1] if r1 < len(tt) else tt[r1 - 1]
            worst = max(worst, float(hi - lo))
        if worst > float(prm["max_unmatched_s"]) + 1e-9:
            fails.append(("occlusion", f"unmatched (occluded / Kalman-only) samples during "
                          f"braking for {worst:.2f} s (> max_unmatched_s = "
                          f"{prm['max_unmatched_s']} s)"))
    if row["heading_change_deg"] > float(prm["max_heading_change_deg"]):
        fails.append(("turning", f"heading changes by {row['heading_change_deg']:.1f} deg during "
                      f"braking (> max_heading_change_deg = {prm['max_heading_change_deg']})"))
    if not row.get("mean_decel_ms2", 0.0) <= float(prm["max_decel_ms2"]):
        fails.append(("implausible", f"mean deceleration {row.get('mean_decel_ms2', np.nan):.1f} "
                      f"m/s^2 above max_decel_ms2 = {prm['max_decel_ms2']} (beyond tyre grip: "
                      "an identity switch or a merged track)"))
    if row["duration_s"] < float(prm["min_duration_s"]):
        fails.append(("too_short", f"braking phase {row['duration_s']:.2f} s (< min_duration_s = "
                      f"{prm['min_duration_s']} s)"))


def _chord_heading_change(t, x, y, s, t0, t1, v_min, v) -> float:
    """Heading change (deg) over [t0, t1] from the chords of the two halves of the path;
    the end is cut where the speed falls below ``v_min`` (positions of a stopping vehicle
    carry no direction)."""
    m = (t >= t0) & (t <= t1) & np.isfinite(x) & np.isfinite(y) & np.isfinite(s)
    m &= v >= v_min
    idx = np.flatnonzero(m)
    if idx.size < 3:
        return 0.0
    ss = s[idx]
    half = 0.5 * (ss[0] + ss[-1])
    k = int(np.searchsorted(ss, half))
    k = min(max(k, 1), idx.size - 2)
    p0 = np.array([x[idx[0]], y[idx[0]]])
    p1 = np.array([x[idx[k]], y[idx[k]]])
    p2 = np.array([x[idx[-1]], y[idx[-1]]])
    c1, c2 = p1 - p0, p2 - p1
    if np.hypot(*c1) < 1e-6 or np.hypot(*c2) < 1e-6:
        return 0.0
    ang = math.atan2(c1[0] * c2[1] - c1[1] * c2[0], float(np.dot(c1, c2)))
    return float(abs(np.degrees(2.0 * ang)))


def mfdd(vb: float, ve: float, sb: float, se: float) -> float:
    """Mean fully developed deceleration (m/s^2, positive), UN ECE R13-H Annex 4.

    ``MFDD = (vb^2 - ve^2) / (2 (se - sb))`` with speeds in m/s and distances in m; identical
    to the regulation's ``(vb^2 - ve^2) / (25.92 (se - sb))`` with speeds in km/h.
    Returns NaN when a distance is missing or ``se <= sb``.
    """
    if not (np.isfinite(sb) and np.isfinite(se)) or se <= sb:
        return float("nan")
    return float((vb * vb - ve * ve) / (2.0 * (se - sb)))


def mfdd_kmh(vb_kmh: float, ve_kmh: float, sb_m: float, se_m: float) -> float:
    """MFDD in the regulation's own units: speeds in km/h, distances in m -> m/s^2."""
    return float((vb_kmh ** 2 - ve_kmh ** 2) / (25.92 * (se_m - sb_m)))


# --------------------------------------------------------------------------------------------
# detection over tables
# --------------------------------------------------------------------------------------------

def _check_kinematics(kin: pd.DataFrame, source: str) -> None:
    missing = [c for c in REQUIRED_KINEMATICS if c not in kin.columns]
    if missing:
        raise EventsError(f"{source}: kinematics table lacks column(s) {missing}")


def detect_events(kin: pd.DataFrame, prm: Mapping | None = None, region: np.ndarray | None = None,
                  clip: str = "cam1", source: str = "kinematics", noise: Mapping | None = None,
                  timing: pd.Series | None = None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Find braking-to-stop events in one clip's kinematics.

    Parameters
    ----------
    kin : DataFrame
        Kinematics table (contract columns; SI units).
    prm : mapping, optional
        ``events`` params section (missing keys take the schema defaults, :func:`section`).
    region : (M, 2) array or None
        Measurement region in world metres (``None`` = no restriction).
    clip : str
        Clip name written to the output rows.
    source : str
        Name of the input (file) used in error messages.
    noise : mapping, optional
        Measurement-noise model of the raw positions for the phase-model fit's weights:
        ``H`` (image -> world homography, 3x3), ``pixel_sigma_px`` and ``split_sigma_px``
        (the trajectory stage's box-edge noise of whole and split detections, px),
        ``meas_sigma_m`` (a floor, m), all four required (:func:`noise_model` builds it from
        the params); see :func:`lib.trajectory.along_track_sigma`. Without it the raw
        positions are weighted equally.
    timing : Series, optional
        Timestamp standard deviation (s) of each frame, indexed by frame number (the clip's
        frame-timing analysis, :func:`lib.timing.frame_sigma`); it enters the events' error
        budget (``*_sd_time``, :func:`error_budget`). Without it those columns are NaN.

    Returns
    -------
    events, rejected : DataFrame
        Columns :data:`EVENT_COLUMNS` and :data:`REJECTED_COLUMNS`.
    """
    p = section(prm)
    _check_kinematics(kin, source)
    if region is not None:
        region = validate_region(region, source)
        xy = kin[["x", "y"]].to_numpy(float)
        if len(xy) and not points_in_polygon(xy, region).any():
            raise EventsError(
                f"{source}: events.region: none of the {len(xy)} trajectory samples lies in the "
                "measurement region; check that its vertices are world metres of this crossing "
                f"(samples span x {np.nanmin(xy[:, 0]):.1f}..{np.nanmax(xy[:, 0]):.1f}, "
                f"y {np.nanmin(xy[:, 1]):.1f}..{np.nanmax(xy[:, 1]):.1f} m)")
    events, rejected, items = [], [], []
    pooled = p["phase"]["method"] == "fit" and bool(p["phase"]["pooled"])
    for tid, df in kin.groupby("track_id", sort=True):
        df = df.sort_values("t", kind="stable")
        g = {c: df[c].to_numpy() for c in df.columns if c in
             ("t", "v", "a", "s", "x", "y", "heading", "segment", "matched", "frame", "x_raw",
              "y_raw", "split")}
        for c in ("t", "v", "a", "s", "x", "y", "heading"):
            g[c] = g[c].astype(float)
        for c in ("x_raw", "y_raw"):
            g[c] = g[c].astype(float) if c in g else g[c[0]]
        if len(g["t"]) < 3:
            continue
        if timing is not None:
            g["sigma_t"] = frame_time_sigma(g.get("frame"), timing, len(g["t"]))
        sigma = _raw_sigma(g, noise)
        w0 = 0
        for i_high, i_stop in find_candidates(g["v"], float(p["v_min_ms"]), float(p["v_stop_ms"])):
            if pooled:
                items.append(_candidate_item(g, tid, i_high, i_stop, w0, p, sigma, noise))
            else:
                row, fails = analyse_candidate(g, i_high, i_stop, w0, p, region, sigma, noise)
                items.append({"tid": tid, "g": g, "w0": w0, "row": row, "fails": fails,
                              "done": True})
            w0 = i_stop
    if pooled:
        _pooled_limits([it for it in items if "prob" in it], p)
        for it in items:
            if not it.get("done"):
                _finish(it, p, region)
    n_stop: dict = {}
    for it in items:
        row, fails, tid = it["row"], it["fails"], it["tid"]
        if fails:
            rejected.append({"clip": clip, "track_id": int(tid),
                             "t_onset_s": row.get("t_onset_s", np.nan),
                             "t_stop_s": row["t_stop_s"], "v_max_ms": row["v_max_ms"],
                             "reason": fails[0][0],
                             "detail": "; ".join(f"{r}: {d}" for r, d in fails)})
        else:
            n_stop[tid] = n_stop.get(tid, 0) + 1
            row.update({"event_id": f"{clip}-{int(tid)}-{n_stop[tid]}", "clip": clip,
                        "track_id": int(tid)})
            events.append(row)
    ev = pd.DataFrame(events, columns=EVENT_COLUMNS) if events else pd.DataFrame(
        {c: pd.Series(dtype="float64") for c in EVENT_COLUMNS})
    if len(ev):
        ev = ev[EVENT_COLUMNS]
    ev = ev.astype({"event_id": "object", "clip": "object"})
    rj = pd.DataFrame(rejected, columns=REJECTED_COLUMNS)
    return ev.reset_index(drop=True), rj.reset_index(drop=True)


def _candidate_item(g, tid, i_high, i_stop, w0, prm, sigma, noise=None) -> dict:
    """First pass of a pooled clip: threshold limits and the phase-model data of one
    candidate (its quantities come later, from the pooled fit)."""
    row, fails, k = _threshold_limits(g, i_high, i_stop, w0, prm)
    it = {"tid": tid, "g": g, "w0": w0, "row": row, "fails": fails, "k": k, "i_stop": i_stop}
    if fails and fails[0][0] == "no_onset":
        it["done"] = True
        return it
    prob, fail = phase_problem(g, row, w0, prm, sigma, noise)
    if fail:
        it["fails"].append(fail)
    else:
        it["prob"] = prob
    return it


def _finish(it: dict, prm: Mapping, region) -> None:
    """Second pass of a pooled candidate: threshold figures if the model failed, then the
    checks, in the order of :data:`REASONS`."""
    if "v0_ms" not in it["row"]:
        _threshold_quantities(it["g"], it["row"], it["k"], it["i_stop"])
    _checks(it["g"], it["row"], it["fails"], it["w0"], prm, region)
    order = {r: i for i, r in enumerate(REASONS)}
    it["fails"].sort(key=lambda f: order.get(f[0], 99))


def box_bias_covariance(H, xy: np.ndarray, heading: np.ndarray, bias_px: float) -> np.ndarray:
    """Covariance (m^2, ``(n, n)``) of the along-track error that a box bias shared by all
    samples of one track causes (eq. 17).

    A detector places a vehicle's box a little off in the same way all along its track (a
    shadow, a mask edge, a cuboid that is not the vehicle): an image bias ``beta`` of the
    measured point, isotropic with sd ``b = bias_px`` per axis. With ``g_i`` the along-track
    metres per pixel at sample ``i`` (:func:`lib.trajectory.along_track_gradient`)::

        C_bias,ij = b^2 g_i . g_j                                                      (17)

    Where the metres per pixel change along the track (a vehicle approaching or receding)
    this is a smooth distortion of the positions that reads as a speed and deceleration
    error; the fit cannot see it in its residuals. It enters the events' track error
    (:func:`lib.phase.covariance_parts`), not the fit's weights.
    """
    from .trajectory import along_track_gradient

    G = along_track_gradient(np.asarray(H, float), xy, heading)
    return float(bias_px) ** 2 * (G @ G.T)


def frame_time_sigma(frames: np.ndarray | None, timing: pd.Series, n: int) -> np.ndarray:
    """Timestamp sigma (s) of ``n`` samples from the per-frame series ``timing`` (index =
    frame number); samples without a frame number, or frames the series lacks (a Kalman
    sample between frames), take the series' median."""
    ser = pd.Series(timing, dtype=float)
    med = float(np.nanmedian(ser.to_numpy())) if len(ser) else 0.0
    if frames is None:
        return np.full(n, med)
    out = ser.reindex(np.asarray(frames, dtype=np.int64)).to_numpy(float)
    return np.where(np.isfinite(out), out, med)


def _raw_sigma(g: Mapping[str, np.ndarray], noise: Mapping | None) -> np.ndarray | None:
    """Along-track standard deviation (m) of each raw position of one track, or None."""
    if not noise or noise.get("H") is None:
        return None
    from .trajectory import along_track_sigma

    px = np.full(len(g["t"]), float(noise["pixel_sigma_px"]))
    if "split" in g:
        px[np.asarray(g["split"], dtype=bool)] = float(noise["split_sigma_px"])
    xy = np.column_stack([g["x_raw"], g["y_raw"]])
    sig = along_track_sigma(np.asarray(noise["H"], float), xy, g["heading"], px)
    return np.sqrt(sig ** 2 + float(noise["meas_sigma_m"]) ** 2)


def noise_model(calibration: str | os.PathLike, P: Mapping) -> dict | None:
    """The raw-position noise model of a crossing for :func:`detect_events`: the homography
    of its ``calibration.json`` and the ``trajectory`` section's pixel sigmas of ``P`` (None
    without a calibration)."""
    cal = Path(calibration)
    if not cal.is_file():
        return None
    with open(cal, encoding="utf-8") as f:
        doc = json.load(f)
    H = doc.get("H_image_to_world")
    if H is None:
        return None
    full = with_defaults(P)
    tp = full["trajectory"]
    n_draws = int(full["events"]["phase"]["calibration_draws"])
    S = (doc.get("uncertainty") or {}).get("H_samples")
    S = None if not S or n_draws == 0 else np.asarray(S, float).reshape(-1, 3, 3)[:n_draws]
    return {"H": H, "pixel_sigma_px": float(tp["pixel_sigma_px"]),
            "split_sigma_px": float(tp["split_sigma_px"]),
            "meas_sigma_m": float(tp["rts"]["meas_sigma_m"]), "H_samples": S}


def run_stage(inputs: Mapping[str, Any], params: Mapping, trajectory: Mapping | None,
              clips: Sequence[str], source: str = "params") -> tuple[pd.DataFrame, pd.DataFrame, dict]:
    """Stage 70 on named files: :func:`detect_events` on every clip's kinematics.

    Parameters
    ----------
    inputs : mapping
        ``kinematics``: one ``<clip>.kinematics.parquet`` per clip (in the order of ``clips``);
        ``calibration``: ``calibration.json`` (the measurement region's default and the noise
        model; optional); ``timing`` (optional): one ``<clip>.timing.csv`` per clip, the
        per-frame timestamp sigmas of the error budget (:func:`lib.timing.frame_sigma`).
    params : mapping
        The ``events`` section.
    trajectory : mapping or None
        The ``trajectory`` section (pixel sigmas of the noise model).
    clips : sequence of str
        Clip stems, one per kinematics file.
    source : str
        Where ``params`` came from, for error messages (e.g. ``params/demo.yaml``).

    Returns ``(events, rejected, info)``; ``info`` holds the region used, its origin and the
    input files. Raises :class:`EventsError` when a kinematics file is missing.
    """
    prm = section(params)
    cal = Path(inputs["calibration"])
    region, region_note = resolve_region(prm, cal, source)
    clips = list(clips)
    kfiles = [Path(f) for f in inputs["kinematics"]]
    if len(kfiles) != len(clips):
        raise EventsError(f"{len(kfiles)} kinematics files for {len(clips)} clips {clips}")
    noise = noise_model(cal, {"trajectory": trajectory or {}, "events": params})
    tfiles = [Path(f) for f in (inputs.get("timing") or [])]
    if tfiles and len(tfiles) != len(clips):
        raise EventsError(f"{len(tfiles)} timing files for {len(clips)} clips {clips}")
    evs, rjs, used = [], [], []
    for i, (clip, f) in enumerate(zip(clips, kfiles)):
        if not f.is_file():
            raise EventsError(f"{f}: kinematics file not found (run the trajectories stage for "
                              f"clip {clip!r} first)")
        kin = pd.read_parquet(f)
        timing = None
        if tfiles:
            from .timing import frame_sigma

            timing = frame_sigma(tfiles[i])
            used.append(tfiles[i])
        try:
            e, r = detect_events(kin, prm, region, clip=clip, source=str(f), noise=noise,
                                 timing=timing)
        except EventsError as exc:
            if prm["region"] is None and "none of the" in str(exc):
                raise EventsError(f"{exc} (region taken from the {region_note})") from exc
            raise
        evs.append(e)
        rjs.append(r)
        used.append(f)
    if cal.is_file():
        used.append(cal)
    ev = pd.concat(evs, ignore_index=True) if evs else detect_events(
        pd.DataFrame(columns=REQUIRED_KINEMATICS), prm)[0]
    rj = pd.concat(rjs, ignore_index=True) if rjs else pd.DataFrame(columns=REJECTED_COLUMNS)
    info = {"region": None if region is None else region.tolist(), "region_source": region_note,
            "inputs": [str(i) for i in used], "clips": clips}
    return ev, rj, info


def detect_crossing(crossing: str, P: Mapping, clips: Sequence[str] | None = None
                    ) -> tuple[pd.DataFrame, pd.DataFrame, dict]:
    """:func:`run_stage` on the crossing's files as the DAG names them (:mod:`lib.stages`);
    ``P``: the validated params, ``clips``: a subset of its clips (default all)."""
    from . import stages

    P = with_defaults(P)
    clips = list(clips if clips is not None else P["clips"])
    ins, _ = stages.files("70-braking-events", crossing, None, {**P, "clips": clips})
    return run_stage(ins, P["events"], P["trajectory"], clips, f"params/{crossing}.yaml")


def write_events(outputs: Mapping[str, Any], events: pd.DataFrame, rejected: pd.DataFrame,
                 prov: Mapping) -> dict[str, Path]:
    """Write ``outputs["events"]`` (``events.csv``), ``outputs["xlsx"]`` (sheets events,
    rejected, units, provenance) and ``outputs["rejected"]`` atomically; the provenance record
    goes into the workbook and to ``outputs["provenance"]`` (``events.provenance.json``)."""
    out = {"events_csv": Path(outputs["events"]), "rejected_csv": Path(outputs["rejected"]),
           "xlsx": Path(outputs["xlsx"]), "provenance": Path(outputs["provenance"])}
    provenance.write_csv(out["events_csv"], events, float_format="%.6g")
    provenance.write_csv(out["rejected_csv"], rejected, float_format="%.6g")
    prov_rows = pd.DataFrame(
        [("stage", prov.get("stage"))]
        + [(f"input {k}", v) for k, v in (prov.get("inputs") or {}).items()]
        + [(f"version {k}", v) for k, v in (prov.get("versions") or {}).items()]
        + [("git commit", (prov.get("git") or {}).get("commit")),
           ("git dirty", (prov.get("git") or {}).get("dirty")),
           ("params (JSON)", json.dumps(prov.get("params"), sort_keys=True, default=str))],
        columns=["key", "value"])
    units = pd.DataFrame({"column": EVENT_COLUMNS, "unit": [_unit(c) for c in EVENT_COLUMNS]})
    with provenance.atomic_path(out["xlsx"]) as tmp:
        with pd.ExcelWriter(tmp, engine="openpyxl") as xw:
            events.to_excel(xw, sheet_name="events", index=False)
            rejected.to_excel(xw, sheet_name="rejected", index=False)
            units.to_excel(xw, sheet_name="units", index=False)
            prov_rows.to_excel(xw, sheet_name="provenance", index=False)
        provenance.normalize_zip(tmp)  # no save timestamps: reruns are byte-identical
    provenance.write_json(out["provenance"], dict(prov))
    return out


def interval_table(events: pd.DataFrame, digits: int = 2) -> pd.DataFrame:
    """Readable per-event intervals and error budget: for each quantity of
    :data:`UNCERTAIN_QUANTITIES` the value with its interval (``"2.91 (2.83–2.99)"``) and
    the share of each error source in its variance (``calib / track / time`` in %); a dash
    where a figure is missing."""
    from .report import value_with_interval

    rows = []
    for _, e in events.iterrows():
        r = {"event_id": e["event_id"]}
        for q in UNCERTAIN_QUANTITIES:
            r[q] = value_with_interval(e, q, digits=digits)
        parts = np.array([float(e.get(f"mean_decel_ms2_sd_{p}", np.nan)) for p in ERROR_PARTS])
        var = np.where(np.isfinite(parts), parts ** 2, 0.0)
        tot = var.sum()
        r["mean decel. variance calib / track / time / build-up [%]"] = (
            " / ".join("–" if not np.isfinite(x) else f"{100 * v / tot:.0f}"
                       for x, v in zip(parts, var)) if tot > 0 else "–")
        rows.append(r)
    return pd.DataFrame(rows)


def _unit(col: str) -> str:
    for suf, u in (("_ms2", "m/s^2 (deceleration, positive)"), ("_ms3", "m/s^3"), ("_ms", "m/s"),
                   ("_kmh", "km/h"), ("_s", "s"), ("_m", "m"), ("_deg", "deg")):
        if col.endswith(suf):
            return u
    return ""


def read_events(path: str | os.PathLike) -> pd.DataFrame:
    """An ``events.csv`` (raises :class:`EventsError` naming the file if absent)."""
    f = Path(path)
    if not f.is_file():
        raise EventsError(f"{f}: events table not found (run notebooks/70-braking-events first)")
    return pd.read_csv(f)


# --------------------------------------------------------------------------------------------
# figure
# --------------------------------------------------------------------------------------------

def plot_small_multiples(events: pd.DataFrame, kin_by_clip: Mapping[str, pd.DataFrame],
                         ncols: int = 6, pad_s: float = 2.0):
    """Small multiples: one panel per event with speed (km/h, left axis) and deceleration
    (m/s^2, right axis, positive = braking) against time from onset; the braking phase shaded.

    Returns the matplotlib Figure (``None`` when there are no events).
    """
    import matplotlib.pyplot as plt

    n = len(events)
    if n == 0:
        return None
    ncols = max(1, min(ncols, n))
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(2.6 * ncols, 2.0 * nrows), squeeze=False,
                             sharex=True)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    for ax, (_, e) in zip(axes.flat, events.iterrows()):
        kin = kin_by_clip.get(e["clip"])
        ax.axvspan(0, e["duration_s"], color="0.9")
        if kin is not None:
            d = kin[(kin["track_id"] == e["track_id"]) & (kin["t"] >= e["t_onset_s"] - pad_s)
                    & (kin["t"] <= e["t_stop_s"] + pad_s)].sort_values("t")
            tt = d["t"].to_numpy() - e["t_onset_s"]
            ax.plot(tt, d["v"] * 3.6, color="C0", lw=1)
            ax2 = ax.twinx()
            ax2.plot(tt, -d["a"], color="C3", lw=1)
            ax2.axhline(e["mean_decel_ms2"], color="C3", ls=":", lw=0.8)
            ax2.set_ylim(-1.5, 6)
            ax2.tick_params(labelsize=6, colors="C3")
        ax.set_ylim(0, max(70, float(e["v0_kmh"]) * 1.15 if np.isfinite(e["v0_kmh"]) else 70))
        ax.tick_params(labelsize=6)
        ax.set_title(f"{e['event_id']}: {e['mean_decel_ms2']:.2f} m/s²", fontsize=7)
    fig.supxlabel("time from braking onset [s]  (grey: braking phase)", fontsize=8)
    fig.supylabel("speed [km/h] (blue) / deceleration [m/s²] (red, dotted = mean)", fontsize=8)
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------------------------------
# comparison with simulator truth (evaluation only)
# --------------------------------------------------------------------------------------------

def truth_stops(truth: pd.DataFrame, v_min: float = 0.0) -> pd.DataFrame:
    """True braking-to-stop manoeuvres in a simulator truth table (``truth/<clip>.csv``).

    A stop is a vehicle's run of ``phase == "brake"`` rows followed by a ``stopped`` row.
    Columns: vehicle_id, t_onset_s (first brake row), t_stop_s (first stopped row, or first
    ``v == 0`` row), x_stop_m, y_stop_m, v0_ms, true_decel_ms2 (mean ``-a`` over the brake rows),
    first_seen_s.
    """
    rows = []
    for vid, d in truth.groupby("vehicle_id", sort=True):
        d = d.sort_values("t")
        ph = d["phase"].astype(str).to_numpy()
        t = d["t"].to_numpy(float)
        i = 0
        while i < len(ph):
            if ph[i] != "brake":
                i += 1
                continue
            j = i
            while j < len(ph) and ph[j] == "brake":
                j += 1
            if j < len(ph) and ph[j] == "stopped":
                b = d.iloc[i:j]
                v0 = float(b["v"].iloc[0])
                if v0 > v_min:
                    rows.append({"vehicle_id": vid, "t_onset_s": float(t[i]),
                                 "t_stop_s": float(t[j]), "x_stop_m": float(d["x"].iloc[j]),
                                 "y_stop_m": float(d["y"].iloc[j]), "v0_ms": v0,
                                 "true_decel_ms2": float(-b["a"].mean()),
                                 "first_seen_s": float(t[0])})
            i = j
    return pd.DataFrame(rows, columns=["vehicle_id", "t_onset_s", "t_stop_s", "x_stop_m",
                                       "y_stop_m", "v0_ms", "true_decel_ms2", "first_seen_s"])


def match_events_to_truth(events: pd.DataFrame, truth: pd.DataFrame, clip: str | None = None,
                          max_dt_s: float = 1.5, max_dist_m: float = 6.0) -> dict:
    """Match detected events to the true stops of one clip (one-to-one, Hungarian on
    distance between stop positions, gated by stop-time difference and distance).

    Parameters
    ----------
    events : DataFrame
        ``events.csv`` rows (only those of ``clip`` when given).
    truth : DataFrame
        ``truth/<clip>.csv``.
    max_dt_s, max_dist_m : float
        Gates on ``|t_stop_event - t_stop_true|`` (s) and on the distance between the event's
        stop position and the truth vehicle's position at the event's stop time (m); the
        tracked reference point (box centre) may sit a few metres from the footprint centre.

    Returns
    -------
    dict
        ``n_true, n_events, n_matched, recall, false_events`` (count of unmatched events),
        ``pairs`` (DataFrame: event_id, vehicle_id, true/estimated mean decel and MFDD,
        dt_onset_s, dt_stop_s), ``missed`` (true stops without event),
        ``unmatched_events``.
    """
    from scipy.optimize import linear_sum_assignment

    ev = events if clip is None else events[events["clip"] == clip]
    ev = ev.reset_index(drop=True)
    ts = truth_stops(truth)
    n_e, n_t = len(ev), len(ts)
    big = 1e9
    cost = np.full((n_e, n_t), big)
    tr_by_vid = {vid: d.sort_values("t") for vid, d in truth.groupby("vehicle_id")}
    for i, e in ev.iterrows():
        for j, s in ts.iterrows():
            if abs(e["t_stop_s"] - s["t_stop_s"]) > max_dt_s:
                continue
            d = tr_by_vid[s["vehicle_id"]]
            k = int(np.argmin(np.abs(d["t"].to_numpy() - e["t_stop_s"])))
            dist = math.hypot(e["x_stop_m"] - d["x"].iloc[k], e["y_stop_m"] - d["y"].iloc[k])
            if dist <= max_dist_m:
                cost[i, j] = dist + abs(e["t_stop_s"] - s["t_stop_s"])
    pairs = []
    mi, mj = set(), set()
    if n_e and n_t:
        r, c = linear_sum_assignment(cost)
        for i, j in zip(r, c):
            if cost[i, j] >= big:
                continue
            e, s = ev.iloc[i], ts.iloc[j]
            mi.add(i)
            mj.add(j)
            pairs.append({"event_id": e["event_id"], "vehicle_id": s["vehicle_id"],
                          "true_decel_ms2": s["true_decel_ms2"],
                          "mean_decel_ms2": e["mean_decel_ms2"],
                          "mfdd_decel_ms2": e["mfdd_decel_ms2"],
                          "dt_onset_s": e["t_onset_s"] - s["t_onset_s"],
                          "dt_stop_s": e["t_stop_s"] - s["t_stop_s"]})
    pairs_df = pd.DataFrame(pairs, columns=["event_id", "vehicle_id", "true_decel_ms2",
                                            "mean_decel_ms2", "mfdd_decel_ms2", "dt_onset_s",
                                            "dt_stop_s"])
    return {
        "n_true": n_t, "n_events": n_e, "n_matched": len(pairs),
        "recall": len(pairs) / n_t if n_t else float("nan"),
        "false_events": n_e - len(mi),
        "pairs": pairs_df,
        "missed": ts.drop(index=list(mj)).reset_index(drop=True),
        "unmatched_events": ev.drop(index=list(mi)).reset_index(drop=True),
    }


def generated_braking_table(scene: Mapping) -> pd.DataFrame:
    """The braking-study stops the simulator generated, from a ``scene.yaml`` mapping:
    vehicles with ``source: braking_study`` (columns vehicle_id, decel_ms2, v0_ms, t_on,
    t_stop); empty when the scene has no braking study."""
    rows = [{"vehicle_id": v.get("id"), "decel_ms2": v.get("decel_ms2"), "v0_ms": v.get("v0_ms"),
             "t_on": v.get("t_on"), "t_stop": v.get("t_stop")}
            for v in (scene.get("vehicles") or [])
            if isinstance(v, Mapping) and v.get("source") == "braking_study"
            and v.get("decel_ms2") is not None]
    return pd.DataFrame(rows, columns=["vehicle_id", "decel_ms2", "v0_ms", "t_on", "t_stop"])


def generated_braking_sample(scene: Mapping) -> np.ndarray:
    """Decelerations (m/s^2, positive) the simulator drew for the braking study, read from a
    ``scene.yaml`` mapping: the vehicles with ``source: braking_study`` (the simulator's
    layout, see :func:`generated_braking_table`); else draws stored under ``braking_study``
    (keys ``draws``, ``decel_ms2``, ``decelerations_ms2`` or ``samples``); else every vehicle
    with ``profile: brake`` and a ``decel_ms2``."""
    tab = generated_braking_table(scene)
    if len(tab):
        return tab["decel_ms2"].to_numpy(float)
    spec = scene.get("spec", scene) if isinstance(scene, Mapping) else {}
    bs = spec.get("braking_study") or scene.get("braking_study") or {}
    if isinstance(bs, Mapping):
        for key in ("draws", "decel_ms2", "decelerations_ms2", "samples", "decels_ms2"):
            val = bs.get(key)
            if isinstance(val, (list, tuple)) and val:
                vals = [v.get("decel_ms2") if isinstance(v, Mapping) else v for v in val]
                return np.asarray(vals, dtype=float)
    vehicles: Iterable = spec.get("vehicles") or scene.get("vehicles") or []
    brakes = [v for v in vehicles if isinstance(v, Mapping) and v.get("profile") == "brake"
              and v.get("decel_ms2") is not None]
    return np.asarray([v["decel_ms2"] for v in brakes], dtype=float)

"""From tracks (image boxes) to metric kinematics on the road plane.

Order of operations (the reference study's best order): **reference point -> projection to the
road plane -> smoothing of positions per gap-free segment -> differentiation -> second
smoothing pass on speed and acceleration**.

Reference point of a box (params ``trajectory.ref_point``)
----------------------------------------------------------
``center``
    Box centre ``((x1+x2)/2, (y1+y2)/2)`` projected with the road-plane homography (the
    study's choice). The box centre is a point *above* the road, so its ground projection lies
    behind the vehicle as seen from the camera, by an amount that grows with distance.
``bottom_center``
    Middle of the bottom edge ``((x1+x2)/2, y2)`` projected: on the ground, but at the vehicle's
    edge nearest to the camera rather than its centre.
``footprint``
    Centre of the ground footprint, estimated by fitting a cuboid of the class's nominal
    dimensions (length, width, height; ``trajectory.vehicle_dims``) to the box: the camera
    (intrinsics and pose) is recovered from the calibrated homography
    (:meth:`lib.camera.PinholeCamera.from_homography`: square pixels, principal point at the
    image centre, focal length from the orthogonality of the road-plane axes, or
    ``calibration.camera.K`` when given); the
    heading is that of the raw trajectory (bottom-centre path, then the fitted path; of the
    whole boxes alone where a track has split or edge-cut ones, whose footprints depend on
    the heading); per box,
    Gauss-Newton on the footprint centre ``(X, Y)`` minimises the pixel differences between
    the cuboid's projected bounding box and the detected box on ``x1``, ``x2``, ``y2`` (and
    ``y1`` with weight ``footprint_top_weight``, 1 by default: background-subtraction boxes
    come out about a pixel too large on every side, and fitting the top edge as well cancels
    that in the far field, where a pixel is decimetres; 0 for detectors whose top edge is
    unreliable). Two passes (heading from the first fit). A track whose footprints lie on a
    straight line (:func:`straight_path`, ``straight_path``: lateral RMS and maximum
    deviation bounded, at least ``min_length_m`` long) is then fitted on that line, one
    unknown per box (:func:`fit_footprint_on_line`): with two, noise and bias of the top and
    bottom edges move the footprint along the line of sight, which off the image centre has
    a component along the road (13 cm per pixel at 62 m range, 28 deg off-axis, in a side
    view). Tracks that turn or change lane keep the free fit. Falls back to
    ``bottom_center`` with a warning when the camera cannot be recovered. Boxes whose width or
    height differs from the fitted nominal vehicle's by more than ``box_gate`` (relative) are
    not measured (blob merged with another vehicle, cut by an occluder, or a stopped vehicle
    fading into a background model), nor are boxes whose size jumps away from their own
    track's (``size_jump``, :func:`size_jumps`: a merge the nominal-size gate lets through),
    with a warning naming the tracks. Split rows with no measured edge (``edges == 0``) carry
    no measurement and are dropped like Kalman-only rows, and so are partial boxes whose
    measured edges fix the position along the travel direction ``partial_sigma_ratio`` times
    worse than a whole box (:func:`partial_sigma_ratio`; e.g. only the left edge of a car
    coming towards the camera: its along-track position would be the tracker's prediction).

Segments and kinematics
-----------------------
Before smoothing, a track that starts shortly after another ends, where that vehicle's motion
leads and with no other candidate, is joined to it (:func:`link_tracks`, ``link_tracks``: a
vehicle the tracker lost for a few frames and started again under a new id); after a first
pass the same test joins segments of different tracks (:func:`link_segments`,
``link_tracks.segments``: a tracker that swapped two vehicles) and the tracks it cut or joined
are computed again. A track is split where ``dt > max(gap_alpha * median(dt), gap_s)``
(:func:`lib.smoothing.split_segments`),
except across a gap where the vehicle stood (positions before and after agree within the
noise, :func:`bridge_standstills`) or one no longer than ``bridge_motion.max_gap_s`` that the
vehicle's own motion explains (the smoothed states of the two sides agree,
:func:`bridge_motion`; a tracker that switched to another vehicle keeps its gap); each
segment is smoothed alone. ``s`` is the cumulative path length of the
smoothed positions (across a gap it continues by the straight-line distance between the
segment ends: a lower bound, flagged by the ``segment`` column); ``v = |dx/dt|`` (= ds/dt of
the smoothed path), then the second pass smooths ``v`` again with the same smoother and takes
``a = dv/dt`` of it (signed along travel; negative while braking). For ``rts`` (the default)
speed and acceleration are states of one joint estimate, so there is no second pass: ``a`` is
the acceleration state projected on the direction of travel. The RTS measurement noise grows
with distance: ``sqrt(meas_sigma_m^2 + (pixel_sigma_px * metres-per-pixel)^2)`` per sample,
from the homography's Jacobian at the box reference point. ``heading`` is
``atan2(vy, vx)`` of the smoothed velocity, held while the vehicle is (nearly) stopped.
"""
from __future__ import annotations

import bisect
import json
import math
import os
import warnings
from pathlib import Path
from typing import Mapping

import numpy as np
import pandas as pd

from . import smoothing
from .camera import CameraError, PinholeCamera

REF_POINTS = ("center", "bottom_center", "footprint")

#: Columns of ``<clip>.kinematics.parquet`` (contract).
KINEMATICS_COLUMNS = ["track_id", "t", "frame", "segment", "x_raw", "y_raw", "x", "y", "s", "v",
                      "a", "heading", "matched", "split", "smoother", "smoother_params",
                      "ref_point"]

class TrajectoryError(ValueError):
    """Bad tracks / params for the trajectory stage (message names the track or key)."""


class TrajectoryWarning(UserWarning):
    """A track or segment was skipped or a fallback was used (message names the track)."""


def section(params: Mapping | None) -> dict:
    """The ``trajectory`` section with the schema defaults filled in, nested blocks included
    (:func:`lib.params.section_params`; accepts full params or the section)."""
    from .params import section_params

    p = dict(params or {})
    if "trajectory" in p and isinstance(p["trajectory"], Mapping):
        p = dict(p["trajectory"])
    elif "crossing" in p:                       # full params without the section
        p = {}
    out = section_params("trajectory", p)
    if out["ref_point"] not in REF_POINTS:
        raise TrajectoryError(f"trajectory.ref_point: {out['ref_point']!r} is not one of "
                              f"{', '.join(REF_POINTS)}")
    smoothing.check_params(out["smoother"], out[out["smoother"]])
    if out["second_pass"] not in ("same", "none"):
        raise TrajectoryError(f"trajectory.second_pass: {out['second_pass']!r} must be same or none")
    return out


# ----------------------------------------------------------------------------------------------
# vehicle models, their image boxes, footprint fit (camera: lib.camera.PinholeCamera)
# ----------------------------------------------------------------------------------------------

def model_points(dims: np.ndarray, shape: str = "sedan") -> np.ndarray:
    """Local points ``(N, P, 3)`` (x forward, y left, z up; m) of a vehicle silhouette.

    ``shape='cuboid'``: the 8 corners of ``L x W x H``. ``shape='sedan'`` (default): a generic
    passenger-car silhouette scaled by the dimensions: lower body over the full length and
    width between the ground clearance (0.19 H) and the belt line (0.59 H); a cabin over
    ``-0.36 L .. 0.16 L`` (half-width 0.46 W at the belt, 0.40 W at the roof; roof ``-0.28 L ..
    0.02 L``); wheels (radius 0.22 H) centred at ``+-0.31 L`` touching the ground. The lowest
    image point of a real vehicle is usually a wheel's ground contact or the bumper's lower
    edge above the ground, not a ground corner of the bounding cuboid, which is why the
    ``sedan`` model removes most of the footprint bias of the cuboid.
    """
    dims = np.asarray(dims, float)
    L, W, H = dims[:, 0:1], dims[:, 1:2], dims[:, 2:3]
    if shape == "cuboid":
        sl = np.array([1, 1, -1, -1, 1, 1, -1, -1], float) / 2
        sw = np.array([1, -1, -1, 1, 1, -1, -1, 1], float) / 2
        sz = np.array([0, 0, 0, 0, 1, 1, 1, 1], float)
        return np.stack([L * sl, W * sw, H * sz], axis=-1)
    pts_l, pts_w, pts_h = [], [], []

    def add(fl, fw, fh):
        pts_l.append(fl), pts_w.append(fw), pts_h.append(fh)

    for xs in (0.5, -0.5):
        for ys in (0.5, -0.5):
            add(xs, ys, 0.19)
            add(xs, ys, 0.59)
    for xs, ys, zs in ((0.16, 0.46, 0.59), (-0.36, 0.46, 0.59), (0.02, 0.40, 1.0),
                       (-0.28, 0.40, 1.0)):
        add(xs, ys, zs)
        add(xs, -ys, zs)
    ang = np.linspace(0, 2 * np.pi, 9)[:-1]
    P = np.stack([np.array(pts_l)[None] * L, np.array(pts_w)[None] * W,
                  np.array(pts_h)[None] * H], axis=-1)
    r = 0.22 * H
    wl, ww, wh = [], [], []
    for cx in (0.31, -0.31):
        for side in (0.5, -0.5):
            wl.append(cx * L + r * np.cos(ang)[None])
            ww.append(np.broadcast_to(side * W, (len(W), 8)))
            wh.append(r + r * np.sin(ang)[None])
    Wp = np.stack([np.concatenate(wl, 1), np.concatenate(ww, 1), np.concatenate(wh, 1)], -1)
    return np.concatenate([P, Wp], axis=1)


def vehicle_world_points(xy: np.ndarray, heading: np.ndarray, dims: np.ndarray,
                         shape: str = "sedan") -> np.ndarray:
    """Silhouette points ``(N, P, 3)`` [m] in the world for footprint centres ``xy (N, 2)``,
    headings ``(N,)`` [rad] and dimensions ``(N, 3)`` (see :func:`model_points`)."""
    loc = model_points(dims, shape)
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    X = xy[:, 0:1] + c * loc[..., 0] - s * loc[..., 1]
    Y = xy[:, 1:2] + s * loc[..., 0] + c * loc[..., 1]
    return np.stack([X, Y, loc[..., 2]], axis=-1)


def cuboid_boxes(camera: PinholeCamera, xy, heading, dims, shape: str = "cuboid") -> np.ndarray:
    """Image bounding boxes ``(N, 4)`` = x1, y1, x2, y2 [px] of vehicle models
    (``shape='cuboid'`` or ``'sedan'``, see :func:`model_points`)."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    heading = np.broadcast_to(np.asarray(heading, float), (len(xy),))
    dims = np.broadcast_to(np.asarray(dims, float), (len(xy), 3))
    uv = camera.project_homogeneous(vehicle_world_points(xy, heading, dims, shape))
    return np.column_stack([uv[..., 0].min(1), uv[..., 1].min(1), uv[..., 0].max(1),
                            uv[..., 1].max(1)])


def fit_footprint(camera: PinholeCamera, boxes, heading, dims, init_xy, top_weight: float = 0.0,
                  iterations: int = 10, shape: str = "sedan", measured=None) -> np.ndarray:
    """Footprint centres ``(N, 2)`` [m] whose projected cuboid boxes best match ``boxes``.

    Vectorised Gauss-Newton (2 unknowns per box, numerical Jacobian, step-halving) on the pixel
    residuals of ``x1, y1, x2, y2`` with weights ``(1, top_weight, 1, 1)``; ``measured``
    ``(N, 4)`` bool zeroes the weight of edges that were not measured (the predicted inner
    edges of a split blob part), so such a box is fitted to its measured edges only.
    """
    boxes = np.asarray(boxes, float).reshape(-1, 4)
    N = len(boxes)
    heading = np.broadcast_to(np.asarray(heading, float), (N,))
    dims = np.broadcast_to(np.asarray(dims, float), (N, 3))
    wts = _edge_weights(top_weight, measured, N)
    xy = np.asarray(init_xy, float).reshape(-1, 2).copy()
    return _fit_boxes(lambda p: (cuboid_boxes(camera, p, heading, dims, shape) - boxes) * wts,
                      xy, iterations)


def _edge_weights(top_weight: float, measured, n: int) -> np.ndarray:
    """Weights of the ``x1, y1, x2, y2`` pixel residuals: ``(1, top_weight, 1, 1)``, zero
    for edges that were not measured (``measured (n, 4)`` bool, None = all)."""
    wts = np.array([1.0, float(top_weight), 1.0, 1.0])
    if measured is not None:
        wts = wts[None, :] * np.asarray(measured, dtype=bool).reshape(n, 4)
    return wts


def _fit_boxes(resid, x: np.ndarray, iterations: int, eps: float = 1e-3) -> np.ndarray:
    """Per-box Gauss-Newton on pixel residuals ``resid(x) (N, 4)`` of unknowns ``x (N, k)``:
    numerical Jacobian (step ``eps``), normal equations ``(J^T J + 1e-9 I) dx = -J^T r``,
    up to 6 halvings of a step that raises a box's cost (a box keeps its value where none
    lowers it); stops when every step is below 1e-4."""
    N, k = x.shape
    r = resid(x)
    cost = np.nansum(r * r, axis=1)
    for _ in range(iterations):
        J = np.empty((N, r.shape[1], k))
        for j in range(k):
            d = np.zeros(k)
            d[j] = eps
            J[:, :, j] = (resid(x + d) - r) / eps
        JtJ = np.einsum("nik,nil->nkl", J, J) + 1e-9 * np.eye(k)
        Jtr = np.einsum("nik,ni->nk", J, r)
        step = -np.linalg.solve(JtJ, Jtr[..., None])[..., 0]
        step = np.where(np.isfinite(step), step, 0.0)
        alpha = np.ones(N)
        for _h in range(6):
            cand = x + alpha[:, None] * step
            rc = resid(cand)
            cc = np.nansum(rc * rc, axis=1)
            ok = cc <= cost
            if ok.all():
                break
            alpha = np.where(ok, alpha, alpha / 2)
        cand = x + alpha[:, None] * step
        rc = resid(cand)
        cc = np.nansum(rc * rc, axis=1)
        better = cc <= cost
        x = np.where(better[:, None], cand, x)
        r = np.where(better[:, None], rc, r)
        cost = np.where(better, cc, cost)
        if np.all(np.abs(alpha[:, None] * step) < 1e-4):
            break
    return x


def fit_footprint_on_line(camera: PinholeCamera, boxes, p0, u, dims, top_weight: float = 0.0,
                          iterations: int = 10, shape: str = "sedan", measured=None
                          ) -> np.ndarray:
    """Footprint centres ``(N, 2)`` [m] constrained to a straight path: ``xy = p0 + lam u``
    with ``p0 (N, 2)`` the starting points on the path and ``u (2,)`` its unit direction (also
    the cuboid's heading); one unknown ``lam`` per box, fitted like :func:`fit_footprint`
    (pixel residuals of ``x1, y1, x2, y2`` with weights ``(1, top_weight, 1, 1)``, zero for
    unmeasured edges; Gauss-Newton with step halving).

    Why: with two free unknowns, an error of the box's top or bottom edge moves the footprint
    along the line of sight. Where the line of sight is oblique to the road, that has a
    component along the travel direction of ``dr sin(theta)`` (``dr`` the range error, about
    ``r^2 / (f h)`` per pixel: 0.27 m at 62 m range, focal 1400 px and 10 m height, so 13 cm
    per pixel 28 deg off the travel normal). On the path the lateral position is fixed, and
    the same pixel error moves ``lam`` only by what the box's own along-path change in that
    edge allows (0.5 px of top / bottom noise: 4.8 cm -> 0.4 cm along the road in the test
    geometry). A *bias* of the edges common to the whole track still shifts the line itself
    sideways, and that shift reaches the along-path positions in proportion to the tangent
    of the off-axis angle, which changes as the vehicle crosses the image.
    """
    boxes = np.asarray(boxes, float).reshape(-1, 4)
    N = len(boxes)
    p0 = np.asarray(p0, float).reshape(N, 2)
    u = np.asarray(u, float).reshape(2)
    heading = np.full(N, math.atan2(u[1], u[0]))
    dims = np.broadcast_to(np.asarray(dims, float), (N, 3))
    wts = _edge_weights(top_weight, measured, N)
    lam = _fit_boxes(lambda x: (cuboid_boxes(camera, p0 + x * u[None, :], heading, dims, shape)
                                - boxes) * wts, np.zeros((N, 1)), iterations)
    return p0 + lam * u[None, :]


def straight_path(xy: np.ndarray, whole: np.ndarray, min_length_m: float, max_rms_m: float,
                  max_dev_m: float) -> tuple[np.ndarray, np.ndarray] | None:
    """A track's straight path, when it drove one: the total-least-squares line through the
    footprints of its whole boxes (one pass that leaves out those beyond 3 robust sigma).
    Returns ``(point, unit direction)`` when the line is at least ``min_length_m`` long and
    the lateral deviations of the kept footprints have an RMS <= ``max_rms_m`` and a maximum
    <= ``max_dev_m`` (a turning or lane-changing vehicle fails these), else None."""
    P = xy[whole & np.isfinite(xy).all(axis=1)]
    if len(P) < 10:
        return None
    keep = np.ones(len(P), dtype=bool)
    for _ in range(2):
        if keep.sum() < 10:
            return None
        c = P[keep].mean(axis=0)
        _, _, vt = np.linalg.svd(P[keep] - c, full_matrices=False)
        u, n = vt[0], np.array([-vt[0][1], vt[0][0]])
        lat = (P - c) @ n
        med = float(np.median(lat[keep]))
        mad = 1.4826 * float(np.median(np.abs(lat[keep] - med)))
        keep = np.abs(lat - med) <= max(3 * mad, 0.05)
    if keep.sum() < 10 or np.ptp((P[keep] - c) @ u) < min_length_m:
        return None
    lat = (P[keep] - c) @ n
    if float(np.sqrt(np.mean(lat ** 2))) > max_rms_m or float(np.abs(lat).max()) > max_dev_m:
        return None
    return c, u


def dims_for(classes, overrides: Mapping | None = None) -> np.ndarray:
    """Nominal dimensions ``(N, 3)`` [m] for an array of class names (unknown -> ``default``):
    ``overrides`` (params ``trajectory.vehicle_dims``) over the schema defaults of that key."""
    from .params import defaults

    table = {**defaults("trajectory", "vehicle_dims"),
             **{k: list(v) for k, v in (overrides or {}).items()}}
    classes = np.asarray(classes, dtype=object)
    out = np.empty((len(classes), 3))
    for name in pd.unique(classes):
        out[classes == name] = table.get(str(name), table["default"])
    return out


def heading_from_path(t: np.ndarray, xy: np.ndarray, window_s: float = 1.0,
                      min_disp_m: float = 0.5) -> np.ndarray:
    """Direction of travel ``(n,)`` [rad] of a raw path: displacement of the moving average
    (over ``window_s``) across ``window_s`` centred on each sample; held (forward/backward filled) where the displacement is below
    ``min_disp_m`` (stopped vehicle or noise); 0 when the vehicle never moves that far."""
    n = len(t)
    if n < 2:
        return np.zeros(n)
    # moving average over +-window/2 first (raw positions of far vehicles are noisy)
    a0 = np.searchsorted(t, t - window_s / 2, side="left")
    a1 = np.searchsorted(t, t + window_s / 2, side="right")
    c = np.concatenate([np.zeros((1, 2)), np.cumsum(xy, axis=0)])
    xy = (c[a1] - c[a0]) / (a1 - a0)[:, None]
    lo = np.searchsorted(t, t - window_s / 2, side="left")
    hi = np.clip(np.searchsorted(t, t + window_s / 2, side="right") - 1, 0, n - 1)
    d = xy[hi] - xy[lo]
    ok = np.hypot(d[:, 0], d[:, 1]) >= min_disp_m
    if not ok.any():
        d = xy[-1] - xy[0]
        return np.full(n, float(np.arctan2(d[1], d[0])) if np.hypot(*d) > 0 else 0.0)
    h = pd.Series(np.where(ok, np.arctan2(d[:, 1], d[:, 0]), np.nan)).ffill().bfill()
    return h.to_numpy()


# ----------------------------------------------------------------------------------------------
# projection of tracks
# ----------------------------------------------------------------------------------------------

def _h_image_to_world(calibration) -> np.ndarray:
    H = getattr(calibration, "H_image_to_world", None)
    if H is None:
        H = getattr(calibration, "H")
    return np.asarray(H, float)


class HomographyCalibration:
    """Minimal stand-in for :class:`lib.calibration.Calibration`: a plain homography.

    Parameters
    ----------
    H_image_to_world : ndarray (3, 3)
    image_size : (w, h), optional
    camera : dict, optional
        ``{"K": 3x3}``.
    """

    def __init__(self, H_image_to_world, image_size=None, camera=None):
        self.H_image_to_world = np.asarray(H_image_to_world, float)
        self.image_size = image_size
        self.camera = camera

    def image_to_world(self, uv, warn: bool = True) -> np.ndarray:
        uv = np.asarray(uv, float).reshape(-1, 2)
        p = np.column_stack([uv, np.ones(len(uv))]) @ self.H_image_to_world.T
        return p[:, :2] / p[:, 2:3]


def camera_of(calibration) -> PinholeCamera:
    """Pinhole camera of a calibration (``camera.K`` when known, else from ``H``).

    Raises
    ------
    TrajectoryError
        The camera cannot be recovered (:meth:`lib.camera.PinholeCamera.from_homography`).
    """
    cam = getattr(calibration, "camera", None) or {}
    K = cam.get("K") if isinstance(cam, Mapping) else None
    try:
        return PinholeCamera.from_homography(_h_image_to_world(calibration),
                                             image_size=getattr(calibration, "image_size", None),
                                             K=None if K is None else np.asarray(K, float))
    except CameraError as exc:
        raise TrajectoryError(f"footprint: {exc}") from exc


def _undistort(calibration, uv: np.ndarray) -> np.ndarray:
    cam = getattr(calibration, "camera", None)
    if not cam or not any(cam.get("dist") or []):
        return uv
    try:
        from .calibration import undistort_px
    except ImportError:  # pragma: no cover
        return uv
    return undistort_px(uv, cam)


def reference_uv(boxes: np.ndarray, ref_point: str) -> np.ndarray:
    """Image reference point ``(N, 2)`` of boxes ``(N, 4)`` for ``center``/``bottom_center``."""
    boxes = np.asarray(boxes, float)
    uc = (boxes[:, 0] + boxes[:, 2]) / 2
    if ref_point == "center":
        return np.column_stack([uc, (boxes[:, 1] + boxes[:, 3]) / 2])
    if ref_point in ("bottom_center", "footprint"):
        return np.column_stack([uc, boxes[:, 3]])
    raise TrajectoryError(f"trajectory.ref_point: {ref_point!r} is not one of {', '.join(REF_POINTS)}")


def project_tracks(tracks: pd.DataFrame, calibration, params: Mapping | None = None,
                   ref_point: str | None = None) -> pd.DataFrame:
    """Road-plane positions of every track row.

    Parameters
    ----------
    tracks : DataFrame
        ``frame, t, track_id, class, score, x1, y1, x2, y2, matched`` (tracks contract).
    calibration : Calibration-like
        ``image_to_world(uv)`` and ``H_image_to_world`` (or ``H``), optional ``image_size``,
        ``camera``.
    params : dict
        ``trajectory`` section (or full params).
    ref_point : str, optional
        Overrides ``params['ref_point']``.

    Returns
    -------
    DataFrame
        ``track_id, frame, t, class, matched, x_raw, y_raw, ref_point`` sorted by track and time;
        rows dropped: unmatched and those with no measured edge (``edges == 0``: a split part
        inside a blob, placed by its prediction alone; unless ``use_unmatched``), non-finite
        boxes (warning naming the track).
    """
    P = section(params)
    ref = ref_point or P["ref_point"]
    need = ["frame", "t", "track_id", "x1", "y1", "x2", "y2"]
    miss = [c for c in need if c not in tracks.columns]
    if miss:
        raise TrajectoryError(f"tracks table: missing column(s) {', '.join(miss)}")
    df = tracks.copy()
    if "matched" not in df:
        df["matched"] = True
    if "class" not in df:
        df["class"] = "car"
    if not P["use_unmatched"]:
        df = df[df["matched"].astype(bool)]
        if "edges" in df:            # a split part inside a blob: no edge of it was measured
            df = df[df["edges"].to_numpy(np.int64) != 0]
    bad = ~np.isfinite(df[["t", "x1", "y1", "x2", "y2"]].to_numpy(float)).all(axis=1)
    if bad.any():
        ids = sorted(df.loc[bad, "track_id"].unique().tolist())
        warnings.warn(f"tracks: {int(bad.sum())} row(s) with NaN box/time dropped (tracks "
                      f"{ids[:10]})", TrajectoryWarning, stacklevel=2)
        df = df[~bad]
    size = getattr(calibration, "image_size", None)
    mg = float(P["border_margin_px"])
    if size and mg >= 0 and len(df):
        w_img, h_img = float(size[0]), float(size[1])
        cut = ((df["x1"] <= mg) | (df["y1"] <= mg) | (df["x2"] >= w_img - mg)
               | (df["y2"] >= h_img - mg)).to_numpy()
        df = df[~cut]
    df = df.sort_values(["track_id", "t"], kind="stable").reset_index(drop=True)
    boxes = df[["x1", "y1", "x2", "y2"]].to_numpy(float)
    uv = reference_uv(boxes, ref)
    xy = calibration.image_to_world(uv, warn=False) if _accepts_warn(calibration) \
        else calibration.image_to_world(uv)
    xy = np.asarray(xy, float).reshape(-1, 2)
    used = ref
    if ref == "footprint" and len(df):
        try:
            cam = camera_of(calibration)
        except TrajectoryError as exc:
            warnings.warn(f"{exc}; using bottom_center for every track", TrajectoryWarning,
                          stacklevel=2)
            cam = None
            used = "bottom_center"
        if cam is not None:
            xy, ratio, meas, along = _footprints(df, boxes, xy, cam, P, calibration)
            g = float(P["box_gate"])
            bad = np.zeros(len(df), dtype=bool)
            pr = float(P["partial_sigma_ratio"])
            if pr > 0:
                weak = along > pr
                _warn_dropped(df, weak, "partial box(es) whose measured edges do not fix the "
                              f"position along the travel direction (partial_sigma_ratio={pr:g})")
                bad |= weak
            if P["size_jump"]["enabled"]:
                sj = P["size_jump"]
                jump = size_jumps(df["track_id"].to_numpy(), df["t"].to_numpy(float), boxes,
                                  ratio, meas, sj["rel"], sj["window_s"],
                                  sj["k_sigma"] * float(P["pixel_sigma_px"]))
                _warn_dropped(df, jump, "box(es) whose size jumps away from their track's "
                              "(size_jump; a blob merged with another vehicle)")
                bad |= jump
            if g > 0:
                gate = ~((ratio > 1.0 / (1.0 + g)) & (ratio < 1.0 + g)).all(axis=1)
                _warn_dropped(df, gate, "box(es) whose width or height differs from the "
                              "class's nominal vehicle at the fitted position by more than "
                              f"box_gate={g:g} (merged, truncated or fading blobs)")
                bad |= gate
            if bad.any():
                keep = ~bad
                df, boxes, xy, uv = df[keep].reset_index(drop=True), boxes[keep], xy[keep], uv[keep]
    mpp = metres_per_pixel(_h_image_to_world(calibration), uv)
    out = pd.DataFrame({
        "track_id": df["track_id"].to_numpy(np.int64),
        "frame": df["frame"].to_numpy(np.int64),
        "t": df["t"].to_numpy(float),
        "class": df["class"].astype(str).to_numpy(),
        "matched": df["matched"].astype(bool).to_numpy(),
        "split": (df["split"].astype(bool).to_numpy() if "split" in df
                  else np.zeros(len(df), dtype=bool)),
        "x_raw": xy[:, 0], "y_raw": xy[:, 1],
        "mpp_x": mpp[:, 0], "mpp_y": mpp[:, 1],
    })
    out["ref_point"] = used
    return out


def _warn_dropped(df: pd.DataFrame, mask: np.ndarray, what: str) -> None:
    """Warn that the ``mask`` rows of ``df`` (``what``) are not measured, naming their tracks."""
    if mask.any():
        ids = sorted(df.loc[mask, "track_id"].unique().tolist())
        warnings.warn(f"{int(mask.sum())} {what} not measured; tracks {ids[:10]}",
                      TrajectoryWarning, stacklevel=3)


def metres_per_pixel(H_image_to_world: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Road-plane standard deviation ``(N, 2)`` [m] along x and y caused by 1 px of isotropic
    image noise at ``uv (N, 2)``: ``sqrt(diag(J J^T))`` of the homography's Jacobian."""
    H = np.asarray(H_image_to_world, float)
    uv = np.asarray(uv, float).reshape(-1, 2)
    p = np.column_stack([uv, np.ones(len(uv))]) @ H.T
    w = p[:, 2:3]
    xy = p[:, :2] / w
    # d(xy)/d(uv) = (H[:2, :2] - xy * H[2, :2]) / w
    J = (H[None, :2, :2] - xy[:, :, None] * H[None, 2:3, :2]) / w[:, :, None]
    return np.sqrt(np.einsum("nij,nij->ni", J, J))


def along_track_sigma(H_image_to_world: np.ndarray, xy: np.ndarray, heading: np.ndarray,
                      pixel_sigma_px) -> np.ndarray:
    """Standard deviation (m) along the direction of travel of road-plane positions measured
    with isotropic image noise.

    With ``J = d(xy)/d(uv)`` the homography's Jacobian at the position's pixel and ``h`` the
    unit heading, ``sigma = pixel_sigma_px * |J^T h|`` (the square root of ``h^T J J^T h``
    times the pixel variance).

    Parameters
    ----------
    H_image_to_world : (3, 3) array
    xy : (N, 2) array
        Road-plane positions, m.
    heading : (N,) array
        Direction of travel, rad.
    pixel_sigma_px : float or (N,) array
        Image noise per axis, px.
    """
    g = along_track_gradient(H_image_to_world, xy, heading)
    return np.asarray(pixel_sigma_px, float) * np.hypot(g[:, 0], g[:, 1])


def along_track_gradient(H_image_to_world: np.ndarray, xy: np.ndarray, heading: np.ndarray
                         ) -> np.ndarray:
    """Along-track metres per pixel of image motion: ``g = J^T h`` (N, 2), m/px.

    ``J = d(xy)/d(uv)`` is the homography's Jacobian at each position's pixel and ``h`` the
    unit heading; an image shift ``du`` (px) of the measured point moves the position along
    the track by ``g . du``. An image bias ``beta`` that all samples of a track share
    (isotropic, sd ``b`` px per axis) thus gives along-track errors of covariance
    ``b^2 G G^T`` (:func:`lib.events.box_bias_covariance`).
    """
    H = np.asarray(H_image_to_world, float)
    xy = np.asarray(xy, float).reshape(-1, 2)
    p = np.column_stack([xy, np.ones(len(xy))]) @ np.linalg.inv(H).T
    uv = p[:, :2] / p[:, 2:3]
    q = np.column_stack([uv, np.ones(len(uv))]) @ H.T
    w = q[:, 2:3]
    J = (H[None, :2, :2] - (q[:, :2] / w)[:, :, None] * H[None, 2:3, :2]) / w[:, :, None]
    h = np.column_stack([np.cos(heading), np.sin(heading)])
    return np.einsum("nij,ni->nj", J, h)                  # J^T h


def _accepts_warn(cal) -> bool:
    import inspect

    try:
        return "warn" in inspect.signature(cal.image_to_world).parameters
    except (TypeError, ValueError):
        return False


def _measured_edges(df: pd.DataFrame) -> np.ndarray:
    """(N, 4) bool: measured box edges of tracks rows (``edges`` bitmask of the tracks
    contract; all four when the column is absent)."""
    if "edges" not in df:
        return np.ones((len(df), 4), dtype=bool)
    c = df["edges"].to_numpy(np.int64).reshape(-1, 1)
    return (c & np.array([1, 2, 4, 8])) > 0


def size_jumps(track_id: np.ndarray, t: np.ndarray, boxes: np.ndarray, ratio: np.ndarray,
               measured: np.ndarray, rel: float = 0.25, window_s: float = 1.0,
               edge_sigma_px: float = 6.0) -> np.ndarray:
    """Boxes whose size jumps away from their own track's: merged blobs a nominal-size gate
    lets through.

    ``ratio`` (``(N, 2)``: detected over model box width and height at the fitted position)
    is steady along one vehicle's track whatever its real size; a blob merged with a
    vehicle behind or beside it for a few frames makes it jump. Per track and dimension
    (where both of its edges were measured), with ``m`` the median of ``log ratio`` over the
    track's rows within ``window_s / 2`` either side::

        |log ratio_i - m| > log(1 + max(rel, edge_sigma_px * sqrt(2) / size_i))     (1)

    flags row ``i`` (``size_i`` the box's width or height, px: the edge noise of a small box
    allows larger relative changes). Windows with fewer than 5 measured rows are not
    judged. Raising ``rel`` or ``edge_sigma_px`` flags fewer boxes.

    Returns
    -------
    (N,) bool array
        True where (1) holds for width or height.
    """
    n = len(t)
    out = np.zeros(n, dtype=bool)
    if n == 0:
        return out
    size = np.column_stack([boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]])
    ok_dim = np.column_stack([measured[:, 0] & measured[:, 2], measured[:, 1] & measured[:, 3]])
    with np.errstate(divide="ignore", invalid="ignore"):
        lr = np.log(ratio)
    ok_dim &= np.isfinite(lr) & (size > 0)
    starts = np.flatnonzero(np.r_[True, track_id[1:] != track_id[:-1]])
    ends = np.r_[starts[1:], n]
    for a, b in zip(starts, ends):
        tt = t[a:b]
        lo = np.searchsorted(tt, tt - window_s / 2, side="left")
        hi = np.searchsorted(tt, tt + window_s / 2, side="right")
        for d in range(2):
            ok = ok_dim[a:b, d]
            x = lr[a:b, d]
            for i in np.flatnonzero(ok):
                w = x[lo[i]:hi[i]][ok[lo[i]:hi[i]]]
                if w.size < 5:
                    continue
                tol = np.log1p(max(rel, edge_sigma_px * np.sqrt(2.0) / size[a + i, d]))
                if abs(x[i] - np.median(w)) > tol:
                    out[a + i] = True
    return out


def partial_sigma_ratio(camera: PinholeCamera, xy: np.ndarray, heading: np.ndarray,
                        dims: np.ndarray, measured: np.ndarray, top_weight: float = 1.0,
                        shape: str = "sedan", eps: float = 1e-3) -> np.ndarray:
    """How much worse a partial box fixes the position along the direction of travel than a
    whole box of the same vehicle at the same place (``(N,)``, 1 for a whole box).

    With ``J`` the ``(4, 2)`` Jacobian of the projected box ``(x1, y1, x2, y2)`` with respect
    to the footprint centre (px/m, numerical), rotated into along-track / cross-track axes
    ``(h, n)`` (``h`` the unit heading), and ``W = diag(w * m)`` the fit's edge weights
    ``w = (1, top_weight, 1, 1)`` times the measured-edge mask ``m``, the information matrix
    of the footprint fit is ``A = J^T W J / sigma_px^2`` and the along-track variance, the
    cross-track position being fitted as well, is the inverse of its Schur complement::

        var_h = sigma_px^2 / (A_hh - A_hn^2 / A_nn)                                  (1)

    The ratio returned is ``sqrt(var_h(m) / var_h(all four edges))``; ``inf`` where the
    measured edges do not fix the along-track position at all (one measured edge, or edges
    that only move across the travel direction): such a part is placed by the tracker's
    predicted inner edges, which run ahead of a braking vehicle.
    """
    xy = np.asarray(xy, float).reshape(-1, 2)
    N = len(xy)
    heading = np.broadcast_to(np.asarray(heading, float), (N,))
    dims = np.broadcast_to(np.asarray(dims, float), (N, 3))
    h = np.column_stack([np.cos(heading), np.sin(heading)])
    n = np.column_stack([-h[:, 1], h[:, 0]])
    b0 = cuboid_boxes(camera, xy, heading, dims, shape)
    J = np.empty((N, 4, 2))
    for k, d in enumerate((h, n)):
        J[:, :, k] = (cuboid_boxes(camera, xy + eps * d, heading, dims, shape) - b0) / eps
    w = np.array([1.0, float(top_weight), 1.0, 1.0])

    def var_h(wt):
        A = np.einsum("nik,ni,nil->nkl", J, wt, J)
        with np.errstate(divide="ignore", invalid="ignore"):
            schur = A[:, 0, 0] - np.where(A[:, 1, 1] > 0, A[:, 0, 1] ** 2 / A[:, 1, 1], 0.0)
            tol = 1e-9 * np.maximum(A[:, 0, 0], 1e-12)
            return np.where(schur > tol, 1.0 / schur, np.inf)

    v_all = var_h(np.broadcast_to(w, (N, 4)))
    v_m = var_h(w[None, :] * np.asarray(measured, dtype=bool).reshape(N, 4))
    with np.errstate(invalid="ignore"):
        r = np.sqrt(v_m / v_all)
    return np.where(np.isfinite(r), r, np.inf)


def _track_heading(t: np.ndarray, xy: np.ndarray, whole: np.ndarray, window_s: float
                   ) -> np.ndarray:
    """Footprint heading of one track. Where it has rows with an unmeasured box edge (split
    or edge-cut boxes), the heading is :func:`heading_from_path` of the whole rows alone
    (four measured edges; held where they moved less than 2 m within ``window_s``), carried
    to every row by time (the nearest earlier whole row, else the next); otherwise that of
    all rows.

    A partial box fixes only some edges, so its footprint depends on the heading; were the
    heading taken from those footprints as well, a standing vehicle's partial boxes would
    turn it and move their own footprints by decimetres from one frame to the next (and the
    events stage would see a vehicle rolling on after its stop). The 2 m hold keeps the
    direction of the last clear movement: over 0.5 m the lateral noise of a far vehicle's
    positions turns it by degrees."""
    if whole.sum() < 2 or whole.all():
        return heading_from_path(t, xy, window_s)
    hw = heading_from_path(t[whole], xy[whole], window_s, min_disp_m=2.0)
    k = np.searchsorted(t[whole], t, side="right") - 1
    return hw[np.clip(k, 0, len(hw) - 1)]


def _footprints(df, boxes, xy0, cam, P, calibration
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Footprint centres ``(N, 2)`` (m), detected / model box size ratios ``(N, 2)`` (width,
    height; 1 where a dimension has an unmeasured edge), the measured-edge mask ``(N, 4)`` and
    the along-track sigma ratio of partial boxes (:func:`partial_sigma_ratio`, ``(N,)``)."""
    boxes_u = boxes.copy()
    cam_d = getattr(calibration, "camera", None)
    if cam_d and any((cam_d.get("dist") or [])):
        c1 = _undistort(calibration, boxes[:, :2])
        c2 = _undistort(calibration, boxes[:, 2:])
        boxes_u = np.column_stack([c1, c2])
    dims = dims_for(df["class"].to_numpy(), P["vehicle_dims"])
    meas = _measured_edges(df)
    whole = meas.all(axis=1)
    t = df["t"].to_numpy(float)
    tid = df["track_id"].to_numpy()
    starts = np.flatnonzero(np.r_[True, tid[1:] != tid[:-1]])
    ends = np.r_[starts[1:], len(tid)]
    xy = xy0.copy()
    for _ in range(max(1, int(P["footprint_iterations"]))):
        heading = np.empty(len(t))
        for a, b in zip(starts, ends):
            heading[a:b] = _track_heading(t[a:b], xy[a:b], whole[a:b], P["heading_window_s"])
        xy = fit_footprint(cam, boxes_u, heading, dims, xy0, P["footprint_top_weight"],
                           shape=P["footprint_model"], measured=meas)
    sp = P["straight_path"]
    if sp["enabled"]:
        for a, b in zip(starts, ends):
            line = straight_path(xy[a:b], whole[a:b], float(sp["min_length_m"]),
                                 float(sp["max_rms_m"]), float(sp["max_dev_m"]))
            if line is None:
                continue
            c, u = line
            if float(np.median(np.cos(heading[a:b]) * u[0] + np.sin(heading[a:b]) * u[1])) < 0:
                u = -u                      # the direction of travel
            p0 = c + ((xy[a:b] - c) @ u)[:, None] * u[None, :]
            xy[a:b] = fit_footprint_on_line(cam, boxes_u[a:b], p0, u, dims[a:b],
                                            P["footprint_top_weight"],
                                            shape=P["footprint_model"], measured=meas[a:b])
            heading[a:b] = math.atan2(u[1], u[0])
    mb = cuboid_boxes(cam, xy, heading, dims, P["footprint_model"])
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.column_stack([(boxes_u[:, 2] - boxes_u[:, 0]) / (mb[:, 2] - mb[:, 0]),
                                 (boxes_u[:, 3] - boxes_u[:, 1]) / (mb[:, 3] - mb[:, 1])])
    ratio = np.nan_to_num(ratio, nan=0.0)
    # a size is only checked where both of its edges were measured
    ratio[~(meas[:, 0] & meas[:, 2]), 0] = 1.0
    ratio[~(meas[:, 1] & meas[:, 3]), 1] = 1.0
    along = np.ones(len(t))
    part = ~whole
    if part.any():
        along[part] = partial_sigma_ratio(cam, xy[part], heading[part], dims[part], meas[part],
                                          P["footprint_top_weight"], P["footprint_model"])
    return xy, ratio, meas, along


# ----------------------------------------------------------------------------------------------
# kinematics
# ----------------------------------------------------------------------------------------------

def smoother_params(P: Mapping) -> dict:
    """The parameters of the selected smoother (defaults filled)."""
    return smoothing.check_params(P["smoother"], P[P["smoother"]])


def kinematics(positions: pd.DataFrame, params: Mapping | None = None) -> pd.DataFrame:
    """Smooth projected positions per track and segment; derive s, v, a, heading.

    Parameters
    ----------
    positions : DataFrame
        Output of :func:`project_tracks` (``track_id, frame, t, matched, x_raw, y_raw,
        ref_point``).
    params : dict
        ``trajectory`` section (or full params).

    Returns
    -------
    DataFrame
        Columns :data:`KINEMATICS_COLUMNS`. Tracks shorter than ``min_track_s`` and segments
        too short for the smoother are skipped with a :class:`TrajectoryWarning` naming the
        track; a track with duplicated timestamps raises :class:`TrajectoryError`.
    """
    P = section(params)
    method = P["smoother"]
    sp = smoother_params(P)
    sp_json = json.dumps(sp, sort_keys=True)
    frames = []
    if len(positions) == 0:
        return _empty_kinematics()
    pos = positions.sort_values(["track_id", "t"], kind="stable")
    for tid, g in pos.groupby("track_id", sort=True):
        t = g["t"].to_numpy(float)
        xy = g[["x_raw", "y_raw"]].to_numpy(float)
        fin = np.isfinite(xy).all(axis=1)
        if not fin.all():
            warnings.warn(f"track {tid}: {int((~fin).sum())} non-finite projected position(s) "
                          f"dropped (beyond the horizon?)", TrajectoryWarning, stacklevel=2)
            g, t, xy = g[fin], t[fin], xy[fin]
        if len(t) >= 2 and np.any(np.diff(t) <= 0):
            k = int(np.flatnonzero(np.diff(t) <= 0)[0])
            raise TrajectoryError(f"track {tid}: duplicated or non-monotonic timestamps at "
                                  f"t={t[k]:.6g} s (frames {g['frame'].iloc[k]}, "
                                  f"{g['frame'].iloc[k + 1]})")
        if len(t) < smoothing.MIN_SAMPLES or t[-1] - t[0] < P["min_track_s"]:
            warnings.warn(f"track {tid} skipped: {len(t)} sample(s) over "
                          f"{(t[-1] - t[0]) if len(t) else 0:.3g} s (< min_track_s="
                          f"{P['min_track_s']} s or < {smoothing.MIN_SAMPLES} samples)",
                          TrajectoryWarning, stacklevel=2)
            continue
        seg = smoothing.split_segments(t, P["gap_alpha"], P["gap_s"])
        sig_xy = None
        if P["pixel_sigma_px"] > 0 and {"mpp_x", "mpp_y"} <= set(g.columns):
            px = np.full(len(g), float(P["pixel_sigma_px"]))
            if P["split_sigma_px"] > 0 and "split" in g:
                px[g["split"].to_numpy(bool)] = float(P["split_sigma_px"])
            pix = px[:, None] * g[["mpp_x", "mpp_y"]].to_numpy(float)
            floor = float(sp["meas_sigma_m"]) if method == "rts" else 0.0   # m; rts only
            sig_xy = np.sqrt(floor ** 2 + pix ** 2)
        jp = P["jumps"]
        raw = xy
        if jp["enabled"]:
            # lone jumps first (a clean step would otherwise make the samples on either side
            # of it look off a line through both levels), then samples off the local motion
            # (a point flickering between two places), then the jumps those leave alone
            xy, sizes = _remove_jumps(t, xy, seg, jp, sig_xy)
            if jp["outlier_half_window"] > 0:
                bad = position_outliers(t, xy, seg, jp["outlier_half_window"], jp["k_sigma"],
                                        jp["min_m"], jp["max_accel_ms2"], sig_xy)
                if bad.any():
                    warnings.warn(f"track {tid}: {int(bad.sum())} outlying position(s) "
                                  "dropped before smoothing (the reference point left the "
                                  "vehicle's path for a few frames; trajectory.jumps)",
                                  TrajectoryWarning, stacklevel=2)
                    keep = ~bad
                    g, t, xy, seg, raw = g[keep], t[keep], xy[keep], seg[keep], raw[keep]
                    if sig_xy is not None:
                        sig_xy = sig_xy[keep]
                    xy, more = _remove_jumps(t, xy, seg, jp, sig_xy)
                    sizes = np.r_[sizes, more]
            if len(sizes):
                warnings.warn(f"track {tid}: {len(sizes)} position jump(s) of "
                              f"{', '.join(f'{v:.2g}' for v in sizes[:5])} m removed before "
                              "smoothing (the box or reference point jumped on the vehicle; "
                              "trajectory.jumps)", TrajectoryWarning, stacklevel=2)
        if P["bridge_standstill"]["enabled"]:
            bs = P["bridge_standstill"]
            seg = bridge_standstills(xy, seg, sig_xy, bs["n_samples"], bs["k_sigma"],
                                     bs["max_disp_m"])
        spt = sp
        if method == "rts" and sig_xy is not None:
            spt = {**sp, "meas_sigma_m": sig_xy}
        bm = P["bridge_motion"]
        cuts = _cuts(seg)
        near = cuts[(t[cuts] - t[cuts - 1]) <= bm["max_gap_s"]] if cuts.size else cuts
        if bm["enabled"] and near.size:
            # only the segments on either side of a gap bm may bridge are smoothed alone
            need = np.isin(seg, np.unique(np.r_[seg[near - 1], seg[near]]))
            xs0 = np.full(xy.shape, np.nan)
            vv0 = xs0.copy()
            sp_need = spt
            if method == "rts" and np.ndim(spt["meas_sigma_m"]) > 0:
                sp_need = {**spt, "meas_sigma_m": np.asarray(spt["meas_sigma_m"])[need]}
            with warnings.catch_warnings():          # the final pass below reports them
                warnings.simplefilter("ignore")
                xs0[need], vv0[need], _, _ = smooth_track_sigma(t[need], xy[need], method,
                                                                sp_need, tid, seg[need])
            seg = bridge_motion(t, xs0, vv0, seg, bm["max_gap_s"], bm["max_accel_change_ms2"],
                                bm["speed_error_ms"], bm["pos_error_m"], bm["min_speed_ms"])
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", smoothing.SegmentSkipped)
            xs, vv, aa, seg = smooth_track_sigma(t, xy, method, spt, tid, seg)
        for w in caught:
            warnings.warn(str(w.message), TrajectoryWarning, stacklevel=2)
        keep = np.isfinite(xs).all(axis=1)
        if not keep.any():
            continue
        t, xs, vv, aa, seg, g = t[keep], xs[keep], vv[keep], aa[keep], seg[keep], g[keep]
        xy = raw[keep]
        speed = np.hypot(vv[:, 0], vv[:, 1])
        v = speed.copy()
        a = np.full(len(t), np.nan)
        # direction of travel: the velocity's direction while moving (>= stop_speed_ms), held
        # through stops; near a standstill the smoothed velocity's own direction is noise and
        # can point backwards, which would flip the sign of the projected acceleration
        heading = np.arctan2(vv[:, 1], vv[:, 0])
        heading = pd.Series(np.where(speed >= P["stop_speed_ms"], heading, np.nan)).ffill().bfill()
        heading = heading.fillna(0.0).to_numpy()
        s = np.zeros(len(t))
        for sid in np.unique(seg):
            idx = np.flatnonzero(seg == sid)
            ts = t[idx]
            if P["second_pass"] == "same" and method != "rts":
                v2, a2, _ = smoothing.SMOOTHERS[method](ts, speed[idx], track=f"{tid} segment "
                                                        f"{sid} (speed)", **sp)
            else:
                v2 = speed[idx]
                # along-track acceleration from the first pass (RTS: joint state estimate),
                # projected on the direction of travel
                acc = aa[idx]
                a2 = acc[:, 0] * np.cos(heading[idx]) + acc[:, 1] * np.sin(heading[idx])
            v[idx] = v2
            a[idx] = a2
            d = np.hypot(np.diff(xs[idx, 0]), np.diff(xs[idx, 1]))
            base = 0.0
            if idx[0] > 0:
                j = idx[0] - 1
                base = s[j] + float(np.hypot(*(xs[idx[0]] - xs[j])))
            s[idx] = base + np.concatenate([[0.0], np.cumsum(d)])
        frames.append(pd.DataFrame({
            "track_id": np.int64(tid), "t": t, "frame": g["frame"].to_numpy(np.int64),
            "segment": seg.astype(np.int64), "x_raw": xy[:, 0], "y_raw": xy[:, 1],
            "x": xs[:, 0], "y": xs[:, 1], "s": s, "v": v, "a": a, "heading": heading,
            "matched": g["matched"].astype(bool).to_numpy(),
            "split": (g["split"].astype(bool).to_numpy() if "split" in g
                      else np.zeros(len(g), dtype=bool)),
            "smoother": method,
            "smoother_params": sp_json,
            "ref_point": g["ref_point"].to_numpy() if "ref_point" in g else P["ref_point"],
        }))
    if not frames:
        return _empty_kinematics()
    return pd.concat(frames, ignore_index=True)[KINEMATICS_COLUMNS]


def _remove_jumps(t: np.ndarray, xy: np.ndarray, seg: np.ndarray, jp: Mapping,
                  sigma: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Positions with the jumps of :func:`position_jumps` (``trajectory.jumps`` params)
    stitched per segment, and the sizes (m) of the jumps removed."""
    jumps = position_jumps(t, xy, seg, jp["half_window"], jp["k_sigma"], jp["min_m"],
                           jp["max_accel_ms2"], sigma)
    if not np.any(jumps):
        return xy, np.zeros(0)
    out = xy.copy()
    for sid in np.unique(seg):
        idx = np.flatnonzero(seg == sid)
        out[idx] = stitch_jumps(xy[idx], jumps[idx[:-1]])
    return out, np.hypot(*jumps[np.any(jumps != 0, axis=1)].T)


def _departure_threshold(mag: np.ndarray, ok: np.ndarray, noise: np.ndarray | None,
                         min_m: float, k_sigma: float, motion: np.ndarray) -> np.ndarray:
    """Eq. 2 of :func:`position_jumps` and :func:`position_outliers`: per residual, the
    largest of ``min_m``, ``k_sigma`` times the noise (the track's residual scale
    ``median |r| / 1.1774`` over the finite residuals ``ok``, or the residual's own ``noise``
    when larger) and ``motion`` (m, what real acceleration could account for)."""
    scale = np.full(len(mag), float(np.median(mag[ok])) / 1.1774)
    if noise is not None:
        scale = np.maximum(scale, noise)
    return np.maximum(np.maximum(float(min_m), float(k_sigma) * scale), motion)


def position_jumps(t: np.ndarray, xy: np.ndarray, seg: np.ndarray | None = None,
                   half_window: int = 3, k_sigma: float = 8.0, min_m: float = 1.0,
                   max_accel_ms2: float = 12.0, sigma: np.ndarray | None = None) -> np.ndarray:
    """Steps of a track where the position jumps further than any vehicle moves.

    A detector's box, or a tracker's reference point, can jump from one part of a vehicle to
    another (a trailer or a shadow joins the box, the point moves from the bumper to the
    wheel): the positions after it are offset by metres while the vehicle itself moved on
    smoothly. Step ``k`` (from sample ``k`` to ``k + 1``, ``dt_k`` s) is compared with the
    median velocity ``u_k`` of the ``half_window`` steps on either side (not itself; per axis,
    in the same segment), and its residual

    .. math:: e_k = (x_{k+1} - x_k) - u_k \\, dt_k                          \\qquad (1)

    is a candidate when

    .. math:: |e_k| > \\max\\left(m,\\; c \\, \\hat\\sigma,\\;
              a_{max} \\, dt_k \\, T_k\\right), \\qquad
              \\hat\\sigma = \\operatorname{median}_k |e_k| / 1.1774          \\qquad (2)

    with ``m = min_m`` (m); ``c = k_sigma`` times the larger of the track's per-axis residual
    scale (for Gaussian residuals ``|e|`` is Rayleigh, median ``1.1774 sigma``; the few jumps
    do not move the median) and, when given, the step's own noise
    ``sqrt(|sigma_k|^2 + |sigma_{k+1}|^2)`` (far from the camera a pixel of box noise is
    metres); and the most that motion could change a step against the median of its
    neighbours (``T_k``: the time between the middles of step ``k`` and of its farthest
    neighbour; ``a_max = max_accel_ms2``, beyond any braking or accelerating car). A
    candidate is a jump when the offset stays: the levels of the ``w + 1`` samples after the
    step and of the ``w + 1`` up to it (``w = half_window``), both on the local motion,

    .. math:: o_k = \\operatorname{median}_{j = k+1}^{k+1+w} \\left(x_j - u_k t_j\\right)
              - \\operatorname{median}_{j = k-w}^{k} \\left(x_j - u_k t_j\\right),    \\qquad (3)

    differ by more than the threshold of (2); ``o_k`` is the jump removed. A point that jumps
    away and comes back within those samples (one outlying sample), and candidates closer
    than ``w + 1`` steps to another (a point flickering between two places), are no jumps:
    :func:`kinematics` drops such samples with :func:`position_outliers` and then looks for
    the jumps that remain.

    Parameters
    ----------
    t : (N,) array
        Times (s), increasing.
    xy : (N, 2) array
        Road-plane positions (m).
    seg : (N,) int array, optional
        Segment labels: steps across a segment boundary are never jumps, and neighbours come
        from the step's own segment.
    half_window : int
        Neighbouring steps on each side for the median velocity. Raising it resists several
        jumps close together, and lets more real change of speed into (2).
    k_sigma, min_m, max_accel_ms2 : float
        Thresholds of (2). Raising any of them flags fewer jumps.
    sigma : (N, 2) array, optional
        Per-sample position noise (m, per axis; e.g. box noise through the calibration).

    Returns
    -------
    (N - 1, 2) array
        ``o_k`` of each jump step (m), zero elsewhere: subtracting its cumulative sum from the
        samples after each step (:func:`stitch_jumps`) removes the jumps.
    """
    t = np.asarray(t, float)
    xy = np.asarray(xy, float).reshape(-1, 2)
    n = len(t)
    out = np.zeros((max(n - 1, 0), 2))
    if n < 4:
        return out
    seg = np.zeros(n, dtype=np.int64) if seg is None else np.asarray(seg)
    dt = np.diff(t)
    u = np.diff(xy, axis=0) / dt[:, None]
    same = seg[1:] == seg[:-1]
    mid = 0.5 * (t[1:] + t[:-1])
    w = int(half_window)
    nbs = [np.array([j for j in range(max(0, k - w), min(n - 1, k + w + 1))
                     if j != k and same[j] and seg[j] == seg[k]], dtype=np.int64)
           if same[k] else np.zeros(0, np.int64) for k in range(n - 1)]

    e = np.full((n - 1, 2), np.nan)
    um = np.zeros((n - 1, 2))
    reach = np.zeros(n - 1)
    for k in range(n - 1):
        if len(nbs[k]) >= 2:
            um[k] = np.median(u[nbs[k]], axis=0)
            e[k] = (xy[k + 1] - xy[k]) - um[k] * dt[k]                     # eq. 1
            reach[k] = float(np.max(np.abs(mid[nbs[k]] - mid[k])))
    mag = np.hypot(e[:, 0], e[:, 1])
    ok = np.isfinite(mag)
    if ok.sum() < 3:
        return out
    noise = None
    if sigma is not None:
        sg = np.broadcast_to(np.asarray(sigma, float), (n, 2))
        noise = np.sqrt((sg[1:] ** 2).sum(1) + (sg[:-1] ** 2).sum(1))
    thr = _departure_threshold(mag, ok, noise, min_m, k_sigma,
                               float(max_accel_ms2) * dt * reach)          # eq. 2
    cand = np.flatnonzero(ok & (mag > thr))
    for k in cand:
        # only a lone candidate: several within w + 1 steps of each other are a point that
        # flickers between two places or a track in disorder, left to the smoother. A jump
        # is an offset that stays (eq. 3): the median level of the half_window + 1 samples
        # after the step less that of those up to it, both on the local motion; a point that
        # jumps and comes back within them (one outlying sample) is no jump
        if np.sum(np.abs(cand - k) <= w + 1) > 1:
            continue
        before = np.arange(max(0, k - w), k + 1)
        after = np.arange(k + 1, min(n, k + 2 + w))
        before, after = before[seg[before] == seg[k]], after[seg[after] == seg[k]]
        level = xy - um[k] * (t - t[k])[:, None]             # positions less the motion
        o = np.median(level[after], axis=0) - np.median(level[before], axis=0)
        if np.hypot(*o) > thr[k]:
            out[k] = o
    return out


def position_outliers(t: np.ndarray, xy: np.ndarray, seg: np.ndarray | None = None,
                      half_window: int = 6, k_sigma: float = 8.0, min_m: float = 1.0,
                      max_accel_ms2: float = 12.0, sigma: np.ndarray | None = None
                      ) -> np.ndarray:
    """Samples that lie off the local motion by more than any vehicle moves.

    A tracker's reference point can flicker between two places on a vehicle (the bumper and
    the wheel, the box with and without a trailer) for a few frames, or leave it for one:
    such samples are metres off where the vehicle is, and a few of them together (a point
    that flickers before it settles on its new place) are neither a lone jump
    (:func:`position_jumps`) nor noise a smoother can absorb. Sample ``i`` is compared with
    a straight line through its neighbours ``J_i`` (the ``half_window`` samples on either
    side in the same segment, not itself), fitted per axis by Siegel's repeated median
    (robust to just under half of them being outliers themselves),

    .. math:: \\beta_i = \\operatorname{med}_{j \\in J_i} \\operatorname{med}_{k \\in J_i,
              k \\ne j} \\frac{x_k - x_j}{t_k - t_j}, \\qquad
              \\alpha_i = \\operatorname{med}_{j \\in J_i} (x_j - \\beta_i t_j),
              \\qquad r_i = x_i - (\\alpha_i + \\beta_i t_i),                    \\qquad (1)

    and is an outlier when

    .. math:: |r_i| > \\max\\left(m,\\; c \\, \\hat\\sigma,\\;
              a_{max} T_i^2 / 8\\right), \\qquad
              \\hat\\sigma = \\operatorname{med}_i |r_i| / 1.1774,                \\qquad (2)

    the thresholds of :func:`position_jumps` eq. 2: ``m = min_m`` (m); ``c = k_sigma``
    times the larger of the track's residual scale (Rayleigh median) and, when given, the
    sample's own noise ``|sigma_i|``; and the largest departure of a path accelerating at
    ``a_max = max_accel_ms2`` from a straight line over the window's span ``T_i`` (s).

    Parameters
    ----------
    t : (N,) array
        Times (s), increasing.
    xy : (N, 2) array
        Road-plane positions (m).
    seg : (N,) int array, optional
        Segment labels: neighbours come from the sample's own segment.
    half_window : int
        Neighbours on each side. Raising it resists longer flickers (up to about
        ``half_window`` outlying samples in a row) and lets more curvature of the path into
        the residual.
    k_sigma, min_m, max_accel_ms2 : float
        Thresholds of (2). Raising any of them flags fewer samples.
    sigma : (N, 2) array, optional
        Per-sample position noise (m, per axis).

    Returns
    -------
    (N,) bool array
        True for an outlying sample (at least 4 neighbours are needed to judge one).
    """
    t = np.asarray(t, float)
    xy = np.asarray(xy, float).reshape(-1, 2)
    n = len(t)
    out = np.zeros(n, dtype=bool)
    h = int(half_window)
    if n < 5:
        return out
    seg = np.zeros(n, dtype=np.int64) if seg is None else np.asarray(seg)
    # neighbour indices (n, 2h): the h samples before and after each one, masked outside the
    # track and the sample's segment
    k = np.r_[np.arange(-h, 0), np.arange(1, h + 1)]
    J = np.arange(n)[:, None] + k[None, :]
    valid = (J >= 0) & (J < n)
    J = np.clip(J, 0, n - 1)
    valid &= seg[J] == seg[:, None]
    m = valid.sum(axis=1)
    tj = np.where(valid, t[J], np.nan)
    pair = valid[:, :, None] & valid[:, None, :] & ~np.eye(len(k), dtype=bool)[None]
    dtj = tj[:, None, :] - tj[:, :, None]                            # (n, 2h, 2h)
    res = np.full((n, 2), np.nan)
    with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)              # all-NaN rows: m < 4
        for ax in range(2):
            xj = np.where(valid, xy[J, ax], np.nan)
            sl = np.where(pair, (xj[:, None, :] - xj[:, :, None]) / dtj, np.nan)
            beta = np.nanmedian(np.nanmedian(sl, axis=2), axis=1)
            alpha = np.nanmedian(xj - beta[:, None] * tj, axis=1)    # eq. 1
            res[:, ax] = xy[:, ax] - (alpha + beta * t)
        span = np.nanmax(tj, axis=1) - np.nanmin(tj, axis=1)
    r = np.where(m >= 4, np.hypot(res[:, 0], res[:, 1]), np.nan)
    ok = np.isfinite(r)
    if ok.sum() < 3:
        return out
    noise = None
    if sigma is not None:
        sg = np.broadcast_to(np.asarray(sigma, float), (n, 2))
        noise = np.hypot(sg[:, 0], sg[:, 1])
    thr = _departure_threshold(r, ok, noise, min_m, k_sigma,
                               float(max_accel_ms2) * span ** 2 / 8.0)    # eq. 2
    out[ok] = r[ok] > thr[ok]
    return out


def stitch_jumps(xy: np.ndarray, jumps: np.ndarray) -> np.ndarray:
    """Positions with the jumps of :func:`position_jumps` removed: each sample moves by minus
    the sum of the jumps before it, then all by the offset of the longest run without a jump
    (that run keeps its measured positions; the others are moved onto it)."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    jumps = np.asarray(jumps, float).reshape(-1, 2)
    if not len(jumps) or not np.any(jumps):
        return xy.copy()
    off = np.vstack([np.zeros((1, 2)), np.cumsum(jumps, axis=0)])     # (N, 2)
    cuts = np.r_[0, np.flatnonzero(np.any(jumps != 0, axis=1)) + 1, len(xy)]
    r = int(np.argmax(np.diff(cuts)))
    return xy - off + off[cuts[r]]


def bridge_standstills(xy: np.ndarray, seg: np.ndarray, sigma: np.ndarray | None = None,
                       n: int = 3, k: float = 3.0, max_disp_m: float = 1.0) -> np.ndarray:
    """Join segments across gaps where the vehicle stood.

    A gap (a segment change of :func:`lib.smoothing.split_segments`) is bridged when the mean
    raw position of the last ``n`` samples before it and of the first ``n`` after it agree
    within the noise: ``|p_after - p_before| <= k * sqrt(sigma_b^2 / n + sigma_a^2 / n)`` per
    axis, with ``sigma`` the per-sample position standard deviation (m; 0.05 m when not
    given), and by at most ``max_disp_m`` (far from the camera the noise alone would admit
    metres of movement). A vehicle that stood while unmatched (a standstill lost by the
    tracker or the detector) then keeps one segment, smoothed through the gap; a vehicle that
    moved while unseen keeps its gap. Raising ``k`` bridges more gaps, also ones with a little
    movement.

    Parameters
    ----------
    xy : (m, 2) array
        Raw positions, m.
    seg : (m,) int array
        Segment index of each sample (consecutive integers).
    sigma : (m, 2) array, optional
        Position standard deviation per sample and axis, m.
    n, k : int, float
        Samples averaged on each side; threshold in standard deviations.

    Returns
    -------
    (m,) int64 array
        Renumbered segments (0, 1, ... in order).
    """
    cuts = _cuts(seg)                                     # first sample after each gap
    if not cuts.size:
        return _renumber(len(seg), cuts)
    sig = np.full(xy.shape, 0.05) if sigma is None else np.asarray(sigma, float)
    keep = np.ones(len(cuts), dtype=bool)
    for c_i, c in enumerate(cuts):
        lo = cuts[c_i - 1] if c_i > 0 else 0
        hi = cuts[c_i + 1] if c_i + 1 < len(cuts) else len(seg)
        b = np.arange(max(lo, c - n), c)
        a = np.arange(c, min(hi, c + n))
        if not len(b) or not len(a):
            continue
        d = np.abs(xy[a].mean(0) - xy[b].mean(0))
        tol = k * np.sqrt((sig[b] ** 2).mean(0) / len(b) + (sig[a] ** 2).mean(0) / len(a))
        if np.all(d <= tol) and float(np.hypot(*d)) <= max_disp_m:
            keep[c_i] = False
    return _renumber(len(seg), cuts[keep])


def _cuts(seg: np.ndarray) -> np.ndarray:
    """Index of the first sample after each segment change of ``seg``."""
    seg = np.asarray(seg, dtype=np.int64)
    return np.flatnonzero(np.diff(seg) != 0) + 1 if seg.size else np.zeros(0, dtype=np.int64)


def _renumber(n: int, cuts: np.ndarray) -> np.ndarray:
    """Segments 0, 1, ... of ``n`` samples that change at ``cuts``."""
    out = np.zeros(n, dtype=np.int64)
    for c in cuts:
        out[c:] += 1
    return out


def bridge_motion(t: np.ndarray, xs: np.ndarray, vv: np.ndarray, seg: np.ndarray,
                  max_gap_s: float = 1.5, max_accel_change_ms2: float = 8.0,
                  speed_error_ms: float = 5.0, pos_error_m: float = 2.0,
                  min_speed_ms: float = 2.0) -> np.ndarray:
    """Join segments across short gaps that the vehicle's own motion explains.

    For a gap of ``dt <= max_gap_s`` between the last sample ``b`` of one segment and the
    first sample ``a`` of the next, with ``p, v`` the smoothed positions and velocities of
    each segment smoothed alone (m, m/s), the trapezoid rule predicts the displacement::

        d = p_a - p_b - (v_a + v_b) dt / 2                                            (1)

    which is exact for a constant acceleration; a change of acceleration by ``da`` within the
    gap moves it by at most ``da dt^2 / 8`` (a step in the middle). With ``u`` the direction
    of ``v_a + v_b`` and ``n`` its normal, the gap is bridged when::

        |d . u| <= max_accel_change_ms2 dt^2 / 8 + speed_error_ms dt / 2 + pos_error_m   (2)
        |d . n| <= pos_error_m                                                          (3)

    and the vehicle does not reverse (``v_a . v_b >= 0`` where both speeds exceed
    ``min_speed_ms``). ``speed_error_ms`` and ``pos_error_m`` allow for the smoothed end
    states' errors (a segment end next to a merged blob). A tracker that switched to another
    vehicle across the gap (the car behind in the same lane, one in the next lane, one
    coming the other way) keeps its gap: (2), (3) or the reversal test fails. A bridged gap
    is smoothed through by the motion model; the events stage's phase model is fitted to the
    raw positions on either side. Raising the tolerances bridges more gaps, also switches.

    Parameters
    ----------
    t : (m,) array
        Times, s.
    xs, vv : (m, 2) arrays
        Positions (m) and velocities (m/s) smoothed per segment (NaN where a segment was
        skipped: its gaps are kept).
    seg : (m,) int array
        Segment index of each sample (consecutive integers).

    Returns
    -------
    (m,) int64 array
        Renumbered segments (0, 1, ... in order).
    """
    cuts = _cuts(seg)
    tol = (max_accel_change_ms2, speed_error_ms, pos_error_m, min_speed_ms)
    keep = np.ones(len(cuts), dtype=bool)
    for i, c in enumerate(cuts):
        dt = float(t[c] - t[c - 1])
        keep[i] = not (dt <= max_gap_s and
                       _motion_explains(dt, xs[c - 1], xs[c], vv[c - 1], vv[c], *tol))
    return _renumber(len(seg), cuts[keep])


def _motion_explains(dt: float, pb, pa, vb, va, max_accel_change_ms2: float,
                     speed_error_ms: float, pos_error_m: float, min_speed_ms: float) -> bool:
    """Eqs. (1)-(3) and the reversal test of :func:`bridge_motion` for one gap of ``dt`` s
    from state ``(pb, vb)`` to ``(pa, va)`` (m, m/s; False when any is not finite)."""
    if not np.isfinite(np.r_[pb, pa, vb, va]).all():
        return False
    if min(np.hypot(*vb), np.hypot(*va)) > min_speed_ms and float(vb @ va) < 0:
        return False
    w = va + vb
    nw = float(np.hypot(*w))
    u = w / nw if nw > 1e-6 else np.array([1.0, 0.0])
    d = pa - pb - 0.5 * (va + vb) * dt
    along = abs(float(d @ u))
    cross = abs(float(d[1] * u[0] - d[0] * u[1]))
    return along <= max_accel_change_ms2 * dt ** 2 / 8 + speed_error_ms * dt / 2 + pos_error_m \
        and cross <= pos_error_m


def _line_state(t: np.ndarray, xy: np.ndarray, at: float) -> tuple[np.ndarray, np.ndarray]:
    """Position at time ``at`` and velocity of a least-squares straight line through
    ``xy (n, 2)`` over ``t`` (m, m/s)."""
    A = np.column_stack([np.ones_like(t), t - at])
    coef, *_ = np.linalg.lstsq(A, xy, rcond=None)
    return coef[0], coef[1]


def _end_states(t: np.ndarray, xy: np.ndarray, window_s: float, min_samples: int):
    """Start and end states ``(t, position, velocity)`` of one track or segment: straight
    lines fitted to its raw positions over its first / last ``window_s`` (at least
    ``min_samples``; None when it has fewer finite samples)."""
    ok = np.isfinite(xy).all(axis=1)
    t, xy = t[ok], xy[ok]
    if len(t) < min_samples:
        return None
    e = t >= t[-1] - window_s
    if e.sum() < min_samples:
        e = np.arange(len(t)) >= len(t) - min_samples
    b = t <= t[0] + window_s
    if b.sum() < min_samples:
        b = np.arange(len(t)) < min_samples
    return ((float(t[0]),) + _line_state(t[b], xy[b], float(t[0])),
            (float(t[-1]),) + _line_state(t[e], xy[e], float(t[-1])))


def _unique_links(ends: dict, starts: dict, max_gap_s: float, tol: tuple,
                  allowed=lambda a, b: a != b) -> list:
    """Pairs ``(a, b)`` where piece ``a`` ends at most ``max_gap_s`` before piece ``b``
    starts, :func:`_motion_explains` (tolerances ``tol``) accepts the gap, and each is the
    other's only candidate (sorted). Starts are searched by time (bisection), so the cost
    grows with the pieces times the starts within ``max_gap_s`` of each end, not with the
    square of the pieces (hours of video)."""
    order = sorted(starts, key=lambda k: starts[k][0])
    t_start = [starts[k][0] for k in order]
    cand: dict = {}
    back: dict = {}
    for a, (ta, pa, va) in ends.items():
        lo = bisect.bisect_right(t_start, ta)
        hi = bisect.bisect_right(t_start, ta + max_gap_s + 1e-9)   # dt tested below
        for b in order[lo:hi]:
            tb, pb, vb = starts[b]
            dt = tb - ta
            if allowed(a, b) and 0 < dt <= max_gap_s \
                    and _motion_explains(dt, pa, pb, va, vb, *tol):
                cand.setdefault(a, []).append(b)
                back.setdefault(b, []).append(a)
    return sorted((a, bs[0]) for a, bs in cand.items()
                  if len(bs) == 1 and len(back.get(bs[0], [])) == 1)


def _chain_roots(pairs: list) -> dict:
    """``{piece: first piece of its chain}`` for linked pairs ``a -> b -> c``."""
    root: dict = {}
    for a, b in pairs:
        root[b] = root.get(a, a)
    for b in list(root):
        r = root[b]
        while r in root:
            r = root[r]
        root[b] = r
    return root


def link_tracks(positions: pd.DataFrame, max_gap_s: float = 1.5, window_s: float = 1.0,
                max_accel_change_ms2: float = 8.0, speed_error_ms: float = 5.0,
                pos_error_m: float = 2.0, min_speed_ms: float = 2.0,
                min_samples: int = 5) -> tuple[pd.DataFrame, list[tuple[int, int]]]:
    """Join a track that ends to one that starts shortly after where the first vehicle's
    motion leads (a tracker that lost a vehicle for a few frames and started it again under a
    new id).

    Each track's end and start states are the position and velocity of a straight line
    fitted to its raw positions over its last / first ``window_s`` (at least
    ``min_samples``). A track ``A`` that ends at ``t_A`` and a track ``B`` that starts at
    ``t_B`` with ``0 < t_B - t_A <= max_gap_s`` are candidates when the gap passes the test of
    :func:`bridge_motion` (eqs. 1-3, the same tolerances) with ``A``'s end and ``B``'s start
    states. A pair is joined only when each is the other's only candidate (two vehicles
    close together leave it to the tracker); chains ``A -> B -> C`` become one track. The
    joined track takes the id of its first track; the kinematics stage then treats the gap
    like any other (:func:`bridge_motion` on the smoothed states, else a segment break).

    Returns
    -------
    (DataFrame, list of (int, int))
        The positions with joined tracks renumbered (sorted by track and time) and the
        joined ``(first, second)`` track ids.
    """
    if len(positions) == 0 or max_gap_s <= 0:
        return positions, []
    ends, starts = {}, {}
    for tid, g in positions.groupby("track_id", sort=True):
        st = _end_states(g["t"].to_numpy(float), g[["x_raw", "y_raw"]].to_numpy(float),
                         window_s, min_samples)
        if st is not None:
            starts[tid], ends[tid] = st
    tol = (max_accel_change_ms2, speed_error_ms, pos_error_m, min_speed_ms)
    pairs = _unique_links(ends, starts, max_gap_s, tol)
    if not pairs:
        return positions, []
    root = _chain_roots(pairs)
    out = positions.copy()
    tid = out["track_id"].to_numpy()
    out["track_id"] = np.array([root.get(x, x) for x in tid], dtype=tid.dtype)
    out = out.sort_values(["track_id", "t"], kind="stable").reset_index(drop=True)
    return out, [(int(a), int(b)) for a, b in pairs]


def link_segments(positions: pd.DataFrame, kin: pd.DataFrame, max_gap_s: float = 1.5,
                  window_s: float = 1.0, max_accel_change_ms2: float = 8.0,
                  speed_error_ms: float = 5.0, pos_error_m: float = 2.0,
                  min_speed_ms: float = 2.0, min_samples: int = 5
                  ) -> tuple[pd.DataFrame, list[tuple[tuple[int, int], tuple[int, int]]]]:
    """Join a segment of one track to a segment of another that continues its motion (a
    tracker that swapped two vehicles: track ``A`` loses vehicle X, coasts and later takes
    another vehicle; track ``B``, which had followed a vehicle now gone, takes X).

    The pieces are the ``(track_id, segment)`` pairs of a first kinematics pass ``kin``;
    their start and end states, the candidate test and the uniqueness rule are those of
    :func:`link_tracks` (eqs. 1-3 of :func:`bridge_motion` on straight lines fitted to the
    first / last ``window_s`` of raw positions), for pieces of different tracks only (a gap
    inside one track was already left to :func:`bridge_motion`). A track is cut at each
    segment that is linked out or in; the parts are re-joined along the chains. A chain
    keeps the id of its first part when that part starts its track, every other part gets a
    new id (above the largest one, in time order).

    Parameters
    ----------
    positions : DataFrame
        The positions ``kin`` was computed from (``track_id, t, ...``).
    kin : DataFrame
        :func:`kinematics` of ``positions`` (``track_id, segment, t, x_raw, y_raw``).

    Returns
    -------
    (DataFrame, list)
        ``positions`` with new track ids (sorted by track and time; unchanged when nothing
        is linked) and the linked ``((track, segment), (track, segment))`` pairs.
    """
    if len(kin) == 0 or max_gap_s <= 0:
        return positions, []
    ends, starts, t0, t_last = {}, {}, {}, {}
    segs_of: dict = {}                    # track -> its segments, in order
    for (tid, sid), g in kin.groupby(["track_id", "segment"], sort=True):
        tt = g["t"].to_numpy(float)
        st = _end_states(tt, g[["x_raw", "y_raw"]].to_numpy(float), window_s, min_samples)
        key = (int(tid), int(sid))
        t0[key], t_last[key] = float(tt[0]), float(tt[-1])
        segs_of.setdefault(key[0], []).append(key[1])
        if st is not None:
            starts[key], ends[key] = st
    tol = (max_accel_change_ms2, speed_error_ms, pos_error_m, min_speed_ms)
    pairs = _unique_links(ends, starts, max_gap_s, tol, lambda a, b: a[0] != b[0])
    if not pairs:
        return positions, []
    # parts: runs of a track's segments between cuts (after a segment linked out, before
    # one linked in); a part is named by its first segment
    cut_after = {a for a, _ in pairs}
    cut_before = {b for _, b in pairs}
    part_of: dict = {}
    for tid, segs in segs_of.items():
        head = (tid, segs[0])
        for i, sid in enumerate(segs):
            if i and ((tid, segs[i - 1]) in cut_after or (tid, sid) in cut_before):
                head = (tid, sid)
            part_of[(tid, sid)] = head
    root = _chain_roots([(part_of[a], part_of[b]) for a, b in pairs])
    heads = sorted(set(part_of.values()), key=lambda k: (t0[k], k))
    next_id = int(positions["track_id"].max()) + 1
    new_id: dict = {}
    for h in heads:                       # chain roots first (they start before their parts)
        r = root.get(h, h)
        if r not in new_id:
            if r[1] == segs_of[r[0]][0]:
                new_id[r] = r[0]
            else:
                new_id[r] = next_id
                next_id += 1
        new_id[h] = new_id[r]
    # a position row goes to the part of its track whose span (first to last sample of the
    # first pass) holds it; rows before the first part or after the last go with it, unless
    # that part is linked in / out; the rows between two parts (samples the first pass had
    # dropped, next to a link) are dropped
    t1: dict = {}                         # part -> its last sample time
    for key, tl in t_last.items():
        t1[part_of[key]] = max(t1.get(part_of[key], -np.inf), tl)
    heads_of: dict = {}                   # track -> [(start time, part)] in time order
    for h in heads:
        heads_of.setdefault(h[0], []).append((t0[h], h))
    linked_in = {part_of[b] for _, b in pairs}
    linked_out = {part_of[a] for a, _ in pairs}
    out = positions.copy()
    tid = out["track_id"].to_numpy()
    t = out["t"].to_numpy(float)
    ids = tid.copy()
    keep = np.ones(len(out), dtype=bool)
    for track in np.unique(tid):
        hs = heads_of.get(int(track), [])
        if not hs or (len(hs) == 1 and new_id[hs[0][1]] == track
                      and hs[0][1] not in linked_in and hs[0][1] not in linked_out):
            continue
        rows = np.flatnonzero(tid == track)
        inside = np.zeros(rows.size, dtype=bool)
        for j, (a, h) in enumerate(hs):
            lo = -np.inf if j == 0 and h not in linked_in else a
            hi = np.inf if j == len(hs) - 1 and h not in linked_out else t1[h]
            r = (t[rows] >= lo) & (t[rows] <= hi)
            ids[rows[r]] = new_id[h]
            inside |= r
        keep[rows[~inside]] = False
    out["track_id"] = ids.astype(tid.dtype)
    out = out[keep]
    out = out.sort_values(["track_id", "t"], kind="stable").reset_index(drop=True)
    return out, [((int(a[0]), int(a[1])), (int(b[0]), int(b[1]))) for a, b in pairs]


def smooth_track_sigma(t, xy, method, sp, tid, seg):
    """:func:`lib.smoothing.smooth_track`, slicing a per-sample ``meas_sigma_m`` array per
    segment (RTS with distance-dependent measurement noise)."""
    ms = sp["meas_sigma_m"] if method == "rts" else None
    if ms is None or np.ndim(ms) == 0:
        return smoothing.smooth_track(t, xy, method, sp, track=tid, segments=seg)
    xs = np.full(xy.shape, np.nan)
    vv, aa = xs.copy(), xs.copy()
    for sid in np.unique(seg):
        idx = np.flatnonzero(seg == sid)
        r = smoothing.smooth_track(t[idx], xy[idx], method, {**sp, "meas_sigma_m": ms[idx]},
                                   track=tid, segments=np.full(idx.size, sid))
        xs[idx], vv[idx], aa[idx] = r[0], r[1], r[2]
    return xs, vv, aa, seg


def _empty_kinematics() -> pd.DataFrame:
    return pd.DataFrame({
        "track_id": pd.Series(dtype="int64"), "t": pd.Series(dtype="float64"),
        "frame": pd.Series(dtype="int64"), "segment": pd.Series(dtype="int64"),
        **{c: pd.Series(dtype="float64") for c in ("x_raw", "y_raw", "x", "y", "s", "v", "a",
                                                     "heading")},
        "matched": pd.Series(dtype="bool"), "split": pd.Series(dtype="bool"),
        "smoother": pd.Series(dtype="object"),
        "smoother_params": pd.Series(dtype="object"), "ref_point": pd.Series(dtype="object"),
    })[KINEMATICS_COLUMNS]


def build_kinematics(tracks: pd.DataFrame, calibration, params: Mapping | None = None
                     ) -> pd.DataFrame:
    """Tracks -> kinematics table (:func:`project_tracks` then :func:`kinematics`).

    Parameters
    ----------
    tracks : DataFrame
        Tracks contract table of one clip.
    calibration : Calibration-like
        See :func:`project_tracks`.
    params : dict
        ``trajectory`` section or the full validated params.

    Returns
    -------
    DataFrame
        Kinematics contract table (:data:`KINEMATICS_COLUMNS`), SI units.
    """
    P = section(params)
    pos = project_tracks(tracks, calibration, P)
    lk = P["link_tracks"]
    bm = P["bridge_motion"]
    if lk["enabled"]:
        pos, pairs = link_tracks(pos, lk["max_gap_s"], lk["window_s"],
                                 bm["max_accel_change_ms2"], bm["speed_error_ms"],
                                 bm["pos_error_m"], bm["min_speed_ms"])
        if pairs:
            warnings.warn(f"{len(pairs)} track(s) joined to the track they continue "
                          f"(link_tracks): {pairs[:10]}", TrajectoryWarning, stacklevel=2)
    if not (lk["enabled"] and lk["segments"]):
        return kinematics(pos, P)
    with warnings.catch_warnings(record=True) as first:
        warnings.simplefilter("always", TrajectoryWarning)
        kin = kinematics(pos, P)
    pos2, spairs = link_segments(pos, kin, lk["max_gap_s"], lk["window_s"],
                                 bm["max_accel_change_ms2"], bm["speed_error_ms"],
                                 bm["pos_error_m"], bm["min_speed_ms"])
    for w in first:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if not spairs:
        return kin
    warnings.warn(f"{len(spairs)} segment(s) joined to the segment of another track they "
                  f"continue (link_tracks.segments; (track, segment) pairs of the first "
                  f"pass): {spairs[:10]}", TrajectoryWarning, stacklevel=2)
    # kinematics are per track: only the tracks cut or joined are computed again (their
    # warnings name the new ids); every other track keeps its first-pass rows
    touched = {a[0] for a, _ in spairs} | {b[0] for _, b in spairs}
    kept = set(pos["track_id"].unique().tolist()) - touched
    redo = ~pos2["track_id"].isin(kept)
    kin = pd.concat([kin[~kin["track_id"].isin(touched)], kinematics(pos2[redo], P)],
                    ignore_index=True)
    return kin.sort_values("track_id", kind="stable").reset_index(drop=True)


def with_smoother(params: Mapping | None, method: str, values: Mapping | None = None) -> dict:
    """Copy of the trajectory section with ``smoother = method`` and its params updated."""
    P = section(params)
    P["smoother"] = method
    P[method] = {**P[method], **dict(values or {})}
    return P


# ----------------------------------------------------------------------------------------------
# stage entry points (notebook 40)
# ----------------------------------------------------------------------------------------------

STAGE = "40-trajectories"


def load_calibration(path: str | os.PathLike):
    """:class:`lib.calibration.Calibration` from ``calibration.json`` (the error names the file
    when missing)."""
    from .calibration import Calibration

    path = Path(path)
    if not path.is_file():
        raise TrajectoryError(f"{path}: calibration file not found (run 10-calibrate-camera)")
    return Calibration.load(path)


def load_tracks(path: str | os.PathLike) -> pd.DataFrame:
    """Tracks table of a clip (``<clip>.tracks.parquet``); the error names the file when missing."""
    path = Path(path)
    if not path.is_file():
        raise TrajectoryError(f"{path}: tracks file not found (run 30-track-vehicles)")
    return pd.read_parquet(path)


def run_stage(inputs: Mapping, outputs: Mapping, params: Mapping, crossing: str = "",
              clip: str = "") -> tuple[pd.DataFrame, list[str]]:
    """Stage 40 for one clip on named files: ``inputs["tracks"]`` + ``inputs["calibration"]``
    -> ``outputs["kinematics"]``.

    ``params`` is the ``trajectory`` section (missing keys take the schema defaults).
    Returns the kinematics table and the warning messages raised on the way (skipped tracks
    and segments, dropped rows). The parquet carries a provenance record (params, input hashes).
    """
    from . import provenance

    P = section(params)
    cal = load_calibration(inputs["calibration"])
    tracks = load_tracks(inputs["tracks"])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        kin = build_kinematics(tracks, cal, P)
    msgs = [str(w.message) for w in caught if issubclass(w.category, (TrajectoryWarning,
                                                                        smoothing.SegmentSkipped))]
    rec = provenance.record(STAGE, {"crossing": crossing, "clip": clip, "trajectory": P},
                            [inputs["calibration"], inputs["tracks"]])
    rec["warnings"] = msgs
    provenance.write_parquet(outputs["kinematics"], kin, provenance=rec)
    return kin, msgs


def run_clip(crossing: str, clip: str, params: Mapping) -> tuple[pd.DataFrame, list[str]]:
    """:func:`run_stage` on the clip's files as the DAG names them (:mod:`lib.stages`);
    ``params`` is the full params or the ``trajectory`` section."""
    from . import stages

    ins, outs = stages.files("40-trajectories", crossing, clip)
    return run_stage(ins, outs, params, crossing, clip)


def track_summary(kin: pd.DataFrame) -> pd.DataFrame:
    """Per track: samples, duration [s], segments, path length [m], mean/max speed [m/s],
    min/max acceleration [m/s^2]."""
    if not len(kin):
        return pd.DataFrame(columns=["track_id", "n", "duration_s", "segments", "length_m",
                                     "v_mean", "v_max", "a_min", "a_max"])
    g = kin.groupby("track_id")
    return pd.DataFrame({
        "n": g.size(), "duration_s": g["t"].max() - g["t"].min(),
        "segments": g["segment"].nunique(), "length_m": g["s"].max(),
        "v_mean": g["v"].mean(), "v_max": g["v"].max(), "a_min": g["a"].min(),
        "a_max": g["a"].max()}).reset_index()


def positions_from_kinematics(kin: pd.DataFrame, calibration=None) -> pd.DataFrame:
    """Projected (raw) positions kept in a kinematics table, in the form of
    :func:`project_tracks` (so the sweep can re-smooth without re-projecting). With a
    calibration the metres-per-pixel columns for the RTS noise model are recomputed."""
    cols = ["track_id", "frame", "t", "matched", "x_raw", "y_raw", "ref_point"]
    pos = kin[cols + (["split"] if "split" in kin else [])].copy()
    pos["class"] = "car"
    if calibration is not None and len(pos):
        H = _h_image_to_world(calibration)
        xy = pos[["x_raw", "y_raw"]].to_numpy(float)
        p = np.column_stack([xy, np.ones(len(xy))]) @ np.linalg.inv(H).T
        uv = p[:, :2] / p[:, 2:3]
        mpp = metres_per_pixel(H, uv)
        pos["mpp_x"], pos["mpp_y"] = mpp[:, 0], mpp[:, 1]
    return pos

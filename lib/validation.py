"""Accuracy of kinematics against ground truth (synthetic scenes) and the smoothing sweep.

Truth is ``data/raw/<c>/truth/<clip>.csv`` (simulator contract: ``frame, t, vehicle_id, cls, x,
y, ..., heading, s, v, a, x1, y1, x2, y2, visibility, phase``).

Association
    Each track is associated to the truth vehicle with the highest mean box IoU over their
    common frames (``min_iou``, default 0.3; tracks table needed) or, without boxes, the
    smallest median road-plane distance (``max_dist_m``, default 3 m). Every associated track
    is evaluated on its own (fragments of one vehicle included).
Evaluation window
    As in the study: from ``settle_s`` (1 s) after the track's first detection, and excluding
    ``settle_s`` after each profile change (truth ``phase`` change: cruise -> brake ->
    stopped ...). Kinematics and truth rows are joined on ``frame``.
Quantities
    ``s``: travelled distance, both made relative to the first evaluated sample (so a constant
    offset of the reference point cancels, a distance-dependent one does not); ``v`` [m/s],
    ``a`` [m/s^2] (signed along travel); ``pos``: road-plane position error [m] of the
    smoothed reference point against the truth footprint centre. RMSE and NRMSE = RMSE /
    (max - min of the truth over the evaluated samples), pooled over the scene's tracks.
Braking
    Per braking vehicle: onset lag by cross-correlation of estimated and true acceleration
    within ``onset_window_s`` of the true onset (positive = estimate late), sub-sample by
    parabolic refinement; and the 50 %-crossing lag; mean deceleration over the true braking
    phase (truth phase ``brake``), estimated vs true, as speed lost / time between the first
    and last braking frame (``mean_decel_*_ms2``; the mean of ``a`` over the phase), and as the
    frame average of ``-a`` (``mean_decel_*_frames_ms2``, sensitive to which frame the steps of
    ``a`` fall in) and over the evaluation window only (``*_eval_ms2``).
"""
from __future__ import annotations

import itertools
import json
import warnings
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import pandas as pd

from . import smoothing
from . import trajectory as traj
from .params import defaults, section_params, section_schema, with_defaults

#: The reference study's simulation table: (yaw_deg, profile) -> {quantity: (RMSE, NRMSE|None)}.
STUDY_TABLE: dict[tuple[int, str], dict[str, tuple[float, float | None]]] = {
    (0, "const50"): {"s": (0.45, 0.04), "v": (1.21, None), "a": (2.66, None)},
    (0, "brake4"): {"s": (0.51, 0.05), "v": (1.57, 0.09), "a": (1.88, 0.12)},
    (0, "brake7"): {"s": (3.12, 0.08), "v": (2.80, 0.11), "a": (4.41, 0.14)},
    (30, "const50"): {"s": (0.52, 0.03), "v": (0.80, None), "a": (0.14, None)},
    (30, "brake4"): {"s": (1.25, 0.05), "v": (0.33, 0.07), "a": (0.65, 0.08)},
    (30, "brake7"): {"s": (2.11, 0.06), "v": (0.79, 0.06), "a": (0.34, 0.09)},
    (60, "const50"): {"s": (0.85, 0.03), "v": (0.41, None), "a": (1.00, None)},
    (60, "brake4"): {"s": (0.58, 0.04), "v": (0.62, 0.06), "a": (2.27, 0.07)},
    (60, "brake7"): {"s": (1.10, 0.06), "v": (0.45, 0.08), "a": (0.87, 0.10)},
    (90, "const50"): {"s": (0.31, None), "v": (0.43, None), "a": (0.59, 0.09)},
    (90, "brake4"): {"s": (0.47, 0.04), "v": (0.52, 0.07), "a": (0.72, 0.11)},
    (90, "brake7"): {"s": (1.89, 0.07), "v": (0.44, 0.09), "a": (0.73, 0.08)},
}

PROFILE_LABELS = {"const50": "const 50", "brake4": "50, -4", "brake7": "80, -7.649"}

class ValidationError(ValueError):
    """Bad truth / kinematics input (message names the file or field)."""


def section(params: Mapping | None, name: str = "validation") -> dict:
    """The params section ``name`` (``validation`` or ``sweep``) with the schema defaults
    filled in (:func:`lib.params.section_params`); accepts the full params or the section
    itself (keys that are not the section's are ignored)."""
    p = dict(params or {})
    if name in p and isinstance(p[name], Mapping):
        p = dict(p[name])
    keys = section_schema(name)["properties"]
    return section_params(name, {k: v for k, v in p.items() if k in keys})


TRUTH_COLUMNS = ["frame", "t", "vehicle_id", "x", "y", "s", "v", "a", "phase"]


def read_truth(path) -> pd.DataFrame:
    """Read a truth CSV and check its columns (error names the file and the column)."""
    df = pd.read_csv(path)
    miss = [c for c in TRUTH_COLUMNS if c not in df.columns]
    if miss:
        raise ValidationError(f"{path}: missing truth column(s) {', '.join(miss)}")
    return df


# ----------------------------------------------------------------------------------------------
# association
# ----------------------------------------------------------------------------------------------

def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise IoU of boxes ``(N, 4)`` x1, y1, x2, y2."""
    ix = np.clip(np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0]), 0, None)
    iy = np.clip(np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1]), 0, None)
    inter = ix * iy
    ua = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1]) + (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]) - inter
    return np.where(ua > 0, inter / np.maximum(ua, 1e-12), 0.0)


def associate(truth: pd.DataFrame, kinematics: pd.DataFrame | None = None,
              tracks: pd.DataFrame | None = None, params: Mapping | None = None) -> pd.DataFrame:
    """Associate tracks to truth vehicles.

    Parameters
    ----------
    truth : DataFrame
        Truth table (boxes ``x1..y2`` needed for IoU association).
    kinematics : DataFrame, optional
        Kinematics table (``track_id, frame, x, y``) for distance association.
    tracks : DataFrame, optional
        Tracks table (``track_id, frame, x1..y2``); preferred when given.
    params : dict
        ``validation`` section.

    Returns
    -------
    DataFrame
        ``track_id, vehicle_id, score, n_common, method`` (one row per associated track).
    """
    P = section(params)
    rows = []
    use_iou = tracks is not None and {"x1", "y1", "x2", "y2"} <= set(truth.columns)
    src = tracks if use_iou else kinematics
    if src is None or len(src) == 0:
        return pd.DataFrame(columns=["track_id", "vehicle_id", "score", "n_common", "method"])
    if use_iou:
        j = src[["track_id", "frame", "x1", "y1", "x2", "y2"]].merge(
            truth[["frame", "vehicle_id", "x1", "y1", "x2", "y2"]], on="frame", suffixes=("", "_t"))
        j["score"] = box_iou(j[["x1", "y1", "x2", "y2"]].to_numpy(float),
                             j[["x1_t", "y1_t", "x2_t", "y2_t"]].to_numpy(float))
        agg = j.groupby(["track_id", "vehicle_id"])["score"].agg(["mean", "size"]).reset_index()
        for tid, g in agg.groupby("track_id"):
            g = g[g["size"] >= min(P["min_common_frames"], g["size"].max())]
            best = g.loc[g["mean"].idxmax()]
            if best["mean"] >= P["min_iou"]:
                rows.append((tid, best["vehicle_id"], float(best["mean"]), int(best["size"]), "iou"))
    else:
        j = src[["track_id", "frame", "x", "y"]].merge(truth[["frame", "vehicle_id", "x", "y"]],
                                                       on="frame", suffixes=("", "_t"))
        j["score"] = np.hypot(j["x"] - j["x_t"], j["y"] - j["y_t"])
        agg = j.groupby(["track_id", "vehicle_id"])["score"].agg(["median", "size"]).reset_index()
        for tid, g in agg.groupby("track_id"):
            g = g[g["size"] >= min(P["min_common_frames"], g["size"].max())]
            best = g.loc[g["median"].idxmin()]
            if best["median"] <= P["max_dist_m"]:
                rows.append((tid, best["vehicle_id"], float(best["median"]), int(best["size"]),
                             "distance"))
    return pd.DataFrame(rows, columns=["track_id", "vehicle_id", "score", "n_common", "method"])


# ----------------------------------------------------------------------------------------------
# joining and metrics
# ----------------------------------------------------------------------------------------------

def phase_changes(truth_vehicle: pd.DataFrame) -> np.ndarray:
    """Times [s] at which the truth ``phase`` of one vehicle changes."""
    g = truth_vehicle.sort_values("t")
    ph = g["phase"].astype(str).to_numpy()
    ch = np.flatnonzero(ph[1:] != ph[:-1]) + 1
    return g["t"].to_numpy(float)[ch]


def join(kinematics: pd.DataFrame, truth: pd.DataFrame, assoc: pd.DataFrame,
         params: Mapping | None = None) -> pd.DataFrame:
    """Kinematics rows of associated tracks joined with their vehicle's truth on ``frame``,
    with the evaluation flag ``eval`` (see module docstring) and relative distances
    ``s_rel``/``s_true_rel``."""
    P = section(params)
    out = []
    for r in assoc.itertuples(index=False):
        k = kinematics[kinematics["track_id"] == r.track_id]
        tv = truth[truth["vehicle_id"] == r.vehicle_id]
        if not len(k) or not len(tv):
            continue
        j = k.merge(tv[["frame", "x", "y", "s", "v", "a", "phase"]], on="frame",
                    suffixes=("", "_true")).sort_values("t")
        if not len(j):
            continue
        t = j["t"].to_numpy(float)
        ok = t >= float(k["t"].min()) + P["settle_s"]
        for tc in phase_changes(tv):
            ok &= ~((t >= tc) & (t < tc + P["settle_s"]))
        j["eval"] = ok
        j["vehicle_id"] = r.vehicle_id
        if ok.any():
            i0 = int(np.flatnonzero(ok)[0])
            j["s_rel"] = j["s"] - j["s"].iloc[i0]
            j["s_true_rel"] = j["s_true"] - j["s_true"].iloc[i0]
        else:
            j["s_rel"] = np.nan
            j["s_true_rel"] = np.nan
        out.append(j)
    if not out:
        return pd.DataFrame()
    return pd.concat(out, ignore_index=True)


def _rmse(e) -> float:
    e = np.asarray(e, float)
    e = e[np.isfinite(e)]
    return float(np.sqrt(np.mean(e * e))) if e.size else float("nan")


def metrics(joined: pd.DataFrame) -> dict:
    """RMSE and NRMSE of ``s, v, a`` and position RMSE over the evaluated samples."""
    out: dict[str, Any] = {}
    if joined is None or not len(joined) or not joined["eval"].any():
        for q in ("s", "v", "a"):
            out[q] = {"rmse": None, "nrmse": None, "range": None}
        out["pos"] = {"rmse": None}
        out["n_samples"] = 0
        return out
    j = joined[joined["eval"]]
    pairs = {"s": ("s_rel", "s_true_rel"), "v": ("v", "v_true"), "a": ("a", "a_true")}
    for q, (ce, ct) in pairs.items():
        e = j[ce].to_numpy(float) - j[ct].to_numpy(float)
        rm = _rmse(e)
        # range of the truth per track, pooled by the largest (the study's normalisation)
        rng = float(j.groupby("track_id")[ct].agg(lambda x: x.max() - x.min()).max())
        out[q] = {"rmse": rm, "nrmse": (rm / rng) if rng > 1e-9 else None, "range": rng}
    out["pos"] = {"rmse": _rmse(np.hypot(j["x"] - j["x_true"], j["y"] - j["y_true"]))}
    out["n_samples"] = int(len(j))
    return out


def _xcorr_lag(t, est, true, t0, window_s, max_lag_s, dt=0.01) -> float | None:
    lo, hi = t0 - window_s, t0 + window_s
    m = (t >= lo) & (t <= hi) & np.isfinite(est) & np.isfinite(true)
    if m.sum() < 5:
        return None
    tt = t[m]
    g = np.arange(tt[0], tt[-1], dt)
    if g.size < 10:
        return None
    e = np.interp(g, tt, est[m])
    r = np.interp(g, tt, true[m])
    e = e - e.mean()
    r = r - r.mean()
    if np.allclose(r, 0) or np.allclose(e, 0):
        return None
    # lags longer than the window leave no overlap: bound them by the series length
    L = min(int(round(max_lag_s / dt)), len(e) - 2)
    lags = np.arange(-L, L + 1)
    cc = np.array([np.dot(e[max(0, k):len(e) + min(0, k)], r[max(0, -k):len(r) - max(0, k)])
                   / max(1, len(e) - abs(k)) for k in lags])
    i = int(np.argmax(cc))
    frac = 0.0
    if 0 < i < len(cc) - 1:
        den = cc[i - 1] - 2 * cc[i] + cc[i + 1]
        if den < 0:
            frac = 0.5 * (cc[i - 1] - cc[i + 1]) / den
    return float((lags[i] + frac) * dt)


def braking(joined: pd.DataFrame, truth: pd.DataFrame, params: Mapping | None = None) -> list[dict]:
    """Per (track, braking vehicle): onset lag and mean deceleration, estimated vs true."""
    P = section(params)
    res = []
    if joined is None or not len(joined):
        return res
    for (tid, vid), j in joined.groupby(["track_id", "vehicle_id"]):
        tv = truth[truth["vehicle_id"] == vid].sort_values("t")
        br = tv[tv["phase"].astype(str) == "brake"]
        if not len(br):
            continue
        t_on = float(br["t"].iloc[0])
        t_end = float(br["t"].iloc[-1])
        t = j["t"].to_numpy(float)
        a, at = j["a"].to_numpy(float), j["a_true"].to_numpy(float)
        inb = (j["phase"].astype(str) == "brake").to_numpy()
        covered = inb.any() and t.min() <= t_on + 0.05 and t.max() >= t_end - 0.05
        decel_true_phase = float(-np.nanmean(br["a"]))
        lag = _xcorr_lag(t, a, at, t_on, P["onset_window_s"], P["max_lag_s"]) \
            if t.min() <= t_on - 0.5 and t.max() >= t_on + 0.5 else None
        # 50 % crossing of the true deceleration step
        half = None
        if t.min() <= t_on - 0.5 and t.max() >= t_on + 0.5:
            thr = -0.5 * decel_true_phase
            w = (t >= t_on - P["onset_window_s"]) & (t <= t_on + P["onset_window_s"])
            tw, aw = t[w], a[w]
            below = np.flatnonzero(aw <= thr)
            if below.size and below[0] > 0:
                k = below[0]
                tc = tw[k - 1] + (thr - aw[k - 1]) * (tw[k] - tw[k - 1]) / (aw[k] - aw[k - 1])
                half = float(tc - t_on)
        ev = inb & j["eval"].to_numpy(bool)
        # mean deceleration over the phase = speed lost / time taken, between the first and
        # the last braking frame (the integral of a; insensitive to where inside a frame
        # interval the steps of a fall)
        dv_est = dv_true = None
        if inb.sum() >= 2:
            kb = np.flatnonzero(inb)
            T_ = t[kb[-1]] - t[kb[0]]
            vv, vt = j["v"].to_numpy(float), j["v_true"].to_numpy(float)
            if T_ > 0:
                dv_est = float((vv[kb[0]] - vv[kb[-1]]) / T_)
                dv_true = float((vt[kb[0]] - vt[kb[-1]]) / T_)
        res.append({
            "track_id": int(tid), "vehicle_id": vid, "onset_t_true": t_on, "stop_t_true": t_end,
            "phase_covered": bool(covered),
            "onset_lag_xcorr_s": lag, "onset_lag_half_s": half,
            "mean_decel_true_ms2": dv_true,
            "mean_decel_est_ms2": dv_est,
            "mean_decel_true_frames_ms2": float(-np.nanmean(at[inb])) if inb.any() else decel_true_phase,
            "mean_decel_est_frames_ms2": float(-np.nanmean(a[inb])) if inb.any() else None,
            "mean_decel_true_eval_ms2": float(-np.nanmean(at[ev])) if ev.any() else None,
            "mean_decel_est_eval_ms2": float(-np.nanmean(a[ev])) if ev.any() else None,
            "n_brake_samples": int(inb.sum()),
        })
    for r in res:
        for k in ("", "_frames", "_eval"):
            e, tr = r[f"mean_decel_est{k}_ms2"], r[f"mean_decel_true{k}_ms2"]
            r[f"mean_decel_err{k}_ms2"] = (e - tr) if e is not None and tr is not None else None
    return res


def measured_vehicles(params: Mapping | None, truth: pd.DataFrame) -> list | None:
    """Vehicle ids the study table is computed for: ``validation.measured_vehicles``; when
    null, ``['v01']`` for a validation-matrix scene (the study measured one vehicle), else
    ``None`` (all vehicles)."""
    P = section(params)
    if P["measured_vehicles"]:
        return list(P["measured_vehicles"])
    if isinstance(params, Mapping) and study_case(params) is not None:
        ids = sorted(truth["vehicle_id"].astype(str).unique())
        return ids[:1]
    return None


def evaluate(kinematics: pd.DataFrame, truth: pd.DataFrame, tracks: pd.DataFrame | None = None,
             params: Mapping | None = None, assoc: pd.DataFrame | None = None,
             vehicles: Sequence | None = None) -> dict:
    """Associate, join, and compute the table metrics and the braking figures of one clip.

    ``metrics``/``braking`` cover ``vehicles`` (default :func:`measured_vehicles`; all when
    None); ``metrics_all`` covers every associated vehicle.
    """
    P = section(params)
    if assoc is None:
        assoc = associate(truth, kinematics, tracks, P)
    if vehicles is None and isinstance(params, Mapping):
        vehicles = measured_vehicles(params, truth)
    j = join(kinematics, truth, assoc, P)
    jm = j[j["vehicle_id"].astype(str).isin([str(v) for v in vehicles])] \
        if vehicles is not None and len(j) else j
    return {"metrics": metrics(jm), "braking": braking(jm, truth, P),
            "metrics_all": metrics(j), "braking_all": braking(j, truth, P),
            "vehicles": list(vehicles) if vehicles is not None else None,
            "association": assoc.to_dict(orient="records"),
            "n_tracks": int(kinematics["track_id"].nunique()) if len(kinematics) else 0,
            "n_vehicles": int(truth["vehicle_id"].nunique())}


# ----------------------------------------------------------------------------------------------
# study case and table
# ----------------------------------------------------------------------------------------------

def study_case(params: Mapping) -> tuple[int, str] | None:
    """``(yaw_deg, profile)`` of a validation-matrix scene from params ``validation.study_case``
    (``{yaw_deg, profile}``) or from the scene spec (camera yaw, first vehicle's profile)."""
    v = section(params)
    sc = v["study_case"]
    if isinstance(sc, Mapping) and sc.get("yaw_deg") is not None:
        return int(sc["yaw_deg"]), str(sc["profile"])
    scene = params.get("scene") if isinstance(params, Mapping) else None
    if not isinstance(scene, Mapping):
        return None
    yaw = (scene.get("camera") or {}).get("yaw_deg")
    veh = scene.get("vehicles") or []
    if yaw is None or not veh:
        return None
    v0 = veh[0]
    if v0.get("profile") == "constant":
        prof = "const50"
    elif v0.get("profile") == "brake":
        prof = "brake7" if float(v0.get("decel_ms2", 0)) > 6 else "brake4"
    else:
        return None
    key = (int(round(float(yaw))), prof)
    return key if key in STUDY_TABLE else None


def table_row(m: dict, case: tuple[int, str] | None) -> dict:
    """Our figures beside the study's for one scene."""
    row: dict[str, Any] = {}
    if case:
        row["yaw_deg"], row["profile"] = case[0], PROFILE_LABELS[case[1]]
    for q in ("s", "v", "a"):
        row[f"{q}_rmse"] = m[q]["rmse"]
        row[f"{q}_nrmse"] = m[q]["nrmse"]
        if case:
            sr, sn = STUDY_TABLE[case][q]
            row[f"{q}_rmse_study"], row[f"{q}_nrmse_study"] = sr, sn
            row[f"{q}_better"] = (m[q]["rmse"] is not None and m[q]["rmse"] < sr
                                  and (sn is None or m[q]["nrmse"] is None or m[q]["nrmse"] < sn))
    row["pos_rmse"] = m["pos"]["rmse"]
    return row


# ----------------------------------------------------------------------------------------------
# smoothing sweep
# ----------------------------------------------------------------------------------------------

def grid_points(grid: Mapping[str, Sequence]) -> list[dict]:
    """Cartesian product of a ``{param: [values]}`` grid."""
    keys = list(grid)
    return [dict(zip(keys, vals)) for vals in itertools.product(*(grid[k] for k in keys))]


def sweep(positions: Mapping[str, pd.DataFrame] | pd.DataFrame, truth: Mapping[str, pd.DataFrame] | pd.DataFrame,
          assoc: Mapping[str, pd.DataFrame] | pd.DataFrame, base_params: Mapping | None = None,
          sweep_params: Mapping | None = None, validation_params: Mapping | None = None
          ) -> pd.DataFrame:
    """Score every grid point of every smoother against truth.

    Parameters
    ----------
    positions, truth, assoc : DataFrame or {clip: DataFrame}
        Projected positions (:func:`lib.trajectory.project_tracks`), truth table and
        association per clip (projection is done once, outside).
    base_params : dict
        ``trajectory`` section (second pass, gap factor, ...).
    sweep_params : dict
        ``sweep`` section (``methods``, ``grid``, ``score_weights``).

    Returns
    -------
    DataFrame
        One row per (smoother, grid point): ``smoother, params (JSON), <param columns>,
        s_rmse, s_nrmse, v_rmse, v_nrmse, a_rmse, a_nrmse, pos_rmse, onset_lag_s
        (mean |xcorr lag|), decel_err_ms2 (mean |error|), n_samples, score``.
    """
    S = section(sweep_params, "sweep")
    if isinstance(positions, pd.DataFrame):
        positions, truth, assoc = {"clip": positions}, {"clip": truth}, {"clip": assoc}
    rows = []
    for method in S["methods"]:
        # the built-in grid's parameters first (the schema defaults), then any added ones
        grid = {**defaults("sweep", "grid", method), **S["grid"][method]}
        for gp in grid_points(grid):
            P = traj.with_smoother(base_params, method, gp)
            js, br = [], []
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                try:
                    for clip, pos in positions.items():
                        kin = traj.kinematics(pos, P)
                        j = join(kin, truth[clip], assoc[clip], validation_params)
                        if len(j):
                            js.append(j.assign(track_id=j["track_id"].astype(str) + "@" + clip))
                            br += braking(j, truth[clip], validation_params)
                except (smoothing.SmoothingError, traj.TrajectoryError) as exc:
                    rows.append({"smoother": method, "params": json.dumps(gp), **gp,
                                 "error": str(exc)})
                    continue
            m = metrics(pd.concat(js, ignore_index=True) if js else None)
            lags = [abs(b["onset_lag_xcorr_s"]) for b in br if b["onset_lag_xcorr_s"] is not None]
            derr = [abs(b["mean_decel_err_ms2"]) for b in br if b["mean_decel_err_ms2"] is not None]
            rows.append({"smoother": method, "params": json.dumps(gp, sort_keys=True), **gp,
                         **{f"{q}_{k}": m[q][k] for q in ("s", "v", "a") for k in ("rmse", "nrmse")},
                         "pos_rmse": m["pos"]["rmse"],
                         "onset_lag_s": float(np.mean(lags)) if lags else None,
                         "decel_err_ms2": float(np.mean(derr)) if derr else None,
                         "n_samples": m["n_samples"], "error": None})
    df = pd.DataFrame(rows)
    w = S["score_weights"]
    sc = np.zeros(len(df))
    for q in ("s", "v", "a"):
        if w[q]:
            sc = sc + w[q] * df[f"{q}_nrmse"].astype(float).fillna(np.inf).to_numpy()
    if w["lag"]:
        sc = sc + w["lag"] * df["onset_lag_s"].astype(float).fillna(0).to_numpy()
    df["score"] = np.where(df["error"].isna(), sc, np.inf)
    return df


def recommend(sweep_df: pd.DataFrame) -> dict:
    """Best grid point per smoother and overall (lowest ``score``), as a params fragment."""
    ok = sweep_df[np.isfinite(sweep_df["score"].astype(float))]
    out: dict[str, Any] = {"per_smoother": {}}
    for method, g in ok.groupby("smoother"):
        b = g.loc[g["score"].idxmin()]
        out["per_smoother"][method] = {"params": json.loads(b["params"]), "score": float(b["score"]),
                                       **{c: _f(b.get(c)) for c in ("s_rmse", "v_rmse", "a_rmse",
                                                                    "onset_lag_s", "decel_err_ms2")}}
    if len(ok):
        b = ok.loc[ok["score"].idxmin()]
        out["trajectory"] = {"smoother": b["smoother"], b["smoother"]: json.loads(b["params"])}
    return out


def _f(x):
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if np.isfinite(x) else None


# ----------------------------------------------------------------------------------------------
# stage entry points (notebooks 45 and 60)
# ----------------------------------------------------------------------------------------------

def _clip_files(inputs: Mapping, clips: Sequence[str]) -> list[tuple[str, Any, Any, Any]]:
    """``(clip, kinematics, truth, tracks)`` paths per clip from a stage's named inputs (one
    file per clip, in the order of ``clips``)."""
    n = len(clips)
    for k in ("kinematics", "truth", "tracks"):
        if len(inputs[k]) != n:
            raise ValidationError(f"{len(inputs[k])} {k} files for {n} clips {list(clips)}")
    return list(zip(clips, inputs["kinematics"], inputs["truth"], inputs["tracks"]))


def _clip_inputs(kp, tp, trp, need_tracks: bool = False):
    from pathlib import Path

    kp, tp, trp = Path(kp), Path(tp), Path(trp)
    for p, what in ((kp, "kinematics (run 40-trajectories)"), (tp, "truth (synthetic scenes only)")):
        if not p.is_file():
            raise ValidationError(f"{p}: {what} file not found")
    kin = pd.read_parquet(kp)
    truth = read_truth(tp)
    tracks = pd.read_parquet(trp) if trp.is_file() else None
    if need_tracks and tracks is None:
        raise ValidationError(f"{trp}: tracks file not found (run 30-track-vehicles)")
    return kin, truth, tracks


def sweep_stage(inputs: Mapping, outputs: Mapping, params: Mapping, crossing: str = ""
                ) -> tuple[pd.DataFrame, dict]:
    """Stage 45 on named files: sweep every smoother's grid on the clips (positions
    re-smoothed from the kinematics' raw projected positions) and write ``outputs["sweep"]``
    (``smoothing_sweep.csv``) and ``outputs["recommended"]`` (``smoothing.recommended.yaml``).

    ``inputs``: ``kinematics``, ``truth``, ``tracks`` (one per clip of ``params["clips"]``) and
    ``calibration``; ``params``: ``clips`` and the ``sweep``, ``trajectory`` and ``validation``
    sections (missing keys take the schema defaults). Returns the sweep table and the
    recommendation."""
    import yaml

    from . import provenance

    params = with_defaults(params)
    S = section(params, "sweep")
    TP = traj.section(params)
    try:
        cal = traj.load_calibration(inputs["calibration"])
    except traj.TrajectoryError:
        cal = None
    pos, tru, asc, used = {}, {}, {}, []
    for clip, kp, tp, trp in _clip_files(inputs, params["clips"]):
        kin, truth, tracks = _clip_inputs(kp, tp, trp)
        if S["ref_point"] and tracks is not None and cal is not None \
                and S["ref_point"] != kin["ref_point"].iloc[0]:
            p = traj.project_tracks(tracks, cal, TP, ref_point=S["ref_point"])
        else:
            p = traj.positions_from_kinematics(kin, cal)
        pos[clip], tru[clip] = p, truth
        asc[clip] = associate(truth, kin, tracks, params)
        used += [kp, tp]
    sw = sweep(pos, tru, asc, TP, S, params)
    rec = recommend(sw)
    prov = provenance.record("45-smoothing-sweep", {"crossing": crossing, "sweep": S,
                                                    "trajectory": TP}, used)
    provenance.write_csv(outputs["sweep"], sw)
    text = ("# Recommended smoothing for crossing %s (lowest score in smoothing_sweep.csv).\n"
            "# Copy the 'trajectory' block into params/%s.yaml to use it; params files are\n"
            "# inputs and are never overwritten.\n" % (crossing, crossing))
    doc = {**rec, "score_weights": S["score_weights"],
           "provenance": {k: prov[k] for k in ("stage", "inputs", "git")}}
    provenance.write_text(outputs["recommended"],
                          text + yaml.safe_dump(json.loads(provenance.dumps_json(doc)),
                                                sort_keys=False))
    return sw, rec


def sweep_crossing(crossing: str, params: Mapping) -> tuple[pd.DataFrame, dict]:
    """:func:`sweep_stage` on the crossing's files as the DAG names them (:mod:`lib.stages`);
    ``params``: the crossing's validated params."""
    from . import stages

    ins, outs = stages.files("45-smoothing-sweep", crossing, None, with_defaults(params))
    return sweep_stage(ins, outs, params, crossing)


def validate_stage(inputs: Mapping, outputs: Mapping, params: Mapping, crossing: str = ""
                   ) -> tuple[dict, dict]:
    """Stage 60 on named files: evaluate the kinematics against truth, compare reference
    points, write ``outputs["validation"]`` (``validation.json``).

    ``inputs``: ``kinematics``, ``truth``, ``tracks`` (one per clip of ``params["clips"]``) and
    ``calibration``; ``params``: ``clips``, the ``validation`` and ``trajectory`` sections and
    ``scene`` (the study case). Returns the document and ``{clip: joined DataFrame}`` (for the
    notebook's plots)."""
    from . import provenance

    params = with_defaults(params)
    V = section(params)
    TP = traj.section(params)
    case = study_case(params)
    cal = traj.load_calibration(inputs["calibration"])
    clips_out, joined, used = {}, {}, [inputs["calibration"]]
    for clip, kp, tp, trp in _clip_files(inputs, params["clips"]):
        kin, truth, tracks = _clip_inputs(kp, tp, trp, need_tracks=True)
        ev = evaluate(kin, truth, tracks, params)
        assoc = pd.DataFrame(ev["association"])
        refs = {}
        for ref in V["ref_points"]:
            if ref == kin["ref_point"].iloc[0] if len(kin) else False:
                k2 = kin
            else:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    k2 = traj.build_kinematics(tracks, cal, {**TP, "ref_point": ref})
            e2 = evaluate(k2, truth, tracks, params, assoc=assoc)
            refs[ref] = {"metrics": e2["metrics"], "metrics_all": e2["metrics_all"]}
        ev["ref_points"] = refs
        ev["table_row"] = table_row(ev["metrics"], case)
        clips_out[clip] = ev
        j = join(kin, truth, assoc, params)
        joined[clip] = j
        used += [kp, trp, tp]
    first = next(iter(clips_out.values())) if clips_out else None
    doc = {
        "crossing": crossing,
        "study_case": {"yaw_deg": case[0], "profile": PROFILE_LABELS[case[1]]} if case else None,
        "study": ({q: {"rmse": STUDY_TABLE[case][q][0], "nrmse": STUDY_TABLE[case][q][1]}
                   for q in ("s", "v", "a")} if case else None),
        "ours": ({q: first["metrics"][q] for q in ("s", "v", "a")} if first else None),
        "table_row": first["table_row"] if first else None,
        "ref_point": TP["ref_point"], "smoother": TP["smoother"],
        "smoother_params": traj.smoother_params(TP),
        "evaluation": {"settle_s": V["settle_s"], "note": "from settle_s after first detection "
                       "and after each truth profile change; s relative to the first evaluated "
                       "sample; NRMSE = RMSE / (max - min) of the truth"},
        "clips": clips_out,
        "provenance": provenance.record("60-validate-simulation",
                                        {"crossing": crossing, "validation": V,
                                         "trajectory": TP}, used),
    }
    provenance.write_json(outputs["validation"], doc)
    return doc, joined


def validate_crossing(crossing: str, params: Mapping) -> tuple[dict, dict]:
    """:func:`validate_stage` on the crossing's files as the DAG names them
    (:mod:`lib.stages`); ``params``: the crossing's validated params."""
    from . import stages

    ins, outs = stages.files("60-validate-simulation", crossing, None, with_defaults(params))
    return validate_stage(ins, outs, params, crossing)


def truth_as_tracks(truth: pd.DataFrame, noise_px: float, rng: np.random.Generator,
                    min_visibility: float = 0.5) -> pd.DataFrame:
    """Truth boxes as a tracks table ("perfect detection"), to measure the stages after
    tracking on their own.

    Parameters
    ----------
    truth : DataFrame
        ``truth/<clip>.csv`` rows (``frame, t, vehicle_id, cls, x1..y2, visibility``).
    noise_px : float
        Standard deviation of the N(0, noise_px) noise added to each box edge (px).
    rng : numpy.random.Generator
        Source of the noise.
    min_visibility : float
        Rows with a smaller visible fraction are left out (as a detector would miss them).

    Returns
    -------
    DataFrame
        Tracks-contract columns; one track per vehicle (ids 1..N in sorted vehicle order),
        every row ``matched``.
    """
    t = truth[truth["visibility"] >= min_visibility]
    ids = {v: i + 1 for i, v in enumerate(sorted(t["vehicle_id"].unique()))}
    b = t[["x1", "y1", "x2", "y2"]].to_numpy(float) + rng.normal(0, noise_px, (len(t), 4))
    return pd.DataFrame({"frame": t["frame"].to_numpy(np.int64), "t": t["t"].to_numpy(float),
                         "track_id": t["vehicle_id"].map(ids).to_numpy(np.int64),
                         "class": t["cls"].astype(str).to_numpy(), "score": 1.0,
                         "x1": b[:, 0], "y1": b[:, 1], "x2": b[:, 2], "y2": b[:, 3],
                         "matched": True, "split": False, "edges": 15})


# ----------------------------------------------------------------------------------------------
# braking stops against the simulator's exact motion (evaluation only)
# ----------------------------------------------------------------------------------------------

STOP_COLUMNS = ["vehicle_id", "lane", "t_onset_s", "t_stop_s", "v0_ms", "true_decel_ms2",
                "x_stop_m", "y_stop_m", "box_h_px", "observable"]


def scene_stops(scene: Mapping, truth: pd.DataFrame, pre_s: float = 1.5,
                min_visibility: float = 0.5, edge_px: float = 1.0) -> pd.DataFrame:
    """Every braking-to-stop manoeuvre of a simulated scene, from its exact motion.

    Parameters
    ----------
    scene : mapping
        ``scene.yaml`` of the raw folder (``vehicles[].segments``: constant-jerk pieces with
        ``t0, s0, v0, a0, jerk, phase``; ``lane_p0``, ``lane_dir``; ``camera.image_size``).
    truth : DataFrame
        ``truth/<clip>.csv`` (per kept frame and vehicle: box, ``visibility``).
    pre_s : float
        A stop is *observable* when the vehicle is in view in every frame from ``pre_s``
        seconds before its onset until it stands: truth row present with ``visibility >=
        min_visibility`` and its box at least ``edge_px`` inside the frame.
    min_visibility, edge_px : float
        See ``pre_s``.

    Returns
    -------
    DataFrame
        :data:`STOP_COLUMNS`: onset = start of the first braking piece, stop = start of the
        standstill (exact, not frame-quantised), ``true_decel_ms2 = v0 / (t_stop - t_onset)``
        (the mean deceleration over the braking phase), ``box_h_px`` the box height at the
        stop (px).
    """
    w, h = (scene.get("camera") or {}).get("image_size") or [np.inf, np.inf]
    frames = np.sort(truth["frame"].unique())
    ft = truth.groupby("frame")["t"].first().reindex(frames).to_numpy(float)
    by_vid = {v: g.sort_values("frame") for v, g in truth.groupby("vehicle_id")}
    rows = []
    for veh in scene.get("vehicles") or []:
        seg = veh.get("segments") or []
        for k, sg in enumerate(seg):
            if sg["phase"] != "brake" or (k > 0 and seg[k - 1]["phase"] == "brake"):
                continue
            j = k
            while j < len(seg) and seg[j]["phase"] == "brake":
                j += 1
            if j >= len(seg) or seg[j]["phase"] != "stopped":
                continue
            t_on, t_st, v0 = float(sg["t0"]), float(seg[j]["t0"]), float(sg["v0"])
            p = np.asarray(veh["lane_p0"], float) + float(seg[j]["s0"]) * np.asarray(
                veh["lane_dir"], float)
            g = by_vid.get(veh["id"])
            obs, bh = False, float("nan")
            if g is not None and len(g):
                need = frames[(ft >= t_on - pre_s) & (ft <= t_st)]
                ok = g[(g["visibility"] >= min_visibility) & (g["x1"] >= edge_px)
                       & (g["y1"] >= edge_px) & (g["x2"] <= w - edge_px)
                       & (g["y2"] <= h - edge_px)]
                obs = bool(len(need)) and bool(np.isin(need, ok["frame"].to_numpy()).all())
                obs &= t_on - pre_s >= float(ft[0]) - 1e-9     # the clip must show it too
                near = g.iloc[[int(np.argmin(np.abs(g["t"].to_numpy(float) - t_st)))]]
                bh = float((near["y2"] - near["y1"]).iloc[0])
            rows.append({"vehicle_id": veh["id"], "lane": veh.get("lane"), "t_onset_s": t_on,
                         "t_stop_s": t_st, "v0_ms": v0, "true_decel_ms2": v0 / (t_st - t_on),
                         "x_stop_m": float(p[0]), "y_stop_m": float(p[1]), "box_h_px": bh,
                         "observable": obs})
    return pd.DataFrame(rows, columns=STOP_COLUMNS)


#: Event quantity -> the true stop's column its interval is checked against
#: (:func:`interval_coverage`).
INTERVAL_TRUTH = {"mean_decel_ms2": "true_decel_ms2", "v0_ms": "v0_ms"}


def interval_coverage(matched: pd.DataFrame, min_px: float = 0.0) -> dict:
    """How often the events' intervals hold the truth (issue target: 90-98 % at 95 %).

    Over the observable true stops found by an event (:func:`match_stops` rows with
    ``ev_<q>_lo`` / ``ev_<q>_hi``, car at least ``min_px`` tall), per quantity of
    :data:`INTERVAL_TRUTH`: ``n``, ``covered`` (``lo <= truth <= hi``), ``share`` and the
    median half-width ``(hi - lo) / 2`` (the quantity's unit). Quantities without interval
    columns are left out."""
    true = matched[matched["vehicle_id"].notna()]
    f = true[true["observable"].astype(bool) & true["event_id"].notna()]
    if "box_h_px" in f.columns:
        f = f[f["box_h_px"] >= min_px]
    out = {}
    for q, tcol in INTERVAL_TRUTH.items():
        if f"ev_{q}_lo" not in f.columns:
            continue
        lo, hi = f[f"ev_{q}_lo"].to_numpy(float), f[f"ev_{q}_hi"].to_numpy(float)
        truth = f[tcol].to_numpy(float)
        ok = np.isfinite(lo) & np.isfinite(hi) & np.isfinite(truth)
        cov = (lo <= truth) & (truth <= hi) & ok
        out[q] = {"n": int(ok.sum()), "covered": int(cov.sum()),
                  "share": float(cov.sum() / ok.sum()) if ok.sum() else float("nan"),
                  "median_half_width": float(np.median((hi - lo)[ok] / 2)) if ok.sum()
                  else float("nan")}
    return out


def match_stops(events: pd.DataFrame, stops: pd.DataFrame, max_dt_s: float = 1.5,
                max_dist_m: float = 6.0) -> pd.DataFrame:
    """One-to-one matching of detected events to true stops (Hungarian on stop-time
    difference plus stop-position distance, both gated).

    Returns
    -------
    DataFrame
        One row per true stop (``stops`` columns) with the matched event's ``event_id``
        (NaN when missed) and errors ``err_decel_ms2`` (event minus truth), ``dt_onset_s``,
        ``dt_stop_s``, ``err_v0_ms``; plus one row per unmatched event with ``vehicle_id``
        NaN (a false event).
    """
    from scipy.optimize import linear_sum_assignment

    ev = events.reset_index(drop=True)
    st = stops.reset_index(drop=True)
    big = 1e9
    cost = np.full((len(ev), len(st)), big)
    for i, e in ev.iterrows():
        dt = np.abs(st["t_stop_s"].to_numpy(float) - float(e["t_stop_s"]))
        dd = np.hypot(st["x_stop_m"].to_numpy(float) - float(e["x_stop_m"]),
                      st["y_stop_m"].to_numpy(float) - float(e["y_stop_m"]))
        ok = (dt <= max_dt_s) & (dd <= max_dist_m)
        cost[i, ok] = dt[ok] + dd[ok] / max_dist_m
    out = st.copy()
    for c in ("event_id", "mean_decel_ms2", "err_decel_ms2", "dt_onset_s", "dt_stop_s",
              "err_v0_ms"):
        out[c] = np.nan
    out["event_id"] = out["event_id"].astype(object)
    used = set()
    if len(ev) and len(st):
        r, c = linear_sum_assignment(cost)
        for i, j in zip(r, c):
            if cost[i, j] >= big:
                continue
            e = ev.iloc[i]
            used.add(i)
            out.loc[j, "event_id"] = e["event_id"]
            out.loc[j, "mean_decel_ms2"] = float(e["mean_decel_ms2"])
            out.loc[j, "err_decel_ms2"] = float(e["mean_decel_ms2"]) - out.loc[j, "true_decel_ms2"]
            out.loc[j, "dt_onset_s"] = float(e["t_onset_s"]) - out.loc[j, "t_onset_s"]
            out.loc[j, "dt_stop_s"] = float(e["t_stop_s"]) - out.loc[j, "t_stop_s"]
            out.loc[j, "err_v0_ms"] = float(e["v0_ms"]) - out.loc[j, "v0_ms"]
            for q in INTERVAL_TRUTH:
                for b in ("lo", "hi"):
                    if f"{q}_{b}" in ev.columns:
                        out.loc[j, f"ev_{q}_{b}"] = float(e[f"{q}_{b}"])
    false = ev.drop(index=list(used))
    if len(false):
        fr = pd.DataFrame({"event_id": false["event_id"].to_numpy(object),
                           "t_stop_s": false["t_stop_s"].to_numpy(float),
                           "x_stop_m": false["x_stop_m"].to_numpy(float),
                           "y_stop_m": false["y_stop_m"].to_numpy(float),
                           "mean_decel_ms2": false["mean_decel_ms2"].to_numpy(float)})
        out = pd.concat([out, fr], ignore_index=True)
    return out


def stop_summary(matched: pd.DataFrame, min_px: float = 0.0) -> dict:
    """Per-scene figures of :func:`match_stops` output: stops, observable, found (observable
    stops with an event), false events, signed mean / RMSE of the mean-deceleration error and
    median onset / stop time errors over the found observable stops with ``box_h_px >=
    min_px``."""
    true = matched[matched["vehicle_id"].notna()]
    obs = true[true["observable"].astype(bool)]
    found = obs[obs["event_id"].notna()]
    f = found[found["box_h_px"] >= min_px]
    e = f["err_decel_ms2"].to_numpy(float)

    def med(c):
        x = f[c].to_numpy(float)
        return float(np.median(x)) if x.size else float("nan")

    return {"stops": int(len(true)), "observable": int(len(obs)), "found": int(len(found)),
            "found_unobservable": int(true[~true["observable"].astype(bool)]["event_id"].notna().sum()),
            "false": int(matched["vehicle_id"].isna().sum()),
            "n_scored": int(e.size),
            "mean_err_ms2": float(e.mean()) if e.size else float("nan"),
            "rmse_ms2": float(np.sqrt(np.mean(e ** 2))) if e.size else float("nan"),
            "median_dt_onset_s": med("dt_onset_s"), "median_dt_stop_s": med("dt_stop_s"),
            "median_err_v0_ms": med("err_v0_ms"),
            "min_box_h_px": float(obs["box_h_px"].min()) if len(obs) else float("nan")}


# ----------------------------------------------------------------------------------------------
# detection against labelled boxes (real frames)
# ----------------------------------------------------------------------------------------------

#: Classes a detection or a label must have to count as a vehicle (MOG2 boxes are "vehicle").
VEHICLE_CLASSES = ("car", "bus", "truck", "motorcycle", "vehicle")


def score_detections(labels: pd.DataFrame, detections: pd.DataFrame, iou: float = 0.5,
                     min_px: float = 20.0, min_width_px: float = 16.0) -> dict:
    """Precision, recall and F1 of one frame's (or many frames') detections against labelled
    boxes, at IoU ``iou``.

    Both tables carry ``x1, y1, x2, y2`` (px) and ``class``; rows of several frames are told
    apart by a ``frame`` column (and ``source``), present in both or in neither. Per frame the
    vehicle labels and vehicle detections (:data:`VEHICLE_CLASSES`) are matched one to one by
    maximum total IoU (Hungarian, ``scipy.optimize.linear_sum_assignment``) among pairs with
    ``IoU >= iou``. A label is *scored* when its box is at least ``min_px`` tall and
    ``min_width_px`` wide (a far car a few pixels tall, or a sliver cut by the frame edge, is
    neither a miss nor, when detected, a hit). Then

    * TP = detections matched to a scored label, FN = scored labels left unmatched,
    * FP = detections at least ``min_px`` tall left unmatched and not overlapping an unscored
      vehicle label or a non-vehicle label (e.g. a bicycle) with IoU >= ``iou``,
    * ``precision = TP / (TP + FP)``, ``recall = TP / (TP + FN)``,
      ``F1 = 2 P R / (P + R)`` (NaN when undefined).

    Returns ``{"tp", "fp", "fn", "precision", "recall", "f1", "labels_scored"}``.
    """
    from scipy.optimize import linear_sum_assignment

    from .tracking import box_iou as pairwise_iou

    keys = [k for k in ("source", "frame") if k in labels.columns and k in detections.columns]
    tp = fp = fn = 0
    lab_groups = dict(tuple(labels.groupby(keys))) if keys else {(): labels}
    det_groups = dict(tuple(detections.groupby(keys))) if keys else {(): detections}
    for k in set(lab_groups) | set(det_groups):
        lab = lab_groups.get(k, labels.iloc[:0])
        det = det_groups.get(k, detections.iloc[:0])
        det = det[det["class"].astype(str).isin(VEHICLE_CLASSES)]
        veh = lab["class"].astype(str).isin(VEHICLE_CLASSES).to_numpy()
        lb = lab[["x1", "y1", "x2", "y2"]].to_numpy(float)
        db = det[["x1", "y1", "x2", "y2"]].to_numpy(float)
        scored = veh & ((lb[:, 3] - lb[:, 1]) >= min_px) & ((lb[:, 2] - lb[:, 0]) >= min_width_px)
        m = pairwise_iou(lb[veh], db) if len(db) and veh.any() else \
            np.zeros((int(veh.sum()), len(db)))
        matched_det = np.zeros(len(db), dtype=bool)
        matched_lab = np.zeros(int(veh.sum()), dtype=bool)
        if m.size:
            r, c = linear_sum_assignment(-np.where(m >= iou, m, 0.0))
            ok = m[r, c] >= iou
            matched_lab[r[ok]] = True
            matched_det[c[ok]] = True
            tp += int(scored[veh][r[ok]].sum())
        fn += int((scored[veh] & ~matched_lab).sum())
        if len(db):
            tall = (db[:, 3] - db[:, 1]) >= min_px
            ignore = ~scored
            near = (pairwise_iou(db, lb[ignore]).max(axis=1) >= iou) if ignore.any() else \
                np.zeros(len(db), dtype=bool)
            fp += int((~matched_det & tall & ~near).sum())
    p = tp / (tp + fp) if tp + fp else float("nan")
    r = tp / (tp + fn) if tp + fn else float("nan")
    f1 = 2 * p * r / (p + r) if (tp + fp) and (tp + fn) and (p + r) > 0 else float("nan")
    return {"tp": tp, "fp": fp, "fn": fn, "precision": p, "recall": r, "f1": f1,
            "labels_scored": tp + fn}

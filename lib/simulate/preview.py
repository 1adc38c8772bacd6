"""Figures of a simulated raw folder for notebook 05 (rendered frame with truth overlay,
contact sheet, truth curves, plan view)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import yaml

__all__ = ["grab_frames", "overlay_truth", "contact_sheet", "plot_truth", "plot_plan",
           "load_raw", "vehicle_table"]


def load_raw(raw: str | Path) -> dict:
    """Read a raw folder: ``{"truth", "timestamps", "points", "scene", "gnss_files"}``."""
    raw = Path(raw)
    return {"truth": pd.read_csv(raw / "truth" / "cam1.csv"),
            "timestamps": pd.read_csv(raw / "videos" / "cam1.timestamps.csv"),
            "points": pd.read_csv(raw / "calibration" / "points.csv"),
            "scene": yaml.safe_load((raw / "scene.yaml").read_text()),
            "gnss_files": sorted((raw / "gnss").glob("*.nmea")),
            "video": raw / "videos" / "cam1.mp4"}


def grab_frames(video: str | Path, frames) -> dict[int, np.ndarray]:
    """Decode the given frame indices (0-based, decode order) as BGR arrays."""
    import av

    want = set(int(f) for f in frames)
    out: dict[int, np.ndarray] = {}
    with av.open(str(video)) as c:
        for k, fr in enumerate(c.decode(video=0)):
            if k in want:
                out[k] = fr.to_ndarray(format="bgr24")
                if len(out) == len(want):
                    break
    return out


def overlay_truth(img: np.ndarray, rows: pd.DataFrame, points: pd.DataFrame | None = None,
                  thickness: int = 2) -> np.ndarray:
    """Draw truth boxes (colour by visibility), ids and control points on a copy of ``img``."""
    im = img.copy()
    s = max(0.4, im.shape[1] / 1920)
    for r in rows.itertuples():
        col = (0, 255, 255) if r.visibility > 0.5 else (0, 128, 255)
        cv2.rectangle(im, (int(r.x1), int(r.y1)), (int(r.x2), int(r.y2)), col, thickness)
        cv2.putText(im, f"{r.vehicle_id} {r.v * 3.6:.0f} km/h {r.visibility:.2f}",
                    (int(r.x1), max(12, int(r.y1) - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.6 * s, col,
                    max(1, thickness - 1), cv2.LINE_AA)
    if points is not None:
        for p in points.itertuples():
            cv2.circle(im, (int(round(p.u)), int(round(p.v))), int(8 * s), (255, 0, 255),
                       thickness)
            cv2.putText(im, p.point_id, (int(p.u) + 6, int(p.v) - 6), cv2.FONT_HERSHEY_SIMPLEX,
                        0.5 * s, (255, 0, 255), 1, cv2.LINE_AA)
    return im


def contact_sheet(images: list[np.ndarray], ncols: int = 4, width: int = 480,
                  labels: list[str] | None = None) -> np.ndarray:
    """Tile images (scaled to ``width`` px) into a grid, RGB for matplotlib."""
    tiles = []
    for i, im in enumerate(images):
        h = int(round(im.shape[0] * width / im.shape[1]))
        t = cv2.resize(im, (width, h), interpolation=cv2.INTER_AREA)
        if labels:
            cv2.putText(t, labels[i], (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2,
                        cv2.LINE_AA)
        tiles.append(t)
    while len(tiles) % ncols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i:i + ncols]) for i in range(0, len(tiles), ncols)]
    return cv2.cvtColor(np.vstack(rows), cv2.COLOR_BGR2RGB)


def plot_truth(truth: pd.DataFrame, vehicles=None, axes=None):
    """Travelled distance, speed, acceleration and visibility against t per vehicle."""
    import matplotlib.pyplot as plt

    if axes is None:
        _, axes = plt.subplots(4, 1, figsize=(10, 10), sharex=True)
    ids = vehicles or sorted(truth.vehicle_id.unique())
    for vid in ids:
        d = truth[truth.vehicle_id == vid].sort_values("t")
        axes[0].plot(d.t, d.s - d.s.iloc[0], label=vid)
        axes[1].plot(d.t, d.v * 3.6)
        axes[2].plot(d.t, d.a)
        axes[3].plot(d.t, d.visibility)
    for ax, lab in zip(axes, ["distance since first frame seen [m]", "speed [km/h]",
                              "acceleration [m/s$^2$]", "visibility"]):
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("video time t [s]")
    if len(ids) <= 12:
        axes[0].legend(ncol=4, fontsize=8)
    return axes


def plot_plan(scene: dict, truth: pd.DataFrame, points: pd.DataFrame, ax=None):
    """Plan view (world x, y): footprint tracks, control points, camera position."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(10, 5))
    for vid, d in truth.groupby("vehicle_id"):
        ax.plot(d.x, d.y, ".", ms=1)
    ax.plot(points.x, points.y, "m+", ms=10, label="control points")
    C = scene["camera"]["center"]
    ax.plot(C[0], C[1], "k^", ms=10, label=f"camera (h = {C[2]:.1f} m)")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m] (east, road axis)")
    ax.set_ylabel("y [m] (north)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return ax


def vehicle_table(scene: dict) -> pd.DataFrame:
    """One row per vehicle of scene.yaml: id, class, lane, source, gnss, first profile change."""
    rows = []
    for v in scene["vehicles"]:
        seg = v["segments"]
        rows.append({"id": v["id"], "cls": v["cls"], "road": v["road"], "lane": v["lane"],
                     "source": v["source"], "gnss": v["gnss"], "t_enter": v["t_enter"],
                     "v0_kmh": seg[0]["v0"] * 3.6,
                     "phases": " > ".join(s["phase"] for s in seg),
                     "decel_ms2": v.get("decel_ms2", next((-s["a0"] for s in seg
                                                           if s["phase"] == "brake"), None))})
    return pd.DataFrame(rows)

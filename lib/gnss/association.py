"""Association of a GNSS log with the video tracks of a clip: which track is the GNSS vehicle."""
from __future__ import annotations

import numpy as np
import pandas as pd

from .errors import AssociationError
from .offsets import _pos_rms_scan, _track_arrays
from .track import GnssTrack


def associate(kin: pd.DataFrame, gtrack: GnssTrack, *, initial_s: float = 0.0,
              search_s: float = 5.0, step_s: float = 0.05, max_rms_m: float = 2.0,
              ambiguity_ratio: float = 1.5, min_overlap_s: float = 2.0,
              source: str = "") -> tuple[int, pd.DataFrame]:
    """Find the track of a clip that is the GNSS vehicle.

    For each track: the RMS distance (m) between the track and the GNSS path over their common
    time, minimised over offsets ``initial_s +- search_s``. The best track must have RMS
    <= ``max_rms_m``, and the runner-up's RMS must be at least ``ambiguity_ratio`` times larger.

    Returns
    -------
    track_id, table
        The chosen track and the per-track table (``track_id, rms_m, best_offset_s,
        overlap_s, n``), sorted by RMS.

    Raises
    ------
    AssociationError
        No track close enough, or two equally plausible tracks (message lists the candidates).
    """
    lags = np.arange(initial_s - search_s, initial_s + search_s + 1e-9, step_s)
    rows = []
    for tid, tr in kin.groupby("track_id"):
        t, x, y, _ = _track_arrays(tr)
        if len(t) < 3 or t[-1] - t[0] < min_overlap_s:
            rows.append((int(tid), np.inf, np.nan, 0.0, len(t)))
            continue
        rms, ov = _pos_rms_scan(t, x, y, gtrack, lags, min_overlap_s)
        i = int(np.argmin(rms))
        rows.append((int(tid), float(rms[i]), float(lags[i]) if np.isfinite(rms[i]) else np.nan,
                     float(ov[i]), len(t)))
    table = pd.DataFrame(rows, columns=["track_id", "rms_m", "best_offset_s", "overlap_s", "n"])
    table = table.sort_values("rms_m").reset_index(drop=True)
    where = f"{source}: " if source else ""
    if table.empty or not np.isfinite(table["rms_m"].iloc[0]) or table["rms_m"].iloc[0] > max_rms_m:
        best = "none overlaps" if table.empty or not np.isfinite(table["rms_m"].iloc[0]) else \
            f"closest is track {int(table['track_id'].iloc[0])} at {table['rms_m'].iloc[0]:.2f} m RMS"
        raise AssociationError(
            f"{where}no track is within {max_rms_m} m RMS of the GNSS path over at least "
            f"{min_overlap_s} s for offsets {initial_s} +- {search_s} s ({best}; "
            f"{len(table)} tracks tried); check the world frame, gnss.video_start_utc, "
            "gnss.association.max_rms_m", table)
    if len(table) > 1 and np.isfinite(table["rms_m"].iloc[1]) and \
            table["rms_m"].iloc[1] < ambiguity_ratio * max(table["rms_m"].iloc[0], 1e-9) and \
            table["rms_m"].iloc[1] <= max_rms_m:
        a, b = table.iloc[0], table.iloc[1]
        raise AssociationError(
            f"{where}ambiguous: tracks {int(a.track_id)} ({a.rms_m:.2f} m RMS, offset "
            f"{a.best_offset_s:.2f} s) and {int(b.track_id)} ({b.rms_m:.2f} m RMS, offset "
            f"{b.best_offset_s:.2f} s) are equally plausible as the GNSS vehicle (ratio < "
            f"{ambiguity_ratio}); narrow gnss.clock.search_s or set gnss.association.track_id", table)
    return int(table["track_id"].iloc[0]), table

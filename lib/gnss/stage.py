"""The GNSS stage (``50-align-gnss``): one log against one clip (:func:`align_drive`), every log
against every clip of a crossing (:func:`run_alignment`), and ``gnss_alignment.json``."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

from ..geodesy import LocalFrame
from ..params import section_params, with_defaults
from .association import associate
from .clock import estimate_clock_offset
from .comparison import compare, drive_table
from .errors import AssociationError, GnssError
from .fixes import to_local
from .logs import log_files, read_gnss
from .track import GnssTrack, smoothing_from_params
from .utc import parse_utc, utc_iso


def align_drive(path: str | os.PathLike, kin: pd.DataFrame, frame: LocalFrame | Mapping | None,
                gnss_params: Mapping[str, Any], *, clip: str = "",
                t_ref_utc: float | None = None) -> dict:
    """The whole stage for one GNSS log and one clip: read, local frame, lever arm, smoothing,
    association, clock offset, comparison.

    Returns a JSON-serialisable dict (``status`` ``ok`` | ``no_match`` | ``ambiguous`` |
    ``unreadable``; ``message``; ``read_report``; ``association`` table; ``clock_offset``;
    ``metrics``) and, under the key ``_curves`` / ``_gtrack`` / ``_fixes``, the in-memory data for plots
    (removed by :func:`jsonable`).
    """
    g = section_params("gnss", gnss_params)
    out: dict[str, Any] = {"gnss_file": Path(path).name, "clip": clip, "status": "ok", "message": ""}
    try:
        fixes, rep = read_gnss(path, g)
    except GnssError as exc:
        out.update(status="unreadable", message=str(exc),
                   read_report=exc.report.to_dict() if exc.report else None)
        return out
    out["read_report"] = rep.to_dict()
    fixes = to_local(fixes, frame)
    t_ref = fixes["t_utc"].iloc[0] if t_ref_utc is None else t_ref_utc
    out["t_ref_utc"] = utc_iso(t_ref)
    la = g["lever_arm"]
    sm = smoothing_from_params(g["smoothing"])
    gtrack = GnssTrack(fixes["t_utc"].to_numpy() - t_ref, fixes["x"].to_numpy(), fixes["y"].to_numpy(),
                       lever_arm=(la["along_m"], la["across_m"]), smoothing=sm,
                       gap_alpha=g["gap_alpha"])
    out["_gtrack"], out["_fixes"] = gtrack, fixes
    ck = g["clock"]
    ac = g["association"]
    try:
        if ac["track_id"] is not None:
            tid = int(ac["track_id"])
            table = pd.DataFrame()
        else:
            tid, table = associate(kin, gtrack, initial_s=ck["initial_s"],
                                   search_s=ck["search_s"], max_rms_m=ac["max_rms_m"],
                                   ambiguity_ratio=ac["ambiguity_ratio"],
                                   min_overlap_s=ac["min_overlap_s"],
                                   source=f"{Path(path).name} vs clip {clip}")
    except AssociationError as exc:
        out.update(status="ambiguous" if "ambiguous" in str(exc) else "no_match", message=str(exc),
                   association=None if exc.table is None else exc.table.to_dict("records"))
        return out
    out["track_id"] = tid
    out["association"] = table.to_dict("records")
    track = kin[kin["track_id"] == tid]
    co = estimate_clock_offset(track, gtrack, initial_s=ck["initial_s"],
                               search_s=ck["search_s"], refine_window_s=ck["refine_window_s"],
                               min_overlap_s=ac["min_overlap_s"],
                               skip_first_s=g["skip_after_first_s"], robust=ck["robust"],
                               fit_bias=ck["fit_position_bias"])
    out["clock_offset"] = co
    met, curves = compare(track, gtrack, co["offset_s"],
                          skip_after_first_s=g["skip_after_first_s"])
    out["metrics"] = met
    out["_curves"] = curves
    return out


def align_stage(inputs: Mapping[str, Any], params: Mapping[str, Any], crossing: str = ""
                ) -> tuple[dict, list[dict]]:
    """Stage 50 on named files: every GNSS log x every clip (``gnss.clips`` or ``clips``).

    Parameters
    ----------
    inputs : mapping
        ``calibration``: ``calibration.json`` (its ``world_frame`` places the fixes);
        ``kinematics``: one ``<clip>.kinematics.parquet`` per clip of ``params["clips"]``;
        ``gnss``: the crossing's GNSS folder (``data/raw/<c>/gnss``, see :func:`log_files`).
    params : mapping
        ``clips`` and the ``gnss`` section (missing keys take the schema defaults).
    crossing : str
        Crossing name (recorded in the document).

    Returns
    -------
    doc : dict
        The content of ``gnss_alignment.json`` (without provenance): ``crossing``,
        ``t_ref_utc``, ``drives`` (one per file x clip, see :func:`align_drive`), ``table``
        (rows of :func:`drive_table` for the drives with status ok), ``n_files``, ``note``.
    drives : list of dict
        The same drives with their in-memory curves for plotting.
    """
    P = with_defaults(params)
    g = P["gnss"]
    files = log_files(inputs["gnss"], g)
    clips = g["clips"] or P["clips"]
    kin_files = dict(zip(P["clips"], inputs["kinematics"]))
    doc: dict[str, Any] = {"crossing": crossing, "n_files": len(files), "drives": [], "table": [],
                           "note": "", "t_ref_utc": None,
                           "convention": "t_gnss = t_utc - t_ref_utc = t_video + clock_offset_s"}
    if not files:
        doc["note"] = (f"no GNSS log in {inputs['gnss']} (params gnss.files): nothing "
                       "to align; this crossing has no GNSS reference drive")
        return doc, []
    cal = Path(inputs["calibration"])
    if not cal.is_file():
        raise GnssError(f"{cal}: calibration.json not found; the GNSS stage needs its world_frame")
    with open(cal, encoding="utf-8") as f:
        wf = json.load(f).get("world_frame")
    if not wf or wf.get("kind") == "local":
        raise GnssError(f"{cal}: world_frame is {wf!r}: a geodetic reference (enu origin or "
                        "projected crs + origin) is needed to place GNSS positions; set "
                        "calibration.origin or calibration.crs in the params")
    frame = LocalFrame.from_dict(wf)
    t_ref = parse_utc(g["video_start_utc"])
    drives = []
    for fpath in files:
        for clip in clips:
            if clip not in kin_files:
                raise GnssError(f"params gnss.clips: {clip!r} is not one of the clips {P['clips']}")
            kf = Path(kin_files[clip])
            if not kf.is_file():
                raise GnssError(f"{kf}: kinematics of clip {clip!r} not found (stage 40)")
            kin = pd.read_parquet(kf)
            d = align_drive(fpath, kin, frame, g, clip=clip, t_ref_utc=t_ref)
            drives.append(d)
    doc["t_ref_utc"] = next((d.get("t_ref_utc") for d in drives if d.get("t_ref_utc")), None)
    if t_ref is None:
        doc["note"] = ("gnss.video_start_utc is null: offsets are relative to the first fix of "
                       "each log, not to the video's nominal start time")
    doc["drives"] = [jsonable(d) for d in drives]
    ok = [d for d in drives if d.get("status") == "ok"]
    doc["table"] = jsonable(drive_table(ok).to_dict("records")) if ok else []
    return doc, drives


def write_stage(outputs: Mapping[str, Any], doc: Mapping[str, Any], params: Mapping[str, Any],
                inputs: Mapping[str, Any]) -> Path:
    """Write ``outputs["alignment"]`` (``gnss_alignment.json``) with a provenance record of the
    ``gnss`` section and the files read (calibration, the GNSS logs, the clips' kinematics)."""
    from .. import provenance
    P = with_defaults(params)
    g = P["gnss"]
    kin_files = dict(zip(P["clips"], inputs["kinematics"]))
    used = [inputs["calibration"]] + log_files(inputs["gnss"], g) + \
        [kin_files[c] for c in (g["clips"] or P["clips"]) if c in kin_files]
    out = dict(doc)
    out["provenance"] = provenance.record("50-align-gnss", {"gnss": g}, used)
    return provenance.write_json(outputs["alignment"], jsonable(out))


def run_alignment(crossing: str, P: Mapping[str, Any]) -> tuple[dict, list[dict]]:
    """:func:`align_stage` on the crossing's files as the DAG names them (:mod:`lib.stages`);
    ``P``: the crossing's validated params."""
    from .. import stages

    ins, _ = stages.files("50-align-gnss", crossing, None, with_defaults(P))
    return align_stage(ins, P, crossing)


def write_alignment(crossing: str, doc: Mapping[str, Any], P: Mapping[str, Any]) -> Path:
    """:func:`write_stage` to ``data/processed/<c>/gnss_alignment.json`` (the DAG's files)."""
    from .. import stages

    ins, outs = stages.files("50-align-gnss", crossing, None, with_defaults(P))
    return write_stage(outs, doc, P, ins)


def jsonable(obj: Any) -> Any:
    """Drop private keys (``_...``), turn NaN/inf into None and numpy scalars into Python."""
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items() if not str(k).startswith("_")}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj

"""Helpers of the reviewer's report (``notebooks/90-report.ipynb``): gather a crossing's
artefacts, summarise each stage's quality figures, and build the provenance table.

Every function tolerates missing artefacts: it returns ``None`` (or an empty table) and the
notebook says that the artefact is absent, so a report can be rendered at any stage of a
crossing's processing.
"""
from __future__ import annotations

import html
import json
import math
import re
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import pandas as pd

from . import paths, provenance, stages


def plain(text: Any) -> str:
    """``text`` made safe to put into Markdown or HTML: shown exactly as typed, never run.

    Free text from ``params/<crossing>.yaml`` (``description``, ``report.title``,
    ``report.author``) reaches the rendered ``report.html`` through Markdown, which passes raw
    HTML through; a ``<script>`` there would run when a reviewer opens the report. HTML special
    characters are escaped (``html.escape``) and Markdown's inline markup characters are
    backslash-escaped, so the reader sees the literal text.
    """
    s = html.escape("" if text is None else str(text), quote=False)
    return re.sub(r"([\\`*_{}\[\]()#+!|~])", r"\\\1", s)


def header_markdown(title: str, description: str, author: str, clips: Sequence[str],
                    commit: str, synthetic: bool = False, date: str | None = None) -> str:
    """Markdown of the report's heading: a banner when the crossing is synthetic, title,
    description, analyst, clips, the date (``date``, e.g. the UTC day the report was made)
    and git commit.

    Every text from params goes through :func:`plain`.
    """
    out = ""
    if synthetic:
        out += ("> **Synthetic crossing.** Every video and vehicle here was rendered by the "
                "simulator (`lib.simulate`) with exact truth: the figures test the method, "
                "they are not a measurement of real drivers.\n\n")
    out += f"## {plain(title)}\n\n"
    if description:
        out += f"{plain(description)}\n\n"
    if author:
        out += f"Analyst: {plain(author)}\n\n"
    when = f"Report of {plain(date)}. " if date else ""
    return out + f"{when}Clips: {plain(', '.join(clips))}. Git commit: `{commit}`."


def readable(df: pd.DataFrame, digits: int = 3) -> pd.DataFrame:
    """``df`` with every number as text a reader takes in: a column whose name contains
    ``p`` as a word (``... p``, ``p (...)``, ``p_value``) as a p value (``< 0.001`` below
    0.001, else 3 decimals), other floats with ``digits`` decimals (integers unchanged), and
    missing values (None, NaN) as an en dash."""
    def is_p(col) -> bool:
        words = str(col).replace("_", " ").replace("(", " ").split()
        return "p" in words or "p-value" in words

    def fmt(v, p):
        if v is None or (isinstance(v, float) and not np.isfinite(v)):
            return "–"
        if isinstance(v, (bool, np.bool_)):
            return str(bool(v))
        if isinstance(v, (int, np.integer)):
            return str(int(v))
        if isinstance(v, (float, np.floating)):
            if p:
                return "< 0.001" if v < 0.001 else f"{v:.3f}"
            return f"{v:.{digits}f}"
        return str(v)

    out = df.copy()
    for col in out.columns:
        p = is_p(col)
        out[col] = [fmt(v, p) for v in out[col].tolist()]
    return out


def load_json(path: str | Path) -> dict | None:
    """Parsed JSON file, or ``None`` when it does not exist."""
    p = Path(path)
    if not p.is_file():
        return None
    with open(p, encoding="utf-8") as f:
        return json.load(f)


def rel(path: str | Path) -> str:
    """Path relative to the project root when possible (for display)."""
    p = Path(path)
    try:
        return str(p.resolve().relative_to(paths.ROOT))
    except ValueError:
        return str(p)


def artefacts(crossing: str, P: Mapping) -> dict[str, Path]:
    """Every file of the crossing that the report may show, by name (existing or not): the raw
    files the stages read (:func:`lib.stages.raw_files`: ``points``, ``scene``, ``video:<clip>``,
    ``timestamps:<clip>``, ``truth:<clip>``) and every stage's outputs (:func:`lib.stages.outputs`,
    per-clip ones as ``<name>:<clip>``, e.g. ``tracks:cam1``; ``recommended``, ``alignment``,
    ``summary``, ...), without the executed notebooks and the report itself. ``P``: the
    crossing's validated params."""
    a: dict[str, Path] = dict(stages.raw_files(crossing, P))
    for st in stages.STAGES.values():
        if st.name == "90-report":  # the report itself is being written
            continue
        for clip in (P["clips"] if st.per_clip else [None]):
            for name, p in st.outputs(crossing, clip).items():
                a[f"{name}:{clip}" if clip else name] = Path(p)
    return a


def inventory(A: Mapping[str, Path]) -> pd.DataFrame:
    """Table of the artefacts ``A`` (:func:`artefacts`): name, path, present, size (kB)."""
    rows = []
    for name, p in A.items():
        p = Path(p)
        rows.append({"artefact": name, "path": rel(p), "present": p.is_file(),
                     "size_kB": round(p.stat().st_size / 1024, 1) if p.is_file() else None})
    return pd.DataFrame(rows)


def missing_note(what: str, path: str | Path, stage: str = "") -> str:
    """Markdown sentence for an absent artefact."""
    s = f"*{what} not available: `{rel(path)}` does not exist"
    return s + (f" (stage {stage} has not run or does not apply to this crossing).*" if stage
                else ".*")


# --------------------------------------------------------------------------------------------
# calibration
# --------------------------------------------------------------------------------------------

def calibration_summary(path: str | Path) -> dict | None:
    """Key calibration-quality figures of a ``calibration.json`` (``None`` if absent).

    Returns ``{"headline": DataFrame, "methods": DataFrame, "residuals": DataFrame}``.
    """
    cal = load_json(path)
    if cal is None:
        return None
    wf = cal.get("world_frame") or {}
    unc = cal.get("uncertainty") or {}
    head = pd.DataFrame([
        ("method", cal.get("method")),
        ("control points", len(cal.get("residuals") or [])),
        ("RMS residual [m]", cal.get("rms_m")),
        ("RMS residual [px]", cal.get("rms_px")),
        ("leave-one-out RMS [m]", cal.get("loo_rms_m")),
        ("world frame", f"{wf.get('kind')} {wf.get('crs') or ''}".strip()),
        ("lens model", "K + distortion" if cal.get("camera") else "none (pinhole homography)"),
        ("image size [px]", cal.get("image_size")),
        ("click sigma [px]", unc.get("click_sigma_px")),
        ("survey sigma [m]", unc.get("survey_sigma_m")),
    ], columns=["quantity", "value"])
    head["value"] = head["value"].map(_fmt)
    methods = pd.DataFrame([{"method": k, **{kk: vv for kk, vv in v.items()
                                              if not isinstance(vv, (list, dict))}}
                            for k, v in (cal.get("methods") or {}).items()])
    res = pd.DataFrame(cal.get("residuals") or [])
    return {"headline": head, "methods": methods, "residuals": res}


def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else str(v)
    return str(v)


# --------------------------------------------------------------------------------------------
# tracking
# --------------------------------------------------------------------------------------------

def tracking_summary(A: Mapping[str, Path], clips: Sequence[str]) -> pd.DataFrame | None:
    """Per clip: detections, tracks, median track duration, share of matched (detector-backed)
    track samples, frames with at least one track, from the artefacts ``A``
    (``tracks:<clip>``, ``detections:<clip>``); ``None`` when no tracks file exists."""
    rows = []
    for c in clips:
        tf = Path(A[f"tracks:{c}"])
        if not tf.is_file():
            continue
        tr = pd.read_parquet(tf)
        df = Path(A[f"detections:{c}"])
        n_det = len(pd.read_parquet(df, columns=["frame"])) if df.is_file() else None
        dur = tr.groupby("track_id")["t"].agg(lambda t: t.max() - t.min()) if len(tr) else \
            pd.Series(dtype=float)
        rows.append({
            "clip": c, "detections": n_det, "tracks": int(tr["track_id"].nunique()),
            "track samples": len(tr),
            "median track duration [s]": float(dur.median()) if len(dur) else None,
            "tracks >= 1 s": int((dur >= 1.0).sum()),
            "matched share [%]": 100 * float(tr["matched"].mean()) if len(tr) else None,
            "frames with a track": int(tr["frame"].nunique()),
        })
    return pd.DataFrame(rows) if rows else None


def mot_table(A: Mapping[str, Path], clips: Sequence[str], mot: Mapping[str, Any]
              ) -> pd.DataFrame | None:
    """MOT metrics of each clip whose tracks and truth boxes both exist (synthetic crossings):
    :func:`lib.tracking.mot_metrics` with ``tracking.mot`` (``iou``, ``min_visibility``), as
    the tracking notebook shows them. One row per clip: MOTA, IDF1, precision, recall (1),
    identity switches, misses, false positives, truth boxes; None when no clip has both."""
    from . import tracking

    rows = []
    for clip in clips:
        tp, gp = A.get(f"tracks:{clip}"), A.get(f"truth:{clip}")
        if tp is None or gp is None or not Path(tp).is_file() or not Path(gp).is_file():
            continue
        m = tracking.mot_metrics(pd.read_parquet(tp), pd.read_csv(gp), iou=float(mot["iou"]),
                                 min_visibility=float(mot["min_visibility"]))
        rows.append({"clip": clip, "MOTA": m["mota"], "IDF1": m["idf1"],
                     "precision": m["precision"], "recall": m["recall"],
                     "identity switches": int(m["num_switches"]),
                     "misses": int(m["num_misses"]),
                     "false positives": int(m["num_false_positives"]),
                     "truth boxes": int(m["num_objects"])})
    return pd.DataFrame(rows).set_index("clip") if rows else None


def table_from_file(path: Path) -> list[tuple[str, pd.DataFrame]]:
    """Tables in a CSV or JSON file (JSON: see :func:`json_tables`)."""
    if path.suffix == ".csv":
        return [(path.name, pd.read_csv(path))]
    return json_tables(load_json(path) or {}, path.name)


def json_tables(obj: Any, title: str = "", max_depth: int = 3) -> list[tuple[str, pd.DataFrame]]:
    """Readable tables of a JSON document of unknown layout: the scalar fields of each object
    become a (field, value) table, lists of objects become one table each (recursively);
    the ``provenance`` key is skipped (it has its own section)."""
    out: list[tuple[str, pd.DataFrame]] = []

    def walk(o: Any, name: str, depth: int) -> None:
        if depth > max_depth:
            return
        if isinstance(o, Mapping):
            scal = {k: v for k, v in o.items() if not isinstance(v, (Mapping, list))
                    and k != "provenance"}
            if scal:
                out.append((name or "values", pd.DataFrame(
                    [(k, _fmt(v)) for k, v in scal.items()], columns=["field", "value"])))
            for k, v in o.items():
                if k == "provenance" or not isinstance(v, (Mapping, list)):
                    continue
                walk(v, f"{name}.{k}" if name else k, depth + 1)
        elif isinstance(o, list) and o and all(isinstance(x, Mapping) for x in o):
            flat = pd.json_normalize(o, max_level=1)
            flat = flat[[c for c in flat.columns
                         if not flat[c].map(lambda v: isinstance(v, (list, dict))).any()]]
            out.append((name, flat))

    walk(obj, title, 0)
    return out


# --------------------------------------------------------------------------------------------
# provenance
# --------------------------------------------------------------------------------------------

def _artefact_provenance(p: Path) -> dict | None:
    try:
        if p.suffix == ".parquet":
            return provenance.read_parquet_provenance(p)
        if p.suffix == ".json":
            d = load_json(p)
            return d.get("provenance") if isinstance(d, Mapping) else None
        side = p.with_name(p.stem.split(".")[0] + ".provenance.json")
        if p.name.startswith("events") and side.is_file():
            return load_json(side)
    except Exception:  # unreadable provenance is reported as absent, never fatal
        return None
    return None


def provenance_tables(A: Mapping[str, Path], raw_dir: str | Path, hash_raw: bool = True) -> dict:
    """Provenance of the report: the artefacts ``A`` (:func:`artefacts`) and the raw folder.

    Returns
    -------
    dict
        ``artefacts``: DataFrame (artefact, SHA-256, producing stage, git commit of the run);
        ``raw_inputs``: DataFrame (every file under ``data/raw/<crossing>`` with SHA-256, when
        ``hash_raw``); ``versions``: DataFrame of package versions; ``git``: dict.
    """
    rows = []
    for name, p in A.items():
        p = Path(p)
        if not p.is_file() or name.startswith(("video:", "truth:", "timestamps:")) \
                or name in ("scene", "points"):
            continue
        pr = _artefact_provenance(p) or {}
        rows.append({"artefact": rel(p), "sha256": provenance.sha256(p)[:16] + "…",
                     "stage": pr.get("stage", "—"),
                     "git commit": ((pr.get("git") or {}).get("commit") or "—")[:10],
                     "inputs hashed": len(pr.get("inputs") or {})})
    raw = []
    rd = Path(raw_dir)
    if hash_raw and rd.is_dir():
        for f in sorted(rd.rglob("*")):
            if f.is_file():
                raw.append({"file": rel(f), "size_kB": round(f.stat().st_size / 1024, 1),
                            "sha256": provenance.sha256(f)})
    vers = provenance.package_versions()
    return {
        "artefacts": pd.DataFrame(rows),
        "raw_inputs": pd.DataFrame(raw, columns=["file", "size_kB", "sha256"]),
        "versions": pd.DataFrame(sorted(vers.items()), columns=["package", "version"]),
        "git": provenance.git_commit(),
    }


def stage_notebooks(crossing: str, clips: Sequence[str]) -> pd.DataFrame:
    """The executed stage notebooks of the crossing (``.ipynb`` / ``.html``) that exist."""
    rows = []
    for name, st in stages.STAGES.items():
        if name == "90-report":
            continue
        for clip in (clips if st.per_clip else [None]):
            nb = paths.stage_notebook(crossing, name, clip)
            for p in (nb.with_suffix(".html"), nb):
                if p.is_file():
                    rows.append({"stage": nb.stem, "file": rel(p)})
    return pd.DataFrame(rows, columns=["stage", "file"])


def format_interval(iv: Any, digits: int = 2, negate: bool = False) -> str:
    """``"low .. high"`` of an interval dict (or its 'not computed' string)."""
    if not isinstance(iv, Mapping):
        return str(iv)
    lo, hi = iv["low"], iv["high"]
    if negate:
        lo, hi = -hi, -lo
    return f"{lo:.{digits}f} .. {hi:.{digits}f}"


def md_table(df: pd.DataFrame, floatfmt: str = ".3g") -> str:
    """DataFrame as a Markdown table (no extra dependency: ``tabulate`` is not required)."""
    if df is None or len(df) == 0:
        return "*(empty)*"

    def cell(v):
        if isinstance(v, (float, np.floating)):
            return "—" if not np.isfinite(v) else format(float(v), floatfmt)
        return "—" if v is None else str(v).replace("|", "\\|")

    head = "| " + " | ".join(map(str, df.columns)) + " |"
    sep = "|" + "---|" * len(df.columns)
    body = ["| " + " | ".join(cell(v) for v in r) + " |" for r in df.itertuples(index=False)]
    return "\n".join([head, sep] + body)

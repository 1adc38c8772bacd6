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
        if v is None or v is pd.NA or v is pd.NaT or (isinstance(v, float)
                                                       and not np.isfinite(v)):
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

def _variance_note(vt: Any) -> str:
    """Words for ``calibration.json`` ``uncertainty.variance_test``
    (:func:`lib.calibration.uncertainty.variance_factor`)."""
    if not isinstance(vt, Mapping):
        return "–"
    if not vt.get("dof"):
        return "not tested (no redundant control point)"
    p = vt.get("p_value")
    ptxt = "< 0.001" if p is not None and p < 0.001 else f"{p:.3f}"
    if vt.get("scaled"):
        return (f"yes: the residuals are {vt['scale']:.1f} x the stated sigmas (chi-square "
                f"{vt['chi2']:.1f} on {vt['dof']} degrees of freedom, p {ptxt}); every interval "
                "uses the sigmas scaled by that factor")
    why = "rule: never" if vt.get("rule") == "never" else f"chi-square p {ptxt}"
    return f"no: the residuals agree with the stated sigmas ({why})"


def calibration_summary(path: str | Path) -> dict | None:
    """Key calibration-quality figures of a ``calibration.json`` (``None`` if absent).

    Returns
    -------
    dict or None
        ``headline``: (quantity, value) table, values as text; ``methods``: one row per
        homography method compared (RMS residual m and px, largest residual m, leave-one-out
        RMS m, inliers), the selected one marked; ``residuals``: one row per control point
        (image u, v px; world x, y m; residual m and px, its x / y parts m; the leave-one-out
        error m where computed). Column names carry the units.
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
        ("uncertainty scaled to the residuals", _variance_note(unc.get("variance_test"))),
    ], columns=["quantity", "value"])
    head["value"] = head["value"].map(_fmt)
    mnames = {"rms_m": "RMS residual [m]", "rms_px": "RMS residual [px]",
              "max_m": "largest residual [m]", "loo_rms_m": "leave-one-out RMS [m]",
              "rms_norm": "RMS normalised residual", "n_inliers": "inliers"}
    mrows = []
    ms = cal.get("methods") or {}
    for k, v in sorted(ms.items(), key=lambda kv: kv[0] != cal.get("method")):  # selected first
        r = {"method": k + (" (selected)" if k == cal.get("method") else "")}
        r.update({lab: v.get(key) for key, lab in mnames.items() if key in v})
        mrows.append(r)
    methods = pd.DataFrame(mrows)
    if "inliers" in methods.columns:
        methods["inliers"] = methods["inliers"].astype("Int64")  # a count, blank where absent
    rnames = {"point_id": "point", "u": "u [px]", "v": "v [px]", "x": "x [m]", "y": "y [m]",
              "err_m": "residual [m]", "err_px": "residual [px]", "err_x_m": "residual x [m]",
              "err_y_m": "residual y [m]", "err_norm": "normalised residual"}
    res = pd.DataFrame(cal.get("residuals") or [])
    if len(res):
        res = res[[c for c in rnames if c in res.columns]
                  + [c for c in res.columns if c not in rnames]].rename(columns=rnames)
        loo = {d.get("point_id"): d.get("err_m") for d in cal.get("loo") or []
               if isinstance(d, Mapping)}
        if loo and "point" in res.columns:
            res["leave-one-out error [m]"] = res["point"].map(loo)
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


# --------------------------------------------------------------------------------------------
# per-event table (with thumbnails)
# --------------------------------------------------------------------------------------------

#: Columns of the per-event table: (header, events.csv column, factor, decimals). A quantity
#: is shown with its 95 % interval where ``events.csv`` has ``<column>_lo`` and
#: ``<column>_hi`` (same unit as the column; the factor applies to all three).
EVENT_TABLE_COLUMNS = (
    ("onset t [s]", "t_onset_s", 1.0, 2),
    ("v0 [km/h]", "v0_ms", 3.6, 1),
    ("mean deceleration [m/s²]", "mean_decel_ms2", 1.0, 2),
    ("MFDD [m/s²]", "mfdd_decel_ms2", 1.0, 2),
    ("braking distance [m]", "braking_distance_m", 1.0, 1),
    ("duration [s]", "duration_s", 1.0, 2),
)

#: Text of a missing value in the report's tables (never "nan").
DASH = "–"


def number(v: Any, digits: int = 2) -> str:
    """``v`` with ``digits`` decimals, or :data:`DASH` when missing or not finite (None, NaN,
    inf, an empty or non-numeric text)."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return DASH
    return f"{f:.{digits}f}" if math.isfinite(f) else DASH


def has_intervals(events: pd.DataFrame) -> dict[str, bool]:
    """Per quantity of :data:`EVENT_TABLE_COLUMNS`: whether ``events`` has both its
    ``<column>_lo`` and ``<column>_hi`` interval columns."""
    return {col: f"{col}_lo" in events.columns and f"{col}_hi" in events.columns
            for _, col, _, _ in EVENT_TABLE_COLUMNS}


def value_with_interval(row: Mapping, col: str, factor: float = 1.0, digits: int = 2) -> str:
    """``"value (lo–hi)"`` of column ``col`` of an events row, times ``factor``, when the row
    has finite ``<col>_lo`` and ``<col>_hi``; the value alone otherwise; :data:`DASH` for a
    missing value."""
    def get(c):
        try:
            v = float(row[c]) * factor
        except (KeyError, TypeError, ValueError):
            return None
        return v if math.isfinite(v) else None

    v, lo, hi = get(col), get(f"{col}_lo"), get(f"{col}_hi")
    if v is None:
        return DASH
    s = number(v, digits)
    if lo is not None and hi is not None:
        s += f" ({number(lo, digits)}–{number(hi, digits)})"
    return s


def event_rows(events: pd.DataFrame) -> pd.DataFrame:
    """The per-event table as text, one row per event: ``event``, ``clip``, ``track``,
    ``onset frame`` and the quantities of :data:`EVENT_TABLE_COLUMNS` (value, and its 95 %
    interval in brackets where the columns exist), every missing value a dash."""
    rows = []
    for r in events.to_dict("records"):
        out = {"event": DASH if r.get("event_id") is None else str(r["event_id"]),
               "clip": str(r.get("clip", DASH)),
               "track": number(r.get("track_id"), 0),
               "onset frame": number(r.get("frame_onset"), 0)}
        if out["onset frame"].startswith("-"):
            out["onset frame"] = DASH
        for head, col, factor, digits in EVENT_TABLE_COLUMNS:
            out[head] = value_with_interval(r, col, factor, digits)
        rows.append(out)
    cols = ["event", "clip", "track", "onset frame"] + [h for h, *_ in EVENT_TABLE_COLUMNS]
    return pd.DataFrame(rows, columns=cols)


def image_tag(data: bytes | None, alt: str = "", mime: str = "image/jpeg") -> str:
    """``<img>`` with the image embedded as base64 (``data:`` URL) and its pixel size, or a
    dash without one."""
    import base64

    if not data:
        return f'<span class="wb-none">{DASH}</span>'
    b64 = base64.b64encode(data).decode("ascii")
    size = ""
    try:
        import cv2

        im = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if im is not None:
            size = f' width="{im.shape[1]}" height="{im.shape[0]}"'
    except Exception:  # an undecodable picture is still embedded, at its natural size
        size = ""
    return f'<img src="data:{mime};base64,{b64}"{size} alt="{html.escape(alt)}">'


# the report's table style (per-event table and table_html), shared

def _style(rules: str) -> str:
    """A ``<style>`` block whose every selector also applies inside JupyterLab's rendered
    output (``.jp-RenderedHTMLCommon X``: more specific than the lab template's own table
    rules, which right-align every cell, fix the layout and centre the table)."""
    out = []
    for sel, body in re.findall(r"([^{}]+)\{([^}]*)\}", rules):
        sels = [x.strip() for x in sel.split(",") if x.strip()]
        both = ", ".join(sels + [f".jp-RenderedHTMLCommon {x}" for x in sels])
        out.append(f"{both} {{{body.strip()}}}")
    return "<style>\n" + "\n".join(out) + "\n</style>"


_CSS = _style("""
table.wb-table, table.wb-events { border-collapse: collapse; font-size: 13px;
  table-layout: auto; margin: 4px 0 12px 0; }
table.wb-wide, table.wb-events { width: 100%; }
table.wb-table th, table.wb-events th { text-align: left; vertical-align: bottom;
  border-bottom: 2px solid #888; padding: 3px 8px; background: #f4f4f4; }
table.wb-table td, table.wb-events td { text-align: left; vertical-align: middle;
  border-bottom: 1px solid #ddd; padding: 2px 8px; font-variant-numeric: tabular-nums; }
table.wb-table td.num, table.wb-events td.num { text-align: right; white-space: nowrap; }
table.wb-table th.num, table.wb-events th.num { text-align: right; }
table.wb-events td { white-space: nowrap; padding: 3px 8px; }
table.wb-events td.img { padding: 2px 4px; width: 1px; }
table.wb-events td.img img { display: block; max-width: none; border: 1px solid #999; }
table.wb-table tbody tr:nth-child(even), table.wb-events tbody tr:nth-child(even) {
  background: #fafafa; }
""")


def event_table_html(events: pd.DataFrame, thumbnails: Mapping[Any, bytes] | None = None,
                     anchor: str | None = "events", mime: str = "image/jpeg") -> str:
    """The per-event table of the report as HTML: thumbnail, event id, clip, track, onset
    frame and the quantities of :data:`EVENT_TABLE_COLUMNS` (:func:`event_rows`).

    Parameters
    ----------
    events : DataFrame
        ``events.csv`` (in the order to show).
    thumbnails : mapping event_id -> bytes, optional
        Encoded images (:func:`lib.thumbnails.event_thumbnails`); an event without one shows
        a dash. ``None``: no picture column.
    anchor : str, optional
        ``id`` of the table (``report.html#events`` scrolls to it).
    mime : str
        MIME type of the thumbnails.

    Returns
    -------
    str
        HTML (a ``<style>`` block and one ``<table class="wb-events">``); every text is
        escaped, no cell says ``nan``.
    """
    tab = event_rows(events)
    heads = list(tab.columns)
    ids = events["event_id"].tolist() if "event_id" in events.columns else [None] * len(events)
    text_cols = {"event", "clip", "vehicle at onset"}
    th = "".join(("<th>" if h in text_cols else '<th class="num">') + html.escape(h) + "</th>"
                 for h in (["vehicle at onset"] if thumbnails is not None else []) + heads)
    body = []
    for eid, r in zip(ids, tab.to_dict("records")):
        cells = []
        if thumbnails is not None:
            cells.append(f'<td class="img">{image_tag(thumbnails.get(eid), f"event {eid}", mime)}'
                         "</td>")
        for h in heads:
            cls = "" if h in text_cols else ' class="num"'
            cells.append(f"<td{cls}>{html.escape(r[h])}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    aid = f' id="{html.escape(anchor)}"' if anchor else ""
    return (_CSS + f'<table class="wb-events"{aid}><thead><tr>{th}</tr></thead><tbody>'
            + "".join(body) + "</tbody></table>")


def table_css() -> str:
    """The ``<style>`` block of :func:`table_html` tables (shown once per report is enough;
    repeating it is harmless)."""
    return _CSS


def _numeric_text(s: str) -> bool:
    return bool(re.fullmatch(r"[<>≤≥~±+\-–−]?\s*[\d.,]+(e[+-]?\d+)?\s*(%|s|m|px)?( \(.*\))?",
                             s.strip())) or s.strip() == DASH


def table_html(df: pd.DataFrame, digits: int = 3, formats: Mapping[str, int] | None = None,
               index: bool = False, wide: bool = False, css: bool = True) -> str:
    """A table a person reads: every row and column (no pandas clipping), numbers with a fixed
    number of decimals, missing values as a dash, right-aligned numbers.

    Parameters
    ----------
    df : DataFrame
        The table (its index is shown only with ``index``).
    digits : int
        Decimals of floats (:func:`readable`; p-value columns as ``< 0.001`` / 3 decimals).
    formats : mapping column -> int, optional
        Decimals per column, overriding ``digits``.
    index : bool
        Show the index as the first column.
    wide : bool
        Full page width (long tables).
    css : bool
        Prepend the ``<style>`` block.

    Returns
    -------
    str
        HTML of one ``<table class="wb-table">`` (escaped text).
    """
    if df is None:
        return ""
    d = df.reset_index() if index else df
    out = readable(d, digits)
    for col, k in (formats or {}).items():
        if col in d.columns:
            out[col] = readable(d[[col]], k)[col]
    # a column of numbers (at least 80 % of its cells) is right-aligned as a whole (head and
    # cells), any other left-aligned
    num = [sum(_numeric_text(str(v)) for v in out[c]) >= 0.8 * len(out) and
           any(str(v).strip() not in ("", DASH) for v in out[c]) for c in out.columns]
    attr = [' class="num"' if k else "" for k in num]
    th = "".join(f"<th{a}>{html.escape(str(c))}</th>" for c, a in zip(out.columns, attr))
    body = []
    for r in out.itertuples(index=False):
        cells = [f"<td{a}>{html.escape(str(v))}</td>" for v, a in zip(r, attr)]
        body.append("<tr>" + "".join(cells) + "</tr>")
    cls = "wb-table wb-wide" if wide else "wb-table"
    return ((_CSS if css else "") + f'<table class="{cls}"><thead><tr>{th}</tr></thead>'
            f"<tbody>{''.join(body)}</tbody></table>")


def key_value_table(pairs: Sequence[tuple[str, Any]], digits: int = 3,
                    header: tuple[str, str] = ("quantity", "value")) -> pd.DataFrame:
    """A two-column table of ``(label, value)`` pairs, the values as text: floats with
    ``digits`` significant digits, None/NaN a dash, lists and mappings joined by commas."""
    def text(v):
        if isinstance(v, (list, tuple)):
            return ", ".join(text(x) for x in v) if v else DASH
        if isinstance(v, Mapping):
            return ", ".join(f"{k} {text(x)}" for k, x in v.items()) if v else DASH
        if isinstance(v, (float, np.floating)) and math.isfinite(v):
            return f"{float(v):.{digits}g}"
        return readable(pd.DataFrame({"v": [v]}, dtype=object), digits)["v"].iloc[0]

    return pd.DataFrame([(str(k), text(v)) for k, v in pairs], columns=list(header))


# --------------------------------------------------------------------------------------------
# section 3: validation, GNSS alignment, recommended smoothing as tables a person reads
# --------------------------------------------------------------------------------------------

#: The kinematic quantities of ``validation.json`` (``s, v, a``; ``pos``) with their units.
_QUANTITY = {"s": ("distance s", "m"), "v": ("speed v", "m/s"), "a": ("acceleration a", "m/s²"),
             "pos": ("position (x, y)", "m")}


def _part(doc: Mapping, key: str) -> Mapping:
    """The mapping ``doc[key]`` of an artefact document, ``{}`` when absent or null."""
    v = doc.get(key)
    return v if isinstance(v, Mapping) else {}


def _num(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _params_text(p: Any) -> str:
    """``{"q": 0.5, "r": 1}`` as ``q = 0.5, r = 1`` (a dash when empty)."""
    if isinstance(p, str):
        try:
            p = json.loads(p)
        except ValueError:
            return p
    if not isinstance(p, Mapping) or not p:
        return DASH if not p else str(p)

    def one(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        if isinstance(v, Mapping):
            return "{" + _params_text(v) + "}"
        return str(v)

    return ", ".join(f"{k} = {one(v)}" for k, v in p.items())


def _clip_table(rows: list, clips: Mapping) -> pd.DataFrame:
    """Rows as a table, without the ``clip`` column when the crossing has one clip."""
    t = pd.DataFrame(rows)
    return t.drop(columns="clip") if len(clips) == 1 else t


def validation_tables(doc: Mapping) -> list[tuple[str, pd.DataFrame]]:
    """``validation.json`` as (sentence, table) pairs for the report, in reading order.

    1. the settings evaluated (reference point, smoother and its parameters, evaluation
       window);
    2. per clip and quantity (distance, speed, acceleration, position): RMSE and NRMSE of the
       video measurement against truth, beside the reference study's where the scene is one
       of its cases;
    3. per clip and reference point: the RMSE of each quantity (the choice of point);
    4. per braking vehicle: the mean deceleration measured and true, their difference (m/s²),
       and the onset lag (s).

    Parameters
    ----------
    doc : mapping
        ``validation.json`` (:func:`lib.validation.validate_stage`).

    Returns
    -------
    list of (str, DataFrame)
        Tables with units in the column names; numbers still numbers (format with
        :func:`table_html`). Missing parts are left out.
    """
    out: list[tuple[str, pd.DataFrame]] = []
    ev = doc.get("evaluation") or {}
    case = _part(doc, "study_case")
    clips = doc.get("clips") or {}
    settings = [("reference point", doc.get("ref_point")), ("smoother", doc.get("smoother")),
                ("smoother parameters", _params_text(doc.get("smoother_params"))),
                ("evaluation starts [s after first detection]", ev.get("settle_s")),
                ("truth vehicles / video tracks / tracks associated with a vehicle", ", ".join(
                    f"{c.get('n_vehicles')} / {c.get('n_tracks')} / {len(c.get('association') or [])}"
                    + (f" ({k})" if len(clips) > 1 else "") for k, c in clips.items()) or None),
                ("evaluated samples", ", ".join(
                    f"{(c.get('metrics') or {}).get('n_samples')}" + (f" ({k})" if len(clips) > 1
                                                                       else "")
                    for k, c in clips.items()) or None),
                ("reference study case", f"yaw {case.get('yaw_deg')}°, {case.get('profile')}"
                 if case else "none (the scene is not one of the study's)")]
    out.append(("What was evaluated: the trajectory settings of this run; the errors below "
                "are of the video measurement against the simulator's exact truth"
                + (f" ({ev['note']})." if ev.get("note") else "."),
                key_value_table(settings, 3, ("setting", "value"))))
    study = doc.get("study") or {}
    rows = []
    for clip, c in clips.items():
        m = c.get("metrics") or {}
        for q, (name, unit) in _QUANTITY.items():
            mq = m.get(q) or {}
            if not mq:
                continue
            r = {"clip": clip, "quantity": name, "unit": unit, "RMSE": _num(mq.get("rmse")),
                 "NRMSE [%]": None if _num(mq.get("nrmse")) is None else 100 * mq["nrmse"]}
            if study:
                sq = study.get(q) or {}
                r["study RMSE"] = _num(sq.get("rmse"))
                r["study NRMSE [%]"] = (None if _num(sq.get("nrmse")) is None
                                        else 100 * sq["nrmse"])
                if r["RMSE"] is not None and r["study RMSE"] is not None:
                    r["better than the study"] = "yes" if r["RMSE"] < r["study RMSE"] else "no"
            rows.append(r)
    if rows:
        t = _clip_table(rows, clips)
        out.append(("Error of the video measurement against truth, per quantity: root mean "
                    "square error (in the quantity's unit) and NRMSE (RMSE over the truth's "
                    "range, %)" + (", beside the reference study's figures for this case."
                                   if study else "."), t))
    rows = []
    for clip, c in clips.items():
        for ref, d in _part(c, "ref_points").items():
            m = (d or {}).get("metrics") or {}
            rows.append({"clip": clip, "reference point": ref
                         + (" (used)" if ref == doc.get("ref_point") else ""),
                         "s RMSE [m]": _num((m.get("s") or {}).get("rmse")),
                         "v RMSE [m/s]": _num((m.get("v") or {}).get("rmse")),
                         "a RMSE [m/s²]": _num((m.get("a") or {}).get("rmse")),
                         "position RMSE [m]": _num((m.get("pos") or {}).get("rmse"))})
    if rows:
        t = _clip_table(rows, clips)
        out.append(("The same errors with each reference point of the box (the point of the "
                    "vehicle that is projected onto the road):", t))
    rows = []
    for clip, c in clips.items():
        for b in c.get("braking") or []:
            est, tru = _num(b.get("mean_decel_est_ms2")), _num(b.get("mean_decel_true_ms2"))
            rows.append({"clip": clip, "vehicle": b.get("vehicle_id"), "track": b.get("track_id"),
                         "true onset t [s]": _num(b.get("onset_t_true")),
                         "mean deceleration measured [m/s²]": est,
                         "true [m/s²]": tru,
                         "error [m/s²]": None if est is None or tru is None else est - tru,
                         "onset lag [s]": _num(b.get("onset_lag_xcorr_s")),
                         "braking phase covered": b.get("phase_covered")})
    if rows:
        t = _clip_table(rows, clips)
        out.append(("Per braking vehicle of the scene: the mean deceleration over its true "
                    "braking phase from the smoothed kinematics, the true value, their "
                    "difference, and how late the measured deceleration starts (cross-"
                    "correlation lag, s; positive = late).", t))
    return out


def gnss_tables(doc: Mapping) -> list[tuple[str, pd.DataFrame]]:
    """``gnss_alignment.json`` as (sentence, table) pairs: every log against every clip with
    its status (and the reason when it failed), then per aligned drive the clock offset and
    the errors of the video measurement against the GNSS track (RMSE, NRMSE, bias, lag per
    quantity). ``[]`` when the document has no drive (its ``note`` says why)."""
    out: list[tuple[str, pd.DataFrame]] = []
    drives = doc.get("drives") or []
    if drives:
        rows = []
        for d in drives:
            co = d.get("clock_offset") or {}
            rows.append({"GNSS log": d.get("gnss_file"), "clip": d.get("clip"),
                         "status": d.get("status"), "track": d.get("track_id"),
                         "clock offset [s]": _num(co.get("offset_s")),
                         "offset sigma [s]": _num(co.get("sigma_s")),
                         "message": d.get("message") or DASH})
        out.append(("Each GNSS log against each clip: which video track it was associated "
                    "with and the clock offset found (t_gnss = t_video + offset).",
                    pd.DataFrame(rows)))
    rows = []
    for d in drives:
        if d.get("status") != "ok":
            continue
        met = d.get("metrics") or {}
        for q, unit in (("position", "m"), ("distance", "m"), ("speed", "m/s"),
                        ("acceleration", "m/s²")):
            mq = met.get(q) or {}
            if not mq:
                continue
            rows.append({"GNSS log": d.get("gnss_file"), "clip": d.get("clip"), "quantity": q,
                         "unit": unit, "RMSE": _num(mq.get("rmse")),
                         "NRMSE [%]": None if _num(mq.get("nrmse")) is None else 100 * mq["nrmse"],
                         "bias": _num(mq.get("bias")), "lag [s]": _num(mq.get("lag_s"))})
    if rows:
        out.append(("Video measurement against the GNSS track of each aligned drive, per "
                    "quantity (in its unit; bias = mean of video - GNSS).", pd.DataFrame(rows)))
    return out


def smoothing_tables(rec: Mapping) -> list[tuple[str, pd.DataFrame]]:
    """``smoothing.recommended.yaml`` as (sentence, table) pairs: the best grid point of each
    smoother (its parameters, score and errors against truth), the recommended one first and
    marked, and the ``trajectory`` block to copy into the params."""
    out: list[tuple[str, pd.DataFrame]] = []
    best = (rec.get("trajectory") or {}).get("smoother")
    per = rec.get("per_smoother") or {}
    rows = []
    for name, d in per.items():
        rows.append({"smoother": name + (" (recommended)" if name == best else ""),
                     "parameters": _params_text(d.get("params")), "score": _num(d.get("score")),
                     "s RMSE [m]": _num(d.get("s_rmse")), "v RMSE [m/s]": _num(d.get("v_rmse")),
                     "a RMSE [m/s²]": _num(d.get("a_rmse")),
                     "onset lag [s]": _num(d.get("onset_lag_s")),
                     "deceleration error [m/s²]": _num(d.get("decel_err_ms2"))})
    if rows:
        t = pd.DataFrame(rows)
        t = t.assign(_k=[0 if r["smoother"].endswith("(recommended)") else 1 for r in rows],
                     _s=t["score"].fillna(np.inf)).sort_values(["_k", "_s"], kind="stable")
        w = rec.get("score_weights")
        out.append(("Best setting of each smoother in the sweep against truth (lower score is "
                    "better" + (f"; score = weighted sum with weights {_params_text(w)}"
                                if isinstance(w, Mapping) and w else "") + "):",
                    t.drop(columns=["_k", "_s"]).reset_index(drop=True)))
    tb = rec.get("trajectory") or {}
    if tb:
        pairs = [("trajectory.smoother", tb.get("smoother"))]
        pairs += [(f"trajectory.{k}", _params_text(v) if isinstance(v, Mapping) else v)
                  for k, v in tb.items() if k != "smoother"]
        out.append(("The recommendation as params keys (copy them into `params/<crossing>.yaml` "
                    "by hand to use them; the run above used its own settings):",
                    key_value_table(pairs, 4, ("params key", "value"))))
    return out


def wrap_columns(df: pd.DataFrame, n: int = 3) -> pd.DataFrame:
    """A long table of few columns laid out as ``n`` blocks side by side (row ``i`` of block
    ``k`` is row ``k * ceil(len / n) + i``), e.g. 40 (package, version) pairs as 14 rows of
    three pairs; missing cells are empty."""
    if df is None or len(df) == 0 or n <= 1:
        return df
    per = math.ceil(len(df) / n)
    blocks = []
    for k in range(n):
        b = df.iloc[k * per:(k + 1) * per].reset_index(drop=True)
        if not len(b):
            break
        blocks.append(b.reindex(range(per)).fillna("").rename(
            columns={c: str(c) + "\u200b" * k for c in b.columns}))  # distinct, same-looking names
    return pd.concat(blocks, axis=1)


def integer_rows(df: pd.DataFrame, rows: Any) -> pd.DataFrame:
    """``df`` (as objects) with the whole-number floats of the rows ``rows`` (a boolean mask or
    index labels) as ints: a count in a column of measurements (``number of stops n`` in
    Table 6) is shown as ``32``, not ``32.000``."""
    out = df.astype(object)
    sel = out.index[np.asarray(rows, bool)] if np.asarray(rows).dtype == bool else rows
    for i in sel:
        for c in out.columns:
            v = out.at[i, c]
            if isinstance(v, (float, np.floating)) and math.isfinite(v) and float(v).is_integer():
                out.at[i, c] = int(v)
    return out

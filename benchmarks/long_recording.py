"""Long recordings: does the whole DAG scale linearly, keep its memory flat and lose no stop
at a chunk border?

For every ``--minutes M`` this script

1. builds an M-minute crossing from the demo scene (``params/demo.yaml``: same camera, road,
   traffic and detector settings; 1280x720 at 25 fps) whose braking study has as many stops
   as fit in the clip (:func:`lib.simulate.study_capacity`, about 13 a minute like the demo's
   32 in 146 s) and anchors a stop on every chunk border ``k * chunk_s``
   (``braking_study.anchors``): a car stands still across the first, third, ... border and
   one brakes across the second, fourth, ... (a clip with one border gets both there);
2. writes its params where the DAG reads them (:func:`lib.paths.params_file`, i.e.
   ``params/long-<M>min.yaml``: the Snakefile has no other place for a crossing's params; the
   files are git-ignored), with ``video: {chunk_s: CHUNK_S}`` when the params have a ``video``
   section;
3. renders it with ``lib.simulate`` into ``$WORKBENCH_DATA/raw/<crossing>`` (``render_s``;
   an existing raw folder is reused, its render time read back from
   ``$WORKBENCH_DATA/long_recording/<crossing>.render.json``) and runs the whole DAG on it from an empty interim and
   processed folder: ``snakemake --cores N --config crossings=<crossing>`` from the
   repository root (``wall_s``);
4. reads the Snakemake ``benchmark:`` TSV files of the run (``max_rss`` per job, MB) for the
   peak RSS over the jobs and per rule, counts the clip's chunks and the tracks in its
   ``tracks.parquet``, and matches ``events.csv`` to the scene's exact stops
   (``lib.validation.scene_stops`` / ``match_stops``: stop time within 1.5 s, stop position
   within 6 m), per border stop too.

``--compare-unchunked`` runs the DAG once more on the first (shortest) video with
``video.chunk_s: null`` (one detection and tracking job for the clip, the raw folder
hard-linked) and compares the events: the same true stops found, and per stop the mean
deceleration within ``EQUAL_DECEL_MS2``.

Verdicts (issue 17 item 3, :data:`TARGETS`): wall time from the shortest to the longest run
grows by the factor of their durations times 0.8-1.2 (8-12 for 2 -> 20 minutes); the peak RSS
of the longest within 1.3 times that of the shortest; chunked events equal to unchunked ones;
no border stop lost.

Usage (from the repository root; the data go to ``$WORKBENCH_DATA``)::

    WORKBENCH_DATA=/work/long-data nice -n 10 .venv/bin/python benchmarks/long_recording.py \\
        --minutes 2 5 20 --compare-unchunked --json /work/long-recording.json

Evaluation only: the pipeline stages never read truth or scene.yaml.
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

#: Chunk length (s) of the generated crossings, and the DAG's default overlap (s).
CHUNK_S = 60.0
#: Targets: wall-time growth over the duration ratio, peak-RSS ratio, per-stop mean
#: deceleration difference of chunked vs unchunked events (m/s^2).
TARGETS = {"wall_growth_over_duration_ratio": [0.8, 1.2], "rss_ratio_max": 1.3,
           "equal_decel_ms2": 0.01}
EQUAL_DECEL_MS2 = TARGETS["equal_decel_ms2"]
#: Crossing names.
NAME = "long-{minutes:g}min"
UNCHUNKED = "long-{minutes:g}min-unchunked"
#: Columns of Snakemake's benchmark TSV (``benchmark:`` directive).
BENCHMARK_COLUMNS = ["s", "h:m:s", "max_rss", "max_vms", "max_uss", "max_pss", "io_in",
                     "io_out", "mean_load", "cpu_time"]


# --------------------------------------------------------------------------------------------
# scene and params (pure)
# --------------------------------------------------------------------------------------------

def chunk_borders(duration_s: float, chunk_s: float | None) -> list[float]:
    """Chunk border times ``k * chunk_s`` strictly inside ``(0, duration_s)``.

    Parameters
    ----------
    duration_s : float
        Clip duration, s.
    chunk_s : float or None
        Chunk length, s; None = one chunk (no border).

    Returns
    -------
    list of float
    """
    if not chunk_s:
        return []
    n = int(math.ceil(duration_s / chunk_s - 1e-9))
    return [k * float(chunk_s) for k in range(1, n) if k * chunk_s < duration_s - 1e-9]


def n_chunks(duration_s: float, chunk_s: float | None) -> int:
    """Number of chunks ``[k c, (k + 1) c)`` covering a clip of ``duration_s`` (1 unchunked)."""
    return len(chunk_borders(duration_s, chunk_s)) + 1


def border_anchors(borders: list[float]) -> list[dict]:
    """``braking_study.anchors`` for the borders: a car standing still across the first,
    third, ... border and one braking across the second, fourth, ...; a single border gets
    both (the car behind the one standing brakes across it: it fits with the demo's study,
    not with every study, which then raises :class:`lib.simulate.SpecError`)."""
    if len(borders) == 1:
        return [{"t_s": borders[0], "phase": "standstill"},
                {"t_s": borders[0], "phase": "braking"}]
    return [{"t_s": b, "phase": "standstill" if k % 2 == 0 else "braking"}
            for k, b in enumerate(borders)]


def long_params(demo: dict, name: str, minutes: float, chunk_s: float | None,
                anchor_chunk_s: float | None = None, video_section: bool = True) -> dict:
    """Params of an M-minute crossing derived from the demo's.

    Parameters
    ----------
    demo : dict
        The demo params as read from ``params/demo.yaml`` (not validated: ``scene`` stays the
        raw spec).
    name : str
        Crossing name.
    minutes : float
        Clip duration, minutes.
    chunk_s : float or None
        ``video.chunk_s`` (None = unchunked).
    anchor_chunk_s : float, optional
        Chunk length whose borders get stops (default ``chunk_s``); the unchunked comparison
        keeps the chunked run's scene.
    video_section : bool
        Write the ``video`` section (False when the params schema has none yet).

    Returns
    -------
    dict
        Params with ``scene.braking_study.n`` = every stop that fits.
    """
    from lib.simulate import study_capacity

    P = copy.deepcopy(demo)
    dur = float(minutes) * 60.0
    anchors = border_anchors(chunk_borders(dur, chunk_s if anchor_chunk_s is None
                                           else anchor_chunk_s))
    sc = P["scene"]
    sc["duration_s"] = dur
    sc["braking_study"]["anchors"] = anchors
    sc["braking_study"]["n"] = study_capacity(sc, name)
    sc["name"] = name
    P["crossing"] = name
    P["description"] = (f"long-recording benchmark: the demo scene for {minutes:g} min with "
                        f"{sc['braking_study']['n']} stops, {len(anchors)} of them on chunk "
                        f"borders (benchmarks/long_recording.py)")
    if video_section:
        P["video"] = {**(P.get("video") or {}), "chunk_s": chunk_s}
    return P


def params_text(P: dict) -> str:
    """The params file's text (a header, then YAML)."""
    return ("# generated by benchmarks/long_recording.py from params/demo.yaml; git-ignored\n"
            + yaml.safe_dump(P, sort_keys=False, default_flow_style=None, width=100))


# --------------------------------------------------------------------------------------------
# measurements (pure on files / tables)
# --------------------------------------------------------------------------------------------

def job_rule(job: str) -> str:
    """The rule a benchmark file's job name stands for: its stage (the first dot-separated
    part), with `` chunk`` for a chunk job (last part ``c000``, ``c001``, ...:
    :data:`lib.paths.CHUNK_PATTERN`), e.g. ``20-detect-vehicles.cam1.c003`` ->
    ``20-detect-vehicles chunk``."""
    import re

    from lib import paths

    parts = Path(job).name.split(".")
    chunk = len(parts) > 2 and re.match(getattr(paths, "CHUNK_PATTERN", r"^c[0-9]{3,}$"),
                                        parts[-1])
    return parts[0] + (" chunk" if chunk else "")


def read_benchmarks(folder: str | os.PathLike) -> pd.DataFrame:
    """Every Snakemake benchmark TSV under ``folder``: one row per file (its last line, the
    measured run), columns ``job`` (file name without ``.tsv``, relative to ``folder``),
    ``rule`` (:func:`job_rule`) and the TSV's columns."""
    rows = []
    for f in sorted(Path(folder).rglob("*.tsv")):
        try:
            t = pd.read_csv(f, sep="\t")
        except (pd.errors.EmptyDataError, pd.errors.ParserError):
            continue
        if not len(t) or "max_rss" not in t.columns:
            continue
        job = str(f.relative_to(folder).with_suffix(""))
        rows.append({"job": job, "rule": job_rule(job), **t.iloc[-1].to_dict()})
    return pd.DataFrame(rows, columns=["job", "rule", *BENCHMARK_COLUMNS])


def rss_figures(bench: pd.DataFrame) -> dict:
    """``peak_rss_mb`` (max over jobs), ``peak_rss_by_rule`` (MB) and ``jobs_measured``; the
    peaks are None when no TSV was found."""
    rss = pd.to_numeric(bench["max_rss"], errors="coerce")
    ok = bench[rss.notna()].assign(max_rss=rss[rss.notna()])
    if not len(ok):
        return {"peak_rss_mb": None, "peak_rss_by_rule": {}, "jobs_measured": 0}
    by_rule = ok.groupby("rule")["max_rss"].max().sort_values(ascending=False)
    return {"peak_rss_mb": float(ok["max_rss"].max()),
            "peak_rss_job": str(ok.loc[ok["max_rss"].idxmax(), "job"]),
            "peak_rss_by_rule": {k: float(v) for k, v in by_rule.items()},
            "jobs_measured": int(len(ok))}


def stop_phases(scene: dict) -> pd.DataFrame:
    """Every stop of ``scene.yaml``'s vehicles with its onset, standstill and departure times
    (``vehicle_id, t_onset_s, t_stop_s, t_go_s``; from the exact motion segments)."""
    rows = []
    for veh in scene.get("vehicles") or []:
        seg = veh.get("segments") or []
        for k, sg in enumerate(seg):
            if sg["phase"] != "stopped" or k == 0 or seg[k - 1]["phase"] != "brake":
                continue
            j = k - 1
            while j > 0 and seg[j - 1]["phase"] == "brake":
                j -= 1
            t_go = float(seg[k + 1]["t0"]) if k + 1 < len(seg) else math.inf
            rows.append({"vehicle_id": veh["id"], "t_onset_s": float(seg[j]["t0"]),
                         "t_stop_s": float(sg["t0"]), "t_go_s": t_go})
    return pd.DataFrame(rows, columns=["vehicle_id", "t_onset_s", "t_stop_s", "t_go_s"])


def border_stops(phases: pd.DataFrame, borders: list[float]) -> pd.DataFrame:
    """The stops that span a chunk border: ``border_s`` and ``phase`` (``braking`` when the
    border falls between onset and standstill, ``standstill`` between standstill and
    departure) beside the :func:`stop_phases` columns."""
    rows = []
    for b in borders:
        for r in phases.itertuples(index=False):
            ph = ("braking" if r.t_onset_s <= b < r.t_stop_s else
                  "standstill" if r.t_stop_s <= b <= r.t_go_s else None)
            if ph:
                rows.append({"border_s": b, "phase": ph, **r._asdict()})
    return pd.DataFrame(rows, columns=["border_s", "phase", *phases.columns])


def match_events(events: pd.DataFrame, scene: dict, truth: pd.DataFrame) -> pd.DataFrame:
    """:func:`lib.validation.match_stops` of the events against the scene's exact stops."""
    from lib import validation

    return validation.match_stops(events, validation.scene_stops(scene, truth))


def event_figures(matched: pd.DataFrame) -> dict:
    """Found / truth counts and the mean-deceleration errors of one run.

    ``events_truth`` counts the observable true stops (in view from 1.5 s before the onset to
    the standstill), ``events_found`` those an event matched; ``stops_truth`` every true
    stop; errors are event minus truth over the found observable stops."""
    from lib import validation

    s = validation.stop_summary(matched)
    true = matched[matched["vehicle_id"].notna()]
    f = true[true["observable"].astype(bool) & true["event_id"].notna()]
    e = f["err_decel_ms2"].to_numpy(float)
    return {"stops_truth": s["stops"], "events_truth": s["observable"],
            "events_found": s["found"], "found_unobservable": s["found_unobservable"],
            "false_events": s["false"],
            "mean_decel_err_ms2": s["mean_err_ms2"], "mean_decel_rmse_ms2": s["rmse_ms2"],
            "mean_decel_max_abs_err_ms2": float(np.abs(e).max()) if e.size else float("nan"),
            "median_dt_onset_s": s["median_dt_onset_s"], "median_dt_stop_s": s["median_dt_stop_s"],
            "missed": [str(v) for v in true[true["observable"].astype(bool)
                                            & true["event_id"].isna()]["vehicle_id"]]}


def border_results(borders_df: pd.DataFrame, matched: pd.DataFrame) -> list[dict]:
    """Per border stop: found (an event matched its true stop), the event and its error."""
    by_vid = {}
    for r in matched[matched["vehicle_id"].notna()].itertuples(index=False):
        by_vid.setdefault(r.vehicle_id, []).append(r)
    out = []
    for b in borders_df.itertuples(index=False):
        cand = [r for r in by_vid.get(b.vehicle_id, []) if abs(r.t_stop_s - b.t_stop_s) < 1e-6]
        r = cand[0] if cand else None
        found = r is not None and not pd.isna(r.event_id)
        out.append({"border_s": float(b.border_s), "phase": b.phase,
                    "vehicle_id": str(b.vehicle_id), "t_onset_s": float(b.t_onset_s),
                    "t_stop_s": float(b.t_stop_s), "t_go_s": float(b.t_go_s),
                    "observable": bool(r.observable) if r is not None else False,
                    "found": bool(found), "event_id": str(r.event_id) if found else None,
                    "err_decel_ms2": float(r.err_decel_ms2) if found else None})
    return out


def compare_events(chunked: pd.DataFrame, unchunked: pd.DataFrame,
                   tol_ms2: float = EQUAL_DECEL_MS2) -> dict:
    """Chunked vs unchunked events of the same video, both matched to the truth
    (:func:`match_events` output).

    Returns
    -------
    dict
        ``same_stops`` (the same true stops found), the stops found by one run only,
        ``false_events`` of each, ``max_abs_diff_ms2`` of the mean deceleration over the
        stops both found, the stops beyond ``tol_ms2`` and ``equal`` (same stops, same number
        of false events, every difference within ``tol_ms2``).
    """
    def found(m):
        t = m[m["vehicle_id"].notna() & m["event_id"].notna()]
        return {(str(r.vehicle_id), round(float(r.t_stop_s), 6)): float(r.mean_decel_ms2)
                for r in t.itertuples(index=False)}

    a, b = found(chunked), found(unchunked)
    both = sorted(set(a) & set(b))
    d = {k: a[k] - b[k] for k in both}
    beyond = [{"vehicle_id": k[0], "t_stop_s": k[1], "diff_ms2": v} for k, v in d.items()
              if not abs(v) <= tol_ms2]
    fa, fb = int(chunked["vehicle_id"].isna().sum()), int(unchunked["vehicle_id"].isna().sum())
    return {"found_chunked": len(a), "found_unchunked": len(b), "found_both": len(both),
            "only_chunked": [k[0] for k in sorted(set(a) - set(b))],
            "only_unchunked": [k[0] for k in sorted(set(b) - set(a))],
            "same_stops": set(a) == set(b),
            "false_events_chunked": fa, "false_events_unchunked": fb,
            "max_abs_diff_ms2": float(max(map(abs, d.values()))) if d else float("nan"),
            "mean_abs_diff_ms2": float(np.mean(np.abs(list(d.values())))) if d else float("nan"),
            "beyond_tolerance": beyond, "tolerance_ms2": tol_ms2,
            "equal": bool(set(a) == set(b) and fa == fb and not beyond)}


def verdicts(runs: list[dict], comparison: dict | None) -> dict:
    """The issue's targets on the measured runs (``pass`` None when not measurable).

    Parameters
    ----------
    runs : list of dict
        Chunked runs with ``minutes``, ``wall_s``, ``peak_rss_mb`` and ``border_stops``.
    comparison : dict or None
        :func:`compare_events` output.
    """
    out: dict = {}
    ok_runs = sorted((r for r in runs if r.get("wall_s") is not None), key=lambda r: r["minutes"])
    if len(ok_runs) >= 2 and ok_runs[-1]["minutes"] > ok_runs[0]["minutes"]:
        lo, hi = ok_runs[0], ok_runs[-1]
        q = hi["minutes"] / lo["minutes"]
        band = [TARGETS["wall_growth_over_duration_ratio"][0] * q,
                TARGETS["wall_growth_over_duration_ratio"][1] * q]
        g = hi["wall_s"] / lo["wall_s"]
        out["wall_growth"] = {"from_min": lo["minutes"], "to_min": hi["minutes"], "value": g,
                              "target": band, "pass": bool(band[0] <= g <= band[1])}
        if lo.get("peak_rss_mb") and hi.get("peak_rss_mb"):
            rr = hi["peak_rss_mb"] / lo["peak_rss_mb"]
            out["rss_growth"] = {"value": rr, "target_max": TARGETS["rss_ratio_max"],
                                 "pass": bool(rr <= TARGETS["rss_ratio_max"])}
        else:
            out["rss_growth"] = {"value": None, "pass": None,
                                 "why": "no Snakemake benchmark TSV (max_rss) was found"}
    else:
        out["wall_growth"] = {"pass": None, "why": "needs two runs of different length"}
        out["rss_growth"] = {"pass": None, "why": "needs two runs of different length"}
    if comparison is not None:
        out["chunked_equals_unchunked"] = {"pass": comparison["equal"],
                                           "max_abs_diff_ms2": comparison["max_abs_diff_ms2"],
                                           "same_stops": comparison["same_stops"]}
    bs = [b for r in runs for b in r.get("border_stops", [])]
    lost = [{"minutes": r["minutes"], **b} for r in runs for b in r.get("border_stops", [])
            if b["observable"] and not b["found"]]
    out["border_stops"] = {"n": len(bs), "observable": sum(b["observable"] for b in bs),
                           "found": sum(b["found"] for b in bs), "lost": lost,
                           "pass": (not lost) if bs else None}
    return out


# --------------------------------------------------------------------------------------------
# running
# --------------------------------------------------------------------------------------------

def _has_video_section() -> bool:
    from lib import params as lp

    return "video" in lp.available_sections()


def write_params(P: dict) -> Path:
    """Validate ``P`` and write it to :func:`lib.paths.params_file` (unchanged files are not
    touched)."""
    from lib import params as lp, paths, provenance

    lp.validate(copy.deepcopy(P), source=f"<{P['crossing']}>")
    f = paths.params_file(P["crossing"])
    txt = params_text(P)
    if not f.is_file() or f.read_text(encoding="utf-8") != txt:
        provenance.write_text(f, txt)
    return f


def render_record(name: str) -> Path:
    """``$WORKBENCH_DATA/long_recording/<crossing>.render.json``: how long the crossing's raw
    folder took to render (kept beside the data, as the raw folder is immutable)."""
    from lib import paths

    return paths.data_dir() / "long_recording" / f"{name}.render.json"


def render(params_file: Path, name: str) -> tuple[float | None, bool]:
    """Render the crossing's raw folder unless it exists.

    Returns
    -------
    (float or None, bool)
        Seconds the render took (read from :func:`render_record` when the folder was
        reused; None when unknown) and whether the folder was reused.
    """
    from lib import paths, provenance
    from lib.simulate import simulate

    rec = render_record(name)
    if paths.raw_dir(name).exists():
        if rec.is_file():
            return float(json.loads(rec.read_text(encoding="utf-8"))["render_s"]), True
        return None, True
    t0 = time.perf_counter()
    simulate(params_file, out=paths.raw_dir(name), write_params=False)
    dt = time.perf_counter() - t0
    provenance.write_json(rec, {"crossing": name, "render_s": dt,
                                "params_sha256": provenance.sha256(params_file)})
    return dt, False


def log_dir(name: str) -> Path:
    """The crossing's log folder (where the stage logs and the benchmark TSVs go)."""
    from lib import paths

    return paths.log_file(name, "x").parent


def benchmark_dir(name: str) -> Path:
    """Where the Snakefile's ``benchmark:`` files of the crossing are
    (:func:`lib.paths.benchmark_file`'s folder)."""
    from lib import paths

    return paths.benchmark_file(name, "x").parent


def clean(name: str) -> None:
    """Remove the crossing's interim, processed and log folders (the raw folder stays)."""
    from lib import paths

    for d in (paths.interim_dir(name), paths.processed_dir(name), log_dir(name)):
        shutil.rmtree(d, ignore_errors=True)


def run_dag(name: str, cores: int) -> tuple[float, int, Path]:
    """``snakemake --cores N --config crossings=<name>`` from the repository root; returns
    (seconds, return code, log file)."""
    log = log_dir(name) / "snakemake.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    cmd = [sys.executable, "-m", "snakemake", "--cores", str(cores), "--config",
           f"crossings={name}"]
    t0 = time.perf_counter()
    with open(log, "w", encoding="utf-8") as f:
        rc = subprocess.run(cmd, cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT).returncode
    return time.perf_counter() - t0, rc, log


def measure(name: str, minutes: float, chunk_s: float | None, cores: int,
            render_s: float | None, border_chunk_s: float = CHUNK_S) -> dict:
    """Run the DAG on the crossing and collect every figure of one run (border stops at the
    borders of ``border_chunk_s``, also for the unchunked comparison)."""
    from lib import paths

    clean(name)
    print(f"[{name}] snakemake --cores {cores} --config crossings={name} ...", flush=True)
    wall, rc, log = run_dag(name, cores)
    res: dict = {"crossing": name, "minutes": minutes, "duration_s": minutes * 60.0,
                 "chunk_s": chunk_s, "render_s": render_s, "wall_s": wall, "returncode": rc,
                 "snakemake_log": str(log)}
    scene = yaml.safe_load(paths.scene_file(name).read_text(encoding="utf-8"))
    clip = "cam1"
    n_frames = int(scene["frames"]["kept"])
    res.update({"frames": n_frames, "resolution": scene["spec"]["resolution"],
                "fps": scene["spec"]["fps"],
                "study_stops": int(scene["spec"]["braking_study"]["n"]),
                "render_fps": n_frames / render_s if render_s else None,
                "dag_fps": n_frames / wall})
    res["chunks_planned"] = n_chunks(minutes * 60.0, chunk_s)
    res.update(rss_figures(read_benchmarks(benchmark_dir(name))))
    if rc != 0:
        print(f"[{name}] snakemake failed (rc {rc}); see {log}", flush=True)
        return res
    clog = json.loads(paths.chunk_log_file(name, clip).read_text(encoding="utf-8"))
    res["chunks"] = len(clog["chunks"]) if clog["chunked"] else 1
    res["undecodable_frames"] = clog["undecodable_frames"]
    if paths.stitch_file(name, clip).is_file():
        st = json.loads(paths.stitch_file(name, clip).read_text(encoding="utf-8"))
        res["stitch"] = {k: st.get(k) for k in ("chunk_tracks", "tracks", "borders")}
    tracks = pd.read_parquet(paths.tracks_file(name, clip), columns=["track_id"])
    res["tracks"] = int(tracks["track_id"].nunique())
    ev = pd.read_csv(paths.processed_file(name, "events.csv"))
    truth = pd.read_csv(paths.truth_file(name, clip))
    m = match_events(ev, scene, truth)
    res.update(event_figures(m))
    borders = chunk_borders(minutes * 60.0, border_chunk_s)
    res["border_stops"] = border_results(border_stops(stop_phases(scene), borders), m)
    res["_matched"] = m
    return res


def _fmt(x, spec=".1f", none="-"):
    return none if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


def report(runs: list[dict], comparison: dict | None, verdict: dict) -> str:
    """The printed table, border stops, comparison and verdicts."""
    lines = [f"{'crossing':24s} {'min':>4s} {'frames':>6s} {'chunks':>6s} {'render_s':>8s} "
             f"{'wall_s':>7s} {'rss_MB':>7s} {'tracks':>6s} {'found':>5s} {'truth':>5s} "
             f"{'false':>5s} {'bias':>7s} {'RMSE':>6s}"]
    for r in runs:
        lines.append(f"{r['crossing']:24s} {r['minutes']:4g} {r.get('frames', 0):6d} "
                     f"{r.get('chunks', r['chunks_planned']):6d} "
                     f"{_fmt(r['render_s'], '8.0f'):>8s} "
                     f"{_fmt(r['wall_s'], '7.0f'):>7s} {_fmt(r.get('peak_rss_mb'), '7.0f'):>7s} "
                     f"{r.get('tracks', '-')!s:>6s} {r.get('events_found', '-')!s:>5s} "
                     f"{r.get('events_truth', '-')!s:>5s} {r.get('false_events', '-')!s:>5s} "
                     f"{_fmt(r.get('mean_decel_err_ms2'), '+7.3f'):>7s} "
                     f"{_fmt(r.get('mean_decel_rmse_ms2'), '6.3f'):>6s}")
        if r.get("peak_rss_by_rule"):
            lines.append("    peak RSS by rule (MB): " + ", ".join(
                f"{k} {v:.0f}" for k, v in r["peak_rss_by_rule"].items()))
        for b in r.get("border_stops", []):
            lines.append(f"    border {b['border_s']:6.0f} s {b['phase']:10s} {b['vehicle_id']:5s} "
                         f"onset {b['t_onset_s']:7.2f} stop {b['t_stop_s']:7.2f} go "
                         f"{b['t_go_s']:7.2f}: "
                         + ("found " + b["event_id"] + f" (err {b['err_decel_ms2']:+.3f})"
                            if b["found"] else ("LOST" if b["observable"] else
                                                "not observable")))
        if r.get("missed"):
            lines.append("    missed observable stops: " + ", ".join(r["missed"]))
    if comparison is not None:
        c = comparison
        lines.append(f"chunked vs unchunked ({c['crossings'][0]} / {c['crossings'][1]}): found "
                     f"{c['found_chunked']} / {c['found_unchunked']}, both {c['found_both']}, "
                     f"false {c['false_events_chunked']} / {c['false_events_unchunked']}, max "
                     f"|diff| {_fmt(c['max_abs_diff_ms2'], '.4f')} m/s^2; only chunked "
                     f"{c['only_chunked']}, only unchunked {c['only_unchunked']}")
    for k, v in verdict.items():
        p = v.get("pass")
        word = "PASS" if p else ("n/a " if p is None else "FAIL")
        detail = {kk: vv for kk, vv in v.items() if kk not in ("pass", "lost")}
        lines.append(f"{word}  {k}: {detail}" + (f" lost {v['lost']}" if v.get("lost") else ""))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, action="append", nargs="+", required=True,
                    help="clip durations, minutes (repeatable, e.g. --minutes 2 5 20)")
    ap.add_argument("--compare-unchunked", action="store_true",
                    help="also run the shortest video unchunked and compare the events")
    ap.add_argument("--chunk-s", type=float, default=CHUNK_S,
                    help=f"video.chunk_s of the chunked runs (default {CHUNK_S:g})")
    ap.add_argument("--cores", type=int, default=2, help="snakemake --cores (default 2)")
    ap.add_argument("--render-only", action="store_true", help="write params and render only")
    ap.add_argument("--json", default="", help="write every figure to this JSON file")
    a = ap.parse_args(argv)
    from lib import paths, provenance

    minutes = sorted({m for ms in a.minutes for m in ms})
    if "WORKBENCH_DATA" not in os.environ:
        print("note: WORKBENCH_DATA is not set; data go to " + str(paths.data_dir()),
              file=sys.stderr)
    video = _has_video_section()
    if not video:
        print("note: the params have no `video` section yet (chunking not merged): every run "
              "is unchunked", file=sys.stderr)
    chunk = a.chunk_s if video else None
    demo = yaml.safe_load((ROOT / "params" / "demo.yaml").read_text(encoding="utf-8"))
    plan = []
    for m in minutes:
        P = long_params(demo, NAME.format(minutes=m), m, chunk, anchor_chunk_s=a.chunk_s,
                        video_section=video)
        plan.append((m, P, chunk))
    if a.compare_unchunked:
        # right after the shortest chunked run: the comparison does not wait for the long runs
        m = minutes[0]
        P = long_params(demo, UNCHUNKED.format(minutes=m), m, None, anchor_chunk_s=a.chunk_s,
                        video_section=video)
        plan.insert(1, (m, P, None))
    results, t_all = [], time.perf_counter()
    for m, P, ck in plan:
        name = P["crossing"]
        pf = write_params(P)
        twin = NAME.format(minutes=m)
        if name != twin and not paths.raw_dir(name).exists() and paths.raw_dir(twin).exists():
            # the unchunked comparison: the very same video, hard-linked
            shutil.copytree(paths.raw_dir(twin), paths.raw_dir(name), copy_function=os.link)
            print(f"[{name}] raw folder hard-linked from {twin}", flush=True)
        print(f"[{name}] {m:g} min, {P['scene']['braking_study']['n']} stops, "
              f"{len(P['scene']['braking_study']['anchors'])} anchored on borders; "
              f"params {pf}", flush=True)
        rs, reused = render(pf, name)
        if rs is not None:
            print(f"[{name}] {'raw folder reused, rendered' if reused else 'rendered'} in "
                  f"{rs:.0f} s ({m * 60 * P['scene']['fps'] / rs:.1f} frames/s)", flush=True)
        if a.render_only:
            continue
        res = measure(name, m, ck, a.cores, rs, a.chunk_s)
        res["render_reused"] = reused
        results.append(res)
        print(report([res], None, {}).split("\n", 1)[1], flush=True)
        comparison, verdict = summarise(results, minutes[0], a.compare_unchunked)
        if a.json:   # after every run: a long run's predecessors can be read while it runs
            provenance.write_json(a.json, {
                "targets": TARGETS, "chunk_s": a.chunk_s, "chunking_available": video,
                "minutes_planned": minutes, "complete": len(results) == len(plan),
                "runs": [{k: v for k, v in r.items() if not k.startswith("_")} for r in results],
                "compare_unchunked": comparison, "verdicts": verdict,
                "code": provenance.git_commit()})
    if a.render_only:
        return 0
    print("\n" + report(results, comparison, verdict))
    print(f"total {time.perf_counter() - t_all:.0f} s")
    return 0 if all(r["returncode"] == 0 for r in results) else 1


def summarise(results: list[dict], shortest: float, compare: bool) -> tuple[dict | None, dict]:
    """The chunked-vs-unchunked comparison (None until both runs are done; it also marks
    each border stop of the chunked run ``found_unchunked``) and the verdicts so far."""
    runs = [r for r in results if not r["crossing"].endswith("-unchunked")]
    comparison = None
    ch = next((r for r in results if r["crossing"] == NAME.format(minutes=shortest)), None)
    un = next((r for r in results if r["crossing"].endswith("-unchunked")), None)
    if compare and ch and un and "_matched" in ch and "_matched" in un:
        comparison = {"crossings": [ch["crossing"], un["crossing"]],
                      **compare_events(ch["_matched"], un["_matched"])}
        cols = ["border_s", "phase", "vehicle_id", "t_onset_s", "t_stop_s", "t_go_s"]
        un_b = border_results(pd.DataFrame(ch["border_stops"], columns=cols + ["found"])[cols],
                              un["_matched"])
        for b, u in zip(ch["border_stops"], un_b):
            b["found_unchunked"] = u["found"]
    return comparison, verdicts(runs, comparison)


if __name__ == "__main__":
    sys.exit(main())

"""The stages of a crossing: what each stage notebook reads and writes.

One :class:`Stage` per notebook says which params sections it is given, whether it runs per clip,
and its named input and output files, every path from :mod:`lib.paths` (so ``WORKBENCH_DATA``
moves them all). The Snakefile builds each rule's ``input:`` / ``output:`` from here and hands
the rule's ``{input}`` / ``{output}`` to :mod:`lib.pipeline`, which injects them, with the
crossing name and the stage's own validated sections, as the notebook's papermill parameters::

    >>> from lib import params, paths, stages
    >>> P = params.load("params/demo.yaml")
    >>> f = stages.inputs("40-trajectories", "demo", "cam1", P)["tracks"]
    >>> f.relative_to(paths.data_dir()).as_posix()
    'interim/demo/cam1.tracks.parquet'

The stages, in DAG order: ``05-simulate-scene`` (synthetic crossings), ``10-calibrate-camera``,
per clip ``15-frame-timing`` (the clip's frame-timing evidence and per-frame timestamp sigma,
:mod:`lib.timing`), ``20-detect-vehicles``, ``30-track-vehicles``, ``40-trajectories``, then
per crossing ``45-smoothing-sweep`` and ``60-validate-simulation`` (with truth),
``50-align-gnss`` (with GNSS logs), ``70-braking-events`` (every clip's kinematics, the
calibration and every clip's frame-timing table ``timing``: lists in the order of the clips),
``80-braking-statistics`` and ``90-report``.

Inputs depend on the crossing (its clips, whether it is synthetic, has truth or GNSS logs), so
they take the validated params ``P``; outputs depend only on the crossing and clip, so that the
Snakefile can call them with the wildcards ``{c}`` and ``{clip}`` as names.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

from . import paths

Files = dict[str, Any]  # name -> Path or list of Paths


@dataclass(frozen=True)
class Stage:
    """One stage notebook of the DAG.

    Attributes
    ----------
    name : str
        Notebook stem, e.g. ``40-trajectories`` (``notebooks/<name>.ipynb``).
    sections : tuple of str
        Params sections the notebook is given (validated, schema defaults filled).
    per_clip : bool
        One run per clip (the notebook gets ``clip``) or one per crossing (it gets ``clips``).
    inputs, outputs : callable
        ``inputs(c, clip, P) -> {name: Path | [Path]}`` and ``outputs(c, clip) -> {name: Path}``,
        the files the stage reads and writes (the executed notebook and its HTML are outputs
        of every stage and are added by :func:`outputs`).
    keys : tuple of str
        Top-level params keys the notebook is given besides its sections (e.g. ``description``).
    whole : bool
        The notebook is given the whole validated params as ``params`` (the report, which
        shows every setting), instead of sections.
    """

    name: str
    sections: tuple[str, ...]
    per_clip: bool
    inputs: Callable[[str, str | None, Mapping], Files]
    outputs: Callable[[str, str | None], Files]
    keys: tuple[str, ...] = ()
    whole: bool = False

    def reads(self, P: Mapping) -> dict[str, Any]:
        """The part of the validated params ``P`` this stage is given (its rerun trigger)."""
        if self.whole:
            return dict(P)
        return {k: P.get(k) for k in self.sections + self.keys}


def synthetic(P: Mapping) -> bool:
    """A crossing rendered by the simulator (its params carry a ``scene``)."""
    return bool(P.get("scene"))


def raw_files(c: str, P: Mapping) -> dict[str, Path]:
    """The raw files of crossing ``c`` that the stages read, each a declared input (an edited
    ``points.csv`` reruns calibration and what follows).

    Keys: ``points`` (the control points), ``segments`` (the lines and lengths of
    ``calibration.source: lines``; with that source, and for a synthetic crossing whose
    simulator writes it: while its folder is absent, or when the file is there -- a folder
    rendered before the simulator wrote segments has none), ``scene`` (synthetic crossings),
    and per clip
    ``video:<clip>``, ``timestamps:<clip>`` (always for a synthetic crossing, else when the file
    exists) and ``truth:<clip>`` (likewise). For a synthetic crossing they are what the
    simulator writes: the same set whether the folder exists yet or not.
    """
    syn = synthetic(P)
    out = {"points": paths.raw_dir(c) / P["calibration"]["points_file"]}
    seg = paths.raw_dir(c) / P["calibration"]["segments_file"]
    if P["calibration"]["source"] == "lines" or (syn and (seg.is_file()
                                                          or not paths.raw_dir(c).exists())):
        out["segments"] = seg       # a synthetic folder rendered before segments.csv lacks it
    if syn:
        out["scene"] = paths.scene_file(c)
    for clip in P["clips"]:
        out[f"video:{clip}"] = paths.video_file(c, clip)
        ts = paths.timestamps_file(c, clip)
        if syn or ts.is_file():
            out[f"timestamps:{clip}"] = ts
        tr = paths.truth_file(c, clip)
        if syn or tr.is_file():
            out[f"truth:{clip}"] = tr
    return out


def _calibration_input(P: Mapping) -> str:
    """Stage 10's input of its ``calibration.source``: ``points`` or ``segments`` (lines)."""
    return "segments" if P["calibration"]["source"] == "lines" else "points"


def preview_clip(P: Mapping) -> str:
    """The clip whose frame the calibration stage draws on (and whose size is the image size
    when ``calibration.image_size`` is not given): ``calibration.frame_for_preview.clip``, else
    the first clip."""
    return P["calibration"]["frame_for_preview"]["clip"] or P["clips"][0]


def has_truth(c: str, P: Mapping) -> bool:
    """Synthetic crossings (and any crossing whose raw folder has ``truth/``) get the smoothing
    sweep and the simulation validation."""
    return synthetic(P) or (paths.raw_dir(c) / "truth").is_dir()


def has_gnss(c: str, P: Mapping) -> bool:
    """A crossing with GNSS logs: simulated GNSS vehicles, or files in ``raw/<c>/gnss``
    (dotfiles such as Snakemake's ``.snakemake_timestamp`` are not logs)."""
    scene = P.get("scene") or {}
    if any(v.get("gnss") for v in scene.get("vehicles", []) or []):
        return True
    g = paths.gnss_dir(c)
    return g.is_dir() and any(f.is_file() and not f.name.startswith(".") for f in g.iterdir())


def _clip_video(c: str, clip: str, P: Mapping | None) -> Files:
    """The clip's video and, where declared, its frame times (the rule of :func:`raw_files`:
    always for a synthetic crossing, else where the file is; ``P`` None: where the file is)."""
    ts = paths.timestamps_file(c, clip)
    with_ts = (P is not None and synthetic(P)) or ts.is_file()
    return {"video": [paths.video_file(c, clip)] + ([ts] if with_ts else [])}


def _detect_inputs(c: str, clip: str, P: Mapping) -> Files:
    """Stage 20's inputs: the clip's video and, for a chunked clip (``video.chunk_s``,
    :mod:`lib.chunks`), every chunk's detections and decode log (the chunk jobs' outputs,
    which the stage gathers)."""
    from . import chunks

    out = _clip_video(c, clip, P)
    plan = chunks.clip_chunks(c, clip, P) if P is not None else []
    if plan:
        out["chunks"] = chunks.chunk_files(c, clip, plan, "detections")
        out["decode"] = chunks.chunk_files(c, clip, plan, "decode")
    return out


def _track_inputs(c: str, clip: str, P: Mapping) -> Files:
    """Stage 30's inputs: the clip's detections and video and, for a chunked clip, every
    chunk's tracks (which the stage stitches)."""
    from . import chunks

    out = {"detections": paths.detections_file(c, clip), **_clip_video(c, clip, P)}
    plan = chunks.clip_chunks(c, clip, P) if P is not None else []
    if plan:
        out["chunk_tracks"] = chunks.chunk_files(c, clip, plan, "tracks")
    return out


def chunk_inputs(step: str, c: str, clip: str, chunk: str, P: Mapping) -> Files:
    """Inputs of one chunk job (``step`` ``detect`` or ``track``; Snakefile rules
    ``detect_chunk`` / ``track_chunk``): the clip's video (and frame times) and, to track, the
    chunk's detections."""
    out = _clip_video(c, clip, P)
    if step == "track":
        out["detections"] = paths.chunk_file(c, clip, chunk, "detections.parquet")
    return out


def chunk_outputs(step: str, c: str, clip: str, chunk: str) -> Files:
    """Outputs of one chunk job: its detections and decode log, or its tracks."""
    if step == "detect":
        return {"detections": paths.chunk_file(c, clip, chunk, "detections.parquet"),
                "decode": paths.chunk_file(c, clip, chunk, "decode.json")}
    return {"tracks": paths.chunk_file(c, clip, chunk, "tracks.parquet")}


def _raw_inputs(c: str, clip: str | None, P: Mapping) -> Files:
    """Every raw file of a synthetic crossing, by kind: ``scene``, ``points``, and per clip
    ``video``, ``timestamps``, ``truth`` (lists in the order of the clips)."""
    r = raw_files(c, P)
    out: Files = {"scene": r["scene"], "points": r["points"]}
    for kind in ("video", "timestamps", "truth"):
        out[kind] = [r[f"{kind}:{k}"] for k in P["clips"] if f"{kind}:{k}" in r]
    return out


def _per_clip(kind: str, c: str, P: Mapping) -> list[Path]:
    """One file of ``kind`` per clip, in the order of ``P["clips"]``."""
    fn = {"tracks": paths.tracks_file, "kinematics": paths.kinematics_file,
          "truth": paths.truth_file, "timing": paths.timing_file,
          "timing_summary": paths.timing_summary_file}[kind]
    return [fn(c, clip) for clip in P["clips"]]


def _truth_inputs(c: str, clip: str | None, P: Mapping) -> Files:
    return {"kinematics": _per_clip("kinematics", c, P), "calibration": paths.calibration_file(c),
            "tracks": _per_clip("tracks", c, P), "truth": _per_clip("truth", c, P)}


def _report_inputs(c: str, clip: str | None, P: Mapping) -> Files:
    """The report's files: every artefact it shows, and per clip (lists in the order of the
    clips) the tracks, kinematics and video of which the per-event table draws each event's
    thumbnail (``video``; ``timestamps`` where :func:`raw_files` declares them)."""
    raw = raw_files(c, P)
    out: Files = {
        "calibration": paths.calibration_file(c),
        "tracks": _per_clip("tracks", c, P),
        "kinematics": _per_clip("kinematics", c, P),
        "video": [raw[f"video:{k}"] for k in P["clips"]],
        "events": paths.processed_file(c, "events.csv"),
        "summary": paths.processed_file(c, "summary.json"),
        "stages": [paths.stage_notebook(c, "10-calibrate-camera")],
        "timing_summary": _per_clip("timing_summary", c, P),
        # the evidence register of every file above (lib.evidence; made before the report,
        # which states its SHA-256)
        "evidence": paths.processed_file(c, "evidence.json"),
    }
    ts = [raw[f"timestamps:{k}"] for k in P["clips"] if f"timestamps:{k}" in raw]
    if ts:
        out["timestamps"] = ts
    if synthetic(P):
        out["simulate"] = paths.stage_notebook(c, "05-simulate-scene")
    if has_truth(c, P):
        out["truth"] = _per_clip("truth", c, P)
        out["validation"] = paths.processed_file(c, "validation.json")
        out["recommended"] = paths.processed_file(c, "smoothing.recommended.yaml")
    if has_gnss(c, P):
        out["alignment"] = paths.processed_file(c, "gnss_alignment.json")
    return out


STAGES: dict[str, Stage] = {s.name: s for s in [
    Stage("05-simulate-scene", ("scene",), False, _raw_inputs, lambda c, clip: {}),
    Stage("10-calibrate-camera", ("calibration",), False,
          lambda c, clip, P: {_calibration_input(P): raw_files(c, P)[_calibration_input(P)],
                              "video": paths.video_file(c, preview_clip(P))},
          lambda c, clip: {"calibration": paths.calibration_file(c)}),
    Stage("15-frame-timing", ("timing",), True,
          lambda c, clip, P: _clip_video(c, clip, P),
          lambda c, clip: {"timing_summary": paths.timing_summary_file(c, clip),
                           "timing": paths.timing_file(c, clip)}),
    Stage("20-detect-vehicles", ("detection", "video"), True, _detect_inputs,
          lambda c, clip: {"detections": paths.detections_file(c, clip),
                           "chunks": paths.chunk_log_file(c, clip)}),
    Stage("30-track-vehicles", ("tracking", "video"), True, _track_inputs,
          lambda c, clip: {"tracks": paths.tracks_file(c, clip),
                           "stitch": paths.stitch_file(c, clip)}),
    Stage("40-trajectories", ("trajectory",), True,
          lambda c, clip, P: {"calibration": paths.calibration_file(c),
                              "tracks": paths.tracks_file(c, clip)},
          lambda c, clip: {"kinematics": paths.kinematics_file(c, clip)}),
    Stage("45-smoothing-sweep", ("sweep", "trajectory", "validation"), False, _truth_inputs,
          lambda c, clip: {"sweep": paths.processed_file(c, "smoothing_sweep.csv"),
                           "recommended": paths.processed_file(c, "smoothing.recommended.yaml")}),
    Stage("50-align-gnss", ("gnss",), False,
          lambda c, clip, P: {"calibration": paths.calibration_file(c),
                              "kinematics": _per_clip("kinematics", c, P),
                              "gnss": paths.gnss_dir(c)},
          lambda c, clip: {"alignment": paths.processed_file(c, "gnss_alignment.json")}),
    Stage("60-validate-simulation", ("validation", "trajectory", "scene"), False, _truth_inputs,
          lambda c, clip: {"validation": paths.processed_file(c, "validation.json")}),
    Stage("70-braking-events", ("events", "trajectory"), False,
          lambda c, clip, P: {"kinematics": _per_clip("kinematics", c, P),
                              "calibration": paths.calibration_file(c),
                              "timing": _per_clip("timing", c, P)},
          lambda c, clip: {"events": paths.processed_file(c, "events.csv"),
                           "xlsx": paths.processed_file(c, "events.xlsx"),
                           "rejected": paths.processed_file(c, "events.rejected.csv"),
                           "provenance": paths.processed_file(c, "events.provenance.json")}),
    Stage("80-braking-statistics", ("stats",), False,
          lambda c, clip, P: {"events": paths.processed_file(c, "events.csv")},
          lambda c, clip: {"summary": paths.processed_file(c, "summary.json")}),
    Stage("90-report", (), False, _report_inputs,
          lambda c, clip: {"report": paths.processed_file(c, "report.html")}, whole=True),
]}


def stage(name: str) -> Stage:
    """The :class:`Stage` of a notebook stem; ``KeyError`` naming the known stages."""
    try:
        return STAGES[name]
    except KeyError:
        raise KeyError(f"{name!r}: not a DAG stage (one of {', '.join(STAGES)})") from None


def inputs(name: str, c: str, clip: str | None, P: Mapping) -> Files:
    """Named input files of stage ``name`` for crossing ``c`` (and ``clip``), plus the stage's
    notebook source (``notebook``), so that editing the notebook reruns the stage."""
    return {**stage(name).inputs(c, clip, P), "notebook": paths.ROOT / "notebooks" / f"{name}.ipynb"}


def outputs(name: str, c: str, clip: str | None = None) -> Files:
    """Named output files of stage ``name``: its data files, then ``notebook`` (the executed
    copy, ``.ipynb``) and, except for the report (whose HTML *is* ``report``), ``html``."""
    st = stage(name)
    nb = paths.stage_notebook(c, name, clip if st.per_clip else None)
    out = {**st.outputs(c, clip), "notebook": nb}
    if name != "90-report":
        out["html"] = nb.with_suffix(".html")
    return out


def files(name: str, c: str, clip: str | None = None, P: Mapping | None = None
          ) -> tuple[Files, Files]:
    """``(inputs, outputs)`` of one stage run, without the notebook entries: what a library
    caller (a benchmark, a test) hands to a stage's ``run_stage``. ``P`` (validated params) is
    needed by the per-crossing stages; the per-clip ones work without it (a clip's frame-time
    file is then an input where it exists)."""
    ins = stage(name).inputs(c, clip, P)
    outs = stage(name).outputs(c, clip)
    return ins, outs


def parameters(name: str, c: str, clip: str | None, P: Mapping,
               io: Mapping[str, Mapping] | None = None) -> dict[str, Any]:
    """The papermill parameters of one stage run: ``crossing``, ``clip`` (per-clip stages) or
    ``clips``, each of the stage's sections from the validated params ``P`` and its extra
    top-level keys (or ``params``, the whole of ``P``, for a ``whole`` stage), and ``inputs`` /
    ``outputs`` as strings (``io`` — the Snakemake rule's ``{"input": ..., "output": ...}`` —
    when given, else :func:`inputs` / :func:`outputs`),
    without the ``notebook`` / ``html`` entries (the notebook's own files).
    """
    st = stage(name)
    out: dict[str, Any] = {"crossing": c}
    if st.per_clip:
        out["clip"] = clip
    else:
        out["clips"] = list(P["clips"])
    if st.whole:
        out["params"] = st.reads(P)
    else:
        out.update(st.reads(P))
    if io is None:
        io = {"input": inputs(name, c, clip, P), "output": outputs(name, c, clip)}
    own = {"notebook", "html"}  # the notebook's own source and rendering: not its business
    out["inputs"] = _strings({k: v for k, v in (io.get("input") or {}).items() if k not in own})
    out["outputs"] = _strings({k: v for k, v in (io.get("output") or {}).items() if k not in own})
    return out


def _strings(files: Mapping[str, Any]) -> dict[str, Any]:
    return {k: ([str(p) for p in v] if isinstance(v, (list, tuple)) else str(v))
            for k, v in files.items()}

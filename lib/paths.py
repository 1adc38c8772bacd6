"""Project root and the location of every artefact of a crossing.

All other modules and notebooks build artefact paths through these functions, never by
string concatenation, so that the file contracts of ``docs/architecture.md`` live in one place.

Layout (``<c>`` = crossing or scene name, ``<clip>`` = video clip stem)::

    data/raw/<c>/{videos,calibration,gnss,truth}/     immutable inputs
    data/interim/<c>/calibration.json
    data/interim/<c>/<clip>.timing.json, <clip>.timing.csv
    data/interim/<c>/<clip>.detections.parquet
    data/interim/<c>/<clip>.tracks.parquet
    data/processed/<c>/<clip>.kinematics.parquet
    data/processed/<c>/{smoothing_sweep.csv, smoothing.recommended.yaml, gnss_alignment.json,
                        validation.json, events.csv, events.xlsx, summary.json, report.html}
    data/processed/<c>/notebooks/<NN-stage>[.<clip>].{ipynb,html}
"""
from __future__ import annotations

import os
import re
from pathlib import Path

#: Root of the repository (the folder holding ``lib/``, ``params/``, ``data/``).
ROOT: Path = Path(os.environ.get("WORKBENCH_ROOT", Path(__file__).resolve().parents[1]))


#: Crossing and clip names: letters, digits, ``_ . -``, starting with a letter or digit. A name
#: becomes a folder and a file name and is passed to Snakemake rules, so nothing else (no ``/``,
#: ``..``, spaces or shell characters) is accepted.
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]*$"
#: Clip names: the same without ``.`` (a clip stem sits between dots in ``<stage>.<clip>.ipynb``).
CLIP_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_-]*$"
#: Chunk names of a chunked clip (:mod:`lib.chunks`): ``c`` and at least three digits.
CHUNK_PATTERN = r"^c[0-9][0-9][0-9]+$"


#: Snakemake wildcards accepted in place of a name, so that the Snakefile builds its path patterns
#: with these same functions (``paths.tracks_file("{c}", "{clip}")``).
WILDCARDS = ("{c}", "{clip}", "{chunk}")


class InvalidName(ValueError):
    """A crossing or clip name that does not match :data:`NAME_PATTERN`."""


def check_name(name: str, what: str = "crossing") -> str:
    """``name`` when it is a valid crossing / clip name (:data:`NAME_PATTERN`, no ``..``).

    Raises
    ------
    InvalidName
        Naming the value and the allowed characters.
    """
    if name in WILDCARDS:
        return name
    pattern = CLIP_PATTERN if what == "clip" else NAME_PATTERN
    if not isinstance(name, str) or not re.match(pattern, name) or ".." in name:
        allowed = "'_' and '-'" if what == "clip" else "'_', '.' and '-'"
        raise InvalidName(f"{what} name {name!r} is not allowed: use letters, digits, {allowed} "
                          "only, starting with a letter or digit (it becomes a folder name)")
    return name


def data_dir() -> Path:
    """Folder holding ``raw/``, ``interim/`` and ``processed/`` (``$WORKBENCH_DATA`` overrides)."""
    return Path(os.environ.get("WORKBENCH_DATA", ROOT / "data"))


def params_file(crossing: str) -> Path:
    """``params/<crossing>.yaml``."""
    return ROOT / "params" / f"{check_name(crossing)}.yaml"


def resolve(path: str | os.PathLike) -> Path:
    """Resolve ``path`` against the project root when it is relative."""
    p = Path(path)
    return p if p.is_absolute() else ROOT / p


def raw_dir(crossing: str) -> Path:
    """``data/raw/<crossing>``: immutable inputs; no stage writes here."""
    return data_dir() / "raw" / check_name(crossing)


def interim_dir(crossing: str) -> Path:
    """``data/interim/<crossing>``."""
    return data_dir() / "interim" / check_name(crossing)


def processed_dir(crossing: str) -> Path:
    """``data/processed/<crossing>``."""
    return data_dir() / "processed" / check_name(crossing)


def notebooks_out_dir(crossing: str) -> Path:
    """``data/processed/<crossing>/notebooks``: executed and rendered stage notebooks."""
    return processed_dir(crossing) / "notebooks"


def stage_notebook(crossing: str, stage: str, clip: str | None = None) -> Path:
    """``data/processed/<crossing>/notebooks/<stage>[.<clip>].ipynb``: an executed stage
    notebook (its HTML rendering is the same path with ``.html``)."""
    name = f"{stage}.{check_name(clip, 'clip')}.ipynb" if clip else f"{stage}.ipynb"
    return notebooks_out_dir(crossing) / name


def log_file(crossing: str, stage: str, clip: str | None = None, chunk: str | None = None
             ) -> Path:
    """``logs/<crossing>/<stage>[.<clip>[.<chunk>]].log``: a stage's (or one chunk job's) full
    output, under the project root (or under ``$WORKBENCH_DATA/logs`` when the data live
    elsewhere)."""
    name = f"{stage}.{check_name(clip, 'clip')}" if clip else stage
    if clip and chunk:
        if chunk not in WILDCARDS and not re.match(CHUNK_PATTERN, str(chunk)):
            raise InvalidName(f"chunk name {chunk!r} is not allowed: c000, c001, ...")
        name += f".{chunk}"
    name += ".log"
    base = ROOT / "logs" if data_dir() == ROOT / "data" else data_dir() / "logs"
    return base / check_name(crossing) / name


def benchmark_file(crossing: str, job: str) -> Path:
    """``logs/<crossing>/benchmarks/<job>.tsv``: Snakemake's resource record of one job (wall
    time, peak RSS ``max_rss`` in MB, CPU time; the ``benchmark:`` of every rule). ``job`` is
    the stage name with the clip and chunk it ran on, e.g. ``20-detect-vehicles.cam1.c003``."""
    return log_file(crossing, "x").parent / "benchmarks" / f"{job}.tsv"


def figures_dir(crossing: str) -> Path:
    """``data/processed/<crossing>/figures``."""
    return processed_dir(crossing) / "figures"


# --- raw inputs ---------------------------------------------------------------------------

def video_file(crossing: str, clip: str) -> Path:
    """``data/raw/<c>/videos/<clip>.mp4``."""
    return raw_dir(crossing) / "videos" / f"{check_name(clip, 'clip')}.mp4"


def timestamps_file(crossing: str, clip: str) -> Path:
    """``data/raw/<c>/videos/<clip>.timestamps.csv`` (columns ``frame,t``; optional)."""
    return raw_dir(crossing) / "videos" / f"{check_name(clip, 'clip')}.timestamps.csv"


def points_file(crossing: str, name: str = "points.csv") -> Path:
    """``data/raw/<c>/calibration/points.csv``: control points ``point_id,u,v`` + world coords."""
    return raw_dir(crossing) / "calibration" / name


def gnss_dir(crossing: str) -> Path:
    """``data/raw/<c>/gnss``: receiver logs (``*.nmea`` or ``*.csv``)."""
    return raw_dir(crossing) / "gnss"


def truth_file(crossing: str, clip: str) -> Path:
    """``data/raw/<c>/truth/<clip>.csv``: simulator ground truth (synthetic scenes only)."""
    return raw_dir(crossing) / "truth" / f"{check_name(clip, 'clip')}.csv"


def timing_truth_file(crossing: str, clip: str) -> Path:
    """``data/raw/<c>/truth/<clip>.timing.csv``: the simulator's frame-timing truth (synthetic
    scenes only; evaluation, not a stage input)."""
    return raw_dir(crossing) / "truth" / f"{check_name(clip, 'clip')}.timing.csv"


def scene_file(crossing: str) -> Path:
    """``data/raw/<c>/scene.yaml``: simulator spec + true camera (evaluation only)."""
    return raw_dir(crossing) / "scene.yaml"


# --- interim / processed -----------------------------------------------------------------

def calibration_file(crossing: str) -> Path:
    """``data/interim/<c>/calibration.json``."""
    return interim_dir(crossing) / "calibration.json"


def timing_summary_file(crossing: str, clip: str) -> Path:
    """``data/interim/<c>/<clip>.timing.json``: the clip's frame-timing summary (stage 15)."""
    return interim_dir(crossing) / f"{check_name(clip, 'clip')}.timing.json"


def timing_file(crossing: str, clip: str) -> Path:
    """``data/interim/<c>/<clip>.timing.csv``: the clip's per-frame timing table, with each
    frame's timestamp sigma (stage 15)."""
    return interim_dir(crossing) / f"{check_name(clip, 'clip')}.timing.csv"


def detections_file(crossing: str, clip: str) -> Path:
    """``data/interim/<c>/<clip>.detections.parquet``."""
    return interim_dir(crossing) / f"{check_name(clip, 'clip')}.detections.parquet"


def chunk_log_file(crossing: str, clip: str) -> Path:
    """``data/interim/<c>/<clip>.chunks.json``: the clip's chunk plan and every chunk's decode
    log, with the time ranges of undecodable frames (stage 20, :mod:`lib.chunks`)."""
    return interim_dir(crossing) / f"{check_name(clip, 'clip')}.chunks.json"


def stitch_file(crossing: str, clip: str) -> Path:
    """``data/interim/<c>/<clip>.stitch.json``: how the chunks' tracks were joined at each chunk
    border (stage 30, :mod:`lib.chunks`)."""
    return interim_dir(crossing) / f"{check_name(clip, 'clip')}.stitch.json"


def chunk_file(crossing: str, clip: str, chunk: str, kind: str) -> Path:
    """``data/interim/<c>/chunks/<clip>.<chunk>.<kind>``: one chunk's ``detections.parquet``,
    ``decode.json`` or ``tracks.parquet`` (chunk names ``c000``, ``c001``, ...:
    :data:`CHUNK_PATTERN`)."""
    if chunk not in WILDCARDS and not re.match(CHUNK_PATTERN, str(chunk)):
        raise InvalidName(f"chunk name {chunk!r} is not allowed: c000, c001, ...")
    return interim_dir(crossing) / "chunks" / f"{check_name(clip, 'clip')}.{chunk}.{kind}"


def tracks_file(crossing: str, clip: str) -> Path:
    """``data/interim/<c>/<clip>.tracks.parquet``."""
    return interim_dir(crossing) / f"{check_name(clip, 'clip')}.tracks.parquet"


def kinematics_file(crossing: str, clip: str) -> Path:
    """``data/processed/<c>/<clip>.kinematics.parquet``."""
    return processed_dir(crossing) / f"{check_name(clip, 'clip')}.kinematics.parquet"


def processed_file(crossing: str, name: str) -> Path:
    """Any named artefact in ``data/processed/<c>/`` (e.g. ``summary.json``)."""
    return processed_dir(crossing) / name

"""Project root and the location of every artefact of a crossing.

All other modules and notebooks build artefact paths through these functions, never by
string concatenation, so that the file contracts of ``DESIGN.md`` live in one place.

Layout (``<c>`` = crossing or scene name, ``<clip>`` = video clip stem)::

    data/raw/<c>/{videos,calibration,gnss,truth}/     immutable inputs
    data/interim/<c>/calibration.json
    data/interim/<c>/<clip>.detections.parquet
    data/interim/<c>/<clip>.tracks.parquet
    data/processed/<c>/<clip>.kinematics.parquet
    data/processed/<c>/{smoothing_sweep.csv, smoothing.recommended.yaml, gnss_alignment.json,
                        validation.json, events.csv, events.xlsx, summary.json, report.html}
    data/processed/<c>/notebooks/<NN-stage>[.<clip>].{ipynb,html}
"""
from __future__ import annotations

import os
from pathlib import Path

#: Root of the repository (the folder holding ``lib/``, ``params/``, ``data/``).
ROOT: Path = Path(os.environ.get("WORKBENCH_ROOT", Path(__file__).resolve().parents[1]))


def data_dir() -> Path:
    """Folder holding ``raw/``, ``interim/`` and ``processed/`` (``$WORKBENCH_DATA`` overrides)."""
    return Path(os.environ.get("WORKBENCH_DATA", ROOT / "data"))


def params_file(crossing: str) -> Path:
    """``params/<crossing>.yaml``."""
    return ROOT / "params" / f"{crossing}.yaml"


def resolve(path: str | os.PathLike) -> Path:
    """Resolve ``path`` against the project root when it is relative."""
    p = Path(path)
    return p if p.is_absolute() else ROOT / p


def raw_dir(crossing: str) -> Path:
    """``data/raw/<crossing>``: immutable inputs; no stage writes here."""
    return data_dir() / "raw" / crossing


def interim_dir(crossing: str) -> Path:
    """``data/interim/<crossing>``."""
    return data_dir() / "interim" / crossing


def processed_dir(crossing: str) -> Path:
    """``data/processed/<crossing>``."""
    return data_dir() / "processed" / crossing


def notebooks_out_dir(crossing: str) -> Path:
    """``data/processed/<crossing>/notebooks``: executed and rendered stage notebooks."""
    return processed_dir(crossing) / "notebooks"


def figures_dir(crossing: str) -> Path:
    """``data/processed/<crossing>/figures``."""
    return processed_dir(crossing) / "figures"


# --- raw inputs ---------------------------------------------------------------------------

def video_file(crossing: str, clip: str) -> Path:
    """``data/raw/<c>/videos/<clip>.mp4``."""
    return raw_dir(crossing) / "videos" / f"{clip}.mp4"


def timestamps_file(crossing: str, clip: str) -> Path:
    """``data/raw/<c>/videos/<clip>.timestamps.csv`` (columns ``frame,t``; optional)."""
    return raw_dir(crossing) / "videos" / f"{clip}.timestamps.csv"


def points_file(crossing: str, name: str = "points.csv") -> Path:
    """``data/raw/<c>/calibration/points.csv``: control points ``point_id,u,v`` + world coords."""
    return raw_dir(crossing) / "calibration" / name


def gnss_dir(crossing: str) -> Path:
    """``data/raw/<c>/gnss``: receiver logs (``*.nmea`` or ``*.csv``)."""
    return raw_dir(crossing) / "gnss"


def truth_file(crossing: str, clip: str) -> Path:
    """``data/raw/<c>/truth/<clip>.csv``: simulator ground truth (synthetic scenes only)."""
    return raw_dir(crossing) / "truth" / f"{clip}.csv"


def scene_file(crossing: str) -> Path:
    """``data/raw/<c>/scene.yaml``: simulator spec + true camera (evaluation only)."""
    return raw_dir(crossing) / "scene.yaml"


# --- interim / processed -----------------------------------------------------------------

def calibration_file(crossing: str) -> Path:
    """``data/interim/<c>/calibration.json``."""
    return interim_dir(crossing) / "calibration.json"


def detections_file(crossing: str, clip: str) -> Path:
    """``data/interim/<c>/<clip>.detections.parquet``."""
    return interim_dir(crossing) / f"{clip}.detections.parquet"


def tracks_file(crossing: str, clip: str) -> Path:
    """``data/interim/<c>/<clip>.tracks.parquet``."""
    return interim_dir(crossing) / f"{clip}.tracks.parquet"


def kinematics_file(crossing: str, clip: str) -> Path:
    """``data/processed/<c>/<clip>.kinematics.parquet``."""
    return processed_dir(crossing) / f"{clip}.kinematics.parquet"


def processed_file(crossing: str, name: str) -> Path:
    """Any named artefact in ``data/processed/<c>/`` (e.g. ``summary.json``)."""
    return processed_dir(crossing) / name

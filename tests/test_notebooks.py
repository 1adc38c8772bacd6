"""Every stage notebook runs through Snakemake + papermill on the tiny ``params/smoke.yaml``
crossing (16 s at 640x360, two braking-to-stop cars), and the DAG reruns what changed and only
that. Asserts on the recorded outputs (the executed notebooks, events, summary, report)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess

import numpy as np
import pandas as pd
import pytest
import yaml

from lib import paths, validation

STAGES = ["05-simulate-scene", "10-calibrate-camera", "15-frame-timing.cam1",
          "20-detect-vehicles.cam1", "30-track-vehicles.cam1", "40-trajectories.cam1",
          "45-smoothing-sweep", "60-validate-simulation", "70-braking-events",
          "80-braking-statistics", "90-report"]


def _snakemake(data, *args):
    exe = shutil.which("snakemake", path=str(paths.ROOT / ".venv" / "bin")) or shutil.which("snakemake")
    if exe is None:
        pytest.skip("snakemake not installed")
    env = dict(os.environ, WORKBENCH_DATA=str(data))
    return subprocess.run([exe, "--cores", "2", "--config", "crossings=smoke", *args],
                          cwd=paths.ROOT, capture_output=True, text=True, timeout=600, env=env)


def _planned(r):
    return sorted({line.split()[1].rstrip(":") for line in r.stdout.splitlines()
                   if line.startswith("rule ")})


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    data = tmp_path_factory.mktemp("smoke")
    r = _snakemake(data)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return data


def test_every_stage_notebook_runs_and_renders(smoke):
    nbdir = smoke / "processed" / "smoke" / "notebooks"
    for stage in STAGES:
        assert (nbdir / f"{stage}.ipynb").is_file(), stage
        if stage != "90-report":
            assert (nbdir / f"{stage}.html").stat().st_size > 10_000, stage
        nb = json.loads((nbdir / f"{stage}.ipynb").read_text())
        errors = [o for c in nb["cells"] for o in c.get("outputs", []) if o.get("output_type") == "error"]
        assert not errors, stage
    report = (smoke / "processed" / "smoke" / "report.html").read_text()
    assert "two braking-to-stop cars" in report


def test_recorded_events_match_the_scene(smoke):
    ev = pd.read_csv(smoke / "processed" / "smoke" / "events.csv")
    scene = yaml.safe_load((smoke / "raw" / "smoke" / "scene.yaml").read_text())
    truth = validation.read_truth(smoke / "raw" / "smoke" / "truth" / "cam1.csv")
    stops = validation.scene_stops(scene, truth)
    assert len(stops) == 2 and stops["observable"].all()
    assert len(ev) == 2
    ev = ev.sort_values("t_stop_s").reset_index(drop=True)
    stops = stops.sort_values("t_stop_s").reset_index(drop=True)
    assert (ev["t_stop_s"] - stops["t_stop_s"]).abs().max() < 0.3
    assert (ev["v0_ms"] - stops["v0_ms"]).abs().max() < 0.4
    summary = json.loads((smoke / "processed" / "smoke" / "summary.json").read_text())
    assert summary["quantities"]["mean_decel_ms2"]["n"] == 2


def test_recorded_frame_timing_of_the_clean_clip(smoke):
    from lib import timing

    doc = timing.read_summary(smoke / "interim" / "smoke" / "cam1.timing.json")
    assert doc["verdict"].startswith("clean: constant 25 fps, no dropped or repeated frames")
    assert doc["time_source"] == "timestamps.csv" and doc["n_frames"] == 400
    sig = timing.frame_sigma(smoke / "interim" / "smoke" / "cam1.timing.csv")
    assert len(sig) == 400 and np.allclose(sig, doc["sigma_t_s"], rtol=1e-9, atol=0)  # CSV: 10 digits


def test_the_dag_reruns_what_changed_and_only_that(smoke):
    r = _snakemake(smoke, "--dry-run")
    assert "Nothing to be done" in r.stdout, _planned(r)
    # an edited control point reruns calibration and what follows, not detection or tracking
    pts = smoke / "raw" / "smoke" / "calibration" / "points.csv"
    original = pts.read_bytes()
    df = pd.read_csv(pts)
    df.loc[0, "u"] += 0.5
    try:
        df.to_csv(pts, index=False)
        planned = _planned(_snakemake(smoke, "--dry-run"))
    finally:
        pts.write_bytes(original)
    assert "calibrate_camera" in planned and "trajectories" in planned and "report" in planned
    assert "detect_vehicles" not in planned and "track_vehicles" not in planned
    assert "frame_timing" not in planned
    # new frame timing reruns the events (their input `timing`) and what follows, not tracking
    planned = _planned(_snakemake(smoke, "--dry-run", "--forcerun", "frame_timing"))
    assert {"frame_timing", "braking_events", "braking_statistics", "report"} <= set(planned)
    assert "trajectories" not in planned and "detect_vehicles" not in planned
    # a deleted artefact that the report shows is rebuilt, and the report after it
    summary = smoke / "processed" / "smoke" / "summary.json"
    kept = summary.read_bytes()
    summary.unlink()
    try:
        planned = _planned(_snakemake(smoke, "--dry-run"))
    finally:
        summary.write_bytes(kept)
    assert {"braking_statistics", "report"} <= set(planned) and "braking_events" not in planned

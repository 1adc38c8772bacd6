"""lib.survey and notebook 25 on the real clips (skipped when ../shared/data is absent)."""
from __future__ import annotations

import json

import pytest

from lib import params, paths, survey
from tests.conftest import require_shared


def test_survey_clip_summarises_a_real_clip():
    vids = require_shared("videos")
    P = params.validate({"crossing": "t"})
    row, det, tr = survey.survey_clip(vids / "arterial-dusk-topdown.mp4", P["detection"],
                                      P["tracking"], max_frames=40)
    assert row["clip"] == "arterial-dusk-topdown" and row["frames"] == 40
    assert row["backend"] == "mog2" and row["tracker"] == "deepsort"
    assert 0 < row["frac_frames_with_det"] <= 1 and row["detections"] == len(det)
    assert row["confirmed_tracks"] == tr.track_id.nunique() >= 1
    assert row["person_count"] == survey.PERSON_COUNT["arterial-dusk-topdown"]


def test_survey_notebook_runs_on_the_real_clips(tmp_path):
    """Recommenders-style: run the notebook with tiny parameters and check its recorded table."""
    require_shared("videos")
    import papermill as pm

    out = tmp_path / "25.ipynb"
    pm.execute_notebook(str(paths.ROOT / "notebooks" / "25-survey-real-clips.ipynb"), str(out),
                        parameters={"backends": ["mog2"], "max_frames": 12, "sheet_frames": 2},
                        cwd=str(paths.ROOT), kernel_name="python3", progress_bar=False)
    nb = json.loads(out.read_text())
    html = [o for c in nb["cells"] if c["cell_type"] == "code" for o in c.get("outputs", [])
            if "text/html" in o.get("data", {})]
    table = "".join(html[0]["data"]["text/html"])
    for clip in survey.PERSON_COUNT:
        assert clip in table
    images = [o for c in nb["cells"] for o in c.get("outputs", []) if "image/png" in o.get("data", {})]
    assert len(images) == 3      # one contact sheet per clip


def test_survey_notebook_skips_without_the_videos(tmp_path):
    import papermill as pm

    out = tmp_path / "25.ipynb"
    pm.execute_notebook(str(paths.ROOT / "notebooks" / "25-survey-real-clips.ipynb"), str(out),
                        parameters={"videos_dir": str(tmp_path / "absent")},
                        cwd=str(paths.ROOT), kernel_name="python3", progress_bar=False)
    assert "skipped" in out.read_text()

"""lib.evidence: the register lists every raw input and output; verify finds one changed byte."""
from __future__ import annotations

import hashlib
import json

import numpy as np
import pandas as pd
import pytest

from lib import evidence, params, paths, provenance, stages

C = "smoke"          # a shipped params file; its data live in the test's data folder


def _crossing(data_root):
    """A raw folder (one tiny video) and outputs of two stages, written like the stages do."""
    from lib import video

    raw = paths.raw_dir(C)
    (raw / "calibration").mkdir(parents=True)
    (raw / "calibration" / "points.csv").write_text("point_id,u,v,x,y\np1,1,2,3,4\n")
    frames = [np.full((32, 48, 3), 10 * k, np.uint8) for k in range(5)]
    video.write_video(paths.video_file(C, "cam1"), iter(frames), [k / 25 for k in range(5)])
    det = paths.detections_file(C, "cam1")
    det.parent.mkdir(parents=True, exist_ok=True)
    provenance.write_parquet(det, pd.DataFrame({"frame": [0, 1], "x1": [1.0, 2.0]}),
                             provenance.record("20-detect-vehicles"))
    provenance.write_json(paths.processed_file(C, "summary.json"),
                          {"n": 2, "provenance": provenance.record("80-braking-statistics")})
    return raw, det


def test_register_lists_inputs_and_outputs_with_stage_params_and_code(data_root):
    raw, det = _crossing(data_root)
    path = evidence.write(C)
    assert path == evidence.register_file(C)
    reg = json.loads(path.read_text())
    raw_paths = [e["path"] for e in reg["raw"]]
    assert raw_paths == sorted(raw_paths) and len(raw_paths) == 2
    vid = next(e for e in reg["raw"] if e["path"].endswith("cam1.mp4"))
    assert vid["media"]["n_frames"] == 5 and vid["media"]["width"] == 48
    assert vid["sha256"] == provenance.sha256(paths.video_file(C, "cam1"))
    outs = {e["path"]: e for e in reg["outputs"]}
    assert set(outs) == {paths.detections_file(C, "cam1").relative_to(data_root).as_posix(),
                         "processed/smoke/summary.json"}
    d = next(e for e in reg["outputs"] if e["path"].endswith("detections.parquet"))
    P = params.load(paths.params_file(C))

    blob = json.dumps(stages.stage("20-detect-vehicles").reads(P), sort_keys=True,
                      default=provenance._json_default)
    assert d["stage"] == "20-detect-vehicles" and d["clip"] == "cam1"
    assert d["params_sha256"] == hashlib.sha256(blob.encode()).hexdigest()
    assert d["code"] == provenance.record("x")["git"]
    assert reg["params"]["path"] == "params/smoke.yaml"
    assert evidence.verify(C) == []
    assert evidence.main(["verify", C]) == 0


@pytest.mark.parametrize("which", ["raw video", "raw csv", "output", "missing output"])
def test_verify_names_the_first_changed_file(data_root, which, capsys):
    raw, det = _crossing(data_root)
    evidence.write(C)
    target = {"raw video": paths.video_file(C, "cam1"),
              "raw csv": raw / "calibration" / "points.csv",
              "output": paths.processed_file(C, "summary.json"),
              "missing output": det}[which]
    if which == "missing output":
        target.unlink()
    else:
        b = bytearray(target.read_bytes())
        b[len(b) // 2] ^= 0x01                       # one bit of one byte
        target.write_bytes(bytes(b))
    problems = evidence.verify(C)
    assert len(problems) == 1 and problems[0].startswith(str(target))
    assert ("missing" if which == "missing output" else "differs") in problems[0]
    assert evidence.main(["verify", C]) == 1
    assert str(target) in capsys.readouterr().err


def test_no_register_or_no_outputs_is_a_clear_error(data_root, capsys):
    with pytest.raises(evidence.EvidenceError, match="no raw folder"):
        evidence.build(C)
    paths.raw_dir(C).mkdir(parents=True)
    with pytest.raises(evidence.EvidenceError, match="no stage outputs"):
        evidence.build(C)
    assert evidence.main(["verify", C]) == 2
    assert "no evidence register" in capsys.readouterr().err
    assert evidence.main(["verify", "no/such"]) == 2


def test_register_lists_the_frame_timing_outputs(data_root):
    """Stage 15's two files are registered with their stage and clip, the JSON's code commit
    taken from its own provenance."""
    from lib import timing

    _crossing(data_root)
    ins, outs = stages.files("15-frame-timing", C, "cam1")
    timing.run_stage(ins, outs, {}, C, "cam1")
    reg = evidence.build(C)
    got = {e["path"]: e for e in reg["outputs"] if e["stage"] == "15-frame-timing"}
    assert set(got) == {"interim/smoke/cam1.timing.json", "interim/smoke/cam1.timing.csv"}
    assert all(e["clip"] == "cam1" for e in got.values())
    doc = json.loads(outs["timing_summary"].read_text())
    assert got["interim/smoke/cam1.timing.json"]["code"] == doc["provenance"]["git"]
    assert got["interim/smoke/cam1.timing.csv"]["sha256"] == doc["frames_sha256"]


def test_the_report_names_the_register_and_the_seal_holds_the_report(data_root, capsys):
    """Register before the report, the report states its hash, the seal after: verify passes;
    a changed report, a report that does not name the register, or a rebuilt register that
    is not the sealed one are each named."""
    _crossing(data_root)
    evidence.write(C)
    line = evidence.register_line(C)
    h = provenance.sha256(evidence.register_file(C))
    assert h in line and "make verify CROSSING=smoke" in line
    report = stages.outputs("90-report", C)["report"]
    report.parent.mkdir(parents=True, exist_ok=True)
    report.write_text(f"<html><p>{line}</p></html>")
    reg = json.loads(evidence.register_file(C).read_text())
    assert not any(e["path"].endswith("report.html") for e in reg["outputs"])
    evidence.seal(C)
    assert evidence.verify(C) == []
    assert evidence.main(["verify", C]) == 0
    assert "names the register" in capsys.readouterr().out
    report.write_text(f"<html><p>{line}!</p></html>")            # edited after sealing
    assert any("report.html" in p and "changed size" in p for p in evidence.verify(C))
    report.write_text("<html><p>another register</p></html>")
    evidence.seal(C)
    assert any("does not name the register" in p for p in evidence.verify(C))
    report.write_text(f"<html><p>{line}</p></html>")
    evidence.seal(C)
    evidence.write(C)                                            # a newer register
    evidence.register_file(C).write_text(evidence.register_file(C).read_text() + " ")
    assert any("differs from the one sealed" in p for p in evidence.verify(C))

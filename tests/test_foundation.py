"""Tests of the workbench foundation: params validation, atomic writes, provenance, paths."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from lib import params, paths, provenance


def write_yaml(path: Path, data) -> Path:
    path.write_text(yaml.safe_dump(data))
    return path


def test_params_missing_required_key_names_file_and_key(tmp_path):
    f = write_yaml(tmp_path / "x.yaml", {"clips": ["cam1"]})
    with pytest.raises(params.ParamsError) as e:
        params.load(f)
    msg = str(e.value)
    assert str(f) in msg and "crossing" in msg and "missing required key" in msg


def test_params_unknown_key_reports_key_path(tmp_path):
    f = write_yaml(tmp_path / "x.yaml", {"crossing": "x", "bogus": 1})
    with pytest.raises(params.ParamsError, match=r"x\.yaml: <top level>: unknown key\(s\): 'bogus'"):
        params.load(f)


def test_params_unknown_key_inside_section(tmp_path):
    sections = params.available_sections()
    if not sections:
        pytest.skip("no section schemas")
    sec = sections[0]
    f = write_yaml(tmp_path / "x.yaml", {"crossing": "x", sec: {"no_such_key": 1}})
    with pytest.raises(params.ParamsError, match=rf"x\.yaml: {sec}: unknown key"):
        params.load(f)


def test_params_missing_file_and_bad_yaml(tmp_path):
    with pytest.raises(params.ParamsError, match="params file not found"):
        params.load(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("crossing: [unclosed\n")
    with pytest.raises(params.ParamsError, match="bad.yaml: not valid YAML"):
        params.load(bad)


def test_params_defaults_filled(tmp_path):
    f = write_yaml(tmp_path / "x.yaml", {"crossing": "x"})
    p = params.load(f)
    assert p["clips"] == ["cam1"]
    for sec in params.available_sections():
        assert isinstance(p[sec], dict)
        for key, sub in params.section_schema(sec).get("properties", {}).items():
            if "default" in sub:
                assert key in p[sec], f"{sec}.{key} default not filled"


def test_every_section_property_documented():
    """Every params key has a description and a default (params/README.md documents them)."""
    readme = (paths.ROOT / "params" / "README.md").read_text()
    for sec in params.available_sections():
        sch = params.section_schema(sec)
        assert sch.get("additionalProperties") is False, sec
        assert f"## {sec}" in readme, f"params/README.md lacks a '## {sec}' block"
        for key, sub in sch.get("properties", {}).items():
            assert "description" in sub, f"{sec}.{key} lacks a description"
            assert key in readme, f"params/README.md does not mention {sec}.{key}"


def test_shipped_params_files_validate():
    files = sorted((paths.ROOT / "params").glob("*.yaml"))
    for f in files:
        p = params.load(f)
        assert p["crossing"] == f.stem, f"{f.name}: crossing must equal the file stem"


def test_for_notebook_merges_overrides(tmp_path):
    f = write_yaml(tmp_path / "x.yaml", {"crossing": "x", "description": "a"})
    p = params.for_notebook(f, description="b", scene={})
    assert p["description"] == "b" and p["scene"] is None


def test_atomic_write_leaves_nothing_on_error(tmp_path):
    target = tmp_path / "out" / "a.json"
    with pytest.raises(RuntimeError):
        with provenance.atomic_write(target) as fh:
            fh.write("partial")
            raise RuntimeError("boom")
    assert not target.exists()
    assert list(target.parent.iterdir()) == []


def test_atomic_write_replaces_existing(tmp_path):
    target = tmp_path / "a.txt"
    target.write_text("old")
    provenance.write_text(target, "new")
    assert target.read_text() == "new"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_parquet_roundtrip_with_provenance(tmp_path):
    src = tmp_path / "in.csv"
    src.write_text("a\n1\n")
    rec = provenance.record("test", {"k": 1}, [src])
    assert rec["inputs"][str(src)] == provenance.sha256(src)
    df = pd.DataFrame({"frame": np.arange(3, dtype=np.int64), "t": [0.0, 0.04, 0.08]})
    out = provenance.write_parquet(tmp_path / "x.parquet", df, rec)
    back = pd.read_parquet(out)
    pd.testing.assert_frame_equal(back, df)
    assert provenance.read_parquet_provenance(out)["params"] == {"k": 1}


def test_json_numpy_and_deterministic(tmp_path):
    obj = {"b": np.float64(1.5), "a": np.arange(2), "c": np.bool_(True)}
    p1 = provenance.write_json(tmp_path / "1.json", obj)
    p2 = provenance.write_json(tmp_path / "2.json", dict(reversed(list(obj.items()))))
    assert p1.read_bytes() == p2.read_bytes()
    assert json.loads(p1.read_text()) == {"a": [0, 1], "b": 1.5, "c": True}


def test_paths_follow_data_root(data_root):
    assert paths.tracks_file("demo", "cam1") == data_root / "interim" / "demo" / "cam1.tracks.parquet"
    assert paths.kinematics_file("demo", "cam1").name == "cam1.kinematics.parquet"
    assert paths.calibration_file("x").parent == data_root / "interim" / "x"


def test_gitignore_keeps_lib_tracked():
    gi = (paths.ROOT / ".gitignore").read_text().splitlines()
    assert "!lib/" in gi


def test_xlsx_normalised_is_byte_reproducible(tmp_path):
    import time

    df = pd.DataFrame({"a": [1.5, 2.5]})
    outs = []
    for i in range(2):
        out = tmp_path / f"{i}.xlsx"
        with provenance.atomic_path(out) as tmp:
            with pd.ExcelWriter(tmp, engine="openpyxl") as xw:
                df.to_excel(xw, index=False)
            provenance.normalize_zip(tmp)
        outs.append(out)
        time.sleep(1.1)
    assert outs[0].read_bytes() == outs[1].read_bytes()
    pd.testing.assert_frame_equal(pd.read_excel(outs[0]), df)


def test_stale_temp_of_a_killed_writer_is_removed(tmp_path):
    """A writer killed with SIGKILL leaves its temp file; the next write of the same target
    removes it (and leaves other files alone)."""
    stale = tmp_path / ".30-track.cam1.abcd1234.ipynb"
    stale.write_text("half")
    other = tmp_path / ".other.abcd1234.ipynb"
    other.write_text("keep")
    with provenance.atomic_path(tmp_path / "30-track.cam1.ipynb") as tmp:
        Path(tmp).write_text("{}")
    assert not stale.exists() and other.exists()
    assert (tmp_path / "30-track.cam1.ipynb").read_text() == "{}"
    stale2 = tmp_path / ".a.json.zzzz9999.tmp"
    stale2.write_text("half")
    provenance.write_json(tmp_path / "a.json", {"x": 1})
    assert not stale2.exists()


def test_a_copied_params_file_naming_another_crossing_is_an_error(tmp_path):
    """params/B.yaml that still says ``crossing: A`` must not run on A's folders."""
    f = write_yaml(tmp_path / "B.yaml", {"crossing": "A"})
    for load in (params.load, params.for_notebook):
        with pytest.raises(params.ParamsError) as ei:
            load(f)
        msg = str(ei.value)
        assert "B.yaml" in msg and "'A'" in msg and "crossing: B" in msg


def test_apply_overrides_parses_yaml_values_and_rejects_a_malformed_item():
    base = {"crossing": "x", "detection": {"backend": "yolox"}}
    P = params.apply_overrides(base, ["detection.yolox.tiles=[2,2]", "trajectory.min_track_s=0"])
    assert P["detection"] == {"backend": "yolox", "yolox": {"tiles": [2, 2]}}
    assert P["trajectory"]["min_track_s"] == 0 and "trajectory" not in base
    assert params.validate(P)["detection"]["yolox"]["tiles"] == [2, 2]
    with pytest.raises(params.ParamsError, match="SECTION.KEY=VALUE"):
        params.apply_overrides(base, ["detection.backend"])

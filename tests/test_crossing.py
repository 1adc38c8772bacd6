"""lib.crossing: a real crossing scaffolded in one command, and every bad input refused."""
from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from lib import crossing, params, paths
from lib.bench import synthetic_clip
from tests.conftest import require_shared


@pytest.fixture()
def root(tmp_path, monkeypatch):
    """A scratch project root (params/) and data root, so nothing lands in the repository."""
    monkeypatch.setattr(paths, "ROOT", tmp_path / "proj")
    (tmp_path / "proj" / "params").mkdir(parents=True)
    monkeypatch.setenv("WORKBENCH_DATA", str(tmp_path / "data"))
    return tmp_path


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    p = tmp_path_factory.mktemp("clip") / "north-approach.mp4"
    synthetic_clip(p, width=320, height=180, duration_s=1.0, write_timestamps=False)
    return p


def _points(path, rows, cols=("point_id", "u", "v", "lat", "lon")):
    pd.DataFrame(rows, columns=list(cols)).to_csv(path, index=False)
    return path


GOOD = [("A", 20, 160, 50.0001, 14.0001), ("B", 300, 160, 50.0001, 14.0005),
        ("C", 260, 40, 50.0005, 14.0005), ("D", 60, 40, 50.0005, 14.0001)]


def test_new_crossing_writes_raw_folder_params_and_manifest(root, clip):
    pts = _points(root / "pts.csv", GOOD)
    r = crossing.new_crossing("north", [clip], pts)
    raw = paths.raw_dir("north")
    assert r["clips"] == ["north-approach"] and r["world"] == "latlon" and r["crs"] is None
    assert (raw / "videos" / "north-approach.mp4").read_bytes() == clip.read_bytes()
    man = json.loads((raw / "manifest.json").read_text())
    from lib.provenance import sha256

    assert man["clips"][0]["sha256"] == sha256(clip) and man["clips"][0]["frames"] == 25
    assert man["clips"][0]["fps"] == pytest.approx(25.0)
    got = pd.read_csv(raw / "calibration" / "points.csv")
    assert list(got.columns) == ["point_id", "u", "v", "lat", "lon"] and len(got) == 4
    P = params.load(paths.params_file("north"))
    assert P["clips"] == ["north-approach"] and P["detection"]["backend"] == "yolox"
    assert P["calibration"]["world"] == "latlon"
    assert "#" in paths.params_file("north").read_text()          # commented for a person
    crossing.check_configured("north")
    with pytest.raises(crossing.CrossingError, match="exists already"):
        crossing.new_crossing("north", [clip], pts)


def _nothing_written(root):
    assert not list((root / "proj" / "params").glob("*.yaml"))
    assert not (root / "data" / "raw").exists() or not any((root / "data" / "raw").iterdir())


@pytest.mark.parametrize("case, match", [
    ("missing video", r"nothere\.mp4: --video file not found"),
    ("empty video", r"empty\.mp4: --video file is empty"),
    ("broken video", r"broken\.mp4: --video cannot be read"),
    ("not mp4", r"clip\.avi: --video must be an MP4"),
    ("three points", r"pts\.csv: 3 point\(s\); a homography needs at least 4"),
    ("duplicate id", r"pts\.csv: duplicate point_id 'A'"),
    ("outside frame", r"pts\.csv: point 'B' at u,v = \(400, 160\) px lies outside the 320x180"),
    ("collinear", r"pts\.csv: .*collinear"),
    ("bad name", r"crossing name 'a/b' is not a plain identifier"),
    ("dots", r"crossing name '\.\.x' is not a plain identifier"),
    ("unknown crs", r"--crs EPSG:999999: unknown CRS"),
    ("geographic crs", r"--crs EPSG:4326: .* is geographic .* need a projected CRS"),
    ("no crs", r"pts\.csv: e,n \(projected\) coordinates need --crs"),
])
def test_bad_input_is_one_clear_line_and_writes_nothing(root, clip, case, match):
    video, name, crs = [clip], "north", None
    rows, cols = GOOD, ("point_id", "u", "v", "lat", "lon")
    if case == "missing video":
        video = [root / "nothere.mp4"]
    elif case == "empty video":
        (root / "empty.mp4").write_bytes(b"")
        video = [root / "empty.mp4"]
    elif case == "broken video":
        (root / "broken.mp4").write_bytes(b"not a video at all" * 100)
        video = [root / "broken.mp4"]
    elif case == "not mp4":
        (root / "clip.avi").write_bytes(clip.read_bytes())
        video = [root / "clip.avi"]
    elif case == "three points":
        rows = GOOD[:3]
    elif case == "duplicate id":
        rows = GOOD[:3] + [("A",) + GOOD[3][1:]]
    elif case == "outside frame":
        rows = [GOOD[0], ("B", 400, 160, 50.0001, 14.0005)] + GOOD[2:]
    elif case == "collinear":
        rows = [(f"P{i}", 20 + 60 * i, 100, 50.0001 + 1e-4 * i, 14.0001) for i in range(4)]
    elif case == "bad name":
        name = "a/b"
    elif case == "dots":
        name = "..x"
    elif case in ("unknown crs", "geographic crs", "no crs"):
        cols = ("point_id", "u", "v", "e", "n")
        rows = [(r[0], r[1], r[2], 400000 + 10 * k, 5500000 + 7 * k * k) for k, r in
                enumerate(GOOD)]
        crs = {"unknown crs": "EPSG:999999", "geographic crs": "EPSG:4326", "no crs": None}[case]
    pts = _points(root / "pts.csv", rows, cols)
    with pytest.raises(crossing.CrossingError, match=match):
        crossing.new_crossing(name, video, pts, crs)
    _nothing_written(root)


def test_missing_or_misspelt_crossing_names_the_params_file_and_the_scaffold(root, capsys):
    (root / "proj" / "params" / "radeberg.yaml").write_text("crossing: radeberg\n")
    with pytest.raises(crossing.CrossingError,
                       match=r"params/radebrg\.yaml: no such crossing \(did you mean radeberg\?\)"
                             r"; make one with: python -m lib\.crossing new radebrg"):
        crossing.check_configured("radebrg")
    assert crossing.main(["check", "radebrg"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "lib.crossing new" in err


def test_otvision_points_and_utm_zone_checks(root, tmp_path):
    f = tmp_path / "pts.otrfpts"
    f.write_text(json.dumps({str(i): {"x_px": 10 + 100 * i, "y_px": 50 + 30 * (i % 2),
                                      "hemisphere": "N", "zone_utm": 32,
                                      "lon_utm": 844000.0 + 5 * i, "lat_utm": 5673000.0 + 3 * i * i}
                             for i in range(1, 6)}))
    df, stated = crossing.read_points(f)
    assert stated == "EPSG:32632" and list(df.columns) == ["point_id", "u", "v", "e", "n"]
    assert crossing._check_crs("EPSG:25832", stated, True, str(f)) == "EPSG:25832"
    with pytest.raises(crossing.CrossingError, match=r"--crs EPSG:25833: UTM zone 33.*zone 32"):
        crossing._check_crs("EPSG:25833", stated, True, str(f))
    f.write_text(json.dumps({"1": {"x_px": 1, "y_px": 2}}))
    with pytest.raises(crossing.CrossingError, match=r"point 1: missing field\(s\) lon_utm"):
        crossing.read_points(f)


def test_radeberg_scaffold_from_the_shared_clips(root):
    d = require_shared("otvision-radeberg")
    vids = sorted(d.glob("*.mp4"))
    r = crossing.new_crossing("radeberg", vids, d / "Testvideo_FR20.otrfpts", "EPSG:25832")
    assert r["world"] == "en" and r["crs"] == "EPSG:25832" and len(r["clips"]) == 2
    from lib.calibration import fit, load_points

    P = params.load(paths.params_file("radeberg"))
    pts = load_points(paths.raw_dir("radeberg") / "calibration" / "points.csv", P)
    cal = fit(pts, P)
    assert cal.rms_px < 3.0                    # the five surveyed points fit to a few pixels
    assert np.isfinite(cal.H_image_to_world).all()


# road markings of a top-down arterial (benchmarks/real_segments, halved to the 320x180 clip)
SEGMENTS = """# halved from benchmarks/real_segments/arterial-dusk-topdown.csv
id,kind,u1,v1,u2,v2,length_m,sigma_m,direction,sigma_px,points
L1,along,101.5,20,283,20.5,,,,0.35,140 20; 246 20.5
L2,along,1,45.65,288,45.15,,,,0.35,60 45.45; 220 45.15
L3,along,35,75.1,317.5,75.1,,,,0.35,90 75.1; 260 75.1
L4,along,28.5,108.75,249,108.75,,,,0.35,75 108.75; 205 108.75
L5,along,21,147.65,259.5,148,,,,0.35,67.5 147.65
dashA1,length,101.5,20,140,20,3.05,0.15,along,0.35,
dashC1,length,28.5,108.75,75,108.75,3.05,0.15,along,0.35,
cycleA,length,101.5,20,246,20.5,12.19,0.3,along,0.35,
cycleC,length,28.5,108.75,205,108.75,12.19,0.3,along,0.35,
laneL4L5,length,50,108.75,50,147.65,3.66,0.3,none,0.35,
laneL1L2,length,120,20,120,45.5,3.66,0.3,none,0.35,
"""


def test_new_crossing_from_road_markings(root, clip):
    seg = root / "markings.csv"
    seg.write_text(SEGMENTS)
    r = crossing.new_crossing("dusk", [clip], segments=seg)
    raw = paths.raw_dir("dusk")
    assert r["segments"] == 11 and r["points"] == 0 and r["world"] is None
    assert (raw / "calibration" / "segments.csv").read_text() == SEGMENTS   # as given
    assert not (raw / "calibration" / "points.csv").exists()
    man = json.loads((raw / "manifest.json").read_text())
    assert man["segments"]["n"] == 11 and "points" not in man
    P = params.load(paths.params_file("dusk"))
    assert P["calibration"]["source"] == "lines"
    assert P["calibration"]["segments_file"] == "calibration/segments.csv"
    assert crossing.main(["new", "dusk2", "--video", str(clip), "--segments", str(seg)]) == 0


@pytest.mark.parametrize("case, match", [
    ("no scale", r"markings\.csv: .*length"),
    ("outside", r"markings\.csv: .*L1"),
    ("both", r"either --points .* or --segments"),
    ("crs", r"--crs EPSG:25832: segments give a local road frame"),
])
def test_bad_road_markings_write_nothing(root, clip, case, match):
    text = SEGMENTS
    if case == "no scale":
        text = "\n".join(l for l in SEGMENTS.splitlines() if ",length," not in l) + "\n"
    elif case == "outside":
        text = SEGMENTS.replace("L1,along,101.5,20,283,20.5", "L1,along,101.5,20,383,20.5")
    seg = root / "markings.csv"
    seg.write_text(text)
    kw = {"segments": seg}
    if case == "both":
        kw["points"] = _points(root / "pts.csv", GOOD)
    if case == "crs":
        kw["crs"] = "EPSG:25832"
    with pytest.raises(crossing.CrossingError, match=match):
        crossing.new_crossing("dusk", [clip], **kw)
    _nothing_written(root)

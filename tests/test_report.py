"""Report helpers degrade gracefully when artefacts are absent; the summary CLI."""
from __future__ import annotations

import numpy as np
import pandas as pd

from lib import paths, provenance
from lib import report as R
from lib import report_summary
from lib import stats as S


def _artefacts(c):
    from lib import params

    return R.artefacts(c, params.validate({"crossing": c}))


def test_missing_artefacts_give_none_not_errors(data_root):
    A = _artefacts("nowhere")
    assert R.calibration_summary(A["calibration"]) is None
    assert R.tracking_summary(A, ["cam1"]) is None
    assert R.mot_table(A, ["cam1"], {"iou": 0.5, "min_visibility": 0.0}) is None
    inv = R.inventory(A)
    assert not inv["present"].any() and "events" in set(inv["artefact"])
    assert {"tracks:cam1", "summary", "recommended", "alignment", "points"} <= set(inv["artefact"])
    pv = R.provenance_tables(A, paths.raw_dir("nowhere"))
    assert len(pv["artefacts"]) == 0 and len(pv["raw_inputs"]) == 0 and len(pv["versions"])
    assert "does not exist" in R.missing_note("Events", paths.processed_file("x", "events.csv"),
                                              "70-braking-events")


def test_tracking_summary_and_json_tables(data_root):
    tr = pd.DataFrame({"frame": np.arange(50), "t": np.arange(50) * 0.04,
                       "track_id": np.repeat([1, 2], 25), "class": "car", "score": 1.0,
                       "x1": 0.0, "y1": 0.0, "x2": 1.0, "y2": 1.0,
                       "matched": np.r_[np.ones(45, bool), np.zeros(5, bool)]})
    provenance.write_parquet(paths.tracks_file("x", "cam1"), tr, {"stage": "30-track-vehicles"})
    A = _artefacts("x")
    ts = R.tracking_summary(A, ["cam1"])
    assert ts["tracks"][0] == 2 and ts["matched share [%]"][0] == 90.0
    pv = R.provenance_tables(A, paths.raw_dir("x"))
    assert list(pv["artefacts"]["stage"]) == ["30-track-vehicles"]
    doc = {"rmse": 0.1, "rows": [{"yaw": 0, "v": 1.2}, {"yaw": 30, "v": 0.3}],
           "nested": {"a": 1, "provenance": {"x": 1}}, "provenance": {"stage": "s"}}
    tabs = dict(R.json_tables(doc, "validation"))
    assert set(tabs) == {"validation", "validation.rows", "validation.nested"}
    assert list(tabs["validation.rows"]["yaw"]) == [0, 30]
    assert R.md_table(tabs["validation.rows"]).startswith("| yaw | v |")


def test_report_summary_cli(data_root, capsys):
    assert report_summary.main(["nowhere"]) == 1
    assert "summary.json" in capsys.readouterr().err
    ev = pd.DataFrame({"mean_decel_ms2": [2.7, 2.9, 3.1, 2.8], "mfdd_decel_ms2": [2.8, 3.0, 3.2, 2.9]})
    provenance.write_json(paths.processed_file("x", "summary.json"),
                          S.summarise(ev, {"n_bootstrap": 200}))
    assert report_summary.main(["x"]) == 0
    out = capsys.readouterr().out
    assert "mean_decel_ms2" in out and "report.html" in out and "not rendered yet" in out


def test_params_text_is_escaped_in_the_report_heading():
    import mistune

    evil = 'Crossing <script>alert("x")</script> & *bold* [link](javascript:alert(1))'
    md = R.header_markdown(evil, evil, "<img src=x onerror=alert(1)>", ["cam1"], "abc123")
    rendered = mistune.html(md)
    assert "<script" not in rendered and "<img" not in rendered and "<a " not in rendered
    assert "<em>" not in rendered and "<strong>" not in rendered
    # the reader sees the literal text
    assert "&lt;script&gt;" in rendered and "*bold*" in rendered and "Analyst:" in rendered


def test_mot_table_from_tracks_and_truth(data_root):
    """The report computes the MOT metrics itself where a clip has truth boxes: a track that
    follows one of two truth vehicles exactly is half the truth (MOTA 0.5, precision 1)."""
    f = np.arange(20)
    box = {"x1": 10.0 + f, "y1": 20.0, "x2": 50.0 + f, "y2": 60.0}
    tr = pd.DataFrame({"frame": f, "t": f * 0.04, "track_id": 1, "class": "car", "score": 1.0,
                       **box, "matched": True})
    provenance.write_parquet(paths.tracks_file("x", "cam1"), tr, {"stage": "30-track-vehicles"})
    truth = pd.concat([pd.DataFrame({"frame": f, "vehicle_id": "v01", **box, "visibility": 1.0}),
                       pd.DataFrame({"frame": f, "vehicle_id": "v02", "x1": 300.0, "y1": 20.0,
                                     "x2": 340.0, "y2": 60.0, "visibility": 1.0})])
    A = {**_artefacts("x"), "truth:cam1": paths.truth_file("x", "cam1")}
    A["truth:cam1"].parent.mkdir(parents=True, exist_ok=True)
    truth.to_csv(A["truth:cam1"], index=False)
    mt = R.mot_table(A, ["cam1"], {"iou": 0.5, "min_visibility": 0.0})
    assert list(mt.index) == ["cam1"]
    assert mt.loc["cam1", "MOTA"] == 0.5 and mt.loc["cam1", "precision"] == 1.0
    assert mt.loc["cam1", "truth boxes"] == 40 and mt.loc["cam1", "misses"] == 20


def test_heading_banner_date_and_readable_numbers():
    md = R.header_markdown("T", "", "", ["cam1"], "abc", synthetic=True, date="2026-12-24")
    assert md.startswith("> **Synthetic crossing.**") and "Report of 2026-12-24." in md
    assert "Synthetic" not in R.header_markdown("T", "", "", ["cam1"], "abc")
    df = pd.DataFrame({"threshold": ["a", "b"], "share above [%]": [12.3456, None],
                       "t test p (mean = thr)": [1.458648e-23, 0.0412],
                       "Wilcoxon p": [np.nan, 0.5], "n": [3, 4]})
    out = R.readable(df, 1)
    assert out["share above [%]"].tolist() == ["12.3", "–"]
    assert out["t test p (mean = thr)"].tolist() == ["< 0.001", "0.041"]
    assert out["Wilcoxon p"].tolist() == ["–", "0.500"] and out["n"].tolist() == ["3", "4"]

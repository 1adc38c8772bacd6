"""Report helpers degrade gracefully when artefacts are absent; the summary CLI."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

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


def test_table_html_shows_every_row_formatted_and_no_nan():
    df = pd.DataFrame({"name": [f"r{i}" for i in range(120)], "x [m]": np.linspace(0, 1, 120),
                       "n": np.arange(120)})
    df.loc[3, "x [m]"] = np.nan
    out = R.table_html(df, 2, formats={"x [m]": 3})
    assert out.count("<tr>") == 121 and "r119" in out and "…" not in out and "..." not in out
    assert "nan" not in out.lower() and R.DASH in out and ">0.008<" in out
    assert '<td class="num">7</td>' in out


def test_section_3_documents_become_tables():
    """validation.json, gnss_alignment.json and smoothing.recommended.yaml as tables with
    units, one sentence each; nothing printed as JSON or a dict repr, no 'nan'."""
    m = {"s": {"rmse": 0.031, "nrmse": 0.0004, "range": 70.0}, "v": {"rmse": 0.02, "nrmse": 0.001},
         "a": {"rmse": 0.05, "nrmse": None}, "pos": {"rmse": 0.04}, "n_samples": 900}
    doc = {"crossing": "x", "study_case": {"yaw_deg": 60, "profile": "braking 4 m/s²"},
           "study": {"s": {"rmse": 0.5, "nrmse": 0.01}, "v": {"rmse": 0.4, "nrmse": 0.02},
                     "a": {"rmse": 0.01, "nrmse": 0.03}},
           "ref_point": "footprint", "smoother": "rts", "smoother_params": {"q": 0.5, "r": 1},
           "evaluation": {"settle_s": 1.0, "note": "from settle_s after first detection"},
           "clips": {"cam1": {"metrics": m,
                              "ref_points": {"footprint": {"metrics": m}, "center": {"metrics": m}},
                              "braking": [{"vehicle_id": "v01", "track_id": 3, "onset_t_true": 4.0,
                                           "mean_decel_est_ms2": 2.9, "mean_decel_true_ms2": 3.0,
                                           "onset_lag_xcorr_s": 0.02, "phase_covered": True}]}},
           "provenance": {"stage": "60"}}
    tabs = R.validation_tables(doc)
    assert len(tabs) == 4 and all(s.strip() for s, _ in tabs)
    err = tabs[1][1].set_index("quantity")
    assert err.loc["speed v", "unit"] == "m/s" and err.loc["speed v", "NRMSE [%]"] == 0.1
    assert err.loc["acceleration a", "better than the study"] == "no"
    assert tabs[3][1]["error [m/s²]"].iloc[0] == pytest.approx(-0.1)
    html = "".join(R.table_html(t, css=False) for _, t in tabs)
    assert "nan" not in html.lower() and "{" not in html and "q = 0.5, r = 1" in html
    gdoc = {"drives": [{"gnss_file": "v01.nmea", "clip": "cam1", "status": "ok", "track_id": 4,
                        "clock_offset": {"offset_s": 2.371, "sigma_s": 0.004},
                        "metrics": {"position": {"rmse": 0.2}, "speed": {"rmse": 0.05, "nrmse": 0.004,
                                                                         "bias": 0.01, "lag_s": 0.0}}},
                       {"gnss_file": "v02.nmea", "clip": "cam1", "status": "no_match",
                        "message": "no track within 3 m"}]}
    g = R.gnss_tables(gdoc)
    assert len(g) == 2 and list(g[0][1]["status"]) == ["ok", "no_match"]
    assert set(g[1][1]["quantity"]) == {"position", "speed"}
    assert R.gnss_tables({"drives": [], "note": "no GNSS log"}) == []
    rec = {"per_smoother": {"savgol": {"params": {"window_s": 0.8, "order": 2}, "score": 2.0,
                                       "s_rmse": 0.1, "v_rmse": None},
                            "rts": {"params": {"q": 0.5}, "score": 1.0, "s_rmse": 0.05}},
           "trajectory": {"smoother": "rts", "rts": {"q": 0.5}}, "score_weights": {"v": 1.0}}
    s = R.smoothing_tables(rec)
    assert s[0][1]["smoother"].tolist() == ["rts (recommended)", "savgol"]
    assert s[1][1].set_index("params key").loc["trajectory.rts", "value"] == "q = 0.5"
    assert "nan" not in R.table_html(s[0][1]).lower()


def test_calibration_summary_has_units_and_the_leave_one_out_error(data_root):
    cal = {"method": "ml", "rms_m": 0.028, "rms_px": 0.42, "loo_rms_m": 0.045,
           "world_frame": {"kind": "enu"}, "image_size": [1280, 720],
           "methods": {"ml": {"H": [[1, 0, 0]], "rms_m": 0.028, "loo_rms_m": 0.045},
                       "dlt": {"rms_m": 0.027, "loo_rms_m": 0.044}},
           "residuals": [{"point_id": "P01", "u": 67.9, "v": 115.2, "x": -52.0, "y": 5.0,
                          "err_m": 0.023, "err_px": 0.17}],
           "loo": [{"point_id": "P01", "err_m": 0.046}]}
    f = paths.calibration_file("x")
    provenance.write_json(f, cal)
    c = R.calibration_summary(f)
    assert c["methods"]["method"].tolist() == ["ml (selected)", "dlt"]
    assert "leave-one-out RMS [m]" in c["methods"].columns and "H" not in c["methods"].columns
    assert c["residuals"].loc[0, "leave-one-out error [m]"] == 0.046
    assert list(c["residuals"].columns[:3]) == ["point", "u [px]", "v [px]"]
    note = dict(c["headline"].values)["uncertainty scaled to the residuals"]
    assert note == "–"
    cal["uncertainty"] = {"variance_test": {"dof": 2, "chi2": 38.1, "p_value": 5e-9,
                                            "scale": 4.37, "scaled": True, "rule": "chi2"}}
    provenance.write_json(f, cal)
    note = dict(R.calibration_summary(f)["headline"].values)["uncertainty scaled to the residuals"]
    assert note.startswith("yes: the residuals are 4.4 x") and "p < 0.001" in note


def test_gnss_tables_of_a_real_alignment(tmp_path):
    """The GNSS tables read the keys lib.gnss writes (a simulated drive with a 2.37 s clock
    offset): the offset found, and every quantity's errors with its unit."""
    from lib import gnss
    from tests.test_gnss import FRAME, T0, _params, scene

    kin, text = scene()
    p = tmp_path / "car0.nmea"
    p.write_text(text)
    d = gnss.align_drive(p, kin, FRAME, _params(), clip="cam1",
                         t_ref_utc=gnss.parse_utc(gnss.utc_iso(T0)))
    tabs = R.gnss_tables({"drives": [gnss.jsonable(d)]})
    drives, errors = tabs[0][1], tabs[1][1]
    assert drives.loc[0, "status"] == "ok" and drives.loc[0, "track"] == 100
    assert abs(drives.loc[0, "clock offset [s]"] - 2.37) < 0.02
    assert errors["quantity"].tolist() == ["position", "distance", "speed", "acceleration"]
    assert errors.set_index("quantity").loc["speed", "unit"] == "m/s"
    assert "nan" not in R.table_html(errors, css=False).lower()


def test_report_declares_what_the_event_thumbnails_read():
    """Stage 90 reads every clip's video (and frame times), tracks and kinematics for the
    event thumbnails, so Snakemake reruns the report when one changes."""
    from lib import params, stages

    P = params.load(paths.params_file("demo"))
    ins = stages.inputs("90-report", "demo", None, P)
    assert ins["video"] == [paths.video_file("demo", c) for c in P["clips"]]
    assert ins["timestamps"] == [paths.timestamps_file("demo", c) for c in P["clips"]]
    assert ins["tracks"] == [paths.tracks_file("demo", c) for c in P["clips"]]
    assert ins["kinematics"] == [paths.kinematics_file("demo", c) for c in P["clips"]]


def test_integer_rows_and_wrapped_columns():
    t = pd.DataFrame({"quantity": ["number of stops n", "mean"], "study": [30.0, -2.89]})
    out = R.readable(R.integer_rows(t, t["quantity"].str.startswith("number")), 3)
    assert out["study"].tolist() == ["30", "-2.890"]
    v = pd.DataFrame({"package": list("abcdefg"), "version": ["1"] * 7})
    w = R.wrap_columns(v, 3)
    assert w.shape == (3, 6) and w.iloc[0].tolist() == ["a", "1", "d", "1", "g", "1"]
    assert w.iloc[2].tolist()[-2:] == ["", ""]

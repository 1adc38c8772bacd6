"""Event thumbnails (lib.thumbnails) and the report's per-event table (lib.report)."""
from __future__ import annotations

from fractions import Fraction

import cv2
import numpy as np
import pandas as pd
import pytest

from lib import report as R
from lib import thumbnails as T
from lib import video


def _is(img: np.ndarray, bgr, tol: int = 60) -> np.ndarray:
    return (np.abs(img.astype(int) - np.array(bgr)) <= tol).all(axis=-1)


def test_thumbnail_draws_the_box_where_it_is():
    """On a grey frame with a known box, the yellow outline of the thumbnail lies on the box's
    edges mapped by the returned (x0, y0, scale), and nowhere else; the path is magenta."""
    frame = np.full((360, 480, 3), 128, np.uint8)
    box = (200.0, 150.0, 260.0, 190.0)
    path = np.array([[230.0, 190.0], [250.0, 195.0], [270.0, 200.0]])
    img, (x0, y0, s) = T.thumbnail(frame, box, path, width_px=200)
    assert img.shape == (150, 200, 3)
    u1, v1, u2, v2 = (box[0] - x0) * s, (box[1] - y0) * s, (box[2] - x0) * s, (box[3] - y0) * s
    assert 0 < u1 < u2 < 200 and 0 < v1 < v2 < 150
    yellow = _is(img, T.BOX_BGR)
    vv, uu = np.nonzero(yellow)
    assert len(uu) > 2 * ((u2 - u1) + (v2 - v1))  # an outline of 2 px lines
    on_edge = (np.minimum.reduce([np.abs(uu - u1), np.abs(uu - u2)]) <= 2.5) & \
        (vv >= v1 - 2.5) & (vv <= v2 + 2.5) | \
        (np.minimum.reduce([np.abs(vv - v1), np.abs(vv - v2)]) <= 2.5) & \
        (uu >= u1 - 2.5) & (uu <= u2 + 2.5)
    assert on_edge.mean() > 0.97
    # the top edge is drawn along its whole length
    top = yellow[int(round(v1)) - 1:int(round(v1)) + 2, int(u1) + 2:int(u2) - 2].any(axis=0)
    assert top.all()
    # the path: magenta pixels near its mapped end point (the standstill dot)
    end = (path[-1] - (x0, y0)) * s
    mag = _is(img, T.PATH_BGR)
    ys, xs = np.nonzero(mag)
    assert len(xs) and np.hypot(xs - end[0], ys - end[1]).min() <= 2
    # the window is 4:3 around box and path, context (3) x the box's larger side wide
    assert 200 / s == pytest.approx(3.0 * 60, abs=1.0)
    # a long path widens the window at most to max_context x, and the box stays inside
    far = np.array([[230.0, 190.0], [900.0, 300.0]])
    x0, y0, w, h = T.crop_window(box, far)
    assert w == pytest.approx(4.0 * 60) and h == pytest.approx(w * 3 / 4)
    assert x0 <= box[0] and x0 + w >= box[2] and y0 <= box[1] and y0 + h >= box[3]
    assert x0 + w / 2 > (box[0] + box[2]) / 2   # shifted towards where the path goes


def test_thumbnail_at_the_image_border_is_padded():
    frame = np.full((120, 160, 3), 200, np.uint8)
    img, (x0, y0, s) = T.thumbnail(frame, (0.0, 0.0, 40.0, 30.0), None, width_px=160)
    assert img.shape == (120, 160, 3) and x0 < 0 and y0 < 0
    assert (img[2, 2] == 96).all()   # outside the frame: grey padding


def _vehicle_scene():
    """Two tracker ids (3 then 9) of one vehicle driving right at 2 px/frame and a second
    vehicle (id 7) standing 100 px below; the kinematics joined 3 and 9 into track 3.
    World = pixels / 10 (m)."""
    f = np.arange(20)
    u = 60.0 + 2 * f
    a = pd.DataFrame({"frame": f, "t": f * 0.1, "track_id": np.where(f < 10, 3, 9),
                      "class": "car", "score": 1.0, "x1": u - 15, "y1": 80.0, "x2": u + 15,
                      "y2": 100.0, "matched": True, "split": False, "edges": 15})
    b = a.assign(track_id=7, x1=100.0, y1=180.0, x2=130.0, y2=200.0)
    tracks = pd.concat([a, b], ignore_index=True)
    kin = pd.DataFrame({"track_id": 3, "t": f * 0.1, "frame": f, "segment": 0,
                        "x_raw": u / 10, "y_raw": 95.0 / 10})
    cal = {"H_world_to_image": [[10.0, 0, 0], [0, 10.0, 0], [0, 0, 1.0]]}
    ev = pd.DataFrame([{"event_id": "cam1-001", "clip": "cam1", "track_id": 3,
                        "t_onset_s": 0.2, "t_stop_s": 1.7, "frame_onset": 2, "frame_stop": 17}])
    return tracks, kin, cal, ev


def test_event_boxes_follow_the_vehicle_across_tracker_ids():
    tracks, kin, cal, ev = _vehicle_scene()
    e = ev.iloc[0]
    rows = T.event_boxes(e, tracks, kin, cal)
    assert rows["frame"].tolist() == list(range(2, 18))
    assert set(rows["track_id"]) == {3, 9}           # both tracker ids, never the other car
    assert (rows[rows["frame"] >= 10]["track_id"] == 9).all()
    # without kinematics: the tracker rows of the event's id only
    own = T.event_boxes(e, tracks)
    assert own["frame"].tolist() == list(range(2, 10)) and set(own["track_id"]) == {3}


def test_event_thumbnails_from_a_video(tmp_path):
    """End to end: a tiny clip, the tracks and kinematics of the scene above; the thumbnail of
    the event (PNG) shows the yellow box where the onset box maps to."""
    tracks, kin, cal, ev = _vehicle_scene()
    frames = []
    for i in range(20):
        img = np.full((240, 320, 3), 60, np.uint8)
        u = int(60 + 2 * i)
        img[80:100, u - 15:u + 15] = (200, 200, 200)
        frames.append(img)
    vid = video.write_video(tmp_path / "cam1.mp4", frames, np.arange(20) * 0.1,
                            time_base=Fraction(1, 1000))
    th = T.event_thumbnails(ev, {"cam1": tracks}, {"cam1": vid}, {"cam1": kin}, cal,
                            width_px=160, fmt="png")
    assert set(th) == {"cam1-001"} and th["cam1-001"][:4] == b"\x89PNG"
    img = cv2.imdecode(np.frombuffer(th["cam1-001"], np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (120, 160, 3)
    # the window: around the onset box (frame 2: x 49..79, y 80..100) and the path to frame 17
    box = tracks[(tracks.frame == 2) & (tracks.track_id == 3)][["x1", "y1", "x2", "y2"]]
    box = box.to_numpy(float)[0]
    rows = T.event_boxes(ev.iloc[0], tracks, kin, cal)
    path = np.column_stack([(rows.x1 + rows.x2) / 2, rows.y2])
    x0, y0, w, h = T.crop_window(box, path)
    s = 160 / round(w)
    yellow = _is(img, T.BOX_BGR)
    u1 = (box[0] - np.floor(x0)) * s
    v1 = (box[1] - np.floor(y0)) * s
    assert yellow[int(round(v1)), int(u1) + 3:int(u1) + 8].any()
    # a cap: no thumbnail beyond max_events; a clip without video: none
    assert T.event_thumbnails(ev, {"cam1": tracks}, {"cam1": vid}, max_events=0) == {}
    assert T.event_thumbnails(ev, {"cam1": tracks}, {"cam1": tmp_path / "no.mp4"}) == {}
    jpg = T.event_thumbnails(ev, {"cam1": tracks}, {"cam1": vid}, {"cam1": kin}, cal,
                             width_px=200)
    assert jpg["cam1-001"][:2] == b"\xff\xd8" and len(jpg["cam1-001"]) < 30_000


def _events(intervals: bool) -> pd.DataFrame:
    ev = pd.DataFrame({"event_id": ["cam1-001", "cam1-002"], "clip": "cam1", "track_id": [3, 12],
                       "t_onset_s": [4.1234, 20.5], "frame_onset": [103, -1],
                       "v0_ms": [13.8889, 11.0], "mean_decel_ms2": [2.8412, np.nan],
                       "mfdd_decel_ms2": [3.1049, 3.3], "braking_distance_m": [33.96, 20.123],
                       "duration_s": [4.8842, 3.33]})
    if intervals:
        for c, d in {"v0_ms": 0.1, "mean_decel_ms2": 0.05, "mfdd_decel_ms2": 0.07,
                     "braking_distance_m": 0.4, "duration_s": 0.06}.items():
            ev[f"{c}_lo"], ev[f"{c}_hi"] = ev[c] - d, ev[c] + d
        ev.loc[1, "duration_s_lo"] = np.nan  # an interval that could not be computed
    return ev


def test_event_table_with_intervals():
    ev = _events(True)
    assert all(R.has_intervals(ev)[c] for c in ("v0_ms", "mean_decel_ms2", "duration_s"))
    tab = R.event_rows(ev)
    assert tab.loc[0, "v0 [km/h]"] == "50.0 (49.6–50.4)"
    assert tab.loc[0, "mean deceleration [m/s²]"] == "2.84 (2.79–2.89)"
    assert tab.loc[0, "braking distance [m]"] == "34.0 (33.6–34.4)"
    assert tab.loc[1, "mean deceleration [m/s²]"] == R.DASH     # NaN value: a dash, no interval
    assert tab.loc[1, "duration [s]"] == "3.33"                  # half an interval: the value
    assert tab.loc[1, "onset frame"] == R.DASH and tab.loc[0, "onset frame"] == "103"
    out = R.event_table_html(ev, {"cam1-001": b"\xff\xd8jpeg"})
    assert 'id="events"' in out and out.count("data:image/jpeg;base64,") == 1
    assert "(49.6–50.4)" in out and "nan" not in out.lower().replace("nanosecond", "")


def test_event_table_without_intervals():
    ev = _events(False)
    assert not any(R.has_intervals(ev).values())
    tab = R.event_rows(ev)
    assert tab.loc[0, "v0 [km/h]"] == "50.0" and tab.loc[0, "MFDD [m/s²]"] == "3.10"
    assert tab.loc[0, "onset t [s]"] == "4.12" and tab.loc[0, "duration [s]"] == "4.88"
    out = R.event_table_html(ev, thumbnails=None)
    assert "<img" not in out and "vehicle at onset" not in out
    assert "nan" not in out.lower() and "(" not in R.event_rows(ev).iloc[:, 4:].to_string()
    # a table with a thumbnail column: events without a picture show a dash
    out = R.event_table_html(ev, {})
    assert "vehicle at onset" in out and out.count('class="wb-none"') == 2

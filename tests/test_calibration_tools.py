"""The calibration stage's figures and the control-point picker (the logic behind notebooks 01
and 10), without a screen."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from lib import calibration as C  # noqa: E402
from lib.calibration import plots as CP  # noqa: E402
from lib.calibration import PointPicker  # noqa: E402

# a camera 10 m above the road looking down the road: world (x, y) m -> pixel (u, v)
K = np.array([[900.0, 0, 640], [0, 900.0, 360], [0, 0, 1]])
TILT = np.radians(20.0)
R = np.array([[1, 0, 0], [0, -np.sin(TILT), -np.cos(TILT)], [0, np.cos(TILT), -np.sin(TILT)]])
T = -R @ np.array([0.0, -20.0, 10.0])


def _project(xy):
    X = np.column_stack([xy, np.zeros(len(xy))])
    c = (K @ (R @ X.T + T[:, None])).T
    return c[:, :2] / c[:, 2:]


def _points():
    xy = np.array([[-6, 5], [6, 5], [-6, 25], [6, 25], [0, 15], [-3, 40], [4, 35]], float)
    uv = _project(xy)
    return pd.DataFrame({"point_id": [f"P{i}" for i in range(len(xy))], "u": uv[:, 0],
                         "v": uv[:, 1], "x": xy[:, 0], "y": xy[:, 1]})


def _calibration(pts):
    return C.fit(C.validate_points(pts, {"calibration": {"n_monte_carlo": 40}}),
                 C.section({"n_monte_carlo": 40, "image_size": [1280, 720]}))


def test_the_camera_fixture_sees_the_points():
    uv = _points()[["u", "v"]].to_numpy()
    assert ((uv >= 0) & (uv <= [1280, 720])).all()


def test_uncertainty_grid_is_small_inside_the_hull_and_grows_outside():
    pts = _points()
    cal = _calibration(pts)
    G = CP.uncertainty_grid(cal, (1280, 720), 80)
    assert G["uv"].shape == (9 * 16, 2) and G["sigma_m"].shape == (9 * 16,)
    inside = G["inside"] & np.isfinite(G["sigma_m"])
    outside = ~G["inside"] & np.isfinite(G["sigma_m"])
    assert inside.sum() >= 5 and outside.sum() >= 5
    assert np.nanmedian(G["sigma_m"][inside]) < np.nanmedian(G["sigma_m"][outside])
    # the horizon is at v = 360 - 900 tan(20 deg) = 32.4 px: every grid row (v >= 40) is road
    assert G["ok"].all()


def test_figures_draw_on_a_blank_canvas_without_a_video():
    pts = _points()
    cal = _calibration(pts)
    frame, note = CP.preview_frame(cal, None, 0.0, pts)
    assert frame.shape == (720, 1280, 3) and "blank canvas" in note
    fig, axs = plt.subplots(1, 3)
    CP.plot_points(axs[0], frame, cal, pts, note)
    CP.plot_grid(axs[1], frame, cal, pts, step_m=5.0)
    U = CP.plot_uncertainty(axs[2], frame, cal, step_px=80)
    assert len(axs[0].lines) == 3 + len(pts)  # hull, clicked, reprojected, one residual each
    assert len(axs[1].lines) > 10
    assert U["scale"] > 1 and len(axs[2].patches) == int((U["inside"] & U["ok"]).sum())
    bird, extent = C.birdseye(cal, frame, px_per_m=5.0)
    fig2, ax = plt.subplots()
    CP.plot_birdseye(ax, bird, extent, cal, pts, px_per_m=5.0)
    xy_click = ax.lines[1].get_xydata()
    assert np.allclose(xy_click, pts[["x", "y"]].to_numpy(), atol=1e-3)  # exact clicks
    plt.close("all")


def test_picker_adds_removes_validates_and_saves(tmp_path):
    pts = _points()
    frame = np.zeros((720, 1280, 3), np.uint8)
    target = tmp_path / "points.picked.csv"
    pk = PointPicker(frame, "xy", {"calibration": {}}, target, existing=pts.head(3))
    assert [r["point_id"] for r in pk.rows] == ["P0", "P1", "P2"]
    assert pk.next_id() == "P4"  # first free id after the 3 points
    pk.add(10.0, 20.0)
    assert pk.rows[-1] == {"point_id": "P4", "u": 10.0, "v": 20.0, "x": "", "y": ""}
    pk.remove_nearest(11.0, 19.0)
    assert len(pk.rows) == 3
    assert pk.validate().startswith("NOT VALID")  # 3 points are too few for a homography
    for _, r in pts.iloc[3:].iterrows():
        pk.add(r.u, r.v)
        pk.rows[-1].update(x=str(r.x), y=str(r.y))
    assert pk.validate().startswith("OK: 7 points")
    assert pk.save(overwrite=False) == f"saved {target}"
    back = pd.read_csv(target)
    assert len(back) == 7 and np.allclose(back[["x", "y"]].to_numpy(float),
                                          pts[["x", "y"]].to_numpy())
    assert pk.save(overwrite=False).startswith("NOT SAVED")  # exists: needs overwrite

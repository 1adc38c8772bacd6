"""benchmarks/brnocompspeed.py: the data set's protocol pieces, and a run on one real video."""
from __future__ import annotations

import sys

import numpy as np
import pandas as pd
import pytest

from lib import params, paths
from tests.conftest import require_shared

sys.path.insert(0, str(paths.ROOT / "benchmarks"))
import brnocompspeed as B  # noqa: E402


def test_gate_crossing_lane_and_speeds():
    t = np.array([0.0, 1.0, 2.0])
    xy = np.array([[5.0, 8.0], [5.0, 12.0], [5.0, 16.0]])
    when, k = B.crossing(t, xy, np.array([0.0, 1.0, -10.0]))        # the line y = 10
    assert when == pytest.approx(0.5) and k == 0
    assert B.crossing(t, xy, np.array([0.0, 1.0, -30.0])) is None   # never reached
    lanes = [np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.0, -10.0]), np.array([1.0, 0.0, -20.0])]
    assert B.lane_of(lanes, np.array([5.0, 0.0])) == 0
    assert B.lane_of(lanes, np.array([15.0, 0.0])) == 1
    assert B.lane_of(lanes, np.array([25.0, 0.0])) is None
    kin = pd.DataFrame({"t": [0.0, 0.5, 1.0], "v": [10.0, 15.0, 20.0]})
    assert B.zone_speed(kin, 0.25, 0.75) == pytest.approx(15.0)     # time average of v
    assert np.isnan(B.zone_speed(kin, -0.5, 0.75))                   # outside the kinematics
    # lost inside the zone: the average over the covered part when it is large enough
    assert B.zone_speed(kin, 0.25, 1.25, 0.5) == pytest.approx(16.25)   # over [0.25, 1]
    assert np.isnan(B.zone_speed(kin, 0.25, 1.25, 0.8))
    tt = np.arange(12) * 0.04
    assert B.baseline_speed(tt, np.column_stack([2.0 * tt, 0 * tt])) == pytest.approx(2.0)
    assert np.isnan(B.baseline_speed(tt[:5], np.zeros((5, 2))))


def test_session0_left_every_matched_car_scored_or_named():
    d = require_shared("brnocompspeed", "session0_left")
    P = params.validate({"crossing": "brno"})
    r = B.evaluate_video(d, P, "track")
    df = r["table"]
    assert r["n_matched"] == len(df) >= 80
    scored = np.isfinite(df.speed_kmh)
    assert (scored | df.reason.notna()).all()                        # no car vanishes
    err = (df.speed_kmh - df.gt_speed_kmh)[scored].abs()
    assert err.median() < 1.0                                        # km/h, LiDAR-gated truth

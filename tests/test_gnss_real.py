"""Real data: comma2k19 Example_1 segment (u-blox GNSS ~10 Hz, fused pose, CAN).

GNSS lat/lon -> local ENU (pyproj) -> smoothing (lib.smoothing spline) -> speed and tangential
acceleration, against the fused pose speed |frame_velocities| and its derivative, excluding 2 s
at each end. Skips with a reason when ../shared/data is absent."""
from __future__ import annotations

import pytest

from lib import gnss
from lib.paths import ROOT

FOLDER = ROOT.parent / "shared" / "data" / "gnss" / "comma2k19-example1"


@pytest.fixture(scope="module")
def folder():
    if not (FOLDER / "processed_log" / "GNSS" / "live_gnss_ublox" / "value").is_file():
        pytest.skip(f"real third-party data not present at {FOLDER} (see shared/data/README.md)")
    return FOLDER


def test_fix_time_base_meets_pose_targets(folder):
    r = gnss.comma2k19_check(folder)
    # the GPS-time <-> boot-clock relation of the pose is a constant
    assert r["boot_to_utc_offset_ptp_s"] < 1e-5
    assert 8 < r["gnss_rate_hz"] < 12
    assert r["speed_rmse_vs_pose_ms"] <= 0.10
    assert r["acc_rmse_vs_pose_savgol_ms2"] <= 0.10
    # CAN speed: reported, a scale within a few percent of GNSS
    assert 0.95 < r["can_scale_vs_gnss"] < 1.05
    assert r["speed_rmse_vs_can_ms"] < 0.5
    # the logger receives a fix ~0.2 s after its measurement time
    assert 0.1 < r["arrival_minus_fix_s"]["median"] < 0.3


def test_arrival_time_base_is_worse(folder):
    fix = gnss.comma2k19_check(folder)
    arr = gnss.comma2k19_check(folder, time_base="arrival")
    assert arr["acc_rmse_vs_pose_savgol_ms2"] > 2 * fix["acc_rmse_vs_pose_savgol_ms2"]
    assert arr["speed_rmse_vs_pose_ms"] > fix["speed_rmse_vs_pose_ms"]

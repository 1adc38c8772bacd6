"""lib.geodesy: WGS84 / projected CRS <-> local frame."""
from __future__ import annotations

import numpy as np
import pytest
from pyproj import Transformer

from lib.geodesy import GeodesyError, LocalFrame

PARDUBICE = (50.03, 15.77, 220.0)
# metres per degree at 50 N (WGS84): latitude ~111 213 m, longitude ~71 696 m
M_PER_DEG_LAT = 111_213.0
M_PER_DEG_LON = 71_696.0


def _offsets(rng, n=200, r=1000.0):
    return rng.uniform(-r, r, n), rng.uniform(-r, r, n), rng.uniform(-20, 20, n)


def test_enu_round_trip_pardubice_below_1mm():
    f = LocalFrame.enu(*PARDUBICE)
    rng = np.random.default_rng(1)
    lat = PARDUBICE[0] + rng.uniform(-0.01, 0.01, 200)
    lon = PARDUBICE[1] + rng.uniform(-0.015, 0.015, 200)
    h = PARDUBICE[2] + rng.uniform(-10, 10, 200)
    x, y, z = f.from_wgs84(lat, lon, h)
    assert np.abs(x).max() > 500 and np.abs(y).max() > 500      # really ~1 km away
    lat2, lon2, h2 = f.to_wgs84(x, y, z)
    err_m = np.hypot((lat2 - lat) * M_PER_DEG_LAT, (lon2 - lon) * M_PER_DEG_LON)
    assert err_m.max() < 1e-3
    assert np.abs(h2 - h).max() < 1e-3
    # and local -> WGS84 -> local
    xs, ys, zs = _offsets(rng)
    la, lo, hh = f.to_wgs84(xs, ys, zs)
    x3, y3, z3 = f.from_wgs84(la, lo, hh)
    assert np.abs(np.r_[x3 - xs, y3 - ys, z3 - zs]).max() < 1e-3


def _ecef(lat, lon, h):
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    la, lo = np.radians(lat), np.radians(lon)
    N = a / np.sqrt(1 - e2 * np.sin(la) ** 2)
    return np.stack([(N + h) * np.cos(la) * np.cos(lo), (N + h) * np.cos(la) * np.sin(lo),
                     (N * (1 - e2) + h) * np.sin(la)], -1)


def test_enu_matches_independent_ecef_formula():
    lat0, lon0, h0 = PARDUBICE
    f = LocalFrame.enu(lat0, lon0, h0)
    lat = np.array([50.031, 50.025, 50.0345])
    lon = np.array([15.772, 15.765, 15.7801])
    h = np.array([221.0, 219.5, 230.0])
    x, y, z = f.from_wgs84(lat, lon, h)
    d = _ecef(lat, lon, h) - _ecef(lat0, lon0, h0)
    la, lo = np.radians(lat0), np.radians(lon0)
    Rm = np.array([[-np.sin(lo), np.cos(lo), 0],
                   [-np.sin(la) * np.cos(lo), -np.sin(la) * np.sin(lo), np.cos(la)],
                   [np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)]])
    enu = d @ Rm.T
    assert np.abs(enu - np.column_stack([x, y, z])).max() < 1e-3
    # origin maps to zero; north is +y, east is +x
    x0, y0, z0 = f.from_wgs84(lat0, lon0, h0)
    assert abs(float(x0)) < 1e-6 and abs(float(y0)) < 1e-6 and abs(float(z0)) < 1e-6
    xn, yn, _ = f.from_wgs84(lat0 + 0.001, lon0, h0)
    xe, ye, _ = f.from_wgs84(lat0, lon0 + 0.001, h0)
    assert yn > 100 and abs(xn) < 1e-3 and xe > 70 and abs(ye) < 0.01


def test_sjtsk_point_consistent_with_pyproj():
    # a point near Pardubice; the frame origin a round S-JTSK coordinate nearby
    lat, lon = 50.0341, 15.7733
    t = Transformer.from_crs("EPSG:4326", "EPSG:5514", always_xy=True)
    e_ref, n_ref = t.transform(lon, lat)
    # S-JTSK Krovak East-North: both negative in Czechia; Pardubice ~ (-648 km, -1062 km)
    assert -660_000 < e_ref < -635_000 and -1_075_000 < n_ref < -1_050_000
    f = LocalFrame.projected("EPSG:5514", -647_800.0, -1_061_200.0)
    x, y, _ = f.from_wgs84(lat, lon)
    assert abs(float(x) - (e_ref + 647_800.0)) < 1e-6
    assert abs(float(y) - (n_ref + 1_061_200.0)) < 1e-6
    # back to WGS84: the S-JTSK <-> WGS84 datum shift is a 2-D operation (Helmert through
    # ECEF at height 0 on either ellipsoid), so its forward and inverse differ by ~1.2 mm
    # here; far below the ~1 m accuracy of the Helmert parameters themselves
    la, lo, _ = f.to_wgs84(x, y)
    assert abs(float(la) - lat) * M_PER_DEG_LAT < 5e-3
    assert abs(float(lo) - lon) * M_PER_DEG_LON < 5e-3
    e, n = f.to_projected(x, y)
    assert abs(float(e) - e_ref) < 1e-6 and abs(float(n) - n_ref) < 1e-6
    # pyproj's inverse of the reference point agrees with the frame's inverse
    lo2, la2 = t.transform(e_ref, n_ref, direction="INVERSE")
    assert abs(la2 - float(la)) * M_PER_DEG_LAT < 1e-6 and abs(lo2 - float(lo)) < 1e-9


def test_sjtsk_into_enu_frame_and_utm():
    lat, lon = 50.0341, 15.7733
    f = LocalFrame.enu(50.034, 15.773, 0.0)
    e, n = Transformer.from_crs("EPSG:4326", "EPSG:5514", always_xy=True).transform(lon, lat)
    x, y = f.from_projected(e, n, "EPSG:5514")
    x2, y2, _ = f.from_wgs84(lat, lon)
    # 5514 -> WGS84 is the inverse 2-D datum shift (see above): ~1 mm from the forward one
    assert abs(float(x) - float(x2)) < 5e-3 and abs(float(y) - float(y2)) < 5e-3
    lo_ref, la_ref = Transformer.from_crs("EPSG:5514", "EPSG:4326",
                                          always_xy=True).transform(e, n)
    x3, y3, _ = f.from_wgs84(la_ref, lo_ref)
    assert abs(float(x) - float(x3)) < 1e-6 and abs(float(y) - float(y3)) < 1e-6
    e2, n2 = f.to_projected(x, y, "EPSG:5514")
    assert abs(float(e2) - e) < 5e-3 and abs(float(n2) - n) < 5e-3
    # UTM 33N frame
    u = LocalFrame.projected("EPSG:32633", 555_000.0, 5_542_000.0)
    xu, yu, _ = u.from_wgs84(lat, lon)
    eu, nu = Transformer.from_crs("EPSG:4326", "EPSG:32633", always_xy=True).transform(lon, lat)
    assert abs(float(xu) - (eu - 555_000.0)) < 1e-6 and abs(float(yu) - (nu - 5_542_000.0)) < 1e-6


def test_frame_dict_round_trip_and_errors():
    for f in (LocalFrame(), LocalFrame.enu(*PARDUBICE),
              LocalFrame.projected("EPSG:5514", -647_800, -1_061_200)):
        g = LocalFrame.from_dict(f.to_dict())
        assert g == f
    assert LocalFrame.from_dict(None).kind == "local"
    with pytest.raises(GeodesyError, match="kind"):
        LocalFrame("utm")
    with pytest.raises(GeodesyError, match="origin.lat"):
        LocalFrame("enu", {"lon": 15.0})
    with pytest.raises(GeodesyError, match="crs"):
        LocalFrame("projected", {"e": 0, "n": 0})
    with pytest.raises(GeodesyError, match="not a projected CRS"):
        LocalFrame.projected("EPSG:4326", 0, 0)
    with pytest.raises(GeodesyError, match="local"):
        LocalFrame().from_wgs84(50.0, 15.0)

"""Geodesy: WGS84 <-> plant-local ENU round trip and the NED/ENU helpers at the vehicle edge."""

import numpy as np
import pytest
from pyproj import Geod

from inspector.geo import (LocalFrame, enu_to_ned, ned_to_enu, wrap_angle_deg, wrap_angle_rad,
                           yaw_ned_deg_to_enu_rad)

PRAGUE = (14.4170, 50.0960, 300.0)
WGS84_A_M = 6378137.0


def test_origin_maps_to_zero():
    f = LocalFrame(*PRAGUE)
    assert np.abs(f.to_enu(*PRAGUE)).max() < 1e-6


@pytest.mark.parametrize("origin", [PRAGUE, (-70.6, -33.4, 600.0), (151.2, 78.2, -20.0)])
def test_round_trip_below_1_mm_within_2_km(origin):
    rng = np.random.default_rng(7)
    f = LocalFrame(*origin)
    r = 2000.0 * np.sqrt(rng.uniform(0, 1, 2000))
    a = rng.uniform(0, 2 * np.pi, 2000)
    enu = np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-100, 500, 2000)], axis=1)
    lon, lat, h = f.to_geodetic(enu)
    back = f.to_enu(lon, lat, h)
    assert np.abs(back - enu).max() < 1e-3
    # and geodetic -> ENU -> geodetic
    lon2, lat2, h2 = f.to_geodetic(f.to_enu(lon, lat, h))
    assert np.abs(lon2 - lon).max() < 1e-9 and np.abs(lat2 - lat).max() < 1e-9 and np.abs(h2 - h).max() < 1e-3


def test_enu_axes_match_geodesic_offsets():
    """1 km due east / north on the ellipsoid (pyproj.Geod, independent of the ECEF path)."""
    f = LocalFrame(*PRAGUE)
    g = Geod(ellps="WGS84")
    lon_e, lat_e, _ = g.fwd(PRAGUE[0], PRAGUE[1], 90.0, 1000.0)
    lon_n, lat_n, _ = g.fwd(PRAGUE[0], PRAGUE[1], 0.0, 1000.0)
    e = f.to_enu(lon_e, lat_e, PRAGUE[2])
    n = f.to_enu(lon_n, lat_n, PRAGUE[2])
    # Geod distances are on the ellipsoid surface; at height h they scale by (1 + h/R) (+4.7 cm
    # here). Chord vs arc differ by ~d^3/(24 R^2) < 1 mm; the surface drops ~d^2/(2R) ~ 8 cm.
    scale = 1.0 + PRAGUE[2] / WGS84_A_M
    assert e[0] == pytest.approx(1000.0 * scale, abs=0.01) and abs(e[1]) < 0.05
    assert n[1] == pytest.approx(1000.0 * scale, abs=0.01) and abs(n[0]) < 1e-3
    for p in (e, n):
        assert p[2] == pytest.approx(-1000.0 ** 2 / (2 * WGS84_A_M), abs=0.01)
    up = f.to_enu(PRAGUE[0], PRAGUE[1], PRAGUE[2] + 25.0)
    assert np.allclose(up, [0, 0, 25.0], atol=1e-6)


def test_bad_origin_rejected():
    with pytest.raises(ValueError):
        LocalFrame(200.0, 50.0, 0.0)


def test_ned_enu_swap():
    v_ned = np.array([[1.0, 2.0, 3.0], [-4.0, 0.5, -2.0]])
    v_enu = ned_to_enu(v_ned)
    assert np.allclose(v_enu, [[2.0, 1.0, -3.0], [0.5, -4.0, 2.0]])
    assert np.allclose(enu_to_ned(v_enu), v_ned)
    assert np.allclose(ned_to_enu([0.0, 0.0, -10.0]), [0.0, 0.0, 10.0])  # climbing = up


def test_yaw_and_wrap():
    assert yaw_ned_deg_to_enu_rad(0.0) == pytest.approx(np.pi / 2)  # north
    assert yaw_ned_deg_to_enu_rad(90.0) == pytest.approx(0.0)  # east
    assert float(wrap_angle_rad(yaw_ned_deg_to_enu_rad(225.0))) == pytest.approx(-3 * np.pi / 4)  # south-west
    assert float(wrap_angle_deg(350.0)) == pytest.approx(-10.0)
    assert float(wrap_angle_deg(-190.0)) == pytest.approx(170.0)
    assert float(wrap_angle_rad(3 * np.pi / 2)) == pytest.approx(-np.pi / 2)


def test_wrap_bounds_are_half_open_as_documented():
    assert float(wrap_angle_deg(180.0)) == 180.0 and float(wrap_angle_deg(-180.0)) == 180.0
    assert float(wrap_angle_rad(np.pi)) == pytest.approx(np.pi) and float(wrap_angle_rad(-np.pi)) == pytest.approx(np.pi)
    a = np.linspace(-1000, 1000, 2001)
    w = wrap_angle_deg(a)
    assert (w > -180).all() and (w <= 180).all()
    assert np.allclose(np.cos(np.radians(w)), np.cos(np.radians(a)))

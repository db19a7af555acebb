"""Sun model: pysolar wiring, specular/shadow directions, clear-sky irradiance, time windows."""

from __future__ import annotations

import math
from datetime import datetime, timedelta, timezone

import numpy as np
import pytest

from inspector.errors import PlanningError
from inspector.mission.sun import (
    TimeWindow,
    angle_between_deg,
    intersect_windows,
    nearest_window,
    plane_irradiance_w_m2,
    shadow_direction,
    specular_direction,
    sun_direction_enu,
    sun_position,
    time_windows,
)
from inspector.plant import LayoutSpec, generate_layout

LON, LAT = 14.4012, 50.1034  # near Prague, like the missions' plants
CEST = timezone(timedelta(hours=2))


def solar_noon(lon: float, lat: float, day: datetime) -> datetime:
    """Bisection for the time the Sun crosses azimuth 180 (due south) between 10 and 13 UTC."""
    lo = day.replace(hour=10, minute=0, tzinfo=timezone.utc)
    hi = day.replace(hour=13, minute=0, tzinfo=timezone.utc)
    assert sun_position(lon, lat, lo).azimuth_deg < 180 < sun_position(lon, lat, hi).azimuth_deg
    for _ in range(30):
        mid = lo + (hi - lo) / 2
        if sun_position(lon, lat, mid).azimuth_deg < 180:
            lo = mid
        else:
            hi = mid
    return lo


def test_sun_direction_convention():
    # azimuth from north clockwise, ENU: south at 30 deg elevation
    np.testing.assert_allclose(sun_direction_enu(180.0, 30.0), [0.0, -math.cos(math.radians(30)), 0.5], atol=1e-12)
    np.testing.assert_allclose(sun_direction_enu(90.0, 0.0), [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(shadow_direction([0.0, 0.0, 1.0]), [0.0, 0.0, -1.0])


def test_south_facing_25deg_bench_at_solar_noon_has_the_analytic_specular_direction():
    day = datetime(2026, 6, 21)
    noon = solar_noon(LON, LAT, day)
    # Solar noon at 14.4 E is about 12:00 - 14.4 * 4 min - equation of time (~ -1.7 min) = 11:04 UTC.
    assert abs((noon - datetime(2026, 6, 21, 11, 4, tzinfo=timezone.utc)).total_seconds()) < 180
    sun = sun_position(LON, LAT, noon)
    # Noon elevation = 90 - latitude + declination (23.44 deg at the June solstice), +~0.02 refraction.
    assert sun.elevation_deg == pytest.approx(90 - LAT + 23.44, abs=0.1)
    plant = generate_layout(LayoutSpec(benches_cols=((10,),), tilt_deg=25.0, azimuth_deg=180.0), "s", (LON, LAT, 300.0))
    n = plant.modules[0].normal
    t = math.radians(25.0)
    np.testing.assert_allclose(n, [0.0, -math.sin(t), math.cos(t)], atol=1e-9)
    r = specular_direction(n, sun.direction_enu)
    # In the south-north vertical plane: the Sun is z_s = 90 - el from the zenith towards south; the
    # normal 25 deg towards south; the mirror image is at 2 * 25 - z_s from the zenith towards south.
    z_r = math.radians(2 * 25.0 - (90.0 - sun.elevation_deg))
    np.testing.assert_allclose(r, [0.0, -math.sin(z_r), math.cos(z_r)], atol=1e-6)
    assert np.linalg.norm(r) == pytest.approx(1.0, abs=1e-12)
    # reflection law: equal angles on both sides of the normal, coplanar
    assert angle_between_deg(r, n) == pytest.approx(angle_between_deg(sun.direction_enu, n), abs=1e-9)
    assert abs(np.dot(np.cross(n, sun.direction_enu), r)) < 1e-9


def test_sun_position_needs_an_aware_time_and_is_down_at_night():
    with pytest.raises(PlanningError, match="no timezone"):
        sun_position(LON, LAT, datetime(2026, 6, 21, 12, 0))
    night = sun_position(LON, LAT, datetime(2026, 6, 21, 1, 0, tzinfo=CEST))
    assert night.elevation_deg < -5 and night.dni_w_m2 == 0.0 and not night.is_up
    assert night.plane_irradiance_w_m2(np.array([0.0, 0.0, 1.0])) == 0.0


def test_clear_sky_plane_irradiance():
    noon = sun_position(LON, LAT, datetime(2026, 6, 21, 13, 4, tzinfo=CEST))
    t = math.radians(25.0)
    poa = float(noon.plane_irradiance_w_m2(np.array([0.0, -math.sin(t), math.cos(t)])))
    # Masters' clear-sky model at a mid-latitude June noon: ~900 W/m2 beam normal, ~1000 W/m2 POA.
    assert 800 < noon.dni_w_m2 < 1000
    assert 850 < poa < 1150
    # A plane facing the Sun gets the full beam plus diffuse; one facing away only diffuse + reflected.
    s = noon.direction_enu
    facing = float(noon.plane_irradiance_w_m2(s))
    away = float(noon.plane_irradiance_w_m2(-s))
    assert facing == pytest.approx(noon.dni_w_m2 * (1 + noon.diffuse_factor * (1 + s[2]) / 2)
                                   + 0.2 * noon.dni_w_m2 * (s[2] + noon.diffuse_factor) * (1 - s[2]) / 2, rel=1e-9)
    assert away < 0.25 * facing
    # Early morning: far less in the (south-facing) module plane than at noon.
    early = sun_position(LON, LAT, datetime(2026, 6, 21, 6, 0, tzinfo=CEST))
    assert 0 < float(early.plane_irradiance_w_m2(np.array([0.0, -math.sin(t), math.cos(t)]))) < 0.4 * poa
    # vectorised over normals
    both = plane_irradiance_w_m2(np.array([s, -s]), s, noon.dni_w_m2, noon.diffuse_factor)
    np.testing.assert_allclose(both, [facing, away])


def test_time_windows_and_nearest():
    t0 = datetime(2026, 6, 21, 0, 0, tzinfo=CEST)
    times = [t0 + timedelta(hours=h) for h in range(10)]
    ok = [False, True, True, False, False, True, True, True, False, True]
    w = time_windows(times, ok)
    assert [(x.start.hour, x.end.hour) for x in w] == [(1, 2), (5, 7), (9, 9)]
    assert nearest_window(w, t0 + timedelta(hours=6)).start.hour == 5  # inside
    assert nearest_window(w, t0 + timedelta(hours=3, minutes=50)).start.hour == 5  # 1:10 to 5:00 vs 1:50 back
    assert nearest_window(w, t0 + timedelta(hours=3)).start.hour == 1
    assert nearest_window([], t0) is None
    a = [TimeWindow(times[1], times[6])]
    assert [(x.start.hour, x.end.hour) for x in intersect_windows(a, w)] == [(1, 2), (5, 6)]
    with pytest.raises(ValueError):
        time_windows(times, ok[:-1])

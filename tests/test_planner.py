"""Planner: viewpoint rules, standoff from GSD / bench height, speed limit, refusals, order, plan I/O.

Geometry is synthetic (generate_layout near Prague, south-facing 25 deg benches); checks go
through independent paths (projection with the planned gimbal pose, brute force over the public
`evaluate_viewpoint`, exhaustive row orders) with explicit tolerances.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from datetime import datetime, timedelta, timezone

import numpy as np
import pytest

from inspector.camera import CameraModel, camera_rotation_from_gimbal, project_points
from inspector.errors import PlanningError
from inspector.mission.plan_io import plan_to_geojson, read_plan, write_plan, write_plan_png
from inspector.mission.planner import (
    Planner,
    PlannerParams,
    _order_cost,
    clear_height_m,
    evaluate_viewpoint,
    order_rows,
    plan_mission,
    return_points_m,
    row_geometry,
    straight_transit_clear,
)
from inspector.mission.sun import specular_direction, sun_direction_enu, sun_position
from inspector.plant import LayoutSpec, generate_layout
from inspector.types import Pose

LON, LAT = 14.4012, 50.1034
CEST = timezone(timedelta(hours=2))
NOON = datetime(2026, 6, 21, 13, 4, tzinfo=CEST)  # solar noon at 14.4 E (test_sun checks it)
MORNING = datetime(2026, 6, 21, 10, 0, tzinfo=CEST)
PINHOLE = CameraModel(1920, 1080, 1358.6, 1358.6, 959.5, 539.5)  # H20T wide without distortion
TILT = math.radians(25.0)
N_SOUTH = np.array([0.0, -math.sin(TILT), math.cos(TILT)])
DOWN_SLOPE = np.array([0.0, -math.cos(TILT), -math.sin(TILT)])


def make_plant(rows=1, benches=(10,), lines=2, orientation="portrait"):
    spec = LayoutSpec(benches_cols=tuple(tuple(benches) for _ in range(rows)), lines_per_bench=lines,
                      orientation=orientation, row_pitch_m=8.0)
    return generate_layout(spec, "test", (LON, LAT, 300.0))


def plan_pose(rp, position=None) -> Pose:
    """The camera pose the plan commands: gimbal yaw/pitch (roll 0) at the given/start position."""
    return Pose(camera_rotation_from_gimbal(rp.yaw_deg, rp.gimbal_pitch_deg, 0.0),
                np.asarray(rp.start_m if position is None else position, float))


def view_dir(rp, plant) -> np.ndarray:
    g = row_geometry(plant, rp.row)
    end = g.left_m if rp.direction > 0 else g.right_m
    d = np.asarray(rp.start_m) - end
    return d / np.linalg.norm(d)


def direction_at_zenith(zenith_deg: float) -> np.ndarray:
    """Unit vector in the south-north vertical plane, zenith_deg from the vertical towards south."""
    z = math.radians(zenith_deg)
    return np.array([0.0, -math.sin(z), math.cos(z)])


# --------------------------------------------------------------------------- one viewpoint


PARAMS = PlannerParams(glare_margin_deg=10.0, shadow_margin_deg=10.0)
SUN45 = sun_direction_enu(180.0, 45.0)  # due south, 45 deg up: specular 5 deg from zenith towards south
CENTER = np.array([0.0, 0.0, 2.0])


def check_at(zenith_deg: float, dist_m: float = 12.0, **kw):
    return evaluate_viewpoint(CENTER + dist_m * direction_at_zenith(zenith_deg), CENTER, N_SOUTH, SUN45, PARAMS, **kw)


def test_viewpoint_inside_the_glare_cone_is_rejected():
    r = specular_direction(N_SOUTH, SUN45)
    np.testing.assert_allclose(r, direction_at_zenith(5.0), atol=1e-12)
    on_r = check_at(5.0)
    assert not on_r.valid and on_r.glare_margin_deg == pytest.approx(0.0, abs=1e-6)
    assert "glare cone" in on_r.reason and "shadow" not in on_r.reason and "view angle" not in on_r.reason
    inside = check_at(5.0 + 9.0)
    assert not inside.valid and inside.glare_margin_deg == pytest.approx(9.0, abs=1e-6) and "glare cone" in inside.reason
    outside = check_at(5.0 + 11.0)
    assert outside.valid, outside.reason
    assert outside.view_angle_deg == pytest.approx(9.0, abs=1e-6)
    assert outside.shadow_margin_deg == pytest.approx(29.0, abs=1e-6)


def test_viewpoint_inside_the_shadow_cone_is_rejected():
    on_s = check_at(45.0)
    assert not on_s.valid and on_s.shadow_margin_deg == pytest.approx(0.0, abs=1e-6)
    assert "shadow cone" in on_s.reason and "glare" not in on_s.reason
    assert not check_at(45.0 - 9.0).valid
    ok = check_at(45.0 - 11.0)
    assert ok.valid, ok.reason
    assert ok.view_angle_deg == pytest.approx(9.0, abs=1e-6)


def test_view_angle_and_distance_limits():
    steep = check_at(-10.0)  # 35 deg from the normal, on the back side
    assert not steep.valid and "view angle 35.0 deg > max 30.0 deg" in steep.reason
    far = check_at(20.0, dist_m=31.0)
    assert not far.valid and "distance 31.0 m" in far.reason


def test_drone_shadow_ray_landing_on_the_row_is_rejected():
    # Camera 12 m from the bench centre, in a direction 50 deg around the vertical from the Sun's:
    # far from the shadow cone, but its shadow ray lands on the bench plane (off along the row).
    rot = np.array([[math.cos(0.87), -math.sin(0.87), 0], [math.sin(0.87), math.cos(0.87), 0], [0, 0, 1]])
    d = rot @ SUN45
    cam = CENTER + 12.0 * d
    chk = evaluate_viewpoint(cam, CENTER, N_SOUTH, SUN45, PARAMS, slope_dir=DOWN_SLOPE, half_height_m=2.0)
    # independent line-plane intersection
    t = N_SOUTH @ (cam - CENTER) / (N_SOUTH @ SUN45)
    hit = cam - t * SUN45
    across = (hit - CENTER) @ DOWN_SLOPE
    assert abs(across) < 2.0 + PARAMS.shadow_clearance_m
    assert chk.shadow_margin_deg > 30 and chk.shadow_on_module and not chk.valid
    assert "shadow falls on the row" in chk.reason
    # without the bench extent only the angular rules apply
    assert evaluate_viewpoint(cam, CENTER, N_SOUTH, SUN45, PARAMS).shadow_on_module is False


# --------------------------------------------------------------------------- plans at known geometry


def test_planned_viewpoints_obey_every_rule_at_solar_noon():
    plant = make_plant(rows=1, benches=(10, 10, 9))
    params = PlannerParams(glare_margin_deg=10.0, shadow_margin_deg=5.0)
    plan = plan_mission(plant, PINHOLE, NOON, params)
    assert plan.ok, plan.refusal_message()
    rp = plan.rows[0]
    sun = sun_position(LON, LAT, NOON).direction_enu
    d = view_dir(rp, plant)
    g = row_geometry(plant, 0)
    for c, n, u, hh in zip(g.centers_m, g.normals, g.slope_dirs, g.half_heights_m):
        chk = evaluate_viewpoint(c + rp.standoff_m * d, c, n, sun, params, slope_dir=u, half_height_m=hh)
        assert chk.valid, chk.reason
        assert chk.glare_margin_deg >= rp.glare_margin_deg - 0.3  # the plan reports the worst over the pass
    # At a June noon at 50 N the specular direction is within 2 deg of the normal: the planner must
    # move away from the normal by at least the glare margin.
    r = specular_direction(N_SOUTH, sun)
    assert math.degrees(math.acos(r @ N_SOUTH)) < 2.5
    assert rp.view_angle_deg > 10.0 - 2.5 and rp.glare_margin_deg >= 10.0


def test_planner_picks_the_smallest_valid_view_angle():
    plant = make_plant(rows=1, benches=(8,))
    params = PlannerParams(glare_margin_deg=10.0, shadow_margin_deg=5.0, standoff_m=12.0, comfort_margin_deg=0.0)
    home = row_geometry(plant, 0).left_m + np.array([0.0, -12.0, 0.0])
    plan = plan_mission(plant, PINHOLE, NOON, params, home_m=home)
    assert plan.ok, plan.refusal_message()
    rp = plan.rows[0]
    g = row_geometry(plant, 0)
    sun = sun_position(LON, LAT, NOON + timedelta(seconds=rp.t_start_s)).direction_enu
    best = None
    for theta in np.arange(-5.0, 55.0, 0.25):  # brute force over the public rule function
        t = math.radians(theta)
        d = math.sin(t) * g.facing + math.cos(t) * np.array([0.0, 0.0, 1.0])
        cam = g.centers_m[0] + 12.0 * d
        chk = evaluate_viewpoint(cam, g.centers_m[0], g.normals[0], sun, params,
                                 slope_dir=g.slope_dirs[0], half_height_m=g.half_heights_m[0])
        if chk.valid and cam[2] - g.ground_z_m[0] >= params.min_height_m:
            best = chk.view_angle_deg if best is None else min(best, chk.view_angle_deg)
    assert best is not None
    assert best - 0.3 <= rp.view_angle_deg <= best + params.theta_step_deg + 1e-6


def test_standoff_gives_the_gsd_target():
    plant = make_plant(rows=1, benches=(10,))
    params = PlannerParams(gsd_target_mm_px=9.0)
    rp = plan_mission(plant, PINHOLE, MORNING, params).rows[0]
    assert rp.standoff_binding == "gsd"
    assert rp.standoff_m == pytest.approx(9.0e-3 * PINHOLE.fx, rel=1e-9)
    assert rp.gsd_mm_px == pytest.approx(9.0, rel=0.02)
    # Independent: project the anchor (the starting bench end) and a point 1 m along the row
    # from the commanded gimbal pose; 1 m must span 1000 / 9 px.
    g = row_geometry(plant, 0)
    end = g.left_m if rp.direction > 0 else g.right_m
    step = g.axis if rp.direction > 0 else -g.axis
    px, depth = project_points(PINHOLE, plan_pose(rp), np.array([end, end + step]))
    assert (depth > 0).all()
    np.testing.assert_allclose(px[0], [PINHOLE.cx, PINHOLE.cy], atol=1.0)  # anchor at the image centre
    gsd_mm = 1000.0 / np.linalg.norm(px[1] - px[0])
    assert gsd_mm == pytest.approx(9.0, rel=0.02)
    assert rp.anchor_view_m == rp.start_m and rp.anchor_type == "bench_end"
    ids = [plant.ids[i] for i in plant.bench(0, 0).grid[:, 0 if rp.direction > 0 else -1]]
    assert list(rp.anchor_module_ids) == ids


def test_standoff_from_the_bench_height_when_the_fov_binds():
    # PPB-like bench: 5 landscape lines (~5 m slope); a 6 mm/px target would need 8 m.
    plant = make_plant(rows=1, benches=(12,), lines=5, orientation="landscape")
    params = PlannerParams(gsd_target_mm_px=6.0, standoff_min_m=5.0, bench_fill_max=0.5)
    rp = plan_mission(plant, PINHOLE, MORNING, params).rows[0]
    assert rp.standoff_binding == "fov"
    assert rp.standoff_m > 6.0e-3 * PINHOLE.fx
    bench = plant.bench(0, 0)
    d = view_dir(rp, plant)
    cam = bench.center_m + rp.standoff_m * d
    top = 0.5 * (bench.corners_m[0] + bench.corners_m[1])
    bottom = 0.5 * (bench.corners_m[2] + bench.corners_m[3])
    px, _ = project_points(PINHOLE, plan_pose(rp, cam), np.array([top, bottom]))
    half = max(abs(px[0, 1] - PINHOLE.cy), abs(px[1, 1] - PINHOLE.cy))
    assert half == pytest.approx(0.5 * params.bench_fill_max * PINHOLE.height, rel=0.02)
    # a coarse target clamps at the maximum standoff
    far = plan_mission(plant, PINHOLE, MORNING, PlannerParams(gsd_target_mm_px=25.0)).rows[0]
    assert far.standoff_binding == "standoff_max" and far.standoff_m == pytest.approx(30.0)


@pytest.mark.parametrize("fps, vmax, expect", [(3.0, 5.0, 0.99), (3.0, 0.8, 0.8), (15.0, 3.8, 3.8), (6.0, 5.0, 1.98)])
def test_speed_respects_033_m_per_processed_frame(fps, vmax, expect):
    plant = make_plant(rows=1, benches=(10,))
    params = PlannerParams(processing_fps=fps, max_speed_m_s=vmax)
    rp = plan_mission(plant, PINHOLE, MORNING, params).rows[0]
    assert rp.speed_m_s == pytest.approx(expect, rel=1e-12)
    assert rp.speed_m_s / fps <= 0.33 + 1e-12
    assert rp.duration_s == pytest.approx(rp.length_m / rp.speed_m_s)
    assert rp.length_m == pytest.approx(np.linalg.norm(np.subtract(rp.end_m, rp.start_m)))


# --------------------------------------------------------------------------- refusals


def test_refusal_near_sunrise_with_reason_and_suggested_window():
    plant = make_plant(rows=2, benches=(10,))
    when = datetime(2026, 6, 21, 5, 10, tzinfo=CEST)  # sunrise at Prague is ~04:53 CEST
    el = sun_position(LON, LAT, when).elevation_deg
    assert 0 < el < 10
    plan = plan_mission(plant, PINHOLE, when, PlannerParams(min_sun_elevation_deg=10.0))
    assert not plan.ok and not plan.rows and len(plan.refusals) == 2
    for f in plan.refusals:
        assert "too low" in f.reason and f"{el:.1f}" in f.reason
        assert f.window is not None and f.window.start > when
        assert sun_position(LON, LAT, f.window.start).elevation_deg >= 10.0
        assert sun_position(LON, LAT, f.window.start - timedelta(seconds=600)).elevation_deg < 10.0
    assert plan.suggested_window is not None and plan.valid_window is None
    msg = plan.refusal_message()
    assert "row 0" in msg and "row 1" in msg and "suggested time window" in msg


def test_refusal_before_dawn():
    plan = plan_mission(make_plant(), PINHOLE, datetime(2026, 6, 21, 3, 0, tzinfo=CEST), PlannerParams())
    assert not plan.ok and "below the horizon" in plan.refusals[0].reason
    assert plan.transit == () and plan.total_distance_m == 0.0


def test_irradiance_requirement_for_thermography():
    plant = make_plant()
    early = plan_mission(plant, PINHOLE, datetime(2026, 6, 21, 7, 0, tzinfo=CEST), PlannerParams(min_irradiance_w_m2=600))
    assert not early.ok and "irradiance" in early.refusals[0].reason
    poa = float(sun_position(LON, LAT, datetime(2026, 6, 21, 7, 0, tzinfo=CEST)).plane_irradiance_w_m2(N_SOUTH))
    assert poa < 600 and f"{poa:.0f} W/m2" in early.refusals[0].reason
    assert plan_mission(plant, PINHOLE, NOON, PlannerParams(min_irradiance_w_m2=600)).ok


def test_geofence_excluding_the_rows_refuses_and_a_wide_one_changes_nothing():
    plant = make_plant(rows=2, benches=(10,))
    far = ((LON + 0.01, LAT + 0.01), (LON + 0.011, LAT + 0.01), (LON + 0.011, LAT + 0.011))
    plan = plan_mission(plant, PINHOLE, MORNING, PlannerParams(geofence_polygon=far))
    assert not plan.ok and all("geofence" in f.reason for f in plan.refusals)
    wide = ((LON - 0.01, LAT - 0.01), (LON + 0.01, LAT - 0.01), (LON + 0.01, LAT + 0.01), (LON - 0.01, LAT + 0.01))
    a = plan_mission(plant, PINHOLE, MORNING, PlannerParams(geofence_polygon=wide))
    b = plan_mission(plant, PINHOLE, MORNING, PlannerParams())
    assert a.ok and a.rows == b.rows and not a.warnings
    tight = plan_mission(plant, PINHOLE, MORNING, PlannerParams(geofence_radius_m=1.0))
    assert not tight.ok and "geofence" in tight.refusals[0].reason


def test_params_are_validated_with_the_field_name():
    with pytest.raises(PlanningError, match="planner.max_view_angle_deg"):
        PlannerParams(max_view_angle_deg=-1.0)
    with pytest.raises(PlanningError, match="planner.standoff_min_m"):
        PlannerParams(standoff_min_m=40.0)
    with pytest.raises(PlanningError, match="planner.standoff_m"):
        PlannerParams(standoff_m=5.0)
    with pytest.raises(PlanningError, match="rows \\[7\\]"):
        Planner(make_plant(), PINHOLE, PlannerParams(), rows=[7])


# --------------------------------------------------------------------------- row order


def test_exact_row_order_matches_brute_force():
    rng = np.random.default_rng(3)
    for _ in range(3):
        ends = rng.uniform(-50, 50, (5, 2, 3))
        ends[..., 2] = 10.0
        home = np.array([0.0, -60.0, 0.0])
        seq = order_rows(ends, home)
        assert sorted(i for i, _ in seq) == list(range(5))
        best = min(_order_cost(list(zip(p, ds)), ends, home)
                   for p in itertools.permutations(range(5)) for ds in itertools.product((1, -1), repeat=5))
        assert _order_cost(seq, ends, home) == pytest.approx(best, abs=1e-9)


def test_many_parallel_rows_are_flown_as_a_serpentine():
    n = 12
    ends = np.array([[[0.0, 8.0 * i, 10.0], [100.0, 8.0 * i, 10.0]] for i in range(n)])
    home = np.array([-10.0, -10.0, 0.0])
    seq = order_rows(ends, home)
    assert [i for i, _ in seq] == list(range(n))
    assert [d for _, d in seq] == [1 if k % 2 == 0 else -1 for k in range(n)]
    # the tour: climb-out to row 0, 11 hops of 8 m, back from the last row's end
    expect = math.dist(home, ends[0, 0]) + 8.0 * (n - 1) + math.dist(ends[-1, 0], home)
    assert _order_cost(seq, ends, home) == pytest.approx(expect)


def test_multi_row_plan_transit_and_totals():
    plant = make_plant(rows=3, benches=(10, 10))
    plan = plan_mission(plant, PINHOLE, MORNING, PlannerParams())
    assert plan.ok and sorted(r.row for r in plan.rows) == [0, 1, 2]
    assert [leg.kind for leg in plan.transit] == ["takeoff", "row", "row", "return"]
    assert plan.transit[0].points_m[0] == plan.home_m and plan.transit[-1].points_m[-1] == plan.home_m
    for leg, rp in zip(plan.transit[:-1], plan.rows):
        assert leg.points_m[-1] == rp.anchor_view_m and leg.to_row == rp.row
    for a, b in zip(plan.rows[:-1], plan.rows[1:]):
        assert b.t_start_s >= a.t_start_s + a.duration_s
    assert plan.total_distance_m == pytest.approx(sum(r.length_m for r in plan.rows) + sum(l.distance_m for l in plan.transit))
    assert plan.total_duration_s == pytest.approx(sum(r.duration_s for r in plan.rows) + sum(l.duration_s for l in plan.transit))


def test_return_is_level_at_the_end_height_or_climbs_to_clear_the_plant():
    home = np.array([0.0, -20.0, 0.5])
    clear_z = 7.0
    # a row end (pass height) or a last close-up above the clear height: level to above home, then down
    for end in ([120.0, -8.0, 22.0], [-45.0, 0.0, 7.5]):
        pts = return_points_m(end, home, clear_z)
        assert len(pts) == 3 and np.allclose(pts[0], end) and np.allclose(pts[-1], home)
        assert np.allclose(pts[1], [home[0], home[1], end[2]])
    # an end below the clear height climbs where it is first, then flies level at the clear height
    pts = return_points_m([30.0, 2.0, 4.0], home, clear_z)
    assert [tuple(np.round(q, 6)) for q in pts] == [(30.0, 2.0, 4.0), (30.0, 2.0, 7.0), (0.0, -20.0, 7.0),
                                                     (0.0, -20.0, 0.5)]
    # no clear height: the old rule (level at the end's height)
    assert np.allclose(return_points_m([30.0, 2.0, 4.0], home)[1], [0.0, -20.0, 4.0])


def test_straight_transit_only_when_both_ends_clear_the_plant():
    assert straight_transit_clear([60.0, 0.0, 8.0], [0.5, -5.7, 14.8], 7.0)
    assert not straight_transit_clear([60.0, 0.0, 6.9], [0.5, -5.7, 14.8], 7.0)  # the low end is too low
    assert not straight_transit_clear([60.0, 0.0, 14.8], [0.5, -5.7, 6.0], 7.0)
    # the line between two clear ends stays clear: its lowest point is an end
    a, b = np.array([60.0, 0.0, 8.0]), np.array([0.5, -5.7, 14.8])
    assert min((a + t * (b - a))[2] for t in np.linspace(0, 1, 101)) == pytest.approx(8.0)


def test_planned_return_clears_the_highest_module():
    plant = make_plant(rows=2, benches=(10,))
    top = float(plant.corners_m[..., 2].max())
    assert clear_height_m(plant, 4.0) == pytest.approx(top + 4.0)
    plan = plan_mission(plant, PINHOLE, MORNING, PlannerParams())
    ret = plan.transit[-1]
    assert ret.kind == "return" and ret.points_m[-1] == plan.home_m
    z = ret.points_m[-2][2]
    assert z == pytest.approx(max(plan.rows[-1].end_m[2], top + PlannerParams().return_clearance_m))
    # a low clearance height keeps the level return at the row end's height
    low = plan_mission(plant, PINHOLE, MORNING, PlannerParams(return_clearance_m=0.0))
    assert low.transit[-1].points_m[-2][2] == pytest.approx(low.rows[-1].end_m[2])
    # a clearance above the pass height: the return climbs at the row end first
    high = plan_mission(plant, PINHOLE, MORNING, PlannerParams(return_clearance_m=40.0))
    pts = np.array(high.transit[-1].points_m)
    assert len(pts) == 4 and np.allclose(pts[1], [*high.rows[-1].end_m[:2], top + 40.0])
    assert high.transit[-1].distance_m == pytest.approx(plan.transit[-1].distance_m + 2 * (top + 40.0 - z), abs=1e-6)
    with pytest.raises(PlanningError, match="return_clearance_m"):
        PlannerParams(return_clearance_m=-1.0)


# --------------------------------------------------------------------------- plan.geojson and PNG


def test_plan_geojson_round_trip_and_png(tmp_path):
    plant = make_plant(rows=3, benches=(10, 10))
    wide = ((LON - 0.01, LAT - 0.01), (LON + 0.01, LAT - 0.01), (LON + 0.01, LAT + 0.01), (LON - 0.01, LAT + 0.01))
    plan = plan_mission(plant, PINHOLE, MORNING, PlannerParams(geofence_polygon=wide), mission="rt")
    assert plan.ok and not plan.warnings
    path = write_plan(plan, tmp_path / "plan.geojson")
    back = read_plan(path)
    assert back == plan
    refused = plan_mission(plant, PINHOLE, datetime(2026, 6, 21, 3, 0, tzinfo=CEST), PlannerParams())
    assert read_plan(write_plan(refused, tmp_path / "refused.geojson")) == refused
    # geometry in WGS84 agrees with the ENU properties within 1 mm
    doc = json.loads(path.read_text())
    assert doc["type"] == "FeatureCollection" and doc["plan"]["ok"] is True
    rows = [f for f in doc["features"] if f["properties"]["kind"] == "row"]
    assert len(rows) == 3
    for f in rows:
        (lon0, lat0, h0), (lon1, lat1, h1) = f["geometry"]["coordinates"]
        enu = plant.frame.to_enu(np.array([lon0, lon1]), np.array([lat0, lat1]), np.array([h0, h1]))
        np.testing.assert_allclose(enu[0], f["properties"]["start_m"], atol=1e-3)
        np.testing.assert_allclose(enu[1], f["properties"]["end_m"], atol=1e-3)
    assert sum(f["properties"]["kind"] == "anchor" for f in doc["features"]) == 3
    png = write_plan_png(plan, plant, tmp_path / "plan.png")
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    with pytest.raises(PlanningError, match="not a plan"):
        (tmp_path / "bad.geojson").write_text(json.dumps({"type": "FeatureCollection", "features": []}))
        read_plan(tmp_path / "bad.geojson")
    assert plan_to_geojson(plan)["plan"]["params"]["geofence_polygon"] == [list(p) for p in wide]


def test_row_windows_agree_with_planning_inside_and_outside():
    plant = make_plant(rows=1, benches=(10,))
    params = PlannerParams(min_irradiance_w_m2=600.0)
    plan = plan_mission(plant, PINHOLE, NOON, params)
    assert plan.ok and plan.valid_window is not None and plan.valid_window.contains(NOON)
    (row, windows), = plan.row_windows
    w = next(x for x in windows if x.contains(NOON))
    assert plan.valid_window == w
    assert plan_mission(plant, PINHOLE, w.start + timedelta(minutes=5), params).ok
    assert plan_mission(plant, PINHOLE, w.end - timedelta(minutes=15), params).ok
    before = plan_mission(plant, PINHOLE, w.start - timedelta(minutes=15), params)
    assert not before.ok and before.refusals[0].window == w and before.suggested_window == w


def test_params_from_the_mission_config():
    from inspector.config import load_mission
    from inspector.mission.planner import planner_params_from_mission

    path = Path(__file__).resolve().parents[1] / "missions" / "ppa1.toml"
    if not path.exists():
        pytest.skip("missions/ppa1.toml is not in the repository yet")
    cfg = load_mission(path)
    p = planner_params_from_mission(cfg)
    assert p.standoff_m == cfg.planner.standoff_m == 12.0
    assert p.max_speed_m_s == cfg.planner.max_speed_m_s and p.processing_fps == cfg.camera.processing_fps
    assert p.geofence_radius_m == cfg.planner.geofence_radius_m and p.glare_margin_deg == cfg.planner.glare_margin_deg

"""inspector.thermal: H20T thermal intrinsics, rig, radiometric scale, palettes, time sync and the
RGB -> thermal quad mapping."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from inspector.camera import h20t_wide_1080p, look_at, project_points
from inspector.errors import CameraError
from inspector.thermal import (ThermalRig, auto_span_c, celsius_from_dn, dn_from_celsius, h20t_rig,
                               h20t_thermal_640, interpolate_pose, map_module_to_thermal, map_quad_rgb_to_thermal,
                               thermal_view, thermography_params)
from inspector.types import Pose, rotation_angle_deg

ROOT = Path(__file__).resolve().parents[1]


def test_h20t_thermal_intrinsics_reproduce_the_specified_fov():
    cam = h20t_thermal_640()
    assert (cam.width, cam.height) == (640, 512)
    dfov = 2 * math.degrees(math.atan(0.5 * math.hypot(640, 512) / cam.fx))
    assert abs(dfov - 40.6) < 1e-9
    assert abs(cam.fx - 13.5e-3 / 12e-6) / cam.fx < 0.02  # focal length / pixel pitch agrees within 2 %
    assert abs(math.degrees(cam.hfov_rad) - 32.2) < 0.1
    assert abs(1000 * 10.0 / cam.fx - 9.0) < 0.1  # 9 mm/px at 10 m


def test_radiometric_scale_round_trip_and_range():
    t = np.array([-40.0, 0.0, 25.0, 61.234, 150.0])
    dn = dn_from_celsius(t)
    assert dn.dtype == np.uint16 and dn[2] == 29815
    np.testing.assert_allclose(celsius_from_dn(dn), t, atol=0.005 + 1e-6)
    assert dn_from_celsius(-300.0) == 0 and dn_from_celsius(500.0) == 65535


def test_thermal_view_palettes_are_monotonic_and_span_aware():
    ramp = np.tile(np.linspace(20.0, 60.0, 256, dtype=np.float32), (4, 1))
    g = thermal_view(ramp, (20.0, 60.0))
    assert g.shape == (4, 256, 3) and g.dtype == np.uint8 and g[0, 0, 0] == 0 and g[0, -1, 0] == 255
    assert np.all(np.diff(g[0, :, 0].astype(int)) >= 0)
    iron = thermal_view(ramp, (20.0, 60.0), palette="ironbow").astype(int).sum(axis=2)[0]
    assert iron[-1] > iron[128] > iron[0]
    lo, hi = auto_span_c(ramp)
    assert 20.0 < lo < 21.0 and 59.0 < hi < 60.0
    flat = np.full((8, 8), 30.0, np.float32)
    assert auto_span_c(flat) == (29.0, 31.0)
    with pytest.raises(CameraError):
        thermal_view(ramp, (30.0, 30.0))
    with pytest.raises(CameraError):
        thermal_view(ramp, palette="rainbow")


def test_rig_pose_composition_inverse_and_json(tmp_path):
    rig = h20t_rig()
    pose = look_at((3.0, -12.0, 9.0), (0.0, 0.0, 1.0))
    th = rig.thermal_pose(pose)
    assert abs(np.linalg.norm(th.position_m - pose.position_m) - np.linalg.norm(rig.t_rgb_from_thermal_m)) < 1e-12
    assert 0.1 < rotation_angle_deg(th.r_world_from_cam, pose.r_world_from_cam) < 1.0
    back = rig.rgb_pose(th)
    np.testing.assert_allclose(back.position_m, pose.position_m, atol=1e-12)
    np.testing.assert_allclose(back.r_world_from_cam, pose.r_world_from_cam, atol=1e-12)
    rig.save(tmp_path / "rig.json")
    rig2 = ThermalRig.load(tmp_path / "rig.json")
    np.testing.assert_allclose(rig2.r_rgb_from_thermal, rig.r_rgb_from_thermal, atol=1e-9)
    np.testing.assert_allclose(rig2.t_rgb_from_thermal_m, rig.t_rgb_from_thermal_m)
    with pytest.raises(CameraError):
        ThermalRig(np.diag([1.0, 1.0, 2.0]), np.zeros(3))


def test_camera_mount_of_a_thermal_mission_and_a_thermal_flight_folder(tmp_path):
    """The localizer's camera mount: the rig's rotation for a thermal-only mission and for a thermal
    flight folder (its thermal.json rig), none otherwise; a broken thermal.json names the file."""
    import json

    from inspector.errors import FlightFolderError
    from inspector.replay import thermal_camera_mount
    from inspector.thermal import camera_mount

    rig = h20t_rig()
    np.testing.assert_array_equal(camera_mount("thermal", rig), rig.r_rgb_from_thermal)
    assert camera_mount("both", rig) is None and camera_mount("rgb", None) is None
    assert thermal_camera_mount(tmp_path) is None  # an RGB flight folder has no thermal.json
    (tmp_path / "thermal.json").write_text(json.dumps({"dtype": "uint16", "rig": rig.to_json_dict()}))
    np.testing.assert_allclose(thermal_camera_mount(tmp_path), rig.r_rgb_from_thermal, atol=1e-9)
    (tmp_path / "thermal.json").write_text(json.dumps({"dtype": "uint16"}))
    assert thermal_camera_mount(tmp_path) is None
    (tmp_path / "thermal.json").write_text("{not json")
    with pytest.raises(FlightFolderError, match="thermal.json"):
        thermal_camera_mount(tmp_path)


def test_interpolate_pose_is_linear_and_slerp():
    a = Pose(np.eye(3), np.zeros(3))
    c, s = math.cos(math.radians(20)), math.sin(math.radians(20))
    b = Pose(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), np.array([2.0, 0.0, 0.0]))
    mid = interpolate_pose(1.5, [1.0, 2.0], [a, b])
    np.testing.assert_allclose(mid.position_m, [1.0, 0.0, 0.0])
    assert abs(rotation_angle_deg(mid.r_world_from_cam, a.r_world_from_cam) - 10.0) < 1e-6
    assert interpolate_pose(0.0, [1.0, 2.0], [a, b]) is a and interpolate_pose(9.0, [1.0, 2.0], [a, b]) is b


def test_rgb_quad_maps_onto_the_thermal_projection_of_the_module():
    rgb_cam, th_cam, rig = h20t_wide_1080p(), h20t_thermal_640(), h20t_rig()
    w, h = 0.99, 1.65
    corners = np.array([[-w / 2, 0.0, 1.2], [w / 2, 0.0, 1.2], [w / 2, 1.2, 0.3], [-w / 2, 1.2, 0.3]])
    normal = np.cross(corners[3] - corners[0], corners[1] - corners[0])
    pose = look_at((1.5, -9.0, 8.0), corners.mean(axis=0))
    quad_rgb, _ = project_points(rgb_cam, pose, corners)
    via_plane = map_quad_rgb_to_thermal(quad_rgb, rgb_cam, pose, corners[0], normal, rig, th_cam)
    direct, depth = map_module_to_thermal(corners, pose, rig, th_cam)
    assert (depth > 0).all()
    np.testing.assert_allclose(via_plane, direct, atol=1e-3)
    # the baseline and boresight matter: ignoring the rig misplaces the quad by pixels
    naive, _ = project_points(th_cam, pose, corners)
    assert np.abs(naive - direct).max() > 3.0
    # a time offset between the cameras: the RGB pose interpolated to the thermal trigger
    pose2 = Pose(pose.r_world_from_cam, pose.position_m + np.array([0.5, 0.0, 0.0]))
    rig_dt = ThermalRig(rig.r_rgb_from_thermal, rig.t_rgb_from_thermal_m, time_offset_s=0.05)
    t_th = 0.25
    at = interpolate_pose(t_th - rig_dt.time_offset_s, [0.0, 0.4], [pose, pose2])
    np.testing.assert_allclose(at.position_m, pose.position_m + [0.25, 0.0, 0.0], atol=1e-12)
    # a plane behind the camera is never hit: NaN, not a wrong pixel
    fwd = pose.r_world_from_cam[:, 2]
    bad = map_quad_rgb_to_thermal(quad_rgb, rgb_cam, pose, pose.position_m - 5.0 * fwd, fwd, rig, th_cam)
    assert np.isnan(bad).all()


def test_thermography_params_tighten_the_plan():
    from inspector.config import ThermalSection
    from inspector.errors import PlanningError
    from inspector.mission.planner import PlannerParams

    cam = h20t_thermal_640()
    p = thermography_params(PlannerParams(max_view_angle_deg=45.0, standoff_max_m=40.0, gsd_target_mm_px=50.0),
                            ThermalSection(), cam)
    assert p.min_irradiance_w_m2 == 600.0 and p.max_view_angle_deg == 40.0
    assert abs(p.standoff_max_m - 0.030 * cam.fx) < 1e-9 and p.gsd_target_mm_px == 30.0
    with pytest.raises(PlanningError, match="max_gsd_mm_px"):
        thermography_params(PlannerParams(standoff_min_m=10.0), ThermalSection(max_gsd_mm_px=5.0), cam)


def test_thermal_mission_plans_only_when_the_modules_are_under_load():
    from datetime import datetime

    from inspector.config import load_mission
    from inspector.mission.planner import planner_from_mission

    cfg = load_mission(ROOT / "missions" / "ppa1-thermal.toml")
    planner = planner_from_mission(cfg)
    assert planner.camera.width == 640 and planner.params.min_irradiance_w_m2 >= 600.0
    noon = planner.plan(datetime.fromisoformat("2026-06-21T12:00:00+02:00"))
    assert noon.ok
    rp = noon.row_plan(1)
    assert rp.gsd_mm_px <= 30.0 and rp.view_angle_deg <= 30.0
    early = planner.plan(datetime.fromisoformat("2026-06-21T07:00:00+02:00"))
    assert not early.ok and "irradiance" in early.refusal_message()
    w = early.suggested_window
    assert w is not None and w.start.hour >= 8 and w.end.hour <= 18

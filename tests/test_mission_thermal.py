"""mission.camera = "both": localize on RGB, radiometric patches from the simulated H20T thermal camera.

The offline tests check the RGB -> thermal patch mapping against the thermal renderer's own truth;
the flight test flies a short mission on the embedded simulator and checks the radiometric
patches against the thermal truth the simulation records (truth/thermal_conditions.json,
truth/defects.csv).
"""

from __future__ import annotations

import csv
import json
import math

import cv2
import numpy as np
import pytest

from inspector.camera import look_at
from inspector.errors import ConfigError
from inspector.frames import ThreadedSource
from inspector.plant import LayoutSpec, generate_layout
from inspector.thermal import celsius_from_dn, h20t_rig, h20t_thermal_640
from inspector.types import Pose
from inspector.vision.thermal_patches import (ThermalPatcher, ThermalPatchParams, ThermalPatchStore,
                                              patch_statistics)
from tests.mission_helpers import missing_files, run_sim, short_mission


# --------------------------------------------------------------------------- offline


@pytest.fixture(scope="module")
def thermal_scene():
    from sitl.render_thermal import ThermalRenderer
    from sitl.thermal import ThermalConditions, ThermalWorld
    from sitl.world import Appearance, Lighting, World

    spec = LayoutSpec(benches_cols=((8,),), lines_per_bench=2)
    plant = generate_layout(spec, "thermal-map", (14.0, 50.0, 300.0))
    world = World.random(plant, 3, appearance=Appearance(ground_kind="grass"),
                         lighting=Lighting.from_sun_angles(160.0, 55.0))
    tw = ThermalWorld.create(world, ThermalConditions(), seed=3)
    cam = h20t_thermal_640()
    ren = ThermalRenderer(tw, cam, seed=3)
    b = plant.benches(0)[0]
    target = b.corners_m.mean(axis=0)
    n = plant.row_normal(0)
    pose_rgb = look_at(target + 17.0 * n, target)
    rig = h20t_rig()
    t_c, truth = ren.render_c_with_truth(rig.thermal_pose(pose_rgb), t_s=0.0, noise=False)
    return plant, tw, cam, rig, pose_rgb, t_c, truth


def test_thermal_patcher_maps_model_corners_onto_the_rendered_modules(thermal_scene, tmp_path):
    from inspector.camera import h20t_wide_1080p, project_points

    plant, tw, cam, rig, pose_rgb, t_c, truth = thermal_scene
    rgb = h20t_wide_1080p()
    patcher = ThermalPatcher(ThermalPatchStore(tmp_path, ThermalPatchParams()), rig, cam, rgb)
    assert len(truth.visible_ids) >= 10
    dn = np.round((t_c + 273.15) / 0.01).astype(np.uint16)
    for i, mid, q_true in zip(truth.visible_idx, truth.visible_ids, truth.visible_corners_px):
        q = patcher.thermal_quad(pose_rgb, plant.corners_m[i])
        assert np.abs(q - q_true).max() < 0.05, mid  # exact geometry: only the rig is between them
    # a pose 0.25 m off sideways: the RGB detection centre pulls the quad back onto the module
    off = Pose(pose_rgb.r_world_from_cam, pose_rgb.position_m + 0.25 * pose_rgb.r_world_from_cam[:, 0])
    errs_raw, errs_fix = [], []
    for i, q_true in zip(truth.visible_idx, truth.visible_corners_px):
        ctr_rgb, _ = project_points(rgb, pose_rgb, plant.centers_m[i][None])
        errs_raw.append(np.abs(patcher.thermal_quad(off, plant.corners_m[i]) - q_true).max())
        errs_fix.append(np.abs(patcher.thermal_quad(off, plant.corners_m[i], tuple(ctr_rgb[0])) - q_true).max())
    assert min(errs_raw) > 10.0 and max(errs_fix) < 1.5, (errs_raw, errs_fix)
    # 0.7 module widths off: the detection is more than half a module from the projection; the quad
    # as projected would cover the neighbour, so the frame gives no patch of the module
    far = Pose(pose_rgb.r_world_from_cam, pose_rgb.position_m + 0.7 * 0.992 * pose_rgb.r_world_from_cam[:, 0])
    i = truth.visible_idx[len(truth.visible_idx) // 2]
    ctr_rgb, _ = project_points(rgb, pose_rgb, plant.centers_m[i][None])
    assert patcher.thermal_quad(far, plant.corners_m[i]) is not None  # in front of the camera
    assert patcher.thermal_quad(far, plant.corners_m[i], tuple(ctr_rgb[0])) is None
    m = plant.modules[i]
    assert not patcher.offer(dn, 6, 0.5, far, plant.ids[i], m.row, plant.corners_m[i], m.width_m, m.height_m,
                             tuple(ctr_rgb[0]))
    assert patcher.n_refused == 1 and patcher.n_kept == 0
    # the radiometric patches hold the rendered temperatures of the modules they claim
    for i, mid in zip(truth.visible_idx, truth.visible_ids):
        ctr_rgb, _ = project_points(rgb, pose_rgb, plant.centers_m[i][None])
        m = plant.modules[i]
        assert patcher.offer(dn, 7, 1.0, off, mid, m.row, plant.corners_m[i], m.width_m, m.height_m,
                             tuple(ctr_rgb[0]))
    rows = patcher.store.close()
    assert len(rows) == len(truth.visible_ids) and patcher.n_kept == len(rows)
    for r in rows:
        i = plant.index(r["module_id"])
        surface_c = float(tw.modules.nominal_k[i]) - 273.15
        # apparent (emissivity 0.85, sky reflection) below the surface, far above ambient and the ground
        assert surface_c - 8.0 < r["mean_c"] < surface_c, (r, surface_c)
        tiff = cv2.imread(str(tmp_path / r["file"]), cv2.IMREAD_UNCHANGED)
        assert tiff.dtype == np.uint16
    means = np.array([r["mean_c"] for r in rows])
    assert means.std() < 0.6  # one bench, same irradiance: a wrong quad (ground, gaps) would spread them


class _FakeThermalSource(ThreadedSource):
    provides_thermal = True

    def __init__(self):
        super().__init__("fake")
        self.k = 0

    def _capture(self):
        if self.k >= 2:
            return None
        self.k += 1
        return np.zeros((4, 4, 3), np.uint8), None, float(self.k), np.full((2, 3), 30000, np.uint16), self.k + 0.01


def test_frames_carry_the_thermal_frame_of_the_same_trigger():
    src = _FakeThermalSource()
    src.start()
    src._thread.join(2.0)
    f = src.latest()
    assert f.thermal_dn.dtype == np.uint16 and f.thermal_dn.shape == (2, 3)
    assert abs(f.thermal_t_s - f.t_s - 0.01) < 1e-9
    assert abs(float(celsius_from_dn(f.thermal_dn[0, 0])) - 26.85) < 1e-3


def test_both_without_a_thermal_source_fails_before_flying(tmp_path):
    from inspector.config import load_mission
    from inspector.mission.controller import MissionRun, check_thermal_source

    toml = short_mission(tmp_path / "m", mission_extra='camera = "both"')
    cfg = load_mission(toml)
    mr = MissionRun(cfg, None, None, None, None, "edge", object(), tmp_path)
    with pytest.raises(ConfigError, match="mission.camera = 'both'.*no thermal frames"):
        check_thermal_source(mr)
    mr.camera = _FakeThermalSource()
    mr.thermal_rig, mr.thermal_cam = h20t_rig(), h20t_thermal_640()
    assert check_thermal_source(mr) is True


def test_thermal_only_needs_a_thermal_primary_source(tmp_path):
    """camera = "thermal" localizes on the thermal frames: a source whose frames are RGB (with a
    thermal frame riding along) would fly another mission, so it is refused before flying."""
    from inspector.config import load_mission
    from inspector.mission.controller import MissionRun, check_thermal_source

    cfg = load_mission(short_mission(tmp_path / "m", mission_extra='camera = "thermal"'))
    mr = MissionRun(cfg, None, None, None, None, "edge", _FakeThermalSource(), tmp_path)
    mr.thermal_rig, mr.thermal_cam = h20t_rig(), h20t_thermal_640()
    with pytest.raises(ConfigError, match="mission.camera = 'thermal'.*frames are RGB"):
        check_thermal_source(mr)
    mr.camera.primary = "thermal"
    assert check_thermal_source(mr) is True
    mr.camera = object()  # no thermal frames at all (a cv2 camera of `inspector fly`)
    with pytest.raises(ConfigError, match="mission.camera = 'thermal'.*no thermal frames"):
        check_thermal_source(mr)


class _States:
    """A fixed vehicle state for the simulated camera."""

    def __init__(self, st):
        self.st = st

    def latest(self):
        import dataclasses
        import time

        return dataclasses.replace(self.st, t_monotonic_s=time.monotonic())


def test_thermal_primary_camera_delivers_the_thermal_view_with_its_own_truth():
    """SimCamera(primary="thermal"): the frame image is the 8-bit AGC view of the radiometric frame
    of the same trigger, the truth is the thermal camera's (its pose through the rig, the modules
    it sees), and no RGB frame is rendered."""
    from inspector.camera import camera_rotation_from_gimbal, project_points
    from inspector.thermal import thermal_view
    from sitl.camera import CameraState, SimCamera, SimCameraParams
    from sitl.render_thermal import ThermalRenderer
    from sitl.thermal import ThermalConditions, ThermalWorld
    from sitl.world import Appearance, Lighting, World

    spec = LayoutSpec(benches_cols=((8,),), lines_per_bench=2)
    plant = generate_layout(spec, "thermal-primary", (14.0, 50.0, 300.0))
    world = World.random(plant, 3, appearance=Appearance(ground_kind="grass"),
                         lighting=Lighting.from_sun_angles(160.0, 55.0))
    tw = ThermalWorld.create(world, ThermalConditions(), seed=3)
    cam, rig = h20t_thermal_640(), h20t_rig()
    target = plant.benches(0)[0].corners_m.mean(axis=0)
    pose_rgb = look_at(target + 17.0 * plant.row_normal(0), target)
    # the gimbal angles of that pose (yaw, pitch, roll), checked by rebuilding the rotation
    fwd = pose_rgb.r_world_from_cam[:, 2]
    yaw = math.degrees(math.atan2(fwd[0], fwd[1]))
    pitch = math.degrees(math.asin(fwd[2]))
    r = camera_rotation_from_gimbal(yaw, pitch, 0.0)
    assert np.allclose(r[:, 2], fwd, atol=1e-9)
    lon, lat, alt = world.truth.frame.to_geodetic(pose_rgb.position_m)
    st = CameraState(float(lat), float(lon), float(alt), np.zeros(3), yaw, pitch, 0.0, 0.0)
    src = SimCamera(world, cam, _States(st), SimCameraParams(rate_hz=20.0, latency_s=0.0, noise=False),
                    seed=3, thermal_renderer=ThermalRenderer(tw, cam, seed=3), rig=rig, primary="thermal")
    assert src.renderer is None and src.provides_thermal
    src.start()
    try:
        f = None
        for _ in range(200):
            f = src.latest()
            if f is not None:
                break
            import time
            time.sleep(0.02)
    finally:
        src.stop()
    assert f is not None, src.error
    assert f.image.shape == (cam.height, cam.width, 3) and f.image.dtype == np.uint8
    assert f.thermal_dn.shape == (cam.height, cam.width) and f.thermal_dn.dtype == np.uint16
    assert f.thermal_t_s == f.t_s  # the H20T rig has no time offset: one trigger
    # the view is the AGC view of the frame's own temperatures (the radiometric frame rounds to 0.01 K)
    view = thermal_view(celsius_from_dn(f.thermal_dn))
    assert np.mean(np.abs(view.astype(int) - f.image.astype(int))) < 0.6
    expect = rig.thermal_pose(Pose(r, pose_rgb.position_m))
    assert np.allclose(f.truth.pose_true.position_m, expect.position_m, atol=1e-6)
    assert np.allclose(f.truth.pose_true.r_world_from_cam, expect.r_world_from_cam, atol=1e-9)
    assert len(f.truth.visible_ids) >= 8
    # the truth corners are the thermal camera's projections of the listed modules
    idx = [plant.ids.index(i) for i in f.truth.visible_ids]
    px, _ = project_points(cam, expect, plant.corners_m[idx].reshape(-1, 3))
    assert np.allclose(px.reshape(-1, 4, 2), f.truth.visible_corners_px, atol=1e-6)
    # the modules are warmer than the ground around them in the view
    m = np.zeros(f.image.shape[:2], np.uint8)
    for q in f.truth.visible_corners_px:
        cv2.fillConvexPoly(m, np.round(q).astype(np.int32), 255)
    g = f.image[..., 0]
    assert g[m > 0].mean() > g[m == 0].mean() + 20


def test_thermal_mission_detector_is_the_thermal_net(tmp_path):
    from inspector.config import load_mission
    from inspector.mission.inspection import build_detector
    from inspector.weights import load_manifest

    cfg = load_mission(short_mission(tmp_path / "m", mission_extra='camera = "thermal"'))
    cam = h20t_thermal_640()
    plant = generate_layout(LayoutSpec(benches_cols=((8,),), lines_per_bench=2), "p", (14.0, 50.0, 300.0))
    det = build_detector(cfg, "unet", cam, plant, camera="thermal")
    e = load_manifest().entry("unet_thermal")
    assert det.net.entry.name == "unet_thermal"
    assert det.net.content_wh == (e.content_width, e.content_height)
    edge = build_detector(cfg, "edge", cam, plant, camera="thermal")
    from inspector.vision.edge import EdgeParams

    assert edge.params == EdgeParams.preset("thermal", max_dim_px=edge.params.max_dim_px)
    assert edge.params != EdgeParams(max_dim_px=edge.params.max_dim_px)
    with pytest.raises(Exception, match="no YOLO weights for thermal"):
        build_detector(cfg, "yolo", cam, plant, camera="thermal")


# --------------------------------------------------------------------------- flight


def _thermal_mission(folder, camera: str = "both", cols: int = 12):
    toml = short_mission(folder, cols=cols, mission_extra=f'camera = "{camera}"')
    # the bench must fit the thermal image (planner: 17.1 m); 1280 px keeps the RGB GSD under 25 mm/px there
    text = (toml.read_text().replace("standoff_m = 12.0", "standoff_m = 0.0")
            .replace("width = 960", "width = 1280").replace("height = 540", "height = 720"))
    toml.write_text(text)
    return toml


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_short_thermal_mission_writes_radiometric_patches(tmp_path):
    from sitl.thermal import read_defects_csv

    out = tmp_path / "run"
    rc, s, log = run_sim(_thermal_mission(tmp_path / "m"), out)
    assert s, log[-3000:]
    assert not missing_files(out), missing_files(out)
    assert s["landed"] is True and s["outcome"] == "completed", s
    assert s["modules_with_verified_patch"] >= 0.95 * s["modules_total"], s
    assert s["thermal_modules_with_patch"] >= 0.95 * s["modules_total"], s
    with open(out / "thermal_patches.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == s["thermal_modules_with_patch"]
    truth = json.loads((out / "truth" / "thermal_conditions.json").read_text())
    defects = read_defects_csv((out / "truth" / "defects.csv").read_text())
    assert len(defects) == 4
    bad = {d.module_id for d in defects}
    nominal = truth["module_nominal_c"]
    amb = truth["conditions"]["ambient_c"]
    eps = truth["conditions"]["glass_emissivity"]
    t_sky_k = truth["sky_hemispherical_c"] + 273.15
    for r in rows:
        tiff = cv2.imread(str(out / r["file"]), cv2.IMREAD_UNCHANGED)
        assert tiff is not None and tiff.dtype == np.uint16, r["file"]
        mean_c = float(r["mean_c"])
        # the file holds the temperatures the table was computed from
        assert abs(patch_statistics(tiff, ThermalPatchParams().inset_frac).mean_c - mean_c) < 0.011
        if r["module_id"] in bad:
            continue
        # apparent temperature of healthy glass: eps T_s^4 + (1 - eps) T_sky^4, the sky between the zenith
        # and the hemispherical value; the module's own surface temperature from the truth
        ts_k = nominal[r["module_id"]] + 273.15
        lo = (eps * ts_k ** 4 + (1 - eps) * (truth["sky_zenith_c"] + 273.15) ** 4) ** 0.25 - 273.15
        hi = (eps * ts_k ** 4 + (1 - eps) * t_sky_k ** 4) ** 0.25 - 273.15
        assert lo - 1.0 < mean_c < hi + 1.0, (r, lo, hi)
        assert mean_c > amb + 5.0
    by_rank = sorted(rows, key=lambda r: int(r["rank"]))
    top = {r["module_id"] for r in by_rank[:len(bad)]}
    assert top == bad, [(r["module_id"], r["delta_max_k"]) for r in by_rank[:6]]
    assert [t["module_id"] for t in s["thermal_top5"]][:4] == [r["module_id"] for r in by_rank[:4]]
    assert "Thermal (radiometric patches)" in (out / "report.md").read_text()
    assert rc == 0


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_thermal_only_mission_localizes_on_the_thermal_frames(tmp_path):
    """camera = "thermal": no RGB frame is rendered; the thermal U-Net's detections on the 8-bit
    view drive the association, PnP (thermal intrinsics) and the guidance, and the patches of
    both kinds come from the thermal frames. The ids are checked against the simulator's truth."""
    out = tmp_path / "run"
    toml = _thermal_mission(tmp_path / "m")
    toml.write_text(toml.read_text().replace('camera = "both"', 'camera = "thermal"'))
    rc, s, log = run_sim(toml, out, "--detector", "unet")
    assert s, log[-3000:]
    assert not missing_files(out), missing_files(out)
    assert s["landed"] is True and s["outcome"] == "completed", s
    cam = json.loads((out / "camera.json").read_text())
    assert (cam["width"], cam["height"]) == (640, 512)  # the pipeline's camera is the thermal one
    assert s["modules_with_verified_patch"] >= 0.95 * s["modules_total"], s
    assert s["modules_with_wrong_patch"] == 0, s
    assert s["association_id_accuracy"] >= 0.999, s
    assert s["thermal_modules_with_patch"] >= 0.95 * s["modules_total"], s
    kept = sorted((out / "patches").rglob("*.png"))  # (the store keeps the best few per module)
    assert kept
    patch = cv2.imread(str(kept[0]), cv2.IMREAD_UNCHANGED)
    assert patch is not None and patch.ndim == 3 and np.ptp(patch[..., 0].astype(int) - patch[..., 2]) == 0  # grey view
    with open(out / "thermal_patches.csv") as fh:
        rows = list(csv.DictReader(fh))
    tiff = cv2.imread(str(out / rows[0]["file"]), cv2.IMREAD_UNCHANGED)
    assert tiff.dtype == np.uint16
    from sitl.thermal import read_defects_csv

    bad = {d.module_id for d in read_defects_csv((out / "truth" / "defects.csv").read_text())}
    top = {r["module_id"] for r in sorted(rows, key=lambda r: int(r["rank"]))[:len(bad)]}
    assert top == bad
    assert rc == 0

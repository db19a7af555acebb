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


def test_thermal_only_is_refused_rather_than_flown_on_rgb(tmp_path):
    from inspector.config import load_mission
    from inspector.mission.controller import MissionRun, check_thermal_source

    cfg = load_mission(short_mission(tmp_path / "m", mission_extra='camera = "thermal"'))
    mr = MissionRun(cfg, None, None, None, None, "edge", _FakeThermalSource(), tmp_path)
    mr.thermal_rig, mr.thermal_cam = h20t_rig(), h20t_thermal_640()
    with pytest.raises(ConfigError, match="mission.camera = 'thermal'.*use mission.camera = 'both'"):
        check_thermal_source(mr)


# --------------------------------------------------------------------------- flight


def _thermal_mission(folder):
    toml = short_mission(folder, mission_extra='camera = "both"')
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

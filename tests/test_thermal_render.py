"""Thermal renderer: geometric exactness, modelled defect deltas, emissivity fall-off at grazing
angles, sun reflection, radiometric scale, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from inspector.camera import inside_image, look_at, project_points
from inspector.plant import LayoutSpec, generate_layout
from inspector.thermal import celsius_from_dn, h20t_thermal_640
from sitl.render_thermal import ThermalRenderer
from sitl.thermal import (K0, Defect, ThermalConditions, ThermalWorld, apparent_temperature_k, cell_quad_fractions,
                          glass_emissivity, read_defects_csv, defects_csv)
from sitl.world import Appearance, Lighting, World

CAM = h20t_thermal_640()


def _plant():
    spec = LayoutSpec(benches_cols=((12, 12), (12, 12), (12, 12)), lines_per_bench=2, row_pitch_m=7.0,
                      type_pattern=("light", "dark"))
    return generate_layout(spec, "thermal-test", (14.0, 50.0, 300.0))


def _pose(plant, row, along_m, dist_m, el_deg=45.0, yaw_off_deg=-20.0, target=None):
    b0 = plant.benches(row)[0]
    n = plant.row_normal(row)
    ax = plant.row_axis(row)
    target = b0.left_end_m + ax * along_m if target is None else target
    face = np.array([n[0], n[1], 0.0]) / np.linalg.norm(n[:2])
    el, yo = np.radians(el_deg), np.radians(yaw_off_deg)
    d = np.cos(el) * (np.cos(yo) * face + np.sin(yo) * ax) + np.array([0.0, 0.0, np.sin(el)])
    return look_at(target + dist_m * d, target)


def _bilinear(img, u, v):
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - u0, v - v0
    a = img[v0, u0] * (1 - fu) + img[v0, u0 + 1] * fu
    b = img[v0 + 1, u0] * (1 - fu) + img[v0 + 1, u0 + 1] * fu
    return a * (1 - fv) + b * fv


@pytest.fixture(scope="module")
def plant():
    return _plant()


def test_projected_corners_match_rendered_module_outlines_within_1px(plant):
    """Uniform hot modules (frames as hot as the cells) on a cool ground: the steepest temperature
    rise across every module edge lies where the truth corners project."""
    cond = ThermalConditions(frame_fraction=1.0, frame_emissivity=0.85, cell_sigma_k=0.0, module_sigma_k=0.0)
    world = World(plant, Appearance(ground_kind="grass"), Lighting.from_sun_angles(200.0, 50.0))
    ren = ThermalRenderer(ThermalWorld.create(world, cond, seed=1), CAM, seed=3)
    assert any(CAM.dist)
    pose = _pose(plant, 1, 6.0, 11.0)
    img, truth = ren.render_c_with_truth(pose, noise=False, sun_reflection=False)
    assert len(truth.visible_ids) >= 6
    errs, radii = [], []
    offs = np.arange(-3.0, 3.0001, 0.05)
    for i in truth.visible_idx:
        c3 = plant.corners_m[i]
        centre_px, _ = project_points(CAM, pose, c3.mean(axis=0)[None])
        for k in range(4):
            a, b = c3[k], c3[(k + 1) % 4]
            pts = np.array([0.5 * (a + b), 0.49 * a + 0.51 * b, 0.51 * a + 0.49 * b])
            px, _ = project_points(CAM, pose, pts)
            tan = (px[1] - px[2]) / np.linalg.norm(px[1] - px[2])
            nrm = np.array([-tan[1], tan[0]])
            if nrm @ (centre_px[0] - px[0]) < 0:
                nrm = -nrm
            line = px[0][None, :] + offs[:, None] * nrm[None, :]
            if not inside_image(CAM, line, 2.0).all():
                continue
            prof = _bilinear(img.astype(np.float64), line[:, 0], line[:, 1])
            if prof[offs > 1.5].mean() - prof[offs < -1.5].mean() < 4.0:
                continue
            grad = np.gradient(np.convolve(prof, np.ones(5) / 5, mode="same"))
            sel = np.abs(offs) <= 2.0
            errs.append(abs(offs[sel][np.argmax(grad[sel])]))
            radii.append(np.hypot(*(px[0] - (CAM.cx, CAM.cy))))
    errs = np.array(errs)
    print(f"edges={errs.size} median={np.median(errs):.3f} p95={np.percentile(errs, 95):.3f} max={errs.max():.3f} px")
    assert errs.size >= 20
    assert max(radii) > 250, "no edge measured near the image corners (distortion)"
    assert np.median(errs) <= 0.3 and errs.max() <= 1.0


def test_truth_is_the_projection_of_the_true_plant(plant):
    world = World.random(plant, 4, appearance=Appearance(ground_kind="soil"))
    ren = ThermalRenderer(ThermalWorld.create(world, seed=2), CAM, seed=1)
    pose = _pose(plant, 1, 10.0, 12.0)
    _, truth = ren.render_c_with_truth(pose)
    px, depth = project_points(CAM, pose, plant.corners_m[truth.visible_idx].reshape(-1, 3))
    np.testing.assert_allclose(truth.visible_corners_px.reshape(-1, 2), px, atol=1e-9)
    assert (depth > 0).all() and inside_image(CAM, px).all() and len(truth.visible_ids) > 5


def _cell_centre_px(plant, pose, mid, ix, iy):
    i = plant.index(mid)
    m, c = plant.modules[i], plant.corners_m[i]
    q = cell_quad_fractions(ix, iy, m.width_m, m.height_m).mean(axis=0)
    p = c[0] + q[0] * (c[1] - c[0]) + q[1] * (c[3] - c[0])
    px, _ = project_points(CAM, pose, p[None])
    return px[0]


def _mirror_sky_k(tw, pose, point_m, normal):
    d = point_m - pose.position_m
    d /= np.linalg.norm(d)
    r = d - 2 * (d @ normal) * normal
    return float(tw.sky_k(math.asin(r[2]))), math.degrees(math.acos(abs(d @ normal)))


def test_defect_modules_are_hotter_by_the_modelled_delta(plant):
    cond = ThermalConditions(cell_sigma_k=0.0, module_sigma_k=0.0)
    world = World(plant, Appearance(ground_kind="gravel"), Lighting.from_sun_angles(200.0, 50.0))
    b = plant.bench(1, 0)
    hot, opn, healthy = plant.modules[b.grid[0, 4]].id, plant.modules[b.grid[0, 6]].id, plant.modules[b.grid[0, 5]].id
    defects = (Defect(hot, "hot_cell", 20.0, ((2, 4, 20.0),)), Defect(opn, "open_module", 4.0, ()))
    tw = ThermalWorld.create(world, cond, seed=0, defects=defects)
    ren = ThermalRenderer(tw, CAM, seed=0)
    target = plant.module(healthy).center_m
    pose = _pose(plant, 1, 0.0, 8.0, el_deg=60.0, yaw_off_deg=0.0, target=target)
    img = ren.render_c(pose, noise=False, sun_reflection=False).astype(np.float64)
    n = plant.row_normal(1)
    t_nom = float(tw.modules.nominal_k[plant.index(hot)])
    for mid, dk, (ix, iy) in ((hot, 20.0, (2, 4)), (opn, 4.0, (2, 4))):
        u, v = _cell_centre_px(plant, pose, mid, ix, iy)
        ru, rv = _cell_centre_px(plant, pose, healthy, ix, iy)
        measured = _bilinear(img, np.array([u]), np.array([v]))[0] - _bilinear(img, np.array([ru]), np.array([rv]))[0]
        t_refl, view = _mirror_sky_k(tw, pose, plant.module(mid).center_m, n)
        eps = glass_emissivity(view, cond.glass_emissivity)
        expected = float(apparent_temperature_k(t_nom + dk, eps, t_refl) - apparent_temperature_k(t_nom, eps, t_refl))
        print(mid, dk, f"measured {measured:.3f} K expected {expected:.3f} K")
        assert expected > 0.85 * dk  # apparent deltas are slightly smaller than surface deltas (eps < 1)
        assert abs(measured - expected) < 0.25


def test_emissivity_falloff_lowers_apparent_temperature_at_grazing_angles(plant):
    cond = ThermalConditions(cell_sigma_k=0.0, module_sigma_k=0.0)
    world = World(plant, Appearance(ground_kind="grass"), Lighting.from_sun_angles(200.0, 50.0))
    tw = ThermalWorld.create(world, cond, seed=0)
    ren = ThermalRenderer(tw, CAM, seed=0)
    n = plant.row_normal(1)
    mid = plant.modules[plant.bench(1, 1).grid[0, 6]].id
    target = plant.module(mid).center_m
    side = np.cross(n, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    res = {}
    for view_deg in (30.0, 75.0):
        a = math.radians(view_deg)
        cam = target + 9.0 * (math.cos(a) * n + math.sin(a) * side)  # tilt towards the row axis (no occlusion)
        pose = look_at(cam, target)
        img = ren.render_c(pose, noise=False, sun_reflection=False).astype(np.float64)
        u, v = _cell_centre_px(plant, pose, mid, 3, 5)
        measured = _bilinear(img, np.array([u]), np.array([v]))[0] + K0
        t_refl, view = _mirror_sky_k(tw, pose, target, n)
        t_s = float(tw.modules.nominal_k[plant.index(mid)])
        expected = float(tw.expected_apparent_k(t_s, view, t_refl))
        no_falloff = float(apparent_temperature_k(t_s, cond.glass_emissivity, t_refl))
        res[view_deg] = (measured, no_falloff)
        print(view_deg, f"apparent {measured - K0:.2f} degC, model {expected - K0:.2f} degC, surface {t_s - K0:.2f}")
        assert abs(measured - expected) < 0.3
    # at 30 deg the emissivity is the normal one; at 75 deg the fall-off (eps 0.85 -> 0.64) costs
    # several kelvin against the same scene with a constant emissivity, and the module looks cooler
    assert abs(res[30.0][0] - res[30.0][1]) < 0.3
    assert res[75.0][0] < res[75.0][1] - 2.5
    assert res[75.0][0] < res[30.0][0] - 1.0


def test_sun_reflection_appears_at_the_mirror_point(plant):
    light = Lighting.from_sun_angles(180.0, 45.0)
    world = World(plant, Appearance(ground_kind="gravel"), light)
    tw = ThermalWorld.create(world, ThermalConditions(cell_sigma_k=0.0), seed=0)
    ren = ThermalRenderer(tw, CAM, seed=0)
    n = plant.row_normal(1)
    s = light.sun
    r = 2 * (n @ s) * n - s
    target = plant.module(plant.modules[plant.bench(1, 1).grid[0, 6]].id).center_m
    pose = look_at(target + 12.0 * r, target)
    diff = ren.render_c(pose, noise=False) - ren.render_c(pose, noise=False, sun_reflection=False)
    assert diff.max() > 0.8 * tw.cond.sun_reflection_k
    v, u = np.unravel_index(np.argmax(diff), diff.shape)
    px, _ = project_points(CAM, pose, target[None])
    assert np.hypot(u - px[0, 0], v - px[0, 1]) < 15


def test_radiometric_frames_and_determinism(plant):
    world = World(plant, Appearance(), Lighting.from_sun_angles(200.0, 50.0))
    tw = ThermalWorld.create(world, seed=5, defects_per_kind=1)
    ren = ThermalRenderer(tw, CAM, seed=7)
    pose = _pose(plant, 1, 8.0, 12.0)
    c = ren.render_c(pose, t_s=1.0)
    dn = ren.render_radiometric(pose, t_s=1.0)
    assert dn.dtype == np.uint16 and dn.shape == (512, 640)
    np.testing.assert_allclose(celsius_from_dn(dn), c, atol=0.0051)
    assert np.array_equal(dn, ThermalRenderer(tw, CAM, seed=7).render_radiometric(pose, t_s=1.0))
    assert not np.array_equal(dn, ren.render_radiometric(pose, t_s=1.5))
    clean = ren.render_c(pose, noise=False)
    noise = c - clean
    assert 0.03 < float(np.std(noise - np.median(noise))) < 0.15  # NETD 50 mK + FPN
    # healthy modules in the sun are well above ambient, the sky well below it
    assert np.median(clean) > tw.cond.ambient_c + 5.0


def test_thermal_frames_are_identical_across_processes(tmp_path):
    # the same seed renders the same frame in another interpreter with another string-hash seed
    # (a str mixed into the texture seed's hash() made every process draw other textures)
    import subprocess
    import sys
    from pathlib import Path

    code = (
        "import sys, numpy as np\n"
        "from tests.test_thermal_render import _plant, _pose, CAM\n"
        "from sitl.render_thermal import ThermalRenderer\n"
        "from sitl.thermal import ThermalWorld\n"
        "from sitl.world import Appearance, Lighting, World\n"
        "plant = _plant()\n"
        "tw = ThermalWorld.create(World(plant, Appearance(), Lighting.from_sun_angles(200.0, 50.0)), seed=5)\n"
        "np.save(sys.argv[1], ThermalRenderer(tw, CAM, seed=7).render_radiometric(_pose(plant, 1, 8.0, 12.0), t_s=1.0))\n")
    repo = Path(__file__).resolve().parents[1]
    frames = []
    for hash_seed in ("1", "2"):
        out = tmp_path / f"dn_{hash_seed}.npy"
        env = {"PYTHONHASHSEED": hash_seed, "PATH": "/usr/bin:/bin", "PYTHONPATH": str(repo)}
        subprocess.run([sys.executable, "-c", code, str(out)], cwd=repo, env=env, check=True, timeout=120)
        frames.append(np.load(out))
    assert np.array_equal(frames[0], frames[1])


def test_defects_csv_round_trip_and_seeding(plant):
    world = World(plant)
    tw = ThermalWorld.create(world, seed=3, defects_per_kind=2, defect_rows=[1])
    assert sorted(d.kind for d in tw.defects) == sorted(["hot_cell", "hot_substring", "open_module", "pid"] * 2)
    assert len({d.module_id for d in tw.defects}) == 8
    assert all(plant.module(d.module_id).row == 1 for d in tw.defects)
    back = read_defects_csv(defects_csv(tw.defects))
    for a, b in zip(tw.defects, back):
        assert a.module_id == b.module_id and a.kind == b.kind and abs(a.delta_k - b.delta_k) < 1e-3
        assert len(a.cells) == len(b.cells)
    # the open-module excess is the power not delivered: eta * G / (U0 + U1 v)
    d = [x for x in tw.defects if x.kind == "open_module"][0]
    g = float(tw.modules.poa_w_m2[plant.index(d.module_id)])
    assert abs(d.delta_k - 0.18 * g / (25.0 + 6.84 * 2.0)) < 1e-9


def test_thermal_flight_folder_is_a_valid_flight_with_radiometric_frames(tmp_path):
    import cv2

    from inspector.cli import main
    from inspector.record import read_flight
    from sitl.thermal import read_defects_csv

    out = tmp_path / "ppa1t"
    assert main(["dataset", "make", "ppa1-thermal", "--out", str(out), "--frames", "20", "--no-progress"]) == 0
    fl = read_flight(out)
    assert fl.camera.width == 640 and fl.camera.height == 512 and len(fl.frames) == 20
    img = fl.load_frame(2)
    assert img.shape[:2] == (512, 640)
    dn = cv2.imread(str(out / "frames_radiometric" / "000002.png"), cv2.IMREAD_UNCHANGED)
    assert dn.dtype == np.uint16 and dn.shape == (512, 640)
    t_c = celsius_from_dn(dn)
    assert 10.0 < float(np.median(t_c)) < 70.0
    defects = read_defects_csv((out / "truth" / "defects.csv").read_text())
    assert sorted(d.kind for d in defects) == ["hot_cell", "hot_substring", "open_module", "pid"]
    from inspector.plant import load_plant

    plant = load_plant(fl.plant_path)
    assert all(plant.module(d.module_id).row == fl.inspected_row for d in defects)
    assert fl.truth is not None and len(fl.truth.pose_frame) == 20
    n_vis = 0
    for k in range(20):  # the pass starts before the first bench end: modules come into view later
        ids, corners = fl.truth.visible_in(k)
        n_vis += len(ids)
        assert inside_image(fl.camera, corners.reshape(-1, 2)).all()
    assert n_vis >= 1

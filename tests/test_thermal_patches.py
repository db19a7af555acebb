"""Radiometric patches: 16-bit TIFF round trip, statistics, and a rendered pass in which every
seeded defect's module ranks in the top 1 % by delta temperature."""

from __future__ import annotations

import csv

import cv2
import numpy as np
import pytest

from inspector.camera import look_at
from inspector.plant import LayoutSpec, generate_layout
from inspector.thermal import celsius_from_dn, dn_from_celsius, h20t_thermal_640
from inspector.vision.patches import view_geometry
from inspector.vision.thermal_patches import (ThermalPatchParams, ThermalPatchStore, patch_statistics,
                                              radiometric_patch, row_deltas, top_fraction, write_tiff16)
from sitl.render_thermal import ThermalRenderer
from sitl.thermal import ThermalConditions, ThermalWorld
from sitl.world import Appearance, Lighting, World


def test_tiff16_round_trip_and_statistics(tmp_path):
    t = np.full((60, 100), 40.0)
    t[30:34, 50:54] = 55.0  # a hot spot
    t[5, 5] = 90.0  # one bad pixel: removed by the median before the max
    dn = dn_from_celsius(t)
    write_tiff16(tmp_path / "p.tiff", dn)
    back = cv2.imread(str(tmp_path / "p.tiff"), cv2.IMREAD_UNCHANGED)
    assert back.dtype == np.uint16 and np.array_equal(back, dn)
    s = patch_statistics(back, 0.0)
    assert abs(s.max_c - 55.0) < 0.011 and abs(s.mean_c - (40.0 + 15.0 * 16 / 6000 + 50.0 / 6000)) < 0.02
    assert abs(patch_statistics(back, 0.06).max_c - 55.0) < 0.011


def test_row_deltas_use_each_rows_median():
    rows = {"a": 0, "b": 0, "c": 0, "d": 1, "e": 1}
    d = row_deltas(rows, {"a": 40.0, "b": 41.0, "c": 45.0, "d": 30.0, "e": 32.0})
    assert d == {"a": -1.0, "b": 0.0, "c": 4.0, "d": -1.0, "e": 1.0}


def test_radiometric_patch_keeps_temperatures():
    t = np.full((512, 640), 30.0)
    quad = np.array([[200.0, 100.0], [300.0, 110.0], [290.0, 300.0], [195.0, 290.0]])
    mask = np.zeros((512, 640), np.uint8)
    cv2.fillConvexPoly(mask, quad.astype(np.int32), 1)
    t[mask > 0] = 47.5
    p = radiometric_patch(dn_from_celsius(t), quad, 1.0, 1.7, ThermalPatchParams())
    assert p.dtype == np.uint16 and p.shape == (102, 60)
    core = celsius_from_dn(p[6:-6, 4:-4])
    assert np.abs(core - 47.5).max() < 0.02


@pytest.mark.slow
def test_seeded_defects_rank_in_the_top_percent_on_a_rendered_pass(tmp_path):
    """One 400-module row, one defect of each kind; fly a pass, keep each module's best patch from
    the radiometric frames and rank by max temperature minus the row median."""
    spec = LayoutSpec(benches_cols=((50, 50, 50, 50),), lines_per_bench=2, type_pattern=("light", "dark"))
    plant = generate_layout(spec, "thermal-rank", (14.0, 50.0, 300.0))
    assert len(plant) == 400
    world = World.random(plant, 11, appearance=Appearance(ground_kind="soil"),
                         lighting=Lighting.from_sun_angles(160.0, 55.0))
    tw = ThermalWorld.create(world, ThermalConditions(ambient_c=22.0, wind_m_s=3.0, dni_w_m2=800.0), seed=11,
                             defects_per_kind=1)
    cam = h20t_thermal_640()
    ren = ThermalRenderer(tw, cam, seed=11)
    store = ThermalPatchStore(tmp_path, ThermalPatchParams())
    n = plant.row_normal(0)
    ax = plant.row_axis(0)
    face = np.array([n[0], n[1], 0.0]) / np.linalg.norm(n[:2])
    b0, b3 = plant.benches(0)[0], plant.benches(0)[-1]
    mid_h = 0.5 * (b0.corners_m[0] + b0.corners_m[3])
    length = float((b3.right_end_m - b0.left_end_m) @ ax)
    el = np.radians(50.0)
    d = np.cos(el) * face + np.array([0.0, 0.0, np.sin(el)])
    frame = 0
    for s in np.arange(-2.0, length + 2.0, 4.0):
        target = mid_h + ax * s
        pose = look_at(target + 18.0 * d, target)
        t_c, truth = ren.render_c_with_truth(pose, t_s=0.2 * frame)
        dn = dn_from_celsius(t_c)
        for i, mid, quad in zip(truth.visible_idx, truth.visible_ids, truth.visible_corners_px):
            m = plant.modules[i]
            dist, view, gsd = view_geometry(pose, plant.corners_m[i], cam.fx)
            store.offer(mid, m.row, frame, 0.2 * frame, radiometric_patch(dn, quad, m.width_m, m.height_m,
                                                                          store.params), dist, view, gsd)
        frame += 1
    rows = store.close()
    print(f"{frame} frames, {len(rows)} modules with a patch")
    assert len(rows) >= 0.97 * len(plant)
    top = top_fraction(rows, 0.01)
    assert len(top) == 4
    by_id = {r["module_id"]: r for r in rows}
    for dfc in tw.defects:
        r = by_id[dfc.module_id]
        print(dfc.kind, dfc.module_id, f"delta_max {r['delta_max_k']} K rank {r['rank']}")
        assert dfc.module_id in top, f"{dfc.kind} {dfc.module_id} ranked {r['rank']}"
    healthy = [r["delta_max_k"] for r in rows if r["module_id"] not in {x.module_id for x in tw.defects}]
    assert max(healthy) < 2.0
    # the CSV holds the same table and the TIFFs hold temperatures
    with open(tmp_path / "thermal_patches.csv") as f:
        table = list(csv.DictReader(f))
    assert len(table) == len(rows) and int(table[0]["rank"]) == 1
    best = cv2.imread(str(tmp_path / table[0]["file"]), cv2.IMREAD_UNCHANGED)
    assert best.dtype == np.uint16
    assert abs(patch_statistics(best, store.params.inset_frac).mean_c - float(table[0]["mean_c"])) < 0.01

"""Patches: rectification geometry, quality criteria, best-N store on a synthetic scene."""

import csv
import json

import cv2
import numpy as np
import pytest

from inspector.camera import CameraModel, look_at, project_points
from inspector.plant import LayoutSpec, generate_layout
from inspector.vision.patches import PatchParams, PatchStore, module_patch, rectify_patch, view_geometry

CAM = CameraModel(960, 540, 700.0, 700.0, 479.5, 269.5)


def _scene():
    plant = generate_layout(LayoutSpec(benches_cols=((6,),), lines_per_bench=2), "t", (14.4, 50.1, 300.0))
    m = plant.modules[plant.index("0-0-0-2")]
    pose = look_at(m.center_m + 10.0 * m.normal, m.center_m)
    img = np.full((CAM.height, CAM.width, 3), 40, np.uint8)
    px, _ = project_points(CAM, pose, m.corners_m)
    # left half of the module bright, right half dark: checks orientation of the rectified patch
    tl, tr, br, bl = px
    cv2.fillPoly(img, [np.round(np.array([tl, (tl + tr) / 2, (bl + br) / 2, bl]) * 16).astype(np.int32)], (220, 220, 220), cv2.LINE_AA, 4)
    cv2.fillPoly(img, [np.round(np.array([(tl + tr) / 2, tr, br, (bl + br) / 2]) * 16).astype(np.int32)], (90, 90, 90), cv2.LINE_AA, 4)
    noise = np.random.default_rng(0).integers(0, 20, img.shape, dtype=np.uint8)
    return plant, m, pose, cv2.add(img, noise)


def test_frontal_view_geometry_is_exact():
    plant, m, pose, _ = _scene()
    dist, view, gsd = view_geometry(pose, m.corners_m, CAM.fx)
    assert dist == pytest.approx(10.0, abs=1e-9)
    assert view == pytest.approx(0.0, abs=1e-5)
    assert gsd == pytest.approx(1000 * 10.0 / 700.0, rel=1e-9)


def test_rectified_patch_keeps_module_orientation():
    plant, m, pose, img = _scene()
    patch, q, quad = module_patch(img, CAM, pose, m.corners_m, m.width_m, m.height_m, PatchParams())
    assert q.valid, q.reason
    w = patch.shape[1]
    left, right = patch[:, : w // 2 - 3].mean(), patch[:, w // 2 + 3 :].mean()
    assert left > 200 and right < 120  # TL->TR of the patch is the module's left->right


def test_shifted_projection_is_refined_onto_the_detection_centre():
    plant, m, pose, img = _scene()
    true_px, _ = project_points(CAM, pose, m.corners_m)
    bad_pose = look_at(pose.position_m + np.array([0.3, 0.0, 0.0]), m.center_m + np.array([0.3, 0.0, 0.0]))
    _, _, quad = module_patch(img, CAM, bad_pose, m.corners_m, m.width_m, m.height_m, PatchParams(),
                              detected_center_px=tuple(true_px.mean(axis=0)))
    assert np.abs(quad - true_px).max() < 1.0


def test_oblique_view_is_rejected_by_view_angle():
    plant, m, _, img = _scene()
    side = m.center_m + 10.0 * (np.cos(np.radians(50)) * m.normal + np.sin(np.radians(50)) * (m.corners_m[1] - m.corners_m[0]) / m.width_m)
    pose = look_at(side, m.center_m)
    _, q, _ = module_patch(img, CAM, pose, m.corners_m, m.width_m, m.height_m, PatchParams(max_view_angle_deg=30))
    assert not q.valid and "view angle" in q.reason
    assert q.view_angle_deg == pytest.approx(50.0, abs=0.01)


def test_store_keeps_best_n_and_writes_as_it_goes(tmp_path):
    plant, m, pose, img = _scene()
    store = PatchStore(tmp_path, PatchParams(keep_best=2))
    patch, q, _ = module_patch(img, CAM, pose, m.corners_m, m.width_m, m.height_m, PatchParams())
    blurred = cv2.GaussianBlur(patch, (9, 9), 3)
    from inspector.vision.patches import focus_measure, PatchQuality
    qs = [PatchQuality(q.distance_m, q.view_angle_deg, q.gsd_mm_px + d, q.focus, 0.0, 1.0, True, "") for d in (3.0, 1.0, 2.0)]
    for frame, qq in enumerate(qs):
        store.offer(m.id, frame, 0.1 * frame, pose, patch, qq)
    files = sorted(p.name for p in (tmp_path / "patches" / m.id).iterdir())
    assert files == ["000001.png", "000002.png"]  # gsd +3 was pushed out and deleted
    rows = list(csv.DictReader(open(tmp_path / "patches.csv")))
    assert len(rows) == 3  # every accepted patch is logged as it came
    doc = store.write_coverage(plant, [m.id, "0-0-1-0"])
    props = {f["properties"]["id"]: f["properties"] for f in doc["features"]}
    assert props[m.id]["status"] == "ok" and props[m.id]["frame"] == 1
    assert props["0-0-1-0"]["status"] == "missing"
    assert json.loads((tmp_path / "coverage.geojson").read_text())["features"][0]["geometry"]["type"] == "Polygon"
    store.close()

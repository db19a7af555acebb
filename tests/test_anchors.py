"""Bench gaps and bench ends on synthetic rendered flights (truth quads -> detections)."""

import numpy as np
import pytest

from tests import scenes
from inspector.camera import project_points
from inspector.vision.anchors import detect_anchors, hist_distance, patch_histogram
from inspector.vision.structure import infer_structure


@pytest.fixture(scope="module")
def world():
    return scenes.make_plant(), scenes.small_camera()


def _frames(plant, cam, start_m, n, direction=1, drop_p=0.03, seed=0, step_m=0.33):
    rng = np.random.default_rng(seed)
    for k, pose in enumerate(scenes.flight_poses(plant, 1, start_m, step_m, n, standoff_m=16, wobble_deg=0.5,
                                                 direction=direction)):
        tf = scenes.truth_frame(plant, cam, pose, gap_rows=(1,))
        img = scenes.render(plant, cam, pose, seed=k)
        dets = scenes.detections_from_truth(tf, rng, noise_px=1.0, drop_p=drop_p, n_false=2, cam=cam)
        yield k, tf, img, detect_anchors(s := infer_structure(dets, cam, (direction, 0.0)), img, cam.width, cam.height), s


@pytest.mark.parametrize("direction,start", [(1, 8.0), (-1, 27.0)])
def test_gap_detection_rate_and_point_accuracy(world, direction, start):
    plant, cam = world
    possible = found = false_gaps = 0
    errs = []
    for k, tf, img, a, s in _frames(plant, cam, start, 30, direction, step_m=0.5):
        pts = np.array([g.point_px for g in a.gaps]).reshape(-1, 2)
        for g in tf.gaps:
            possible += 1
            if len(pts):
                d = np.linalg.norm(pts - [g[3], g[4]], axis=1)
                if d.min() < 8.0:
                    found += 1
                    errs.append(d.min())
        # confirmed gaps of the inspected row (the middle row group) far from every true gap
        # centre (also those whose bench ends are not all fully visible)
        all_true, _ = project_points(cam, tf.pose, np.array([g.center_m for g in plant.bench_gaps(1)]))
        mid = [gi for gi, g in enumerate(s.rows) if abs(np.mean([s.lines[li].offset_px for li in g]) - cam.cy) < 60]
        for g in a.gaps:
            if g.row_group in mid and np.linalg.norm(all_true - g.point_px, axis=1).min() > 8:
                false_gaps += 1
    assert possible >= 40
    assert found / possible >= 0.97, (found, possible)
    assert false_gaps <= 0.05 * possible  # measured 0-2 of ~47 (joints next to the image border)
    assert np.median(errs) < 2.5  # gap centre at mid-height between the facing bench ends [px]


def test_missed_module_is_not_a_gap(world):
    plant, cam = world
    pose = scenes.flight_poses(plant, 1, 12.0, 0.33, 1, standoff_m=16)[0]
    tf = scenes.truth_frame(plant, cam, pose, gap_rows=(1,))
    img = scenes.render(plant, cam, pose)
    rng = np.random.default_rng(0)
    dets, truth = scenes.detections_from_truth(tf, rng, noise_px=0.5, cam=cam, return_truth=True)
    # drop every 4th module of row 1 that is not next to a bench gap
    keep = []
    for d, t in zip(dets, truth):
        m = plant.modules[t] if t >= 0 else None
        if m is not None and m.row == 1 and 2 <= m.col <= 7 and m.col % 4 == 0:
            continue
        keep.append(d)
    s = infer_structure(keep, cam)
    assert sum(c.wide for c in s.gap_candidates) >= 4
    a = detect_anchors(s, img, cam.width, cam.height)
    pts = np.array([g.point_px for g in a.gaps])
    for g in a.gaps:
        assert any(np.hypot(g.point_px[0] - t[3], g.point_px[1] - t[4]) < 8 for t in tf.gaps) or g.row_group != 1
    assert len(pts) >= len(tf.gaps)


def test_bench_end_found_within_3_frames_of_coming_into_view(world):
    plant, cam = world
    first_visible = first_found = None
    start_ids = set(plant.ids[i] for i in plant.bench_end_modules(1)[0])
    for k, tf, img, a, s in _frames(plant, cam, -11.0, 20):
        vis = {plant.ids[i] for i in tf.visible_idx}
        if first_visible is None and start_ids <= vis:
            first_visible = k
        ends = [e for e in a.ends if e.side == "start"
                and abs(np.mean([s.lines[li].offset_px for li in s.rows[e.row_group]]) - cam.cy) < 60]
        if first_found is None and ends:
            first_found = k
    assert first_visible is not None
    assert first_found is not None and first_found - first_visible <= 3


def test_no_bench_end_mid_row(world):
    plant, cam = world
    for k, tf, img, a, s in _frames(plant, cam, 12.0, 6):
        assert a.ends == ()


def test_histogram_distance():
    img = np.zeros((100, 100), np.uint8)
    img[:, 50:] = 200
    h1 = patch_histogram(img, np.array([20.0, 50.0]), np.array([1.0, 0.0]), 10, 10)
    h2 = patch_histogram(img, np.array([80.0, 50.0]), np.array([1.0, 0.0]), 10, 10)
    assert hist_distance(h1, h1) < 1e-6
    assert hist_distance(h1, h2) > 0.99
    assert patch_histogram(img, np.array([2.0, 50.0]), np.array([1.0, 0.0]), 10, 10) is None

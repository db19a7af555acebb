"""The vectorised per-frame paths (issue 6 speed work) against straightforward per-item
reference implementations: they must give the same numbers, not just similar ones."""

import math

import cv2
import numpy as np
import pytest

from tests import scenes
from inspector.camera import h20t_wide_1080p, look_at, project_points
from inspector.estimation.pnp import pose_covariance, so3_exp
from inspector.types import Pose
from inspector.vision.anchors import patch_histogram
from inspector.vision.association import RowChain
from inspector.vision.postprocess import (OrientedBox, box_from_cv_rect, boxes_from_mask, normalise_cv_rects,
                                          rect_corners, rects_from_mask)


def _blob_mask(seed: int, h: int = 135, w: int = 240, n: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """A mask of rotated rectangles (some touching, some tiny) and a probability map."""
    rng = np.random.default_rng(seed)
    mask = np.zeros((h, w), np.uint8)
    for _ in range(n):
        c = rng.uniform([0, 0], [w, h])
        size = rng.uniform(1.5, 18.0, 2)
        ang = rng.uniform(-60, 60)
        pts = cv2.boxPoints((tuple(c), tuple(size), float(ang)))
        cv2.fillPoly(mask, [np.round(pts).astype(np.int32)], 1)
    prob = np.clip(mask * 0.9 + rng.uniform(0, 0.1, mask.shape), 0, 1).astype(np.float32)
    return mask, prob


def _reference_boxes(mask, prob, open_px, grow_px, min_area_px, grow_frac):
    """The per-component loop the detector used before vectorisation."""
    m = (np.asarray(mask) > 0).astype(np.uint8)
    if open_px > 0:
        k = np.ones((2 * open_px + 1, 2 * open_px + 1), np.uint8)
        m = cv2.dilate(cv2.erode(m, k), k)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=4)
    sums = np.bincount(labels.ravel(), weights=np.asarray(prob, np.float64).ravel(), minlength=n)
    scores = sums / np.maximum(stats[:, cv2.CC_STAT_AREA], 1)
    out = []
    for i in range(1, n):
        if stats[i, cv2.CC_STAT_AREA] < min_area_px:
            continue
        x, y, w, h = (int(stats[i, j]) for j in range(4))
        sub = (labels[y:y + h, x:x + w] == i).astype(np.uint8)
        contours, _ = cv2.findContours(sub, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cnt = max(contours, key=len).reshape(-1, 2).astype(np.float32) + np.float32([x, y])
        box = box_from_cv_rect(cv2.minAreaRect(cnt))
        g = grow_px + grow_frac * min(box.size_px)
        box = OrientedBox(box.center_px, (box.size_px[0] + 2 * g, box.size_px[1] + 2 * g), box.angle_rad)
        out.append((box, cnt, float(scores[i])))
    return out


@pytest.mark.parametrize("seed,open_px,grow_frac", [(0, 1, 0.0), (1, 0, 0.125), (2, 1, 0.05)])
def test_rects_from_mask_equals_per_component_loop(seed, open_px, grow_frac):
    mask, prob = _blob_mask(seed)
    ref = _reference_boxes(mask, prob, open_px, 0.5, 4, grow_frac)
    got = boxes_from_mask(mask, prob, open_px, 0.5, 4, grow_frac)
    assert len(ref) == len(got) > 10
    for (b0, c0, s0), (b1, c1, s1) in zip(ref, got):
        assert b0 == b1  # exact: same floats
        assert np.array_equal(c0, c1) and s0 == s1
    r = rects_from_mask(mask, prob, open_px, 0.5, 4, grow_frac)
    corners = rect_corners(r.center_px, r.size_px, r.angle_rad)
    for k, (b0, _, _) in enumerate(ref):
        assert np.array_equal(corners[k], b0.corners())


def test_rects_from_empty_mask():
    r = rects_from_mask(np.zeros((20, 30), np.uint8))
    assert len(r) == 0 and r.center_px.shape == (0, 2)


def test_normalise_cv_rects_matches_box_from_cv_rect():
    rng = np.random.default_rng(5)
    rects = [((float(x), float(y)), (float(w), float(h)), float(a)) for x, y, w, h, a in
             zip(*rng.uniform([0, 0, 1, 1, -180], [100, 100, 40, 40, 180], (200, 5)).T)]
    rects += [((1.0, 2.0), (3.0, 4.0), a) for a in (-90.0, -45.0, 0.0, 45.0, 90.0, 135.0)]  # boundaries
    c, wh, a = normalise_cv_rects(np.array([r[0] for r in rects]), np.array([r[1] for r in rects]),
                                  np.array([r[2] for r in rects]))
    for k, r in enumerate(rects):
        b = box_from_cv_rect(r)
        assert (c[k, 0], c[k, 1]) == b.center_px and (wh[k, 0], wh[k, 1]) == b.size_px
        assert a[k] == b.angle_rad and -math.pi / 4 < a[k] <= math.pi / 4


def _reference_covariance(cam, pose, world_m, sigma_px):
    n = world_m.shape[0]
    jac = np.empty((2 * n, 6))
    for k in range(6):
        d = np.zeros(6)
        h = 1e-6 if k < 3 else 1e-5
        d[k] = h
        cols = []
        for sgn in (1.0, -1.0):
            px, _ = project_points(cam, Pose(so3_exp(sgn * d[:3]) @ pose.r_world_from_cam,
                                             pose.position_m + sgn * d[3:]), world_m)
            cols.append(px.reshape(-1))
        jac[:, k] = (cols[0] - cols[1]) / (2 * h)
    return sigma_px**2 * np.linalg.inv(jac.T @ jac)


def test_batched_pose_covariance_equals_per_pose_projection():
    cam = h20t_wide_1080p()
    pose = look_at(np.array([1.0, -12.0, 8.0]), np.array([3.0, 0.0, 0.5]))
    rng = np.random.default_rng(1)
    pts = rng.uniform([-6, -2, 0], [10, 2, 1.5], (40, 3))
    ref = _reference_covariance(cam, pose, pts, 0.7)
    got = pose_covariance(cam, pose, pts, 0.7)
    assert np.allclose(got, ref, rtol=1e-9, atol=0.0)


def test_best_step_equals_step_ratio_search():
    plant = scenes.make_plant(benches=(6, 4, 7))
    ch = RowChain(plant, 1)

    def ref(r, k, sgn):  # the search as written before (via step_ratio)
        best, err = 1, float("inf")
        for n in range(1, max(4, int(round(r)) + 2) + 1):
            e = abs(ch.step_ratio(k, n, sgn) - r) if 0 <= k < len(ch) else abs(n * 1.0 - r)
            if not np.isfinite(e):
                e = abs(n * 1.02 - r) + 0.5
            if e < err:
                best, err = n, e
        return best

    rng = np.random.default_rng(2)
    for r, k, sgn in zip(rng.uniform(0.5, 7.0, 400), rng.integers(-3, len(ch) + 3, 400), rng.choice([-1, 1], 400)):
        assert ch.best_step(float(r), int(k), int(sgn)) == ref(float(r), int(k), int(sgn))


def test_patch_histogram_equals_numpy_quad_version():
    rng = np.random.default_rng(4)
    gray = rng.integers(0, 256, (200, 300), dtype=np.uint8)
    for _ in range(100):
        c = rng.uniform([0, 0], [300, 200])
        along = rng.normal(size=2)
        hl, hh = rng.uniform(2, 40, 2)
        a = along / np.linalg.norm(along)
        n = np.array([-a[1], a[0]])
        quad = np.array([c - a * hl - n * hh, c + a * hl - n * hh, c + a * hl + n * hh, c - a * hl + n * hh])
        x0, y0 = np.floor(quad.min(axis=0)).astype(int)
        x1, y1 = np.ceil(quad.max(axis=0)).astype(int) + 1
        got = patch_histogram(gray, c, along, hl, hh, 16)
        if x0 < 0 or y0 < 0 or x1 > 300 or y1 > 200:
            assert got is None
            continue
        roi = gray[y0:y1, x0:x1]
        mask = np.zeros(roi.shape, np.uint8)
        cv2.fillPoly(mask, [np.round(quad - [x0, y0]).astype(np.int32)], 255)
        hist = cv2.calcHist([roi], [0], mask, [16], [0, 256]).ravel()
        assert np.array_equal(got, hist / float(hist.sum()))
    assert patch_histogram(gray, np.array([np.nan, 5.0]), np.array([1.0, 0.0]), 3, 3) is None


def test_localizer_total_counts_the_detector_once():
    from inspector.estimation.localizer import Correspondences, Localizer
    from inspector.types import Detections

    plant = scenes.make_plant()
    empty = Correspondences((), np.zeros((0, 2)), np.zeros((0, 3)))
    loc = Localizer(plant, scenes.small_camera(), associator=lambda *a: empty)
    dets = Detections((), {"pre": 100.0, "infer": 200.0, "post": 300.0, "total": 600.0}, "unet")
    t = loc.process(0, 0.0, dets).timings_ms
    assert t["det_total"] == 600.0 and 600.0 <= t["total"] < 700.0  # not 1200 (det_total + its stages)
    t2 = loc.process(1, 0.1, Detections((), {"pre": 100.0, "infer": 200.0}, "x")).timings_ms
    assert 300.0 <= t2["total"] < 400.0  # without a detector total: its stages

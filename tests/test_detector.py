"""Detector protocol, registry, input validation and the shared rectangle helpers."""

from __future__ import annotations

import importlib.util

import cv2
import numpy as np
import pytest

from inspector.errors import ConfigError, DetectorInputError
from inspector.types import Detections
from inspector.vision.detector import Detector, StageClock, check_image, make_detector
from inspector.vision.postprocess import (OrientedBox, box_from_contour_hull, box_from_cv_rect,
                                          boxes_from_mask, map_box, mask_to_image_affine,
                                          order_corners, quad_iou)
from tests.test_unet import brightness_net


@pytest.mark.parametrize("angle_deg", [-44.0, -30.0, -5.0, 0.0, 7.5, 30.0, 44.0])
@pytest.mark.parametrize("wh", [(40.0, 90.0), (90.0, 40.0)])
def test_cv_rect_normalisation_keeps_width_edge_near_x(angle_deg, wh):
    truth = OrientedBox((100.0, 80.0), wh, np.radians(angle_deg))
    pts = truth.corners().astype(np.float32)
    box = box_from_cv_rect(cv2.minAreaRect(pts))
    assert -np.pi / 4 < box.angle_rad <= np.pi / 4
    assert abs(box.angle_rad - truth.angle_rad) < 1e-3
    np.testing.assert_allclose(box.size_px, wh, atol=1e-3)
    np.testing.assert_allclose(box.corners(), truth.corners(), atol=1e-3)


def test_corners_are_tl_tr_br_bl():
    c = OrientedBox((10.0, 20.0), (4.0, 2.0), 0.0).corners()
    np.testing.assert_allclose(c, [[8, 19], [12, 19], [12, 21], [8, 21]])


@pytest.mark.parametrize("angle_deg", [-40.0, 0.0, 25.0])
def test_order_corners_from_any_permutation(angle_deg):
    truth = OrientedBox((50.0, 50.0), (30.0, 12.0), np.radians(angle_deg)).corners()
    rng = np.random.default_rng(1)
    for _ in range(5):
        np.testing.assert_allclose(order_corners(truth[rng.permutation(4)]), truth, atol=1e-9)


def test_quad_iou_known_values():
    a = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    assert quad_iou(a, a) == pytest.approx(1.0)
    assert quad_iou(a, a + [5, 0]) == pytest.approx(50 / 150)
    assert quad_iou(a, a + [20, 0]) == 0.0


def test_mask_boxes_and_affine_mapping():
    # a 12x20 block of mask pixels at mask factor 8 -> exact image-resolution rectangle
    mask = np.zeros((135, 240), np.uint8)
    mask[30:50, 100:112] = 1
    (box, contour, score), = boxes_from_mask(mask, open_px=1, grow_px=0.5)
    assert score == 1.0 and contour.shape[1] == 2
    np.testing.assert_allclose(box.size_px, (12.0, 20.0), atol=1e-4)
    img_box = map_box(box, mask_to_image_affine((135, 240), (1080, 1920)))
    # mask pixels 100..111 cover image pixels 800..895 (centres), i.e. edges 799.5..895.5
    np.testing.assert_allclose(img_box.corners()[0], [799.5, 239.5], atol=1e-3)
    np.testing.assert_allclose(img_box.size_px, (96.0, 160.0), atol=1e-3)


def test_convex_hull_rectangle_of_concave_contour():
    # an L-shaped contour: its hull's minimum-area rectangle is the bounding rectangle
    c = np.array([[0, 0], [30, 0], [30, 5], [5, 5], [5, 20], [0, 20]], np.float32)
    box = box_from_contour_hull(c)
    np.testing.assert_allclose(sorted(box.size_px), [20.0, 30.0], atol=1e-4)


def test_check_image_messages():
    with pytest.raises(DetectorInputError, match="dtype"):
        check_image(np.zeros((100, 100, 3), np.uint16))
    with pytest.raises(DetectorInputError, match=r"\(100, 100\)"):
        check_image(np.zeros((100, 100), np.uint8))
    with pytest.raises(DetectorInputError, match="numpy"):
        check_image(None)
    with pytest.raises(DetectorInputError, match="too small"):
        check_image(np.zeros((4, 4, 3), np.uint8))
    img = np.zeros((100, 120, 3), np.uint8)
    assert check_image(img) is img


def test_stage_clock_total_covers_stages():
    clock = StageClock()
    sum(range(10000))
    clock.lap("pre")
    clock.lap("infer")
    t = clock.done()
    assert t["total"] >= t["pre"] + t["infer"] - 1e-9


def test_registry_builds_by_name_and_rejects_unknown(tmp_path):
    det = make_detector("unet", weights=brightness_net(tmp_path / "b.onnx"), threads=1)
    assert isinstance(det, Detector) and det.name == "unet"
    assert isinstance(det.detect(np.zeros((270, 480, 3), np.uint8)), Detections)
    with pytest.raises(ConfigError, match="sift"):
        make_detector("sift")


@pytest.mark.skipif(importlib.util.find_spec("inspector.vision.edge") is None,
                    reason="inspector/vision/edge.py (edge engineer) not in the tree yet")
def test_registry_knows_edge():
    det = make_detector("edge")
    assert det.name == "edge"


def test_mask_boxes_grow_in_proportion_to_size():
    # two blocks eroded by 10 % of their width per side: grow_frac = 0.1 / 0.8 restores both
    mask = np.zeros((200, 300), np.uint8)
    truth = [(20, 20, 10, 30), (100, 40, 40, 80)]  # x, y, w, h of the un-eroded modules
    for x, y, w, h in truth:
        e = int(round(0.1 * w))
        mask[y + e:y + h - e, x + e:x + w - e] = 1
    boxes = boxes_from_mask(mask, open_px=0, grow_px=0.5, grow_frac=0.1 / 0.8, min_area_px=1)
    assert len(boxes) == 2
    for (box, _, _), (x, y, w, h) in zip(sorted(boxes, key=lambda b: b[0].center_px[0]), truth):
        np.testing.assert_allclose(box.center_px, (x + w / 2 - 0.5, y + h / 2 - 0.5), atol=1e-3)
        np.testing.assert_allclose(box.size_px, (w, h), atol=0.6)
    fixed = boxes_from_mask(mask, open_px=0, grow_px=0.5, min_area_px=1)
    big = max(fixed, key=lambda b: b[0].size_px[0])[0]
    assert big.size_px[0] < 40 - 6  # without grow_frac the big block stays 8 px too narrow

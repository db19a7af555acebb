"""Scoring functions against hand-made truth with known answers."""

import json

import numpy as np
import pytest

from inspector.camera import camera_rotation_from_gimbal
from inspector.evaluation import (METRIC_FIELDS, compute_metrics, json_safe, match_quads, orientation_errors_deg,
                                  position_errors_m, quad_iou, score_detections, score_gaps, stage_stats_ms,
                                  summarize_pnp)


def box(x, y, w=50.0, h=100.0):
    return np.array([[x, y], [x + w, y], [x + w, y + h], [x, y + h]], float)


def test_quad_iou_known_values():
    assert quad_iou(box(0, 0), box(0, 0)) == pytest.approx(1.0)
    assert quad_iou(box(0, 0), box(25, 0)) == pytest.approx(1 / 3)  # half overlap: 2500 / 7500
    assert quad_iou(box(0, 0), box(100, 0)) == 0.0
    assert quad_iou(box(0, 0), box(0, 0)[::-1]) == pytest.approx(1.0)  # order-independent


def test_match_is_one_to_one_with_iou_threshold():
    truth = np.array([box(0, 0), box(60, 0), box(120, 0)])
    det = np.array([box(2, 1), box(3, 2), box(80, 0), box(500, 500)])  # dup, shifted 20 px (IoU 0.43), stray
    m = match_quads(det, truth)
    assert [(i, j) for i, j, _ in m.pairs] in ([(0, 0)], [(1, 0)])
    assert len(m.unmatched_det) == 3 and m.unmatched_truth == (1, 2)
    m = match_quads(det, truth, iou_min=0.4)
    assert {j for _, j, _ in m.pairs} == {0, 1}


def test_detection_success_false_positives_and_border_exclusion():
    truth = {0: np.array([box(100, 100), box(160, 100)]), 1: np.array([box(100, 100)]), 2: np.zeros((0, 4, 2))}
    det = {0: np.array([box(101, 100), box(600, 300), box(0, 100)]),  # hit, false positive, border partial
           1: np.zeros((0, 4, 2)),
           2: np.array([box(300, 300)])}  # false positive
    ids_det = {0: ["0-0-0-1", None, None]}
    ids_truth = {0: ["0-0-0-1", "0-0-0-2"]}
    s = score_detections([0, 1, 2], det, truth, 1920, 1080, det_ids=ids_det, truth_ids=ids_truth)
    assert (s.possible, s.detected, s.false_positives, s.frames) == (3, 1, 2, 3)
    assert s.success == pytest.approx(1 / 3) and s.fp_per_frame == pytest.approx(2 / 3)
    assert s.id_accuracy == 1.0
    s = score_detections([1], det, truth, 1920, 1080)  # only processed frames count
    assert (s.possible, s.detected) == (1, 0)


def test_gap_scoring_with_pixel_tolerance():
    truth = {0: np.array([[500.0, 400.0]]), 1: np.array([[800.0, 420.0], [1500.0, 430.0]])}
    det = {0: np.array([[520.0, 405.0]]),  # 20.6 px: hit
           1: np.array([[860.0, 420.0], [1501.0, 430.0]])}  # 60 px off (a module pitch): miss + FP; hit
    g = score_gaps([0, 1], det, truth, tol_px=25.0)
    assert (g.possible, g.detected, g.false_positives) == (3, 2, 1)
    g = score_gaps([0, 1], det, truth, tol_px=15.0)
    assert g.detected == 1


def test_position_orientation_and_pnp_summary():
    est = {0: np.array([0.0, 0.0, 0.0]), 1: np.array([3.0, 4.0, 0.0]), 5: np.zeros(3)}
    tru = {0: np.array([0.0, 0.0, 1.0]), 1: np.zeros(3), 2: np.zeros(3)}
    assert np.allclose(position_errors_m(est, tru), [1.0, 5.0])
    r = {0: camera_rotation_from_gimbal(179.5, -30.0)}
    rt = {0: camera_rotation_from_gimbal(-179.5, -30.0)}
    assert orientation_errors_deg(r, rt)[0] == pytest.approx(1.0, abs=1e-6)  # yaw about the vertical, across the wrap
    p = summarize_pnp([1.0, np.nan, 3.0, 2.0], [2.5, 2.5, 2.5, 2.5], [0.5, np.nan, 12.0, np.nan], th_d_m=10.0)
    assert p.valid == 3 and p.valid_fraction == 0.75 and p.median_eps_r_px == 2.0
    assert p.eps_r_below_th_r == pytest.approx(2 / 3) and p.eps_d_below_th_d == 0.5 and p.mean_eps_d_m == 6.25


def test_stage_stats_and_metrics_document():
    t = [{"pnp": float(i), "filter": 0.1} for i in range(1, 101)]
    st = stage_stats_ms(t)
    assert st["pnp"]["median"] == pytest.approx(50.5) and st["pnp"]["p95"] == pytest.approx(95.05)
    s = score_detections([0], {0: np.array([box(0, 0)])}, {0: np.array([box(0, 0)])}, 100, 100, border_px=-10)
    m = compute_metrics(detection=s, gaps=None, pnp=summarize_pnp([1.0], [2.0], [0.1]),
                        kalman_err_m=np.array([0.1, 0.2, 0.3]), pnp_err_m=None, orientation_err_deg=None,
                        stage_ms=st)
    assert set(METRIC_FIELDS) <= set(m)
    assert m["modules_success"] == 1.0 and m["kalman_mean_err_m"] == pytest.approx(0.2)
    doc = json.loads(json.dumps(json_safe(m), allow_nan=False))
    assert doc["gaps_success"] is None and doc["pnp_mean_err_m"] is None

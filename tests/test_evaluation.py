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


def test_eval_command_scores_a_hand_made_run_folder(tmp_path):
    import argparse

    from inspector.camera import h20t_wide_1080p
    from inspector.commands import eval as eval_cmd
    from inspector.runfolder import RunWriter
    from inspector.types import Detections, ModuleDetection, Pose

    flight, run = tmp_path / "flight", tmp_path / "run"
    (flight / "truth").mkdir(parents=True)
    h20t_wide_1080p().save(flight / "camera.json")
    r = camera_rotation_from_gimbal(90.0, -30.0)
    q = Pose(r, np.zeros(3)).q_wxyz
    truth_rows, vis_rows, gap_rows = [], [], []
    for f in range(10):
        truth_rows.append(f"{f},{f / 3:.4f},{f * 0.3:.4f},0,10,{q[0]},{q[1]},{q[2]},{q[3]}")
        for k in range(3):
            b = box(100 + 60 * k, 200)
            vis_rows.append(f"{f},0-0-0-{k}," + ",".join(f"{v:.2f}" for v in b.reshape(-1)))
        gap_rows.append(f"{f},0,0,1,400.0,250.0")
    (flight / "truth" / "poses.csv").write_text("frame,t_s,x_m,y_m,z_m,qw,qx,qy,qz\n" + "\n".join(truth_rows) + "\n")
    (flight / "truth" / "visible.csv").write_text("frame,module_id,u0,v0,u1,v1,u2,v2,u3,v3\n" + "\n".join(vis_rows) + "\n")
    (flight / "truth" / "gaps.csv").write_text("frame,row,bench_a,bench_b,u_px,v_px\n" + "\n".join(gap_rows) + "\n")
    with RunWriter(run) as w:
        for f in range(10):
            mods = tuple(ModuleDetection(box(101 + 60 * k, 200), (0.0, 0.0), (50.0, 100.0), 0.0, 0.9) for k in range(2))
            gaps = [{"u_px": 405.0, "v_px": 250.0, "row": 0, "bench_a": 0, "bench_b": 1}] if f % 2 == 0 else []
            w.detections(f, f / 3, Detections(mods, {"infer": 3.0}), ["0-0-0-0", "0-0-0-2"], gaps=gaps,
                         extra={"localization": {"status": "pnp", "eps_r_px": 1.0 + 0.1 * f, "th_r_px": 2.0,
                                                 "eps_d_m": 0.2, "w_pnp": 0.32,
                                                 "timings_ms": {"pnp": 1.0, "filter": 0.1}}})
            w.pose(f, f / 3, Pose(r, np.array([f * 0.3 + 0.1, 0.0, 10.0])), "kalman", 1.0, 40)
            if f < 8:
                w.pose(f, f / 3, Pose(r, np.array([f * 0.3, 0.2, 10.0])), "pnp", 1.0, 40)
    args = argparse.Namespace(run=run, flight=flight, th_d=10.0, gap_tol_px=25.0, no_plots=False)
    assert eval_cmd.run(args) == 0
    m = json.loads((run / "metrics.json").read_text())
    assert set(METRIC_FIELDS) <= set(m)
    assert m["modules_success"] == pytest.approx(20 / 30)
    assert m["association_id_accuracy"] == pytest.approx(0.5)  # second detection claims 0-0-0-2, is 0-0-0-1
    assert m["gaps_success"] == pytest.approx(0.5)
    assert m["kalman_mean_err_m"] == pytest.approx(0.1, abs=1e-4)
    assert m["pnp_mean_err_m"] == pytest.approx(0.2, abs=1e-4)
    assert m["orientation_mean_err_deg"] == pytest.approx(0.0, abs=1e-3)
    assert m["pnp_valid"] == 1.0 and m["median_eps_r_px"] == pytest.approx(1.45)
    assert m["stage_ms"]["det_infer"]["median"] == 3.0
    assert (run / "trajectory_xy.png").stat().st_size > 1000 and (run / "metrics.md").exists()

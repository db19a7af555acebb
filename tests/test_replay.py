"""Replay: flight folder -> run folder, scored by eval against the simulator's truth.

One short PPA1 replica (20 frames, rendered once per module) is replayed with the `truth`
pseudo-detector. With exact quads the only remaining error is the model's: the plant the app
is given is the truth moved rigidly (removed in truth/poses.csv) plus a per-bench jitter
(truth/offset.json). PnP against a bench displaced by j puts the camera displaced by j, so the
Kalman position error must be that jitter vector -- the tests check exactly that, within 6 cm
(GNSS-driven prediction between PnP updates and the 0.2 deg/0.05 m telemetry noise).
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from inspector.camera import h20t_wide_1080p, look_at, project_points
from inspector.commands.eval import evaluate_run
from inspector.errors import ConfigError
from inspector.replay import ReplayOptions, crop_roi, cropped_camera, replay_flight, select_frames
from inspector.vision.truth_detector import TruthDetector, TruthDetectorParams, detection_from_quad

N_FRAMES = 20


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    from sitl.dataset import make_flight

    return make_flight("ppa1", tmp_path_factory.mktemp("flight") / "ppa1", frames=N_FRAMES, progress=False)


@pytest.fixture(scope="module")
def truth_run(flight, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "truth"
    s = replay_flight(flight, out, ReplayOptions(detector="truth"))
    return s, out


def _poses(path, source=None):
    out = {}
    for r in csv.DictReader(open(path)):
        if source is None or r.get("source") == source:
            out[int(r["frame"])] = np.array([float(r["x_m"]), float(r["y_m"]), float(r["z_m"])])
    return out


def test_truth_replay_writes_a_complete_run_folder(truth_run, flight):
    s, out = truth_run
    for name in ("detections.jsonl", "poses.csv", "events.log", "config.toml", "run.json", "telemetry.csv"):
        assert (out / name).is_file(), name
    meta = json.loads((out / "run.json").read_text())
    assert meta["flight"] == str(flight.resolve())
    assert meta["detector"] == "truth" and meta["inspected_row"] == 1
    assert s.frames_processed == N_FRAMES
    lines = [json.loads(x) for x in (out / "detections.jsonl").read_text().splitlines()]
    assert [d["frame"] for d in lines] == list(range(N_FRAMES))
    for d in lines:
        assert set(d) >= {"frame", "t_s", "modules", "gaps", "bench_end", "localization"}
        for m in d["modules"]:
            assert np.asarray(m["corners_px"]).shape == (4, 2)
            # associated modules belong to the inspected row only (neighbouring rows are filtered)
            assert m["module_id"] is None or m["module_id"].startswith("1-")
    # the flight starts at the row's first bench end: confirmed in the first frames
    assert any(d["bench_end"] for d in lines[:3])
    assert any(m["module_id"] is not None for m in lines[0]["modules"])
    rows = list(csv.DictReader(open(out / "poses.csv")))
    assert {r["source"] for r in rows} == {"kalman", "pnp"}
    assert len(_poses(out / "poses.csv", "kalman")) == N_FRAMES
    assert "association initialised" in (out / "events.log").read_text()


def test_truth_replay_scores_perfectly_and_its_error_is_the_model_jitter(truth_run, flight):
    _, out = truth_run
    m = evaluate_run(out, flight)
    assert m["frames"] == N_FRAMES
    assert m["modules_possible"] > 20 * N_FRAMES
    assert m["modules_success"] == pytest.approx(1.0, abs=1e-9)
    assert m["false_positives_per_frame"] == 0.0
    assert m["association_id_accuracy"] == pytest.approx(1.0)
    assert m["pnp_valid"] >= 0.95
    assert m["median_eps_r_px"] < 0.2  # exact quads: only the diagonal-centre approximation (<0.1 px)
    # the error is the displacement of the bench in view (1-0: the first 5 m of row 1) in the model
    jit = np.array(json.loads((flight / "truth" / "offset.json").read_text())["bench_jitter_m"]["1-0"])
    est = _poses(out / "poses.csv", "kalman")
    tru = _poses(flight / "truth" / "poses.csv")
    err = np.array([est[f] - tru[f] for f in sorted(est)])
    assert np.linalg.norm(err.mean(axis=0) - jit) < 0.06
    assert m["kalman_mean_err_m"] < np.linalg.norm(jit) + 0.06
    assert m["kalman_p90_err_m"] < np.linalg.norm(jit) + 0.1
    assert m["orientation_mean_err_deg"] < 1.0
    for stage in ("pnp", "filter", "tracking", "structure", "total"):
        assert stage in m["stage_ms"], stage


def test_select_frames_keeps_every_third_frame_of_a_jittered_15fps_stream():
    rng = np.random.default_rng(3)
    t = np.arange(60) / 15.0 + rng.normal(0, 0.002, 60)
    t.sort()
    assert select_frames(t, 5.0, 15.0).tolist() == list(range(0, 60, 3))
    assert select_frames(t, None).tolist() == list(range(60))
    assert select_frames(t, 15.0, 15.0).tolist() == list(range(60))
    # a rate that is not a divisor: frames 1/fps apart within one frame period
    k = select_frames(t, 4.0, 15.0)
    gaps = np.diff(t[k])
    assert len(k) == 16 and np.abs(gaps - 0.25).max() < 1 / 15
    with pytest.raises(ConfigError, match="above the flight"):
        select_frames(t, 30.0, 15.0)


def test_fps_option_subsamples_the_replay(flight, tmp_path):
    s = replay_flight(flight, tmp_path / "r", ReplayOptions(detector="truth", fps=1.5, max_frames=6))
    frames = [json.loads(x)["frame"] for x in (tmp_path / "r" / "detections.jsonl").read_text().splitlines()]
    assert frames == [0, 2, 4, 6, 8, 10]  # 3 fps flight at 1.5 fps, first 6 processed frames
    assert s.frames_processed == 6
    m = evaluate_run(tmp_path / "r", flight)
    assert m["frames"] == 6 and m["modules_success"] == pytest.approx(1.0)


def test_crop_keeps_the_central_band_and_eval_counts_only_inside_it(flight, tmp_path):
    cam = h20t_wide_1080p()
    roi = crop_roi(cam.width, cam.height, 0.2)
    assert roi == (384, 0, 1536, 1080)  # 20 % cut on each side (paper's PPA2 narrow variant)
    replay_flight(flight, tmp_path / "c", ReplayOptions(detector="truth", crop=0.2))
    meta = json.loads((tmp_path / "c" / "run.json").read_text())
    assert meta["roi_px"] == [384, 0, 1536, 1080]
    n_dets = 0
    for line in (tmp_path / "c" / "detections.jsonl").read_text().splitlines():
        for mm in json.loads(line)["modules"]:
            c = np.asarray(mm["corners_px"])  # written back in full-frame pixels
            assert (c[:, 0] >= 384).all() and (c[:, 0] <= 1535).all()
            n_dets += 1
    m_crop = evaluate_run(tmp_path / "c", flight)
    # possible = truth quads fully inside the band, counted independently here
    n_inside = n_all = 0
    for r in csv.DictReader(open(flight / "truth" / "visible.csv")):
        us = [float(r[f"u{i}"]) for i in range(4)]
        n_inside += int(min(us) >= 384 and max(us) <= 1535)
        n_all += 1
    assert m_crop["modules_possible"] == n_inside == n_dets
    assert 0 < n_inside < 0.8 * n_all
    assert m_crop["modules_success"] == pytest.approx(1.0)


def test_cropped_camera_projects_like_the_full_camera_shifted():
    cam = h20t_wide_1080p()
    roi = crop_roi(cam.width, cam.height, 0.2)
    cc = cropped_camera(cam, roi)
    assert (cc.width, cc.height) == (1152, 1080)
    pose = look_at(camera_m=(2.0, -12.0, 8.0), target_m=(0.0, 0.0, 1.0))
    pts = np.random.default_rng(0).uniform([-6, -2, 0], [6, 2, 2], (50, 3))
    full, _ = project_points(cam, pose, pts)
    crop, _ = project_points(cc, pose, pts)
    assert np.abs(crop + np.array([384.0, 0.0]) - full).max() < 1e-9


def test_truth_detector_centre_is_the_projected_module_centre():
    cam = h20t_wide_1080p()
    cam = type(cam)(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, (0.0, 0.0, 0.0, 0.0, 0.0))
    pose = look_at(camera_m=(5.0, -10.0, 7.0), target_m=(0.0, 0.0, 0.5))
    corners = np.array([[-0.5, 0.0, 1.0], [0.5, 0.0, 1.0], [0.5, -0.9, 0.2], [-0.5, -0.9, 0.2]])
    quad, _ = project_points(cam, pose, corners)
    centre, _ = project_points(cam, pose, corners.mean(axis=0)[None])
    d = detection_from_quad(quad)
    assert np.allclose(d.center_px, centre[0], atol=1e-6)
    assert np.linalg.norm(quad.mean(axis=0) - centre[0]) > 0.05  # the corner mean would be biased
    assert np.array_equal(d.corners_px, quad)


def test_truth_detector_degradations_are_seeded_and_have_the_requested_rates():
    quads = {f: np.array([[[100 + 50 * k, 200], [140 + 50 * k, 200], [140 + 50 * k, 260], [100 + 50 * k, 260]]
                          for k in range(30)], float) for f in range(50)}
    p = TruthDetectorParams(noise_px=0.7, drop_rate=0.2, seed=5)
    a, b = TruthDetector(quads, p), TruthDetector(quads, p)
    n = 0
    res = []
    for f in range(50):
        da, db = a.detect_frame(f), b.detect_frame(f)
        assert [tuple(map(tuple, x.corners_px)) for x in da.modules] == [tuple(map(tuple, x.corners_px)) for x in db.modules]
        n += len(da.modules)
        for x in da.modules:
            # nearest true quad -> corner residuals
            j = int(np.argmin(np.abs(quads[f][:, 0, 0] - x.corners_px[0, 0])))
            res.append(x.corners_px - quads[f][j])
    kept = n / (50 * 30)
    assert abs(kept - 0.8) < 0.04  # 1500 draws: 4 sigma of a binomial rate is 0.041
    assert np.std(np.concatenate(res)) == pytest.approx(0.7, rel=0.08)
    with pytest.raises(ConfigError):
        TruthDetectorParams(drop_rate=1.0)


def test_replay_cli_writes_the_run_and_rejects_bad_options(flight, tmp_path, capsys):
    from inspector.cli import main

    assert main(["replay", str(flight), "--detector", "truth", "--max-frames", "3", "--out", str(tmp_path / "r"),
                 "--no-progress"]) == 0
    assert len((tmp_path / "r" / "detections.jsonl").read_text().splitlines()) == 3
    capsys.readouterr()
    assert main(["replay", str(flight), "--detector", "truth", "--crop", "0.6", "--out", str(tmp_path / "x"),
                 "--no-progress"]) == 1
    assert "--crop" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "nowhere"), "--detector", "truth", "--out", str(tmp_path / "y")]) == 1
    assert "flight folder not found" in capsys.readouterr().err

"""Module tracking with LK optical flow on synthetic rendered frames."""

from collections import Counter

import numpy as np
import pytest

from tests import scenes
from inspector.vision.tracking import ModuleTracker, TrackerParams, match_tracks


def test_match_tracks_gate_and_one_to_one():
    pred = np.array([[0.0, 0.0], [50.0, 0.0]])
    det = np.array([[3.0, 0.0], [4.0, 0.0], [200.0, 0.0]])
    pairs = match_tracks(pred, det, gate_px=10.0)
    assert pairs == [(0, 0)]


def _flight(n, drop_p, images=True, seed=1):
    plant = scenes.make_plant()
    cam = scenes.small_camera()
    poses = scenes.flight_poses(plant, 1, 5.0, 0.33, n, standoff_m=16, wobble_deg=1.0)
    tr = ModuleTracker()
    rng = np.random.default_rng(seed)
    first_module_of_track, switches, total = {}, 0, 0
    for k, pose in enumerate(poses):
        tf = scenes.truth_frame(plant, cam, pose)
        img = scenes.render(plant, cam, pose, seed=k) if images else None
        dets, truth = scenes.detections_from_truth(tf, rng, noise_px=1.0, drop_p=drop_p, n_false=2, cam=cam,
                                                   return_truth=True, include_partial=False)
        for t in tr.update(img, dets):
            if t.detection_index < 0 or truth[t.detection_index] < 0:
                continue
            m = truth[t.detection_index]
            total += 1
            switches += first_module_of_track.setdefault(t.track_id, m) != m
    tracks_per_module = Counter(first_module_of_track.values())
    return switches, total, tracks_per_module


def test_lk_tracks_keep_ids_through_drops():
    switches, total, per_module = _flight(25, drop_p=0.1)
    assert total > 1500
    assert switches == 0
    # a briefly missed module keeps its id: almost every module has a single track
    assert sum(v > 1 for v in per_module.values()) <= 0.05 * len(per_module)


def test_without_images_constant_velocity_fallback():
    switches, total, _ = _flight(12, drop_p=0.0, images=False)
    assert total > 600
    assert switches == 0


def test_bad_alpha_rejected():
    with pytest.raises(ValueError, match="alpha"):
        ModuleTracker(TrackerParams(alpha=0.0))

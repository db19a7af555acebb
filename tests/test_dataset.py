"""Datasets through the real CLI: a short ppa1 flight folder and a small training set."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from inspector.camera import project_points
from inspector.plant import load_plant
from inspector.record import read_flight

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args, timeout=240):
    return subprocess.run([sys.executable, "-m", "inspector.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def ppa1_flight(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "ppa1"
    t0 = time.perf_counter()
    r = _cli("dataset", "make", "ppa1", "--out", str(out), "--frames", "12", "--no-progress")
    assert r.returncode == 0, r.stderr
    return out, time.perf_counter() - t0


def test_ppa1_folder_is_valid_and_consistent(ppa1_flight):
    out, elapsed_s = ppa1_flight
    assert elapsed_s < 120  # "in seconds" on an idle machine; generous for a loaded shared one
    f = read_flight(out)
    assert f.name == "ppa1" and f.fps == 3.0 and f.inspected_row == 1 and f.meta["source"] == "sim"
    assert len(f.frames) == 12 and f.frames.file[0] == "frames/000000.jpg"
    np.testing.assert_allclose(np.diff(f.frames.t_s), 1 / 3.0, atol=1e-6)
    # telemetry at its own 10 Hz rate covering the frames
    assert len(f.telemetry) > len(f.frames)
    assert f.telemetry.t_s[0] <= f.frames.t_s[0] and f.telemetry.t_s[-1] >= f.frames.t_s[-1]
    img = f.load_frame(5)
    assert img.shape == (f.camera.height, f.camera.width, 3)
    model = load_plant(f.plant_path)
    truth = load_plant(out / "truth" / "plant_truth.geojson")
    assert len(model) == len(truth) and len(model.row_modules(1)) == 154
    # model differs from truth by an H-Alt-like offset (1-3 m horizontal, 0.5-2 m height, + jitter)
    d = model.centers_m - truth.centers_m
    assert 0.7 < np.median(np.linalg.norm(d[:, :2], axis=1)) < 3.7 and 0.3 < abs(np.median(d[:, 2])) < 2.3
    # truth poses are in the model frame: visible corners are the projection of the model's
    # rigidly-moved corners; reprojecting the MODEL corners leaves only the per-bench jitter
    ids, corners = f.truth.visible_in(6)
    assert len(ids) > 10
    pose = f.truth.pose(6)
    idx = [model.index(i) for i in ids]
    px, depth = project_points(f.camera, pose, model.corners_m[idx].reshape(-1, 3))
    err = np.linalg.norm(px - corners.reshape(-1, 2), axis=1)
    assert (depth > 0).all() and np.median(err) < 25.0  # ~0.1 m jitter at ~12 m: a few to ~20 px
    # the GNSS track is near the truth camera positions, but not on them
    tel = f.telemetry_at(f.frames.t_s[6])
    enu = model.frame.to_enu(tel.lon_deg, tel.lat_deg, tel.alt_m)
    assert 0.05 < np.linalg.norm(enu - pose.position_m) < 12.0


def test_same_seed_same_frames(tmp_path, ppa1_flight):
    out, _ = ppa1_flight
    from sitl.dataset import make_flight

    again = make_flight("ppa1", tmp_path / "again", frames=2, progress=False)
    other = make_flight("ppa1", tmp_path / "other", seed=99, frames=2, progress=False)
    a = (out / "frames" / "000001.jpg").read_bytes()
    assert (again / "frames" / "000001.jpg").read_bytes() == a
    assert (other / "frames" / "000001.jpg").read_bytes() != a
    assert (again / "telemetry.csv").read_text().splitlines()[:5] == (out / "telemetry.csv").read_text().splitlines()[:5]


def test_unknown_name_lists_valid_names(tmp_path):
    r = _cli("dataset", "make", "ppz", "--out", str(tmp_path / "x"))
    assert r.returncode == 1
    assert "unknown dataset 'ppz'" in r.stderr and "ppa1, ppa2, ppb, heldout, train" in r.stderr
    assert "Traceback" not in r.stderr


def test_train_set(tmp_path):
    from sitl.dataset import TRAIN_INDEX_COLUMNS, make_train_set

    out = make_train_set(tmp_path / "train", 3, seed=4, size=(320, 180), views_per_scene=2, progress=False)
    lines = (out / "index.csv").read_text().splitlines()
    assert lines[0].split(",") == list(TRAIN_INDEX_COLUMNS) and len(lines) == 4
    for k in range(3):
        img = cv2.imread(str(out / "images" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED)
        mask = cv2.imread(str(out / "masks" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED)
        rows = cv2.imread(str(out / "rows" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert img.shape == (180, 320, 3) and mask.shape == (180, 320) and mask.dtype == np.uint16
        assert rows.dtype == np.uint8 and set(np.unique(rows)) <= {0, 255}
        # every instance pixel lies inside the row-area mask
        assert (rows[mask > 0] == 255).all()

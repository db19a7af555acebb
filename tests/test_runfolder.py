"""Run folder writers flush as they go and follow the DESIGN.md schemas."""

import csv
import json

import numpy as np

from inspector.camera import look_at
from inspector.runfolder import POSES_FIELDS, RunWriter, new_run_dir
from inspector.types import Detections, ModuleDetection


def test_lines_are_readable_before_close(tmp_path):
    run = new_run_dir(tmp_path, "t")
    w = RunWriter(run)
    d = ModuleDetection(np.array([[0, 0], [10, 0], [10, 20], [0, 20]], float), (5.0, 10.0), (10.0, 20.0), 0.0, 0.97)
    w.detections(12, 4.0, Detections((d,), {"infer": 3.2}), ["0-1-0-7"], [31],
                 [{"u_px": 812.5, "v_px": 430.0, "row": 0, "bench_a": 1, "bench_b": 2}], True)
    pose = look_at([1.0, 2.0, 3.0], [0.0, 10.0, 0.0])
    w.pose(12, 4.0, pose, "kalman", 1.5, 40)
    w.pose(12, 4.0, pose, "pnp", 1.5, 40)
    w.event(4.0, "anchor confirmed")
    # not closed yet: a crash here must still leave complete lines on disk
    line = json.loads((run / "detections.jsonl").read_text().splitlines()[0])
    assert line["frame"] == 12 and line["modules"][0]["module_id"] == "0-1-0-7" and line["bench_end"] is True
    assert line["gaps"][0]["bench_b"] == 2
    rows = list(csv.DictReader(open(run / "poses.csv")))
    assert list(rows[0].keys()) == POSES_FIELDS
    assert [r["source"] for r in rows] == ["kalman", "pnp"]
    assert np.allclose([float(rows[0][k]) for k in ("x_m", "y_m", "z_m")], [1, 2, 3])
    assert "anchor confirmed" in (run / "events.log").read_text()
    w.close()


def test_run_dirs_are_never_reused(tmp_path):
    a = new_run_dir(tmp_path, "m")
    b = new_run_dir(tmp_path, "m")
    assert a != b and a.exists() and b.exists()

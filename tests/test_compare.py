"""`inspector compare RUN_A RUN_B` on two hand-made run folders with known changes."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from inspector.commands.compare import best_patches, change_measures


def _patch(seed: int, defect: bool = False, gain: float = 1.0) -> np.ndarray:
    """A module-like patch: cell grid on a textured background; `defect` darkens one cell."""
    rng = np.random.default_rng(seed)
    p = np.full((235, 119), 80, np.float32) + rng.normal(0, 4, (235, 119))
    for x in range(0, 119, 20):
        p[:, x:x + 2] = 150
    for y in range(0, 235, 20):
        p[y:y + 2, :] = 150
    if defect:
        p[60:100, 40:80] = 20
    return np.clip(p * gain, 0, 255).astype(np.uint8)


def _run(folder: Path, patches: dict[str, list[tuple[int, float, np.ndarray]]]) -> Path:
    folder.mkdir(parents=True)
    with open(folder / "patches.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["module_id", "frame", "t_s", "gsd_mm_px", "view_angle_deg", "focus", "valid", "score", "file"])
        for mid, items in patches.items():
            (folder / "patches" / mid).mkdir(parents=True)
            for frame, score, img in items:
                rel = f"patches/{mid}/{frame:06d}.png"
                cv2.imwrite(str(folder / rel), img)
                w.writerow([mid, frame, frame / 15, 8.0, 5.0, 100.0, 1, score, rel])
    return folder


@pytest.fixture()
def runs(tmp_path):
    a = _run(tmp_path / "run_a", {"1-3-0-3": [(10, 1.0, _patch(1))], "1-3-0-4": [(11, 1.0, _patch(2))],
                                  "1-3-0-5": [(12, 1.0, _patch(3))], "1-9-0-0": [(13, 1.0, _patch(4))]})
    b = _run(tmp_path / "run_b", {
        # the best patch (score 2) carries the defect; a worse one without it must not be chosen
        "1-3-0-3": [(50, 0.5, _patch(5)), (51, 2.0, _patch(6, defect=True))],
        "1-3-0-4": [(52, 1.0, _patch(7))],
        "1-3-0-5": [(53, 1.0, _patch(8, gain=1.3))],  # brighter exposure, same pattern
        "2-0-0-0": [(54, 1.0, _patch(9))]})
    (b / "patches/2-0-0-0/000054.png").unlink()  # listed but deleted: not a saved patch any more
    return a, b


def test_change_measures_on_known_changes():
    base = _patch(1)
    same = change_measures(base, _patch(2))
    bright = change_measures(base, _patch(2, gain=1.3))
    defect = change_measures(base, _patch(2, defect=True))
    assert same["changed_fraction"] < 0.01 and same["ncc"] > 0.9 and abs(same["d_mean"]) < 1.0
    assert bright["d_mean"] > 20 and bright["changed_fraction"] < 0.01 and bright["ncc"] > 0.9  # exposure, not change
    # a 40x40 spot (5.7 % of 119x235) about 72 grey levels darker: d_mean about -4.1
    assert -5.0 < defect["d_mean"] < -3.0 and 0.03 < defect["changed_fraction"] < 0.1
    resized = change_measures(base, cv2.resize(_patch(2, defect=True), (60, 118)))
    assert resized["changed_fraction"] > 0.03


def test_best_patches_picks_the_best_existing_file(runs):
    _, b = runs
    bp = best_patches(b)
    assert bp["1-3-0-3"].frame == 51 and "2-0-0-0" not in bp


def test_compare_cli_writes_csv_and_sheet(runs, tmp_path):
    a, b = runs
    out = tmp_path / "cmp"
    p = subprocess.run([sys.executable, "-m", "inspector.cli", "compare", str(a), str(b), "--out", str(out)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    rows = list(csv.DictReader(open(out / "compare.csv")))
    assert [r["module_id"] for r in rows][0] == "1-3-0-3"  # most changed first
    assert {r["module_id"] for r in rows} == {"1-3-0-3", "1-3-0-4", "1-3-0-5"}
    r0 = {r["module_id"]: r for r in rows}
    assert float(r0["1-3-0-3"]["changed_fraction"]) > 0.03 and float(r0["1-3-0-4"]["changed_fraction"]) < 0.01
    assert r0["1-3-0-3"]["frame_b"] == "51" and float(r0["1-3-0-3"]["gsd_a_mm_px"]) == 8.0
    missing = list(csv.DictReader(open(out / "compare_missing.csv")))
    assert {(m["module_id"], m["only_in"]) for m in missing} == {("1-9-0-0", "a")}
    sheet = cv2.imread(str(out / "sheet_001.png"))
    assert sheet is not None and sheet.shape[0] > 3 * 150 and sheet.shape[1] > 230 + 3 * 70
    assert "1-3-0-3" in p.stdout


def test_compare_errors(runs, tmp_path):
    a, _ = runs
    p = subprocess.run([sys.executable, "-m", "inspector.cli", "compare", str(a), str(tmp_path)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 1 and "no patches.csv" in p.stderr and "Traceback" not in p.stderr
    c = _run(tmp_path / "run_c", {"5-0-0-0": [(1, 1.0, _patch(1))]})
    p2 = subprocess.run([sys.executable, "-m", "inspector.cli", "compare", str(a), str(c)],
                        capture_output=True, text=True, timeout=60)
    assert p2.returncode == 1 and "no module with a saved patch in both runs" in p2.stderr

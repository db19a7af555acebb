"""The evaluation matrix on a tiny configuration: one 6-frame PPA1 replica, truth + edge.

The narrow-crop and low-fps variants (PPA2 in the real matrix) are switched onto PPA1 here so
every table of the report is produced; the truth detector's rows are checked against what
they must be (100 % modules, a crop that only keeps the band, the 1.5 fps pass taking every
second frame of the 3 fps flight).
"""

from __future__ import annotations

import json

import pytest

from inspector.errors import ConfigError
from inspector.matrix import MatrixCase, MatrixSpec, ensure_dataset, plan_cases, run_matrix

FRAMES = 6


@pytest.fixture(scope="module")
def matrix(tmp_path_factory):
    root = tmp_path_factory.mktemp("matrix")
    spec = MatrixSpec(out_dir=root / "out", cache_dir=root / "cache", datasets=("ppa1",),
                      detectors=("truth", "edge", "unet"), frames=FRAMES, filters=("paper", "ekf"),
                      narrow_datasets=("ppa1",), low_fps_datasets=("ppa1",), low_fps=1.5,
                      weights_dir=root / "no-weights")
    md = run_matrix(spec, command="pytest tiny matrix")
    return spec, md, json.loads((spec.out_dir / "report.json").read_text())


def test_matrix_writes_every_table_and_figure(matrix):
    spec, md, doc = matrix
    text = md.read_text()
    for title in ("Table 2", "Table 4", "Table 5", "Table 6", "at 1.5 fps", "Figures", "pytest tiny matrix"):
        assert title in text, title
    assert "PPA1 - narrow modules" in text
    assert "(99.7%)" in text  # the paper's edge PPA1 module rate next to ours
    # U-Net has no weights in the given folder: skipped with the reason, not silently dropped
    assert "unet" in doc["skipped_detectors"] and "Skipped detectors: U-Net" in text
    keys = {c["key"] for c in doc["cases"]}
    assert keys == {"ppa1-truth", "ppa1-narrow-truth", "ppa1-lowfps-truth", "ppa1-truth-ekf",
                    "ppa1-edge", "ppa1-narrow-edge", "ppa1-lowfps-edge", "ppa1-edge-ekf"}
    assert not [c for c in doc["cases"] if c["error"]]
    for name in ("ppa1_kalman_xy.png", "ppa1_kalman_z.png", "ppa1-lowfps_kalman_xy.png"):
        p = spec.out_dir / "figures" / name
        assert p.is_file() and p.stat().st_size > 5000, name
    for key in keys:
        run = spec.out_dir / "runs" / key
        assert (run / "metrics.json").is_file() and (run / "trajectory_xy.png").is_file()
    for c in doc["cases"]:
        for g in ("cnn", "cv", "tracking", "pnp", "total"):
            assert c["stage_groups_ms"][g]["n"] == c["metrics"]["frames"]


def test_matrix_truth_rows_are_the_upper_bound(matrix):
    _, _, doc = matrix
    by = {c["key"]: c for c in doc["cases"]}
    full, narrow, low = by["ppa1-truth"]["metrics"], by["ppa1-narrow-truth"]["metrics"], by["ppa1-lowfps-truth"]["metrics"]
    assert full["frames"] == FRAMES and full["modules_success"] == pytest.approx(1.0)
    assert full["pnp_valid"] == pytest.approx(1.0)
    assert full["kalman_mean_err_m"] < 0.35  # the model's per-bench jitter (see test_replay)
    assert narrow["modules_success"] == pytest.approx(1.0)
    assert 0 < narrow["modules_possible"] < full["modules_possible"]
    assert low["frames"] == 3  # frames 0, 2, 4 of the 3 fps flight
    assert by["ppa1-truth-ekf"]["metrics"]["kalman_mean_err_m"] < 0.35
    assert 0 <= by["ppa1-edge"]["metrics"]["modules_success"] <= 1


def test_cached_replicas_are_reused(matrix):
    spec, _, doc = matrix
    path, reused = ensure_dataset("ppa1", spec.cache_dir, FRAMES)
    assert reused and str(path) == doc["datasets"]["ppa1"]["path"]


def test_plan_and_spec_validation(tmp_path):
    spec = MatrixSpec(out_dir=tmp_path, cache_dir=tmp_path, filters=("paper", "ekf"))
    cases = plan_cases(spec, ("edge", "truth"))
    assert MatrixCase("ppa2", "edge", "narrow") in cases and MatrixCase("ppa2", "truth", "lowfps") in cases
    assert MatrixCase("ppa1", "edge", "narrow") not in cases
    assert MatrixCase("heldout", "truth", "full", "ekf") in cases
    assert len(cases) == 4 * 2 * 2 + 2 * 2  # datasets x detectors x filters + PPA2 variants
    with pytest.raises(ConfigError, match="dataset"):
        MatrixSpec(out_dir=tmp_path, cache_dir=tmp_path, datasets=("ppa9",))
    with pytest.raises(ConfigError, match="filter"):
        MatrixSpec(out_dir=tmp_path, cache_dir=tmp_path, filters=("ukf",))


def test_eval_cli_matrix_argument_errors(tmp_path, capsys):
    from inspector.cli import main

    assert main(["eval"]) == 1
    assert "--matrix" in capsys.readouterr().err
    assert main(["eval", "--matrix", "--datasets", "ppa9", "--out", str(tmp_path / "o")]) == 1
    assert "ppa9" in capsys.readouterr().err

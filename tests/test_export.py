"""`inspector export`: the defectoscopy bundle built from a run folder's patches and coverage."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from inspector.camera import h20t_wide_1080p, look_at
from inspector.commands.export import export_bundle
from inspector.errors import InspectorError
from inspector.plant import save_plant
from inspector.vision.patches import PatchParams, PatchQuality, PatchStore
from tests.mission_helpers import short_mission


def _run_folder(tmp_path):
    from inspector.plant import load_plant

    short_mission(tmp_path / "m", cols=6)
    plant = load_plant(tmp_path / "m" / "short.geojson")
    run = tmp_path / "run"
    run.mkdir()
    save_plant(plant, run / "plant.geojson")
    store = PatchStore(run, PatchParams(keep_best=2))
    ids = [plant.ids[i] for i in plant.row_modules(1)]
    pose = look_at(camera_m=(0.0, -8.0, 10.0), target_m=(0.0, 0.0, 1.0))
    rng = np.random.default_rng(0)
    for k, mid in enumerate(ids[:-2]):  # the last two modules get no patch
        for frame in range(3):
            q = PatchQuality(12.0, 10.0 + frame, 9.0, 50.0 + frame, 0.0, 1.0, True, "")
            store.offer(mid, 10 * k + frame, 0.3 * frame, pose, rng.integers(0, 255, (60, 120, 3), np.uint8), q)
    store.offer(ids[-1], 99, 1.0, pose, None, PatchQuality(30.0, 50.0, 30.0, 1.0, 0.0, 0.5, False, "not fully in image"))
    store.write_coverage(plant, ids)
    store.close()
    return run, plant, ids


def test_bundle_has_patches_geojson_with_corners_and_index(tmp_path):
    run, plant, ids = _run_folder(tmp_path)
    out = tmp_path / "bundle"
    r = export_bundle(run, out)
    assert r == {"modules": len(ids), "with_patch": len(ids) - 2, "patches": 2 * (len(ids) - 2)}
    doc = json.loads((out / "modules.geojson").read_text())
    assert len(doc["features"]) == len(ids)
    f0 = doc["features"][0]
    ring = f0["geometry"]["coordinates"][0]
    assert len(ring) == 5 and ring[0] == ring[-1]
    i = plant.index(f0["properties"]["module_id"])
    lon, lat, h = plant.frame.to_geodetic(plant.corners_m[i])
    assert np.allclose([p[0] for p in ring[:4]], lon, atol=1e-9) and np.allclose([p[1] for p in ring[:4]], lat, atol=1e-9)
    missing = [f for f in doc["features"] if f["properties"]["n_patches"] == 0]
    assert len(missing) == 2
    assert any(f["properties"].get("reason") == "not fully in image" for f in missing)
    rows = list(csv.DictReader(open(out / "index.csv")))
    assert len(rows) == r["patches"]
    for row in rows:
        assert (out / row["patch"]).is_file()
        assert row["patch"].startswith(f"patches/{row['module_id']}/")
    best = [row for row in rows if row["rank"] == "0"]
    assert len(best) == len(ids) - 2
    # the best kept patch is the one with the highest score (frame 2 had the best focus... and view)
    assert all(float(b["score"]) >= float(o["score"]) for b in best for o in rows if o["module_id"] == b["module_id"])


def test_export_refuses_non_run_and_non_empty_target(tmp_path):
    with pytest.raises(InspectorError, match="not a run folder"):
        export_bundle(tmp_path, tmp_path / "x")
    run, _, _ = _run_folder(tmp_path)
    out = tmp_path / "bundle"
    out.mkdir()
    (out / "something").write_text("x")
    with pytest.raises(InspectorError, match="not empty"):
        export_bundle(run, out)

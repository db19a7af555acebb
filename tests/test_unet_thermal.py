"""The thermal U-Net (weights/manifest.toml [models.unet_thermal], issue #10).

Checks: the manifest entry loads and its file verifies (a flipped byte is refused); the net
finds the modules of a freshly rendered thermal frame (8-bit white-hot view of the thermal
renderer, scene and seed not in the training set) against the renderer's own instance mask;
`inspector replay --detector unet` picks it for a flight folder whose flight.toml says
camera = "thermal" and keeps the RGB net otherwise.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from inspector.camera import look_at
from inspector.errors import WeightsError
from inspector.plant import LayoutSpec, generate_layout
from inspector.thermal import h20t_thermal_640, thermal_view
from inspector.train.data import truth_quads
from inspector.vision.postprocess import quad_iou
from inspector.weights import default_weights_dir, load_manifest, resolve_weights

MANIFEST = default_weights_dir() / "manifest.toml"


def _entry(name):
    try:
        return load_manifest(MANIFEST).entry(name)
    except WeightsError:
        return None


pytestmark = pytest.mark.skipif(_entry("unet_thermal") is None, reason="no unet_thermal in weights/manifest.toml")


def test_manifest_entry_verifies_and_a_corrupt_copy_is_refused(tmp_path):
    e = _entry("unet_thermal")
    assert e.kind == "unet" and e.verify() == e.path
    # the 640x512 camera's 5:4 aspect, padded to multiples of 16
    assert (e.content_width, e.content_height) == (480, 384)
    assert e.input_width % 16 == 0 and e.input_height % 16 == 0
    assert "train-thermal" in e.training["data"] and "command" in e.training
    copy = tmp_path / "w"
    shutil.copytree(MANIFEST.parent, copy)
    data = bytearray((copy / e.path.name).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (copy / e.path.name).write_bytes(bytes(data))
    with pytest.raises(WeightsError, match=e.path.name):
        resolve_weights("unet_thermal", copy / "manifest.toml")


def _render_view(dist_m: float, seed: int):
    """8-bit white-hot view of a two-line bench from `dist_m` and its instance mask."""
    from sitl.dataset_thermal import display_span_c
    from sitl.render_thermal import ThermalRenderer
    from sitl.thermal import ThermalConditions, ThermalWorld
    from sitl.world import Appearance, Lighting, World

    spec = LayoutSpec(benches_cols=((10,),), lines_per_bench=2)
    plant = generate_layout(spec, "thermal-unet-test", (14.0, 50.0, 300.0))
    world = World.random(plant, seed, appearance=Appearance(ground_kind="grass"),
                         lighting=Lighting.from_sun_angles(150.0, 50.0))
    tw = ThermalWorld.create(world, ThermalConditions(ambient_c=22.0), seed=seed)
    ren = ThermalRenderer(tw, h20t_thermal_640(), seed=seed)
    b = plant.benches(0)[0]
    target = b.corners_m.mean(axis=0)
    n = plant.row_normal(0)
    face = np.array([n[0], n[1], 0.0]) / np.linalg.norm(n[:2])
    eye = target + dist_m * (0.6 * face + np.array([0.0, 0.0, 0.8]))
    t_c, truth = ren.render_c_with_truth(look_at(eye, target), t_s=0.0, masks=True)
    return thermal_view(t_c, display_span_c(tw), "white_hot"), truth.instance_mask


@pytest.mark.parametrize("dist_m,seed", [(12.0, 91), (18.0, 92)])
def test_thermal_unet_finds_the_rendered_modules(dist_m, seed):
    from inspector.vision.unet import UNetDetector

    img, ids = _render_view(dist_m, seed)
    quads = [q for q in truth_quads(ids) if min(np.linalg.norm(q[1] - q[0]), np.linalg.norm(q[2] - q[1])) >= 16]
    assert len(quads) >= 8, len(quads)  # the view shows most of the 20 modules
    det = UNetDetector(model="unet_thermal", threads=1)
    assert det.net.content_wh == (480, 384)
    dets = det.detect(img).modules
    used, found = set(), 0
    for q in quads:
        best = max(((quad_iou(d.corners_px, q), k) for k, d in enumerate(dets) if k not in used), default=(0.0, -1))
        if best[0] >= 0.5:
            found += 1
            used.add(best[1])
    # tolerance: at least 85 % of the fully visible modules at IoU >= 0.5 (the validation
    # split's success is in weights/MODEL_CARD.md)
    assert found / len(quads) >= 0.85, (found, len(quads))
    # false positives: detections centred off every module of the render (border-cut and small
    # modules count as modules here, the matching above leaves them out); at most 1
    h, w = ids.shape
    off = [d for d in dets if ids[min(max(int(round(d.center_px[1])), 0), h - 1),
                                 min(max(int(round(d.center_px[0])), 0), w - 1)] == 0]
    assert len(off) <= 1, [d.center_px for d in off]


def test_replay_picks_the_thermal_unet_for_a_thermal_flight(tmp_path):
    from sitl.dataset_thermal import make_thermal_flight

    from inspector.replay import ReplayOptions, replay_flight, unet_model_for

    assert unet_model_for("thermal") == "unet_thermal" and unet_model_for("rgb") == "unet"
    folder = make_thermal_flight("ppa1-thermal", tmp_path / "f", frames=2, progress=False)
    replay_flight(folder, tmp_path / "run", ReplayOptions(detector="unet", threads=1))
    meta = json.loads((tmp_path / "run" / "run.json").read_text())
    assert meta["weights_sha256"] == {"unet_thermal": _entry("unet_thermal").sha256}
    assert meta["unet_input"].startswith("480x384")


@pytest.mark.parametrize("bad", ["480", "16x384", "480x384x3", "axb"])
def test_train_rejects_a_bad_content_size(bad, tmp_path, monkeypatch):
    """Checked before anything is trained or imported, so also without the train extra (torch
    hidden here as CI has none)."""
    import argparse
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "torch" else real(name, *a))

    from inspector.commands import train
    from inspector.errors import InspectorError

    p = argparse.ArgumentParser()
    train.configure(p)
    (tmp_path / "d").mkdir()
    args = p.parse_args(["unet", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "o"), "--content", bad])
    with pytest.raises(InspectorError, match="--content"):
        train.run(args)


def test_train_without_the_extra_names_it(tmp_path, monkeypatch):
    """Valid arguments but no torch: the error says which extra to install (nothing is written)."""
    import argparse
    import importlib.util

    from inspector.commands import train
    from inspector.errors import InspectorError

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "torch" else real(name, *a))
    p = argparse.ArgumentParser()
    train.configure(p)
    (tmp_path / "d").mkdir()
    args = p.parse_args(["unet", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "o"), "--content", "480x384"])
    with pytest.raises(InspectorError, match="`train` extra"):
        train.run(args)
    assert not (tmp_path / "o").exists()

"""Weights manifest and sha256 verification (temp copies; the shipped files are checked too)."""

from __future__ import annotations

import shutil
import tomllib
from pathlib import Path

import pytest

from inspector.errors import WeightsError
from inspector.vision.unet import UNetDetector
from inspector.weights import (default_weights_dir, load_manifest, resolve_weights, sha256_file,
                               write_manifest_entry)
from tests.test_unet import brightness_net


def make_manifest(tmp_path: Path) -> Path:
    onnx_path = brightness_net(tmp_path / "tiny.onnx")
    write_manifest_entry(tmp_path / "manifest.toml", "unet", {
        "file": "tiny.onnx", "sha256": sha256_file(onnx_path), "kind": "unet",
        "input_width": 480, "input_height": 272, "content_width": 480, "content_height": 270,
        "postprocess": {"threshold": 0.75, "grow_px": 0.5},
        "training": {"command": "test \"quoted\"", "epochs": 0, "metrics": [1.0, 2.5]},
    })
    return tmp_path / "manifest.toml"


def test_manifest_round_trip_and_detector_from_manifest(tmp_path):
    m = make_manifest(tmp_path)
    e = load_manifest(m).entry("unet")
    assert e.path == (tmp_path / "tiny.onnx").resolve()
    assert (e.input_width, e.input_height, e.content_height) == (480, 272, 270)
    assert e.training["command"] == 'test "quoted"'
    det = UNetDetector(manifest=m, threads=1)
    assert det.threshold == 0.75  # manifest postprocess defaults reach the detector
    assert resolve_weights("unet", m).sha256 == sha256_file(tmp_path / "tiny.onnx")


def test_corrupt_copy_names_the_file(tmp_path):
    m = make_manifest(tmp_path)
    with open(tmp_path / "tiny.onnx", "ab") as f:
        f.write(b"\0")
    with pytest.raises(WeightsError, match=r"tiny\.onnx.*sha256"):
        UNetDetector(manifest=m)


def test_missing_file_names_the_file(tmp_path):
    m = make_manifest(tmp_path)
    (tmp_path / "tiny.onnx").unlink()
    with pytest.raises(WeightsError, match=r"tiny\.onnx.*missing"):
        resolve_weights("unet", m)


def test_missing_entry_and_bad_manifest(tmp_path):
    m = make_manifest(tmp_path)
    with pytest.raises(WeightsError, match="'yolo'.*have: unet"):
        load_manifest(m).entry("yolo")
    with pytest.raises(WeightsError, match="missing"):
        load_manifest(tmp_path / "nothing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text('[models.unet]\nfile = "x.onnx"\nsha256 = "ab"\nkind = "unet"\ninput_width = -3\ninput_height = 2\n')
    with pytest.raises(WeightsError, match=r"models\.unet\.input_width = -3"):
        load_manifest(bad)
    bad.write_text("this is = = not toml")
    with pytest.raises(WeightsError, match="not valid TOML"):
        load_manifest(bad)


SHIPPED = default_weights_dir() / "manifest.toml"


@pytest.mark.skipif(not SHIPPED.is_file(), reason="no weights/manifest.toml in this checkout")
def test_shipped_weights_match_their_manifest(tmp_path):
    man = load_manifest(SHIPPED)
    assert man.models, "manifest lists no models"
    for name, e in man.models.items():
        assert e.verify() == e.path
        assert "command" in e.training and "seed" in e.training, name
    # a temp copy of the folder with one byte flipped is rejected, naming the file
    copy = tmp_path / "w"
    shutil.copytree(SHIPPED.parent, copy)
    name, e = next(iter(man.models.items()))
    data = bytearray((copy / e.path.name).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (copy / e.path.name).write_bytes(bytes(data))
    with pytest.raises(WeightsError, match=e.path.name):
        resolve_weights(name, copy / "manifest.toml")
    assert tomllib.loads(SHIPPED.read_text())["models"]

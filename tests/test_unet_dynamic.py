"""Dynamic-size U-Net: the export-graph rewrite, the shipped net at other sizes, the input width
choice ("auto") and its config/CLI validation."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from inspector.camera import h20t_wide_1080p
from inspector.config import load_mission
from inspector.errors import ConfigError, WeightsError
from inspector.replay import ReplayOptions, typical_view_position
from inspector.train.dynamic import make_size_dynamic
from inspector.train.size_bins import binned_success, min_reliable_size
from inspector.vision.unet import (MIN_SHORT_SIDE_NET_PX, UNetDetector, auto_unet_width, net_scale, unet_sizes,
                                   view_short_side_px)
from inspector.weights import load_manifest

REPO = Path(__file__).resolve().parent.parent


def torch_like_static_net(h: int, w: int) -> onnx.ModelProto:
    """A two-level encoder/decoder exported the way torch.onnx does at a fixed (h, w): each
    upsampling is Resize(x, sizes=Concat(Shape(x)[0:2], [skip_h, skip_w])) with the skip's size
    baked in as a constant. Same weights whatever (h, w)."""
    rng = np.random.default_rng(7)
    w1 = rng.normal(0, 0.5, (4, 3, 3, 3)).astype(np.float32)
    w2 = rng.normal(0, 0.5, (4, 4, 3, 3)).astype(np.float32)
    w3 = rng.normal(0, 0.5, (1, 8, 1, 1)).astype(np.float32)
    inits = [numpy_helper.from_array(a, n) for a, n in ((w1, "w1"), (w2, "w2"), (w3, "w3"))]
    inits += [numpy_helper.from_array(np.array(v, np.int64), n) for v, n in
              (([0], "s0"), ([2], "s2"), ([0], "ax"), ([h // 2, w // 2], "hw_half"), ([h, w], "hw_full"))]
    rs = dict(mode="nearest", coordinate_transformation_mode="asymmetric", nearest_mode="floor")
    nodes = [
        helper.make_node("Conv", ["image", "w1"], ["c1"], strides=[2, 2], pads=[1, 1, 1, 1]),
        helper.make_node("Relu", ["c1"], ["a"]),
        helper.make_node("Conv", ["a", "w2"], ["c2"], strides=[2, 2], pads=[1, 1, 1, 1]),
        helper.make_node("Relu", ["c2"], ["b"]),
        helper.make_node("Shape", ["b"], ["sh1"]),
        helper.make_node("Slice", ["sh1", "s0", "s2", "ax"], ["nc1"]),
        helper.make_node("Concat", ["nc1", "hw_half"], ["sizes1"], axis=0),
        helper.make_node("Resize", ["b", "", "", "sizes1"], ["up1"], **rs),
        helper.make_node("Concat", ["up1", "a"], ["cat"], axis=1),
        helper.make_node("Conv", ["cat", "w3"], ["logit_half"]),
        helper.make_node("Shape", ["logit_half"], ["sh2"]),
        helper.make_node("Slice", ["sh2", "s0", "s2", "ax"], ["nc2"]),
        helper.make_node("Concat", ["nc2", "hw_full"], ["sizes2"], axis=0),
        helper.make_node("Resize", ["logit_half", "", "", "sizes2"], ["logit"], **rs),
        helper.make_node("Sigmoid", ["logit"], ["mask"]),
    ]
    g = helper.make_graph(nodes, "torch_like",
                          [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, h, w])],
                          [helper.make_tensor_value_info("mask", TensorProto.FLOAT, [1, 1, h, w])], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    return m


def run(model: onnx.ModelProto, x: np.ndarray) -> np.ndarray:
    return ort.InferenceSession(model.SerializeToString()).run(None, {"image": x})[0]


def test_rewrite_is_identical_at_the_export_size_and_equals_a_static_export_at_another_size():
    x = np.random.default_rng(0).random((1, 3, 32, 48), np.float32)
    static = torch_like_static_net(32, 48)
    dyn = make_size_dynamic(static)
    assert not {"Shape", "Slice"} & {n.op_type for n in dyn.graph.node}  # the size plumbing is gone
    assert np.abs(run(dyn, x) - run(static, x)).max() < 1e-6
    # at twice the size the dynamic net computes what the same weights exported there compute
    x2 = np.random.default_rng(1).random((1, 3, 64, 96), np.float32)
    assert np.abs(run(dyn, x2) - run(torch_like_static_net(64, 96), x2)).max() < 1e-6
    with pytest.raises(Exception):  # and the static one really cannot run there
        run(static, x2)


def test_rewrite_refuses_a_fractional_resize():
    m = torch_like_static_net(32, 48)
    for t in m.graph.initializer:  # the last upsampling 16x24 -> 40x60 (x2.5)
        if t.name == "hw_full":
            t.CopyFrom(numpy_helper.from_array(np.array([40, 60], np.int64), "hw_full"))
    m.graph.output[0].type.tensor_type.shape.dim[2].dim_value = 40
    m.graph.output[0].type.tensor_type.shape.dim[3].dim_value = 60
    with pytest.raises(ValueError, match="whole-factor"):
        make_size_dynamic(m)


def _git_blob(rev_path: str, out: Path) -> Path | None:
    try:
        blob = subprocess.run(["git", "-C", str(REPO), "show", rev_path], capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    out.write_bytes(blob)
    return out


def test_shipped_dynamic_unet_equals_the_static_export_it_was_made_from(tmp_path):
    # 2ce7db8 shipped the same weights as a static 480x272 export
    static = _git_blob("2ce7db8:weights/unet.onnx", tmp_path / "static.onnx")
    if static is None:
        pytest.skip("git history with commit 2ce7db8 not available (shallow clone?)")
    entry = load_manifest().entry("unet")
    x = np.random.default_rng(2).random((1, 3, 272, 480), np.float32)
    a = ort.InferenceSession(str(static)).run(None, {"image": x})[0]
    b = ort.InferenceSession(str(entry.verify())).run(None, {"image": x})[0]
    assert a.shape == b.shape == (1, 1, 272, 480)
    assert np.abs(a - b).max() < 1e-6


def test_shipped_unet_runs_at_960x544_with_a_matching_output():
    det = UNetDetector(threads=1, **unet_sizes(960))
    assert det.net.input_wh == (960, 544) and det.net.content_wh == (960, 540)
    img = np.random.default_rng(3).integers(0, 255, (1080, 1920, 3), dtype=np.uint8)
    out = det.net.infer(det.net.preprocess(img))
    assert out.shape == (544, 960)
    assert det.probability(img).shape == (540, 960)
    assert UNetDetector(threads=1).net.input_wh == (480, 272)  # the manifest's default


def test_a_static_net_refuses_another_input_size(tmp_path):
    p = tmp_path / "static.onnx"
    onnx.save(torch_like_static_net(32, 48), str(p))
    with pytest.raises(WeightsError, match="fixed at 48x32"):
        UNetDetector(weights=p, input_size=(96, 64), content_size=(96, 54))


@pytest.mark.parametrize("width, input_wh, content_wh", [
    (480, (480, 272), (480, 270)), (640, (640, 368), (640, 360)), (800, (800, 464), (800, 450)),
    (960, (960, 544), (960, 540))])
def test_unet_sizes_keep_16_9_content_in_a_multiple_of_16(width, input_wh, content_wh):
    assert unet_sizes(width) == {"input_size": input_wh, "content_size": content_wh}


@pytest.mark.parametrize("width", [488, 968, 144, 1936, 480.0, True])
def test_unet_sizes_reject_bad_widths(width):
    with pytest.raises(ConfigError, match="multiple of 16"):
        unet_sizes(width)


def _row_m(n: int = 80, tilt_deg: float = 25.0, w: float = 0.992, h: float = 1.956) -> np.ndarray:
    """A straight row of `n` portrait modules (PPA2's 0.992 x 1.956 m, tilt 25 deg) along +x from
    x = 0, facing -y and up, centres 2 m high."""
    t = np.radians(tilt_deg)
    up = np.array([0.0, np.cos(t), np.sin(t)]) * h / 2
    right = np.array([w / 2, 0.0, 0.0])
    base = np.array([-right + up, right + up, right - up, -right - up])
    return np.array([base + np.array([k * (w + 0.02), 0.0, 2.0]) for k in range(n)])


def _camera_at(standoff_m: float, x_m: float = 40.0, elevation_deg: float = 45.0) -> np.ndarray:
    e = np.radians(elevation_deg)
    return np.array([x_m, -standoff_m * np.cos(e), 2.0 + standoff_m * np.sin(e)])


def test_frontal_view_short_side_is_fx_s_over_d():
    cam = h20t_wide_1080p()
    q = _row_m(n=1, tilt_deg=90.0)  # one vertical module seen horizontally: no foreshortening
    got = view_short_side_px(cam, np.array([0.0, -20.0, 2.0]), q, quantile=0.5)
    assert got == pytest.approx(cam.fx * 0.992 / 20.0, rel=1e-3)


def test_auto_width_is_480_at_12_m_and_larger_for_23_m_seen_from_the_row_start():
    cam = h20t_wide_1080p()
    wh = (cam.width, cam.height)
    row = _row_m()
    near = view_short_side_px(cam, _camera_at(12.0), row)
    assert near * net_scale(480, wh) >= MIN_SHORT_SIDE_NET_PX
    assert auto_unet_width(near, wh) == 480
    # 23 m, 13 m before the first module (the PPA2 replica's first frames): far, foreshortened
    far = view_short_side_px(cam, _camera_at(23.0, x_m=-13.0), row)
    assert far * net_scale(480, wh) < MIN_SHORT_SIDE_NET_PX
    assert auto_unet_width(far, wh) > 480
    # 30 m abeam: the smallest sufficient width, enough there and not at the rung below
    mid = view_short_side_px(cam, _camera_at(30.0), row)
    w_mid = auto_unet_width(mid, wh)
    assert w_mid > 480
    assert mid * net_scale(w_mid, wh) >= MIN_SHORT_SIDE_NET_PX > mid * net_scale(w_mid - 160, wh)
    assert auto_unet_width(1.0, wh) == 960  # nothing is enough: the largest


def test_typical_view_position_skips_the_approach_beyond_the_row_end():
    class P:  # the two members typical_view_position reads
        centers_m = np.array([[x, 0.0, 2.0] for x in range(10)], float)

        def row_modules(self, row):
            return np.arange(10)

    track = np.array([[-30.0, -20.0, 15.0], [-15.0, -20.0, 15.0]] + [[x, -20.0, 15.0] for x in range(9)])
    pos = typical_view_position(P(), 0, track)
    assert 0.0 <= pos[0] <= 9.0


@pytest.mark.parametrize("value, reason", [
    ("968", "must be a multiple of 16 in [160, 1920]"), ("2048", "must be a multiple of 16 in [160, 1920]"),
    ("144", "must be a multiple of 16 in [160, 1920]"), ('"big"', 'must be an integer or one of "auto"')])
def test_config_rejects_a_bad_unet_width_with_file_key_and_value(tmp_path, value, reason):
    p = tmp_path / "m.toml"
    p.write_text(f'[mission]\nplant = "plant.geojson"\n[detector]\nunet_input_width = {value}\n')
    with pytest.raises(ConfigError) as e:
        load_mission(p)
    assert str(e.value).startswith(f"{p}: detector.unet_input_width = {value}: {reason}"), str(e.value)


def test_config_accepts_auto_and_multiples_of_16(tmp_path):
    p = tmp_path / "m.toml"
    for value, want in (('"auto"', "auto"), ("640", 640), ("960", 960)):
        p.write_text(f'[mission]\nplant = "plant.geojson"\n[detector]\nunet_input_width = {value}\n')
        assert load_mission(p).detector.unet_input_width == want


def test_replay_options_reject_a_bad_unet_width():
    with pytest.raises(ConfigError, match=r"--unet-width 970"):
        ReplayOptions(detector="unet", unet_width=970)
    assert ReplayOptions(detector="unet", unet_width="auto").unet_width == "auto"


def test_min_reliable_size_is_the_lower_edge_from_which_every_bin_reaches_the_target():
    sizes = np.concatenate([np.full(100, 5.0), np.full(100, 9.0), np.full(100, 13.0), np.full(100, 22.0)])
    found = np.concatenate([np.arange(100) < 30, np.arange(100) < 90, np.arange(100) < 97, np.arange(100) < 99])
    rows = binned_success(sizes, found, edges=(4.0, 8.0, 12.0, 16.0, float("inf")))
    assert [r["n"] for r in rows] == [100, 100, 100, 100]
    assert [round(r["success"], 2) for r in rows] == [0.30, 0.90, 0.97, 0.99]
    assert min_reliable_size(rows, 0.95) == 12.0
    assert min_reliable_size(rows, 0.995) == float("inf")


def test_mission_detector_takes_the_configured_or_auto_width():
    """The flight's U-Net gets detector.unet_input_width; "auto" looks at the plan's passes (a 12 m
    PPA1 pass keeps the 480 default; the same row planned from 30 m needs a wider input)."""
    import dataclasses

    from inspector.config import load_mission
    from inspector.mission.inspection import build_detector, mission_unet_width
    from inspector.mission.planner import planner_from_mission
    from inspector.plant import load_plant

    cfg = load_mission("missions/ppa1.toml")
    plant = load_plant(cfg.mission.plant)
    cam = cfg.camera.camera_model()
    plan = planner_from_mission(cfg, plant).plan(cfg.mission.time)
    auto = dataclasses.replace(cfg.detector, unet_input_width="auto")
    assert mission_unet_width(auto, cam, plant, plan) == 480
    assert mission_unet_width(auto, cam, plant, None) == 480
    far = dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner, standoff_m=30.0))
    far_plan = planner_from_mission(far, plant).plan(cfg.mission.time)
    assert far_plan.rows, far_plan.refusal_message()
    assert mission_unet_width(auto, cam, plant, far_plan) > 480
    fixed = dataclasses.replace(cfg, detector=dataclasses.replace(cfg.detector, unet_input_width=640))
    det = build_detector(fixed, "unet", cam, plant, plan)
    assert det.net.input_wh == (640, 368) and det.net.content_wh == (640, 360)

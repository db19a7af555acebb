"""YOLOv8-seg decoder against a tiny ONNX model (built here) whose outputs are known.

The model ignores its input's content and emits fixed `output0` (1, 4+nc+32, 8400) and
`output1` (1, 32, 160, 160) tensors with the Ultralytics layout, so the test checks letterbox
geometry, score threshold, NMS, mask assembly/cropping and the hull rectangle, independent of
any trained weights.
"""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from inspector.errors import DetectorInputError, WeightsError
from inspector.vision.postprocess import OrientedBox, quad_iou
from inspector.vision.yolo import YoloDetector, letterbox_params

S, NM, NC, A = 640, 32, 1, 8400
IMG_WH = (1280, 720)  # letterbox ratio 0.5, 140 px padding top and bottom


def to_input(box: OrientedBox) -> OrientedBox:
    r, _, _, left, top = letterbox_params(IMG_WH[::-1], S)
    (cx, cy), (w, h) = box.center_px, box.size_px
    return OrientedBox(((cx + 0.5) * r - 0.5 + left, (cy + 0.5) * r - 0.5 + top), (w * r, h * r), box.angle_rad)


def sdf_proto(box_in: OrientedBox) -> np.ndarray:
    """Signed distance to the box [input px] (positive inside) sampled at prototype centres."""
    k = np.arange(S // 4) * 4 + 1.5  # prototype pixel centres in input px
    u, v = np.meshgrid(k, k)
    c, s = np.cos(box_in.angle_rad), np.sin(box_in.angle_rad)
    du, dv = u - box_in.center_px[0], v - box_in.center_px[1]
    x, y = c * du + s * dv, -s * du + c * dv
    return np.minimum(box_in.size_px[0] / 2 - abs(x), box_in.size_px[1] / 2 - abs(y))


def aabb(box_in: OrientedBox, margin=3.0):
    c = box_in.corners()
    lo, hi = c.min(0) - margin, c.max(0) + margin
    return [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[0] - lo[0], hi[1] - lo[1]]


TRUTH = {
    "a": OrientedBox((400.0, 300.0), (160.0, 260.0), np.radians(10.0)),
    "b": OrientedBox((900.0, 420.0), (240.0, 120.0), np.radians(-15.0)),
    "c": OrientedBox((1100.0, 150.0), (100.0, 100.0), 0.0),
}


def build_model(path):
    pred = np.zeros((1, 4 + NC + NM, A), np.float32)
    protos = np.full((1, NM, S // 4, S // 4), -10.0, np.float32)
    protos[0, 0] = sdf_proto(to_input(TRUTH["a"]))
    protos[0, 1] = sdf_proto(to_input(TRUTH["b"]))
    protos[0, 2] = 10.0  # positive everywhere: only the box crop bounds this mask

    def put(anchor, xywh, score, coeff_idx):
        pred[0, :4, anchor] = xywh
        pred[0, 4, anchor] = score
        pred[0, 5 + coeff_idx, anchor] = 1.0

    put(100, aabb(to_input(TRUTH["a"])), 0.95, 0)
    put(101, np.add(aabb(to_input(TRUTH["a"])), [2, 1, 0, 0]), 0.90, 0)   # duplicate: NMS drops it
    put(300, aabb(to_input(TRUTH["b"])), 0.85, 1)
    c_in = to_input(TRUTH["c"])
    put(500, [*c_in.center_px, *c_in.size_px], 0.99, 2)                    # mask = its box
    put(600, [100.0, 400.0, 60.0, 90.0], 0.79, 2)                          # below 0.8
    nodes = [
        helper.make_node("ReduceMean", ["images"], ["m"], axes=[1, 2, 3], keepdims=0),
        helper.make_node("Mul", ["m", "zero"], ["z"]),
        helper.make_node("Add", ["pred_c", "z"], ["output0"]),
        helper.make_node("Add", ["proto_c", "z"], ["output1"]),
    ]
    inits = [numpy_helper.from_array(np.zeros(1, np.float32), "zero"),
             numpy_helper.from_array(pred, "pred_c"), numpy_helper.from_array(protos, "proto_c")]
    graph = helper.make_graph(
        nodes, "tiny_yolov8_seg",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, S, S])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(pred.shape)),
         helper.make_tensor_value_info("output1", TensorProto.FLOAT, list(protos.shape))],
        inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return path


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    return build_model(tmp_path_factory.mktemp("yolo") / "tiny.onnx")


def test_letterbox_geometry():
    assert letterbox_params((720, 1280), 640) == (0.5, 640, 360, 0, 140)
    r, nw, nh, left, top = letterbox_params((1080, 1920), 480)
    assert (nw, nh, left, top) == (480, 270, 0, 105) and r == pytest.approx(0.25)


def test_decoder_recovers_known_rectangles(model_path):
    det = YoloDetector(weights=model_path, threads=1, keep_contours=True)
    dets = det.detect(np.zeros((IMG_WH[1], IMG_WH[0], 3), np.uint8))
    assert len(dets.modules) == 3, [m.score for m in dets.modules]  # NMS + threshold removed 2
    by_score = sorted(dets.modules, key=lambda m: -m.score)
    assert [round(m.score, 2) for m in by_score] == [0.99, 0.95, 0.85]
    for m, key in zip(by_score, ["c", "a", "b"]):
        t = TRUTH[key]
        assert quad_iou(m.corners_px, t.corners()) > 0.95, key
        assert np.abs(m.corners_px - t.corners()).max() < 4.0, (key, m.corners_px, t.corners())
        assert abs(m.angle_rad - t.angle_rad) < np.radians(1.5), key
        assert m.contour_px is not None and m.contour_px.shape[1] == 2
    assert set(dets.timings_ms) == {"pre", "infer", "post", "total"} and dets.method == "yolo"


def test_score_threshold_is_configurable(model_path):
    det = YoloDetector(weights=model_path, threads=1, score_threshold=0.7)
    dets = det.detect(np.zeros((IMG_WH[1], IMG_WH[0], 3), np.uint8))
    assert len(dets.modules) == 4  # the 0.79 box now passes


def test_rejects_non_yolo_models_and_bad_images(model_path, tmp_path):
    from tests.test_unet import brightness_net

    with pytest.raises(WeightsError, match="rank"):
        YoloDetector(weights=brightness_net(tmp_path / "u.onnx", in_wh=(640, 640)))
    with pytest.raises(WeightsError, match="missing"):
        YoloDetector(weights=tmp_path / "absent.onnx")
    with pytest.raises(DetectorInputError):
        YoloDetector(weights=model_path, threads=1).detect(np.zeros((720, 1280, 3), np.float64))

"""U-Net detector and pre-segmenter: the whole pre/infer/post chain against known rectangles.

The network is a tiny ONNX graph built here (brightness -> probability at 1/2 resolution), so
the tests check our resize/pad/threshold/opening/rectangle/mapping code, not trained weights.
"""

from __future__ import annotations

import cv2
import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from inspector.errors import DetectorInputError, WeightsError
from inspector.vision.postprocess import OrientedBox, quad_iou
from inspector.vision.unet import PreSegmenter, UNetDetector


def brightness_net(path, in_wh=(480, 272), pool=2, gain=40.0):
    """ONNX: p = sigmoid(gain * (avgpool(mean_rgb(x)) - 0.5)), output at 1/pool resolution."""
    w, h = in_wh
    nodes = [
        helper.make_node("ReduceMean", ["image"], ["gray"], axes=[1], keepdims=1),
        helper.make_node("AveragePool", ["gray"], ["pooled"], kernel_shape=[pool, pool], strides=[pool, pool]),
        helper.make_node("Sub", ["pooled", "half"], ["centered"]),
        helper.make_node("Mul", ["centered", "gain"], ["logit"]),
        helper.make_node("Sigmoid", ["logit"], ["mask"]),
    ]
    inits = [helper.make_tensor("half", TensorProto.FLOAT, [], [0.5]),
             helper.make_tensor("gain", TensorProto.FLOAT, [], [gain])]
    graph = helper.make_graph(
        nodes, "brightness",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, h, w])],
        [helper.make_tensor_value_info("mask", TensorProto.FLOAT, [1, 1, h // pool, w // pool])],
        inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return path


def scene(boxes, wh=(1920, 1080)):
    img = np.full((wh[1], wh[0], 3), 25, np.uint8)
    for b in boxes:
        cv2.fillConvexPoly(img, np.round(b.corners()).astype(np.int32), (235, 230, 225))
    return img


TRUTH = [
    OrientedBox((400.0, 300.0), (150.0, 250.0), 0.0),
    OrientedBox((1000.0, 520.0), (220.0, 130.0), np.radians(12.0)),
    OrientedBox((1500.0, 800.0), (120.0, 200.0), np.radians(-20.0)),
]


@pytest.fixture(scope="module")
def net_path(tmp_path_factory):
    return brightness_net(tmp_path_factory.mktemp("unet") / "bright.onnx")


def match(dets, truth, min_iou):
    for t in truth:
        ious = [quad_iou(d.corners_px, t.corners()) for d in dets.modules]
        assert ious and max(ious) >= min_iou, (t, ious)


def test_recovers_rectangles_at_full_resolution(net_path):
    det = UNetDetector(weights=net_path, threads=1)
    dets = det.detect(scene(TRUTH))
    assert len(dets.modules) == 3
    match(dets, TRUTH, 0.90)
    for t in TRUTH:
        d = min(dets.modules, key=lambda m: np.hypot(m.center_px[0] - t.center_px[0], m.center_px[1] - t.center_px[1]))
        assert np.hypot(d.center_px[0] - t.center_px[0], d.center_px[1] - t.center_px[1]) < 4.0
        assert abs(d.angle_rad - t.angle_rad) < np.radians(3.0)
        assert abs(d.size_px[0] - t.size_px[0]) < 10 and abs(d.size_px[1] - t.size_px[1]) < 10
        # TL is up-left of the centre in the box frame; corners are TL, TR, BR, BL
        tl, tr, br, bl = d.corners_px
        assert tr[0] > tl[0] and bl[1] > tl[1] and br[0] > bl[0]
    assert set(dets.timings_ms) == {"pre", "infer", "post", "total"}
    assert dets.method == "unet"
    assert all(0.8 < m.score <= 1.0 for m in dets.modules)


def test_other_image_size_maps_back(net_path):
    # 1280x720: same content aspect, rectangles scaled by 2/3
    s = 1280 / 1920
    truth = [OrientedBox((b.center_px[0] * s, b.center_px[1] * s), (b.size_px[0] * s, b.size_px[1] * s),
                         b.angle_rad) for b in TRUTH]
    dets = UNetDetector(weights=net_path, threads=1).detect(scene(truth, (1280, 720)))
    assert len(dets.modules) == 3
    match(dets, truth, 0.88)


def test_erosion_splits_touching_modules_and_drops_specks(net_path):
    a = OrientedBox((600.0, 500.0), (160.0, 260.0), 0.0)
    b = OrientedBox((764.0, 500.0), (160.0, 260.0), 0.0)  # 4 px gap: merged at mask resolution
    img = scene([a, b])
    cv2.rectangle(img, (660, 495), (704, 505), (235, 230, 225), -1)  # a thin bridge between them
    cv2.circle(img, (1500, 200), 14, (235, 230, 225), -1)  # a speck (smaller than the kernel)
    merged = UNetDetector(weights=net_path, threads=1, open_px=0, min_area_px=1).detect(img)
    split = UNetDetector(weights=net_path, threads=1, open_px=2).detect(img)
    assert len(merged.modules) == 2  # a+b as one blob, plus the speck
    assert len(split.modules) == 2
    match(split, [a, b], 0.8)


def test_empty_image_gives_no_detections(net_path):
    dets = UNetDetector(weights=net_path, threads=1).detect(np.zeros((1080, 1920, 3), np.uint8))
    assert dets.modules == ()


@pytest.mark.parametrize("bad", [np.zeros((1080, 1920), np.uint8), np.zeros((1080, 1920, 3), np.float32),
                                 np.zeros((1080, 1920, 4), np.uint8), [[1, 2, 3]]])
def test_bad_input_is_rejected(net_path, bad):
    det = UNetDetector(weights=net_path, threads=1)
    with pytest.raises(DetectorInputError):
        det.detect(bad)


def test_missing_and_garbage_weights(tmp_path):
    with pytest.raises(WeightsError, match="nope.onnx"):
        UNetDetector(weights=tmp_path / "nope.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not an onnx model")
    with pytest.raises(WeightsError, match="junk.onnx"):
        UNetDetector(weights=junk)


def test_full_resolution_net_with_proportional_growth(tmp_path):
    # a stride-1 net (output at the input resolution) and small far-module-sized rectangles
    path = brightness_net(tmp_path / "full.onnx", pool=1)
    small = [OrientedBox((300.0 + 60 * k, 500.0), (40.0, 90.0), 0.0) for k in range(5)]  # 20 px gaps
    det = UNetDetector(weights=path, threads=1, grow_px=0.5, grow_frac=0.0, min_area_px=12)
    dets = det.detect(scene(small + TRUTH))
    assert len(dets.modules) == 8
    match(dets, small + TRUTH, 0.85)
    with pytest.raises(WeightsError, match="grow_frac"):
        UNetDetector(weights=path, threads=1, grow_frac=1.5)


def test_scaled_label_erosion_is_proportional_to_module_width():
    from inspector.train.data import eroded_instances, scaled_eroded_instances

    ids = np.zeros((80, 140), np.uint16)
    ids[10:20, 10:30] = 1  # 10 px wide
    ids[10:20, 30:50] = 2  # touching neighbour
    ids[30:70, 60:100] = 3  # 40 px wide
    count = lambda m: [int(np.count_nonzero(m[ids == k])) for k in (1, 2, 3)]  # noqa: E731
    # fixed 1 px (frac 0) equals the integer erosion; touching neighbours get a 2 px gap
    assert count(scaled_eroded_instances(ids, 0.0, 1.0)) == count(eroded_instances(ids, 1)) == [144, 144, 1444]
    # 12 % of the width: the small module keeps the 1 px minimum, the big one loses 5 px per side
    m = scaled_eroded_instances(ids, 0.12, 1.0)
    assert count(m) == [8 * 18, 8 * 18, 30 * 30]
    assert not m[10:20, 29:31].any()  # separated
    soft = scaled_eroded_instances(ids, 0.12, 1.0, soft=True)
    assert soft.dtype == np.float32 and soft.min() == 0.0 and soft.max() == 1.0
    assert np.all((soft > 0.5) == (m > 0))  # the binary mask is the soft one at 0.5
    assert soft[ids == 0].max() == 0.0


def test_presegmenter_mask_at_image_resolution(tmp_path):
    path = brightness_net(tmp_path / "pre.onnx", in_wh=(400, 240))
    pre = PreSegmenter(weights=path, threads=1, threshold=0.5)
    assert pre.net.content_wh == (400, 225)
    region = OrientedBox((960.0, 600.0), (1400.0, 300.0), np.radians(5.0))
    img = scene([region])
    m = pre.mask(img)
    assert m.shape == (1080, 1920) and m.dtype == np.uint8
    truth = np.zeros((1080, 1920), np.uint8)
    cv2.fillConvexPoly(truth, np.round(region.corners()).astype(np.int32), 255)
    inter = np.count_nonzero((m > 0) & (truth > 0))
    union = np.count_nonzero((m > 0) | (truth > 0))
    assert inter / union > 0.95


# --------------------------------------------------------------------------- shipped weights
from inspector.weights import default_weights_dir, load_manifest  # noqa: E402


def _shipped(name):
    try:
        return load_manifest(default_weights_dir() / "manifest.toml").entry(name)
    except WeightsError:
        return None


def _iou_matches(dets, quads, min_iou=0.5):
    used, found = set(), 0
    for q in quads:
        best = max(((quad_iou(d.corners_px, q), k) for k, d in enumerate(dets) if k not in used), default=(0, -1))
        if best[0] >= min_iou:
            found += 1
            used.add(best[1])
    return found, len(dets) - len(used)


@pytest.fixture(scope="module")
def rendered_flight(tmp_path_factory):
    """Two frames of fresh ppa1, ppb and ppa2 replicas (seed 4242, not used in training)."""
    dataset = pytest.importorskip("sitl.dataset")
    out = []
    for name in ("ppa1", "ppb", "ppa2"):
        folder = tmp_path_factory.mktemp(name) / name
        dataset.make_flight(name, folder, seed=4242, frames=2, progress=False)
        out.append(folder)
    return out


def _frames_with_truth(folder):
    import csv

    vis = {}
    with open(folder / "truth" / "visible.csv", newline="") as f:
        for r in csv.DictReader(f):
            vis.setdefault(int(r["frame"]), []).append(
                np.array([[float(r[f"u{k}"]), float(r[f"v{k}"])] for k in range(4)]))
    with open(folder / "frames.csv", newline="") as f:
        for r in csv.DictReader(f):
            yield cv2.imread(str(folder / r["file"]), cv2.IMREAD_COLOR), vis.get(int(r["frame"]), [])


@pytest.mark.skipif(_shipped("unet") is None, reason="no shipped U-Net weights in weights/manifest.toml")
def test_shipped_unet_detects_rendered_modules(rendered_flight):
    # regression floors per replica, below the measured rates (weights/MODEL_CARD.md): PPA2 at
    # 23 m (small far-row modules, merged neighbours, saturated sun reflection) is ~84 % on 40
    # frames of two replicas, short of the 99 % target; two frames vary more
    floor = {"ppa1": 0.95, "ppb": 0.95, "ppa2": 0.65}
    det = UNetDetector(threads=1)
    for folder in rendered_flight:  # each replica on its own
        found = possible = 0
        for img, quads in _frames_with_truth(folder):
            dets = det.detect(img)
            k, _ = _iou_matches(dets.modules, quads)
            found, possible = found + k, possible + len(quads)
        assert possible > 20, folder.name
        assert found / possible >= floor[folder.name], (folder.name, found, possible)


@pytest.mark.skipif(_shipped("preseg") is None, reason="no shipped pre-segmentation weights")
def test_shipped_preseg_covers_the_visible_modules(rendered_flight):
    pre = PreSegmenter(threads=1)
    inside = total = 0
    for folder in rendered_flight[:2]:  # ppa1, ppb
        for img, quads in _frames_with_truth(folder):
            m = pre.mask(img)
            for q in quads:
                c = np.round(q.mean(axis=0)).astype(int)
                inside += int(m[c[1], c[0]] > 0)
                total += 1
    assert total > 50 and inside / total >= 0.95, (inside, total)


def test_projected_truth_and_false_positive_count(rendered_flight):
    """Border-cut truth: the visible.csv quads are among the projected ones (exactly), the
    extra ones are clipped to the image, and only a detection matching no module is an FP."""
    from inspector.train.evaluate import ProjectedTruth, count_false_positives, match_visible
    from inspector.vision.postprocess import order_corners
    from inspector.vision.truth_detector import detection_from_quad

    folder = rendered_flight[0]
    truth = ProjectedTruth(folder)
    frames = list(_frames_with_truth(folder))
    vis = frames[0][1]
    quads = truth.quads(0)
    assert len(quads) > len(vis) > 8
    for q in vis:  # each fully visible module has a projected polygon with the same corners
        best = min(quads, key=lambda p: np.abs(p.mean(0) - q.mean(0)).sum())
        assert len(best) == 4 and quad_iou(best, q) > 0.999
    w, h = truth.cam.width, truth.cam.height
    allp = np.concatenate(quads)
    assert allp[:, 0].min() >= -0.51 and allp[:, 0].max() <= w - 0.49
    assert allp[:, 1].min() >= -0.51 and allp[:, 1].max() <= h - 0.49
    cut = [p for p in quads if np.isclose(p, -0.5, atol=1e-3).any() or np.isclose(p[:, 0], w - 0.5).any()
           or np.isclose(p[:, 1], h - 0.5).any()]
    assert cut, "expected modules cut by the image border"
    # detections: every visible module, every border-cut module, and one bogus box
    dets = [detection_from_quad(q) for q in vis]
    cut4 = [p for p in cut if len(p) == 4]  # clipped along one border: still a quadrilateral
    assert cut4
    dets += [detection_from_quad(order_corners(p)) for p in cut4]
    bogus = np.array([[5.0, 5.0], [40.0, 5.0], [40.0, 30.0], [5.0, 30.0]]) + [w / 2, 2]
    dets.append(detection_from_quad(bogus))
    k, used = match_visible(dets, vis)
    assert k == len(vis)
    assert count_false_positives(dets, used, quads) == 1


def test_folded_threshold_gives_the_same_mask_at_0_8(tmp_path):
    """calibrate.fold_threshold: p' > 0.8 exactly where the raw p > the calibrated threshold."""
    import shutil

    from inspector.train.calibrate import fold_threshold

    raw = brightness_net(tmp_path / "raw.onnx", gain=40.0)
    folded = tmp_path / "folded.onnx"
    shutil.copy(raw, folded)
    b = fold_threshold(folded, 0.93, 0.8)
    assert b == pytest.approx(np.log(4.0) - np.log(0.93 / 0.07))
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (270, 480, 3), dtype=np.uint8)
    p_raw = UNetDetector(weights=raw, threads=1).probability(img)
    p_fold = UNetDetector(weights=folded, threads=1).probability(img)
    assert 0.05 < (p_raw > 0.93).mean() < 0.95  # the test image straddles the threshold
    near = np.abs(p_raw - 0.93) < 1e-4  # float32 rounding right at the threshold
    assert np.array_equal((p_fold > 0.8)[~near], (p_raw > 0.93)[~near])
    with pytest.raises(ValueError, match="Sigmoid"):
        fold_threshold(_no_sigmoid(tmp_path), 0.9)


def _no_sigmoid(tmp_path):
    nodes = [helper.make_node("Identity", ["image"], ["mask"])]
    graph = helper.make_graph(nodes, "id", [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, 4, 4])],
                              [helper.make_tensor_value_info("mask", TensorProto.FLOAT, [1, 3, 4, 4])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(tmp_path / "id.onnx"))
    return tmp_path / "id.onnx"

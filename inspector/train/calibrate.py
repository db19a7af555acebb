"""Post-processing calibration of a trained U-Net on its validation images.

    .venv/bin/python -m inspector.train.calibrate --data data/h8_train --out weights

The network is run once per validation image; then the mask threshold and the rectangle
growth ``(grow_px, grow_frac)`` are chosen on the cached probabilities: for every threshold
the growth that maximises the mean IoU of the matched modules, then the threshold with the
highest detection success (IoU >= 0.5 against the instance rectangles, modules >= 16 px).
Only the training folder's own validation split is used (the same seeded permutation as the
training loop), never the flight replicas the detector is evaluated on.

Running the module on an ``--out`` folder rewrites its ``[models.unet.postprocess]`` and the
calibration metrics in the manifest, and the model card. The chosen threshold is folded into
the exported graph (:func:`fold_threshold`: a constant logit offset before the final sigmoid)
so that the shipped network is thresholded at the paper's 0.8 like every U-Net consumer
expects (the mission's ``detector.unet_threshold`` defaults to 0.8 and overrides the manifest).
"""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path

import numpy as np

from inspector.train.data import list_samples, read_ids, truth_quads

THRESHOLDS = (0.8, 0.85, 0.9, 0.95, 0.97, 0.98)


def _match(dets, quads, min_iou: float = 0.5) -> tuple[int, list[float]]:
    """(matched modules, their IoUs), greedy per module over detections with nearby centres."""
    from inspector.vision.postprocess import quad_iou

    if not dets or not quads:
        return 0, []
    centres = np.array([d.center_px for d in dets])
    used: set[int] = set()
    ious = []
    for q in quads:
        c = q.mean(axis=0)
        r = 0.75 * float(np.max(np.linalg.norm(q - c, axis=1)))
        near = np.nonzero(np.hypot(*(centres - c).T) < r)[0]
        best, bj = 0.0, -1
        for j in near:
            if j in used:
                continue
            v = quad_iou(dets[j].corners_px, q)
            if v > best:
                best, bj = v, int(j)
        if best >= min_iou:
            used.add(bj)
            ious.append(best)
    return len(ious), ious


def calibrate_postprocess(onnx_path: str | Path, files, grow0: float, frac0: float,
                          thresholds=THRESHOLDS, log=print, content_wh: tuple[int, int] | None = None) -> dict:
    """Choose threshold, grow_px and grow_frac on `files` (validation samples).

    Parameters
    ----------
    onnx_path : the exported U-Net
    files : validation :class:`inspector.train.data.SampleFiles`
    grow0, frac0 : growth implied by the label erosion [mask px], [-] (centre of the grid)
    thresholds : mask thresholds tried [-]
    content_wh : the net's content size (w, h) (None: 16:9 of the export input, the RGB nets)

    Returns
    -------
    dict with threshold, grow_px, grow_frac, val_detection_success, val_possible, and
    ``per_threshold`` (success per threshold tried)
    """
    import cv2

    from inspector.vision.unet import UNetDetector

    det = UNetDetector(weights=onnx_path, threads=1, content_size=content_wh)
    cache = []
    for f in files:
        img = cv2.imread(str(f.image), cv2.IMREAD_COLOR)
        quads = [q for q in truth_quads(read_ids(f.mask))
                 if min(np.linalg.norm(q[1] - q[0]), np.linalg.norm(q[2] - q[1])) >= 16]
        cache.append((det.probability(img), img.shape[:2], quads))
    possible = sum(len(c[2]) for c in cache)
    fracs = [0.0] if frac0 <= 0 else [max(0.0, frac0 + d) for d in (-0.04, 0.0, 0.04)]
    grows = np.arange(grow0 - 1.0, grow0 + 1.01, 0.5)
    best: dict = {}
    per_threshold = {}
    for thr in thresholds:
        det.threshold = float(thr)
        top = (-1.0, grow0, frac0)
        for gf in fracs:
            for g in grows:
                ious = []
                for prob, hw, quads in cache[:24]:
                    ious += _match(list(det.modules_from_probability(prob, hw, float(g), float(gf))), quads)[1]
                m = float(np.mean(ious)) if ious else 0.0
                if m > top[0]:
                    top = (m, float(g), float(gf))
        found = sum(_match(list(det.modules_from_probability(p, hw, top[1], top[2])), q)[0] for p, hw, q in cache)
        success = found / possible if possible else float("nan")
        per_threshold[f"{thr:g}"] = round(success, 4)
        log(f"threshold {thr:g}: grow_px {top[1]:.2f}, grow_frac {top[2]:.3f}, mean IoU {top[0]:.3f}, "
            f"val detection success {success:.4f}")
        if not best or success > best["val_detection_success"] + 1e-9:
            best = {"threshold": float(thr), "grow_px": round(top[1], 2), "grow_frac": round(top[2], 3),
                    "val_detection_success": success, "val_possible": possible}
    best["per_threshold"] = per_threshold
    return best


def fold_threshold(onnx_path: str | Path, threshold: float, target: float = 0.8) -> float:
    """Rewrite `onnx_path` so that ``p' > target`` exactly where the old ``p > threshold``.

    Inserts ``z + b`` with ``b = logit(target) - logit(threshold)`` before the graph's final
    Sigmoid (monotone: masks and component order are unchanged, scores shift). Returns ``b``.
    Needs the ``onnx`` package (train/dev extras).
    """
    import onnx
    from onnx import helper, numpy_helper

    if abs(threshold - target) < 1e-12:
        return 0.0
    model = onnx.load(str(onnx_path))
    g = model.graph
    out_name = g.output[0].name
    sig = [n for n in g.node if n.op_type == "Sigmoid" and out_name in n.output]
    if len(sig) != 1:
        raise ValueError(f"{onnx_path}: the output {out_name!r} is not produced by one Sigmoid node")
    logit = lambda p: float(np.log(p / (1.0 - p)))  # noqa: E731
    b = logit(target) - logit(threshold)
    node = sig[0]
    z = node.input[0]
    g.initializer.append(numpy_helper.from_array(np.array(b, np.float32), "threshold_offset"))
    idx = list(g.node).index(node)
    g.node.insert(idx, helper.make_node("Add", [z, "threshold_offset"], ["logit_shifted"], name="threshold_fold"))
    node.input[0] = "logit_shifted"
    onnx.checker.check_model(model)
    onnx.save(model, str(onnx_path))
    return b


def validation_files(data_dir: str | Path, seed: int, val_fraction: float = 0.1,
                     max_images: int | None = None) -> list:
    """The validation split of the training loop (same seeded permutation)."""
    files = list_samples(data_dir, need="masks")
    order = np.random.default_rng(seed).permutation(len(files))
    if max_images:
        order = order[:max_images]
    n_val = max(1, int(round(len(order) * val_fraction)))
    return [files[i] for i in order[:n_val]]


def main() -> None:
    from inspector.train.card import write_model_card
    from inspector.weights import write_manifest_entry

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="the training folder the model was trained on")
    ap.add_argument("--out", type=Path, required=True, help="folder with manifest.toml and unet.onnx")
    ap.add_argument("--model", default="unet", help="manifest entry to calibrate (default unet)")
    a = ap.parse_args()
    man = a.out / "manifest.toml"
    entry = tomllib.loads(man.read_text())["models"][a.model]
    t = entry["training"]
    files = validation_files(a.data, int(t["seed"]))
    frac = float(entry["postprocess"].get("grow_frac", 0.0))
    onnx_path = a.out / entry["file"]
    if "threshold_offset" in t:
        raise SystemExit(f"{man}: already calibrated (threshold folded into {onnx_path.name})")
    res = calibrate_postprocess(onnx_path, files, float(entry["postprocess"]["grow_px"]), frac,
                                content_wh=(int(entry["content_width"]), int(entry["content_height"])))
    offset = fold_threshold(onnx_path, res["threshold"], 0.8)
    from inspector.weights import sha256_file

    entry["sha256"] = sha256_file(onnx_path)
    entry["postprocess"].update(threshold=0.8, grow_px=res["grow_px"], grow_frac=res["grow_frac"])
    t["metrics"].update(val_detection_success=res["val_detection_success"], val_possible=res["val_possible"],
                        grow_px=res["grow_px"], grow_frac=res["grow_frac"],
                        val_success_per_raw_threshold=str(res["per_threshold"]))
    t["threshold_offset"] = offset
    t["calibrated_raw_threshold"] = res["threshold"]
    t["postprocess_calibration"] = (f"python -m inspector.train.calibrate --data {a.data} --out {a.out}"
                                    + (f" --model {a.model}" if a.model != "unet" else ""))
    write_manifest_entry(man, a.model, entry)
    write_model_card(a.out)
    print(res)


if __name__ == "__main__":
    main()

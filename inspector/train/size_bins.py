"""U-Net detection success by module size on the training folder's validation split.

    .venv/bin/python -m inspector.train.size_bins --data data/h8_train [--width 480] [--seed 0]

The size of a module is its short side on the net's input grid [net px] (the true instance
rectangle's short side in image px times the content resize factor). The smallest size from
which every bin reaches `--target` success is what :data:`inspector.vision.unet.
MIN_SHORT_SIDE_NET_PX` is chosen from (MODEL_CARD.md "Input size"): `auto_unet_width` then
grows the net input until the modules of the inspected row are expected at least that large.
Only the training loop's own validation split (same seeded permutation) is used, never the
flight replicas the detector is evaluated on.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

BIN_EDGES_NET_PX = (4.0, 6.0, 8.0, 10.0, 12.0, 14.0, 16.0, 20.0, 25.0, 30.0, 40.0, float("inf"))


def matched_flags(dets, quads, min_iou: float = 0.5) -> np.ndarray:
    """Per true quad: matched by a detection with IoU >= `min_iou` (each detection used once,
    quads in the given order take their best free detection)."""
    from inspector.vision.postprocess import quad_iou

    used: set[int] = set()
    out = np.zeros(len(quads), bool)
    for i, q in enumerate(quads):
        best, bj = 0.0, -1
        c = q.mean(axis=0)
        for j, d in enumerate(dets):
            if j in used or abs(d.center_px[0] - c[0]) > 300 or abs(d.center_px[1] - c[1]) > 300:
                continue
            v = quad_iou(d.corners_px, q)
            if v > best:
                best, bj = v, j
        if best >= min_iou:
            used.add(bj)
            out[i] = True
    return out


def binned_success(short_net_px: np.ndarray, found: np.ndarray,
                   edges: tuple[float, ...] = BIN_EDGES_NET_PX) -> list[dict]:
    """[{lo, hi, n, found, success}] per bin [lo, hi) of the short side [net px]."""
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        s = (short_net_px >= lo) & (short_net_px < hi)
        n = int(s.sum())
        rows.append({"lo": lo, "hi": hi, "n": n, "found": int(found[s].sum()),
                     "success": float(found[s].mean()) if n else float("nan")})
    return rows


def min_reliable_size(rows: list[dict], target: float, min_n: int = 20) -> float:
    """Lower edge of the smallest bin from which every bin with >= `min_n` modules reaches
    `target` success (inf when even the largest bin does not)."""
    best = float("inf")
    for r in reversed(rows):
        if r["n"] < min_n:
            continue
        if r["success"] < target:
            break
        best = r["lo"]
    return best


def measure(data_dir: str | Path, width_px: int, seed: int = 0, threads: int = 1,
            weights: str | Path | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(short side [net px], matched) of every validation module (>= 50 px^2, off the border)."""
    import cv2

    from inspector.train.calibrate import validation_files
    from inspector.train.data import read_ids, truth_quads
    from inspector.vision.unet import UNetDetector, unet_sizes

    det = UNetDetector(weights=weights, threads=threads, **unet_sizes(width_px))
    cw = det.net.content_wh[0]
    sizes, flags = [], []
    for f in validation_files(data_dir, seed):
        img = cv2.imread(str(f.image), cv2.IMREAD_COLOR)
        quads = truth_quads(read_ids(f.mask))
        if not quads:
            continue
        dets = list(det.detect(img).modules)
        flags.append(matched_flags(dets, quads))
        sides = [min(np.linalg.norm(q[1] - q[0]), np.linalg.norm(q[2] - q[1])) for q in quads]
        sizes.append(np.asarray(sides) * cw / img.shape[1])
    return np.concatenate(sizes), np.concatenate(flags)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="the training folder the model was trained on")
    ap.add_argument("--width", type=int, default=480, help="net input width [px]")
    ap.add_argument("--seed", type=int, default=0, help="the training seed (selects the validation split)")
    ap.add_argument("--target", type=float, default=0.95, help="success every bin from the minimum on must reach")
    ap.add_argument("--weights", type=Path, default=None, help="ONNX file (default: the manifest's unet)")
    a = ap.parse_args()
    sizes, found = measure(a.data, a.width, a.seed, weights=a.weights)
    rows = binned_success(sizes, found)
    for r in rows:
        print(f"short side {r['lo']:>4g}-{r['hi']:<4g} net px: n = {r['n']:5d}  success = {r['success']:.3f}")
    print(json.dumps({"width": a.width, "modules": int(sizes.size), "success": float(found.mean()),
                      "target": a.target, "min_reliable_net_px": min_reliable_size(rows, a.target)}))


if __name__ == "__main__":  # pragma: no cover
    main()

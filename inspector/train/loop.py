"""Training loops for the U-Net module detector and the row-area pre-segmenter, ONNX export,
validation through the runtime detector, manifest + model card entries.

Recipe (no pretrained weights can be downloaded here, so everything trains from scratch):
Adam, lr 2e-3 with cosine decay (the paper's 1e-5 is a fine-tuning rate for pretrained
weights), BCE + soft-Dice on soft targets, batch 8, photometric augmentation + flips on top of
the renderer's domain randomisation, 10 % of the images held out for validation.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from inspector.train.data import augment, list_samples, prepare, read_ids, truth_quads

SPECS = {
    # kind: content (w, h), input (w, h), label erosion at content resolution [px]
    "unet": ((480, 270), (480, 272), 2),
    "preseg": ((400, 225), (400, 240), 0),
}


@dataclass(frozen=True, slots=True)
class TrainConfig:
    kind: str = "unet"  # unet | preseg
    epochs: int = 30
    batch: int = 8
    lr: float = 2e-3
    seed: int = 0
    base: int = 16
    threads: int = 1  # torch threads: the machine is shared
    val_fraction: float = 0.1
    max_images: int | None = None
    crop_wh: tuple[int, int] | None = (256, 144)  # random training crops; None = full input
    out_stride: int = 2  # 1: full-resolution mask (unet: sub-pixel "shuffle" head)
    erode_frac: float = 0.0  # > 0: label erosion per side = max(erode_px, erode_frac * module width)
    erode_px: float | None = None  # label erosion per side [content px]; None = SPECS default
    far_weight: float = 1.0  # sampling weight of images with index.csv distance_m >= 18 m
    content_wh: tuple[int, int] | None = None  # net content (w, h); None = SPECS (thermal 640x512: 480x384)


def train_segmenter(data_dir: str | Path, out_dir: str | Path, cfg: TrainConfig, command: str,
                    log=print) -> dict:
    """Train, export `<kind>.onnx` into `out_dir`, validate it, update manifest.toml; return metrics."""
    import torch

    from inspector.train.models import DSUNet, export_onnx

    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    rng = np.random.default_rng(cfg.seed)
    content_wh, input_wh, erode_px = SPECS[cfg.kind]
    if cfg.content_wh is not None:
        content_wh = cfg.content_wh
        input_wh = (-(-content_wh[0] // 16) * 16, -(-content_wh[1] // 16) * 16)
    if cfg.erode_px is not None:
        erode_px = cfg.erode_px
    stride = cfg.out_stride
    files = list_samples(data_dir, need="rows" if cfg.kind == "preseg" else "masks")
    order = rng.permutation(len(files))
    if cfg.max_images:
        order = order[: cfg.max_images]
    n_val = max(1, int(round(len(order) * cfg.val_fraction)))
    val_files = [files[i] for i in order[:n_val]]
    tr_files = [files[i] for i in order[n_val:]]
    t0 = time.perf_counter()
    xs, ys = prepare(tr_files, cfg.kind, content_wh, input_wh, stride, erode_px, cfg.erode_frac)
    xv, yv = prepare(val_files, cfg.kind, content_wh, input_wh, stride, erode_px, cfg.erode_frac)
    log(f"loaded {len(tr_files)} train / {len(val_files)} val images in {time.perf_counter() - t0:.0f} s")
    weights = _sample_weights(Path(data_dir), tr_files, cfg.far_weight)

    net = DSUNet(base=cfg.base, levels=4, out_stride=stride, head="shuffle" if stride == 1 else "conv")
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    steps_per_epoch = max(1, len(xs) // cfg.batch)
    total = cfg.epochs * steps_per_epoch
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s / total, 1.0))))
    pos = float(ys.mean())
    bce = torch.nn.BCEWithLogitsLoss(pos_weight=torch.tensor(min(max((1 - pos) / max(pos, 1e-3), 1.0), 4.0)))

    def to_tensor(x: np.ndarray) -> "torch.Tensor":
        return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2))).float().div_(255.0)

    history = []
    for epoch in range(cfg.epochs):
        net.train()
        perm = (rng.permutation(len(xs)) if weights is None else
                rng.choice(len(xs), size=len(xs), replace=True, p=weights))
        losses = []
        te = time.perf_counter()
        for s in range(steps_per_epoch):
            idx = perm[s * cfg.batch:(s + 1) * cfg.batch]
            batch = [augment(*_crop(xs[i], ys[i], cfg.crop_wh, rng, stride), rng)
                     for i in idx]
            xb = to_tensor(np.stack([b[0] for b in batch]))
            yb = torch.from_numpy(np.stack([b[1] for b in batch]))[:, None]
            logits = net(xb)
            p = torch.sigmoid(logits)
            dice = 1 - (2 * (p * yb).sum() + 1) / (p.sum() + yb.sum() + 1)
            loss = bce(logits, yb) + dice
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            losses.append(loss.item())
        net.eval()
        with torch.no_grad():
            pv = torch.sigmoid(net(to_tensor(xv))).numpy()[:, 0]
        val_iou = _binary_iou(pv > 0.5, yv > 0.5)
        history.append({"epoch": epoch + 1, "loss": float(np.mean(losses)), "val_mask_iou": val_iou})
        log(f"epoch {epoch + 1}/{cfg.epochs}: loss {np.mean(losses):.4f}, val mask IoU {val_iou:.3f} "
            f"({time.perf_counter() - te:.0f} s)")

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    onnx_path = out_dir / f"{cfg.kind}.onnx"
    export_onnx(net, str(onnx_path), input_wh)
    metrics: dict = {"val_mask_iou": history[-1]["val_mask_iou"], "train_loss": history[-1]["loss"],
                     "n_train": len(tr_files), "n_val": len(val_files)}
    # label erosion at content res -> output res, + the half pixel a pixel-centre contour loses;
    # with proportional erosion the size-dependent part is grow_frac (the minimum is ignored)
    grow_px = 0.5 + (erode_px / stride if cfg.erode_frac <= 0 else 0.0)
    grow_frac = 0.0
    if cfg.kind == "unet":
        if cfg.erode_frac > 0:  # per side r*s of the true width s; the detected one is (1-2r)s
            grow_frac = cfg.erode_frac / (1 - 2 * cfg.erode_frac)
        grow_px, grow_frac = calibrate_grow(onnx_path, val_files, grow_px, grow_frac, content_wh)
        metrics.update(validate_detector(onnx_path, val_files, grow_px, grow_frac, content_wh))
        metrics["grow_px"] = grow_px
        metrics["grow_frac"] = grow_frac
    (out_dir / f"{cfg.kind}.history.json").write_text(json.dumps(history, indent=1))
    return {"onnx": onnx_path, "metrics": metrics, "content_wh": content_wh, "input_wh": input_wh,
            "erode_px": erode_px, "erode_frac": cfg.erode_frac, "grow_px": grow_px, "grow_frac": grow_frac,
            "out_stride": stride, "n_train": len(tr_files), "n_val": len(val_files),
            "command": command, "config": cfg}


def _sample_weights(root: Path, files, far_weight: float) -> np.ndarray | None:
    """Per-image sampling probabilities: `far_weight` for views from >= 18 m (index.csv)."""
    if far_weight == 1.0 or not (root / "index.csv").is_file():
        return None
    import csv

    with open(root / "index.csv", newline="") as f:
        dist = {Path(r["image"]).stem: float(r["distance_m"]) for r in csv.DictReader(f)
                if r.get("image") and r.get("distance_m")}
    w = np.array([far_weight if dist.get(f.image.stem, 0.0) >= 18.0 else 1.0 for f in files])
    return w / w.sum()


def _crop(x: np.ndarray, y: np.ndarray, crop_wh, rng, stride: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Random crop (input px; offsets multiples of the output stride so the target stays aligned)."""
    if crop_wh is None:
        return x, y
    cw, ch = crop_wh
    s = stride
    x0 = s * int(rng.integers(0, (x.shape[1] - cw) // s + 1))
    y0 = s * int(rng.integers(0, (x.shape[0] - ch) // s + 1))
    return x[y0:y0 + ch, x0:x0 + cw], y[y0 // s:(y0 + ch) // s, x0 // s:(x0 + cw) // s]


def _binary_iou(a: np.ndarray, b: np.ndarray) -> float:
    u = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / u) if u else 1.0


def _match(dets, quads, min_iou=0.5) -> tuple[int, int]:
    from inspector.vision.postprocess import quad_iou

    found, used = 0, set()
    for q in quads:
        cands = [(quad_iou(d.corners_px, q), k) for k, d in enumerate(dets) if k not in used]
        best = max(cands, default=(0.0, -1))
        if best[0] >= min_iou:
            found += 1
            used.add(best[1])
    return found, len(dets) - len(used)


def calibrate_grow(onnx_path: Path, files, grow0: float, frac0: float = 0.0,
                   content_wh: tuple[int, int] | None = None) -> tuple[float, float]:
    """Rectangle growth ``(grow_px [mask px], grow_frac [-])`` that maximises the mean IoU of the
    matched detections on `files` (grid around the values implied by the label erosion)."""
    from inspector.vision.postprocess import quad_iou
    from inspector.vision.unet import UNetDetector
    import cv2

    det = UNetDetector(weights=onnx_path, threads=1, content_size=content_wh)
    cache = []
    for f in files[:30]:
        img = cv2.imread(str(f.image), cv2.IMREAD_COLOR)
        cache.append((det.probability(img), img.shape[:2], truth_quads(read_ids(f.mask))))
    fracs = [0.0] if frac0 <= 0 else [max(0.0, frac0 + d) for d in (-0.06, -0.03, 0.0, 0.03, 0.06)]
    best, best_iou = (grow0, frac0), -1.0
    for gf in fracs:
        for g in np.arange(grow0 - 1.0, grow0 + 1.01, 0.25 if frac0 <= 0 else 0.5):
            ious = []
            for prob, hw, quads in cache:
                dets = det.modules_from_probability(prob, hw, float(g), float(gf))
                for q in quads:
                    v = max((quad_iou(d.corners_px, q) for d in dets), default=0.0)
                    if v >= 0.5:
                        ious.append(v)
            m = float(np.mean(ious)) if ious else 0.0
            if m > best_iou:
                best, best_iou = (float(g), float(gf)), m
    return round(best[0], 2), round(best[1], 3)


def validate_detector(onnx_path: Path, files, grow_px: float, grow_frac: float = 0.0,
                      content_wh: tuple[int, int] | None = None) -> dict:
    """Detection success (IoU >= 0.5 with the instance's rectangle) through the runtime detector."""
    from inspector.vision.unet import UNetDetector
    import cv2

    det = UNetDetector(weights=onnx_path, threads=1, grow_px=grow_px, grow_frac=grow_frac, content_size=content_wh)
    found = possible = 0
    for f in files:
        img = cv2.imread(str(f.image), cv2.IMREAD_COLOR)
        quads = truth_quads(read_ids(f.mask))
        # only modules large enough to be possible detections at this input size
        quads = [q for q in quads if min(np.linalg.norm(q[1] - q[0]), np.linalg.norm(q[2] - q[1])) >= 16]
        dets = [d for d in det.detect(img).modules]
        k, _ = _match(dets, quads)
        found += k
        possible += len(quads)
    return {"val_detection_success": found / possible if possible else float("nan"),
            "val_possible": possible}

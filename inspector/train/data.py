"""Training data: folder format, label preparation (eroded instances, row areas), augmentation.

Folder format (what ``inspector dataset make train`` writes; also the format for
user-supplied annotated images)::

    DIR/
      images/NNNNNN.png|jpg   8-bit colour image (any size; all of one folder may differ)
      masks/NNNNNN.png        uint16 (or uint8) instance ids: 0 = background, k > 0 = module k
      rows/NNNNNN.png         optional uint8 row-area mask (non-zero = inside the inspected
                              row's area), needed for `inspector train preseg`
      index.csv               optional; when present its first column (or a column named
                              `file`/`image`/`frame`) lists the samples, else images/ is listed

Module labels for the U-Net are the instance masks eroded by ``erode_px`` (at the network's
content resolution): the paper erodes labels so that neighbouring modules are separated in
the prediction, and the detector's post-processing grows the rectangles back. With
``erode_frac > 0`` the erosion of each instance is proportional to its own size instead
(:func:`scaled_eroded_instances`): a fixed 2 px takes 40 % of a 10 px wide far module but
only 10 % of a near one, so the far modules' labels became slivers that the post-processing
removed (PPA2 at 23 m).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from inspector.errors import InspectorError

IMAGE_EXTS = (".png", ".jpg", ".jpeg")


@dataclass(frozen=True, slots=True)
class SampleFiles:
    image: Path
    mask: Path | None
    rows: Path | None


def list_samples(root: str | Path, need: str = "masks") -> list[SampleFiles]:
    """Samples of a training folder; `need` is "masks" or "rows" (the label that must exist)."""
    root = Path(root)
    img_dir = root / "images"
    if not img_dir.is_dir():
        raise InspectorError(f"{root}: no images/ folder (see docs: training data format)")
    stems: list[str] = []
    index = root / "index.csv"
    if index.is_file():
        with open(index, newline="") as f:
            rows = list(csv.reader(f))
        if rows:
            header = [h.strip().lower() for h in rows[0]]
            col = next((header.index(k) for k in ("file", "image", "frame", "name") if k in header), None)
            body = rows[1:] if col is not None or not rows[0][0].strip().isdigit() else rows
            for r in body:
                if r:
                    stems.append(Path(r[col if col is not None else 0].strip()).stem)
    if not stems:
        stems = sorted(p.stem for p in img_dir.iterdir() if p.suffix.lower() in IMAGE_EXTS)
    out = []
    for s in stems:
        if s.isdigit():
            s = f"{int(s):06d}" if not any((img_dir / f"{s}{e}").is_file() for e in IMAGE_EXTS) else s
        img = next((img_dir / f"{s}{e}" for e in IMAGE_EXTS if (img_dir / f"{s}{e}").is_file()), None)
        if img is None:
            raise InspectorError(f"{root}: sample {s!r} listed but images/{s}.png is missing")
        mask = root / "masks" / f"{s}.png"
        rows_p = root / "rows" / f"{s}.png"
        out.append(SampleFiles(img, mask if mask.is_file() else None, rows_p if rows_p.is_file() else None))
    missing = [o.image.name for o in out if (o.mask if need == "masks" else o.rows) is None]
    if missing:
        raise InspectorError(f"{root}: {len(missing)} samples without {need}/ labels, e.g. {missing[0]}")
    if not out:
        raise InspectorError(f"{root}: no training images in images/")
    return out


def eroded_instances(ids: np.ndarray, erode_px: int) -> np.ndarray:
    """Binary mask of instance pixels whose whole (2e+1)^2 neighbourhood has the same id.

    Touching instances are thereby separated by 2e pixels, every instance shrinks by e.
    """
    ids = np.asarray(ids)
    if ids.dtype not in (np.uint8, np.uint16):
        ids = ids.astype(np.uint16)
    if erode_px <= 0:
        return (ids > 0).astype(np.uint8)
    k = np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8)
    lo = cv2.erode(ids, k, borderType=cv2.BORDER_REPLICATE)
    hi = cv2.dilate(ids, k, borderType=cv2.BORDER_REPLICATE)
    return ((lo == hi) & (ids > 0)).astype(np.uint8)


def scaled_eroded_instances(ids: np.ndarray, erode_frac: float, erode_min_px: float = 1.0,
                            soft: bool = False) -> np.ndarray:
    """Instance pixels deeper than ``e = max(erode_min_px, erode_frac * s)`` inside their
    instance, ``s`` being the instance's width (twice its largest inscribed radius: the
    shorter side of a rectangle).

    Depth is measured to the nearest pixel edge shared with another id (background or another
    instance), so touching instances are separated by the sum of their erosions. For an
    integer erosion ``e`` and ``erode_frac = 0`` this equals :func:`eroded_instances` up to the
    chessboard-vs-Euclidean corner rounding.

    Parameters
    ----------
    ids : (H, W) instance ids, 0 = background
    erode_frac : erosion per side as a fraction of the instance width [-]
    erode_min_px : smallest erosion per side [px]
    soft : False: uint8 {0, 1} (depth > e); True: float32 coverage ``clip(depth - e + 0.5, 0, 1)``
        (the fraction of the pixel beyond the eroded edge, so the label edge is sub-pixel)
    """
    from scipy import ndimage

    ids = np.asarray(ids)
    if ids.dtype not in (np.uint8, np.uint16):
        ids = ids.astype(np.uint16)
    k = np.ones((3, 3), np.uint8)
    edge = (cv2.erode(ids, k, borderType=cv2.BORDER_REPLICATE) != cv2.dilate(ids, k, borderType=cv2.BORDER_REPLICATE))
    inner = (ids > 0) & ~edge
    # distance of each pixel centre to the nearest edge pixel's centre; + 0.5 = to the edge line
    depth = cv2.distanceTransform(inner.astype(np.uint8), cv2.DIST_L2, 5) + np.float32(0.5)
    depth[ids == 0] = 0.0
    n = int(ids.max())
    if n == 0:
        return np.zeros(ids.shape, np.float32 if soft else np.uint8)
    width = 2.0 * np.asarray(ndimage.maximum(depth, ids, index=np.arange(n + 1)), np.float32)
    erosion = np.maximum(np.float32(erode_min_px), np.float32(erode_frac) * width)
    if soft:
        return np.where(ids > 0, np.clip(depth - erosion[ids] + 0.5, 0.0, 1.0), 0.0).astype(np.float32)
    return ((depth > erosion[ids]) & (ids > 0)).astype(np.uint8)


def read_ids(path: Path) -> np.ndarray:
    ids = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if ids is None:
        raise InspectorError(f"{path}: cannot read the mask")
    if ids.ndim == 3:
        ids = ids[..., 0]
    return ids


def prepare(files: list[SampleFiles], kind: str, content_wh: tuple[int, int], input_wh: tuple[int, int],
            out_stride: int = 2, erode_px: int = 2, erode_frac: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Load and resize a set once: images (N, H_in, W_in, 3) uint8 RGB, targets (N, H_m, W_m) float32.

    Targets are soft (area-averaged) at the output resolution; the padding is background.
    ``erode_frac > 0`` selects the size-proportional erosion (``erode_px`` is then its
    minimum per side), see :func:`scaled_eroded_instances`.
    """
    cw, ch = content_wh
    iw, ih = input_wh
    mw, mh = iw // out_stride, ih // out_stride
    cmw, cmh = cw // out_stride, int(round(ch / out_stride))  # content on the output grid
    xs = np.zeros((len(files), ih, iw, 3), np.uint8)
    ys = np.zeros((len(files), mh, mw), np.float32)
    for i, f in enumerate(files):
        img = cv2.imread(str(f.image), cv2.IMREAD_COLOR)
        if img is None:
            raise InspectorError(f"{f.image}: cannot read the image")
        xs[i, :ch, :cw] = cv2.resize(img, (cw, ch), interpolation=cv2.INTER_AREA)[..., ::-1]
        if kind == "preseg":
            lab = (read_ids(f.rows) > 0).astype(np.uint8)
            lab = cv2.resize(lab * 255, (cw, ch), interpolation=cv2.INTER_AREA)
            t = lab.astype(np.float32) / 255.0
        else:
            ids = read_ids(f.mask)
            ids = cv2.resize(ids, (cw, ch), interpolation=cv2.INTER_NEAREST)
            if erode_frac > 0:
                t = scaled_eroded_instances(ids, erode_frac, erode_px, soft=True)
            else:
                t = eroded_instances(ids, erode_px).astype(np.float32)
        ys[i, :cmh, :cmw] = cv2.resize(t, (cmw, cmh), interpolation=cv2.INTER_AREA)
    return xs, ys


def augment(x: np.ndarray, y: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Photometric domain randomisation + horizontal flip on one (H, W, 3) uint8 sample."""
    img = x.astype(np.float32)
    if rng.random() < 0.5:
        img, y = img[:, ::-1], y[:, ::-1]
    gain = rng.uniform(0.6, 1.4) * rng.uniform(0.85, 1.15, size=3)
    img = img * gain + rng.uniform(-30, 30)
    mean = img.mean()
    img = (img - mean) * rng.uniform(0.7, 1.3) + mean
    if rng.random() < 0.3:
        g = rng.uniform(0.7, 1.4)
        img = 255.0 * (np.clip(img, 0, 255) / 255.0) ** g
    if rng.random() < 0.3:
        k = int(rng.choice([3, 5]))
        img = cv2.GaussianBlur(img, (k, k), 0)
    if rng.random() < 0.5:
        img = img + rng.normal(0, rng.uniform(2, 10), img.shape)
    return np.clip(img, 0, 255).astype(np.uint8), np.ascontiguousarray(y)


def truth_quads(ids: np.ndarray, min_area_px: int = 50) -> list[np.ndarray]:
    """(4, 2) minimum-area rectangles of the instances not touching the image border [px]."""
    out = []
    h, w = ids.shape
    n = int(ids.max())
    if n == 0:
        return out
    ys, xs = np.nonzero(ids)
    vals = ids[ys, xs]
    order = np.argsort(vals, kind="stable")
    vals, ys, xs = vals[order], ys[order], xs[order]
    starts = np.searchsorted(vals, np.arange(1, n + 2))
    for k in range(n):
        a, b = starts[k], starts[k + 1]
        if b - a < min_area_px:
            continue
        px, py = xs[a:b], ys[a:b]
        if px.min() == 0 or py.min() == 0 or px.max() == w - 1 or py.max() == h - 1:
            continue
        pts = np.column_stack([px, py]).astype(np.float32)
        (cx, cy), (bw, bh), ang = cv2.minAreaRect(pts)
        out.append(cv2.boxPoints(((cx, cy), (bw + 1, bh + 1), ang)))
    return out

"""Shared mask/contour -> oriented-rectangle helpers for the CNN detectors.

Conventions (all detectors agree on them):

- An oriented box is described by its centre, its size ``(w, h)`` and ``angle_rad``, the
  direction of its *width* edge in the image. The width edge is the one whose direction is
  closer to the image x axis, so ``angle_rad`` lies in ``(-pi/4, pi/4]`` and ``w`` is the
  extent along that edge (not necessarily the longer side: a portrait module seen upright has
  ``w < h``).
- Corners are ordered TL, TR, BR, BL: TL is reached from the centre by going half a width
  against the width direction and half a height up (negative image y).
- The rectangles are fitted at mask resolution and then mapped to full-resolution pixels with
  an affine ``(scale, offset)`` map; scaling rectangles is ~20x cheaper than scaling masks.

Pixel convention: OpenCV, pixel centres at integers. A mask pixel ``(i, j)`` of a mask that
was produced from an image resized by ``s = mask_size / image_size`` covers image pixel
centres ``(j + 0.5) / s - 0.5``: see :func:`mask_to_image_affine`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from inspector.types import ModuleDetection


@dataclass(frozen=True, slots=True)
class OrientedBox:
    """An oriented rectangle in some pixel frame (see module docstring for conventions)."""

    center_px: tuple[float, float]
    size_px: tuple[float, float]  # (w, h) along the width edge and perpendicular to it
    angle_rad: float  # direction of the width edge, in (-pi/4, pi/4]

    def corners(self) -> np.ndarray:
        """(4, 2) corners TL, TR, BR, BL [px]."""
        cx, cy = self.center_px
        w, h = self.size_px
        ew = np.array([np.cos(self.angle_rad), np.sin(self.angle_rad)])
        eh = np.array([-ew[1], ew[0]])  # width direction rotated +90 deg in image = "down"
        c = np.array([cx, cy])
        return np.stack(
            [c - ew * w / 2 - eh * h / 2, c + ew * w / 2 - eh * h / 2,
             c + ew * w / 2 + eh * h / 2, c - ew * w / 2 + eh * h / 2]
        )


def box_from_cv_rect(rect: tuple) -> OrientedBox:
    """Normalise an OpenCV ``RotatedRect`` ((cx, cy), (w, h), angle_deg) to :class:`OrientedBox`.

    OpenCV's angle convention changed between versions; this uses only the geometry: the
    rectangle's first edge is at ``angle_deg`` and has length ``w``, the other at
    ``angle_deg + 90`` with length ``h``. The edge closer to the image x axis becomes the width.
    """
    (cx, cy), (w, h), angle_deg = rect
    a = float(np.radians(angle_deg))
    a = (a + np.pi / 2) % np.pi - np.pi / 2  # a line direction is modulo pi: [-pi/2, pi/2)
    if a > np.pi / 4:  # the other edge (a - pi/2, length h) is closer to x
        w, h, a = h, w, a - np.pi / 2
    elif a <= -np.pi / 4:
        w, h, a = h, w, a + np.pi / 2
    return OrientedBox((float(cx), float(cy)), (float(w), float(h)), float(a))


def order_corners(pts_px: np.ndarray) -> np.ndarray:
    """Order 4 corners of a convex quadrilateral TL, TR, BR, BL.

    Uses the quad's own edge directions (not the image axes alone), so it is correct for
    rotated quads up to +-45 deg: the two corners with the smallest projection onto the
    "down" direction are the top ones; of those, the one further against the width direction
    is TL.

    Parameters
    ----------
    pts_px : (4, 2) corners in any order [px]
    """
    p = np.asarray(pts_px, float).reshape(4, 2)
    c = p.mean(axis=0)
    ang = np.arctan2(p[:, 1] - c[1], p[:, 0] - c[0])
    p = p[np.argsort(ang)]  # cyclic order (clockwise on screen, y down)
    # Of the 4 cyclic rotations, pick the one whose first edge (TL->TR) is most horizontal
    # and points to +x, with the edge below it (BR, BL) lower in the image.
    best, best_score = p, -np.inf
    for k in range(4):
        q = np.roll(p, -k, axis=0)
        e = q[1] - q[0]
        n = np.linalg.norm(e) + 1e-12
        score = e[0] / n  # cos of the angle to +x
        if score > best_score:
            best, best_score = q, score
    return best


def mask_to_image_affine(mask_hw: tuple[int, int], image_hw: tuple[int, int],
                         content_hw: tuple[int, int] | None = None) -> tuple[float, float, float, float]:
    """Affine map from mask pixel coordinates to image pixel coordinates.

    Parameters
    ----------
    mask_hw : (height, width) of the mask grid that covers the network input [px]
    image_hw : (height, width) of the original image [px]
    content_hw : (height, width) of the part of the network input (in mask px) that holds the
        resized image when the input was padded at the bottom/right; defaults to `mask_hw`

    Returns
    -------
    (sx, sy, ox, oy) with ``u_img = sx * u_mask + ox`` and ``v_img = sy * v_mask + oy``.
    """
    ch, cw = content_hw if content_hw is not None else mask_hw
    ih, iw = image_hw
    sx, sy = iw / cw, ih / ch
    return sx, sy, 0.5 * sx - 0.5, 0.5 * sy - 0.5


@dataclass(frozen=True, slots=True)
class MaskRects:
    """The oriented rectangles of a mask's components as arrays (N boxes, mask px).

    center_px (N, 2), size_px (N, 2) (w, h), angle_rad (N,) follow the :class:`OrientedBox`
    conventions; contours_px holds each component's outer contour (K, 2) float32; score (N,).
    """

    center_px: np.ndarray
    size_px: np.ndarray
    angle_rad: np.ndarray
    contours_px: tuple[np.ndarray, ...]
    score: np.ndarray

    def __len__(self) -> int:
        return len(self.angle_rad)

    def boxes(self) -> list[OrientedBox]:
        return [OrientedBox((float(c[0]), float(c[1])), (float(z[0]), float(z[1])), float(a))
                for c, z, a in zip(self.center_px.tolist(), self.size_px.tolist(), self.angle_rad.tolist())]


def normalise_cv_rects(center_px: np.ndarray, size_px: np.ndarray, angle_deg: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`box_from_cv_rect` for N rectangles at once (same arithmetic, elementwise).

    Returns (center (N, 2), size (N, 2) (w, h), angle_rad (N,)).
    """
    c = np.asarray(center_px, float).reshape(-1, 2)
    wh = np.array(size_px, float).reshape(-1, 2)
    a = np.radians(np.asarray(angle_deg, float).reshape(-1))
    a = (a + np.pi / 2) % np.pi - np.pi / 2
    hi, lo = a > np.pi / 4, a <= -np.pi / 4
    swap = hi | lo
    wh[swap] = wh[swap][:, ::-1]
    a = np.where(hi, a - np.pi / 2, np.where(lo, a + np.pi / 2, a))
    return c, wh, a


def rect_corners(center_px: np.ndarray, size_px: np.ndarray, angle_rad: np.ndarray) -> np.ndarray:
    """(N, 4, 2) corners TL, TR, BR, BL of N oriented rectangles (:meth:`OrientedBox.corners`)."""
    a = np.asarray(angle_rad, float).reshape(-1, 1)
    ew = np.concatenate([np.cos(a), np.sin(a)], axis=1)
    eh = np.stack([-ew[:, 1], ew[:, 0]], axis=1)
    c = np.asarray(center_px, float).reshape(-1, 2)
    z = np.asarray(size_px, float).reshape(-1, 2)
    hw = ew * z[:, :1] / 2
    hh = eh * z[:, 1:] / 2
    return np.stack([c - hw - hh, c + hw - hh, c + hw + hh, c - hw + hh], axis=1)


def rects_from_mask(mask: np.ndarray, prob: np.ndarray | None = None, open_px: int = 1,
                    grow_px: float = 0.0, min_area_px: int = 4, grow_frac: float = 0.0) -> MaskRects:
    """:func:`boxes_from_mask` as arrays (the per-frame path of the U-Net detector).

    One contour trace and one ``minAreaRect`` per component; the normalisation, the growth
    and everything after it are vectorised over the components.
    """
    m = (np.asarray(mask) > 0).astype(np.uint8)
    if open_px > 0:
        k = np.ones((2 * open_px + 1, 2 * open_px + 1), np.uint8)
        m = cv2.dilate(cv2.erode(m, k), k)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=4)
    if prob is not None and n > 1:
        # per-component probability sums over the foreground pixels only: the same additions
        # in the same (raster) order as over the whole grid, at ~half the cost
        lab = labels.ravel()
        fg = np.flatnonzero(lab)
        sums = np.bincount(lab[fg], weights=np.asarray(prob, np.float64).ravel()[fg], minlength=n)
        scores = sums / np.maximum(stats[:, cv2.CC_STAT_AREA], 1)
    else:
        scores = np.ones(n)
    keep, cnts, rects = [], [], []
    st = stats.tolist()
    for i in range(1, n):
        x, y, w, h, area = st[i]
        if area < min_area_px:
            continue
        sub = np.equal(labels[y:y + h, x:x + w], i).view(np.uint8)
        contours, _ = cv2.findContours(sub, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        if not contours:
            continue
        cnt = max(contours, key=len).reshape(-1, 2).astype(np.float32) + np.float32([x, y])
        keep.append(i)
        cnts.append(cnt)
        rects.append(cv2.minAreaRect(cnt))
    if not keep:
        z = np.zeros((0, 2))
        return MaskRects(z, z.copy(), np.zeros(0), (), np.zeros(0))
    r = np.array([(cx, cy, rw, rh, ang) for (cx, cy), (rw, rh), ang in rects], float)
    c, wh, a = normalise_cv_rects(r[:, :2], r[:, 2:4], r[:, 4])
    g = grow_px + grow_frac * wh.min(axis=1)
    wh = wh + 2 * g[:, None]
    return MaskRects(c, wh, a, tuple(cnts), np.asarray(scores, float)[keep])


def boxes_from_mask(mask: np.ndarray, prob: np.ndarray | None = None, open_px: int = 1,
                    grow_px: float = 0.0, min_area_px: int = 4,
                    grow_frac: float = 0.0) -> list[tuple[OrientedBox, np.ndarray, float]]:
    """Binary mask -> one oriented box per connected component (at mask resolution).

    The paper's post-processing: erosion drops specks and splits modules that touch through
    thin bridges, dilation restores their size (together: a morphological opening with a
    ``(2*open_px+1)`` square kernel), then connected components and minimum-area rectangles.

    Parameters
    ----------
    mask : (H, W) uint8 / bool, non-zero = module
    prob : optional (H, W) float probabilities; a component's score is their mean over it
        (1.0 without `prob`)
    open_px : radius of the erosion/dilation kernel [mask px]; 0 disables it
    grow_px : added to each side of every rectangle [mask px]: compensates labels that were
        eroded at training time, plus the half pixel that a pixel-centre contour loses
    min_area_px : components smaller than this (after opening) are dropped [mask px^2]
    grow_frac : further growth per side as a fraction of the rectangle's shorter side [-]
        (labels eroded in proportion to the module size: each side grows by
        ``grow_px + grow_frac * min(w, h)``)

    Returns
    -------
    list of (box, contour (K, 2) float32 [mask px], score)
    """
    r = rects_from_mask(mask, prob, open_px, grow_px, min_area_px, grow_frac)
    return [(b, c, float(sc)) for b, c, sc in zip(r.boxes(), r.contours_px, r.score.tolist())]


def box_from_contour_hull(contour_px: np.ndarray) -> OrientedBox:
    """Contour -> convex hull -> minimum-area rectangle (the paper's YOLO post-processing).

    OpenCV's ``minAreaRect`` implements the rotating-calipers rule: the minimum-area
    enclosing rectangle has one side collinear with an edge of the convex hull.
    """
    hull = cv2.convexHull(np.asarray(contour_px, np.float32).reshape(-1, 1, 2))
    return box_from_cv_rect(cv2.minAreaRect(hull))


def map_box(box: OrientedBox, affine: tuple[float, float, float, float]) -> OrientedBox:
    """Map an oriented box through ``(sx, sy, ox, oy)``; exact for sx == sy, else via corners."""
    sx, sy, ox, oy = affine
    cx, cy = box.center_px
    if np.isclose(sx, sy, rtol=1e-6):
        return OrientedBox((sx * cx + ox, sy * cy + oy), (box.size_px[0] * sx, box.size_px[1] * sy),
                           box.angle_rad)
    # Anisotropic: map the corners and refit (the image of a rectangle is a parallelogram).
    c = box.corners() * np.array([sx, sy]) + np.array([ox, oy])
    return box_from_cv_rect(cv2.minAreaRect(c.astype(np.float32)))


def detection_from_box(box: OrientedBox, score: float, contour_px: np.ndarray | None = None) -> ModuleDetection:
    """Package an (image-resolution) oriented box as a :class:`ModuleDetection`."""
    return ModuleDetection(
        corners_px=box.corners(),
        center_px=(float(box.center_px[0]), float(box.center_px[1])),
        size_px=(float(box.size_px[0]), float(box.size_px[1])),
        angle_rad=float(box.angle_rad),
        score=float(score),
        contour_px=contour_px,
    )


def quad_iou(a_px: np.ndarray, b_px: np.ndarray) -> float:
    """Intersection over union of two convex quads (4, 2) [px] (the paper's match criterion)."""
    a = np.asarray(a_px, np.float32).reshape(-1, 2)
    b = np.asarray(b_px, np.float32).reshape(-1, 2)
    a = cv2.convexHull(a).reshape(-1, 2)
    b = cv2.convexHull(b).reshape(-1, 2)
    inter, _ = cv2.intersectConvexConvex(a, b)
    ua = cv2.contourArea(a) + cv2.contourArea(b) - inter
    return float(inter / ua) if ua > 0 else 0.0

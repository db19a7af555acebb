"""U-Net module detection (the paper's first CNN method) and the pre-segmentation U-Net.

Pipeline of :class:`UNetDetector` for one frame:

1. *pre*: resize the BGR frame to the network's content size (480x270), pad to the input size
   (480x272: the net needs multiples of 16) at the bottom/right, BGR -> RGB, [0, 1], NCHW.
2. *infer*: onnxruntime (2 intra-op threads by default) -> per-pixel module probability,
   possibly at a fraction of the input resolution (the shipped net predicts at 1/2).
3. *post*: threshold (0.8), erosion then dilation (drops specks and splits modules touching
   through thin bridges), connected components, minimum-area rectangles at mask resolution,
   grown by the label erosion used in training, then mapped to full-resolution pixels
   (rectangles are scaled, never the mask).

Model contract (what `inspector train` exports; any ONNX model with this I/O works):
input ``(1, 3, H_in, W_in)`` float32 RGB in [0, 1]; one output ``(1, 1, H_m, W_m)`` float32
probabilities in [0, 1] with ``W_in / W_m == H_in / H_m`` an integer.

Input size. The net is fully convolutional and the shipped file has symbolic H/W
(:mod:`inspector.train.dynamic`), so it runs at any input whose sides are multiples of 16; the
manifest's 480x272 is the default. A far module is a few net pixels wide at 480 (PPA2 at 23 m:
~10x22), so :func:`auto_unet_width` picks the smallest width of :data:`UNET_WIDTHS` at which
the expected module short side (:func:`view_short_side_px`: the row's modules projected from
the camera position) reaches :data:`MIN_SHORT_SIDE_NET_PX`, and :func:`unet_sizes`
gives the (input, content) sizes of a width. The post-processing (opening, growth, minimum
area) stays in mask pixels: the net sees a nearer-looking module at a larger width.

:class:`PreSegmenter` runs the same kind of network trained on row-area masks (400x225,
no erosion) and returns a binary mask at the image resolution for the edge method.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from inspector.errors import ConfigError, WeightsError
from inspector.types import Detections, ModuleDetection
from inspector.vision.detector import StageClock, check_image
from inspector.vision.postprocess import map_box, mask_to_image_affine, rect_corners, rects_from_mask
from inspector.weights import WeightsEntry, open_model


# widths the detector may run at: multiples of 16, 16:9 content (the camera frame)
UNET_WIDTHS = (480, 640, 800, 960)
UNET_WIDTH_RANGE = (160, 1920)  # what the config accepts [px]
# smallest expected module short side [net px] the U-Net is trusted with (see MODEL_CARD.md
# "Input size"): chosen from the size-binned detection success on the TRAINING folder's
# validation split (python -m inspector.train.size_bins), never from the replicas
MIN_SHORT_SIDE_NET_PX = 12.0


def unet_sizes(width_px: int, aspect: tuple[int, int] = (16, 9)) -> dict[str, tuple[int, int]]:
    """UNetDetector keyword arguments of a net width: the content keeps `aspect`, the input pads
    its height up to a multiple of 16 (480 -> content 480x270 in a 480x272 input).

    Raises
    ------
    ConfigError
        for a width that is not a multiple of 16 or outside :data:`UNET_WIDTH_RANGE`.
    """
    lo, hi = UNET_WIDTH_RANGE
    if isinstance(width_px, bool) or not isinstance(width_px, int) or width_px % 16 or not lo <= width_px <= hi:
        raise ConfigError(f"U-Net input width {width_px!r} must be a multiple of 16 in [{lo}, {hi}]")
    ch = round(width_px * aspect[1] / aspect[0])
    return {"input_size": (width_px, -(-ch // 16) * 16), "content_size": (width_px, ch)}


def manifest_unet_sizes(width: int | str, model: str, manifest: str | Path | None = None) -> dict[str, tuple[int, int]]:
    """`unet_sizes` of a manifest entry: its content aspect (e.g. 5:4 for the 640x512 thermal
    camera's net) at `width`; "auto" keeps the entry's own content width (the "auto" width rule is
    calibrated on RGB module sizes).

    Raises
    ------
    WeightsError
        for a missing manifest or entry; ConfigError for a bad width (`unet_sizes`).
    """
    from inspector.weights import load_manifest

    e = load_manifest(manifest).entry(model)
    w = e.content_width if width == "auto" else int(width)
    return unet_sizes(w, aspect=(e.content_width, e.content_height))


def net_scale(width_px: int, image_wh: tuple[int, int]) -> float:
    """Resize factor image -> net content at `width_px` (the smaller axis factor when the image
    is not 16:9, e.g. the narrow crop) [net px / image px]."""
    cw, ch = unet_sizes(width_px)["content_size"]
    return min(cw / image_wh[0], ch / image_wh[1])


def view_short_side_px(cam, camera_m: np.ndarray, corners_m: np.ndarray, quantile: float = 0.1) -> float:
    """Short side [image px] that a `quantile` of the modules `corners_m` (N, 4, 3) fully in the
    image are smaller than (default 0.1: the far end of the view), for a camera at `camera_m`
    looking at the nearest of them (distortion and roll ignored).

    The projected quad includes the foreshortening of tilted modules seen from above, like the
    training masks the minimum is measured on; a frontal view gives ``fx * short_side_m / d``.
    """
    from inspector.camera import look_at, project_points

    c = np.asarray(corners_m, float).reshape(-1, 4, 3)
    p = np.asarray(camera_m, float).reshape(3)
    centres = c.mean(axis=1)
    pose = look_at(p, centres[int(np.argmin(np.linalg.norm(centres - p, axis=1)))])
    px, depth = project_points(cam, pose, c.reshape(-1, 3))
    px, depth = px.reshape(-1, 4, 2), np.asarray(depth).reshape(-1, 4)
    inside = ((depth > 0).all(axis=1) & (px[..., 0] >= 0).all(axis=1) & (px[..., 0] < cam.width).all(axis=1)
              & (px[..., 1] >= 0).all(axis=1) & (px[..., 1] < cam.height).all(axis=1))
    q = px[inside] if inside.any() else px[[int(np.argmin(np.linalg.norm(centres - p, axis=1)))]]
    side_a = 0.5 * (np.linalg.norm(q[:, 1] - q[:, 0], axis=1) + np.linalg.norm(q[:, 2] - q[:, 3], axis=1))
    side_b = 0.5 * (np.linalg.norm(q[:, 2] - q[:, 1], axis=1) + np.linalg.norm(q[:, 3] - q[:, 0], axis=1))
    return float(np.quantile(np.minimum(side_a, side_b), quantile))


def auto_unet_width(short_side_px: float, image_wh: tuple[int, int],
                    min_short_px: float = MIN_SHORT_SIDE_NET_PX,
                    widths: tuple[int, ...] = UNET_WIDTHS) -> int:
    """The smallest width of `widths` at which a module whose short side is `short_side_px`
    image pixels (:func:`view_short_side_px`) is at least `min_short_px` net pixels (the
    largest width when none is enough).

    Parameters
    ----------
    short_side_px : expected module short side in the images the detector gets [px]
    image_wh : their (width, height) [px]
    """
    if not (short_side_px > 0 and math.isfinite(short_side_px)):
        raise ConfigError(f"auto U-Net width: module short side {short_side_px!r} px must be a positive number")
    for w in sorted(widths):
        if short_side_px * net_scale(w, image_wh) >= min_short_px:
            return w
    return max(widths)


# metadata_props keys of a size-dynamic net's export size (written by inspector.train.dynamic)
EXPORT_WIDTH_KEY = "inspector.export_input_width"
EXPORT_HEIGHT_KEY = "inspector.export_input_height"


class _SegNet:
    """Shared onnxruntime wrapper: BGR image -> probability map at the net's output grid."""

    def __init__(self, weights: str | Path | None, model: str, manifest: str | Path | None,
                 threads: int, input_size: tuple[int, int] | None,
                 content_size: tuple[int, int] | None, sha256: str | None) -> None:
        self.entry: WeightsEntry | None
        self.entry, self.path, self.session, inp = open_model(model, weights, sha256, manifest, threads)
        if self.entry is not None:
            input_size = input_size or (self.entry.input_width, self.entry.input_height)
            content_size = content_size or (self.entry.content_width, self.entry.content_height)
        self.input_name = inp.name
        shape = inp.shape
        h, w = shape[2], shape[3]
        static = isinstance(h, int) and isinstance(w, int)
        if input_size is None:
            if not static:  # a net converted by inspector.train.dynamic keeps its export size
                meta = self.session.get_modelmeta().custom_metadata_map
                try:
                    w, h = int(meta[EXPORT_WIDTH_KEY]), int(meta[EXPORT_HEIGHT_KEY])
                except (KeyError, ValueError):
                    raise WeightsError(f"{self.path}: dynamic input size {shape}: give input_size=(w, h)") from None
            input_size = (w, h)
        elif static and (int(input_size[0]), int(input_size[1])) != (w, h):
            raise WeightsError(f"{self.path}: the net's input is fixed at {w}x{h}, cannot run at "
                               f"{input_size[0]}x{input_size[1]} (convert it: python -m inspector.train.dynamic)")
        self.input_wh = (int(input_size[0]), int(input_size[1]))
        if content_size is None:  # the 16:9 camera frame inside the (padded) input
            content_size = (self.input_wh[0], min(self.input_wh[1], round(self.input_wh[0] * 9 / 16)))
        self.content_wh = (int(content_size[0]), int(content_size[1]))
        if self.content_wh[0] > self.input_wh[0] or self.content_wh[1] > self.input_wh[1]:
            raise WeightsError(f"{self.path}: content size {self.content_wh} exceeds input size {self.input_wh}")
        self._buf = np.zeros((1, 3, self.input_wh[1], self.input_wh[0]), np.float32)

    def preprocess(self, image_bgr: np.ndarray) -> np.ndarray:
        cw, ch = self.content_wh
        small = cv2.resize(image_bgr, (cw, ch), interpolation=cv2.INTER_LINEAR)
        # BGR -> RGB planes scaled straight into the padded buffer (padding stays 0; one
        # contiguous plane per channel: ~4x faster than a strided transpose + astype copy).
        scale = np.float32(1.0 / 255.0)
        planes = cv2.split(small)
        for c_out, plane in enumerate(planes[::-1]):
            np.multiply(plane, scale, out=self._buf[0, c_out, :ch, :cw], dtype=np.float32)
        return self._buf

    def infer(self, x: np.ndarray) -> np.ndarray:
        out = self.session.run(None, {self.input_name: x})[0]
        if out.ndim != 4 or out.shape[0] != 1 or out.shape[1] != 1:
            raise WeightsError(f"{self.path}: output shape {out.shape}, expected (1, 1, H, W)")
        return out[0, 0]

    def content_in_mask(self, prob_hw: tuple[int, int]) -> tuple[int, int]:
        """(h, w) of the image content on the output grid."""
        f = self.input_wh[0] / prob_hw[1]
        return int(round(self.content_wh[1] / f)), int(round(self.content_wh[0] / f))


class UNetDetector:
    """The paper's U-Net detector on onnxruntime.

    Parameters
    ----------
    weights : ONNX file; None = the manifest's `model` entry (sha256-verified)
    model : manifest entry name (default "unet")
    manifest : manifest path (default ``weights/manifest.toml``)
    threads : onnxruntime intra-op threads
    threshold : probability threshold of the mask [-] (paper: 0.8)
    open_px : erosion/dilation radius at mask resolution [mask px]
    grow_px : rectangle growth per side at mask resolution [mask px]: the label erosion the
        net was trained with plus 0.5 px (a pixel-centre contour is half a pixel short)
    grow_frac : further growth per side as a fraction of the rectangle's shorter side [-]
        (for nets trained with labels eroded in proportion to the module size)
    min_area_px : smallest component kept [mask px^2]
    input_size, content_size : (w, h) override of the network input / content size [px]
    sha256 : expected digest when `weights` is given explicitly
    keep_contours : attach the component contour (image px) to each detection
    """

    name = "unet"

    def __init__(self, weights: str | Path | None = None, model: str = "unet",
                 manifest: str | Path | None = None, threads: int = 2,
                 threshold: float | None = None, open_px: int | None = None,
                 grow_px: float | None = None, min_area_px: int | None = None,
                 grow_frac: float | None = None, input_size: tuple[int, int] | None = None,
                 content_size: tuple[int, int] | None = None, sha256: str | None = None,
                 keep_contours: bool = False) -> None:
        self.net = _SegNet(weights, model, manifest, threads, input_size, content_size, sha256)
        pp: dict[str, Any] = dict(self.net.entry.postprocess) if self.net.entry else {}
        self.threshold = float(threshold if threshold is not None else pp.get("threshold", 0.8))
        self.open_px = int(open_px if open_px is not None else pp.get("open_px", 1))
        self.grow_px = float(grow_px if grow_px is not None else pp.get("grow_px", 0.5))
        self.min_area_px = int(min_area_px if min_area_px is not None else pp.get("min_area_px", 4))
        self.grow_frac = float(grow_frac if grow_frac is not None else pp.get("grow_frac", 0.0))
        self.keep_contours = keep_contours
        if not 0.0 < self.threshold < 1.0:
            raise WeightsError(f"threshold = {self.threshold} must be in (0, 1)")
        if self.open_px < 0:
            raise WeightsError(f"open_px = {self.open_px} must be >= 0")
        if not 0.0 <= self.grow_frac < 1.0:
            raise WeightsError(f"grow_frac = {self.grow_frac} must be in [0, 1)")

    def probability(self, image_bgr: np.ndarray) -> np.ndarray:
        """Module probability on the net's output grid (content part only, no padding)."""
        check_image(image_bgr, self.name)
        prob = self.net.infer(self.net.preprocess(image_bgr))
        ch, cw = self.net.content_in_mask(prob.shape)
        return prob[:ch, :cw]

    def detect(self, image_bgr: np.ndarray) -> Detections:
        check_image(image_bgr, self.name)
        clock = StageClock()
        x = self.net.preprocess(image_bgr)
        clock.lap("pre")
        prob = self.net.infer(x)
        clock.lap("infer")
        ch, cw = self.net.content_in_mask(prob.shape)
        mods = self.modules_from_probability(prob[:ch, :cw], image_bgr.shape[:2])
        clock.lap("post")
        return Detections(mods, clock.done(), self.name)

    def modules_from_probability(self, prob: np.ndarray, image_hw: tuple[int, int],
                                 grow_px: float | None = None,
                                 grow_frac: float | None = None) -> tuple[ModuleDetection, ...]:
        """The post-processing alone: content probability map (see :meth:`probability`) ->
        detections in pixels of an image of size `image_hw` (h, w).

        `grow_px` / `grow_frac` override the detector's values (calibration after training).
        """
        mask = (prob > self.threshold).astype(np.uint8)
        sx, sy, ox, oy = mask_to_image_affine(prob.shape[:2], image_hw)
        g = self.grow_px if grow_px is None else grow_px
        gf = self.grow_frac if grow_frac is None else grow_frac
        r = rects_from_mask(mask, prob, self.open_px, g, self.min_area_px, gf)
        if len(r) == 0:
            return ()
        if not np.isclose(sx, sy, rtol=1e-6):  # anisotropic map: refit every box (map_box)
            boxes = [map_box(b, (sx, sy, ox, oy)) for b in r.boxes()]
            centre = np.array([b.center_px for b in boxes], float)
            size = np.array([b.size_px for b in boxes], float)
            angle = np.array([b.angle_rad for b in boxes], float)
        else:  # the rectangles scale exactly (map_box's isotropic case), all at once
            centre = np.stack([sx * r.center_px[:, 0] + ox, sy * r.center_px[:, 1] + oy], axis=1)
            size = np.stack([r.size_px[:, 0] * sx, r.size_px[:, 1] * sy], axis=1)
            angle = r.angle_rad
        corners = rect_corners(centre, size, angle)
        aff = np.float32([sx, sy]), np.float32([ox, oy])
        mods = [ModuleDetection(corners[i].copy(), (c[0], c[1]), (z[0], z[1]), a, sc,
                                r.contours_px[i] * aff[0] + aff[1] if self.keep_contours else None)
                for i, (c, z, a, sc) in enumerate(zip(centre.tolist(), size.tolist(), angle.tolist(),
                                                      r.score.tolist()))]
        return tuple(mods)


class PreSegmenter:
    """Row-area pre-segmentation for the edge method (paper: U-Net at 400x225, no erosion).

    Parameters are those of :class:`UNetDetector` (manifest entry "preseg" by default).
    """

    name = "preseg"

    def __init__(self, weights: str | Path | None = None, model: str = "preseg",
                 manifest: str | Path | None = None, threads: int = 2,
                 threshold: float | None = None, input_size: tuple[int, int] | None = None,
                 content_size: tuple[int, int] | None = None, sha256: str | None = None) -> None:
        self.net = _SegNet(weights, model, manifest, threads, input_size, content_size, sha256)
        pp = dict(self.net.entry.postprocess) if self.net.entry else {}
        self.threshold = float(threshold if threshold is not None else pp.get("threshold", 0.5))
        self.last_timings_ms: dict[str, float] = {}

    def mask_lowres(self, image_bgr: np.ndarray) -> np.ndarray:
        """uint8 {0, 255} row-area mask on the net's output grid (content only)."""
        check_image(image_bgr, self.name)
        prob = self.net.infer(self.net.preprocess(image_bgr))
        ch, cw = self.net.content_in_mask(prob.shape)
        return ((prob[:ch, :cw] > self.threshold) * 255).astype(np.uint8)

    def mask(self, image_bgr: np.ndarray) -> np.ndarray:
        """uint8 {0, 255} row-area mask at the input image's resolution (H, W)."""
        clock = StageClock()
        low = self.mask_lowres(image_bgr)
        clock.lap("infer")
        h, w = image_bgr.shape[:2]
        full = cv2.resize(low, (w, h), interpolation=cv2.INTER_NEAREST)
        clock.lap("post")
        self.last_timings_ms = clock.done()
        return full

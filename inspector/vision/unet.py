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

:class:`PreSegmenter` runs the same kind of network trained on row-area masks (400x225,
no erosion) and returns a binary mask at the image resolution for the edge method.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from inspector.errors import WeightsError
from inspector.types import Detections, ModuleDetection
from inspector.vision.detector import StageClock, check_image
from inspector.vision.postprocess import map_box, mask_to_image_affine, rect_corners, rects_from_mask
from inspector.weights import WeightsEntry, open_model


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
        if input_size is None:
            h, w = shape[2], shape[3]
            if not (isinstance(h, int) and isinstance(w, int)):
                raise WeightsError(f"{self.path}: dynamic input size {shape}: give input_size=(w, h)")
            input_size = (w, h)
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

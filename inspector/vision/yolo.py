"""YOLOv8n-seg module detection on onnxruntime (the paper's second CNN method).

Accepts a model exported by the upstream Ultralytics exporter unchanged
(``yolo export model=best.pt format=onnx``):

- input ``images`` ``(1, 3, S, S)`` float32 RGB in [0, 1], letterboxed (aspect kept, grey 114
  padding split evenly on both sides);
- ``output0`` ``(1, 4 + nc + nm, A)``: per anchor box centre/size ``cx, cy, w, h`` in input
  pixels, ``nc`` class scores (already sigmoid), ``nm`` (32) mask coefficients;
- ``output1`` ``(1, nm, S/4, S/4)``: mask prototypes.

The outputs are found by rank (3-D predictions, 4-D prototypes), not by name.

Pipeline: *pre* letterbox; *infer*; *post*: best class score per anchor >= 0.8, NMS
(``cv2.dnn.NMSBoxes``), per detection mask = sigmoid(coeffs . prototypes) on the box's crop
of the prototype grid, upsampled to input resolution, thresholded at 0.5 and cropped to the
box, largest contour -> convex hull -> minimum-area rectangle (rotating calipers), mapped
back to full-resolution pixels.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from inspector.errors import WeightsError
from inspector.types import Detections
from inspector.vision.detector import StageClock, check_image
from inspector.vision.postprocess import box_from_contour_hull, detection_from_box, OrientedBox
from inspector.weights import open_model


def letterbox_params(image_hw: tuple[int, int], size: int) -> tuple[float, int, int, int, int]:
    """Ultralytics letterbox geometry: (ratio, new_w, new_h, pad_left, pad_top) [px]."""
    h, w = image_hw
    r = min(size / h, size / w)
    nw, nh = int(round(w * r)), int(round(h * r))
    dw, dh = (size - nw) / 2, (size - nh) / 2
    left, top = int(round(dw - 0.1)), int(round(dh - 0.1))
    return r, nw, nh, left, top


class YoloDetector:
    """YOLOv8-seg detector.

    Parameters
    ----------
    weights : ONNX file; None = the manifest's `model` entry (sha256-verified)
    model : manifest entry name (default "yolo")
    manifest : manifest path (default ``weights/manifest.toml``)
    threads : onnxruntime intra-op threads
    score_threshold : minimum class score [-] (paper: 0.8)
    iou_threshold : NMS IoU threshold [-]
    mask_threshold : mask probability threshold [-]
    classes : class indices that are PV modules (None = all)
    input_size : square letterbox size [px] when the model's input is dynamic
    sha256 : expected digest when `weights` is given explicitly
    keep_contours : attach the mask contour (image px) to each detection
    """

    name = "yolo"

    def __init__(self, weights: str | Path | None = None, model: str = "yolo",
                 manifest: str | Path | None = None, threads: int = 2,
                 score_threshold: float | None = None, iou_threshold: float = 0.5,
                 mask_threshold: float = 0.5, classes: tuple[int, ...] | None = None,
                 input_size: int | None = None, sha256: str | None = None,
                 keep_contours: bool = False) -> None:
        pp: dict = {}
        entry, self.path, self.session, inp = open_model(model, weights, sha256, manifest, threads)
        if entry is not None:
            pp = dict(entry.postprocess)
            input_size = input_size or entry.input_width
        self.input_name = inp.name
        shape = inp.shape
        if isinstance(shape[2], int) and isinstance(shape[3], int):
            if shape[2] != shape[3]:
                raise WeightsError(f"{self.path}: input {shape} is not square")
            if input_size is not None and input_size != shape[2]:
                raise WeightsError(f"{self.path}: input_size = {input_size} but the model takes {shape[2]}")
            input_size = shape[2]
        if input_size is None or input_size % 32:
            raise WeightsError(f"{self.path}: input_size = {input_size} must be a multiple of 32")
        self.size = int(input_size)
        outs = self.session.get_outputs()
        ranks = [len(o.shape) for o in outs]
        if sorted(ranks) != [3, 4]:
            raise WeightsError(f"{self.path}: outputs of rank {ranks}, expected YOLOv8-seg (3-D, 4-D)")
        self.out_pred = ranks.index(3)
        self.out_proto = ranks.index(4)
        self.score_threshold = float(score_threshold if score_threshold is not None
                                     else pp.get("score_threshold", 0.8))
        self.iou_threshold = float(iou_threshold)
        self.mask_threshold = float(mask_threshold)
        self.classes = tuple(classes) if classes is not None else None
        self.keep_contours = keep_contours
        self._buf = np.full((1, 3, self.size, self.size), 114 / 255, np.float32)

    def preprocess(self, image_bgr: np.ndarray) -> tuple[np.ndarray, tuple[float, int, int]]:
        r, nw, nh, left, top = letterbox_params(image_bgr.shape[:2], self.size)
        small = cv2.resize(image_bgr, (nw, nh), interpolation=cv2.INTER_LINEAR)
        self._buf[...] = np.float32(114 / 255)
        self._buf[0, :, top:top + nh, left:left + nw] = small.transpose(2, 0, 1)[::-1] * np.float32(1 / 255)
        return self._buf, (r, left, top)

    def detect(self, image_bgr: np.ndarray) -> Detections:
        check_image(image_bgr, self.name)
        clock = StageClock()
        x, (r, left, top) = self.preprocess(image_bgr)
        clock.lap("pre")
        outs = self.session.run(None, {self.input_name: x})
        clock.lap("infer")
        mods = self.decode(outs[self.out_pred], outs[self.out_proto], r, left, top, image_bgr.shape[:2])
        clock.lap("post")
        return Detections(tuple(mods), clock.done(), self.name)

    def decode(self, pred: np.ndarray, protos: np.ndarray, r: float, left: int, top: int,
               image_hw: tuple[int, int]) -> list:
        """Raw YOLOv8-seg outputs -> ModuleDetections in image pixels."""
        nm, ph, pw = protos.shape[1:]
        p = pred[0]
        nc = p.shape[0] - 4 - nm
        if nc < 1:
            raise WeightsError(f"{self.path}: output0 has {p.shape[0]} rows, fewer than 4 + 1 + {nm}")
        cls = p[4:4 + nc]
        if self.classes is not None:
            cls = cls[list(self.classes)]
        score = cls.max(axis=0)
        keep = np.flatnonzero(score >= self.score_threshold)
        if keep.size == 0:
            return []
        boxes = p[:4, keep].T  # cx, cy, w, h [input px]
        coeffs = p[4 + nc:, keep].T
        sc = score[keep]
        xywh = np.column_stack([boxes[:, 0] - boxes[:, 2] / 2, boxes[:, 1] - boxes[:, 3] / 2,
                                boxes[:, 2], boxes[:, 3]])
        idx = cv2.dnn.NMSBoxes(xywh.tolist(), sc.tolist(), self.score_threshold, self.iou_threshold)
        idx = np.asarray(idx, int).reshape(-1)
        proto = protos[0]
        down = self.size / pw  # input px per prototype px (4)
        logit_thr = float(np.log(self.mask_threshold / (1 - self.mask_threshold)))
        ih, iw = image_hw
        out = []
        for i in idx:
            x0, y0, bw, bh = xywh[i]
            # prototype crop covering the box (+1 px margin for the bilinear upsampling)
            px0 = max(int(np.floor(x0 / down)) - 1, 0)
            py0 = max(int(np.floor(y0 / down)) - 1, 0)
            px1 = min(int(np.ceil((x0 + bw) / down)) + 1, pw)
            py1 = min(int(np.ceil((y0 + bh) / down)) + 1, ph)
            if px1 - px0 < 2 or py1 - py0 < 2:
                continue
            crop = proto[:, py0:py1, px0:px1]
            logit = np.tensordot(coeffs[i], crop, axes=(0, 0)).astype(np.float32)
            up = int(round(down))
            big = cv2.resize(logit, ((px1 - px0) * up, (py1 - py0) * up), interpolation=cv2.INTER_LINEAR)
            m = (big > logit_thr).astype(np.uint8)
            # crop to the box, in the upsampled crop's coordinates (input px - offset)
            ox, oy = px0 * down, py0 * down
            # (pixels whose centre lies inside the box are kept)
            bx0, by0 = int(max(np.ceil(x0 - ox), 0)), int(max(np.ceil(y0 - oy), 0))
            bx1 = int(min(np.floor(x0 + bw - ox) + 1, m.shape[1]))
            by1 = int(min(np.floor(y0 + bh - oy) + 1, m.shape[0]))
            m[:by0], m[by1:], m[:, :bx0], m[:, bx1:] = 0, 0, 0, 0
            contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            if not contours:
                continue
            cnt = max(contours, key=cv2.contourArea).reshape(-1, 2).astype(np.float32)
            if len(cnt) < 3:
                continue
            # upsampled-crop pixel j has its centre at input px ox + (j + 0.5) * down / up - 0.5
            s = down / up
            cnt_in = cnt * np.float32(s) + np.float32([ox + 0.5 * s - 0.5, oy + 0.5 * s - 0.5])
            box = box_from_contour_hull(cnt_in)
            # input px -> image px: u_img = (u_in - left + 0.5) / r - 0.5; a contour through pixel
            # centres is half a pixel short on every side
            (cx, cy), (w, h) = box.center_px, box.size_px
            img_box = OrientedBox(((cx - left + 0.5) / r - 0.5, (cy - top + 0.5) / r - 0.5),
                                  ((w + 1.0) / r, (h + 1.0) / r), box.angle_rad)
            c_img = None
            if self.keep_contours:
                c_img = (cnt_in - np.float32([left, top]) + 0.5) / np.float32(r) - 0.5
            out.append(detection_from_box(img_box, float(sc[i]), c_img))
        return out

"""The detector protocol shared by every module-detection method, and the registry by name.

Every method maps one BGR uint8 image (any size) to :class:`inspector.types.Detections`:
oriented module boxes as corners TL, TR, BR, BL (see :mod:`inspector.vision.postprocess`
for the conventions), centre, size, angle, score, optional contour, and per-stage timings
``{"pre", "infer", "post", "total"}`` in milliseconds.

Methods are chosen by name (config, CLI): ``"unet"``, ``"yolo"``, ``"edge"``.
"""

from __future__ import annotations

import time
from typing import Any, Protocol, runtime_checkable

import numpy as np

from inspector.errors import ConfigError, DetectorInputError
from inspector.types import Detections

DETECTOR_NAMES = ("unet", "yolo", "edge")


@runtime_checkable
class Detector(Protocol):
    """image BGR uint8 (H, W, 3) -> Detections."""

    name: str

    def detect(self, image_bgr: np.ndarray) -> Detections:
        ...


def check_image(image_bgr: Any, who: str = "detector") -> np.ndarray:
    """Validate a detector input: a uint8 array of shape (H, W, 3) with H, W >= 16.

    Raises
    ------
    DetectorInputError
        naming the offending shape or dtype.
    """
    if not isinstance(image_bgr, np.ndarray):
        raise DetectorInputError(f"{who}: image must be a numpy array, got {type(image_bgr).__name__}")
    if image_bgr.dtype != np.uint8:
        raise DetectorInputError(f"{who}: image dtype must be uint8 (BGR 8-bit), got {image_bgr.dtype}")
    if image_bgr.ndim != 3 or image_bgr.shape[2] != 3:
        raise DetectorInputError(f"{who}: image shape must be (H, W, 3) BGR, got {image_bgr.shape}")
    if image_bgr.shape[0] < 16 or image_bgr.shape[1] < 16:
        raise DetectorInputError(f"{who}: image too small, got {image_bgr.shape[1]}x{image_bgr.shape[0]} px")
    return image_bgr


class StageClock:
    """Accumulates wall-clock stage times [ms] for one detect() call."""

    __slots__ = ("_t0", "_last", "timings_ms")

    def __init__(self) -> None:
        self._t0 = self._last = time.perf_counter()
        self.timings_ms: dict[str, float] = {}

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.timings_ms[stage] = self.timings_ms.get(stage, 0.0) + (now - self._last) * 1e3
        self._last = now

    def done(self) -> dict[str, float]:
        self.timings_ms["total"] = (time.perf_counter() - self._t0) * 1e3
        return dict(self.timings_ms)


def make_detector(name: str, **params: Any) -> Detector:
    """Build a detector by name.

    Parameters
    ----------
    name : "unet", "yolo" or "edge"
    **params : keyword arguments of the method's class (e.g. ``weights_path``, ``threads``
        for the CNNs; whatever :class:`inspector.vision.edge.EdgeDetector` accepts)

    Raises
    ------
    ConfigError
        for an unknown name.
    """
    key = str(name).lower()
    if key == "unet":
        from inspector.vision.unet import UNetDetector

        return UNetDetector(**params)
    if key == "yolo":
        from inspector.vision.yolo import YoloDetector

        return YoloDetector(**params)
    if key == "edge":
        from inspector.vision.edge import EdgeDetector  # written by the edge-method engineer

        return EdgeDetector(**params)
    raise ConfigError(f"detector = {name!r} is not one of {', '.join(DETECTOR_NAMES)}")

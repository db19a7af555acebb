"""The `truth` pseudo-detector: the simulator's true module quads as detections.

It reads `truth/visible.csv` of a flight folder (every module fully inside the image and not
occluded, every row, DESIGN.md) and hands those quads to the rest of the pipeline as if a
detector had found them. It is the upper bound of the detection stage and the way to test
structure -> anchors -> tracking -> association -> PnP -> filter end to end without weights.
Optional degradations make it a harder test: Gaussian corner noise, random drops and false
positives (boxes of module size placed where no module is).

The module centre is the intersection of the quad's diagonals: the image of the rectangle's
centre under the pinhole projection (lens distortion over one module is neglected, < 0.1 px
for the H20T lens at the replicas' distances), so centre-based PnP is not biased by the
perspective shift of the corner mean.

The detector never reveals module ids: what it returns is only geometry (corners, centre,
size, angle, score), exactly what a CNN returns; association still has to identify the
modules from anchors and tracks.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from inspector.errors import ConfigError, FlightFolderError
from inspector.types import Detections, ModuleDetection


@dataclass(frozen=True, slots=True)
class TruthDetectorParams:
    """Degradations of the truth quads.

    noise_px : standard deviation of independent Gaussian noise on every corner [px]
    drop_rate : probability that a true module is not reported [-]
    false_positives_per_frame : mean number (Poisson) of false boxes per frame [-]
    seed : seed of the noise, drop and false-positive draws (per frame: [seed, frame])
    score : score written on every detection [-]
    """

    noise_px: float = 0.0
    drop_rate: float = 0.0
    false_positives_per_frame: float = 0.0
    seed: int = 0
    score: float = 1.0

    def __post_init__(self) -> None:
        if not (self.noise_px >= 0.0):
            raise ConfigError(f"truth detector: noise_px = {self.noise_px!r} must be >= 0")
        if not (0.0 <= self.drop_rate < 1.0):
            raise ConfigError(f"truth detector: drop_rate = {self.drop_rate!r} must be in [0, 1)")
        if not (self.false_positives_per_frame >= 0.0):
            raise ConfigError(f"truth detector: false_positives_per_frame = {self.false_positives_per_frame!r} "
                              "must be >= 0")


def diagonal_center(quad_px: np.ndarray) -> tuple[float, float]:
    """Intersection of the diagonals TL-BR and TR-BL of a quad (4, 2) [px].

    Falls back to the corner mean for a degenerate quad (parallel diagonals).
    """
    q = np.asarray(quad_px, float).reshape(4, 2)
    p, r = q[0], q[2] - q[0]
    s0, s = q[1], q[3] - q[1]
    den = r[0] * s[1] - r[1] * s[0]
    if abs(den) < 1e-9:
        c = q.mean(axis=0)
        return float(c[0]), float(c[1])
    t = ((s0[0] - p[0]) * s[1] - (s0[1] - p[1]) * s[0]) / den
    c = p + t * r
    return float(c[0]), float(c[1])


def detection_from_quad(quad_px: np.ndarray, score: float = 1.0) -> ModuleDetection:
    """A ModuleDetection whose corners are the quad (TL, TR, BR, BL) itself.

    size_px / angle_rad are those of the quad's minimum-area rectangle (as the CNN methods
    report them); centre_px is the diagonal intersection.
    """
    import cv2

    q = np.asarray(quad_px, float).reshape(4, 2)
    (_, _), (w, h), ang = cv2.minAreaRect(q.astype(np.float32))
    top = q[1] - q[0]
    along = float(np.hypot(*top))
    side = float(np.hypot(*(q[3] - q[0])))
    # width is along the top edge (module's own width), height along its side, as in DESIGN.md
    w_px, h_px = (max(w, h), min(w, h)) if along >= side else (min(w, h), max(w, h))
    return ModuleDetection(corners_px=q.copy(), center_px=diagonal_center(q), size_px=(float(w_px), float(h_px)),
                           angle_rad=float(np.arctan2(top[1], top[0])), score=float(score))


def read_visible_quads(path: str | Path) -> dict[int, np.ndarray]:
    """truth/visible.csv -> {frame: (K, 4, 2) quads} (module ids are deliberately dropped)."""
    import csv

    p = Path(path)
    if not p.is_file():
        raise FlightFolderError(f"{p}: file not found (the truth detector needs a simulated flight with truth/)")
    out: dict[int, list] = {}
    with open(p, newline="") as fh:
        for k, row in enumerate(csv.DictReader(fh)):
            try:
                f = int(row["frame"])
                q = [[float(row[f"u{i}"]), float(row[f"v{i}"])] for i in range(4)]
            except (KeyError, TypeError, ValueError) as e:
                raise FlightFolderError(f"{p}: line {k + 2}: {e!r}") from None
            out.setdefault(f, []).append(q)
    return {f: np.asarray(v, float).reshape(-1, 4, 2) for f, v in out.items()}


class TruthDetector:
    """Pseudo-detector reporting the true quads of a frame (optionally degraded).

    Parameters
    ----------
    quads_by_frame : {frame: (K, 4, 2)} true quads in full-image distorted pixels
    params : TruthDetectorParams
    roi_px : optional (x0, y0, x1, y1) region, x1/y1 exclusive: only quads fully inside it
        (x0 <= u <= x1 - 1, y0 <= v <= y1 - 1) are reported, in the
        region's own pixel coordinates (origin at (x0, y0)) -- what a detector that is given
        the cropped image would see

    Use `detect_frame(frame, image)`; `detect(image)` alone cannot know which frame it is.
    """

    name = "truth"

    def __init__(self, quads_by_frame: Mapping[int, np.ndarray], params: TruthDetectorParams = TruthDetectorParams(),
                 roi_px: tuple[float, float, float, float] | None = None) -> None:
        self.quads = {int(f): np.asarray(q, float).reshape(-1, 4, 2) for f, q in quads_by_frame.items()}
        self.params = params
        self.roi_px = None if roi_px is None else tuple(float(v) for v in roi_px)

    @staticmethod
    def from_flight(flight_dir: str | Path, params: TruthDetectorParams = TruthDetectorParams(),
                    roi_px: tuple[float, float, float, float] | None = None) -> "TruthDetector":
        """From a flight folder's truth/visible.csv."""
        return TruthDetector(read_visible_quads(Path(flight_dir) / "truth" / "visible.csv"), params, roi_px)

    def detect(self, image_bgr: np.ndarray) -> Detections:
        raise ConfigError("truth detector: call detect_frame(frame, image); it needs the frame number")

    def detect_frame(self, frame: int, image_bgr: np.ndarray | None = None) -> Detections:
        """Detections of frame `frame` (the image is only used for its size when given)."""
        t0 = time.perf_counter()
        p = self.params
        q = self.quads.get(int(frame), np.zeros((0, 4, 2))).copy()
        if self.roi_px is not None and len(q):
            x0, y0, x1, y1 = self.roi_px
            inside = ((q[..., 0] >= x0) & (q[..., 0] <= x1 - 1) & (q[..., 1] >= y0)
                      & (q[..., 1] <= y1 - 1)).all(axis=1)
            q = q[inside] - np.array([x0, y0])
        rng = np.random.default_rng([int(p.seed), int(frame) & 0x7FFFFFFF])
        if p.drop_rate > 0 and len(q):
            q = q[rng.random(len(q)) >= p.drop_rate]
        if p.noise_px > 0 and len(q):
            q = q + rng.normal(0.0, p.noise_px, q.shape)
        mods = [detection_from_quad(x, p.score) for x in q]
        if p.false_positives_per_frame > 0:
            mods += self._false_positives(rng, q, image_bgr)
        dt = (time.perf_counter() - t0) * 1e3
        return Detections(tuple(mods), {"total": dt}, "truth")

    def _false_positives(self, rng: np.random.Generator, q: np.ndarray, image_bgr: np.ndarray | None) -> list:
        """Module-sized boxes at random places not overlapping a true quad's centre."""
        if image_bgr is not None:
            h, w = image_bgr.shape[:2]
        elif self.roi_px is not None:
            w, h = self.roi_px[2] - self.roi_px[0], self.roi_px[3] - self.roi_px[1]
        else:
            return []
        n = int(rng.poisson(self.params.false_positives_per_frame))
        size = np.median(np.ptp(q, axis=1), axis=0) if len(q) else np.array([40.0, 60.0])
        out = []
        for _ in range(n):
            c = rng.uniform([size[0], size[1]], [w - size[0], h - size[1]])
            if len(q) and (np.linalg.norm(q.mean(axis=1) - c, axis=1) < size.max()).any():
                continue
            hw, hh = size / 2
            box = np.array([[c[0] - hw, c[1] - hh], [c[0] + hw, c[1] - hh], [c[0] + hw, c[1] + hh],
                            [c[0] - hw, c[1] + hh]])
            out.append(detection_from_quad(box, self.params.score * 0.9))
        return out


__all__ = ["TruthDetector", "TruthDetectorParams", "detection_from_quad", "diagonal_center", "read_visible_quads"]

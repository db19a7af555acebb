"""Per-module image patches for defectoscopy: rectification, quality, best-N store.

A patch is the module's image quad warped by a homography to a fronto-parallel rectangle of
fixed pixels per metre, so every patch of a module is comparable across frames and runs.
The quad comes from the model corners projected with the estimated pose, refined by the
detection (the detection's centre is what the localizer trusts most; the projection gives the
shape and corner order). The store keeps the best N patches per module and writes them as they
come, so a crash loses nothing.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from inspector.camera import CameraModel, inside_image, project_points
from inspector.types import Pose


@dataclass(frozen=True, slots=True)
class PatchParams:
    """What makes a patch valid for defectoscopy.

    px_per_m : resolution of the rectified patch [px/m]
    max_view_angle_deg : angle between the module normal and the line of sight [deg]
    max_gsd_mm_px : worst (oblique) ground sample distance accepted [mm/px]
    max_glare_fraction : fraction of saturated pixels accepted [-]
    min_focus : minimum variance of the Laplacian of the grey patch [-]
    margin_px : corners must be this far inside the image [px]
    keep_best : patches kept per module [-]
    """

    px_per_m: float = 120.0
    max_view_angle_deg: float = 35.0
    max_gsd_mm_px: float = 25.0
    max_glare_fraction: float = 0.05
    min_focus: float = 5.0
    margin_px: float = 2.0
    keep_best: int = 3


@dataclass(frozen=True, slots=True)
class PatchQuality:
    """Quality of one patch (all computed from the image and the estimated geometry)."""

    distance_m: float
    view_angle_deg: float
    gsd_mm_px: float  # oblique (worst-direction) GSD
    focus: float  # variance of the Laplacian
    glare_fraction: float  # saturated pixels
    in_image: float  # fraction of the quad's corners inside the image (1.0 = complete)
    valid: bool
    reason: str  # "" when valid, else the first failed criterion

    @property
    def score(self) -> float:
        """Higher is better: sharp, fine GSD, frontal, no glare; invalid patches score below valid ones."""
        s = -self.gsd_mm_px - 0.2 * self.view_angle_deg + 2.0 * math.log1p(self.focus) - 50.0 * self.glare_fraction
        return s if self.valid else s - 1000.0


def rectify_patch(image: np.ndarray, quad_px: np.ndarray, size_px: tuple[int, int]) -> np.ndarray:
    """Warp the image quad (TL, TR, BR, BL) to a (w, h) fronto-parallel patch."""
    w, h = size_px
    dst = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float32)
    hmat = cv2.getPerspectiveTransform(np.asarray(quad_px, np.float32), dst)
    return cv2.warpPerspective(image, hmat, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def focus_measure(patch: np.ndarray) -> float:
    """Variance of the Laplacian of the grey patch (a standard sharpness measure)."""
    grey = cv2.cvtColor(patch, cv2.COLOR_BGR2GRAY) if patch.ndim == 3 else patch
    return float(cv2.Laplacian(grey, cv2.CV_32F).var())


def glare_fraction(patch: np.ndarray, level: int = 250) -> float:
    """Fraction of pixels saturated in every channel (sun glint burns the cells out)."""
    p = patch if patch.ndim == 2 else patch.min(axis=2)
    return float((p >= level).mean())


def view_geometry(pose: Pose, corners_m: np.ndarray, fx_px: float) -> tuple[float, float, float]:
    """(distance_m, view_angle_deg, oblique gsd_mm_px) of a module quad seen from a pose."""
    c = np.asarray(corners_m, float)
    centre = c.mean(axis=0)
    n = np.cross(c[3] - c[0], c[1] - c[0])
    n /= np.linalg.norm(n)
    ray = pose.position_m - centre
    dist = float(np.linalg.norm(ray))
    cos_v = float(np.clip(ray @ n / max(dist, 1e-9), -1.0, 1.0))
    view = math.degrees(math.acos(cos_v))
    gsd = 1000.0 * dist / fx_px / max(cos_v, 1e-3)
    return dist, view, gsd


def refine_quad(projected_px: np.ndarray, detected_center_px: tuple[float, float] | None) -> np.ndarray:
    """Shift the projected model quad so its centre coincides with the detection centre."""
    q = np.asarray(projected_px, float)
    if detected_center_px is None:
        return q
    return q + (np.asarray(detected_center_px, float) - q.mean(axis=0))


def module_patch(image: np.ndarray, cam: CameraModel, pose: Pose, corners_m: np.ndarray,
                 width_m: float, height_m: float, params: PatchParams,
                 detected_center_px: tuple[float, float] | None = None,
                 detected_corners_px: np.ndarray | None = None) -> tuple[np.ndarray | None, PatchQuality, np.ndarray]:
    """Rectified patch of one module and its quality.

    Returns (patch or None if the quad is not in the image, quality, quad_px used).
    Corners from a corner-producing detector (edge method) are used as they are; otherwise the
    model corners are projected with the pose and shifted onto the detection centre.
    """
    if detected_corners_px is not None:
        quad = np.asarray(detected_corners_px, float)
    else:
        proj, depth = project_points(cam, pose, corners_m)
        if (depth <= 0).any():
            q = PatchQuality(float("nan"), float("nan"), float("nan"), 0.0, 0.0, 0.0, False, "behind camera")
            return None, q, proj
        quad = refine_quad(proj, detected_center_px)
    inside = inside_image(cam, quad, params.margin_px)
    dist, view, gsd = view_geometry(pose, corners_m, cam.fx)
    in_img = float(inside.mean())
    if in_img < 1.0:
        return None, PatchQuality(dist, view, gsd, 0.0, 0.0, in_img, False, "not fully in image"), quad
    size = (max(8, int(round(width_m * params.px_per_m))), max(8, int(round(height_m * params.px_per_m))))
    patch = rectify_patch(image, quad, size)
    foc, glare = focus_measure(patch), glare_fraction(patch)
    reason = ""
    if view > params.max_view_angle_deg:
        reason = f"view angle {view:.1f} > {params.max_view_angle_deg} deg"
    elif gsd > params.max_gsd_mm_px:
        reason = f"GSD {gsd:.1f} > {params.max_gsd_mm_px} mm/px"
    elif glare > params.max_glare_fraction:
        reason = f"glare {glare:.1%}"
    elif foc < params.min_focus:
        reason = f"blurred (focus {foc:.1f})"
    return patch, PatchQuality(dist, view, gsd, foc, glare, in_img, reason == "", reason), quad


PATCH_CSV_FIELDS = ["module_id", "frame", "t_s", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz", "distance_m",
                    "view_angle_deg", "gsd_mm_px", "focus", "glare_fraction", "in_image", "valid", "reason",
                    "score", "file"]


@dataclass(slots=True)
class _Kept:
    score: float
    frame: int
    file: Path
    quality: PatchQuality


class PatchStore:
    """Keeps the best N patches per module, written to `patches/<module_id>/<frame>.png` as they come.

    Every accepted patch is appended to `patches.csv` immediately (flushed); patches pushed out of
    the best N are deleted from disk so the folder holds exactly what `coverage.geojson` lists.
    """

    def __init__(self, run_dir: Path, params: PatchParams) -> None:
        self.run_dir = Path(run_dir)
        self.params = params
        self.patch_dir = self.run_dir / "patches"
        self.patch_dir.mkdir(parents=True, exist_ok=True)
        self._csv_file = open(self.run_dir / "patches.csv", "w", newline="")
        self._csv = csv.DictWriter(self._csv_file, fieldnames=PATCH_CSV_FIELDS)
        self._csv.writeheader()
        self._csv_file.flush()
        self.kept: dict[str, list[_Kept]] = {}
        self.best_invalid: dict[str, PatchQuality] = {}

    def offer(self, module_id: str, frame: int, t_s: float, pose: Pose, patch: np.ndarray | None,
              quality: PatchQuality) -> bool:
        """Consider one patch; returns True when it was written (it is among the best N valid)."""
        if patch is None or not quality.valid:
            prev = self.best_invalid.get(module_id)
            if prev is None or quality.score > prev.score:
                self.best_invalid[module_id] = quality
            return False
        kept = self.kept.setdefault(module_id, [])
        if len(kept) >= self.params.keep_best and quality.score <= min(k.score for k in kept):
            return False
        folder = self.patch_dir / module_id
        folder.mkdir(exist_ok=True)
        path = folder / f"{frame:06d}.png"
        cv2.imwrite(str(path), patch)
        kept.append(_Kept(quality.score, frame, path, quality))
        kept.sort(key=lambda k: -k.score)
        while len(kept) > self.params.keep_best:
            dropped = kept.pop()
            dropped.file.unlink(missing_ok=True)
        q = pose.q_wxyz
        self._csv.writerow({
            "module_id": module_id, "frame": frame, "t_s": f"{t_s:.3f}",
            "x_m": f"{pose.position_m[0]:.3f}", "y_m": f"{pose.position_m[1]:.3f}", "z_m": f"{pose.position_m[2]:.3f}",
            "qw": f"{q[0]:.6f}", "qx": f"{q[1]:.6f}", "qy": f"{q[2]:.6f}", "qz": f"{q[3]:.6f}",
            "distance_m": f"{quality.distance_m:.2f}", "view_angle_deg": f"{quality.view_angle_deg:.2f}",
            "gsd_mm_px": f"{quality.gsd_mm_px:.2f}", "focus": f"{quality.focus:.1f}",
            "glare_fraction": f"{quality.glare_fraction:.4f}", "in_image": f"{quality.in_image:.2f}",
            "valid": int(quality.valid), "reason": quality.reason, "score": f"{quality.score:.3f}",
            "file": str(path.relative_to(self.run_dir)),
        })
        self._csv_file.flush()
        return True

    @property
    def modules_with_valid_patch(self) -> set[str]:
        return {m for m, k in self.kept.items() if k}

    def write_coverage(self, plant, module_ids: list[str], path: Path | None = None) -> dict:
        """coverage.geojson: per module its best patch and quality, or why it is missing."""
        lon, lat, h = plant.frame.to_geodetic(plant.corners_m)
        feats = []
        for mid in module_ids:
            i = plant.index(mid)
            ring = [[float(lon[i, k]), float(lat[i, k]), float(h[i, k])] for k in range(4)]
            ring.append(ring[0])
            kept = self.kept.get(mid, [])
            if kept:
                best = kept[0]
                props = {"id": mid, "status": "ok", "best_patch": str(best.file.relative_to(self.run_dir)),
                         "frame": best.frame, "n_patches": len(kept), "gsd_mm_px": round(best.quality.gsd_mm_px, 2),
                         "view_angle_deg": round(best.quality.view_angle_deg, 2),
                         "distance_m": round(best.quality.distance_m, 2), "focus": round(best.quality.focus, 1),
                         "glare_fraction": round(best.quality.glare_fraction, 4), "quality": round(best.score, 3)}
            else:
                why = self.best_invalid.get(mid)
                props = {"id": mid, "status": "missing",
                         "reason": why.reason if why is not None else "never associated in any frame"}
            feats.append({"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [ring]}, "properties": props})
        doc = {"type": "FeatureCollection", "features": feats}
        (path or self.run_dir / "coverage.geojson").write_text(json.dumps(doc))
        return doc

    def close(self) -> None:
        if not self._csv_file.closed:
            self._csv_file.close()

"""Radiometric per-module patches and statistics for thermal defectoscopy.

A thermal patch is the module's quad in a radiometric frame (uint16 centi-kelvin,
`inspector.thermal`) warped to a fronto-parallel rectangle (as `inspector.vision.patches`) and
kept as uint16 so it still holds temperatures: ``T_C = DN * 0.01 - 273.15``. Patches are written
as 16-bit TIFF (``cv2.imwrite``), one best patch per module (smallest GSD and view angle).

Statistics per module (`patch_statistics`), over the patch inset by ``inset_frac`` on every
side (drops the frame and the edge pixels mixed with the background):

- ``max_c``: maximum after a 3x3 median filter (a single noisy or mixed pixel is not a hot spot),
- ``mean_c``: mean, ``p95_c``: 95th percentile,
- ``delta_max_k`` / ``delta_mean_k``: minus the median of the same statistic over the module's
  row (healthy modules of one row share irradiance, tilt and view, so the row median is the
  reference temperature, as in IEC TS 62446-3 "delta T to the reference"),
- ``rank``: 1 = largest ``delta_max_k`` over all exported modules.

The store writes ``thermal_patches/<module_id>/<frame>.tiff`` as patches come and
``thermal_patches.csv`` (or the name given) with the statistics when closed.

`ThermalPatcher` is what the mission pipeline calls with ``mission.camera = "both"``: for a module
it cut an RGB patch of, the model corners go through the localized RGB pose and the rig into the
thermal frame (`inspector.thermal.map_module_to_thermal`), the quad is shifted onto the RGB
detection centre mapped into the thermal frame (as the RGB patches are shifted onto the
detection), and the radiometric patch is offered to the store.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from inspector.camera import CameraModel, inside_image
from inspector.errors import InspectorError
from inspector.thermal import ThermalRig, celsius_from_dn, map_module_to_thermal, map_quad_rgb_to_thermal
from inspector.types import Pose
from inspector.vision.patches import view_geometry


@dataclass(frozen=True, slots=True)
class ThermalPatchParams:
    """What a radiometric patch is.

    px_per_m : resolution of the rectified patch [px/m] (60 px/m ~ the camera's 17 mm/px at 18 m)
    inset_frac : fraction of the patch width/height ignored on every side for the statistics [-]
    max_view_angle_deg : patches seen more obliquely are not kept [deg] (emissivity falls off > 60)
    max_gsd_mm_px : patches coarser than this are not kept [mm/px] (thermography: ~30)
    """

    px_per_m: float = 60.0
    inset_frac: float = 0.06
    max_view_angle_deg: float = 40.0
    max_gsd_mm_px: float = 30.0

    def __post_init__(self) -> None:
        if not (self.px_per_m > 0 and 0 <= self.inset_frac < 0.5 and 0 < self.max_view_angle_deg < 90
                and self.max_gsd_mm_px > 0):
            raise InspectorError(f"thermal patch params out of range: {self}")


@dataclass(frozen=True, slots=True)
class ThermalStats:
    """Temperature statistics of one module patch [degC]."""

    max_c: float
    mean_c: float
    p95_c: float


def radiometric_patch(frame_dn: np.ndarray, quad_px: np.ndarray, width_m: float, height_m: float,
                      params: ThermalPatchParams) -> np.ndarray:
    """Rectified uint16 patch of a module quad (TL, TR, BR, BL, distorted pixels) of a radiometric frame."""
    if frame_dn.dtype != np.uint16 or frame_dn.ndim != 2:
        raise InspectorError(f"radiometric frame must be (H, W) uint16, got {frame_dn.dtype} {frame_dn.shape}")
    w = max(8, int(round(width_m * params.px_per_m)))
    h = max(8, int(round(height_m * params.px_per_m)))
    dst = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float32)
    hm = cv2.getPerspectiveTransform(np.asarray(quad_px, np.float32).reshape(4, 2), dst)
    return cv2.warpPerspective(frame_dn, hm, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def patch_statistics(patch_dn: np.ndarray, inset_frac: float = 0.06) -> ThermalStats:
    """max (3x3 median filtered), mean and 95th percentile of the inset patch [degC]."""
    h, w = patch_dn.shape
    dy, dx = int(round(h * inset_frac)), int(round(w * inset_frac))
    core = patch_dn[dy:h - dy, dx:w - dx]
    if core.size < 9:
        raise InspectorError(f"patch {w}x{h} too small for statistics with inset {inset_frac}")
    t = celsius_from_dn(cv2.medianBlur(np.ascontiguousarray(core), 3))
    raw = celsius_from_dn(core)
    return ThermalStats(float(t.max()), float(raw.mean()), float(np.percentile(raw, 95)))


def write_tiff16(path: Path, patch_dn: np.ndarray) -> None:
    """Write a uint16 radiometric patch as a 16-bit TIFF."""
    if patch_dn.dtype != np.uint16:
        raise InspectorError(f"{path}: radiometric patch must be uint16, got {patch_dn.dtype}")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), patch_dn):
        raise InspectorError(f"{path}: could not write TIFF")


THERMAL_CSV_FIELDS = ["module_id", "row", "frame", "t_s", "distance_m", "view_angle_deg", "gsd_mm_px", "max_c",
                      "mean_c", "p95_c", "delta_max_k", "delta_mean_k", "rank", "file"]


@dataclass(slots=True)
class _Best:
    score: float
    frame: int
    t_s: float
    distance_m: float
    view_angle_deg: float
    gsd_mm_px: float
    stats: ThermalStats
    file: Path


def row_deltas(rows: dict[str, int], values: dict[str, float]) -> dict[str, float]:
    """Each module's value minus the median of its row's values."""
    by_row: dict[int, list[float]] = {}
    for mid, v in values.items():
        by_row.setdefault(rows[mid], []).append(v)
    med = {r: float(np.median(v)) for r, v in by_row.items()}
    return {mid: v - med[rows[mid]] for mid, v in values.items()}


class ThermalPatchStore:
    """Best radiometric patch per module, 16-bit TIFFs as they come, statistics CSV on close.

    Parameters
    ----------
    run_dir : run (or export) folder
    params : patch parameters
    csv_name : statistics file name in run_dir (a thermal-only mission may use "patches.csv")
    """

    def __init__(self, run_dir: Path, params: ThermalPatchParams | None = None,
                 csv_name: str = "thermal_patches.csv") -> None:
        self.run_dir = Path(run_dir)
        self.params = params or ThermalPatchParams()
        self.patch_dir = self.run_dir / "thermal_patches"
        self.patch_dir.mkdir(parents=True, exist_ok=True)
        self.csv_path = self.run_dir / csv_name
        self.best: dict[str, _Best] = {}
        self.rows: dict[str, int] = {}

    def offer(self, module_id: str, row: int, frame: int, t_s: float, patch_dn: np.ndarray, distance_m: float,
              view_angle_deg: float, gsd_mm_px: float) -> bool:
        """Keep the patch if it is valid and better (finer GSD, more frontal) than the module's best so far."""
        p = self.params
        if not (view_angle_deg <= p.max_view_angle_deg and gsd_mm_px <= p.max_gsd_mm_px):
            return False
        score = -gsd_mm_px - 0.2 * view_angle_deg
        prev = self.best.get(module_id)
        if prev is not None and score <= prev.score:
            return False
        path = self.patch_dir / module_id / f"{frame:06d}.tiff"
        write_tiff16(path, patch_dn)
        if prev is not None and prev.file != path:
            prev.file.unlink(missing_ok=True)
        self.best[module_id] = _Best(score, frame, t_s, distance_m, view_angle_deg, gsd_mm_px,
                                     patch_statistics(patch_dn, p.inset_frac), path)
        self.rows[module_id] = int(row)
        return True

    def table(self) -> list[dict]:
        """Per-module statistics rows (THERMAL_CSV_FIELDS), ranked by delta_max_k (1 = hottest)."""
        if not self.best:
            return []
        d_max = row_deltas(self.rows, {m: b.stats.max_c for m, b in self.best.items()})
        d_mean = row_deltas(self.rows, {m: b.stats.mean_c for m, b in self.best.items()})
        order = sorted(self.best, key=lambda m: -d_max[m])
        out = []
        for rank, mid in enumerate(order, start=1):
            b = self.best[mid]
            out.append({"module_id": mid, "row": self.rows[mid], "frame": b.frame, "t_s": round(b.t_s, 3),
                        "distance_m": round(b.distance_m, 2), "view_angle_deg": round(b.view_angle_deg, 2),
                        "gsd_mm_px": round(b.gsd_mm_px, 2), "max_c": round(b.stats.max_c, 2),
                        "mean_c": round(b.stats.mean_c, 2), "p95_c": round(b.stats.p95_c, 2),
                        "delta_max_k": round(d_max[mid], 2), "delta_mean_k": round(d_mean[mid], 2), "rank": rank,
                        "file": str(b.file.relative_to(self.run_dir))})
        return out

    def close(self) -> list[dict]:
        """Write the statistics CSV; returns its rows."""
        rows = self.table()
        with open(self.csv_path, "w", newline="") as f:
            wr = csv.DictWriter(f, fieldnames=THERMAL_CSV_FIELDS)
            wr.writeheader()
            wr.writerows(rows)
        return rows


def top_fraction(rows: list[dict], fraction: float = 0.01) -> list[str]:
    """Module ids ranked in the top `fraction` by delta_max_k (at least one)."""
    k = max(1, math.ceil(fraction * len(rows)))
    return [r["module_id"] for r in sorted(rows, key=lambda r: r["rank"])[:k]]


class ThermalPatcher:
    """RGB-localized module -> radiometric patch of the thermal frame of the same trigger.

    Parameters
    ----------
    store : where the patches go (best per module)
    rig : thermal camera mounting relative to the RGB camera
    thermal_cam : thermal intrinsics (640x512 H20T: `inspector.thermal.h20t_thermal_640`)
    rgb_cam : RGB intrinsics (to map the RGB detection centre into the thermal frame)
    margin_px : the thermal quad must be this far inside the thermal image [px]
    max_shift_frac : a detection-centre correction larger than this fraction of the quad's smaller
        side is not trusted: the pose and the detection disagree by more than half a module, and
        the frame gives no patch of that module (`n_refused`) [-]. The quad as projected would be
        the wrong place: on PX4 SITL a thermal-only flight's patch of a healthy module, cut 0.6
        module off at one frame, held 60 % of its hot neighbour and tied it in the ranking
    """

    def __init__(self, store: ThermalPatchStore, rig: ThermalRig, thermal_cam: CameraModel, rgb_cam: CameraModel,
                 margin_px: float = 2.0, max_shift_frac: float = 0.5) -> None:
        self.store, self.rig, self.thermal_cam, self.rgb_cam = store, rig, thermal_cam, rgb_cam
        self.margin_px, self.max_shift_frac = float(margin_px), float(max_shift_frac)
        self.n_offered = 0
        self.n_outside = 0
        self.n_refused = 0
        self.n_kept = 0

    def thermal_quad(self, pose_rgb: Pose, corners_m: np.ndarray,
                     detected_center_rgb_px: tuple[float, float] | None = None) -> np.ndarray | None:
        """(4, 2) distorted thermal pixels of a module (None: behind the thermal camera, or the
        detection centre more than `max_shift_frac` of the quad's smaller side from it)."""
        return self._quad(pose_rgb, corners_m, detected_center_rgb_px)[0]

    def _quad(self, pose_rgb: Pose, corners_m: np.ndarray,
              detected_center_rgb_px: tuple[float, float] | None) -> tuple[np.ndarray | None, str]:
        """`thermal_quad` and why it is None: "" (a quad), "behind" or "refused"."""
        c = np.asarray(corners_m, float).reshape(4, 3)
        quad, depth = map_module_to_thermal(c, pose_rgb, self.rig, self.thermal_cam)
        if (depth <= 0).any():
            return None, "behind"
        if detected_center_rgb_px is not None:
            n = np.cross(c[3] - c[0], c[1] - c[0])
            ctr = map_quad_rgb_to_thermal(np.asarray(detected_center_rgb_px, float).reshape(1, 2), self.rgb_cam,
                                          pose_rgb, c.mean(axis=0), n, self.rig, self.thermal_cam)[0]
            shift = ctr - quad.mean(axis=0)
            side = min(np.linalg.norm(quad[1] - quad[0]), np.linalg.norm(quad[3] - quad[0]))
            if not (np.isfinite(shift).all() and np.linalg.norm(shift) <= self.max_shift_frac * side):
                return None, "refused"
            quad = quad + shift
        return quad, ""

    def offer(self, frame_dn: np.ndarray, frame: int, t_s: float, pose_rgb: Pose, module_id: str, row: int,
              corners_m: np.ndarray, width_m: float, height_m: float,
              detected_center_rgb_px: tuple[float, float] | None = None) -> bool:
        """Cut the module's radiometric patch from `frame_dn` and offer it to the store.

        Parameters
        ----------
        frame_dn : (H, W) uint16 radiometric thermal frame
        frame, t_s : frame number and thermal capture time [s]
        pose_rgb : T_world_from_rgb at the thermal frame's trigger, in the frame of `corners_m`
        module_id, row : the module and its row (the statistics' reference group)
        corners_m : (4, 3) model corners TL, TR, BR, BL [m]
        width_m, height_m : module size [m]
        detected_center_rgb_px : the RGB detection's centre (distorted RGB pixels), or None

        Returns
        -------
        True when the patch became the module's best
        """
        self.n_offered += 1
        quad, why = self._quad(pose_rgb, corners_m, detected_center_rgb_px)
        if why == "refused":  # in front of the camera, but the detection is elsewhere
            self.n_refused += 1
            return False
        if quad is None or not inside_image(self.thermal_cam, quad, self.margin_px).all():
            self.n_outside += 1
            return False
        dist, view, gsd = view_geometry(self.rig.thermal_pose(pose_rgb), corners_m, self.thermal_cam.fx)
        patch = radiometric_patch(frame_dn, quad, width_m, height_m, self.store.params)
        kept = self.store.offer(module_id, row, frame, t_s, patch, dist, view, gsd)
        self.n_kept += kept
        return kept

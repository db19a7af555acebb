"""Thermal camera: model, mounting next to the RGB camera, radiometric scale, RGB -> thermal mapping.

Camera. The DJI Zenmuse H20T thermal camera is an uncooled VOx microbolometer, 640x512 px,
12 um pixel pitch, 13.5 mm lens, DFOV 40.6 deg (DJI specification). The intrinsics are derived
from the diagonal field of view: the half diagonal is sqrt(640² + 512²) / 2 = 409.8 px, so

    fx = fy = 409.8 / tan(40.6 deg / 2) = 1107.8 px,

(cross-check: 13.5 mm / 12 um = 1125 px, i.e. a DFOV of 40.0 deg; the 1.5 % difference is
within the tolerance of the published numbers, and the DFOV is what a user can verify). HFOV
is 32.2 deg, VFOV 26.1 deg, the principal point is the image centre and the lens has a mild
barrel distortion (k1 = -0.03). The ground sample distance is ``distance_m / fx``: 9 mm/px at
10 m, 30 mm/px (the usual upper limit for module-level thermography) at 33 m.

Mounting. The thermal camera sits on the same gimbal as the wide RGB camera with a small
baseline and a small calibrated boresight rotation. ``ThermalRig`` holds
``T_rgb_from_thermal`` (rotation + translation in the RGB camera's OpenCV axes) and the time
offset ``t_thermal - t_rgb`` of frames captured at the same trigger. The thermal camera pose is

    T_world_from_thermal = T_world_from_rgb @ T_rgb_from_thermal.

Radiometric scale. Radiometric frames are uint16 in centi-kelvin: ``T_C = DN * 0.01 - 273.15``
(0.01 K steps, 0-655.35 K; a 25 degC scene is DN 29815). Temperatures are *apparent*
(brightness) temperatures for an emissivity setting of 1: what the camera reports before
any emissivity/reflected-temperature correction. The 8-bit view (`thermal_view`) maps a
temperature span to 0-255 with a fixed span or an automatic one (1st-99th percentile, like
the camera's AGC), grey "white hot" or an "ironbow" palette, 3-channel BGR so every RGB
detector can take it.

Everything here is pure (numpy/cv2), usable by the mission controller with ``camera = "both"``:
localize on RGB, then `map_module_to_thermal` / `map_quad_rgb_to_thermal` give the module's quad
in the thermal frame captured closest in time.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from inspector.camera import CameraModel, project_points, undistort_pixels
from inspector.errors import CameraError
from inspector.types import Pose, matrix_from_quat_wxyz, quat_wxyz_from_matrix

#: Radiometric frames: kelvin per DN.
RADIOMETRIC_K_PER_DN = 0.01
#: 0 degC in kelvin.
KELVIN_OFFSET = 273.15

H20T_THERMAL_DFOV_DEG = 40.6
H20T_THERMAL_SIZE = (640, 512)


def h20t_thermal_640() -> CameraModel:
    """DJI Zenmuse H20T thermal camera, 640x512 (derivation in the module docstring)."""
    w, h = H20T_THERMAL_SIZE
    half_diag_px = 0.5 * math.hypot(w, h)
    f = half_diag_px / math.tan(math.radians(H20T_THERMAL_DFOV_DEG / 2.0))
    return CameraModel(w, h, f, f, (w - 1) / 2.0, (h - 1) / 2.0, (-0.03, 0.0, 0.0, 0.0, 0.0))


# --------------------------------------------------------------------------- radiometry


def celsius_from_dn(dn) -> np.ndarray:
    """Radiometric DN (uint16 centi-kelvin) -> degC (float32 array or scalar)."""
    return np.asarray(dn, np.float32) * np.float32(RADIOMETRIC_K_PER_DN) - np.float32(KELVIN_OFFSET)


def dn_from_celsius(t_c) -> np.ndarray:
    """degC -> radiometric DN (uint16 centi-kelvin, rounded and clipped to 0..65535)."""
    dn = np.round((np.asarray(t_c, np.float64) + KELVIN_OFFSET) / RADIOMETRIC_K_PER_DN)
    return np.clip(dn, 0, 65535).astype(np.uint16)


def _ironbow_lut() -> np.ndarray:
    """(256, 3) BGR uint8 "ironbow"-like palette: black - blue - magenta - orange - yellow - white."""
    stops = np.array([0.0, 0.15, 0.35, 0.6, 0.85, 1.0])
    rgb = np.array([[0, 0, 0], [30, 0, 110], [150, 0, 140], [235, 90, 20], [255, 200, 40], [255, 255, 230]], float)
    x = np.linspace(0, 1, 256)
    lut = np.stack([np.interp(x, stops, rgb[:, c]) for c in range(3)], axis=1)
    return np.round(lut[:, ::-1]).astype(np.uint8)  # BGR


_PALETTES = ("white_hot", "ironbow")


def auto_span_c(t_c: np.ndarray, lo_pct: float = 1.0, hi_pct: float = 99.0, min_span_k: float = 2.0
                ) -> tuple[float, float]:
    """AGC-like display span: percentiles of the frame, widened to at least `min_span_k` [degC]."""
    lo, hi = np.percentile(np.asarray(t_c, np.float32)[::2, ::2], [lo_pct, hi_pct])
    if hi - lo < min_span_k:
        mid = 0.5 * (hi + lo)
        lo, hi = mid - min_span_k / 2, mid + min_span_k / 2
    return float(lo), float(hi)


def thermal_view(t_c: np.ndarray, span_c: tuple[float, float] | None = None, palette: str = "white_hot"
                 ) -> np.ndarray:
    """8-bit BGR view of a temperature image.

    Parameters
    ----------
    t_c : (H, W) temperatures [degC] (use `celsius_from_dn` on radiometric frames)
    span_c : (low, high) temperatures mapped to 0 and 255 [degC]; None = automatic (`auto_span_c`)
    palette : "white_hot" (grey, hotter = brighter) or "ironbow"

    Returns
    -------
    (H, W, 3) BGR uint8
    """
    if palette not in _PALETTES:
        raise CameraError(f"thermal palette = {palette!r} must be one of {_PALETTES}")
    t = np.asarray(t_c, np.float32)
    if t.ndim != 2:
        raise CameraError(f"thermal_view: expected an (H, W) temperature image, got shape {t.shape}")
    lo, hi = auto_span_c(t) if span_c is None else (float(span_c[0]), float(span_c[1]))
    if not hi > lo:
        raise CameraError(f"thermal span = ({lo}, {hi}) must have high > low")
    g = np.clip((t - lo) * (255.0 / (hi - lo)) + 0.5, 0, 255).astype(np.uint8)
    if palette == "white_hot":
        return np.repeat(g[..., None], 3, axis=2)
    return _ironbow_lut()[g]


# --------------------------------------------------------------------------- mounting


def _rot_xyz_deg(rx: float, ry: float, rz: float) -> np.ndarray:
    """Small rotation R = Rz @ Ry @ Rx about the camera axes [deg]."""
    ax, ay, az = np.radians([rx, ry, rz])
    rxm = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
    rym = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
    rzm = np.array([[math.cos(az), -math.sin(az), 0], [math.sin(az), math.cos(az), 0], [0, 0, 1]])
    return rzm @ rym @ rxm


@dataclass(frozen=True, slots=True)
class ThermalRig:
    """Calibrated mounting of the thermal camera relative to the RGB camera.

    r_rgb_from_thermal : (3, 3) rotation, thermal camera axes -> RGB camera axes (OpenCV)
    t_rgb_from_thermal_m : (3,) thermal camera centre in RGB camera axes [m]
    time_offset_s : t_thermal - t_rgb of frames taken at the same trigger [s]
    """

    r_rgb_from_thermal: np.ndarray
    t_rgb_from_thermal_m: np.ndarray
    time_offset_s: float = 0.0

    def __post_init__(self) -> None:
        r = np.asarray(self.r_rgb_from_thermal, float)
        t = np.asarray(self.t_rgb_from_thermal_m, float)
        if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise CameraError(f"thermal rig: r_rgb_from_thermal is not a rotation matrix: {r.tolist()}")
        if t.shape != (3,) or not np.isfinite(t).all():
            raise CameraError(f"thermal rig: t_rgb_from_thermal_m = {t.tolist()} must be 3 finite numbers")
        if not math.isfinite(self.time_offset_s):
            raise CameraError(f"thermal rig: time_offset_s = {self.time_offset_s} must be finite")
        object.__setattr__(self, "r_rgb_from_thermal", r)
        object.__setattr__(self, "t_rgb_from_thermal_m", t)

    @staticmethod
    def from_angles(baseline_m=(0.045, 0.0, 0.0), rot_xyz_deg=(0.0, 0.0, 0.0), time_offset_s: float = 0.0
                    ) -> "ThermalRig":
        """A rig from a baseline (RGB camera axes) [m] and small rotations about x, y, z [deg]."""
        return ThermalRig(_rot_xyz_deg(*rot_xyz_deg), np.asarray(baseline_m, float), float(time_offset_s))

    def thermal_pose(self, pose_rgb: Pose) -> Pose:
        """T_world_from_thermal from T_world_from_rgb."""
        r = pose_rgb.r_world_from_cam @ self.r_rgb_from_thermal
        c = pose_rgb.position_m + pose_rgb.r_world_from_cam @ self.t_rgb_from_thermal_m
        return Pose(r, c)

    def rgb_pose(self, pose_thermal: Pose) -> Pose:
        """T_world_from_rgb from T_world_from_thermal (inverse of `thermal_pose`)."""
        r = pose_thermal.r_world_from_cam @ self.r_rgb_from_thermal.T
        c = pose_thermal.position_m - r @ self.t_rgb_from_thermal_m
        return Pose(r, c)

    def to_json_dict(self) -> dict:
        return {"q_rgb_from_thermal_wxyz": [float(v) for v in quat_wxyz_from_matrix(self.r_rgb_from_thermal)],
                "t_rgb_from_thermal_m": [float(v) for v in self.t_rgb_from_thermal_m],
                "time_offset_s": float(self.time_offset_s),
                "convention": "T_world_from_thermal = T_world_from_rgb @ T_rgb_from_thermal; "
                              "OpenCV camera axes; time_offset_s = t_thermal - t_rgb"}

    @staticmethod
    def from_json_dict(d: dict, source: str = "thermal_rig.json") -> "ThermalRig":
        try:
            return ThermalRig(matrix_from_quat_wxyz(np.asarray(d["q_rgb_from_thermal_wxyz"], float)),
                              np.asarray(d["t_rgb_from_thermal_m"], float), float(d.get("time_offset_s", 0.0)))
        except KeyError as e:
            raise CameraError(f"{source}: missing field {e.args[0]!r}") from None
        except (TypeError, ValueError) as e:
            raise CameraError(f"{source}: {e}") from None

    def save(self, path: Path) -> None:
        Path(path).write_text(json.dumps(self.to_json_dict(), indent=2))

    @staticmethod
    def load(path: Path) -> "ThermalRig":
        p = Path(path)
        try:
            return ThermalRig.from_json_dict(json.loads(p.read_text()), str(p))
        except FileNotFoundError:
            raise CameraError(f"{p}: file not found") from None
        except json.JSONDecodeError as e:
            raise CameraError(f"{p}: not valid JSON ({e})") from None


def h20t_rig() -> ThermalRig:
    """Default H20T mounting: 45 mm baseline to the right of the wide camera, a boresight error of a
    few tenths of a degree (as a factory calibration would report it) and frames taken together."""
    return ThermalRig.from_angles((0.045, 0.004, 0.0), (0.25, -0.35, 0.15), 0.0)


def patch_rig(camera_mode: str, rig: ThermalRig | None) -> ThermalRig | None:
    """The rig between the mission's camera and the frames the radiometric patches come from:
    `rig` for ``mission.camera = "both"`` (RGB localizes, thermal patches), the identity for
    ``"thermal"`` (the frames ARE the thermal camera's)."""
    return ThermalRig.from_angles((0.0, 0.0, 0.0)) if camera_mode == "thermal" else rig


def camera_mount(camera_mode: str, rig: ThermalRig | None) -> np.ndarray | None:
    """Rotation from the gimbal camera's axes to the axes of the camera the mission localizes with
    (`Localizer(camera_mount=...)`): the rig's `r_rgb_from_thermal` for ``mission.camera =
    "thermal"`` (the gimbal reports the wide RGB camera's attitude), None (identity) otherwise."""
    if camera_mode != "thermal" or rig is None:
        return None
    return np.asarray(rig.r_rgb_from_thermal, float)


# --------------------------------------------------------------------------- time sync


def interpolate_pose(t_s: float, times_s: Sequence[float], poses: Sequence[Pose]) -> Pose:
    """Pose at `t_s` from a time-sorted pose sequence: linear in position, slerp in rotation.

    Outside the sequence the nearest end pose is returned (no extrapolation).
    """
    t = np.asarray(times_s, float)
    if t.size == 0 or t.size != len(poses):
        raise CameraError(f"interpolate_pose: {t.size} times for {len(poses)} poses")
    if t.size > 1 and np.any(np.diff(t) < 0):
        raise CameraError("interpolate_pose: times must be sorted")
    if t_s <= t[0]:
        return poses[0]
    if t_s >= t[-1]:
        return poses[-1]
    k = int(np.searchsorted(t, t_s, side="right")) - 1
    a, b = poses[k], poses[k + 1]
    dt = t[k + 1] - t[k]
    w = 0.0 if dt <= 0 else (t_s - t[k]) / dt
    qa, qb = np.asarray(a.q_wxyz, float), np.asarray(b.q_wxyz, float)
    if qa @ qb < 0:
        qb = -qb
    dot = float(np.clip(qa @ qb, -1.0, 1.0))
    if dot > 0.9995:
        q = qa + w * (qb - qa)
    else:
        th = math.acos(dot)
        q = (math.sin((1 - w) * th) * qa + math.sin(w * th) * qb) / math.sin(th)
    q /= np.linalg.norm(q)
    return Pose(matrix_from_quat_wxyz(q), (1 - w) * a.position_m + w * b.position_m)


# --------------------------------------------------------------------------- RGB -> thermal mapping


def map_module_to_thermal(corners_m: np.ndarray, pose_rgb: Pose, rig: ThermalRig, thermal_cam: CameraModel
                          ) -> tuple[np.ndarray, np.ndarray]:
    """A module's quad in the thermal image from the RGB camera pose.

    Parameters
    ----------
    corners_m : (4, 3) module corners TL, TR, BR, BL in the frame of `pose_rgb` [m]
    pose_rgb : T_world_from_rgb at the thermal frame's capture time (use `interpolate_pose`
        with ``t_thermal - rig.time_offset_s`` to bring RGB poses to the thermal trigger)
    rig : thermal mounting
    thermal_cam : thermal intrinsics

    Returns
    -------
    (4, 2) distorted thermal pixels and (4,) depths [m] (<= 0: behind the camera)
    """
    c = np.asarray(corners_m, float).reshape(-1, 3)
    return project_points(thermal_cam, rig.thermal_pose(pose_rgb), c)


def map_quad_rgb_to_thermal(quad_rgb_px: np.ndarray, rgb_cam: CameraModel, pose_rgb: Pose, plane_point_m,
                            plane_normal, rig: ThermalRig, thermal_cam: CameraModel) -> np.ndarray:
    """Map image points of the RGB frame (e.g. a detected module quad) to the thermal frame.

    The RGB pixels are back-projected (distortion removed) onto the module's plane (a point and
    a normal, e.g. from the plant model), then projected into the thermal camera. Exact for points
    on that plane; the baseline parallax of points off the plane is not recoverable.

    Returns
    -------
    (N, 2) distorted thermal pixels (NaN where the ray misses the plane)
    """
    px = np.asarray(quad_rgb_px, float).reshape(-1, 2)
    und = undistort_pixels(rgb_cam, px)
    rays_c = np.stack([(und[:, 0] - rgb_cam.cx) / rgb_cam.fx, (und[:, 1] - rgb_cam.cy) / rgb_cam.fy,
                       np.ones(len(und))], axis=1)
    rays = rays_c @ pose_rgb.r_world_from_cam.T
    n = np.asarray(plane_normal, float)
    n = n / np.linalg.norm(n)
    p0 = np.asarray(plane_point_m, float)
    denom = rays @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = ((p0 - pose_rgb.position_m) @ n) / denom
    pts = pose_rgb.position_m + lam[:, None] * rays
    out, depth = project_points(thermal_cam, rig.thermal_pose(pose_rgb), pts)
    bad = ~(np.abs(denom) > 1e-12) | ~(lam > 0) | ~(depth > 0)
    out[bad] = np.nan
    return out


# --------------------------------------------------------------------------- planning


def thermography_params(params, thermal_section, thermal_cam: CameraModel):
    """Planner parameters for a thermal mission: the thermography conditions tighten the plan.

    - irradiance in the module plane >= max(planner, thermal) ``min_irradiance_w_m2`` (600 W/m²
      by default: defects only show under load); the planner's day windows then give the
      thermography time window (`Plan.valid_window` / `suggested_window`);
    - view angle <= min(planner, thermal) ``max_view_angle_deg``;
    - thermal GSD <= ``max_gsd_mm_px``: the standoff is capped at ``max_gsd_mm_px * fx`` and the
      GSD target cannot be coarser than the limit.

    Parameters
    ----------
    params : `inspector.mission.planner.PlannerParams` (any dataclass with those fields)
    thermal_section : `inspector.config.ThermalSection` (min_irradiance_w_m2, max_view_angle_deg,
        max_gsd_mm_px)
    thermal_cam : the thermal camera model (its fx sets the GSD)
    """
    import dataclasses

    cap_m = thermal_section.max_gsd_mm_px * 1e-3 * thermal_cam.fx
    standoff_max = min(params.standoff_max_m, cap_m)
    if standoff_max < params.standoff_min_m:
        from inspector.errors import PlanningError

        raise PlanningError(f"thermal.max_gsd_mm_px = {thermal_section.max_gsd_mm_px} caps the standoff at "
                            f"{cap_m:.1f} m, below planner.standoff_min_m = {params.standoff_min_m}")
    kw = {"min_irradiance_w_m2": max(params.min_irradiance_w_m2, thermal_section.min_irradiance_w_m2),
          "max_view_angle_deg": min(params.max_view_angle_deg, thermal_section.max_view_angle_deg),
          "standoff_max_m": standoff_max,
          "gsd_target_mm_px": min(params.gsd_target_mm_px, thermal_section.max_gsd_mm_px)}
    if params.standoff_m and params.standoff_m > standoff_max:
        kw["standoff_m"] = standoff_max
    return dataclasses.replace(params, **kw)

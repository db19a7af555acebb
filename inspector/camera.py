"""Pinhole camera with OpenCV (Brown-Conrady k1,k2,p1,p2,k3) distortion; gimbal/body rotations.

Default camera: DJI Zenmuse H20T wide camera, 1920x1080 video. DJI specifies DFOV 82.9 deg
(4:3 stills, 4.5 mm lens, 1/2.3" sensor). The 16:9 video uses the full sensor width, so the
4:3 half-diagonal tan(41.45 deg) = 0.8832 gives a half-width tan of 0.8 * 0.8832 = 0.7066
(HFOV 70.5 deg) and fx = 960 / 0.7066 = 1358.6 px; square pixels (fy = fx), principal point
at the image centre, a mild barrel distortion typical of such wide lenses.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from inspector.errors import CameraError
from inspector.types import Pose


@dataclass(frozen=True, slots=True)
class CameraModel:
    """Intrinsics in pixels and OpenCV distortion [k1, k2, p1, p2, k3]."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise CameraError(f"camera size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise CameraError(f"focal lengths must be > 0, got fx={self.fx}, fy={self.fy}")
        if len(self.dist) != 5:
            raise CameraError(f"dist must have 5 coefficients [k1,k2,p1,p2,k3], got {len(self.dist)}")

    @property
    def k(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_array(self) -> np.ndarray:
        return np.asarray(self.dist, float)

    @property
    def hfov_rad(self) -> float:
        return 2.0 * float(np.arctan(self.width / (2.0 * self.fx)))

    @property
    def vfov_rad(self) -> float:
        return 2.0 * float(np.arctan(self.height / (2.0 * self.fy)))

    def scaled(self, width: int, height: int) -> "CameraModel":
        """The same lens at another resolution (intrinsics scaled, distortion unchanged)."""
        sx, sy = width / self.width, height / self.height
        return CameraModel(width, height, self.fx * sx, self.fy * sy,
                           (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, self.dist)

    def to_json_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "dist": list(self.dist), "model": "opencv"}

    @staticmethod
    def from_json_dict(d: dict, source: str = "camera.json") -> "CameraModel":
        try:
            model = d.get("model", "opencv")
            if model != "opencv":
                raise CameraError(f"{source}: model = {model!r}: only 'opencv' is supported")
            dist = tuple(float(x) for x in d.get("dist", [0, 0, 0, 0, 0]))
            return CameraModel(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]),
                               float(d["cx"]), float(d["cy"]), dist)  # type: ignore[arg-type]
        except KeyError as e:
            raise CameraError(f"{source}: missing field {e.args[0]!r}") from None
        except (TypeError, ValueError) as e:
            raise CameraError(f"{source}: {e}") from None

    def save(self, path: Path) -> None:
        Path(path).write_text(json.dumps(self.to_json_dict(), indent=2))

    @staticmethod
    def load(path: Path) -> "CameraModel":
        p = Path(path)
        try:
            d = json.loads(p.read_text())
        except FileNotFoundError:
            raise CameraError(f"{p}: file not found") from None
        except json.JSONDecodeError as e:
            raise CameraError(f"{p}: not valid JSON ({e})") from None
        return CameraModel.from_json_dict(d, str(p))


def h20t_wide_1080p() -> CameraModel:
    """DJI Zenmuse H20T wide camera, 1920x1080 video (derivation in the module docstring)."""
    half_diag_tan = np.tan(np.radians(82.9 / 2.0))
    fx = 960.0 / (0.8 * half_diag_tan)
    return CameraModel(1920, 1080, float(fx), float(fx), 959.5, 539.5, (-0.06, 0.02, 0.0, 0.0, 0.0))


# --------------------------------------------------------------------------- projection
def distort_normalized(cam: CameraModel, xy: np.ndarray) -> np.ndarray:
    """Apply the OpenCV distortion to normalised coordinates (N, 2) -> (N, 2)."""
    k1, k2, p1, p2, k3 = cam.dist
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=1)


def project_points(cam: CameraModel, pose: Pose, pts_world_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) -> distorted pixels (N, 2) and depth along the optical axis (N,) [m].

    Points behind the camera get depth <= 0; their pixels are meaningless (caller filters).
    """
    pts = np.asarray(pts_world_m, float).reshape(-1, 3)
    pc = (pts - pose.position_m) @ pose.r_world_from_cam  # = R_cam_from_world @ (p - C)
    z = pc[:, 2]
    zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
    xy = pc[:, :2] / zs[:, None]
    d = distort_normalized(cam, xy)
    px = np.empty_like(d)
    px[:, 0] = cam.fx * d[:, 0] + cam.cx
    px[:, 1] = cam.fy * d[:, 1] + cam.cy
    return px, z


def undistort_pixels(cam: CameraModel, px: np.ndarray) -> np.ndarray:
    """Distorted pixels (N, 2) -> ideal (undistorted) pixels (N, 2) in the same K."""
    import cv2

    p = np.asarray(px, np.float64).reshape(-1, 1, 2)
    if not any(cam.dist):
        return p.reshape(-1, 2).copy()
    out = cv2.undistortPoints(p, cam.k, cam.dist_array, P=cam.k)
    return out.reshape(-1, 2)


def inside_image(cam: CameraModel, px: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
    """Boolean (N,): 0 <= u <= W-1 and 0 <= v <= H-1 (pixel centres at integers), shrunk by margin."""
    u, v = px[..., 0], px[..., 1]
    return (u >= margin_px) & (u <= cam.width - 1 - margin_px) & (v >= margin_px) & (v <= cam.height - 1 - margin_px)


# --------------------------------------------------------------------------- orientations
def camera_rotation_from_gimbal(yaw_deg: float, pitch_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    """Absolute (earth-frame) gimbal angles -> R_world_from_cam in plant ENU.

    yaw: heading of the optical axis from north, clockwise [deg]; pitch: elevation of the optical
    axis, negative = down [deg]; roll: rotation about the optical axis, positive = image rotates
    clockwise as seen by the viewer (right side down) [deg]. Z-Y-X order like the aircraft.
    """
    psi, th, phi = np.radians([yaw_deg, pitch_deg, roll_deg])
    fwd = np.array([np.sin(psi) * np.cos(th), np.cos(psi) * np.cos(th), np.sin(th)])
    right0 = np.array([np.cos(psi), -np.sin(psi), 0.0])
    down0 = np.cross(fwd, right0)
    right = np.cos(phi) * right0 + np.sin(phi) * down0
    down = np.cross(fwd, right)
    return np.stack([right, down, fwd], axis=1)


def gimbal_angles_from_rotation(r_world_from_cam: np.ndarray) -> tuple[float, float, float]:
    """Inverse of `camera_rotation_from_gimbal`: (yaw_deg in [0, 360), pitch_deg, roll_deg)."""
    r = np.asarray(r_world_from_cam, float)
    right, fwd = r[:, 0], r[:, 2]
    pitch = np.degrees(np.arcsin(np.clip(fwd[2], -1, 1)))
    yaw = np.degrees(np.arctan2(fwd[0], fwd[1])) % 360.0
    right0 = np.array([np.cos(np.radians(yaw)), -np.sin(np.radians(yaw)), 0.0])
    down0 = np.cross(fwd, right0)
    roll = np.degrees(np.arctan2(right @ down0, right @ right0))
    return float(yaw), float(pitch), float(roll)


def body_rotation_enu(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """Aircraft attitude (Z-Y-X, yaw from north) -> R_enu_from_body with body axes FRD."""
    psi, th, phi = np.radians([yaw_deg, pitch_deg, roll_deg])
    cz, sz, cy, sy, cx, sx = np.cos(psi), np.sin(psi), np.cos(th), np.sin(th), np.cos(phi), np.sin(phi)
    r_ned_from_body = np.array(
        [
            [cy * cz, sx * sy * cz - cx * sz, cx * sy * cz + sx * sz],
            [cy * sz, sx * sy * sz + cx * cz, cx * sy * sz - sx * cz],
            [-sy, sx * cy, cx * cy],
        ]
    )
    enu_from_ned = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])
    return enu_from_ned @ r_ned_from_body


def look_at(camera_m, target_m, up=(0.0, 0.0, 1.0)) -> Pose:
    """Pose of a camera at `camera_m` looking at `target_m` with image 'up' towards `up`."""
    c = np.asarray(camera_m, float)
    f = np.asarray(target_m, float) - c
    f /= np.linalg.norm(f)
    right = np.cross(f, np.asarray(up, float))
    if np.linalg.norm(right) < 1e-9:
        right = np.cross(f, np.array([0.0, 1.0, 0.0]))
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    return Pose(np.stack([right, down, f], axis=1), c)

"""Frozen, slotted data passed between stages. Units in names; pixels are distorted image px."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


# --------------------------------------------------------------------------- rotations
def quat_wxyz_from_matrix(r: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> unit quaternion [w, x, y, z] with w >= 0."""
    r = np.asarray(r, float)
    tr = np.trace(r)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def matrix_from_quat_wxyz(q) -> np.ndarray:
    """Unit quaternion [w, x, y, z] -> rotation matrix (3, 3)."""
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_angle_deg(r_a: np.ndarray, r_b: np.ndarray) -> float:
    """Angle of the relative rotation r_a^T r_b [deg] (orientation error metric)."""
    c = (np.trace(np.asarray(r_a).T @ np.asarray(r_b)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


@dataclass(frozen=True, slots=True)
class Pose:
    """T_world_from_cam: camera centre and orientation in the world (plant ENU) frame.

    `r_world_from_cam` columns are the camera x (right), y (down), z (forward) axes in world.
    """

    r_world_from_cam: np.ndarray  # (3, 3)
    position_m: np.ndarray  # (3,) camera centre C in world

    @property
    def r_cam_from_world(self) -> np.ndarray:
        return self.r_world_from_cam.T

    @property
    def t_cam_from_world(self) -> np.ndarray:
        """OpenCV tvec: x_cam = R_cam_from_world @ x_world + t."""
        return -self.r_world_from_cam.T @ self.position_m

    @property
    def q_wxyz(self) -> np.ndarray:
        return quat_wxyz_from_matrix(self.r_world_from_cam)

    def matrix(self) -> np.ndarray:
        t = np.eye(4)
        t[:3, :3] = self.r_world_from_cam
        t[:3, 3] = self.position_m
        return t

    @staticmethod
    def from_opencv(rvec: np.ndarray, tvec: np.ndarray) -> "Pose":
        """From solvePnP output (cam_from_world); camera centre C = -R^T t."""
        import cv2

        r_cam_from_world, _ = cv2.Rodrigues(np.asarray(rvec, float).reshape(3, 1))
        t = np.asarray(tvec, float).reshape(3)
        return Pose(r_cam_from_world.T, -r_cam_from_world.T @ t)

    @staticmethod
    def from_quat(position_m, q_wxyz) -> "Pose":
        return Pose(matrix_from_quat_wxyz(q_wxyz), np.asarray(position_m, float))


# --------------------------------------------------------------------------- detections
@dataclass(frozen=True, slots=True)
class ModuleDetection:
    """One PV module seen in one frame (distorted image pixels).

    corners_px are TL, TR, BR, BL seen from the front (the image of the module's own corners
    when the method knows them; for CNN boxes, the oriented rectangle ordered the same way).
    """

    corners_px: np.ndarray  # (4, 2)
    center_px: tuple[float, float]
    size_px: tuple[float, float]  # (w, h) of the minimum-area rectangle
    angle_rad: float
    score: float
    contour_px: np.ndarray | None = None  # optional mask contour (K, 2)
    logical_rc: tuple[int, int] | None = None  # (line, column) from the edge method's graph


@dataclass(frozen=True, slots=True)
class Detections:
    """Everything one detector produced for one frame, with per-stage timings [ms]."""

    modules: tuple[ModuleDetection, ...]
    timings_ms: dict = field(default_factory=dict)  # e.g. {"pre": 1.2, "infer": 3.1, "post": 0.8}
    method: str = ""

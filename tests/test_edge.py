"""Tests of the edge-based semantic structure detector (inspector.vision.edge, edge_graph)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from inspector.camera import CameraModel, h20t_wide_1080p, look_at, project_points
from inspector.errors import ConfigError, DetectorInputError
from inspector.plant import LayoutSpec, generate_layout
from inspector.types import Pose
from inspector.vision import edge_graph as eg
from inspector.vision.edge import (AdaptiveBlur, EdgeDetector, EdgeParams, focus_measure,
                                   make_rectification, presegmentation_keep, work_to_distorted_px)


# --------------------------------------------------------------------------- synthetic scenes
def _bilinear(c: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Points on a module quad (TL, TR, BR, BL) at fractions s (along width), t (along height)."""
    top = c[0] + s[:, None] * (c[1] - c[0])
    bot = c[3] + s[:, None] * (c[2] - c[3])
    return top + t[:, None] * (bot - top)


def _ring(c: np.ndarray, s0: float, s1: float, t0: float, t1: float, n: int = 16) -> np.ndarray:
    """Dense 3D outline of the sub-rectangle [s0,s1] x [t0,t1] of a quad (curves under distortion)."""
    u = np.linspace(0, 1, n, endpoint=False)
    s = np.concatenate([s0 + (s1 - s0) * u, np.full(n, s1), s1 - (s1 - s0) * u, np.full(n, s0)])
    t = np.concatenate([np.full(n, t0), t0 + (t1 - t0) * u, np.full(n, t1), t1 - (t1 - t0) * u])
    return _bilinear(c, s, t)


def synthetic_scene(plant, cam: CameraModel, pose: Pose, seed: int = 0, cell_gray=(40, 45, 60),
                    frame_gray=(200, 200, 205), ground_gray=110, frame_m: float = 0.035,
                    noise: float = 4.0):
    """Draw dark (or light) modules with bright frames on a textured ground, lens-distorted.

    Returns the BGR image and the truth: ids and distorted corner pixels of the modules fully
    inside the image.
    """
    rng = np.random.default_rng(seed)
    h, w = cam.height, cam.width
    small = rng.normal(ground_gray, 18, (h // 16 + 1, w // 16 + 1)).astype(np.float32)
    ground = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    ground += rng.normal(0, 6, (h, w)).astype(np.float32)
    img = np.dstack([ground * 0.9, ground, ground * 0.95])
    img = np.clip(img, 0, 255).astype(np.uint8)
    depth = ((plant.centers_m - pose.position_m) @ pose.r_world_from_cam)[:, 2]
    shift = 4
    truth_ids, truth_px = [], []
    for i in np.argsort(-depth):  # far to near
        if depth[i] <= 0.5:
            continue
        m = plant.modules[i]
        c = m.corners_m
        fs, ft = frame_m / m.width_m, frame_m / m.height_m
        outer, _ = project_points(cam, pose, _ring(c, 0, 1, 0, 1))
        inner, _ = project_points(cam, pose, _ring(c, fs, 1 - fs, ft, 1 - ft))
        cv2.fillPoly(img, [np.round(outer * (1 << shift)).astype(np.int32)], frame_gray, cv2.LINE_AA, shift)
        cv2.fillPoly(img, [np.round(inner * (1 << shift)).astype(np.int32)], cell_gray, cv2.LINE_AA, shift)
        px, z = project_points(cam, pose, c)
        if (z > 0).all() and (px[:, 0] >= 0).all() and (px[:, 0] <= w - 1).all() \
                and (px[:, 1] >= 0).all() and (px[:, 1] <= h - 1).all():
            truth_ids.append(m.id)
            truth_px.append(px)
    img = np.clip(img.astype(np.float32) + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)
    return img, truth_ids, np.array(truth_px).reshape(-1, 4, 2)


def ppa_plant(lines: int = 2, orientation: str = "portrait", cols=(26, 26, 25), rows: int = 1):
    spec = LayoutSpec(benches_cols=tuple(tuple(cols) for _ in range(rows)), lines_per_bench=lines,
                      orientation=orientation, row_pitch_m=9.0)
    return generate_layout(spec, "test", (14.0, 50.0, 300.0))


def front_view(plant, distance_m: float, along_m: float = 0.0, row: int = 0, up_m: float = 0.0,
               side_deg: float = 0.0) -> Pose:
    """Camera on the module normal of the middle of row `row`, looking at it."""
    idx = plant.row_modules(row)
    c = plant.centers_m[idx].mean(axis=0) + np.array([along_m, 0.0, 0.0])
    n = plant.modules[int(idx[0])].normal
    a = np.radians(side_deg)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    cam_pos = c + distance_m * (rot @ n) + np.array([0, 0, up_m])
    return look_at(cam_pos, c)


def quad_iou(a: np.ndarray, b: np.ndarray) -> float:
    a32, b32 = np.asarray(a, np.float32), np.asarray(b, np.float32)
    inter, _ = cv2.intersectConvexConvex(a32, b32)
    union = cv2.contourArea(a32) + cv2.contourArea(b32) - inter
    return float(inter / union) if union > 0 else 0.0


def match_truth(dets, truth_px):
    """Per true module: best IoU and max corner error [px] of the best-matching detection."""
    best_iou = np.zeros(len(truth_px))
    corner_err = np.full(len(truth_px), np.inf)
    for k, t in enumerate(truth_px):
        for d in dets.modules:
            iou = quad_iou(d.corners_px, t)
            if iou > best_iou[k]:
                best_iou[k] = iou
                corner_err[k] = np.linalg.norm(d.corners_px - t, axis=1).max()
    return best_iou, corner_err

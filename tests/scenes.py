"""Synthetic scenes for the structure / anchor / tracking / association tests.

A small plant (several rows of benches, so neighbouring rows are in view), a camera flown
along one row looking at it along the row normal, the projected truth quads of every module
(fully visible ones and the ones cut by the image border), detector-like
`ModuleDetection` lists made from them with noise, drops and false positives, and a simple
`cv2.fillPoly` image (textured ground, darker shadow under the benches, modules with frame
and cell grid) for the gap histograms and LK optical flow.

Other test files may import this module; everything is deterministic for a given seed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from inspector.camera import CameraModel, h20t_wide_1080p, inside_image, look_at, project_points
from inspector.plant import LayoutSpec, Plant, generate_layout
from inspector.types import ModuleDetection, Pose

ORIGIN = (14.42, 50.08, 300.0)


def small_camera(width: int = 960, height: int = 540) -> CameraModel:
    """The default H20T wide camera scaled down (fast tests, same lens)."""
    return h20t_wide_1080p().scaled(width, height)


def make_plant(n_rows: int = 3, benches: tuple[int, ...] = (10, 10, 10), lines: int = 2,
               row_pitch_m: float = 5.5, bench_gap_m: float = 0.6, orientation: str = "portrait",
               row_offsets_m: tuple[float, ...] = ()) -> Plant:
    """A plant of `n_rows` identical rows (south-facing, 25 deg tilt)."""
    spec = LayoutSpec(benches_cols=tuple(tuple(benches) for _ in range(n_rows)), lines_per_bench=lines,
                      orientation=orientation, row_pitch_m=row_pitch_m, bench_gap_m=bench_gap_m,
                      row_offsets_m=row_offsets_m, type_pattern=("light", "dark"))
    return generate_layout(spec, "test-plant", ORIGIN)


def row_chain_m(plant: Plant, row: int) -> tuple[np.ndarray, np.ndarray]:
    """Mid-height points of a row at the first and the last column (start, end) [m]."""
    bs = plant.benches(row)
    return bs[0].left_end_m, bs[-1].right_end_m


def flight_poses(plant: Plant, row: int, start_m: float, step_m: float, n_frames: int,
                 standoff_m: float = 16.0, direction: int = 1, lateral_m: float = 0.0,
                 wobble_deg: float = 0.0, seed: int = 0) -> list[Pose]:
    """Camera poses flown along `row` at `standoff_m` along the row normal, looking at the row.

    start_m is the along-row distance from the row start (left end, col 0 of bench 0) at frame 0
    (negative = before the row); direction +1 flies towards increasing columns, -1 backwards.
    wobble_deg is the amplitude of a smooth gimbal sway of the viewing direction [deg].
    """
    a, b = row_chain_m(plant, row)
    axis = (b - a) / np.linalg.norm(b - a)
    n = plant.row_normal(row)
    ph = np.random.default_rng(seed).uniform(0, 2 * np.pi, 4)
    poses = []
    for i in range(n_frames):
        s = start_m + direction * i * step_m
        target = a + axis * s
        cam_c = target + n * standoff_m + np.cross(n, axis) * lateral_m
        if wobble_deg:  # smooth gimbal sway (two incommensurate sinusoids per axis)
            amp = np.radians(wobble_deg) * standoff_m
            target = target + amp * np.array([np.sin(0.31 * i + ph[0]) + 0.5 * np.sin(0.73 * i + ph[1]),
                                              np.sin(0.27 * i + ph[2]), np.sin(0.41 * i + ph[3])])
        poses.append(look_at(cam_c, target))
    return poses


@dataclass(frozen=True, slots=True)
class TruthFrame:
    """What the camera sees of the plant in one frame."""

    pose: Pose
    visible_idx: np.ndarray  # (N,) plant module indices fully inside the image
    visible_px: np.ndarray  # (N, 4, 2) their distorted corners TL, TR, BR, BL
    partial_idx: np.ndarray  # (M,) modules cut by the image border
    partial_px: list  # M polygons (K, 2) clipped to the image
    gaps: list = field(default_factory=list)  # (row, bench_a, bench_b, u_px, v_px) of visible gaps


def truth_frame(plant: Plant, cam: CameraModel, pose: Pose, gap_rows: tuple[int, ...] | None = None) -> TruthFrame:
    """Project the plant; a gap is visible when the facing end columns of both benches are fully inside."""
    px, depth = project_points(cam, pose, plant.corners_m.reshape(-1, 3))
    px = px.reshape(-1, 4, 2)
    depth = depth.reshape(-1, 4)
    vis = plant.modules_in_frustum(cam, pose)
    vis_set = set(vis.tolist())
    # partial: in front, some corner inside, not fully visible
    front = (depth > 0.1).all(axis=1)
    some_in = inside_image(cam, px).any(axis=1)
    rel = plant.corners_m.reshape(-1, 3) - pose.position_m
    pc = rel @ pose.r_world_from_cam
    sane = (np.abs(pc[:, 0] / pc[:, 2]) < 1.2) & (np.abs(pc[:, 1] / pc[:, 2]) < 1.2)
    sane = sane.reshape(-1, 4).all(axis=1)
    partial_idx, partial_px = [], []
    rect = np.array([[0, 0], [cam.width - 1, 0], [cam.width - 1, cam.height - 1], [0, cam.height - 1]], np.float32)
    for i in np.flatnonzero(front & some_in & sane):
        if i in vis_set:
            continue
        area, poly = cv2.intersectConvexConvex(px[i].astype(np.float32), rect)
        if area > 4.0 and poly is not None:
            partial_idx.append(int(i))
            partial_px.append(poly.reshape(-1, 2).astype(float))
    gaps = []
    for g in plant.bench_gaps():
        if gap_rows is not None and g.row not in gap_rows:
            continue
        ba, bb = plant.bench(g.row, g.bench_a), plant.bench(g.row, g.bench_b)
        need = set(ba.grid[:, -1].tolist()) | set(bb.grid[:, 0].tolist())
        if need <= vis_set:
            uv, _ = project_points(cam, pose, g.center_m[None])
            gaps.append((g.row, g.bench_a, g.bench_b, float(uv[0, 0]), float(uv[0, 1])))
    return TruthFrame(pose, vis, px[vis], np.array(partial_idx, int), partial_px, gaps)


def detection_from_polygon(poly_px: np.ndarray, score: float = 0.95, corners: np.ndarray | None = None,
                           logical_rc: tuple[int, int] | None = None) -> ModuleDetection:
    """A CNN-like detection: minimum-area rectangle of a polygon, corners ordered TL, TR, BR, BL."""
    (cx, cy), (w, h), ang = cv2.minAreaRect(np.asarray(poly_px, np.float32))
    box = cv2.boxPoints(((cx, cy), (w, h), ang)) if corners is None else np.asarray(corners, float)
    box = order_corners(box)
    wt = 0.5 * (np.linalg.norm(box[1] - box[0]) + np.linalg.norm(box[2] - box[3]))
    ht = 0.5 * (np.linalg.norm(box[3] - box[0]) + np.linalg.norm(box[2] - box[1]))
    e = box[1] - box[0]
    c = box.mean(axis=0)
    return ModuleDetection(box, (float(c[0]), float(c[1])), (float(wt), float(ht)), float(np.arctan2(e[1], e[0])),
                           float(score), None, logical_rc)


def order_corners(pts: np.ndarray) -> np.ndarray:
    """Four points -> TL, TR, BR, BL in the image (by angle around the centre, TL first)."""
    p = np.asarray(pts, float).reshape(4, 2)
    c = p.mean(axis=0)
    ang = np.arctan2(p[:, 1] - c[1], p[:, 0] - c[0])
    p = p[np.argsort(ang)]  # clockwise in image coordinates starting near -pi (left)
    s = p.sum(axis=1)
    k = int(np.argmin(s))  # top-left has the smallest u + v
    return np.roll(p, -k, axis=0)


def detections_from_truth(tf: TruthFrame, rng: np.random.Generator, noise_px: float = 0.8,
                          drop_p: float = 0.0, n_false: int = 0, cam: CameraModel | None = None,
                          include_partial: bool = True, corners_exact: bool = False,
                          return_truth: bool = False):
    """Detector-like output from truth: noisy quads, random drops, false positives, border-cut modules.

    With return_truth, also the plant module index of every detection (-1 for false positives).
    """
    dets, truth = [], []
    for i, q in zip(tf.visible_idx, tf.visible_px):
        if drop_p and rng.random() < drop_p:
            continue
        qn = q + rng.normal(0.0, noise_px, q.shape)
        dets.append(detection_from_polygon(qn, float(rng.uniform(0.85, 1.0)), corners=qn if corners_exact else None))
        truth.append(int(i))
    if include_partial:
        for i, poly in zip(tf.partial_idx, tf.partial_px):
            dets.append(detection_from_polygon(poly + rng.normal(0.0, noise_px, poly.shape), 0.9))
            truth.append(int(i))
    if n_false and len(tf.visible_px):
        sizes = np.array([np.ptp(q, axis=0) for q in tf.visible_px])
        w, h = np.median(sizes, axis=0)
        width = cam.width if cam is not None else 960
        height = cam.height if cam is not None else 540
        for _ in range(n_false):
            cx, cy = rng.uniform(w, width - w), rng.uniform(h, height - h)
            s = rng.uniform(0.5, 1.3)
            ww, hh = w * s, h * rng.uniform(0.5, 1.3)
            box = np.array([[cx - ww / 2, cy - hh / 2], [cx + ww / 2, cy - hh / 2], [cx + ww / 2, cy + hh / 2],
                            [cx - ww / 2, cy + hh / 2]])
            dets.append(detection_from_polygon(box, float(rng.uniform(0.8, 0.9))))
            truth.append(-1)
    order = rng.permutation(len(dets))
    out = [dets[i] for i in order]
    if return_truth:
        return out, np.array([truth[i] for i in order], int)
    return out


def render(plant: Plant, cam: CameraModel, pose: Pose, seed: int = 0, ground_level: int = 120,
           module_level: int = 70, shadow: bool = True) -> np.ndarray:
    """A simple grey image: textured ground, bench shadows, modules with frame and cell grid.

    The ground texture is fixed to the world (projected ground grid), so LK flow sees real motion.
    """
    h, w = cam.height, cam.width
    img = np.full((h, w), ground_level, np.uint8)
    # world-fixed ground texture: a grid of blobs on z = 0 projected into the image
    lo, hi = plant.bounds_m()
    rng = np.random.default_rng(1234)
    xs = np.arange(lo[0] - 30, hi[0] + 30, 0.7)
    ys = np.arange(lo[1] - 30, hi[1] + 30, 0.7)
    gx, gy = np.meshgrid(xs, ys)
    pts = np.stack([gx.ravel() + rng.uniform(-0.3, 0.3, gx.size), gy.ravel() + rng.uniform(-0.3, 0.3, gx.size),
                    np.zeros(gx.size)], axis=1)
    val = rng.integers(-35, 35, gx.size)
    uv, d = project_points(cam, pose, pts)
    ok = (d > 0.5) & inside_image(cam, uv, -20)
    f = cam.fx / np.maximum(d, 0.5)
    for (u, v), r, c in zip(uv[ok], f[ok] * 0.18, val[ok]):
        cv2.circle(img, (int(round(u)), int(round(v))), max(1, int(r)), int(np.clip(ground_level + c, 0, 255)), -1)
    idx = plant.modules_in_frustum(cam, pose, margin_px=-3 * w)
    if shadow:
        for b in plant.benches():
            c = b.corners_m.copy()
            c[:, 2] = 0.0
            c[:, 1] += 0.6  # shadow falls slightly north of the bench footprint
            uvb, db = project_points(cam, pose, c)
            if (db > 0.5).all():
                cv2.fillPoly(img, [np.round(uvb).astype(np.int32)], int(ground_level * 0.6))
    px, depth = project_points(cam, pose, plant.corners_m[idx].reshape(-1, 3))
    px = px.reshape(-1, 4, 2)
    for i, q in zip(idx, px):
        m = plant.modules[i]
        level = module_level if m.type == "light" else int(module_level * 0.7)
        qi = np.round(q * 4).astype(np.int32)
        cv2.fillPoly(img, [qi], 200, lineType=cv2.LINE_AA, shift=2)  # bright frame
        inner = q.mean(axis=0) + (q - q.mean(axis=0)) * 0.94
        cv2.fillPoly(img, [np.round(inner * 4).astype(np.int32)], level, lineType=cv2.LINE_AA, shift=2)
        # cell grid: 3 x 6 cells
        for t in np.linspace(0, 1, 4)[1:-1]:
            a, bb = inner[0] + t * (inner[1] - inner[0]), inner[3] + t * (inner[2] - inner[3])
            cv2.line(img, tuple(np.round(a).astype(int)), tuple(np.round(bb).astype(int)), level + 25, 1)
        for t in np.linspace(0, 1, 7)[1:-1]:
            a, bb = inner[0] + t * (inner[3] - inner[0]), inner[1] + t * (inner[2] - inner[1])
            cv2.line(img, tuple(np.round(a).astype(int)), tuple(np.round(bb).astype(int)), level + 25, 1)
    noise = np.random.default_rng(seed).normal(0.0, 3.0, img.shape)
    return np.clip(img.astype(float) + noise, 0, 255).astype(np.uint8)

"""Tests of the edge-based semantic structure detector (inspector.vision.edge, edge_graph)."""

from __future__ import annotations

import functools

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


# --------------------------------------------------------------------------- analytic: lines
def test_hausdorff_distance_of_hand_made_lines():
    w, h = 800, 450
    horiz = eg.line_through(np.array([0.0, 100.0]), np.array([799.0, 100.0]))
    shifted = eg.line_through(np.array([0.0, 110.0]), np.array([799.0, 110.0]))
    tilted = eg.line_through(np.array([0.0, 100.0]), np.array([799.0, 120.0]))
    d = eg.hausdorff_line_distance(np.stack([horiz, shifted, tilted]), w, h)
    assert np.allclose(d, d.T) and np.allclose(np.diag(d), 0.0)
    assert d[0, 1] == pytest.approx(10.0, abs=1e-9)
    # tilted: its border point (799, 120) is 20 px from `horiz`; the other terms are smaller
    assert d[0, 2] == pytest.approx(20.0, abs=1e-9)
    # tilted vs shifted: (0, 100) is 10 px from v=110, (799, 120) is 10 px, and the border points
    # of `shifted` are 10 * cos(atan(20/799)) from `tilted`
    assert d[1, 2] == pytest.approx(10.0, abs=1e-9)
    # a vertical line: border points (400, 0), (400, 449) -> 100 and 349 px from v=100
    vert = eg.line_through(np.array([400.0, 0.0]), np.array([400.0, 449.0]))
    assert eg.hausdorff_line_distance(np.stack([horiz, vert]), w, h)[0, 1] == pytest.approx(400.0, abs=1e-9)


def test_border_points_and_lines_missing_the_image():
    p0, p1, ok = eg.border_points(np.array([[0.0, 1.0, -50.0], [0.0, 1.0, 500.0]]), 800, 450)
    assert ok.tolist() == [True, False]
    assert sorted([p0[0, 0], p1[0, 0]]) == [0.0, 799.0] and p0[0, 1] == p1[0, 1] == 50.0
    with pytest.raises(ValueError, match="do not cross"):
        eg.hausdorff_line_distance(np.array([[0.0, 1.0, -50.0], [0.0, 1.0, 500.0]]), 800, 450)


def test_hierarchical_clustering_stops_at_the_threshold_and_takes_the_vector_mean():
    ys = [100.0, 102.0, 104.0, 200.0, 201.0]
    lines = np.array([[0.0, 1.0, -y] for y in ys])
    lines[1] *= -1.0  # the sign of a homogeneous line must not matter
    cl, w, lab = eg.cluster_lines(lines, np.ones(5), 800, 450, max_distance_px=6.0)
    assert len(cl) == 2 and lab[0] == lab[1] == lab[2] != lab[3] == lab[4]
    offsets = sorted(-c[2] / c[1] for c in cl)
    assert offsets == pytest.approx([102.0, 200.5], abs=1e-9)
    assert sorted(w.tolist()) == [2.0, 3.0]
    # below the 4 px spread of the first group, it splits
    cl2, _, _ = eg.cluster_lines(lines, np.ones(5), 800, 450, max_distance_px=3.0)
    assert len(cl2) == 3


def test_collinear_segments_of_different_rows_stay_separate():
    lines = np.array([[1.0, 0.0, -300.0], [1.0, 0.0, -301.0], [1.0, 0.0, -300.5]])
    ext = np.array([[[300, 10], [300, 100]], [[301, 105], [301, 150]], [[300.5, 300], [300.5, 400]]], float)
    _, _, lab = eg.cluster_lines(lines, np.ones(3), 800, 450, 6.0, ext, max_gap_px=20.0)
    assert lab[0] == lab[1] != lab[2]


def test_refine_lines_converges_to_the_centre_of_a_two_flank_band():
    rng = np.random.default_rng(0)
    u = np.arange(0, 800, 1.0)
    pts = np.concatenate([np.column_stack([u, 200.0 + 0.01 * u - 2.0]), np.column_stack([u, 200.0 + 0.01 * u + 2.0])])
    pts += rng.normal(0, 0.3, pts.shape)
    start = eg.line_through(np.array([0.0, 198.0]), np.array([799.0, 207.0]))  # off by 2 px and 0.3 deg
    ref, n = eg.refine_lines(start[None], pts, band_px=5.0)
    truth = eg.line_through(np.array([0.0, 200.0]), np.array([799.0, 207.99]))
    assert n[0] > 1500
    d = eg.hausdorff_line_distance(np.stack([ref[0], truth]), 800, 450)[0, 1]
    assert d < 0.1


# --------------------------------------------------------------------------- Gaussian sphere
def _grid_lines(cam: CameraModel, pose: Pose, n_x: int = 6, n_y: int = 4, size=(1.0, 2.0)):
    """Image lines (undistorted pinhole) of a planar grid z=0: rows along x, columns along y."""
    xs = np.arange(n_x) * size[0]
    ys = np.arange(n_y) * size[1]
    pin = CameraModel(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    along_x, along_y = [], []
    for y in ys:
        px, _ = project_points(pin, pose, np.array([[xs[0], y, 0.0], [xs[-1], y, 0.0]]))
        along_x.append(eg.line_through(px[0], px[1]))
    for x in xs:
        px, _ = project_points(pin, pose, np.array([[x, ys[0], 0.0], [x, ys[-1], 0.0]]))
        along_y.append(eg.line_through(px[0], px[1]))
    return pin, np.array(along_x), np.array(along_y)


def test_vanishing_points_of_a_projected_grid_are_the_camera_directions_of_its_axes():
    cam = h20t_wide_1080p()
    pose = look_at((-4.0, -9.0, 7.0), (2.5, 3.0, 0.0))  # strongly oblique
    pin, lx, ly = _grid_lines(cam, pose)
    r_cam = pose.r_cam_from_world
    for lines, axis in ((lx, [1.0, 0.0, 0.0]), (ly, [0.0, 1.0, 0.0])):
        n = eg.great_circle_normals(lines, pin.k)
        v = eg.vanishing_direction(n)
        assert eg.angle_between_directions_deg(v, r_cam @ np.array(axis)) < 1e-6


def test_perpendicularity_holds_on_the_sphere_but_not_in_the_image():
    cam = h20t_wide_1080p()
    pose = look_at((-4.0, -9.0, 7.0), (2.5, 3.0, 0.0))
    pin, lx, ly = _grid_lines(cam, pose)
    image_angle = np.degrees(np.arccos(abs(lx[0, :2] @ ly[0, :2])))
    assert abs(image_angle - 90.0) > 10.0  # perspective destroys image perpendicularity
    vx = eg.vanishing_direction(eg.great_circle_normals(lx, pin.k))
    vy = eg.vanishing_direction(eg.great_circle_normals(ly, pin.k))
    assert abs(eg.angle_between_directions_deg(vx, vy) - 90.0) < 1e-6
    # constrained estimate from a single column line equals the free one
    vy1 = eg.vanishing_direction(eg.great_circle_normals(ly[:1], pin.k), orthogonal_to=vx)
    assert eg.angle_between_directions_deg(vy1, vy) < 1e-6


def test_robust_vanishing_direction_rejects_lines_without_perpendicular_support():
    cam = h20t_wide_1080p()
    pose = look_at((-2.0, -10.0, 8.0), (2.5, 3.0, 0.0))
    pin, lx, ly = _grid_lines(cam, pose, n_x=8, n_y=4)
    rng = np.random.default_rng(3)
    junk = []
    for _ in range(5):  # random lines through the image
        p = rng.uniform([0, 0], [cam.width, cam.height], (2, 2))
        junk.append(eg.line_through(p[0], p[1]))
    tol = np.radians(0.5)
    nx = eg.great_circle_normals(lx, pin.k)
    vx, in_x = eg.robust_vanishing_direction(nx, np.ones(len(nx)), tol)
    ns = eg.great_circle_normals(np.vstack([ly, junk]), pin.k)
    vy, in_y = eg.robust_vanishing_direction(ns, np.ones(len(ns)), tol, orthogonal_to=vx)
    assert in_x.all()
    assert in_y[: len(ly)].all() and not in_y[len(ly):].any()
    assert eg.angle_between_directions_deg(vy, pose.r_cam_from_world @ np.array([0.0, 1.0, 0.0])) < 1e-6


# --------------------------------------------------------------------------- graph
def test_4_cycles_of_a_hand_made_graph():
    # 3 x 4 grid of vertices (2 x 3 cells) + a triangle + a pentagon + K4
    def vid(r, c):
        return r * 4 + c

    edges = []
    for r in range(3):
        for c in range(4):
            if c < 3:
                edges.append((vid(r, c), vid(r, c + 1)))
            if r < 2:
                edges.append((vid(r, c), vid(r + 1, c)))
    edges += [(12, 13), (13, 14), (14, 12)]  # triangle
    edges += [(15, 16), (16, 17), (17, 18), (18, 19), (19, 15)]  # pentagon
    edges += [(20, 21), (20, 22), (20, 23), (21, 22), (21, 23), (22, 23)]  # K4: three 4-cycles
    adj = [set() for _ in range(24)]
    for a, b in edges:
        adj[a].add(b)
        adj[b].add(a)
    cycles = eg.simple_4_cycles(adj)

    def edge_set(cyc):
        return frozenset(frozenset(e) for e in zip(cyc, cyc[1:] + cyc[:1]))

    sets = {edge_set(c) for c in cycles}
    assert len(cycles) == len(sets) == 6 + 3  # each cycle exactly once
    for r in range(2):
        for c in range(3):
            assert edge_set((vid(r, c), vid(r, c + 1), vid(r + 1, c + 1), vid(r + 1, c))) in sets
    assert sum(1 for c in cycles if set(c) == {20, 21, 22, 23}) == 3
    for a, b, c, d in cycles:  # cycle order: consecutive vertices are adjacent
        assert b in adj[a] and c in adj[b] and d in adj[c] and a in adj[d]


def test_logical_coordinates_from_cell_adjacency():
    # cells (long_top, short_left, long_bottom, short_right); a 2 x 3 block with (1, 1) missing,
    # and a separate single cell further right (another bench)
    cells = [(0, 0, 1, 1), (0, 1, 1, 2), (0, 2, 1, 3), (1, 0, 2, 1), (1, 2, 2, 3), (0, 5, 1, 6)]
    rc, comp = eg.logical_coordinates(cells)
    assert comp.tolist() == [0, 0, 0, 0, 0, 1]
    assert [tuple(x) for x in rc[:5]] == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 2)]
    assert tuple(rc[5]) == (0, 0)


def test_line_graph_on_a_drawn_grid_prunes_unsupported_crossings():
    h, w = 300, 500
    edges = np.zeros((h, w), np.uint8)
    ys, xs = [50, 120, 190], [60, 140, 220, 300]
    for y in ys:
        cv2.line(edges, (xs[0], y), (xs[-1], y), 255, 1)
    for x in xs:
        cv2.line(edges, (x, ys[0]), (x, ys[-1]), 255, 1)
    long_l = np.array([[0.0, 1.0, -y] for y in ys] + [[0.0, 1.0, -260.0]])  # the last has no edges
    short_l = np.array([[1.0, 0.0, -x] for x in xs] + [[1.0, 0.0, -400.0]])  # likewise
    dist = np.where(edges > 0, 0.0, np.inf)
    g = eg.build_line_graph(long_l, short_l, dist, near_px=0.5, min_support=0.9)
    assert len(g.vertices_px) == 12 and len(g.edges) == 3 * 3 + 4 * 2
    assert len(eg.simple_4_cycles(g.adjacency())) == 6
    # a short line crossing the long edges without support of its own must not split them
    short_x = np.vstack([short_l, [[1.0, 0.0, -100.0]]])
    g2 = eg.build_line_graph(long_l, short_x, dist, near_px=0.5, min_support=0.9)
    assert len(g2.vertices_px) == 12 and len(eg.simple_4_cycles(g2.adjacency())) == 6


# --------------------------------------------------------------------------- image stages
def test_focus_measure_falls_with_blur_and_ignores_contrast():
    rng = np.random.default_rng(1)
    img = cv2.resize(rng.uniform(0, 255, (60, 100)).astype(np.uint8), (400, 240), interpolation=cv2.INTER_NEAREST)
    f = [focus_measure(AdaptiveBlur.blur(img, k)) for k in (1, 3, 5, 7, 9)]
    assert all(a > b for a, b in zip(f[:-1], f[1:]))
    low = cv2.convertScaleAbs(img, alpha=0.4, beta=30)  # darker, lower contrast
    assert focus_measure(low) == pytest.approx(focus_measure(img), rel=0.05)


def test_adaptive_blur_grows_until_the_target_and_holds():
    rng = np.random.default_rng(2)
    img = cv2.resize(rng.uniform(0, 255, (60, 100)).astype(np.uint8), (400, 240), interpolation=cv2.INTER_NEAREST)
    f = {k: focus_measure(AdaptiveBlur.blur(img, k)) for k in (1, 3, 5, 7, 9)}
    target = 0.5 * (f[5] + f[7])  # needs kernel 7
    ab = AdaptiveBlur(target, 1, 15)
    out = ab.apply(img)
    assert ab.kernel_px == 7 and focus_measure(out) <= target
    for _ in range(3):  # stable over frames
        ab.apply(img)
        assert ab.kernel_px == 7
    sharp_target = 10.0 * f[1]  # an easier target: shrinks one step per frame down to the minimum
    ab.focus_target = sharp_target
    ks = []
    for _ in range(4):
        ab.apply(img)
        ks.append(ab.kernel_px)
    assert ks == [5, 3, 1, 1]
    with pytest.raises(ConfigError):
        AdaptiveBlur(0.0)


def test_rectification_maps_back_to_distorted_pixels_exactly():
    cam = h20t_wide_1080p()
    rect = make_rectification(cam, 1920, 1080, 800)
    assert rect.work_size == (800, 450) and rect.pyramid_levels == 1
    pose = look_at((0.0, -12.0, 5.0), (0.0, 0.0, 1.0))
    rng = np.random.default_rng(4)
    pts = rng.uniform([-6, -1, 0], [6, 1, 3], (50, 3))
    px_dist, _ = project_points(cam, pose, pts)
    px_work, _ = project_points(rect.cam_work, pose, pts)
    assert np.abs(work_to_distorted_px(rect, px_work) - px_dist).max() < 1e-9
    # the remap puts a distorted-image dot at its undistorted working position
    img = np.zeros((1080, 1920, 3), np.uint8)
    target = px_dist[np.argmax(np.abs(px_dist[:, 0] - 960))]  # far from the centre
    cv2.circle(img, (int(round(target[0])), int(round(target[1]))), 6, (255, 255, 255), -1)
    from inspector.vision.edge import rectify_gray

    g = rectify_gray(img, rect).astype(float)
    v, u = np.mgrid[0:450, 0:800]
    c = np.array([(g * u).sum(), (g * v).sum()]) / g.sum()
    back = work_to_distorted_px(rect, c[None])[0]
    assert np.linalg.norm(back - np.round(target)) < 0.6


def test_presegmentation_keeps_the_largest_segment_and_its_axis():
    m = np.zeros((225, 400), np.uint8)
    cv2.rectangle(m, (20, 100), (250, 130), 255, -1)  # the inspected row (largest)
    cv2.rectangle(m, (270, 102), (390, 128), 255, -1)  # the next bench of the same row
    cv2.rectangle(m, (60, 20), (240, 40), 255, -1)  # a neighbouring row (smaller, parallel)
    keep = presegmentation_keep(m)
    assert keep[115, 100] == 255 and keep[115, 300] == 255 and keep[30, 100] == 0


def test_input_and_parameter_errors():
    det = EdgeDetector()
    with pytest.raises(DetectorInputError, match="dtype"):
        det.detect(np.zeros((100, 100, 3), np.float32))
    with pytest.raises(DetectorInputError, match="shape"):
        det.detect(np.zeros((100, 100), np.uint8))
    with pytest.raises(ConfigError, match="blur_kernel_max_px"):
        EdgeParams(blur_kernel_max_px=8)
    with pytest.raises(ConfigError, match="unknown"):
        EdgeDetector(no_such_param=1)
    bad_mask = EdgeDetector(mask_fn=lambda im: np.zeros((10, 10), np.float32))
    with pytest.raises(DetectorInputError, match="mask_fn"):
        bad_mask.detect(np.zeros((216, 384, 3), np.uint8))
    assert det.name == "edge"


# --------------------------------------------------------------------------- drawn scenes
@pytest.mark.parametrize("style", ["dark", "light"])
def test_drawn_scene_detection_and_corner_accuracy(style):
    """cv2-drawn modules (bright frames, dark or light cells) seen from 23 m along the normal."""
    cam = h20t_wide_1080p()
    plant = ppa_plant()
    kw = {} if style == "dark" else dict(cell_gray=(150, 120, 100), frame_gray=(215, 215, 220), ground_gray=120)
    img, ids, tpx = synthetic_scene(plant, cam, front_view(plant, 23.0, along_m=3.0), seed=1, **kw)
    det = EdgeDetector(cam)
    det.analyze(img)  # let the adaptive blur settle
    res = det.analyze(img)
    iou, err = match_truth(res.detections, tpx)
    ok = iou >= 0.5
    assert len(tpx) >= 50
    assert ok.mean() >= 0.95
    assert np.median(err[ok]) <= 1.5 and np.percentile(err[ok], 90) <= 2.5
    # every detection is a true module (no false positives on the textured ground)
    assert len(res.detections.modules) <= ok.sum() + 1


# --------------------------------------------------------------------------- rendered scenes
@functools.lru_cache(maxsize=None)
def _rendered_case(name: str):
    """Plant, renderer, camera, poses and module size of a front-view scene (cached: the
    renderer is deterministic and read-only)."""
    from sitl.render import Renderer
    from sitl.world import Appearance, Lighting, World

    from tests.scenes import flight_poses

    cases = {
        "ppa1": (LayoutSpec(benches_cols=((26, 26, 25),) * 3, lines_per_bench=2, row_pitch_m=9.0), 12.0, (0.992, 1.956)),
        "ppa2": (LayoutSpec(benches_cols=((24, 24, 24),) * 3, lines_per_bench=2, row_pitch_m=9.0,
                            type_pattern=("light", "dark")), 23.0, (0.992, 1.956)),
        "ppb": (LayoutSpec(benches_cols=((35, 35),) * 3, lines_per_bench=5, orientation="landscape",
                           row_pitch_m=12.0, type_pattern=("dark",)), 14.0, (1.956, 0.992)),
    }
    spec, standoff, size = cases[name]
    plant = generate_layout(spec, name, (14.0, 50.0, 300.0))
    world = World.random(plant, 7, appearance=Appearance(ground_kind="grass", ground_seed=3),
                         lighting=Lighting.from_sun_angles(170.0, 50.0))
    cam = h20t_wide_1080p()
    poses = flight_poses(plant, 1, 5.0, 6.0, 6, standoff_m=standoff, wobble_deg=2.0)
    return plant, Renderer(world, cam, seed=11), cam, poses, size


def _score(det, ren, poses, frames, row=None):
    tot, ok, errs, n_det = 0, 0, [], 0
    for i in frames:
        img, tr = ren.render_with_truth(poses[i], t_s=0.3 * i)
        res = det.analyze(img)
        n_det += len(res.detections.modules)
        sel = [k for k, m in enumerate(tr.visible_ids) if row is None or m.startswith(f"{row}-")]
        iou, err = match_truth(res.detections, tr.visible_corners_px[sel])
        tot += len(sel)
        ok += int((iou >= 0.5).sum())
        errs.extend(err[iou >= 0.5].tolist())
    return ok / max(tot, 1), np.asarray(errs), tot, n_det


# Measured on these views (python -m pytest tests/test_edge.py; see docs/edge_method.md):
# ppb-like 97 %, ppa2-like 77 %, ppa1-like 82 % success (target of issue 4: 98 %); the median of
# the per-module worst corner error is ~0.5 px (ppb, ppa2) and ~4 px (ppa1, 12 m). The bounds
# below are regression guards at the measured level, not the target.
@pytest.mark.slow
@pytest.mark.parametrize("name,min_success,max_median_err", [("ppb", 0.93, 1.0), ("ppa2", 0.70, 1.0),
                                                             ("ppa1", 0.70, 5.0)])
def test_rendered_views_success_and_corner_error(name, min_success, max_median_err):
    plant, ren, cam, poses, size = _rendered_case(name)
    det = EdgeDetector(cam, module_size_m=size)
    success, errs, tot, _ = _score(det, ren, poses, (0, 2, 4))
    assert tot >= 40
    assert success >= min_success
    assert np.median(errs) <= max_median_err


@pytest.mark.slow
def test_rendered_logical_coordinates_follow_the_plant_grid():
    plant, ren, cam, poses, size = _rendered_case("ppb")
    det = EdgeDetector(cam, module_size_m=size)
    img, tr = ren.render_with_truth(poses[2], t_s=0.6)
    res = det.analyze(img)
    from inspector.plant import parse_module_id

    pairs = []  # (component, logical line, logical col, true row, true line, true col, bench)
    for d, comp in zip(res.detections.modules, res.module_component):
        best, bid = 0.0, None
        for mid, t in zip(tr.visible_ids, tr.visible_corners_px):
            iou = quad_iou(d.corners_px, t)
            if iou > best:
                best, bid = iou, mid
        if best >= 0.5:
            r, b, ln, c = parse_module_id(bid)
            pairs.append((int(comp), d.logical_rc[0], d.logical_rc[1], r, ln, c, b))
    assert len(pairs) >= 30
    by_comp: dict = {}
    for p in pairs:
        by_comp.setdefault(p[0], []).append(p)
    checked = 0
    for comp, ps in by_comp.items():
        if len(ps) < 2 or len({(p[3], p[6]) for p in ps}) != 1:
            continue  # a component spans one bench of one row
        a = np.array(ps)
        # logical line = true line + const, logical col = true col + const (image left = col 0)
        assert len(set(a[:, 1] - a[:, 4])) == 1
        assert len(set(a[:, 2] - a[:, 5])) == 1
        checked += len(ps)
    assert checked >= 25
    # vertices: module (r, c) has TL at logical vertex (r, c)
    for n, d in enumerate(res.detections.modules):
        tl = res.module_vertices[n, 0]
        assert tuple(res.vertex_rc[tl]) == d.logical_rc


@pytest.mark.slow
def test_presegmentation_mask_drops_the_neighbouring_rows():
    """With a row-area mask (the renderer's truth at 400x225 stands in for the pre-seg U-Net),
    only the inspected (largest, nearest) row is detected."""
    plant, ren, cam, poses, size = _rendered_case("ppb")
    truth_masks = {}

    def mask_fn(img):
        return truth_masks["current"]

    det = EdgeDetector(cam, module_size_m=size, mask_fn=mask_fn)
    rows_seen, tot, ok = set(), 0, 0
    for i in (1, 3):
        img, tr = ren.render_with_truth(poses[i], t_s=0.3 * i, masks=True)
        truth_masks["current"] = cv2.resize(tr.row_mask, (400, 225), interpolation=cv2.INTER_NEAREST)
        res = det.analyze(img)
        assert "preseg" in res.detections.timings_ms
        for d in res.detections.modules:
            best, bid = 0.0, None
            for mid, t in zip(tr.visible_ids, tr.visible_corners_px):
                iou = quad_iou(d.corners_px, t)
                if iou > best:
                    best, bid = iou, mid
            if bid is not None and best >= 0.5:
                rows_seen.add(int(bid.split("-")[0]))
        sel = [k for k, m in enumerate(tr.visible_ids) if m.startswith("1-")]
        iou, _ = match_truth(res.detections, tr.visible_corners_px[sel])
        tot += len(sel)
        ok += int((iou >= 0.5).sum())
    assert rows_seen == {1}
    assert ok / tot >= 0.9


def test_raster_refinement_matches_the_point_refinement():
    img = np.zeros((450, 800), np.uint8)
    for dv in (-2, 2):
        cv2.line(img, (0, 200 + dv), (799, 208 + dv), 255, 1)
    start = eg.line_through(np.array([0.0, 198.5]), np.array([799.0, 207.0]))
    v, u = np.nonzero(img)
    a, _ = eg.refine_lines(start[None], np.column_stack([u, v]), 5.0)
    b, n = eg.refine_lines_raster(start[None], img, 5.0)
    assert n[0] > 1500
    assert eg.hausdorff_line_distance(np.vstack([a, b]), 800, 450)[0, 1] < 0.05
    truth = eg.line_through(np.array([0.0, 200.0]), np.array([799.0, 208.0]))
    assert eg.hausdorff_line_distance(np.vstack([b, truth[None]]), 800, 450)[0, 1] < 0.6


def test_clutter_and_empty_images_do_not_break_the_pipeline():
    """Random texture, stripes and a blank frame: no exception, (almost) nothing detected."""
    rng = np.random.default_rng(9)
    det = EdgeDetector()
    noise = cv2.resize(rng.uniform(0, 255, (135, 240, 3)).astype(np.uint8), (1920, 1080))
    stripes = np.zeros((1080, 1920, 3), np.uint8)
    for k in range(0, 1920, 37):
        cv2.line(stripes, (k, 0), (k + 300, 1079), (255, 255, 255), 3)
    for k in range(0, 1080, 53):
        cv2.line(stripes, (0, k), (1919, k + 40), (200, 200, 200), 2)
    for img in (noise, stripes, np.zeros((1080, 1920, 3), np.uint8), np.full((540, 960, 3), 128, np.uint8)):
        res = det.analyze(img)
        assert res.detections.method == "edge" and res.detections.timings_ms["total"] > 0
        assert len(res.vertices_px) == len(res.vertex_rc) == len(res.vertex_component)
    assert len(det.analyze(noise).detections.modules) <= 3


def test_single_line_border_points_agree_with_the_vectorised_ones():
    rng = np.random.default_rng(5)
    for _ in range(200):
        p, q = rng.uniform([-100, -100], [900, 550], (2, 2))
        l = eg.line_through(p, q)
        a, b, ok = eg.border_points(l[None], 800, 450)
        one = eg.border_points_1(l, 800, 450)
        assert (one is not None) == bool(ok[0])
        if one is not None:
            got = sorted(map(tuple, np.round(one, 9)))
            want = sorted(map(tuple, np.round([a[0], b[0]], 9)))
            assert np.allclose(got, want)


@pytest.mark.slow
def test_full_resolution_masks_are_accepted():
    plant, ren, cam, poses, size = _rendered_case("ppb")
    img, tr = ren.render_with_truth(poses[2], t_s=0.6, masks=True)
    low = cv2.resize(tr.row_mask, (400, 225), interpolation=cv2.INTER_NEAREST)
    a = EdgeDetector(cam, module_size_m=size, mask_fn=lambda im: low).analyze(img)
    b = EdgeDetector(cam, module_size_m=size, mask_fn=lambda im: tr.row_mask).analyze(img)
    assert len(a.detections.modules) >= 20
    assert abs(len(a.detections.modules) - len(b.detections.modules)) <= 2


# --------------------------------------------------------------------------- presets, thermal
def test_presets_and_their_errors():
    th = EdgeParams.preset("thermal")
    assert th.ridge_polarity == "dark" and th.outer_frame_frac == 1.0
    assert EdgeParams.preset("rgb") == EdgeParams()
    assert EdgeParams.preset("thermal", long_weight_min=80).long_weight_min == 80
    with pytest.raises(ConfigError, match="unknown"):
        EdgeParams.preset("infrared")
    with pytest.raises(ConfigError, match="ridge_polarity"):
        EdgeParams(ridge_polarity="grey")
    with pytest.raises(ConfigError, match="not both"):
        EdgeDetector(params=EdgeParams(), preset="thermal")
    assert EdgeDetector(preset="thermal", canny_low=100.0).params.ridge_polarity == "dark"


def test_thermal_preset_on_a_drawn_white_hot_scene():
    """640x512 thermal-like view: warm (bright) cells, cool (dark) frames, ground a little warmer.

    The RGB parameters look for thin *bright* frame bands (here only the ground showing between
    two dark frames); the thermal preset uses every edge and puts the outer corners at the module
    edge (the strong step is cell -> frame, one frame width inside the edge).
    """
    cam = CameraModel(640, 512, 1107.8, 1107.8, 319.5, 255.5, (-0.03, 0.0, 0.0, 0.0, 0.0))
    plant = ppa_plant()
    img, ids, tpx = synthetic_scene(plant, cam, front_view(plant, 20.0, along_m=3.0), seed=2,
                                    cell_gray=(175, 175, 175), frame_gray=(45, 45, 45), ground_gray=60)
    assert len(tpx) >= 12
    rgb = EdgeDetector(cam)
    th = EdgeDetector(cam, preset="thermal")
    for _ in range(2):  # let the adaptive blur settle
        r_rgb, r_th = rgb.analyze(img), th.analyze(img)
    iou_rgb, _ = match_truth(r_rgb.detections, tpx)
    iou, err = match_truth(r_th.detections, tpx)
    ok = iou >= 0.5
    print(f"thermal-like drawn scene: rgb params {(iou_rgb >= 0.5).mean():.2f}, thermal preset {ok.mean():.2f}, "
          f"median corner err {np.median(err[ok]):.2f} px")
    assert ok.mean() >= 0.9 and ok.mean() >= (iou_rgb >= 0.5).mean() + 0.2
    assert np.median(err[ok]) <= 1.0
    assert len(r_th.detections.modules) <= ok.sum() + 1


def test_vectorised_border_points_and_segment_sampling():
    rng = np.random.default_rng(3)
    lines = np.stack([eg.line_through(*rng.uniform([-100, -100], [900, 550], (2, 2))) for _ in range(100)])
    p0, p1, ok = eg.border_points_many(lines, 800, 450)
    for k in range(len(lines)):
        one = eg.border_points_1(lines[k], 800, 450)
        assert (one is not None) == bool(ok[k])
        if one is not None:
            assert np.allclose(sorted(map(tuple, np.round(one, 9))), sorted(map(tuple, np.round([p0[k], p1[k]], 9))))
    idx, pts, start = eg.sample_segments(p0[ok][:5], p1[ok][:5])
    for k in range(5):
        n = int(np.ceil(np.linalg.norm(p1[ok][k] - p0[ok][k]))) + 1
        want = np.linspace(p0[ok][k], p1[ok][k], n)
        assert np.allclose(pts[start[k]:start[k + 1]], want) and (idx[start[k]:start[k + 1]] == k).all()


def test_linkage_cut_gives_the_fcluster_partition():
    from scipy.cluster.hierarchy import fcluster, linkage
    from scipy.spatial.distance import pdist

    rng = np.random.default_rng(4)
    for _ in range(50):
        x = rng.normal(size=(int(rng.integers(2, 40)), 2)) * 5.0
        z = linkage(pdist(x), method="complete")
        t = float(rng.uniform(0.0, 10.0))
        a, b = fcluster(z, t=t, criterion="distance"), eg._cut_linkage(z, len(x), t)
        assert len(set(zip(a, b))) == len(set(a)) == len(set(b))


def test_clutter_filter_drops_texture_speckles_and_keeps_edges_and_sparse_maps():
    from inspector.vision.edge import drop_small_components

    rng = np.random.default_rng(6)
    edge_line = np.zeros((200, 300), np.uint8)
    cv2.line(edge_line, (150, 10), (160, 190), 255, 1)  # a column edge, 180 px
    speckle = np.zeros_like(edge_line)
    for _ in range(400):  # gravel: 2-4 px squiggles
        x, y = int(rng.integers(0, 296)), int(rng.integers(0, 196))
        speckle[y:y + int(rng.integers(1, 3)), x:x + int(rng.integers(2, 4))] = 255
    speckle[:, 140:170] = 0
    cluttered = cv2.bitwise_or(edge_line, speckle)
    out = drop_small_components(cluttered, 10.0, 0.3)
    assert (out[edge_line > 0] > 0).all()  # the edge stays
    assert (out > 0).sum() == (edge_line > 0).sum()  # every speckle is gone
    # a sparse map (few small fragments, e.g. far column edges) is left as it is
    sparse = edge_line.copy()
    sparse[50:52, 20:23] = 255
    assert np.array_equal(drop_small_components(sparse, 10.0, 0.3), sparse)
    assert (drop_small_components(sparse, 10.0, 0.0)[50:52, 20:23] == 0).all()

"""Bench gaps and bench ends on synthetic rendered flights (truth quads -> detections)."""

import numpy as np
import pytest

from tests import scenes
from inspector.camera import project_points
from inspector.vision.anchors import detect_anchors, hist_distance, patch_histogram
from inspector.vision.structure import infer_structure


@pytest.fixture(scope="module")
def world():
    return scenes.make_plant(), scenes.small_camera()


def _frames(plant, cam, start_m, n, direction=1, drop_p=0.03, seed=0, step_m=0.33):
    rng = np.random.default_rng(seed)
    for k, pose in enumerate(scenes.flight_poses(plant, 1, start_m, step_m, n, standoff_m=16, wobble_deg=0.5,
                                                 direction=direction)):
        tf = scenes.truth_frame(plant, cam, pose, gap_rows=(1,))
        img = scenes.render(plant, cam, pose, seed=k)
        dets = scenes.detections_from_truth(tf, rng, noise_px=1.0, drop_p=drop_p, n_false=2, cam=cam)
        yield k, tf, img, detect_anchors(s := infer_structure(dets, cam, (direction, 0.0)), img, cam.width, cam.height), s


@pytest.mark.parametrize("direction,start", [(1, 8.0), (-1, 27.0)])
def test_gap_detection_rate_and_point_accuracy(world, direction, start):
    plant, cam = world
    possible = found = false_gaps = 0
    errs = []
    for k, tf, img, a, s in _frames(plant, cam, start, 30, direction, step_m=0.5):
        pts = np.array([g.point_px for g in a.gaps]).reshape(-1, 2)
        for g in tf.gaps:
            possible += 1
            if len(pts):
                d = np.linalg.norm(pts - [g[3], g[4]], axis=1)
                if d.min() < 8.0:
                    found += 1
                    errs.append(d.min())
        # confirmed gaps of the inspected row (the middle row group) far from every true gap
        # centre (also those whose bench ends are not all fully visible)
        all_true, _ = project_points(cam, tf.pose, np.array([g.center_m for g in plant.bench_gaps(1)]))
        mid = [gi for gi, g in enumerate(s.rows) if abs(np.mean([s.lines[li].offset_px for li in g]) - cam.cy) < 60]
        for g in a.gaps:
            if g.row_group in mid and np.linalg.norm(all_true - g.point_px, axis=1).min() > 8:
                false_gaps += 1
    assert possible >= 40
    assert found / possible >= 0.97, (found, possible)
    assert false_gaps <= 0.05 * possible  # measured 0-2 of ~47 (joints next to the image border)
    assert np.median(errs) < 2.5  # gap centre at mid-height between the facing bench ends [px]


def test_missed_module_is_not_a_gap(world):
    plant, cam = world
    pose = scenes.flight_poses(plant, 1, 12.0, 0.33, 1, standoff_m=16)[0]
    tf = scenes.truth_frame(plant, cam, pose, gap_rows=(1,))
    img = scenes.render(plant, cam, pose)
    rng = np.random.default_rng(0)
    dets, truth = scenes.detections_from_truth(tf, rng, noise_px=0.5, cam=cam, return_truth=True)
    # drop every 4th module of row 1 that is not next to a bench gap
    keep = []
    for d, t in zip(dets, truth):
        m = plant.modules[t] if t >= 0 else None
        if m is not None and m.row == 1 and 2 <= m.col <= 7 and m.col % 4 == 0:
            continue
        keep.append(d)
    s = infer_structure(keep, cam)
    assert sum(c.wide for c in s.gap_candidates) >= 4
    a = detect_anchors(s, img, cam.width, cam.height)
    pts = np.array([g.point_px for g in a.gaps])
    for g in a.gaps:
        assert any(np.hypot(g.point_px[0] - t[3], g.point_px[1] - t[4]) < 8 for t in tf.gaps) or g.row_group != 1
    assert len(pts) >= len(tf.gaps)


def test_bench_end_found_within_3_frames_of_coming_into_view(world):
    plant, cam = world
    first_visible = first_found = None
    start_ids = set(plant.ids[i] for i in plant.bench_end_modules(1)[0])
    for k, tf, img, a, s in _frames(plant, cam, -11.0, 20):
        vis = {plant.ids[i] for i in tf.visible_idx}
        if first_visible is None and start_ids <= vis:
            first_visible = k
        ends = [e for e in a.ends if e.side == "start"
                and abs(np.mean([s.lines[li].offset_px for li in s.rows[e.row_group]]) - cam.cy) < 60]
        if first_found is None and ends:
            first_found = k
    assert first_visible is not None
    assert first_found is not None and first_found - first_visible <= 3


def test_no_bench_end_mid_row(world):
    plant, cam = world
    for k, tf, img, a, s in _frames(plant, cam, 12.0, 6):
        assert a.ends == ()


def test_histogram_distance():
    img = np.zeros((100, 100), np.uint8)
    img[:, 50:] = 200
    h1 = patch_histogram(img, np.array([20.0, 50.0]), np.array([1.0, 0.0]), 10, 10)
    h2 = patch_histogram(img, np.array([80.0, 50.0]), np.array([1.0, 0.0]), 10, 10)
    assert hist_distance(h1, h1) < 1e-6
    assert hist_distance(h1, h2) > 0.99
    assert patch_histogram(img, np.array([2.0, 50.0]), np.array([1.0, 0.0]), 10, 10) is None


def _gap_filler(plant, tf, row, bench_a, line, width_frac, height_frac):
    """A false module box on the ground of a bench gap (issue 10: the thermal U-Net sees the sunlit
    ground of a gap about one module wide as a module): from the facing edge of the last module of
    bench_a to that of the first module of bench_a + 1 on one line, `width_frac` of that span wide and
    `height_frac` of a module high, top-aligned with the modules."""
    ia = plant.bench(row, bench_a).grid[line, -1]
    ib = plant.bench(row, bench_a + 1).grid[line, 0]
    pos = {int(i): k for k, i in enumerate(tf.visible_idx)}
    qa, qb = tf.visible_px[pos[int(ia)]], tf.visible_px[pos[int(ib)]]  # TL, TR, BR, BL
    tl, bl = qa[1], qa[2]  # a's right edge
    tr, br = qb[0], qb[3]  # b's left edge
    mid_t, mid_b = 0.5 * (tl + tr), 0.5 * (bl + br)
    half = 0.5 * width_frac * (tr - tl)
    top_l, top_r = mid_t - half, mid_t + half
    down = height_frac * (mid_b - mid_t)
    return scenes.detection_from_polygon(np.array([top_l, top_r, top_r + down, top_l + down]), 0.97)


@pytest.mark.parametrize("width_frac,height_frac,rule", [(0.9, 0.8, "shape"), (0.95, 1.0, "gap_filler")])
def test_module_box_on_the_ground_of_a_gap_does_not_hide_the_gap(width_frac, height_frac, rule):
    """A false box filling one line's bench gap made that line a run of joints, which contradicted
    (and so dropped) the gap the other line shows. A box lower than the modules differs from its
    line neighbours in aspect ("shape"); a full-height one standing over the other line's gap is
    wider than they are ("gap_filler"). The structure drops it and the gap is confirmed at the
    true point; without the two rules (the state before issue 10's fix) it is never found."""
    from dataclasses import replace

    from inspector.vision.structure import StructureParams

    plant = scenes.make_plant(bench_gap_m=1.2)  # a gap about one module wide (ppa2-thermal)
    cam = scenes.small_camera()
    configs = {"none": dict(shape_tol=None, filler_tol=None), "shape only": dict(filler_tol=None), "both": {}}
    found = dict.fromkeys(configs, 0)
    n = 0
    for k, pose in enumerate(scenes.flight_poses(plant, 1, 9.2, 0.3, 6, standoff_m=16)):
        tf = scenes.truth_frame(plant, cam, pose, gap_rows=(1,))
        g = [x for x in tf.gaps if x[1] == 0]
        assert g, "the gap between bench 0 and 1 of row 1 must be in view"
        img = scenes.render(plant, cam, pose, seed=k)
        dets = scenes.detections_from_truth(tf, np.random.default_rng(k), noise_px=0.5, cam=cam)
        dets.append(_gap_filler(plant, tf, 1, 0, 1, width_frac, height_frac))
        n += 1
        for name, kw in configs.items():
            s = infer_structure(dets, cam, params=replace(StructureParams(), **kw))
            a = detect_anchors(s, img, cam.width, cam.height)
            pts = np.array([p.point_px for p in a.gaps]).reshape(-1, 2)
            if len(pts) and np.linalg.norm(pts - [g[0][3], g[0][4]], axis=1).min() < 8.0:
                found[name] += 1
            if name == "both":
                assert s.dropped[rule] == 1 and s.dropped["shape"] + s.dropped["gap_filler"] == 1
    assert found["none"] == 0  # the failure of issue 10: the filled line contradicts the gap
    assert found["shape only"] == (n if rule == "shape" else 0)
    assert found["both"] == n


def test_gap_fillers_keeps_a_module_over_a_missed_detection():
    from inspector.vision.structure import gap_fillers

    w = np.array([40.0, 40, 40, 48, 40, 40])  # member 3 is 20 % wider than its neighbours
    t = np.arange(6) * 41.0
    other_t = np.array([0.0, 41, 82, 164, 205])  # the adjacent line: a wide spacing 82 -> 164
    other_w = np.full(5, 40.0)
    kinds = ["joint", "joint", "wide", "joint"]
    assert gap_fillers(w, t, other_t, other_w, kinds, 0.12).tolist() == [False, False, False, True, False, False]
    # the same member at its module width stands over a missed detection: kept
    assert not gap_fillers(np.full(6, 40.0), t, other_t, other_w, kinds, 0.12).any()
    # a wider member over joints of the adjacent line is not a gap filler
    assert not gap_fillers(w, t, np.arange(6) * 41.0, np.full(6, 40.0), ["joint"] * 5, 0.12).any()


def test_shape_outliers_flags_the_box_unlike_its_neighbours():
    from inspector.vision.structure import shape_outliers

    asp = np.array([0.52, 0.51, 0.50, 0.70, 0.49, 0.48, 0.47])  # slow perspective trend, one outlier
    assert shape_outliers(asp, 0.25).tolist() == [False, False, False, True, False, False, False]
    assert not shape_outliers(asp[[0, 1, 2, 4, 5, 6]], 0.25).any()
    assert not shape_outliers(np.array([0.5, 0.9]), 0.25).any()  # too short to judge


@pytest.mark.parametrize("beyond", [True, False])
def test_gap_seen_across_counts_a_border_cut_module_beyond_the_gap(beyond):
    """A far row's top line climbs out of the image: its module beyond the gap is cut by the border
    (dropped by the structure's border filter, kept in `raw`). The line is seen up to the gap and
    beyond it, so the gap is seen across (issue 10, ppa2-thermal's neighbouring row); without a
    module beyond the gap the line may simply end there, and it is not."""
    from inspector.types import ModuleDetection
    from inspector.vision.anchors import detect_gaps, gap_seen_across

    cam = scenes.small_camera()
    w, h, pitch, gap = 40.0, 70.0, 42.0, 30.0

    def box(x, y):
        y0, y1 = max(y - h / 2, 0.0), y + h / 2  # a detector's box is clipped at the border
        c = np.array([[x - w / 2, y0], [x + w / 2, y0], [x + w / 2, y1], [x - w / 2, y1]])
        return ModuleDetection(c, (float(x), float(0.5 * (y0 + y1))), (w, y1 - y0), 0.0, 0.95)

    xs = [100 + pitch * i for i in range(5)] + [100 + pitch * 4 + pitch + gap + pitch * j for j in range(5)]
    dets = [box(x, 125 - 0.1 * (x - 100)) for x in xs]  # bottom line: the gap between members 4 and 5
    top = [box(x, 53 - 0.1 * (x - 100)) for x in xs[:5]]  # inside the image up to the gap
    assert all(np.asarray(d.corners_px)[:, 1].min() >= 1 for d in top)
    cut = box(xs[5], 53 - 0.1 * (xs[5] - 100))
    assert np.asarray(cut.corners_px)[:, 1].min() == 0.0  # touches the border
    dets += top + ([cut] if beyond else [])
    s = infer_structure(dets, cam)
    assert len(s.rows) == 1 and len(s.rows[0]) == 2 and s.dropped["border"] == int(beyond)
    gaps = detect_gaps(s, None)
    assert len(gaps) == 1
    assert gap_seen_across(s, gaps[0]) is beyond

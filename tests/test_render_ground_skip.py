"""Renderer work skipping: the ground is only computed where the benches leave it visible, and
per-frame buffers are reused; neither may change a frame."""

from __future__ import annotations

import numpy as np
import pytest

from inspector.camera import h20t_wide_1080p, look_at
from inspector.plant import LayoutSpec, generate_layout
from sitl.render import Renderer
from sitl.world import Appearance, Lighting, World


@pytest.fixture(scope="module")
def scene():
    spec = LayoutSpec(benches_cols=((12, 12), (12, 12), (12, 12)), lines_per_bench=2, row_pitch_m=7.0,
                      type_pattern=("light", "dark"))
    plant = generate_layout(spec, "skip-test", (14.0, 50.0, 300.0))
    world = World.random(plant, 3, appearance=Appearance(ground_kind="grass", ground_seed=4),
                         lighting=Lighting.from_sun_angles(160.0, 40.0))
    cam = h20t_wide_1080p()
    c = plant.centers_m.mean(axis=0)
    # oblique views whose benches cross the canvas borders, plus one looking past the plant
    poses = [look_at(c + np.array([dx, -14.0, 11.0]), c + np.array([dx * 0.5, 0.0, 0.0])) for dx in (-9.0, 0.0, 7.0)]
    poses.append(look_at(c + np.array([40.0, -30.0, 12.0]), c + np.array([80.0, -10.0, 0.0])))
    return plant, world, cam, poses


def test_ground_outside_the_benches_equals_the_full_ground(scene):
    plant, world, cam, poses = scene
    ren = Renderer(world, cam, seed=2)
    for pose in poses:
        order, quads = ren._visible_chunks(pose)
        full = np.empty_like(ren._canvas)
        ren._half[:] = 17
        ren._draw_ground(pose, full)  # every half-canvas pixel, full upscale
        part = np.full_like(ren._canvas, 231)
        ren._half[:] = 201
        ren._draw_ground(pose, part, order, quads)
        if order:
            assert not np.array_equal(full, part)  # some ground was skipped under the benches
        ren._draw_benches(pose, full, order, quads)
        ren._draw_benches(pose, part, order, quads)
        assert np.array_equal(full, part)


def test_frames_do_not_depend_on_the_previous_frame(scene):
    plant, world, cam, poses = scene
    fresh = {k: Renderer(world, cam, seed=2).render(poses[k], t_s=0.5) for k in (0, 1)}
    ren = Renderer(world, cam, seed=2)
    for k in (1, 2, 0, 3, 1):  # reuse the buffers after other views
        if k not in fresh:
            ren.render(poses[k], t_s=0.5)
            continue
        assert np.array_equal(ren.render(poses[k], t_s=0.5), fresh[k]), k
    img, truth = ren.render_with_truth(poses[1], t_s=0.5)
    assert np.array_equal(img, fresh[1]) and len(truth.visible_ids) > 10


def test_bench_warp_bands_cover_the_quad_outline():
    """The bench warps only fill `quad_bands`; every pixel the quad's outline rasterises (the
    copy-in mask) must lie in a band, and the bands must stay inside the box."""
    import cv2

    from sitl.render import quad_bands

    rng = np.random.default_rng(7)
    for k in range(300):
        c = rng.uniform(-50.0, 500.0, 2)
        if k % 3 == 0:  # a trapezoid with horizontal (or, transposed, vertical) edges
            top, bot = rng.uniform(5.0, 200.0, 2)
            h, dx = rng.uniform(3.0, 200.0), rng.uniform(-50.0, 50.0)
            q = c + np.array([[-top, 0.0], [top, 0.0], [bot + dx, h], [-bot + dx, h]])
            if k % 2:
                q = c + (q - c)[:, ::-1]
        else:  # points on an ellipse in angular order: convex
            ang = np.sort(rng.uniform(0.0, 2 * np.pi, 4))
            ax, ay, rot = rng.uniform(3.0, 300.0), rng.uniform(3.0, 300.0), rng.uniform(0.0, np.pi)
            e = np.stack([ax * np.cos(ang), ay * np.sin(ang)], 1)
            q = c + e @ np.array([[np.cos(rot), np.sin(rot)], [-np.sin(rot), np.cos(rot)]])
        x0, y0 = max(int(np.floor(q[:, 0].min())), 0), max(int(np.floor(q[:, 1].min())), 0)
        x1, y1 = min(int(np.ceil(q[:, 0].max())) + 1, 600), min(int(np.ceil(q[:, 1].max())) + 1, 400)
        if x1 <= x0 or y1 <= y0:
            continue
        mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
        pts = (np.round(q * 16).astype(np.int32) - (16 * x0, 16 * y0)).astype(np.int32)
        cv2.fillConvexPoly(mask, pts, 255, lineType=cv2.LINE_8, shift=4)
        covered = np.zeros_like(mask)
        for bx0, by0, bx1, by1 in quad_bands(q, x0, y0, x1, y1, 48, 2.0):
            assert x0 <= bx0 < bx1 <= x1 and y0 <= by0 < by1 <= y1
            covered[by0 - y0:by1 - y0, bx0 - x0:bx1 - x0] = 255
        assert not np.any((mask > 0) & (covered == 0)), k


def _quad_bands_reference(quad_px, x0, y0, x1, y1, band_px, margin_px):
    """The straightforward per-band, per-edge clipping `quad_bands` must reproduce box for box."""
    import math

    q = [(float(u), float(v)) for u, v in np.asarray(quad_px, float)]
    rows = (x1 - x0) >= (y1 - y0)
    if not rows:
        q = [(v, u) for u, v in q]
        x0, y0, x1, y1 = y0, x0, y1, x1
    edges = [(q[i], q[(i + 1) % 4]) for i in range(4)]
    out = []
    for start in range(y0, y1, band_px):
        end = min(start + band_px, y1)
        lo, hi = start - margin_px, end - 1 + margin_px
        xmin, xmax = math.inf, -math.inf
        for (ax, ay), (bx, by) in edges:
            dy = by - ay
            if abs(dy) < 1e-9:
                if not (lo <= ay <= hi):
                    continue
                t0, t1 = 0.0, 1.0
            else:
                ta, tb = (lo - ay) / dy, (hi - ay) / dy
                tmin, tmax = min(ta, tb), max(ta, tb)
                if tmax < 0.0 or tmin > 1.0:
                    continue
                t0, t1 = min(max(tmin, 0.0), 1.0), min(max(tmax, 0.0), 1.0)
            xa, xb = ax + t0 * (bx - ax), ax + t1 * (bx - ax)
            xmin, xmax = min(xmin, xa, xb), max(xmax, xa, xb)
        if xmax < xmin:
            continue
        bx0 = max(math.floor(xmin - margin_px), x0)
        bx1 = min(math.ceil(xmax + margin_px) + 1, x1)
        if bx1 > bx0:
            out.append((bx0, start, bx1, end) if rows else (start, bx0, end, bx1))
    return out


def test_quad_bands_match_the_plain_clipping():
    """`quad_bands` skips edges outside a band before clipping them; the boxes (and so the
    frames) must equal those of clipping every edge, also for integer vertices lying exactly on
    band boundaries, horizontal/vertical edges and thin quads."""
    from sitl.render import quad_bands

    rng = np.random.default_rng(11)
    n_boxes = 0
    for k in range(1500):
        c = rng.uniform(-80.0, 600.0, 2)
        if k % 4 == 0:
            top, bot = rng.uniform(0.5, 250.0, 2)
            h, dx = rng.uniform(0.5, 250.0), rng.uniform(-60.0, 60.0)
            q = c + np.array([[-top, 0.0], [top, 0.0], [bot + dx, h], [-bot + dx, h]])
            if k % 8 == 4:
                q = c + (q - c)[:, ::-1]
            if k % 16 == 0:
                q = np.round(q)
        else:
            ang = np.sort(rng.uniform(0.0, 2 * np.pi, 4))
            ax, ay, rot = rng.uniform(0.5, 400.0, 3)
            e = np.stack([ax * np.cos(ang), ay * np.sin(ang)], 1)
            q = c + e @ np.array([[np.cos(rot), np.sin(rot)], [-np.sin(rot), np.cos(rot)]])
        x0, y0 = max(int(np.floor(q[:, 0].min())), 0), max(int(np.floor(q[:, 1].min())), 0)
        x1, y1 = min(int(np.ceil(q[:, 0].max())) + 1, 700), min(int(np.ceil(q[:, 1].max())) + 1, 450)
        if x1 <= x0 or y1 <= y0:
            continue
        for band, margin in ((48, 2.0), (16, 0.0), (7, 3.5), (48, 0.5)):
            ref = _quad_bands_reference(q, x0, y0, x1, y1, band, margin)
            assert quad_bands(q, x0, y0, x1, y1, band, margin) == ref, (k, band, margin)
            n_boxes += len(ref)
    assert n_boxes > 10000  # compared real band lists, not only empty ones

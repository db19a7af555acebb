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

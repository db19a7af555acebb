"""Renderer: geometric exactness (projected truth corners vs rendered edges), truth visibility,
occlusion, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from inspector.camera import h20t_wide_1080p, inside_image, look_at, project_points
from inspector.plant import LayoutSpec, generate_layout
from sitl.render import Renderer
from sitl.world import Appearance, Lighting, World


@pytest.fixture(scope="module")
def scene():
    spec = LayoutSpec(benches_cols=((12, 12), (12, 12), (12, 12)), lines_per_bench=2, row_pitch_m=7.0,
                      type_pattern=("light", "dark"))
    plant = generate_layout(spec, "render-test", (14.0, 50.0, 300.0))
    world = World.random(plant, 3, appearance=Appearance(ground_kind="soil", ground_seed=2),
                         lighting=Lighting.from_sun_angles(170.0, 50.0))
    cam = h20t_wide_1080p()
    return plant, world, cam, Renderer(world, cam, seed=5)


def _oblique_pose(plant, row, along_m, dist_m, el_deg=45.0, yaw_off_deg=-25.0):
    b0 = plant.benches(row)[0]
    n = plant.row_normal(row)
    ax = plant.row_axis(row)
    target = b0.left_end_m + ax * along_m
    face = np.array([n[0], n[1], 0.0])
    face /= np.linalg.norm(face)
    el, yo = np.radians(el_deg), np.radians(yaw_off_deg)
    d = np.cos(el) * (np.cos(yo) * face + np.sin(yo) * ax) + np.array([0.0, 0.0, np.sin(el)])
    return look_at(target + dist_m * d, target)


def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - u0, v - v0
    a = img[v0, u0] * (1 - fu) + img[v0, u0 + 1] * fu
    b = img[v0 + 1, u0] * (1 - fu) + img[v0 + 1, u0 + 1] * fu
    return a * (1 - fv) + b * fv


def test_projected_corners_match_rendered_edges_within_1px(scene):
    """Locate the bright-frame/dark-outside transition across every module edge of a close frame
    (distortion on, edges spread to the image corners) and compare with the projected edge."""
    plant, world, cam, ren = scene
    assert any(cam.dist), "the test must exercise lens distortion"
    pose = _oblique_pose(plant, 1, 6.0, 8.0)
    img = ren.render(pose, noise=False, glare=False)
    gray = img.astype(np.float64).mean(axis=2)
    truth = ren.render_truth(pose)
    assert len(truth.visible_ids) >= 15
    errs, radii = [], []
    offs = np.arange(-3.0, 3.0001, 0.05)  # negative = outside the module
    for i in truth.visible_idx:
        c3 = plant.corners_m[i]
        centre_px, _ = project_points(cam, pose, c3.mean(axis=0)[None])
        for k in range(4):
            a, b = c3[k], c3[(k + 1) % 4]
            pts = np.array([0.5 * (a + b), 0.49 * a + 0.51 * b, 0.51 * a + 0.49 * b])
            px, _ = project_points(cam, pose, pts)
            tan = px[1] - px[2]
            tan /= np.linalg.norm(tan)
            nrm = np.array([-tan[1], tan[0]])
            if nrm @ (centre_px[0] - px[0]) < 0:
                nrm = -nrm  # point inwards
            line = px[0][None, :] + offs[:, None] * nrm[None, :]
            if not inside_image(cam, line, 2.0).all():
                continue
            prof = _bilinear(gray, line[:, 0], line[:, 1])
            inside, outside = prof[offs > 1.5].mean(), prof[offs < -1.5].mean()
            if inside - outside < 40.0:  # low contrast (e.g. a bright ground) - not measurable
                continue
            grad = np.gradient(np.convolve(prof, np.ones(5) / 5, mode="same"))
            sel = np.abs(offs) <= 2.0
            s_star = offs[sel][np.argmax(grad[sel])]
            errs.append(abs(s_star))
            radii.append(np.hypot(*(px[0] - (cam.cx, cam.cy))))
    errs, radii = np.array(errs), np.array(radii)
    print(f"edges={errs.size} median={np.median(errs):.3f} p95={np.percentile(errs, 95):.3f} max={errs.max():.3f} px")
    assert errs.size >= 60, f"only {errs.size} measurable edges"
    assert (radii > 800).sum() >= 5, "no edges measured in the strongly distorted image corners"
    assert np.median(errs) <= 0.3, f"median edge offset {np.median(errs):.2f} px"
    assert np.percentile(errs, 95) <= 0.7, f"p95 edge offset {np.percentile(errs, 95):.2f} px"
    assert errs.max() <= 1.0, f"max edge offset {errs.max():.2f} px"


def test_visible_modules_agree_with_projection(scene):
    plant, world, cam, ren = scene
    pose = _oblique_pose(plant, 1, 10.0, 12.0)
    truth = ren.render_truth(pose)
    assert len(truth.visible_ids) > 20
    px, depth = project_points(cam, pose, plant.corners_m[truth.visible_idx].reshape(-1, 3))
    np.testing.assert_allclose(truth.visible_corners_px.reshape(-1, 2), px, atol=1e-9)
    assert (depth > 0).all() and inside_image(cam, px).all()
    # every module fully inside and unoccluded is listed; border-crossing ones are not
    in_frustum = set(plant.modules_in_frustum(cam, pose).tolist())
    vis = set(truth.visible_idx.tolist())
    assert vis <= in_frustum
    for i in range(len(plant)):
        p, z = project_points(cam, pose, plant.corners_m[i])
        fully = (z > 0).all() and inside_image(cam, p).all()
        if not fully:
            assert i not in vis
    # this oblique view has no occluder between the camera and its rows: all frustum modules count
    assert vis == in_frustum


def test_occluded_modules_are_excluded(scene):
    """A low camera behind row 0 looking across the rows: row 1 hides the lower parts of row 2."""
    plant, world, cam, ren = scene
    b = plant.bench(2, 0)
    target = b.center_m
    n = plant.row_normal(0)
    face = np.array([n[0], n[1], 0.0]) / np.linalg.norm(n[:2])
    cam_pos = target + face * 24.0 + np.array([0.0, 0.0, 1.2])
    pose = look_at(cam_pos, target)
    truth = ren.render_truth(pose, masks=True)
    in_frustum = plant.modules_in_frustum(cam, pose)
    occluded = sorted(set(in_frustum.tolist()) - set(truth.visible_idx.tolist()))
    assert occluded, "expected some occluded modules"
    # occluded modules are not the front-most ones, and their instance pixels are partly hidden
    rows = {plant.modules[i].row for i in occluded}
    assert 0 not in rows
    counts = np.bincount(truth.instance_mask.ravel(), minlength=len(plant) + 1)
    for i in occluded[:10]:
        px, _ = project_points(cam, pose, plant.corners_m[i])
        x, y = px[:, 0], px[:, 1]
        area = 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))
        assert counts[i + 1] < 0.97 * area
    # and the visible ones are almost completely present in the instance mask
    for i in truth.visible_idx[:20]:
        px, _ = project_points(cam, pose, plant.corners_m[i])
        x, y = px[:, 0], px[:, 1]
        area = 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))
        assert counts[i + 1] > 0.8 * area


def test_gaps_truth(scene):
    plant, world, cam, ren = scene
    pose = _oblique_pose(plant, 1, 10.0, 14.0)
    truth = ren.render_truth(pose)
    assert truth.gaps, "the gap of row 1 should be in view"
    for g in truth.gaps:
        gap = [x for x in plant.bench_gaps(g.row) if x.bench_a == g.bench_a][0]
        px, _ = project_points(cam, pose, gap.center_m[None])
        assert np.allclose(px[0], (g.u_px, g.v_px))
        for i in plant.bench(g.row, g.bench_a).grid[:, -1]:
            assert i in truth.visible_idx


def test_same_seed_same_frame_different_seed_differs(scene):
    plant, world, cam, ren = scene
    pose = _oblique_pose(plant, 1, 8.0, 12.0)
    a = ren.render(pose, t_s=1.0)
    b = Renderer(world, cam, seed=5).render(pose, t_s=1.0)
    c = Renderer(world, cam, seed=6).render(pose, t_s=1.0)
    d = ren.render(pose, t_s=1.5)
    assert a.shape == (cam.height, cam.width, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert not np.array_equal(a, d)
    # noise is small: the noiseless frame is close to the noisy one
    clean = ren.render(pose, noise=False)
    assert abs(float(a.astype(float).mean() - clean.astype(float).mean())) < 1.0


def test_exposure_blur_and_glare_change_the_image(scene):
    plant, world, cam, ren = scene
    pose = _oblique_pose(plant, 1, 8.0, 12.0)
    base = ren.render(pose, noise=False, glare=False).astype(float)
    bright = ren.render(pose, noise=False, glare=False, exposure=1.3).astype(float)
    assert bright.mean() > 1.15 * base.mean()
    blurred = ren.render(pose, noise=False, glare=False, motion_blur_px=(8.0, 0.0)).astype(float)
    gx = lambda im: np.abs(np.diff(im.mean(axis=2), axis=1)).mean()
    assert gx(blurred) < 0.8 * gx(base)


def test_glare_appears_at_the_specular_direction():
    spec = LayoutSpec(benches_cols=((20,),), lines_per_bench=2, type_pattern=("dark",))
    plant = generate_layout(spec, "glare", (14.0, 50.0, 300.0))
    light = Lighting.from_sun_angles(180.0, 40.0, glare_strength=200.0, glare_sigma_deg=2.0)
    world = World(plant, Appearance(ground_kind="gravel"), light)
    cam = h20t_wide_1080p()
    ren = Renderer(world, cam, seed=0)
    n = plant.row_normal(0)
    s = light.sun
    r = 2 * (n @ s) * n - s
    target = plant.bench(0, 0).center_m
    pose = look_at(target + 14.0 * r, target)  # the camera sits exactly in the reflected sun ray
    with_glare = ren.render(pose, noise=False).astype(float).mean(axis=2)
    without = ren.render(pose, noise=False, glare=False).astype(float).mean(axis=2)
    diff = with_glare - without
    assert diff.max() > 120
    v, u = np.unravel_index(np.argmax(diff), diff.shape)
    px, _ = project_points(cam, pose, target[None])
    assert np.hypot(u - px[0, 0], v - px[0, 1]) < 40  # the blob is centred on the mirror point

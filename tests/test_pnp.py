"""EPnP on synthetic plant correspondences: exactness, noise behaviour, degenerate inputs."""

import numpy as np
import pytest

from inspector.camera import h20t_wide_1080p, look_at, project_points
from inspector.estimation.pnp import estimate_pose, so3_exp, so3_log
from inspector.plant import LayoutSpec, generate_layout
from inspector.types import rotation_angle_deg

ORIGIN = (14.0, 50.0, 300.0)


def two_row_plant(terrain_m: float = 0.0):
    return generate_layout(LayoutSpec(benches_cols=((26, 26, 25), (26, 26, 25)), terrain_amplitude_m=terrain_m,
                                      terrain_wavelength_m=40.0), "t", ORIGIN)


def row_view(plant, along_m: float = 0.0, standoff_m: float = 12.0, height_m: float = 6.0, row: int = 0):
    """A camera in front of `row` looking at the point `along_m` metres along the row."""
    idx = plant.row_modules(row)
    first = plant.centers_m[idx[0]]
    axis = plant.row_axis(row)
    normal = plant.row_normal(row)
    target = first + axis * along_m
    flat_n = np.array([normal[0], normal[1], 0.0])
    flat_n /= np.linalg.norm(flat_n)
    cam_m = target + flat_n * standoff_m + np.array([0.0, 0.0, height_m])
    return look_at(cam_m, target)


def visible(plant, cam, pose, row=None):
    idx = plant.modules_in_frustum(cam, pose, margin_px=2.0)
    if row is not None:
        idx = idx[plant.rows_of[idx] == row]
    return idx


def test_epnp_recovers_pose_from_exact_centres_of_two_rows():
    plant, cam = two_row_plant(), h20t_wide_1080p()
    pose_true = row_view(plant, along_m=15.0, standoff_m=14.0, height_m=8.0)
    idx = visible(plant, cam, pose_true)
    assert len(set(plant.rows_of[idx])) == 2  # non-coplanar: both rows in view
    px, _ = project_points(cam, pose_true, plant.centers_m[idx])
    res = estimate_pose(px, plant.centers_m[idx], cam)
    assert res.ok and res.method == "epnp"
    assert np.linalg.norm(res.pose.position_m - pose_true.position_m) < 1e-6
    assert rotation_angle_deg(res.pose.r_world_from_cam, pose_true.r_world_from_cam) < 1e-5
    assert res.eps_r_px < 1e-4 and res.n_points == len(idx)


def test_exact_corners_of_one_planar_bench_recovered():
    # coplanar points: OpenCV's EPnP alone is metres off here; the IPPE fallback must win
    plant, cam = two_row_plant(), h20t_wide_1080p()
    pose_true = row_view(plant, along_m=5.0, standoff_m=10.0)
    idx = visible(plant, cam, pose_true, row=0)
    idx = idx[plant.benches_of[idx] == 0]
    world = plant.corners_m[idx].reshape(-1, 3)
    px, _ = project_points(cam, pose_true, world)
    res = estimate_pose(px, world, cam)
    assert res.ok
    assert np.linalg.norm(res.pose.position_m - pose_true.position_m) < 1e-6


def test_error_grows_linearly_with_pixel_noise_and_matches_covariance():
    plant, cam = two_row_plant(terrain_m=0.5), h20t_wide_1080p()
    pose_true = row_view(plant, along_m=20.0, standoff_m=12.0)
    idx = visible(plant, cam, pose_true, row=0)
    world = plant.centers_m[idx]
    px0, _ = project_points(cam, pose_true, world)
    rng = np.random.default_rng(1)
    mean_err, mean_pred = [], []
    for sigma in (0.5, 1.0, 2.0, 4.0):
        errs, preds = [], []
        for _ in range(25):
            res = estimate_pose(px0 + rng.normal(0.0, sigma, px0.shape), world, cam, min_sigma_px=0.0)
            assert res.ok
            errs.append(np.sum((res.pose.position_m - pose_true.position_m) ** 2))
            preds.append(np.trace(res.position_cov_m2))
        mean_err.append(np.sqrt(np.mean(errs)))
        mean_pred.append(np.sqrt(np.mean(preds)))
        # eps_r estimates the pixel noise: RMS of 2D residuals ~ sigma*sqrt(2*(N-3)/N)
        assert 0.8 * sigma < res.eps_r_px < 2.0 * sigma
    mean_err, mean_pred = np.array(mean_err), np.array(mean_pred)
    assert np.all(np.diff(mean_err) > 0)
    ratios = mean_err[1:] / mean_err[:-1]  # doubling the noise roughly doubles the error
    assert np.all((ratios > 1.4) & (ratios < 2.8)), ratios
    # first-order covariance predicts the RMS position error within a factor 2
    assert np.all((mean_err / mean_pred > 0.5) & (mean_err / mean_pred < 2.0)), (mean_err, mean_pred)


def test_degenerate_inputs_refused_with_reason():
    plant, cam = two_row_plant(), h20t_wide_1080p()
    pose_true = row_view(plant, along_m=10.0)
    idx = visible(plant, cam, pose_true, row=0)
    one_line = idx[(plant.lines_of[idx] == 0) & (plant.benches_of[idx] == 0)]
    px, _ = project_points(cam, pose_true, plant.centers_m[one_line])
    res = estimate_pose(px, plant.centers_m[one_line], cam)
    assert not res.ok and "collinear" in res.reason and res.pose is None
    # corners of the same single line are fine
    world = plant.corners_m[one_line].reshape(-1, 3)
    pxc, _ = project_points(cam, pose_true, world)
    res = estimate_pose(pxc, world, cam)
    assert res.ok and np.linalg.norm(res.pose.position_m - pose_true.position_m) < 1e-5
    res = estimate_pose(px[:3], plant.centers_m[one_line][:3], cam)
    assert not res.ok and "too few" in res.reason
    bad = px.copy()
    bad[0, 0] = np.nan
    res = estimate_pose(bad, plant.centers_m[one_line], cam)
    assert not res.ok and "non-finite" in res.reason
    with pytest.raises(ValueError):
        estimate_pose(px, plant.centers_m[one_line][:-1], cam)


@pytest.mark.parametrize("kind", ["lm", "vvs"])
def test_refinement_does_not_increase_reprojection_error(kind):
    plant, cam = two_row_plant(terrain_m=0.5), h20t_wide_1080p()
    pose_true = row_view(plant, along_m=30.0)
    idx = visible(plant, cam, pose_true, row=0)
    world = plant.centers_m[idx]
    px, _ = project_points(cam, pose_true, world)
    px = px + np.random.default_rng(2).normal(0.0, 2.0, px.shape)
    plain = estimate_pose(px, world, cam)
    refined = estimate_pose(px, world, cam, refine=kind)
    assert refined.ok and refined.method.endswith(kind)
    assert refined.eps_r_px <= plain.eps_r_px + 1e-9


def test_so3_log_exp_round_trip_including_near_pi():
    rng = np.random.default_rng(3)
    for th in (0.0, 1e-9, 0.3, 2.0, np.pi - 1e-6):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        w = th * axis
        r = so3_exp(w)
        assert np.allclose(so3_exp(so3_log(r)), r, atol=1e-6)


def test_outlier_rejection_survives_wrong_associations():
    plant, cam = two_row_plant(terrain_m=0.5), h20t_wide_1080p()
    pose_true = row_view(plant, along_m=25.0)
    idx = visible(plant, cam, pose_true, row=0)
    world = plant.centers_m[idx]
    px, _ = project_points(cam, pose_true, world)
    rng = np.random.default_rng(4)
    px = px + rng.normal(0.0, 0.5, px.shape)
    bad = rng.choice(len(px), size=3, replace=False)
    px[bad] += np.array([60.0, 0.0])  # off by about one module column
    plain = estimate_pose(px, world, cam)
    robust = estimate_pose(px, world, cam, reject_outliers=True)
    assert robust.ok and not robust.inliers[bad].any() and robust.inliers.sum() == len(px) - 3
    assert np.linalg.norm(robust.pose.position_m - pose_true.position_m) < 0.1
    assert robust.eps_r_px < 1.0 < plain.eps_r_px
    assert robust.n_points == len(px) - 3 and robust.residuals_px.shape == (len(px),)


def _rect_centres(cam, pose, corners_m):
    """What a CNN detector reports for a perfectly segmented module: its min-area-rectangle centre."""
    import cv2

    quads, _ = project_points(cam, pose, corners_m.reshape(-1, 3))
    return np.array([cv2.minAreaRect(q.astype(np.float32))[0] for q in quads.reshape(-1, 4, 2)], float)


@pytest.mark.parametrize("standoff_m,height_m", [(12.0, 6.0), (12.0, 9.0), (10.0, 8.0)])
def test_rect_centres_bias_pnp_and_one_correction_removes_it(standoff_m, height_m):
    from inspector.estimation.pnp import rect_centre_offsets_px

    plant, cam = two_row_plant(), h20t_wide_1080p()
    pose_true = row_view(plant, along_m=8.0, standoff_m=standoff_m, height_m=height_m)
    idx = visible(plant, cam, pose_true, row=0)
    corners, centres = plant.corners_m[idx], plant.centers_m[idx]
    rect = _rect_centres(cam, pose_true, corners)
    # the offsets at the true pose are exactly what separates the rectangle centres from the centres' images
    exact, _ = project_points(cam, pose_true, centres)
    offsets = rect_centre_offsets_px(cam, pose_true, corners)
    np.testing.assert_allclose(rect - offsets, exact, atol=1e-3)
    assert np.abs(offsets).max() > 1.5  # oblique view: px-sized, growing towards the near modules
    first = estimate_pose(rect, centres, cam)
    err0 = np.linalg.norm(first.pose.position_m - pose_true.position_m)
    assert err0 > 0.04  # 5-11 cm of range error from exact detections
    fixed = estimate_pose(rect - rect_centre_offsets_px(cam, first.pose, corners), centres, cam)
    assert np.linalg.norm(fixed.pose.position_m - pose_true.position_m) < 0.05 * err0


def test_rect_centre_offsets_vanish_head_on_and_behind_the_camera():
    from inspector.camera import look_at
    from inspector.estimation.pnp import rect_centre_offsets_px

    plant, cam = two_row_plant(), h20t_wide_1080p()
    i = int(plant.row_modules(0)[5])
    c, n = plant.centers_m[i], plant.module(plant.ids[i]).normal
    head_on = look_at(c + 12.0 * n, c)
    assert np.abs(rect_centre_offsets_px(cam, head_on, plant.corners_m[[i]])).max() < 0.05
    behind = look_at(c + 12.0 * n, c + 24.0 * n)  # looking away: the module is behind the camera
    assert not rect_centre_offsets_px(cam, behind, plant.corners_m[[i]]).any()


def _up_in_camera(pose, tilt_err_deg: float = 0.0):
    """World up in camera axes as an IMU/gimbal would measure it, tilted by `tilt_err_deg` about the camera x."""
    up = pose.r_world_from_cam.T @ np.array([0.0, 0.0, 1.0])
    return so3_exp(np.radians([tilt_err_deg, 0.0, 0.0])) @ up


def test_tilt_prior_keeps_an_exact_pose_and_tightens_a_noisy_one():
    from inspector.estimation.pnp import refine_with_tilt_prior, tilt_error_deg

    plant, cam = two_row_plant(), h20t_wide_1080p()
    pose_true = row_view(plant, along_m=8.0, standoff_m=12.0, height_m=6.0)
    idx = visible(plant, cam, pose_true, row=0)
    world = plant.centers_m[idx]
    exact, _ = project_points(cam, pose_true, world)
    ref = refine_with_tilt_prior(cam, estimate_pose(exact, world, cam).pose, exact, world, _up_in_camera(pose_true),
                                 0.2, 0.5)
    assert np.linalg.norm(ref.position_m - pose_true.position_m) < 1e-6
    rng = np.random.default_rng(7)
    plain_err, prior_err, plain_tilt, prior_tilt = [], [], [], []
    for _ in range(30):
        px = exact + rng.normal(0.0, 1.5, exact.shape)
        res = estimate_pose(px, world, cam)
        up = _up_in_camera(pose_true, rng.normal(0.0, 0.1))  # the measured tilt: 0.1 deg noise
        ref = refine_with_tilt_prior(cam, res.pose, px, world, up, 0.2, 1.5)
        plain_err.append(np.linalg.norm(res.pose.position_m - pose_true.position_m))
        prior_err.append(np.linalg.norm(ref.position_m - pose_true.position_m))
        plain_tilt.append(tilt_error_deg(res.pose, _up_in_camera(pose_true)))
        prior_tilt.append(tilt_error_deg(ref, _up_in_camera(pose_true)))
    # two lines of centres: the image alone trades pitch for range; the tilt prior removes that
    assert np.mean(prior_err) < 0.6 * np.mean(plain_err), (np.mean(prior_err), np.mean(plain_err))
    assert np.mean(prior_tilt) < 0.6 * np.mean(plain_tilt), (np.mean(prior_tilt), np.mean(plain_tilt))
    with pytest.raises(ValueError):
        refine_with_tilt_prior(cam, pose_true, exact, world, _up_in_camera(pose_true), 0.0, 1.0)

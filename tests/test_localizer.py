"""Localizer on synthetic projected correspondences with a rigid model offset and GNSS bias."""

import math

import numpy as np
import pytest

from inspector.camera import h20t_wide_1080p, project_points
from inspector.estimation.localizer import (Correspondences, Localizer, LocalizerParams, PoseEstimate,
                                            TelemetrySample)
from inspector.estimation.pnp import so3_exp
from inspector.geo import enu_to_ned
from inspector.plant import LayoutSpec, generate_layout
from inspector.types import Detections, ModuleDetection, Pose, rotation_angle_deg
from tests.test_pnp import ORIGIN, row_view

R_OFF = so3_exp(np.radians([0.0, 0.0, 0.6]))  # model yaw error 0.6 deg
T_OFF = np.array([2.0, -1.5, 1.0])  # model offset [m]


def scene():
    truth = generate_layout(LayoutSpec(benches_cols=((26, 26, 25), (26, 26, 25)), terrain_amplitude_m=0.5,
                                       terrain_wavelength_m=40.0), "t", ORIGIN)
    model = truth.with_corners(truth.corners_m @ R_OFF.T + T_OFF)
    return truth, model


def to_model(pose: Pose) -> Pose:
    return Pose(R_OFF @ pose.r_world_from_cam, R_OFF @ pose.position_m + T_OFF)


def fly(truth, model, cam, rng, params, n_frames=90, fps=3.0, speed_m_s=1.0, corners=False, outliers=2,
        gnss_bias=(0.6, 0.4, -0.9), vision_from=0, vision_gap=()):
    loc = Localizer(model, cam, params)
    out = []
    bias = np.asarray(gnss_bias)
    for k in range(n_frames):
        t = k / fps
        along = 5.0 + speed_m_s * t
        pose_true = row_view(truth, along_m=along, standoff_m=12.0, height_m=6.0)
        vel_true = truth.row_axis(0) * speed_m_s
        gnss_enu = pose_true.position_m + bias + rng.normal(0.0, 0.3, 3)
        lon, lat, h = truth.frame.to_geodetic(gnss_enu)
        vn, ve, vd = enu_to_ned(vel_true + rng.normal(0.0, 0.05, 3))
        tel = TelemetrySample(t, float(lat), float(lon), float(h), vn, ve, vd)
        corr = None
        if k >= vision_from and k not in vision_gap:
            idx = truth.modules_in_frustum(cam, pose_true, margin_px=2.0)
            pts_true = truth.corners_m[idx].reshape(-1, 3) if corners else truth.centers_m[idx]
            pts_model = model.corners_m[idx].reshape(-1, 3) if corners else model.centers_m[idx]
            ids = [truth.ids[i] for i in idx for _ in range(4 if corners else 1)]
            px, _ = project_points(cam, pose_true, pts_true)
            px = px + rng.normal(0.0, 0.5, px.shape)
            bad = rng.choice(len(px), size=outliers, replace=False)
            px[bad] += np.array([70.0, 0.0])  # wrong association: one column off
            corr = Correspondences(tuple(ids), px, pts_model)
        est = loc.process(k, t, corr, tel)
        out.append((est, to_model(pose_true)))
    return out


@pytest.mark.parametrize("filt", ["paper", "ekf"])
@pytest.mark.parametrize("corners", [False, True])
def test_localizer_absorbs_rigid_model_offset(filt, corners):
    truth, model = scene()
    cam = h20t_wide_1080p()
    out = fly(truth, model, cam, np.random.default_rng(3), LocalizerParams(filter=filt), corners=corners)
    errs = np.array([np.linalg.norm(e.pose.position_m - p.position_m) for e, p in out[5:]])
    rot = np.array([rotation_angle_deg(e.pose.r_world_from_cam, p.r_world_from_cam) for e, p in out[5:]])
    pnp_errs = np.array([np.linalg.norm(e.pose_pnp.position_m - p.position_m) for e, p in out if e.pose_pnp is not None])
    gnss_errs = np.array([np.linalg.norm(e.gnss_position_m - p.position_m) for e, p in out])
    assert errs.mean() < 0.1 and np.percentile(errs, 90) < 0.15, (errs.mean(), np.percentile(errs, 90))
    assert rot.mean() < 0.3
    assert len(pnp_errs) == len(out) and np.median(pnp_errs) < 0.1
    assert gnss_errs.mean() > 2.0  # what GNSS alone would give in the model frame
    assert all(e.status == "pnp" for e, _ in out[5:])
    assert all(e.eps_r_px < 1.5 and e.n_points == len(e.module_ids) for e, _ in out)
    assert set(out[10][0].timings_ms) >= {"assoc", "pnp", "filter", "total"}


def test_status_sequence_gnss_then_visual_lock_then_prediction():
    truth, model = scene()
    cam = h20t_wide_1080p()
    out = fly(truth, model, cam, np.random.default_rng(4), LocalizerParams(filter="paper"), n_frames=30,
              vision_from=5, vision_gap=(20, 21, 22))
    status = [e.status for e, _ in out]
    assert status[:5] == ["gnss"] * 5 and status[5] == "pnp"
    assert status[20:23] == ["predicted"] * 3 and out[20][0].reason == "no correspondences"
    # before lock the pose is GNSS (metres off in the model frame); after, vision
    assert np.linalg.norm(out[2][0].pose.position_m - out[2][1].position_m) > 2.0
    assert np.linalg.norm(out[10][0].pose.position_m - out[10][1].position_m) < 0.15
    # three frames of dead reckoning on GNSS velocity stay close
    assert np.linalg.norm(out[22][0].pose.position_m - out[22][1].position_m) < 0.3


def test_detections_go_through_the_associator_with_the_predicted_pose():
    truth, model = scene()
    cam = h20t_wide_1080p()
    pose_true = row_view(truth, along_m=10.0)
    idx = truth.modules_in_frustum(cam, pose_true, margin_px=2.0)
    px, _ = project_points(cam, pose_true, truth.centers_m[idx])
    dets = Detections(tuple(ModuleDetection(np.tile(p, (4, 1)), (p[0], p[1]), (50.0, 90.0), 0.0, 0.99) for p in px),
                      {"infer": 3.0}, "truth")
    seen = []

    def associator(frame, t_s, detections, image, prior):
        seen.append((frame, prior))
        return Correspondences(tuple(truth.ids[i] for i in idx),
                               np.array([d.center_px for d in detections.modules]), model.centers_m[idx])

    loc = Localizer(model, cam, LocalizerParams(), associator=associator)
    est = loc.process(0, 0.0, dets, None)
    assert est.status == "pnp" and np.linalg.norm(est.pose.position_m - to_model(pose_true).position_m) < 1e-3
    assert est.timings_ms["det_infer"] == 3.0 and seen[0][1] is None
    loc.process(1, 0.5, dets, None)
    assert seen[1][1] is not None  # second frame: the filter's prediction is the association prior
    with pytest.raises(ValueError):
        Localizer(model, cam).process(0, 0.0, dets, None)
    with pytest.raises(ValueError):
        loc.process(2, 0.1, None, None)  # time going backwards


@pytest.mark.parametrize("method,corrected", [("unet", True), ("yolo", True), ("truth", False), ("edge", False)])
def test_rect_centres_of_cnn_detections_are_corrected_for_perspective(method, corrected):
    """A CNN detection's centre is its min-area rectangle's; the localizer moves it to where the module
    centre projects before the final PnP. Centres of other detectors are taken as they are."""
    from tests.test_pnp import _rect_centres

    truth, model = scene()
    cam = h20t_wide_1080p()
    pose_true = row_view(truth, along_m=10.0, standoff_m=12.0, height_m=6.0)
    idx = truth.modules_in_frustum(cam, pose_true, margin_px=2.0)
    idx = idx[truth.rows_of[idx] == 0]
    rect = _rect_centres(cam, pose_true, truth.corners_m[idx])
    dets = Detections(tuple(ModuleDetection(np.tile(p, (4, 1)), (p[0], p[1]), (50.0, 90.0), 0.0, 0.99) for p in rect),
                      {}, method)

    def associator(frame, t_s, detections, image, prior):
        return Correspondences(tuple(truth.ids[i] for i in idx),
                               np.array([d.center_px for d in detections.modules]), model.centers_m[idx])

    errs = {}
    for on in (True, False):
        loc = Localizer(model, cam, LocalizerParams(rect_centres=on), associator=associator)
        est = loc.process(0, 0.0, dets, None)
        errs[on] = float(np.linalg.norm(est.pose_pnp.position_m - to_model(pose_true).position_m))
    assert errs[False] > 0.04
    if corrected:
        assert errs[True] < 0.05 * errs[False]
    else:
        assert errs[True] == errs[False]


@pytest.mark.parametrize("gimbal_err_deg,applied", [(0.0, True), (0.3, True), (5.0, False)])
def test_telemetry_tilt_is_a_prior_unless_it_disagrees_beyond_the_gate(gimbal_err_deg, applied):
    """The gimbal's absolute pitch/roll constrain the PnP rotation (tilt_prior_deg); a gimbal report
    5 deg off the image (beyond tilt_gate_deg = 2) is not used."""
    from inspector.camera import gimbal_angles_from_rotation

    truth, model = scene()
    cam = h20t_wide_1080p()
    pose_true = row_view(truth, along_m=10.0, standoff_m=12.0, height_m=6.0)
    idx = truth.modules_in_frustum(cam, pose_true, margin_px=2.0)
    idx = idx[truth.rows_of[idx] == 0]
    px, _ = project_points(cam, pose_true, truth.centers_m[idx])
    px = px + np.random.default_rng(3).normal(0.0, 1.5, px.shape)
    corr = Correspondences(tuple(truth.ids[i] for i in idx), px, model.centers_m[idx])
    yaw, pitch, roll = gimbal_angles_from_rotation(to_model(pose_true).r_world_from_cam)
    tel = TelemetrySample(0.0, gimbal_yaw_deg=yaw, gimbal_pitch_deg=pitch + gimbal_err_deg, gimbal_roll_deg=roll)
    on = Localizer(model, cam, LocalizerParams()).process(0, 0.0, corr, tel)
    off = Localizer(model, cam, LocalizerParams(tilt_prior_deg=0.0)).process(0, 0.0, corr, tel)
    target = to_model(pose_true).position_m
    err_on = np.linalg.norm(on.pose_pnp.position_m - target)
    err_off = np.linalg.norm(off.pose_pnp.position_m - target)
    if not applied:
        assert err_on == err_off
    elif gimbal_err_deg == 0.0:
        assert err_on < 0.7 * err_off, (err_on, err_off)
    else:
        assert err_on != err_off
    # without gimbal angles in the telemetry there is nothing to apply; planned angles of a vehicle
    # without a gimbal (roll NaN, the controller's fixed-mount fallback) are no measurement either
    bare = Localizer(model, cam, LocalizerParams()).process(0, 0.0, corr, TelemetrySample(0.0))
    assert np.array_equal(bare.pose_pnp.position_m, off.pose_pnp.position_m)
    planned = TelemetrySample(0.0, gimbal_yaw_deg=yaw, gimbal_pitch_deg=pitch)
    fixed = Localizer(model, cam, LocalizerParams()).process(0, 0.0, corr, planned)
    assert np.array_equal(fixed.pose_pnp.position_m, off.pose_pnp.position_m)
    with pytest.raises(ValueError):
        LocalizerParams(tilt_prior_deg=-0.1)


def test_camera_mount_turns_the_gimbal_attitude_into_the_cameras():
    """A camera beside the gimbal's (the H20T thermal camera, boresight ~0.4 deg): its attitude is the
    gimbal's times the mount. Without the mount the tilt prior pulls the pose towards the gimbal camera's
    tilt; with it the prior is the camera's own."""
    from inspector.camera import camera_rotation_from_gimbal, gimbal_angles_from_rotation
    from inspector.estimation.pnp import tilt_error_deg
    from inspector.thermal import h20t_rig

    mount = h20t_rig().r_rgb_from_thermal
    truth, model = scene()
    cam = h20t_wide_1080p()
    gimbal_pose = row_view(truth, along_m=10.0, standoff_m=12.0, height_m=6.0)
    pose_true = Pose(gimbal_pose.r_world_from_cam @ mount, gimbal_pose.position_m)  # the camera that sees
    idx = truth.modules_in_frustum(cam, pose_true, margin_px=2.0)
    idx = idx[truth.rows_of[idx] == 0]
    exact, _ = project_points(cam, pose_true, truth.centers_m[idx])
    yaw, pitch, roll = gimbal_angles_from_rotation(to_model(gimbal_pose).r_world_from_cam)
    tel = TelemetrySample(0.0, gimbal_yaw_deg=yaw, gimbal_pitch_deg=pitch, gimbal_roll_deg=roll)
    mounted = Localizer(model, cam, LocalizerParams(), camera_mount=mount)
    np.testing.assert_allclose(mounted.telemetry_to_model(tel)[2],
                               camera_rotation_from_gimbal(yaw, pitch, roll) @ mount, atol=1e-12)
    target = to_model(pose_true)
    up_true = target.r_world_from_cam.T @ np.array([0.0, 0.0, 1.0])
    tilt = {"mount": [], "none": []}
    rng = np.random.default_rng(5)
    for _ in range(12):  # 3 px noise: the prior, not the image, decides the tilt
        corr = Correspondences(tuple(truth.ids[i] for i in idx), exact + rng.normal(0.0, 3.0, exact.shape),
                               model.centers_m[idx])
        for name, m in (("mount", mount), ("none", None)):
            est = Localizer(model, cam, LocalizerParams(), camera_mount=m).process(0, 0.0, corr, tel)
            tilt[name].append(tilt_error_deg(est.pose_pnp, up_true))
    # the gimbal camera's tilt is 0.38 deg off this camera's
    assert np.mean(tilt["mount"]) < 0.5 * np.mean(tilt["none"]), tilt
    assert np.mean(tilt["none"]) > 0.2, tilt


def test_telemetry_row_parsing_and_params_validation():
    tel = TelemetrySample.from_row({"t_s": "1.5", "lat_deg": "50.0", "lon_deg": "14.0", "alt_m": "",
                                    "vn_m_s": "1", "ve_m_s": "0", "vd_m_s": "0", "extra": "x"})
    assert tel.t_s == 1.5 and math.isnan(tel.alt_m) and tel.vn_m_s == 1.0
    with pytest.raises(ValueError):
        LocalizerParams(filter="ukf")
    with pytest.raises(ValueError):
        Correspondences(("a",), np.zeros((2, 2)), np.zeros((2, 3)))


@pytest.mark.parametrize("filt", ["paper", "ekf"])
def test_reseed_restarts_the_filter_at_the_given_pose(filt):
    """After shifted ids pulled the filter a column off, `reseed` puts it at the dead-reckoned
    pose with visual lock; the next PnP poses near it are accepted."""
    loc = Localizer(generate_layout(LayoutSpec(benches_cols=((6,),)), "p", ORIGIN), h20t_wide_1080p(),
                    LocalizerParams(filter=filt))
    r = so3_exp(np.array([2.0, 0.0, 0.0]))
    loc.filter.update_pnp(10.0, Pose(r, np.array([3.0, 0.0, 12.0])), 1.0, None)
    target = Pose(r, np.array([2.0, 0.1, 12.0]))
    loc.reseed(10.5, target)
    st = loc.filter.state
    assert st.initialised and st.visual_lock
    np.testing.assert_allclose(st.position_m, target.position_m, atol=1e-9)
    assert np.allclose(st.r_world_from_cam, r)
    dec = loc.filter.update_pnp(10.8, Pose(r, np.array([2.05, 0.1, 12.0])), 1.0, None)
    assert dec.accepted

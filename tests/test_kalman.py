"""The paper's Kalman filter (weight rule, th_d, wrap-free orientation) and the bias-aware EKF
(NEES consistency, GNSS-to-model offset absorbed)."""

import numpy as np
import pytest
from scipy.stats import chi2

from inspector.camera import camera_rotation_from_gimbal, gimbal_angles_from_rotation
from inspector.estimation.kalman import (BiasEkf, BiasEkfParams, PaperKalman, PaperKalmanParams, make_filter,
                                         paper_pnp_weight)
from inspector.estimation.pnp import so3_exp
from inspector.geo import wrap_angle_deg
from inspector.types import Pose, rotation_angle_deg

R0 = camera_rotation_from_gimbal(90.0, -30.0)


def pose_at(p, r=R0) -> Pose:
    return Pose(np.asarray(r, float), np.asarray(p, float))


def test_paper_weight_rule_on_hand_made_eps_r_sequence():
    kf = PaperKalman()
    # eps_r sequence and the weights worked out by hand from th_r = 2 median(all eps_r so far), sigma 0.16
    eps = [1.0, 1.0, 3.0, 1.5, 0.5, 1.9, 2.6, 3.5]
    expected_w = [0.32, 0.32, 0.0, 2.5 / 1.5 * 0.16, 0.32, 2.5 / 1.9 * 0.16, 3.0 / 2.6 * 0.16, 0.0]
    expected_th = [2.0, 2.0, 2.0, 2.5, 2.0, 2.5, 3.0, 3.4]
    kf.update_pnp(0.0, pose_at([0.0, 0.0, 10.0]), eps[0])  # lock at x = 0
    assert kf.state.visual_lock and np.allclose(kf.state.position_m, [0, 0, 10])
    x = 0.0
    for k in range(1, len(eps)):
        d = kf.update_pnp(0.1 * k, pose_at([1.0, 0.0, 10.0]), eps[k])
        assert d.weight == pytest.approx(expected_w[k], abs=1e-12), k
        assert d.th_r_px == pytest.approx(expected_th[k], abs=1e-12), k
        assert d.accepted == (expected_w[k] > 0)
        x += expected_w[k] * (1.0 - x)  # position moves the fraction w towards the measurement
        assert kf.state.position_m[0] == pytest.approx(x, abs=1e-12)
    assert kf.update_pnp(1.0, pose_at([1.0, 0.0, 10.0]), 5.0).reason == "eps_r > th_r"  # th_r now 3.8


def test_weight_zero_beyond_distance_threshold():
    assert paper_pnp_weight(1.0, 10.01, 2.0, 10.0, 0.16) == 0.0
    assert paper_pnp_weight(1.0, 9.99, 2.0, 10.0, 0.16) == pytest.approx(0.32)
    kf = PaperKalman(PaperKalmanParams(th_r_px=5.0))
    kf.update_pnp(0.0, pose_at([0.0, 0.0, 10.0]), 1.0)
    d = kf.update_pnp(0.1, pose_at([10.5, 0.0, 10.0]), 1.0)
    assert d.weight == 0.0 and not d.accepted and d.reason == "eps_d > th_d" and d.eps_d_m == pytest.approx(10.5)
    assert np.allclose(kf.state.position_m, [0, 0, 10])
    d = kf.update_pnp(0.2, pose_at([0.0, 9.5, 10.0]), 1.0)
    assert d.accepted and d.weight == pytest.approx(0.32)  # fixed th_r 5 px: min(5 * 0.16, 2 * 0.16)
    assert kf.state.position_m[1] == pytest.approx(0.32 * 9.5)


def test_gnss_velocity_gain_one_and_constant_velocity_prediction():
    kf = PaperKalman()
    kf.update_gnss(0.0, [3.0, 4.0, 12.0], [1.0, -0.5, 0.2])
    assert np.allclose(kf.state.velocity_m_s, [1.0, -0.5, 0.2])
    kf.update_pnp(0.0, pose_at([1.0, 2.0, 10.0]), 1.0)  # visual lock: GNSS position ignored from now on
    kf.update_gnss(2.0, [50.0, 50.0, 50.0], [1.0, -0.5, 0.2])
    assert np.allclose(kf.state.position_m, [3.0, 1.0, 10.4])
    kf.predict(1.0)  # never backwards
    assert kf.state.t_s == 2.0


@pytest.mark.parametrize("kind", ["paper", "bias_ekf"])
def test_orientation_filtering_across_the_180_deg_wrap(kind):
    kf = make_filter(kind)
    kf.update_gnss(0.0, [0.0, 0.0, 10.0], [0.0, 0.0, 0.0])
    kf.update_pnp(0.0, pose_at([0.0, 0.0, 10.0], camera_rotation_from_gimbal(179.0, -30.0)), 1.0)
    r_meas = camera_rotation_from_gimbal(-179.0, -30.0)  # 2 deg away across the wrap
    yaws = []
    for k in range(1, 40):
        kf.update_pnp(0.1 * k, pose_at([0.0, 0.0, 10.0], r_meas), 1.0)
        yaw, pitch, roll = gimbal_angles_from_rotation(kf.state.r_world_from_cam)
        yaws.append(wrap_angle_deg(yaw - 179.0))
        assert pitch == pytest.approx(-30.0, abs=1e-6) and abs(roll) < 1e-6
    yaws = np.array(yaws)
    # moves monotonically from 179 towards 181 (= -179) through 180, never the long way round
    assert np.all(np.diff(yaws) >= -1e-9) and np.all((yaws > 0) & (yaws <= 2.0 + 1e-9))
    assert rotation_angle_deg(kf.state.r_world_from_cam, r_meas) < 0.1
    if kind == "paper":
        assert yaws[0] == pytest.approx(0.32 * 2.0, abs=1e-6)  # one step of w = 2 sigma on the manifold


def simulate(rng, params: BiasEkfParams, n_steps=150, dt=0.2, offset=None, pnp_every=1, pnp_until=None):
    """Truth drawn from the filter's own model; returns the filter and per-step (err, P)."""
    q = params
    p = np.array([0.0, -12.0, 8.0])
    v = rng.normal(0.0, 1.0, 3)
    b = rng.normal(0.0, q.bias_prior_sigma_m, 3) if offset is None else np.asarray(offset, float)
    from inspector.estimation.kalman import _cv_q
    qd = _cv_q(dt, q.q_acc, q.q_bias)
    kf = BiasEkf(params)
    out = []
    for k in range(n_steps):
        t = k * dt
        if k > 0:
            w = rng.multivariate_normal(np.zeros(9), qd)
            p = p + v * dt + w[:3]
            v = v + w[3:6]
            b = b + w[6:]
        kf.update_gnss(t, p + b + rng.normal(0.0, q.gnss_pos_sigma_m, 3), v + rng.normal(0.0, q.gnss_vel_sigma_m_s, 3))
        if k % pnp_every == 0 and (pnp_until is None or t < pnp_until):
            # anisotropic PnP position covariance (depth worse than lateral), plus the model floor
            c = np.diag([0.05, 0.2, 0.08]) ** 2
            noise = rng.multivariate_normal(np.zeros(3), c + q.pnp_floor_m**2 * np.eye(3))
            cov = np.zeros((6, 6))
            cov[:3, :3] = np.radians(0.3) ** 2 * np.eye(3)
            cov[3:, 3:] = c
            kf.update_pnp(t, pose_at(p + noise), 1.0, cov=cov)
        st = kf.state
        x_true = np.concatenate([p, v, b])
        x_est = np.concatenate([st.position_m, st.velocity_m_s, st.bias_m])
        out.append((x_true - x_est, st.covariance))
    return kf, out


def test_bias_ekf_nees_within_95_percent_chi_square_bounds():
    rng = np.random.default_rng(7)
    params = BiasEkfParams()
    runs, n_steps = 20, 100
    nees = np.zeros((runs, n_steps))
    for m in range(runs):
        _, out = simulate(rng, params, n_steps=n_steps)
        for k, (e, P) in enumerate(out):
            nees[m, k] = e @ np.linalg.solve(P, e)
    avg = nees.mean(axis=0)  # run-averaged NEES per step ~ chi2(9 runs) / runs
    lo, hi = chi2.ppf(0.025, 9 * runs) / runs, chi2.ppf(0.975, 9 * runs) / runs
    inside = np.mean((avg > lo) & (avg < hi))
    assert inside >= 0.85, (inside, lo, hi, avg.min(), avg.max())
    assert 0.85 * 9 < avg.mean() < 1.15 * 9, avg.mean()


def test_bias_state_absorbs_rigid_gnss_offset_and_carries_it_through_a_pnp_outage():
    rng = np.random.default_rng(11)
    offset = np.array([2.5, -1.8, 1.2])
    kf, out = simulate(rng, BiasEkfParams(), n_steps=300, dt=0.2, offset=offset, pnp_every=3, pnp_until=40.0)
    errs = np.array([np.linalg.norm(e[:3]) for e, _ in out])
    bias_err = np.array([np.linalg.norm(e[6:]) for e, _ in out])
    t = np.arange(300) * 0.2
    settled = (t > 20.0) & (t < 40.0)
    assert bias_err[settled].max() < 0.3 and errs[settled].mean() < 0.15
    # 20 s without any PnP: the position still comes from GNSS minus the learnt offset,
    # not the 3.3 m-off raw GNSS
    outage = t > 40.0
    assert errs[outage].mean() < 0.4 and errs[outage].max() < 0.8, (errs[outage].mean(), errs[outage].max())
    assert np.linalg.norm(offset) > 3.0


def test_bias_ekf_rejects_a_pnp_outlier_after_convergence():
    rng = np.random.default_rng(5)
    kf, out = simulate(rng, BiasEkfParams(), n_steps=60)
    st = kf.state
    d = kf.update_pnp(st.t_s, pose_at(st.position_m + np.array([4.0, 0.0, 0.0])), 1.0)
    assert not d.accepted and d.reason == "mahalanobis gate" and d.eps_d_m == pytest.approx(4.0, abs=0.01)
    assert np.linalg.norm(kf.state.position_m - st.position_m) < 1e-12
    d = kf.update_pnp(st.t_s, pose_at(st.position_m + np.array([12.0, 0.0, 0.0])), 1.0)
    assert d.reason == "eps_d > th_d"


def test_bad_parameters_and_inputs_raise():
    with pytest.raises(ValueError):
        PaperKalmanParams(sigma=0.0)
    with pytest.raises(ValueError):
        BiasEkfParams(q_acc=-1.0)
    with pytest.raises(ValueError):
        make_filter("ukf")
    kf = BiasEkf()
    with pytest.raises(ValueError):
        kf.update_gnss(0.0, [1.0, np.nan, 0.0], None)
    with pytest.raises(ValueError):
        kf.update_pnp(0.0, pose_at([0, 0, 0]), 1.0, cov=np.eye(4))

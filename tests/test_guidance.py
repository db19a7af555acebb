"""Guidance invariants on synthetic trajectories: offset absorbed, speed bounded, no runaway."""

import numpy as np
import pytest

from inspector.geo import ned_to_enu
from inspector.mission.guidance import (GuidanceParams, OffsetEstimator, RateLimiter, RowFollower, RowTrack,
                                        make_setpoint)


def _track(speed=1.0):
    return RowTrack(np.array([0.0, -12.0, 8.0]), np.array([40.0, -12.0, 8.0]), 90.0, -30.0, speed)


def test_offset_estimator_converges_and_rejects_jumps():
    rng = np.random.default_rng(1)
    true = np.array([2.4, -1.7, 1.1])
    est = OffsetEstimator(tau_s=1.0, max_jump_m=3.0)
    for k in range(200):
        veh = rng.normal(size=3) * 10
        est.update(0.1 * k, veh + true + rng.normal(scale=0.15, size=3), veh)
    assert np.linalg.norm(est.offset_m - true) < 0.1
    assert not est.update(20.1, np.zeros(3) + true + np.array([6.0, 0, 0]), np.zeros(3))
    assert est.n_rejected == 1


def test_closed_loop_holds_the_model_track_despite_offset():
    """A vehicle that tracks its setpoints in its own (GNSS) frame ends on the model-frame track."""
    track = _track(speed=1.5)
    params = GuidanceParams()
    follower = RowFollower(track, params)
    offset_true = np.array([2.5, -2.0, 1.5])  # model - vehicle frame
    home_model = np.array([-20.0, -30.0, 0.0])
    est = OffsetEstimator(params.offset_tau_s, params.max_offset_jump_m)
    rng = np.random.default_rng(0)
    p_vehicle = (track.start_m - offset_true) + np.array([0.5, 0.5, 0.0])  # vehicle-frame ENU, GNSS-ish start
    dt = 1.0 / params.setpoint_rate_hz
    cross, speeds = [], []
    for k in range(int(60 / dt)):
        t = k * dt
        p_model_true = p_vehicle + offset_true
        if k % 4 == 0:  # vision at 5 Hz with 0.1 m noise
            est.update(t, p_model_true + rng.normal(scale=0.1, size=3), p_vehicle)
        pos, vel = follower.step(t, p_model_true)
        sp = make_setpoint(pos, vel, est.offset_m, home_model, track.yaw_deg, track.gimbal_pitch_deg)
        target_vehicle = home_model + ned_to_enu([sp.north_m, sp.east_m, sp.down_m])
        v_ff = ned_to_enu([sp.vn_m_s, sp.ve_m_s, sp.vd_m_s])
        v_cmd = v_ff + 1.5 * (target_vehicle - p_vehicle)  # a P position controller like PX4's
        p_vehicle = p_vehicle + v_cmd * dt
        speeds.append(np.linalg.norm(vel))
        if t > 15:
            cross.append(np.linalg.norm(track.cross_track_m(p_vehicle + offset_true)))
        if follower.done(p_vehicle + offset_true):
            break
    assert follower.done(p_vehicle + offset_true), "row not completed in 60 s"
    assert max(speeds) <= track.speed_m_s + 1e-9
    assert np.sqrt(np.mean(np.square(cross))) < 0.1  # standoff held in the MODEL frame


def test_carrot_waits_for_a_lagging_vehicle():
    track = _track(speed=2.0)
    f = RowFollower(track, GuidanceParams(max_lead_m=2.0))
    stuck = track.start_m.copy()
    for k in range(400):
        f.step(k * 0.05, stuck)
    assert f.s_carrot_m <= 2.0 + 2.0 * 0.05 + 1e-9


def test_hold_stops_the_carrot_smoothly():
    track = _track(speed=1.0)
    f = RowFollower(track, GuidanceParams(max_accel_m_s2=0.5))
    for k in range(100):
        p, _ = f.step(k * 0.05, None if k < 1 else p)
    f.hold(True)
    s0 = f.s_carrot_m
    for k in range(100, 200):
        p, v = f.step(k * 0.05, p)
    assert np.linalg.norm(v) == pytest.approx(0.0, abs=1e-9)
    assert f.s_carrot_m - s0 < 1.0 ** 2 / (2 * 0.5) + 0.06  # braking distance v^2 / 2a


def test_rate_limiter_bounds_setpoint_jumps():
    lim = RateLimiter(1.0)
    lim(0.0, np.zeros(3))
    out = lim(0.05, np.array([10.0, 0, 0]))
    assert out[0] == pytest.approx(0.05)


def test_row_progress_watch_follows_a_slower_row_and_catches_a_stall():
    """The row time limit follows the progress: a row flown at half its start speed (processing
    rate fell) completes although it passes the start limit; a vehicle that stops is caught after
    the stall time; a creeping one by the cap (the whole row at 0.3 m/s)."""
    import pytest

    from inspector.errors import InspectorError
    from inspector.mission.controller import RowProgressWatch

    length, v0 = 100.0, 2.0
    w = RowProgressWatch(length, v0, factor=3.0, stall_s=60.0, t0_s=0.0, what="row 1")
    assert w.limit_s == pytest.approx(3.0 * 100.0 / 2.0 + 30.0)
    t = 0.0
    while t <= 200.0:  # at 0.5 m/s the row takes 200 s, past the start limit of 180 s: no error
        w.update(0.5 * t, 1.0, t)
        t += 0.5
    w = RowProgressWatch(length, v0, 3.0, 60.0, 0.0, "row 1")
    for t in range(0, 30):
        w.update(float(t), 1.0, float(t))
    with pytest.raises(InspectorError, match="no progress along the row for 60 s"):
        for t in range(30, 200):
            w.update(29.0, 1.0, float(t))  # stopped at 29 m
    w = RowProgressWatch(length, v0, 3.0, 60.0, 0.0, "row 1")
    with pytest.raises(InspectorError, match="not reached within 1030 s"):
        for k in range(0, 4000):  # 0.6 m every 30 s: progress, but far below 0.3 m/s
            w.update(0.6 * k, 1.0, 30.0 * k)


def test_paced_speed_follows_the_long_frame_intervals_not_the_mean_rate():
    from inspector.mission.guidance import paced_speed_m_s

    # steady 4 fps: 0.33 m per frame allows 1.32 m/s, so the planned 0.8 m/s stands
    assert paced_speed_m_s(0.8, 0.33, [0.25] * 12) == pytest.approx(0.8)
    # the loaded CI run: 2.1 fps on average, every third interval 0.7 s. The mean-rate rule
    # (0.33 m x 2.1 fps = 0.69 m/s) moves 0.49 m in those gaps; the pace must keep them <= 0.33 m
    intervals = [0.35, 0.35, 0.7] * 5
    mean_rate_speed = 0.33 * len(intervals) / sum(intervals)
    v = paced_speed_m_s(0.8, 0.33, intervals)
    assert v * 0.7 <= 0.33 + 1e-9
    assert v < mean_rate_speed - 0.15
    # one stall among steady frames is skipped (the gap handling deals with it)
    assert paced_speed_m_s(1.0, 0.33, [0.4] * 11 + [2.7]) == pytest.approx(0.33 / 0.4, rel=0.02)
    # a stopped pipeline leaves a crawl, not a standstill; nothing measured leaves the plan
    assert paced_speed_m_s(0.8, 0.33, [5.0, 6.0, 7.0]) == pytest.approx(0.33 / 2.0)
    assert paced_speed_m_s(0.8, 0.33, [0.5]) == 0.8
    with pytest.raises(ValueError, match="max_move_per_frame_m"):
        paced_speed_m_s(0.8, 0.0, [0.3, 0.3])

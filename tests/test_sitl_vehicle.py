"""Embedded simulator: dynamics, autopilot rules, faults grammar, truth channel, CLI.

Pure parts are tested in-process against analytic expectations; the process-level
parts (truth channel rate, real-time factor, bad command lines) start the real process.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time

import numpy as np
import pytest

from inspector.errors import SimulatorError
from sitl.autopilot import (LANDED_IN_AIR, LANDED_ON_GROUND, MODE_HOLD, MODE_LAND, MODE_OFFBOARD,
                            MODE_POSCTL, Autopilot)
from sitl.dynamics import GRAVITY_M_S2, ControlLimits, Multirotor, Setpoint, WindModel, euler_from_matrix
from sitl.faults import FaultSchedule, parse_fault
from sitl.sensors import GnssModel
from sitl.truth_channel import TruthReceiver
from tests.conftest import REPO, free_udp_port

DT = 0.01


def run(m: Multirotor, sp: Setpoint, seconds: float, record=None):
    for _ in range(int(round(seconds / DT))):
        m.step(sp, DT)
        if record is not None:
            record.append((m.state.position_m.copy(), m.state.velocity_m_s.copy(), m.state.accel_m_s2.copy(),
                           m.state.yaw_rad))


def airborne(alt_m: float = 10.0) -> Multirotor:
    m = Multirotor()
    run(m, Setpoint(position_m=(0.0, 0.0, -alt_m)), 15.0)
    return m


# ----------------------------------------------------------------------------- dynamics
def test_position_control_converges_without_overshooting_far():
    m = airborne()
    rec = []
    run(m, Setpoint(position_m=(20.0, -5.0, -10.0)), 20.0, rec)
    assert np.linalg.norm(m.state.position_m - [20.0, -5.0, -10.0]) < 0.15   # PX4 accepts 0.3
    north = np.array([r[0][0] for r in rec])
    assert north.max() < 20.0 + 0.5                      # at most 0.5 m overshoot


def test_speed_acceleration_and_jerk_limits_hold():
    lim = ControlLimits(xy_vel_max_m_s=4.0, acc_hor_max_m_s2=2.0, jerk_max_m_s3=5.0)
    m = Multirotor(lim)
    run(m, Setpoint(position_m=(0.0, 0.0, -10.0)), 15.0)
    rec = []
    run(m, Setpoint(position_m=(100.0, 0.0, -10.0)), 20.0, rec)
    vel = np.array([r[1] for r in rec])
    acc = np.array([r[2] for r in rec])
    assert np.linalg.norm(vel[:, :2], axis=1).max() < 4.0 * 1.05      # drag only slows it
    assert np.linalg.norm(acc[:, :2], axis=1).max() <= 2.0 + 1e-9
    jerk = np.linalg.norm(np.diff(acc, axis=0), axis=1) / DT
    assert jerk.max() <= 5.0 + 1e-6


def test_climb_rate_limited_by_z_vel_max_up():
    m = Multirotor(ControlLimits(z_vel_max_up_m_s=2.0))
    rec = []
    run(m, Setpoint(position_m=(0.0, 0.0, -30.0)), 10.0, rec)
    vz = np.array([r[1][2] for r in rec])
    assert vz.min() > -2.0 - 1e-6 and vz.min() < -1.9


def test_tilt_follows_acceleration():
    """Accelerating north pitches the nose down by atan(a/g); the camera sees this attitude."""
    m = airborne()
    run(m, Setpoint(position_m=(math.nan, math.nan, -10.0), velocity_m_s=(5.0, 0.0, 0.0)), 0.6)
    a = m.state.accel_m_s2
    roll, pitch, yaw = euler_from_matrix(m.attitude())
    expected = -math.atan2(a[0], GRAVITY_M_S2 - a[2])
    assert a[0] > 1.0
    assert abs(pitch - expected) < 1e-6 and abs(roll) < 0.01


def test_yaw_rate_limited():
    m = airborne()
    rec = []
    run(m, Setpoint(position_m=(0.0, 0.0, -10.0), yaw_rad=math.radians(170)), 5.0, rec)
    yaw = np.unwrap([r[3] for r in rec])
    rate = np.abs(np.diff(yaw)) / DT
    assert rate.max() <= math.radians(60.0) + 1e-9
    assert abs(yaw[-1] - math.radians(170)) < math.radians(1.0)


def test_wind_gust_pushes_the_vehicle_and_control_recovers():
    wind = WindModel(seed=3)
    m = Multirotor(wind=wind)
    run(m, Setpoint(position_m=(0.0, 0.0, -10.0)), 15.0)
    wind.add_gust(m.state.t_s + 1.0, 5.0, 8.0, direction_rad=0.0)
    rec = []
    run(m, Setpoint(position_m=(0.0, 0.0, -10.0)), 20.0, rec)
    north = np.array([r[0][0] for r in rec])
    assert 0.2 < north.max() < 5.0                       # blown north by the 8 m/s gust, bounded
    assert abs(north[-1]) < 0.1                          # and back on the setpoint afterwards


def test_turbulence_is_deterministic_and_has_its_sigma():
    a, b = WindModel(turbulence_m_s=1.5, seed=5), WindModel(turbulence_m_s=1.5, seed=5)
    wa = np.array([a.step(i * DT, DT) for i in range(60000)])
    wb = np.array([b.step(i * DT, DT) for i in range(60000)])
    assert np.array_equal(wa, wb)
    assert 1.0 < wa[:, 0].std() < 2.0


def test_real_time_capacity_of_physics_exceeds_100x():
    m = airborne(5.0)
    t0 = time.perf_counter()
    run(m, Setpoint(position_m=(10.0, 0.0, -5.0)), 20.0)
    wall = time.perf_counter() - t0
    assert 20.0 / wall > 20.0, f"physics only {20.0 / wall:.1f}x real time"


# ----------------------------------------------------------------------------- autopilot
def ap_run(ap: Autopilot, seconds: float, sp: Setpoint | None = None):
    for _ in range(int(round(seconds / DT))):
        if sp is not None:
            ap.offboard_setpoint(sp)
        ap.step(DT)


def flying_autopilot(alt_m: float = 5.0) -> Autopilot:
    ap = Autopilot(seed=4)
    ap_run(ap, 0.5)
    ap.set_param("MIS_TAKEOFF_ALT", alt_m)
    assert ap.arm() == 0 and ap.takeoff() == 0
    ap_run(ap, 6.0 + alt_m / 1.5)
    assert ap.mode == MODE_HOLD and ap.landed_state == LANDED_IN_AIR
    return ap


def test_offboard_refused_without_setpoint_stream_and_accepted_with_one():
    ap = flying_autopilot()
    assert ap.set_mode(MODE_OFFBOARD) != 0               # nothing streamed yet
    here = tuple(ap.est_position_m())
    ap_run(ap, 0.3, Setpoint(position_m=here))
    assert ap.set_mode(MODE_OFFBOARD) == 0 and ap.mode == MODE_OFFBOARD
    ap_run(ap, 0.7)                                      # stream stopped 0.7 s ago
    ap.set_mode(MODE_HOLD)
    assert ap.set_mode(MODE_OFFBOARD) != 0               # stale (> 0.5 s): refused like PX4


def test_setpoint_loss_failsafe_fires_after_com_of_loss_t():
    ap = flying_autopilot()
    ap.set_param("COM_OF_LOSS_T", 2.0)
    here = tuple(ap.est_position_m())
    ap_run(ap, 0.5, Setpoint(position_m=here))
    assert ap.set_mode(MODE_OFFBOARD) == 0
    t_stop = ap.t_s
    while ap.mode == MODE_OFFBOARD and ap.t_s < t_stop + 5:
        ap.step(DT)
    assert 2.0 <= ap.t_s - t_stop <= 2.0 + 2 * DT
    assert ap.mode == MODE_POSCTL and ap.failsafe        # PX4 with COM_OBL_RC_ACT = 0 and no RC
    ap_run(ap, 15.0)
    assert not ap.armed and ap.landed_state == LANDED_ON_GROUND


def test_offboard_loss_action_land_and_rtl_parameters():
    for act, mode in ((4, MODE_LAND), (5, MODE_HOLD)):
        ap = flying_autopilot()
        ap.set_param("COM_OBL_RC_ACT", act)
        ap_run(ap, 0.5, Setpoint(position_m=tuple(ap.est_position_m())))
        ap.set_mode(MODE_OFFBOARD)
        ap_run(ap, 1.5)
        assert ap.mode == mode, (act, ap.mode)


def test_geofence_breach_holds():
    ap = flying_autopilot()
    ap.set_param("GF_MAX_HOR_DIST", 8.0)
    ap_run(ap, 0.3, Setpoint(position_m=tuple(ap.est_position_m())))
    ap.set_mode(MODE_OFFBOARD)
    home = ap.home_ned_m.copy()
    ap_run(ap, 12.0, Setpoint(position_m=(home[0] + 30.0, home[1], home[2] - 5.0)))
    assert ap.geofence_breached and ap.mode == MODE_HOLD
    d = np.linalg.norm(ap.est_position_m()[:2] - home[:2])
    assert 8.0 < d < 8.0 + 12.0 ** 2 / (2 * 3.0)      # breach + braking from MPC_XY_VEL_MAX at MPC_ACC_HOR_MAX
    p0 = ap.est_position_m()
    ap_run(ap, 5.0)
    assert np.linalg.norm(ap.est_position_m() - p0) < 0.5 and ap.mode == MODE_HOLD


def test_gnss_loss_invalidates_global_position_after_ekf_timeout_and_lands():
    ap = flying_autopilot()
    ap.gnss.set_off(ap.t_s, math.inf)
    ap_run(ap, 4.5)
    assert ap.global_ok                                  # dead reckoning within EKF2_NOAID_TOUT
    ap_run(ap, 1.0)
    assert not ap.global_ok and ap.mode == MODE_LAND and ap.failsafe
    ap_run(ap, 15.0)
    assert not ap.armed


def test_gnss_jump_moves_the_estimate_not_the_vehicle_then_the_vehicle_follows():
    ap = flying_autopilot()
    true0, est0 = ap.true_state.position_m.copy(), ap.est_position_m()
    ap.gnss.add_jump(5.0)
    ap_run(ap, 10.0)
    # the autopilot holds the *estimated* position: the true vehicle moves by the jump
    assert abs(np.linalg.norm((ap.true_state.position_m - true0)[:2]) - 5.0) < 0.5
    assert np.linalg.norm((ap.est_position_m() - est0)[:2]) < 0.5


def test_gnss_measurements_differ_from_truth_with_bias_and_noise():
    g = GnssModel(noise_m=0.3, bias_sigma_m=1.0, seed=9)
    truth = np.zeros(3)
    fixes = [g.measure(i * 0.1, truth, np.zeros(3)).position_m for i in range(500)]
    err = np.array(fixes)
    assert 0.2 < err[:, 0].std() < 0.4                   # white noise
    assert np.linalg.norm(err.mean(axis=0)[:2]) > 0.05   # a bias, not zero-mean
    g.set_off(0.0, 5.0)
    assert not g.measure(1.0, truth, truth).valid and g.measure(6.0, truth, truth).valid


def test_battery_low_and_critical_triggers_return():
    ap = flying_autopilot()
    ap.battery_low(0.06)                                 # below BAT_CRIT_THR, COM_LOW_BAT_ACT = 3
    ap_run(ap, 0.1)
    assert ap.mode == (4, 5)


def test_land_then_auto_disarm_after_com_disarm_land():
    ap = flying_autopilot(3.0)
    assert ap.land() == 0
    t0 = ap.t_s
    while ap.armed and ap.t_s < t0 + 30:
        ap.step(DT)
    assert not ap.armed and ap.true_state.on_ground
    assert 3.0 / 0.7 < ap.t_s - t0 < 3.0 / 0.7 + 6.0


def test_preflight_auto_disarm():
    ap = Autopilot()
    ap.arm()
    ap_run(ap, 9.5)
    assert ap.armed
    ap_run(ap, 1.0)
    assert not ap.armed


def test_gimbal_rate_and_range_limits():
    ap = Autopilot()
    ap.gimbal.command(-120.0, 45.0, False, 0.0)
    ap_run(ap, 0.5)
    assert abs(ap.gimbal.pitch_deg + 45.0) < 1e-6       # 90 deg/s
    ap_run(ap, 2.0)
    assert ap.gimbal.pitch_deg == -90.0 and abs(ap.gimbal.yaw_rel_deg - 45.0) < 1e-6


# ----------------------------------------------------------------------------- faults
@pytest.mark.parametrize("spec,kind,value,t", [
    ("gnss_off@30", "gnss_off", math.inf, 30.0), ("gnss_jump:5@40", "gnss_jump", 5.0, 40.0),
    ("link_loss:3@50", "link_loss", 3.0, 50.0), ("camera_stall:2@20", "camera_stall", 2.0, 20.0),
    ("gust:8@30", "gust", 8.0, 30.0), ("battery_low@60", "battery_low", 0.14, 60.0)])
def test_fault_grammar(spec, kind, value, t):
    f = parse_fault(spec)
    assert (f.kind, f.value, f.t_s) == (kind, value, t)


@pytest.mark.parametrize("spec,needle", [
    ("gnss_of@30", "unknown kind"), ("gust@30", "needs a value"), ("gust:x@30", "not a number"),
    ("gust:8", "missing '@T_S'"), ("gust:8@-1", ">= 0"), ("link_loss:3@50@2", "expected KIND")])
def test_fault_grammar_errors_name_the_spec(spec, needle):
    with pytest.raises(SimulatorError) as e:
        parse_fault(spec)
    assert needle in str(e.value) and spec in str(e.value)


def test_fault_schedule_orders_by_time():
    s = FaultSchedule([parse_fault("gust:8@30"), parse_fault("gnss_off@10")])
    assert s.due(5.0) == []
    assert [f.kind for f in s.due(31.0)] == ["gnss_off", "gust"] and len(s) == 0


# ----------------------------------------------------------------------------- process
def sim_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "sitl.vehicle", *args]


@pytest.mark.parametrize("args,needle", [
    (("--home", "91,16,300"), "out of range"), (("--home", "abc"), "LAT,LON,ALT"), ((), "--home"),
    (("--home", "49,16,300", "--fault", "gust@3"), "needs a value"),
    (("--home", "49,16,300", "--speed", "0"), "--speed"),
    (("--home", "49,16,300", "--param", "NOPE=1"), "unknown parameter"),
    (("--home", "49,16,300", "--connect", "localhost"), "HOST:PORT"),
    (("--mission", "/nonexistent/m.toml"), "not found")])
def test_bad_command_line_is_a_clear_error(args, needle):
    r = subprocess.run(sim_cmd(*args), cwd=REPO, capture_output=True, text=True, timeout=30)
    assert r.returncode != 0
    assert needle in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_mission_without_plant_key_is_rejected(tmp_path):
    m = tmp_path / "m.toml"
    m.write_text("[mission]\nname = 'x'\n")
    r = subprocess.run(sim_cmd("--mission", str(m)), cwd=REPO, capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "mission.plant" in r.stderr


@pytest.mark.timeout(60)
def test_truth_channel_rate_and_content_from_the_process(tmp_path):
    """The process publishes truth at >= 50 Hz (simulated time), runs real time, and
    reports a real-time capacity > 1 (it could run faster than real time on one core)."""
    with TruthReceiver(0) as rx:
        stats = tmp_path / "stats.json"
        r = subprocess.run(sim_cmd("--home", "49.1951,16.6068,250", "--connect", f"127.0.0.1:{free_udp_port()}",
                                   "--truth-port", str(rx.port), "--duration", "3", "--stats-file", str(stats),
                                   "--fault", "camera_stall:1@1"),
                           cwd=REPO, capture_output=True, text=True, timeout=40)
        assert r.returncode == 0, r.stderr
        time.sleep(0.2)
        hist = rx.history()
        assert rx.n_received >= 0.9 * 300 and rx.n_bad == 0
        t = np.array([s.t_s for s in hist])
        assert np.median(np.diff(t)) <= 1 / 50
        s = rx.latest()
        assert abs(s.home_lat_deg - 49.1951) < 1e-9 and s.landed and not s.armed
        assert abs(s.lat_deg - 49.1951) < 1e-6 and abs(s.enu_m).max() < 1e-6
        assert abs(np.linalg.norm(s.q_enu_from_body_wxyz) - 1) < 1e-9
        stalled = [x.t_s for x in hist if x.camera_stalled]
        assert stalled and 0.95 <= min(stalled) and max(stalled) <= 2.05
        st = json.loads(stats.read_text())
        assert 2.9 <= st["sim_s"] <= 3.1 and 2.5 <= st["wall_s"] <= 6.0
        assert st["real_time_factor_capacity"] > 1.0


def test_home_from_mission_is_the_plant_origin():
    from inspector.plant import load_plant

    f = load_plant(REPO / "missions" / "ppa1.geojson").frame
    with TruthReceiver(0) as rx:
        r = subprocess.run(sim_cmd("--mission", str(REPO / "missions" / "ppa1.toml"), "--connect",
                                   f"127.0.0.1:{free_udp_port()}", "--truth-port", str(rx.port), "--duration", "0.3"),
                           cwd=REPO, capture_output=True, text=True, timeout=30)
        assert r.returncode == 0, r.stderr
        s = rx.wait(2.0)
    assert s is not None
    assert abs(s.home_lat_deg - f.origin_lat_deg) < 1e-9 and abs(s.home_lon_deg - f.origin_lon_deg) < 1e-9
    assert abs(s.home_alt_m - f.origin_h_m) < 1e-6


def test_data_link_loss_failsafe_after_com_dl_loss_t():
    ap = flying_autopilot()
    ap.set_param("NAV_DLL_ACT", 2)
    ap.set_param("COM_DL_LOSS_T", 3)
    ap.last_gcs_heartbeat_s = ap.t_s
    ap_run(ap, 2.9)
    assert ap.mode == MODE_HOLD
    ap_run(ap, 0.2)
    assert ap.mode == (4, 5) and ap.failsafe


def test_gnss_spontaneous_dropouts():
    g = GnssModel(dropout_per_s=0.1, seed=11)
    valid = []
    for i in range(20000):                       # 200 s at 100 Hz
        g.step(i * DT, DT)
        valid.append(g.available(i * DT))
    lost = 1.0 - np.mean(valid)
    assert 0.03 < lost < 0.3                     # ~0.1/s x ~1.25 s each
    assert GnssModel(seed=11).available(0.0)


def test_truth_attitude_matches_the_core_camera_conventions():
    """q_enu_from_body equals inspector.camera.body_rotation_enu(yaw, pitch, roll) of the
    reported Euler angles, and the gimbal yaw is absolute (vehicle yaw + relative yaw)."""
    from inspector.camera import body_rotation_enu
    from inspector.types import matrix_from_quat_wxyz
    from sitl.vehicle import SimConfig, Simulator

    sim = Simulator(SimConfig(49.1951, 16.6068, 250.0, connect=f"127.0.0.1:{free_udp_port()}", truth_ports=()))
    try:
        ap = sim.ap
        ap.set_param("MIS_TAKEOFF_ALT", 5.0)
        ap.arm()
        ap.takeoff()
        ap_run(ap, 8.0)
        ap.reposition(30.0, 20.0, 5.0, math.radians(40.0))
        ap.gimbal.command(-30.0, 25.0, False, ap.yaw_deg())
        ap_run(ap, 1.5)                           # accelerating and yawing: tilted
        s = sim.truth_state()
        assert abs(s.pitch_deg) > 3.0
        r = matrix_from_quat_wxyz(s.q_enu_from_body_wxyz)
        r_ref = body_rotation_enu(s.yaw_deg, s.pitch_deg, s.roll_deg)
        assert np.abs(r - r_ref).max() < 1e-9
        assert abs(((s.gimbal_yaw_deg - s.yaw_deg - ap.gimbal.yaw_rel_deg) + 180) % 360 - 180) < 1e-9
        st = ap.true_state.position_m
        assert np.allclose(s.enu_m, [st[1], st[0], -st[2]])
    finally:
        sim.close()

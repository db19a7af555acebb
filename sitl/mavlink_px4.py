"""PX4-dialect MAVLink 2 link of the embedded simulator (pymavlink over UDP).

Sends what PX4 SITL's onboard link sends (probed from the PX4 binary in
../shared/px4-sitl with pymavlink, see docs/px4_sitl.md) and answers commands, the
parameter protocol and offboard setpoints as PX4 does. A second MAVLink component
(154, MAV_TYPE_GIMBAL) is the gimbal manager + device (gimbal protocol v2).
"""

from __future__ import annotations

import math
import os
import struct
import time

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mav  # noqa: E402

from inspector.geo import LocalFrame  # noqa: E402
from inspector.types import quat_wxyz_from_matrix  # noqa: E402
from sitl.autopilot import MODE_OFFBOARD, PX4_PARAMS, Autopilot  # noqa: E402
from sitl.dynamics import Setpoint  # noqa: E402

GIMBAL_COMPID = mav.MAV_COMP_ID_GIMBAL  # 154

# SYS_STATUS sensor bits as PX4 SIH reports them (probed): present / enabled / health
_SENSORS_PRESENT = 0x300402F
_SENSORS_ENABLED = 0x301402F
_SENSORS_HEALTH = 0x1320C83F
_GPS_BIT = mav.MAV_SYS_STATUS_SENSOR_GPS
_PREARM_BIT = mav.MAV_SYS_STATUS_PREARM_CHECK

# default stream intervals [s of wall time] (PX4 onboard link rates, ATTITUDE halved)
DEFAULT_INTERVALS_S: dict[int, float] = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mav.MAVLINK_MSG_ID_SYS_STATUS: 0.2,
    mav.MAVLINK_MSG_ID_GPS_RAW_INT: 0.125,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.02,
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.033,
    mav.MAVLINK_MSG_ID_ATTITUDE: 0.02,
    mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0.02,
    mav.MAVLINK_MSG_ID_HOME_POSITION: 2.0,
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.2,
    mav.MAVLINK_MSG_ID_BATTERY_STATUS: 2.0,
    mav.MAVLINK_MSG_ID_ALTITUDE: 0.1,
    mav.MAVLINK_MSG_ID_VFR_HUD: 0.1,
    mav.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS: 0.05,
    mav.MAVLINK_MSG_ID_GIMBAL_MANAGER_STATUS: 1.0,
}

ACCEPTED, TEMP_REJECTED, DENIED, UNSUPPORTED, FAILED = (
    mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_TEMPORARILY_REJECTED, mav.MAV_RESULT_DENIED,
    mav.MAV_RESULT_UNSUPPORTED, mav.MAV_RESULT_FAILED)


def _int(x: float, default: int = 0) -> int:
    """int() of a command parameter that may be NaN (MAVSDK sends NaN for unused ones)."""
    return default if not math.isfinite(x) else int(round(x))


def _param_encode(value: float, is_int: bool) -> tuple[float, int]:
    """PX4 sends INT32 parameters bytewise in the float field."""
    if is_int:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0], mav.MAV_PARAM_TYPE_INT32
    return float(value), mav.MAV_PARAM_TYPE_REAL32


def _param_decode(value: float, ptype: int) -> float:
    if ptype in (mav.MAV_PARAM_TYPE_INT32, mav.MAV_PARAM_TYPE_UINT32, mav.MAV_PARAM_TYPE_INT16,
                 mav.MAV_PARAM_TYPE_UINT16, mav.MAV_PARAM_TYPE_INT8, mav.MAV_PARAM_TYPE_UINT8):
        return float(struct.unpack("<i", struct.pack("<f", value))[0])
    return float(value)


def quat_from_euler(roll: float, pitch: float, yaw: float) -> list[float]:
    """q_wxyz of aircraft Z-Y-X angles [rad]."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


def euler_from_quat(q) -> tuple[float, float, float]:
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


class Px4Link:
    """The simulator's MAVLink endpoint.

    Parameters
    ----------
    ap : the autopilot it exposes
    frame : local frame at home (ENU; NED = (n, e, -u))
    target : "host:port" MAVSDK listens on (PX4: 127.0.0.1:14540+instance)
    sysid : MAVLink system id (PX4 instance N uses N+1)
    """

    def __init__(self, ap: Autopilot, frame: LocalFrame, target: str = "127.0.0.1:14540",
                 sysid: int = 1) -> None:
        self.ap, self.frame, self.sysid = ap, frame, sysid
        self.conn = mavutil.mavlink_connection(f"udpout:{target}", source_system=sysid,
                                               source_component=1, dialect="common")
        self.mav = self.conn.mav
        self.gmav = mav.MAVLink(self.conn, srcSystem=sysid, srcComponent=GIMBAL_COMPID)
        self.intervals_s = dict(DEFAULT_INTERVALS_S)
        self._next_s: dict[int, float] = {k: 0.0 for k in self.intervals_s}
        self._boot_wall_s = time.monotonic()
        self.link_down_until_s = -1.0            # sim time; link_loss fault
        self.last_gcs_heartbeat_s = -math.inf
        self.n_sent: dict[int, int] = {}
        self.n_received = 0
        self._param_names = list(PX4_PARAMS)
        self._gimbal_primary = (0, 0)

    # -- helpers ------------------------------------------------------------------------
    def _boot_ms(self) -> int:
        return int(self.ap.t_s * 1000) & 0xFFFFFFFF

    def _usec(self) -> int:
        return int(self.ap.t_s * 1e6)

    def link_up(self) -> bool:
        return self.ap.t_s >= self.link_down_until_s

    def geodetic(self, ned_m: np.ndarray) -> tuple[float, float, float]:
        lon, lat, h = self.frame.to_geodetic(np.array([ned_m[1], ned_m[0], -ned_m[2]]))
        return float(lat), float(lon), float(h)

    def ned_from_geodetic(self, lat: float, lon: float, h: float) -> np.ndarray:
        e, n, u = self.frame.to_enu(lon, lat, h)
        return np.array([n, e, -u])

    def _count(self, msgid: int) -> None:
        self.n_sent[msgid] = self.n_sent.get(msgid, 0) + 1

    def statustext(self, text: str, severity: int = mav.MAV_SEVERITY_INFO) -> None:
        if self.link_up():
            self.mav.statustext_send(severity, text.encode()[:50])

    # -- periodic telemetry -------------------------------------------------------------
    def send_due(self) -> None:
        """Send every stream whose interval elapsed (wall clock)."""
        if not self.link_up():
            return
        for text in self.ap.events:
            self.statustext(text)
        self.ap.events.clear()
        now = time.monotonic()
        for msgid, interval in self.intervals_s.items():
            if interval <= 0 or now < self._next_s.get(msgid, 0.0):
                continue
            nxt = self._next_s.get(msgid, 0.0) + interval
            self._next_s[msgid] = nxt if nxt > now else now + interval   # no bursts after a stall
            self.send(msgid)

    def _base_mode(self) -> int:
        ap = self.ap
        m = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        # as PX4 sends it (probed): HOLD 29, OFFBOARD 145 armed, POSCTL 209 armed
        if ap.mode[0] == 4:
            m |= mav.MAV_MODE_FLAG_GUIDED_ENABLED | mav.MAV_MODE_FLAG_AUTO_ENABLED
        if ap.mode[0] in (1, 2, 3):
            m |= mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if ap.armed:
            m |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        return m

    def send(self, msgid: int, target: tuple[int, int] = (0, 0)) -> bool:
        """Send one message now; False if this simulator does not provide it."""
        ap, m = self.ap, self.mav
        st = ap.true_state
        pos = ap.est_position_m()
        vel = ap.est_velocity_m_s()
        if msgid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            status = mav.MAV_STATE_CRITICAL if (ap.failsafe and ap.armed) else (
                mav.MAV_STATE_ACTIVE if ap.armed else mav.MAV_STATE_STANDBY)
            m.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, self._base_mode(),
                             (ap.mode[0] << 16) | (ap.mode[1] << 24), status)
            self.gmav.heartbeat_send(mav.MAV_TYPE_GIMBAL, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                     mav.MAV_STATE_ACTIVE)
        elif msgid == mav.MAVLINK_MSG_ID_SYS_STATUS:
            health = _SENSORS_HEALTH
            if not ap.global_ok:
                health &= ~_GPS_BIT
            if not ap.armable and not ap.armed:
                health &= ~_PREARM_BIT
            rem = ap.battery_remaining
            m.sys_status_send(_SENSORS_PRESENT, _SENSORS_ENABLED, health, 120,
                              int(self._voltage_v() * 1000), 1000 if ap.armed else 100,
                              int(round(rem * 100)), 0, 0, 0, 0, 0, 0)
        elif msgid == mav.MAVLINK_MSG_ID_GPS_RAW_INT:
            fix = ap.gnss.measure(ap.t_s, st.position_m, st.velocity_m_s)
            if fix.valid:
                lat, lon, h = self.geodetic(fix.position_m)
                v = fix.velocity_m_s
                m.gps_raw_int_send(self._usec(), 3, int(lat * 1e7), int(lon * 1e7), int(h * 1000),
                                   int(fix.eph_m * 100), int(fix.epv_m * 100),
                                   int(math.hypot(v[0], v[1]) * 100),
                                   int(math.degrees(math.atan2(v[1], v[0])) % 360 * 100),
                                   fix.satellites, int(h * 1000), int(fix.eph_m * 1000),
                                   int(fix.epv_m * 1000), 300, 0, 0)
            else:
                m.gps_raw_int_send(self._usec(), mav.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 9999, 9999, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        elif msgid == mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            if not ap.global_ok:
                return True      # PX4 stops publishing the global position when it is invalid
            lat, lon, h = self.geodetic(pos)
            m.global_position_int_send(self._boot_ms(), int(lat * 1e7), int(lon * 1e7), int(h * 1000),
                                       int(ap.rel_alt_m() * 1000), int(vel[0] * 100), int(vel[1] * 100),
                                       int(vel[2] * 100), int(ap.yaw_deg() % 360 * 100))
        elif msgid == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            m.local_position_ned_send(self._boot_ms(), *[float(x) for x in pos], *[float(x) for x in vel])
        elif msgid in (mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION):
            roll, pitch, yaw = ap.euler_rad()
            if msgid == mav.MAVLINK_MSG_ID_ATTITUDE:
                m.attitude_send(self._boot_ms(), roll, pitch, yaw, 0.0, 0.0, st.yaw_rate_rad_s)
            else:
                q = quat_from_euler(roll, pitch, yaw)
                m.attitude_quaternion_send(self._boot_ms(), *q, 0.0, 0.0, st.yaw_rate_rad_s, [0, 0, 0, 0])
        elif msgid == mav.MAVLINK_MSG_ID_HOME_POSITION:
            home = ap.home_ned_m
            lat, lon, h = self.geodetic(home)
            m.home_position_send(int(lat * 1e7), int(lon * 1e7), int(h * 1000), *[float(x) for x in home],
                                 [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self._usec())
        elif msgid == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            m.extended_sys_state_send(mav.MAV_VTOL_STATE_UNDEFINED, ap.landed_state)
        elif msgid == mav.MAVLINK_MSG_ID_BATTERY_STATUS:
            volt = int(self._voltage_v() * 1000)
            m.battery_status_send(0, mav.MAV_BATTERY_FUNCTION_ALL, mav.MAV_BATTERY_TYPE_LIPO, 32767,
                                  [volt] + [65535] * 9, 1000 if ap.armed else 100, -1, -1,
                                  int(round(ap.battery_remaining * 100)), 0,
                                  self._charge_state(), [0, 0, 0, 0], 0, 0)
        elif msgid == mav.MAVLINK_MSG_ID_ALTITUDE:
            up_true = -st.position_m[2]
            lat, lon, h = self.geodetic(pos)
            baro = ap.baro.measure(up_true)
            m.altitude_send(self._usec(), float(baro + self.frame.origin_h_m), float(h), float(-pos[2]),
                            float(ap.rel_alt_m()), float(-pos[2]), float(max(up_true, 0.0)))
        elif msgid == mav.MAVLINK_MSG_ID_VFR_HUD:
            lat, lon, h = self.geodetic(pos)
            m.vfr_hud_send(float("nan"), float(math.hypot(vel[0], vel[1])), int(ap.yaw_deg() % 360),
                           50 if ap.armed else 0, float(h), float(-vel[2]))
        elif msgid == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                    | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
            m.autopilot_version_send(caps, (1 << 24) | (16 << 16) | (0xFF), 0, 0, 0, [0] * 8, [0] * 8,
                                     [0] * 8, 0, 0, 0x1234567 + self.sysid)
        elif msgid in (mav.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION, mav.MAVLINK_MSG_ID_GIMBAL_DEVICE_INFORMATION):
            caps = (mav.GIMBAL_MANAGER_CAP_FLAGS_HAS_PITCH_AXIS | mav.GIMBAL_MANAGER_CAP_FLAGS_HAS_YAW_AXIS
                    | mav.GIMBAL_MANAGER_CAP_FLAGS_HAS_YAW_FOLLOW | mav.GIMBAL_MANAGER_CAP_FLAGS_HAS_YAW_LOCK
                    | mav.GIMBAL_MANAGER_CAP_FLAGS_HAS_PITCH_FOLLOW)
            g = ap.gimbal
            lim = (0.0, 0.0, math.radians(g.PITCH_RANGE_DEG[0]), math.radians(g.PITCH_RANGE_DEG[1]),
                   math.radians(g.YAW_RANGE_DEG[0]), math.radians(g.YAW_RANGE_DEG[1]))
            if msgid == mav.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION:
                # PX4 architecture: the autopilot is the gimbal manager of device 154
                m.gimbal_manager_information_send(self._boot_ms(), caps, GIMBAL_COMPID, *lim)
            else:
                self.gmav.gimbal_device_information_send(self._boot_ms(), b"inspector", b"sim-gimbal", b"",
                                                         1, 1, 0x154, caps & 0xFFFF, 0, *lim)
        elif msgid == mav.MAVLINK_MSG_ID_GIMBAL_MANAGER_STATUS:
            m.gimbal_manager_status_send(self._boot_ms(), 0, GIMBAL_COMPID, *self._gimbal_primary, 0, 0)
        elif msgid == mav.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS:
            g = ap.gimbal
            q = quat_from_euler(0.0, math.radians(g.pitch_deg), math.radians(g.yaw_rel_deg))
            self.gmav.gimbal_device_attitude_status_send(
                0, 0, self._boot_ms(), mav.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME
                | (mav.GIMBAL_DEVICE_FLAGS_YAW_LOCK if g.yaw_lock else 0), q,
                float("nan"), float("nan"), float("nan"), 0, st.yaw_rad, st.yaw_rate_rad_s, 0)
        else:
            return False
        self._count(msgid)
        return True

    def _voltage_v(self) -> float:
        return 4 * (3.5 + 0.7 * self.ap.battery_remaining)

    def _charge_state(self) -> int:
        r, p = self.ap.battery_remaining, self.ap.params
        if r < p["BAT_EMERGEN_THR"]:
            return mav.MAV_BATTERY_CHARGE_STATE_EMERGENCY
        if r < p["BAT_CRIT_THR"]:
            return mav.MAV_BATTERY_CHARGE_STATE_CRITICAL
        if r < p["BAT_LOW_THR"]:
            return mav.MAV_BATTERY_CHARGE_STATE_LOW
        return mav.MAV_BATTERY_CHARGE_STATE_OK

    # -- receiving ----------------------------------------------------------------------
    def poll(self, max_msgs: int = 200) -> None:
        """Handle the pending incoming messages (non-blocking)."""
        for _ in range(max_msgs):
            try:
                msg = self.conn.recv_msg()
            except (ConnectionRefusedError, OSError):
                return
            if msg is None:
                return
            if not self.link_up():
                continue        # link loss: drop everything
            self.n_received += 1
            try:
                self.handle(msg)
            except (ValueError, TypeError, struct.error) as exc:
                self.statustext(f"bad {msg.get_type()}: {exc}"[:50], mav.MAV_SEVERITY_WARNING)

    def _for_us(self, msg, comp_ok=(0, 1)) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.sysid) and tc in comp_ok

    def handle(self, msg) -> None:
        t = msg.get_type()
        ap = self.ap
        if t == "HEARTBEAT":
            if msg.type == mav.MAV_TYPE_GCS or msg.get_srcComponent() == mav.MAV_COMP_ID_MISSIONPLANNER:
                self.last_gcs_heartbeat_s = ap.t_s
                ap.last_gcs_heartbeat_s = ap.t_s
        elif t in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(msg)
        elif t == "SET_POSITION_TARGET_LOCAL_NED" and self._for_us(msg):
            self._offboard_local(msg)
        elif t == "SET_POSITION_TARGET_GLOBAL_INT" and self._for_us(msg):
            self._offboard_global(msg)
        elif t == "PARAM_REQUEST_LIST" and self._for_us(msg):
            for i, name in enumerate(self._param_names):
                self._send_param(name, i)
        elif t == "PARAM_REQUEST_READ" and self._for_us(msg):
            name = msg.param_id if msg.param_index < 0 else (
                self._param_names[msg.param_index] if msg.param_index < len(self._param_names) else "")
            if name in ap.params:
                self._send_param(name, self._param_names.index(name))
        elif t == "PARAM_SET" and self._for_us(msg):
            if msg.param_id in ap.params:
                ap.set_param(msg.param_id, _param_decode(msg.param_value, msg.param_type))
                self._send_param(msg.param_id, self._param_names.index(msg.param_id))
        elif t == "GIMBAL_MANAGER_SET_ATTITUDE" and self._for_us(msg, (0, 1, GIMBAL_COMPID)):
            roll, pitch, yaw = euler_from_quat(msg.q)
            lock = bool(msg.flags & mav.GIMBAL_MANAGER_FLAGS_YAW_LOCK)
            if all(math.isnan(x) for x in msg.q):
                ap.gimbal.command(math.nan, math.nan, lock, ap.yaw_deg(),
                                  math.degrees(msg.angular_velocity_y), math.degrees(msg.angular_velocity_z))
            else:
                ap.gimbal.command(math.degrees(pitch), math.degrees(yaw), lock, ap.yaw_deg())

    def _send_param(self, name: str, index: int) -> None:
        value, ptype = _param_encode(self.ap.params[name], PX4_PARAMS[name][1])
        self.mav.param_value_send(name.encode(), value, ptype, len(self._param_names), index)

    def _ack(self, msg, result: int, compid: int = 1) -> None:
        enc = self.gmav if compid == GIMBAL_COMPID else self.mav
        enc.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _command(self, msg) -> None:
        ap = self.ap
        if msg.target_system not in (0, self.sysid):
            return
        comp = msg.target_component
        cmd = msg.command
        is_int = msg.get_type() == "COMMAND_INT"
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        if is_int:
            p += [msg.x, msg.y, msg.z]
        else:
            p += [msg.param5, msg.param6, msg.param7]
        gimbal_cmds = (mav.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, mav.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE)
        if comp == GIMBAL_COMPID and cmd not in gimbal_cmds and cmd not in (
                mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_SET_MESSAGE_INTERVAL):
            self._ack(msg, UNSUPPORTED, GIMBAL_COMPID)
            return
        if comp not in (0, 1, GIMBAL_COMPID):
            return
        reply_comp = GIMBAL_COMPID if comp == GIMBAL_COMPID else 1
        if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            force = _int(p[1]) == 21196
            r = ap.arm(force) if p[0] > 0.5 else ap.disarm(force)
            self._ack(msg, r)
        elif cmd == mav.MAV_CMD_NAV_TAKEOFF:
            alt_rel = math.nan
            if not math.isnan(p[6]) and not is_int:
                alt_rel = p[6] - self.geodetic(ap.home_ned_m)[2]
            self._ack(msg, ap.takeoff(alt_rel))
        elif cmd == mav.MAV_CMD_NAV_LAND:
            self._ack(msg, ap.land())
        elif cmd == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self._ack(msg, ap.rtl())
        elif cmd == mav.MAV_CMD_DO_REPOSITION:
            if is_int:
                lat, lon = p[4] * 1e-7, p[5] * 1e-7
            else:
                lat, lon = p[4], p[5]
            alt = p[6]
            if math.isnan(lat) or math.isnan(lon) or (is_int and msg.x == 0 and msg.y == 0):
                north = east = math.nan
                ned_alt = math.nan
                if not math.isnan(alt):
                    ned_alt = alt - self.geodetic(ap.home_ned_m)[2]
            else:
                ned = self.ned_from_geodetic(lat, lon, alt if not math.isnan(alt) else 0.0)
                north, east = ned[0], ned[1]
                ned_alt = math.nan if math.isnan(alt) else float(ap.home_ned_m[2] - ned[2])
            yaw = p[3]     # PX4 takes DO_REPOSITION param4 in radians (and MAVSDK sends radians)
            self._ack(msg, ap.reposition(north, east, ned_alt, yaw))
        elif cmd == mav.MAV_CMD_DO_SET_MODE:
            base = _int(p[0])
            if not base & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                self._ack(msg, UNSUPPORTED)
                return
            self._ack(msg, ap.set_mode((_int(p[1]), _int(p[2]))))
        elif cmd == mav.MAV_CMD_REQUEST_MESSAGE:
            want = _int(p[0], -1)
            if comp == GIMBAL_COMPID:
                ok = want in (mav.MAVLINK_MSG_ID_GIMBAL_DEVICE_INFORMATION,
                              mav.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS)
                self._ack(msg, ACCEPTED if ok else UNSUPPORTED, GIMBAL_COMPID)
                if ok:
                    self.send(want)
                return
            ok = self._can_send(want) and want not in (mav.MAVLINK_MSG_ID_GIMBAL_DEVICE_INFORMATION,
                                                       mav.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS)
            self._ack(msg, ACCEPTED if ok else UNSUPPORTED)
            if ok:
                self.send(want)
        elif cmd == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(msg, ACCEPTED)
            self.send(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        elif cmd == mav.MAV_CMD_GET_HOME_POSITION:
            self._ack(msg, ACCEPTED)
            self.send(mav.MAVLINK_MSG_ID_HOME_POSITION)
        elif cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            want, us = _int(p[0], -1), p[1]
            if not self._can_send(want):
                self._ack(msg, UNSUPPORTED)
                return
            if us < 0:
                self.intervals_s[want] = 0.0
            elif us == 0:
                self.intervals_s[want] = DEFAULT_INTERVALS_S.get(want, 1.0)
            else:
                self.intervals_s[want] = max(us * 1e-6, 0.002)
            self._next_s[want] = 0.0
            self._ack(msg, ACCEPTED)
        elif cmd == mav.MAV_CMD_DO_CHANGE_SPEED:
            if p[1] > 0:
                ap.set_param("MPC_XY_CRUISE", p[1])
            self._ack(msg, ACCEPTED)
        elif cmd == mav.MAV_CMD_INJECT_FAILURE:
            self._ack(msg, self._inject_failure(_int(p[0], -1), _int(p[1], -1)))
        elif cmd == mav.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE:
            sysid, compid = _int(p[0], -1), _int(p[1], 0)
            if sysid == -2:     # "me"
                sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
            if sysid >= 0:
                self._gimbal_primary = (sysid, compid)
            self._ack(msg, ACCEPTED, reply_comp)
        elif cmd == mav.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW:
            flags = _int(p[4])
            ap.gimbal.command(p[0], p[1], bool(flags & mav.GIMBAL_MANAGER_FLAGS_YAW_LOCK), ap.yaw_deg(),
                              p[2], p[3])
            self._ack(msg, ACCEPTED, reply_comp)
        else:
            self._ack(msg, UNSUPPORTED)

    def _can_send(self, msgid: int) -> bool:
        return msgid in DEFAULT_INTERVALS_S or msgid in (
            mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, mav.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION,
            mav.MAVLINK_MSG_ID_GIMBAL_DEVICE_INFORMATION)

    def _inject_failure(self, unit: int, ftype: int) -> int:
        """MAV_CMD_INJECT_FAILURE as PX4 (needs SYS_FAILURE_EN = 1)."""
        ap = self.ap
        if int(ap.params["SYS_FAILURE_EN"]) != 1:
            ap.events.append("Failure injection disabled (SYS_FAILURE_EN)")
            return DENIED
        if unit == mav.FAILURE_UNIT_SENSOR_GPS:
            if ftype == mav.FAILURE_TYPE_OK:
                ap.gnss.set_on()
            elif ftype == mav.FAILURE_TYPE_OFF:
                ap.gnss.set_off(ap.t_s, math.inf)
            elif ftype == mav.FAILURE_TYPE_WRONG:
                ap.gnss.add_jump(5.0)
            else:
                return UNSUPPORTED
            return ACCEPTED
        if unit == mav.FAILURE_UNIT_SYSTEM_BATTERY and ftype in (mav.FAILURE_TYPE_OFF, mav.FAILURE_TYPE_WRONG):
            ap.battery_low()
            return ACCEPTED
        return UNSUPPORTED

    # -- offboard -----------------------------------------------------------------------
    def _yaw_from(self, msg) -> tuple[float, float]:
        m = msg.type_mask
        yaw = math.nan if m & mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE else float(msg.yaw)
        rate = math.nan if m & mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE else float(msg.yaw_rate)
        return yaw, rate

    def _offboard_local(self, msg) -> None:
        m = msg.type_mask
        pos = [math.nan if m & bit else float(v) for bit, v in
               ((1, msg.x), (2, msg.y), (4, msg.z))]
        vel = [math.nan if m & bit else float(v) for bit, v in
               ((8, msg.vx), (16, msg.vy), (32, msg.vz))]
        if msg.coordinate_frame == mav.MAV_FRAME_BODY_NED:
            y = self.ap.true_state.yaw_rad
            c, s = math.cos(y), math.sin(y)
            vel = [c * vel[0] - s * vel[1], s * vel[0] + c * vel[1], vel[2]]
            pos = [math.nan] * 3
        elif msg.coordinate_frame == mav.MAV_FRAME_LOCAL_OFFSET_NED:
            cur = self.ap.est_position_m()
            pos = [cur[i] + pos[i] for i in range(3)]
        elif msg.coordinate_frame != mav.MAV_FRAME_LOCAL_NED:
            return
        yaw, rate = self._yaw_from(msg)
        self.ap.offboard_setpoint(Setpoint(tuple(pos), tuple(vel), yaw, rate))

    def _offboard_global(self, msg) -> None:
        m = msg.type_mask
        ap = self.ap
        vel = [math.nan if m & bit else float(v) for bit, v in ((8, msg.vx), (16, msg.vy), (32, msg.vz))]
        if m & 7 == 7:
            pos = [math.nan] * 3
        else:
            lat, lon = msg.lat_int * 1e-7, msg.lon_int * 1e-7
            home_h = self.geodetic(ap.home_ned_m)[2]
            if msg.coordinate_frame in (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT):
                h = home_h + msg.alt
            elif msg.coordinate_frame in (mav.MAV_FRAME_GLOBAL_INT, mav.MAV_FRAME_GLOBAL):
                h = msg.alt
            elif msg.coordinate_frame == mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT:
                h = self.frame.origin_h_m + msg.alt     # flat terrain at the home height
            else:
                return
            ned = self.ned_from_geodetic(lat, lon, h)
            pos = [float(ned[0]), float(ned[1]), float(ned[2])]
        yaw, rate = self._yaw_from(msg)
        self.ap.offboard_setpoint(Setpoint(tuple(pos), tuple(vel), yaw, rate))

    @property
    def offboard_mode(self) -> bool:
        return self.ap.mode == MODE_OFFBOARD

    def close(self) -> None:
        self.conn.close()


__all__ = ["Px4Link", "DEFAULT_INTERVALS_S", "GIMBAL_COMPID", "quat_from_euler", "euler_from_quat",
           "quat_wxyz_from_matrix"]

"""PX4-like commander/navigator of the embedded simulator (pure, no I/O).

Holds the vehicle state machine the MAVLink layer talks to: arming, flight modes
(PX4 custom main/sub modes), takeoff, hold, reposition, land, RTL, offboard with PX4's
rules, failsafes (offboard loss, position loss, geofence), battery, auto-disarm, and
the gimbal. The controller acts on the *estimated* state (true state + navigation
error from the GNSS model), as PX4 does, so GNSS errors move the true vehicle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sitl.dynamics import ControlLimits, Multirotor, Setpoint, WindModel, euler_from_matrix
from sitl.sensors import BaroModel, GnssModel

# PX4 custom modes (main, sub)
MODE_MANUAL = (1, 0)
MODE_ALTCTL = (2, 0)
MODE_POSCTL = (3, 0)
MODE_READY = (4, 1)
MODE_TAKEOFF = (4, 2)
MODE_HOLD = (4, 3)
MODE_MISSION = (4, 4)
MODE_RTL = (4, 5)
MODE_LAND = (4, 6)
MODE_OFFBOARD = (6, 0)

LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 1, 2, 3, 4

# PX4 parameter name -> (default, is_int)
PX4_PARAMS: dict[str, tuple[float, bool]] = {
    "COM_OF_LOSS_T": (1.0, False),
    "COM_OBL_RC_ACT": (0, True),
    "COM_DL_LOSS_T": (10, True),
    "NAV_DLL_ACT": (0, True),
    "COM_DISARM_LAND": (2.0, False),
    "COM_DISARM_PRFLT": (10.0, False),
    "COM_LOW_BAT_ACT": (3, True),
    "BAT_LOW_THR": (0.15, False),
    "BAT_CRIT_THR": (0.07, False),
    "BAT_EMERGEN_THR": (0.05, False),
    "MPC_XY_VEL_MAX": (12.0, False),
    "MPC_XY_CRUISE": (5.0, False),
    "MPC_Z_VEL_MAX_UP": (3.0, False),
    "MPC_Z_VEL_MAX_DN": (1.5, False),
    "MPC_ACC_HOR_MAX": (3.0, False),
    "MPC_JERK_MAX": (8.0, False),
    "MPC_TILTMAX_AIR": (45.0, False),
    "MPC_LAND_SPEED": (0.7, False),
    "MPC_LAND_ALT1": (10.0, False),
    "MPC_LAND_ALT2": (5.0, False),
    "MPC_TKO_SPEED": (1.5, False),
    "MPC_YAWRAUTO_MAX": (60.0, False),
    "RTL_RETURN_ALT": (30.0, False),
    "RTL_DESCEND_ALT": (30.0, False),
    "GF_MAX_HOR_DIST": (0.0, False),
    "GF_MAX_VER_DIST": (0.0, False),
    "GF_ACTION": (2, True),
    "MIS_TAKEOFF_ALT": (2.5, False),
    "SYS_FAILURE_EN": (0, True),
    "EKF2_NOAID_TOUT": (5000000, True),
}


@dataclass(frozen=True, slots=True)
class GimbalState:
    """Gimbal angles: pitch and roll in the earth frame, yaw relative to the vehicle [deg]."""

    pitch_deg: float
    yaw_rel_deg: float
    roll_deg: float = 0.0


class Gimbal:
    """Two-axis gimbal with rate limits and range limits (DJI H20T-like)."""

    PITCH_RANGE_DEG = (-90.0, 30.0)
    YAW_RANGE_DEG = (-180.0, 180.0)

    def __init__(self, max_rate_deg_s: float = 90.0) -> None:
        self.max_rate_deg_s = max_rate_deg_s
        self.pitch_deg, self.yaw_rel_deg = 0.0, 0.0
        self.target_pitch_deg, self.target_yaw_rel_deg = 0.0, 0.0
        self.yaw_lock = False           # yaw target absolute (earth) instead of vehicle-relative
        self.target_yaw_abs_deg = 0.0
        self.rate_pitch_deg_s = math.nan
        self.rate_yaw_deg_s = math.nan

    def command(self, pitch_deg: float, yaw_deg: float, yaw_lock: bool, vehicle_yaw_deg: float,
                pitch_rate_deg_s: float = math.nan, yaw_rate_deg_s: float = math.nan) -> None:
        """Angles NaN: keep (or move at the given rate)."""
        if not math.isnan(pitch_deg):
            self.target_pitch_deg = min(max(pitch_deg, self.PITCH_RANGE_DEG[0]), self.PITCH_RANGE_DEG[1])
            self.rate_pitch_deg_s = math.nan
        elif not math.isnan(pitch_rate_deg_s):
            self.rate_pitch_deg_s = pitch_rate_deg_s
        if not math.isnan(yaw_deg):
            self.yaw_lock = yaw_lock
            if yaw_lock:
                self.target_yaw_abs_deg = yaw_deg
            else:
                self.target_yaw_rel_deg = _wrap_deg(yaw_deg)
            self.rate_yaw_deg_s = math.nan
        elif not math.isnan(yaw_rate_deg_s):
            self.rate_yaw_deg_s = yaw_rate_deg_s

    def step(self, dt_s: float, vehicle_yaw_deg: float) -> None:
        r = self.max_rate_deg_s * dt_s
        if not math.isnan(self.rate_pitch_deg_s):
            self.target_pitch_deg = min(max(self.target_pitch_deg + self.rate_pitch_deg_s * dt_s,
                                            self.PITCH_RANGE_DEG[0]), self.PITCH_RANGE_DEG[1])
        if not math.isnan(self.rate_yaw_deg_s):
            self.target_yaw_rel_deg = _wrap_deg(self.target_yaw_rel_deg + self.rate_yaw_deg_s * dt_s)
        self.pitch_deg += min(max(self.target_pitch_deg - self.pitch_deg, -r), r)
        tgt = (_wrap_deg(self.target_yaw_abs_deg - vehicle_yaw_deg) if self.yaw_lock
               else self.target_yaw_rel_deg)
        self.yaw_rel_deg = _wrap_deg(self.yaw_rel_deg + min(max(_wrap_deg(tgt - self.yaw_rel_deg), -r), r))

    def state(self) -> GimbalState:
        return GimbalState(self.pitch_deg, self.yaw_rel_deg, 0.0)


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


class Autopilot:
    """The simulated PX4: modes, commands and failsafes over a `Multirotor`.

    Parameters
    ----------
    gnss, baro : sensor models; wind : wind model; seed : random seed of the estimator
    """

    def __init__(self, gnss: GnssModel | None = None, baro: BaroModel | None = None,
                 wind: WindModel | None = None, seed: int = 0) -> None:
        self.params: dict[str, float] = {k: v for k, (v, _) in PX4_PARAMS.items()}
        self.vehicle = Multirotor(self._limits(), wind)
        self.gnss = gnss or GnssModel(seed=seed + 1)
        self.baro = baro or BaroModel(seed=seed + 2)
        self.gimbal = Gimbal()
        self._rng = np.random.default_rng(seed)
        self.t_s = 0.0
        self.armed = False
        self.mode = MODE_HOLD
        self.landed_state = LANDED_ON_GROUND
        self.est_err_m = self.gnss.error_m().copy()
        self.est_err_m[2] = 0.0
        self.home_ned_m = np.zeros(3)            # home in the estimated local frame
        self.global_ok = True
        self._last_gnss_s = 0.0
        self._hold_target = np.zeros(3)
        self._hold_yaw = 0.0
        self._takeoff_alt_m = 2.5
        self._offboard_sp: Setpoint | None = None
        self._offboard_sp_t_s = -math.inf
        self._offboard_rx: list[float] = []      # receive times for the rate check
        self._armed_t_s = -math.inf
        self._ground_since_s = 0.0
        self._landed_at_s = -math.inf
        self._flew = False
        self._rtl_phase = "climb"
        self._rtl_alt_m = 0.0
        self.battery_remaining = 1.0
        self.battery_capacity_s = 25 * 60.0       # hover endurance
        self.failsafe = False
        self.geofence_breached = False
        self.events: list[str] = []              # STATUSTEXT to send (drained by the link)
        self.last_cmd_t_s = 0.0
        self.last_gcs_heartbeat_s = -math.inf
        self._dl_lost = False

    # -- parameters ---------------------------------------------------------------------
    def _limits(self) -> ControlLimits:
        p = self.params
        return ControlLimits(xy_vel_max_m_s=p["MPC_XY_VEL_MAX"], z_vel_max_up_m_s=p["MPC_Z_VEL_MAX_UP"],
                             z_vel_max_dn_m_s=p["MPC_Z_VEL_MAX_DN"], acc_hor_max_m_s2=p["MPC_ACC_HOR_MAX"],
                             jerk_max_m_s3=p["MPC_JERK_MAX"], tilt_max_deg=p["MPC_TILTMAX_AIR"],
                             yaw_rate_max_deg_s=p["MPC_YAWRAUTO_MAX"])

    def set_param(self, name: str, value: float) -> bool:
        """Set a known parameter; False if unknown or rejected by the limits."""
        if name not in self.params:
            return False
        old = self.params[name]
        self.params[name] = int(value) if PX4_PARAMS[name][1] else float(value)
        try:
            self.vehicle.with_limits(self._limits())
        except ValueError:
            self.params[name] = old
            return False
        return True

    # -- estimated state ----------------------------------------------------------------
    @property
    def true_state(self):
        return self.vehicle.state

    def est_position_m(self) -> np.ndarray:
        return self.vehicle.state.position_m + self.est_err_m

    def est_velocity_m_s(self) -> np.ndarray:
        return self.vehicle.state.velocity_m_s.copy()

    def yaw_deg(self) -> float:
        return math.degrees(self.vehicle.state.yaw_rad)

    def euler_rad(self) -> tuple[float, float, float]:
        return euler_from_matrix(self.vehicle.attitude())

    def rel_alt_m(self) -> float:
        return float(self.home_ned_m[2] - self.est_position_m()[2])

    @property
    def armable(self) -> bool:
        return self.global_ok and not self.armed and self.battery_remaining > self.params["BAT_CRIT_THR"]

    @property
    def in_air(self) -> bool:
        return self.landed_state != LANDED_ON_GROUND

    # -- commands (return a MAV_RESULT: 0 accepted, 1 temporarily rejected, 2 denied, 4 failed) --
    def arm(self, force: bool = False) -> int:
        if self.armed:
            return 0
        if not force and not self.armable:
            self.events.append("Arming denied: resolve system health failures")
            return 1
        self.armed = True
        self._armed_t_s = self.t_s
        self._flew = False
        self.home_ned_m = self.est_position_m().copy()
        self._hold_target = self.est_position_m().copy()
        self._hold_yaw = self.vehicle.state.yaw_rad
        if self.mode == MODE_TAKEOFF:        # takeoff requested while disarmed: go now
            self._hold_target = np.array([self._hold_target[0], self._hold_target[1],
                                          self.home_ned_m[2] - self._takeoff_alt_m])
            self.landed_state = LANDED_TAKEOFF
        elif self.mode != MODE_OFFBOARD:
            self.mode = MODE_HOLD
        self.events.append("Armed by external command")
        return 0

    def disarm(self, force: bool = False) -> int:
        if not self.armed:
            return 0
        if self.in_air and not force:
            return 1
        self.armed = False
        self.events.append("Disarmed by external command" if not force else "Disarmed (forced)")
        return 0

    def takeoff(self, alt_rel_m: float = math.nan) -> int:
        """PX4 accepts takeoff while disarmed too (the mode switches; it climbs once armed)."""
        if not self.global_ok:
            return 1
        alt = self.params["MIS_TAKEOFF_ALT"] if math.isnan(alt_rel_m) else alt_rel_m
        self._takeoff_alt_m = alt
        p = self.est_position_m()
        self._hold_target = np.array([p[0], p[1], self.home_ned_m[2] - alt])
        self._hold_yaw = self.vehicle.state.yaw_rad
        self.mode = MODE_TAKEOFF
        if self.armed:
            self.landed_state = LANDED_TAKEOFF
        self.failsafe = False
        return 0

    def hold(self) -> int:
        if not self.global_ok:
            return 1
        self._enter_hold()
        return 0

    def _enter_hold(self) -> None:
        v = self.est_velocity_m_s()
        # PX4 brakes to a stop: hold where the braking ends
        brake = v * np.abs(v) / (2 * self.params["MPC_ACC_HOR_MAX"])
        self._hold_target = self.est_position_m() + np.array([brake[0], brake[1], 0.0])
        self._hold_yaw = self.vehicle.state.yaw_rad
        self.mode = MODE_HOLD

    def land(self) -> int:
        if not self.armed:
            return 1
        p = self.est_position_m()
        self._hold_target = p.copy()
        self.mode = MODE_LAND
        return 0

    def rtl(self) -> int:
        if not self.armed or not self.global_ok:
            return 1
        self.mode = MODE_RTL
        self._rtl_phase = "climb"
        self._rtl_alt_m = max(self.rel_alt_m(), self.params["RTL_RETURN_ALT"])
        return 0

    def reposition(self, north_m: float, east_m: float, rel_alt_m: float, yaw_rad: float) -> int:
        if not self.armed or not self.global_ok:
            return 1
        p = self.est_position_m()
        self._hold_target = np.array([p[0] if math.isnan(north_m) else north_m,
                                      p[1] if math.isnan(east_m) else east_m,
                                      p[2] if math.isnan(rel_alt_m) else self.home_ned_m[2] - rel_alt_m])
        if not math.isnan(yaw_rad):
            self._hold_yaw = yaw_rad
        self.mode = MODE_HOLD
        return 0

    def offboard_available(self) -> bool:
        """PX4: offboard selectable only while setpoints arrive: the newest one must be younger
        than 0.5 s (i.e. a stream of >= 2 Hz) and than COM_OF_LOSS_T."""
        age = self.t_s - self._offboard_sp_t_s
        return self._offboard_sp is not None and age <= min(0.5, self.params["COM_OF_LOSS_T"])

    def set_mode(self, mode: tuple[int, int]) -> int:
        if mode == MODE_OFFBOARD:
            if not self.offboard_available():
                self.events.append("Switching to Offboard is currently not available")
                return 1
            if not self.global_ok:
                return 1
            self.mode = MODE_OFFBOARD
            self.failsafe = False
            return 0
        if mode == MODE_HOLD:
            return self.hold()
        if mode == MODE_LAND:
            return self.land()
        if mode == MODE_RTL:
            return self.rtl()
        if mode == MODE_TAKEOFF:
            return self.takeoff()
        if mode in (MODE_POSCTL, MODE_ALTCTL, MODE_MANUAL):
            # no RC in SITL: PX4 refuses manual modes without manual control input
            self.events.append("Switching to mode is currently not available (no RC)")
            return 1
        if mode == MODE_MISSION:
            return 1
        return 3

    def offboard_setpoint(self, sp: Setpoint) -> None:
        self._offboard_sp = sp
        self._offboard_sp_t_s = self.t_s
        self._offboard_rx.append(self.t_s)
        if len(self._offboard_rx) > 50:
            del self._offboard_rx[:-50]

    def battery_low(self, remaining: float = 0.14) -> None:
        self.battery_remaining = min(self.battery_remaining, remaining)

    # -- the loop -----------------------------------------------------------------------
    def _setpoint(self) -> tuple[Setpoint, bool]:
        """Setpoint in the *estimated* frame and whether thrust is on."""
        p = self.params
        if not self.armed:
            return Setpoint(), False
        if self.mode == MODE_OFFBOARD and self._offboard_sp is not None:
            return self._offboard_sp, True
        if self.mode == MODE_TAKEOFF:
            if self.landed_state == LANDED_ON_GROUND:
                return Setpoint(velocity_m_s=(0.0, 0.0, 0.0)), True
            # climb at MPC_TKO_SPEED, then capture the altitude with the position loop
            dz = self._hold_target[2] - self.est_position_m()[2]
            vz = max(-p["MPC_TKO_SPEED"], min(p["MPC_TKO_SPEED"], dz * self.params["MPC_TKO_SPEED"]))
            return Setpoint(position_m=(self._hold_target[0], self._hold_target[1], math.nan),
                            velocity_m_s=(0.0, 0.0, vz), yaw_rad=self._hold_yaw), True
        if self.mode == MODE_HOLD:
            if self.landed_state == LANDED_ON_GROUND:
                return Setpoint(velocity_m_s=(0.0, 0.0, 0.0)), True
            return Setpoint(position_m=tuple(self._hold_target), yaw_rad=self._hold_yaw), True
        if self.mode in (MODE_LAND, MODE_POSCTL, MODE_ALTCTL, MODE_MANUAL) or (
                self.mode == MODE_RTL and self._rtl_phase == "land"):
            # manual modes without RC input: PX4 descends (failsafe "Descend")
            alt = self.rel_alt_m()
            vz = p["MPC_LAND_SPEED"] if alt < p["MPC_LAND_ALT2"] else p["MPC_Z_VEL_MAX_DN"]
            if self.global_ok:
                return Setpoint(position_m=(self._hold_target[0], self._hold_target[1], math.nan),
                                velocity_m_s=(0.0, 0.0, vz), yaw_rad=self._hold_yaw), True
            return Setpoint(velocity_m_s=(0.0, 0.0, vz)), True
        if self.mode == MODE_RTL:
            home = self.home_ned_m
            pos = self.est_position_m()
            z_ret = home[2] - self._rtl_alt_m
            if self._rtl_phase == "climb":
                if pos[2] <= z_ret + 0.5:
                    self._rtl_phase = "return"
                return Setpoint(position_m=(pos[0], pos[1], z_ret)), True
            if self._rtl_phase == "return":
                d = home[:2] - pos[:2]
                dist = float(np.linalg.norm(d))
                if dist < 0.5:
                    self._rtl_phase = "land"
                    self._hold_target = np.array([home[0], home[1], pos[2]])
                v = np.zeros(2) if dist < 1e-6 else d / dist * min(p["MPC_XY_CRUISE"], 0.9 * dist)
                return Setpoint(position_m=(math.nan, math.nan, z_ret),
                                velocity_m_s=(v[0], v[1], math.nan)), True
        return Setpoint(position_m=tuple(self._hold_target)), True

    def _failsafes(self) -> None:
        p = self.params
        if not self.armed:
            return
        if self.mode == MODE_OFFBOARD and self.t_s - self._offboard_sp_t_s > p["COM_OF_LOSS_T"]:
            self.failsafe = True
            act = int(p["COM_OBL_RC_ACT"])
            self.events.append("Failsafe activated: no offboard")
            # PX4 (probed): with Position/Altitude/Manual (0, 1, 2) and no RC the heartbeat shows
            # that manual mode, system status CRITICAL, and the vehicle descends and lands
            if act == 3:
                self.rtl()
            elif act == 4:
                self.land()
            elif act == 5:
                self._enter_hold()
            elif act == 7:
                self.disarm(force=True)
            else:
                self.mode = {0: MODE_POSCTL, 1: MODE_ALTCTL, 2: MODE_MANUAL}.get(act, MODE_POSCTL)
                self._hold_target = self.est_position_m().copy()
            if self.mode == MODE_OFFBOARD:
                self.land()
        if not self.global_ok and self.in_air and self.mode in (MODE_HOLD, MODE_OFFBOARD, MODE_RTL, MODE_TAKEOFF):
            # once per loss: the mode changes to LAND below
            self.failsafe = True
            self.events.append("Failsafe activated: no global position, descending")
            self.land()
        # data link loss (NAV_DLL_ACT: 0 off, 1 hold, 2 RTL, 3 land, 6 disarm) after COM_DL_LOSS_T
        dll = int(p["NAV_DLL_ACT"])
        if dll and math.isfinite(self.last_gcs_heartbeat_s) and self.in_air:
            lost = self.t_s - self.last_gcs_heartbeat_s > p["COM_DL_LOSS_T"]
            if lost and not self._dl_lost:
                self._dl_lost = True
                self.failsafe = True
                self.events.append("Failsafe activated: no connection to ground station")
                {1: self._enter_hold, 2: self.rtl, 3: self.land}.get(dll, lambda: self.disarm(force=True))()
            elif not lost:
                self._dl_lost = False
        gf = p["GF_MAX_HOR_DIST"]
        if gf > 0 and self.in_air:
            d = float(np.linalg.norm(self.est_position_m()[:2] - self.home_ned_m[:2]))
            if d > gf and not self.geofence_breached:
                self.geofence_breached = True
                self.events.append("Geofence violated")
                act = int(p["GF_ACTION"])
                if act == 2:
                    self._enter_hold()
                elif act == 3:
                    self.rtl()
                elif act == 5:
                    self.land()
            elif d <= gf:
                self.geofence_breached = False
        if self.battery_remaining < p["BAT_CRIT_THR"] and int(p["COM_LOW_BAT_ACT"]) in (1, 3) \
                and self.mode not in (MODE_RTL, MODE_LAND) and self.in_air:
            self.events.append("Failsafe activated: battery critical, returning")
            if self.rtl() != 0:
                self.land()

    def step(self, dt_s: float) -> None:
        """Advance the autopilot and the physics by dt_s [s]."""
        p = self.params
        self.gnss.step(self.t_s, dt_s)
        self.baro.step(dt_s)
        s = self.vehicle.state
        # navigation filter: follow the GNSS error while it is available, drift without it
        # (height from the barometer, as PX4's EKF2_HGT_REF = baro)
        if self.gnss.available(self.t_s):
            self._last_gnss_s = self.t_s
            a = 1.0 - math.exp(-dt_s / 1.5)
            self.est_err_m[:2] += a * (self.gnss.error_m()[:2] - self.est_err_m[:2])
            self.global_ok = True
        else:
            self.est_err_m[:2] += 0.3 * math.sqrt(dt_s) * self._rng.standard_normal(2)
            if self.t_s - self._last_gnss_s > p["EKF2_NOAID_TOUT"] * 1e-6:
                self.global_ok = False
        self.est_err_m[2] = -self.baro.offset_m
        self._failsafes()
        sp, thrust = self._setpoint()
        # setpoint from the estimated frame into the true frame of the physics
        pos = np.asarray(sp.position_m, float) - self.est_err_m
        sp_true = Setpoint(tuple(pos), sp.velocity_m_s, sp.yaw_rad, sp.yaw_rate_rad_s)
        self.vehicle.step(sp_true, dt_s, thrust_on=thrust)
        self.gimbal.step(dt_s, self.yaw_deg())
        # landed state, auto-disarm, mode completion
        if self.armed:
            drain = 1.0 if self.in_air else 0.15
            self.battery_remaining = max(0.0, self.battery_remaining - drain * dt_s / self.battery_capacity_s)
        if s.on_ground:
            if self._ground_since_s < 0:
                self._ground_since_s = self.t_s
            if self.landed_state in (LANDED_IN_AIR, LANDED_LANDING) and \
                    self.t_s - self._ground_since_s > 1.0:          # PX4 land detector ~1 s
                self.landed_state = LANDED_ON_GROUND
                self._landed_at_s = self.t_s
                self.events.append("Landing detected")
        else:
            self._ground_since_s = -1.0
            if self.armed:
                self._flew = True
            if self.landed_state == LANDED_ON_GROUND:
                self.landed_state = LANDED_TAKEOFF if self.mode == MODE_TAKEOFF else LANDED_IN_AIR
            if self.mode in (MODE_LAND, MODE_POSCTL, MODE_ALTCTL, MODE_MANUAL) or (
                    self.mode == MODE_RTL and self._rtl_phase == "land"):
                self.landed_state = LANDED_LANDING
            elif self.landed_state == LANDED_LANDING:
                self.landed_state = LANDED_IN_AIR
        if self.mode == MODE_TAKEOFF and self.landed_state == LANDED_TAKEOFF and not s.on_ground:
            if abs(self.est_position_m()[2] - self._hold_target[2]) < 0.3:
                self.landed_state = LANDED_IN_AIR
                self.mode = MODE_HOLD
        if self.armed and self.landed_state == LANDED_ON_GROUND and self.mode != MODE_TAKEOFF:
            if self._flew:
                if self.t_s - self._landed_at_s > p["COM_DISARM_LAND"] > 0:
                    self.armed = False
                    self.events.append("Disarmed by landing")
            elif self.t_s - self._armed_t_s > p["COM_DISARM_PRFLT"] > 0:
                self.armed = False
                self.events.append("Disarmed by auto preflight disarming")
        if not self.armed and self.mode in (MODE_LAND, MODE_RTL, MODE_TAKEOFF):
            self.mode = MODE_HOLD
        self.t_s += dt_s

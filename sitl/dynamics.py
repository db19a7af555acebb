"""Multirotor point-mass dynamics with PX4-like cascaded control (pure numpy, no I/O).

Frame: local NED relative to home [m] (x north, y east, z down), as PX4's
LOCAL_POSITION_NED. The cascade mirrors PX4's multicopter position controller:

    position error --P (MPC_XY_P / MPC_Z_P)--> velocity setpoint (+ feed-forward)
    velocity error --PI (MPC_XY_VEL_P/I_ACC)--> acceleration setpoint
    acceleration setpoint --limits (MPC_ACC_*, tilt), jerk limit--> applied acceleration

The applied acceleration plus aerodynamic drag against the air (wind) moves the point
mass. The attitude follows from the thrust vector (tilt from acceleration) and the yaw,
which is rate limited; the camera sees this attitude.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True, slots=True)
class ControlLimits:
    """PX4 multicopter position-control parameters (defaults are PX4's)."""

    xy_vel_max_m_s: float = 12.0          # MPC_XY_VEL_MAX
    z_vel_max_up_m_s: float = 3.0         # MPC_Z_VEL_MAX_UP
    z_vel_max_dn_m_s: float = 1.5         # MPC_Z_VEL_MAX_DN
    acc_hor_max_m_s2: float = 3.0         # MPC_ACC_HOR_MAX
    acc_up_max_m_s2: float = 4.0          # MPC_ACC_UP_MAX
    acc_down_max_m_s2: float = 3.0        # MPC_ACC_DOWN_MAX
    jerk_max_m_s3: float = 8.0            # MPC_JERK_MAX
    tilt_max_deg: float = 45.0            # MPC_TILTMAX_AIR
    yaw_rate_max_deg_s: float = 60.0      # MPC_YAWRAUTO_MAX (PX4 default 45..60)
    xy_p: float = 0.95                    # MPC_XY_P [1/s]
    z_p: float = 1.0                      # MPC_Z_P [1/s]
    xy_vel_p: float = 1.8                 # MPC_XY_VEL_P_ACC [1/s]
    xy_vel_i: float = 0.2                 # MPC_XY_VEL_I_ACC [1/s^2] (PX4 0.4; SIH-like creep)
    z_vel_p: float = 4.0                  # MPC_Z_VEL_P_ACC [1/s]
    z_vel_i: float = 2.0                  # MPC_Z_VEL_I_ACC [1/s^2]
    drag_per_s: float = 0.3               # linear drag coefficient / mass [1/s]

    def __post_init__(self) -> None:
        for name in ("xy_vel_max_m_s", "z_vel_max_up_m_s", "z_vel_max_dn_m_s",
                     "acc_hor_max_m_s2", "acc_up_max_m_s2", "acc_down_max_m_s2",
                     "jerk_max_m_s3", "yaw_rate_max_deg_s", "xy_p", "z_p", "xy_vel_p",
                     "z_vel_p"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ControlLimits.{name} = {getattr(self, name)!r} must be > 0")
        if not 0 < self.tilt_max_deg < 89:
            raise ValueError(f"ControlLimits.tilt_max_deg = {self.tilt_max_deg!r} not in (0, 89)")


@dataclass(frozen=True, slots=True)
class Setpoint:
    """A trajectory setpoint in local NED; NaN components are not controlled.

    position_m set and velocity_m_s set: position control with velocity feed-forward.
    position_m NaN on an axis: that axis is velocity controlled. Both NaN: hold velocity 0.
    """

    position_m: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    velocity_m_s: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    yaw_rad: float = math.nan            # NaN: keep the current yaw (or use yaw_rate)
    yaw_rate_rad_s: float = math.nan


@dataclass(slots=True)
class RigidState:
    """The true kinematic state of the vehicle (mutable, owned by `Multirotor`)."""

    t_s: float = 0.0
    position_m: np.ndarray = field(default_factory=lambda: np.zeros(3))   # NED rel. home
    velocity_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel_m_s2: np.ndarray = field(default_factory=lambda: np.zeros(3))   # applied (controller)
    yaw_rad: float = 0.0
    yaw_rate_rad_s: float = 0.0
    on_ground: bool = True


class WindModel:
    """Mean wind plus filtered-noise turbulence (first-order Gauss-Markov, Dryden-like)
    and scheduled gusts.

    Parameters
    ----------
    mean_ned_m_s : mean wind velocity (the air moving towards) in NED [m/s]
    turbulence_m_s : standard deviation of the turbulence per axis [m/s]
    correlation_s : correlation time of the turbulence [s]
    seed : random seed (deterministic for a given seed)
    """

    def __init__(self, mean_ned_m_s=(0.0, 0.0, 0.0), turbulence_m_s: float = 0.0,
                 correlation_s: float = 2.0, seed: int = 0) -> None:
        if turbulence_m_s < 0 or correlation_s <= 0:
            raise ValueError(f"WindModel: turbulence_m_s={turbulence_m_s} must be >= 0 and "
                             f"correlation_s={correlation_s} > 0")
        self.mean_ned_m_s = np.asarray(mean_ned_m_s, float).reshape(3)
        self.turbulence_m_s = float(turbulence_m_s)
        self.correlation_s = float(correlation_s)
        self._rng = np.random.default_rng(seed)
        self._turb = np.zeros(3)
        self._gusts: list[tuple[float, float, np.ndarray]] = []  # (t_start, duration, vector)

    def add_gust(self, t_start_s: float, duration_s: float, speed_m_s: float,
                 direction_rad: float | None = None) -> None:
        """Schedule a gust of `speed_m_s` from `direction_rad` (NED heading the air moves to)
        with a 1-cosine profile over `duration_s`."""
        if direction_rad is None:
            direction_rad = float(self._rng.uniform(0, 2 * math.pi))
        vec = speed_m_s * np.array([math.cos(direction_rad), math.sin(direction_rad), 0.0])
        self._gusts.append((float(t_start_s), float(duration_s), vec))

    def step(self, t_s: float, dt_s: float) -> np.ndarray:
        """Advance the turbulence by `dt_s` and return the wind at `t_s` in NED [m/s]."""
        if self.turbulence_m_s > 0:
            a = math.exp(-dt_s / self.correlation_s)
            self._turb = a * self._turb + math.sqrt(1 - a * a) * self.turbulence_m_s * \
                self._rng.standard_normal(3)
        wind = self.mean_ned_m_s + self._turb * np.array([1.0, 1.0, 0.3])
        for t0, dur, vec in self._gusts:
            if t0 <= t_s <= t0 + dur:
                wind = wind + vec * 0.5 * (1 - math.cos(2 * math.pi * (t_s - t0) / dur))
        return wind


def _clip_norm(v: np.ndarray, max_norm: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v if n <= max_norm or n == 0 else v * (max_norm / n)


def attitude_from_thrust(accel_ned_m_s2: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Rotation R_ned_from_frd of a multirotor producing `accel` (without gravity) at `yaw`.

    The body z axis (down) points opposite the specific thrust a - g, as PX4's
    bodyzToAttitude; x is as close to the yaw heading as the tilt allows.
    """
    f = np.asarray(accel_ned_m_s2, float) - np.array([0.0, 0.0, GRAVITY_M_S2])
    z_b = -f / max(np.linalg.norm(f), 1e-6)
    y_c = np.array([-math.sin(yaw_rad), math.cos(yaw_rad), 0.0])
    x_b = np.cross(y_c, z_b)
    x_b /= max(np.linalg.norm(x_b), 1e-9)
    y_b = np.cross(z_b, x_b)
    return np.column_stack([x_b, y_b, z_b])


def euler_from_matrix(r_ned_from_frd: np.ndarray) -> tuple[float, float, float]:
    """Aircraft Z-Y-X angles (roll, pitch, yaw) [rad] of R_ned_from_frd."""
    r = r_ned_from_frd
    pitch = -math.asin(max(-1.0, min(1.0, r[2, 0])))
    roll = math.atan2(r[2, 1], r[2, 2])
    yaw = math.atan2(r[1, 0], r[0, 0])
    return roll, pitch, yaw


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class Multirotor:
    """Point-mass multirotor with PX4-like cascaded position/velocity/acceleration control.

    Parameters
    ----------
    limits : control limits and gains
    wind : wind model (None: still air)
    """

    def __init__(self, limits: ControlLimits | None = None, wind: WindModel | None = None) -> None:
        self.limits = limits or ControlLimits()
        self.wind = wind or WindModel()
        self.state = RigidState()
        self._vel_int = np.zeros(3)
        self._wind_now = np.zeros(3)

    @property
    def wind_ned_m_s(self) -> np.ndarray:
        """Wind at the current time [m/s] NED."""
        return self._wind_now.copy()

    def attitude(self) -> np.ndarray:
        """R_ned_from_frd of the current state (tilt from the applied acceleration)."""
        s = self.state
        if s.on_ground:
            return attitude_from_thrust(np.zeros(3), s.yaw_rad)
        return attitude_from_thrust(s.accel_m_s2, s.yaw_rad)

    def with_limits(self, limits: ControlLimits) -> None:
        """Replace the limits (parameters changed at run time)."""
        self.limits = limits

    def _velocity_command(self, sp: Setpoint) -> np.ndarray:
        lim, s = self.limits, self.state
        pos_sp = np.asarray(sp.position_m, float)
        vel_ff = np.asarray(sp.velocity_m_s, float)
        vel_cmd = np.where(np.isnan(vel_ff), 0.0, vel_ff)
        gains = np.array([lim.xy_p, lim.xy_p, lim.z_p])
        has_pos = ~np.isnan(pos_sp)
        vel_cmd = vel_cmd + np.where(has_pos, gains * (np.nan_to_num(pos_sp) - s.position_m), 0.0)
        vel_cmd[:2] = _clip_norm(vel_cmd[:2], lim.xy_vel_max_m_s)
        vel_cmd[2] = min(max(vel_cmd[2], -lim.z_vel_max_up_m_s), lim.z_vel_max_dn_m_s)
        return vel_cmd

    def step(self, sp: Setpoint, dt_s: float, thrust_on: bool = True) -> None:
        """Advance the physics by `dt_s` [s] under setpoint `sp`.

        thrust_on False (disarmed): the vehicle falls / rests on the ground.
        """
        lim, s = self.limits, self.state
        wind = self.wind.step(s.t_s, dt_s)
        self._wind_now = wind
        if thrust_on:
            vel_cmd = self._velocity_command(sp)
            err = vel_cmd - s.velocity_m_s
            kp = np.array([lim.xy_vel_p, lim.xy_vel_p, lim.z_vel_p])
            ki = np.array([lim.xy_vel_i, lim.xy_vel_i, lim.z_vel_i])
            acc_cmd = kp * err + self._vel_int
            # no drag feed-forward: like PX4 the integrator has to learn it, so a velocity leg
            # first settles ~15 % short and then creeps up (as measured on PX4 SIH)
            hor = _clip_norm(acc_cmd[:2], min(lim.acc_hor_max_m_s2,
                                              GRAVITY_M_S2 * math.tan(math.radians(lim.tilt_max_deg))))
            saturated = not np.allclose(hor, acc_cmd[:2])
            acc_cmd[:2] = hor
            acc_cmd[2] = min(max(acc_cmd[2], -lim.acc_up_max_m_s2), lim.acc_down_max_m_s2)
            if not saturated:      # anti-windup: integrate near the setpoint only
                gate = np.abs(err) < 1.0
                self._vel_int = np.clip(self._vel_int + np.where(gate, ki * err * dt_s, 0.0), -3.0, 3.0)
            # jerk limit on the applied acceleration
            d_acc = _clip_norm(acc_cmd - s.accel_m_s2, lim.jerk_max_m_s3 * dt_s)
            s.accel_m_s2 = s.accel_m_s2 + d_acc
            # yaw, rate limited
            yaw_rate_max = math.radians(lim.yaw_rate_max_deg_s)
            if not math.isnan(sp.yaw_rad):
                rate = 2.8 * _wrap(sp.yaw_rad - s.yaw_rad)          # MC_YAW_P
            elif not math.isnan(sp.yaw_rate_rad_s):
                rate = sp.yaw_rate_rad_s
            else:
                rate = 0.0
            rate = min(max(rate, -yaw_rate_max), yaw_rate_max)
            s.yaw_rate_rad_s = rate
            s.yaw_rad = _wrap(s.yaw_rad + rate * dt_s)
            drag = -lim.drag_per_s * (s.velocity_m_s - wind)
            acc = s.accel_m_s2 + drag
        else:
            s.accel_m_s2 = np.zeros(3)
            self._vel_int = np.zeros(3)
            s.yaw_rate_rad_s = 0.0
            acc = np.array([0.0, 0.0, GRAVITY_M_S2]) - lim.drag_per_s * s.velocity_m_s
        if s.on_ground:
            # the ground holds the vehicle until the thrust lifts it (climb commanded)
            if acc[2] < -0.05:
                s.on_ground = False
            else:
                acc = np.zeros(3)
                s.velocity_m_s = np.zeros(3)
        s.velocity_m_s = s.velocity_m_s + acc * dt_s
        s.position_m = s.position_m + s.velocity_m_s * dt_s
        if s.position_m[2] >= 0.0 and not s.on_ground:
            s.position_m[2] = 0.0
            if s.velocity_m_s[2] > 0:
                s.on_ground = True
                s.velocity_m_s = np.zeros(3)
                s.accel_m_s2 = np.zeros(3)
                self._vel_int = np.zeros(3)
        s.t_s += dt_s

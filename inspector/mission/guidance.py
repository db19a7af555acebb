"""Vision-closed-loop guidance along a row.

The plan gives the camera path in the plant-MODEL frame (where the modules are). The vehicle
flies in its own local frame, which is GNSS-based. Their difference -- the model's rigid error
plus the GNSS bias -- is exactly what vision measures: offset = p_cam(model, from PnP/Kalman)
- p_cam(vehicle frame, from telemetry). Guidance filters that offset and sends the planned
model-frame path, shifted into the vehicle frame, as position + velocity feed-forward setpoints.
A stale setpoint is therefore a position to hold, never "keep flying".

Everything here is pure and synchronous; the controller calls `RowFollower.step` at >= 20 Hz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from inspector.geo import enu_to_ned


@dataclass(frozen=True, slots=True)
class RowTrack:
    """A straight camera path along a row in the plant-model ENU frame.

    start_m, end_m : camera positions at the first and last module column [m]
    yaw_deg : vehicle/gimbal heading, from north clockwise [deg]
    gimbal_pitch_deg : camera elevation, negative down [deg]
    speed_m_s : along-row speed [m/s]
    """

    start_m: np.ndarray
    end_m: np.ndarray
    yaw_deg: float
    gimbal_pitch_deg: float
    speed_m_s: float

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(self.end_m - self.start_m))

    @property
    def axis(self) -> np.ndarray:
        return (self.end_m - self.start_m) / max(self.length_m, 1e-9)

    def point_at(self, s_m: float) -> np.ndarray:
        return self.start_m + self.axis * float(np.clip(s_m, 0.0, self.length_m))

    def progress_m(self, p_m: np.ndarray) -> float:
        return float((np.asarray(p_m) - self.start_m) @ self.axis)

    def cross_track_m(self, p_m: np.ndarray) -> np.ndarray:
        """Deviation from the path, perpendicular to it (3-vector, model frame) [m]."""
        d = np.asarray(p_m) - self.start_m
        return d - self.axis * (d @ self.axis)


@dataclass(frozen=True, slots=True)
class GuidanceParams:
    """setpoint_rate_hz : stream rate [Hz]; max_accel_m_s2 : along-row carrot acceleration [m/s^2];
    max_lead_m : how far the carrot may run ahead of the vehicle's progress [m];
    offset_tau_s : time constant of the vision-offset low-pass [s];
    max_offset_jump_m : a single offset measurement further than this from the filtered value is
    ignored (PnP outlier that slipped through) [m]; arrive_tol_m : end-of-row tolerance [m]."""

    setpoint_rate_hz: float = 20.0
    max_accel_m_s2: float = 0.6
    max_lead_m: float = 2.0
    offset_tau_s: float = 1.5
    max_offset_jump_m: float = 3.0
    arrive_tol_m: float = 0.5


@dataclass(frozen=True, slots=True)
class Setpoint:
    """Offboard setpoint in the vehicle's local NED frame (origin at home), with gimbal command."""

    north_m: float
    east_m: float
    down_m: float
    yaw_deg: float
    vn_m_s: float
    ve_m_s: float
    vd_m_s: float
    gimbal_pitch_deg: float
    gimbal_yaw_deg: float


class OffsetEstimator:
    """Low-pass estimate of model_frame - vehicle_frame translation from vision poses.

    The first measurement initialises it; afterwards each measurement moves it by a first-order
    filter step; jumps larger than `max_jump_m` are rejected (counted) after initialisation.
    """

    def __init__(self, tau_s: float, max_jump_m: float) -> None:
        self.tau_s = tau_s
        self.max_jump_m = max_jump_m
        self.offset_m: np.ndarray | None = None
        self._t_s: float | None = None
        self.n_updates = 0
        self.n_rejected = 0

    def update(self, t_s: float, cam_model_m: np.ndarray, cam_vehicle_m: np.ndarray) -> bool:
        meas = np.asarray(cam_model_m, float) - np.asarray(cam_vehicle_m, float)
        if self.offset_m is None:
            self.offset_m, self._t_s = meas, t_s
            self.n_updates = 1
            return True
        if np.linalg.norm(meas - self.offset_m) > self.max_jump_m:
            self.n_rejected += 1
            return False
        dt = max(0.0, t_s - (self._t_s or t_s))
        a = 1.0 - math.exp(-dt / self.tau_s) if self.tau_s > 0 else 1.0
        self.offset_m = self.offset_m + a * (meas - self.offset_m)
        self._t_s = t_s
        self.n_updates += 1
        return True

    def reset(self, offset_m: np.ndarray | None = None) -> None:
        self.offset_m = None if offset_m is None else np.asarray(offset_m, float)
        self._t_s = None


def model_to_vehicle_ned(p_model_m: np.ndarray, offset_m: np.ndarray, home_model_m: np.ndarray) -> np.ndarray:
    """Model-frame ENU point -> vehicle local NED (origin at home as the vehicle knows it).

    home_model_m is the home position expressed in plant ENU through GNSS (plant.frame.to_enu of
    the HOME_POSITION lat/lon/alt); offset_m = model - vehicle-frame translation.
    """
    p_vehicle_enu = np.asarray(p_model_m, float) - offset_m
    return enu_to_ned(p_vehicle_enu - home_model_m)


class RowFollower:
    """Carrot-following along a RowTrack with a speed ramp that never outruns the vehicle.

    The carrot advances at the planned speed (accelerating at max_accel) but waits when the
    vehicle's estimated progress lags by more than max_lead_m, so a hold (vision loss) or a gust
    cannot make the setpoint run away. `hold()` freezes the carrot where the vehicle is.
    `speed_m_s` may be lowered while flying (slow processing) and `s_limit_m` paces the carrot
    by the processed frames: it brakes to a stop there until the next frame moves the limit.
    """

    def __init__(self, track: RowTrack, params: GuidanceParams, s0_m: float = 0.0) -> None:
        self.track = track
        self.params = params
        self.s_carrot_m = float(s0_m)
        self.v_carrot_m_s = 0.0
        self._t_s: float | None = None
        self.holding = False
        self.speed_m_s = float(track.speed_m_s)  # along-row speed, may be lowered while flying [m/s]
        self.s_limit_m = math.inf  # the carrot brakes to stop here (paced by the processed frames) [m]

    def hold(self, holding: bool) -> None:
        self.holding = holding

    def step(self, t_s: float, cam_model_m: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Advance the carrot to time t_s; returns (position_model_m, velocity_model_m_s).

        cam_model_m is the current camera position estimate in the model frame (None when no
        estimate: the carrot then advances open-loop but never more than max_lead_m ahead of where
        it last knew the vehicle to be).
        """
        dt = 0.0 if self._t_s is None else max(0.0, min(t_s - self._t_s, 0.5))
        self._t_s = t_s
        tr, p = self.track, self.params
        progress = tr.progress_m(cam_model_m) if cam_model_m is not None else None
        target_v = 0.0 if self.holding else min(tr.speed_m_s, self.speed_m_s)
        if math.isfinite(self.s_limit_m):
            target_v = min(target_v, math.sqrt(max(0.0, 2.0 * p.max_accel_m_s2 * (self.s_limit_m - self.s_carrot_m))))
        if progress is not None:
            # brake so the lead over the vehicle never exceeds max_lead_m
            slack = p.max_lead_m - (self.s_carrot_m - progress)
            target_v = min(target_v, math.sqrt(max(0.0, 2.0 * p.max_accel_m_s2 * slack)))
        # also brake to arrive at the end of the row without overshoot
        remaining = tr.length_m - self.s_carrot_m
        target_v = min(target_v, math.sqrt(max(0.0, 2.0 * p.max_accel_m_s2 * remaining)))
        dv = np.clip(target_v - self.v_carrot_m_s, -p.max_accel_m_s2 * dt, p.max_accel_m_s2 * dt)
        self.v_carrot_m_s = max(0.0, self.v_carrot_m_s + dv)
        s_new = min(tr.length_m, self.s_carrot_m + self.v_carrot_m_s * dt)
        if math.isfinite(self.s_limit_m):
            s_new = min(s_new, max(self.s_carrot_m, self.s_limit_m))
        self.s_carrot_m = s_new
        return tr.point_at(self.s_carrot_m), tr.axis * self.v_carrot_m_s

    def done(self, cam_model_m: np.ndarray | None) -> bool:
        if self.s_carrot_m < self.track.length_m - 1e-6:
            return False
        if cam_model_m is None:
            return True
        return self.track.length_m - self.track.progress_m(cam_model_m) <= self.params.arrive_tol_m


def paced_speed_m_s(planned_m_s: float, max_move_per_frame_m: float, frame_intervals_s,
                    slowest_interval_s: float = 2.0) -> float:
    """Row speed that keeps the motion between processed frames under `max_move_per_frame_m`.

    The pace comes from the 80th percentile of the recent frame intervals, not from the mean
    rate: under CPU load the intervals scatter, and the long ones are where the LK tracks can no
    longer bridge the motion (PX4 SITL on a loaded 2-core CI machine: 2.1 fps on average with
    0.7 s gaps at 0.79 m/s, i.e. 0.55 m moves, tracks dropped five times in one row and the ids
    lost). One stall is an outlier the percentile skips (the gap handling deals with it).

    Parameters
    ----------
    planned_m_s : planned along-row speed [m/s]
    max_move_per_frame_m : maximum motion between processed frames [m]
    frame_intervals_s : recent intervals between processed frames [s] (any order; fewer than two
        give the planned speed: nothing measured yet)
    slowest_interval_s : intervals are capped here so a stopped pipeline still leaves a crawl [s]

    Returns
    -------
    speed [m/s], at most `planned_m_s`
    """
    if planned_m_s < 0.0 or max_move_per_frame_m <= 0.0:
        raise ValueError(f"planned_m_s = {planned_m_s} must be >= 0 and max_move_per_frame_m = "
                         f"{max_move_per_frame_m} > 0")
    dt = np.asarray(list(frame_intervals_s), float)
    dt = dt[np.isfinite(dt) & (dt > 0.0)]
    if dt.size < 2:
        return float(planned_m_s)
    pace_s = min(float(np.percentile(dt, 80.0)), slowest_interval_s)
    return float(min(planned_m_s, max_move_per_frame_m / pace_s))


def make_setpoint(p_model_m: np.ndarray, v_model_m_s: np.ndarray, offset_m: np.ndarray, home_model_m: np.ndarray,
                  yaw_deg: float, gimbal_pitch_deg: float) -> Setpoint:
    """Position + velocity feed-forward setpoint in the vehicle's NED frame."""
    ned = model_to_vehicle_ned(p_model_m, offset_m, home_model_m)
    vel = enu_to_ned(v_model_m_s)
    return Setpoint(float(ned[0]), float(ned[1]), float(ned[2]), float(yaw_deg),
                    float(vel[0]), float(vel[1]), float(vel[2]), float(gimbal_pitch_deg), float(yaw_deg))


class RateLimiter:
    """Limits the change of a setpoint position between ticks (smooth re-targeting after an
    offset update or a hold) [m per second]."""

    def __init__(self, max_rate_m_s: float) -> None:
        self.max_rate_m_s = max_rate_m_s
        self._last: np.ndarray | None = None
        self._t_s: float | None = None

    def __call__(self, t_s: float, target: np.ndarray) -> np.ndarray:
        target = np.asarray(target, float)
        if self._last is None:
            self._last, self._t_s = target, t_s
            return target
        if self._t_s is None:  # after reset(value): continue from value
            self._t_s = t_s
        dt = max(1e-3, t_s - self._t_s)
        step = target - self._last
        n = float(np.linalg.norm(step))
        lim = self.max_rate_m_s * dt
        out = self._last + (step * (lim / n) if n > lim else step)
        self._last, self._t_s = out, t_s
        return out

    def reset(self, value: np.ndarray | None = None) -> None:
        self._last = None if value is None else np.asarray(value, float)
        self._t_s = None

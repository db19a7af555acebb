"""Scripted "manual inspection flights" for the datasets: a pilot flying along the inspected row.

The camera keeps a standoff `distance_m` to the row's centre line, seen from the front at an
elevation (default 45 deg) and looking obliquely forward along the flight (yaw offset), like the
paper's images, so neighbouring rows are visible. Speed follows a smooth profile (cosine ramps
to `max_speed_m_s` and back to rest); position wobbles a little laterally and in height; the
gimbal points at the row with small jitter; the body tilts with the acceleration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from inspector.camera import camera_rotation_from_gimbal, gimbal_angles_from_rotation, look_at
from inspector.plant import Plant
from inspector.types import Pose

G_M_S2 = 9.81


@dataclass(frozen=True, slots=True)
class InspectionPass:
    """Parameters of one scripted pass along a row.

    row : inspected row; distance_m : camera-to-row-centre-line standoff [m]
    max_speed_m_s : cruise speed [m/s]; duration_s : flight time [s]
    accel_time_s : length of the smooth start/stop ramps [s]
    elevation_deg : camera elevation seen from the row (90 = straight above) [deg]
    yaw_offset_deg : horizontal look direction rotated from the row normal towards the flight
        direction [deg] (oblique view along the row)
    start_before_m : the camera's look point starts this far before the row's first bench end [m]
    wobble_lateral_m, wobble_height_m : amplitude of the slow position wobble [m]
    jitter_deg : amplitude of the gimbal pointing jitter [deg]
    reverse : fly from the last bench end towards the first
    """

    row: int
    distance_m: float
    max_speed_m_s: float
    duration_s: float
    accel_time_s: float = 4.0
    elevation_deg: float = 45.0
    yaw_offset_deg: float = 25.0
    start_before_m: float = 6.0
    wobble_lateral_m: float = 0.25
    wobble_height_m: float = 0.15
    jitter_deg: float = 0.3
    reverse: bool = False

    def __post_init__(self) -> None:
        if not (self.distance_m > 0 and self.max_speed_m_s > 0 and self.duration_s > 0 and self.accel_time_s >= 0):
            raise ValueError(f"invalid pass: distance {self.distance_m}, speed {self.max_speed_m_s}, "
                             f"duration {self.duration_s}, accel time {self.accel_time_s} must be positive")
        if not (5.0 <= self.elevation_deg <= 90.0):
            raise ValueError(f"elevation_deg = {self.elevation_deg} must be in [5, 90]")


@dataclass(frozen=True, slots=True)
class TrajectoryState:
    """Vehicle and camera state at one time (truth, plant ENU)."""

    t_s: float
    position_m: np.ndarray  # (3,) camera = vehicle position [m]
    velocity_m_s: np.ndarray  # (3,) ENU [m/s]
    pose: Pose  # T_world_from_cam
    gimbal_deg: tuple[float, float, float]  # absolute (yaw, pitch, roll)
    body_deg: tuple[float, float, float]  # (yaw, pitch, roll) aircraft Z-Y-X


class _SmoothNoise:
    """Sum of a few random sinusoids: a smooth, bounded, deterministic signal of amplitude ~1."""

    def __init__(self, rng: np.random.Generator, n: int = 4, f_lo_hz: float = 0.03, f_hi_hz: float = 0.3) -> None:
        self.f = rng.uniform(f_lo_hz, f_hi_hz, n)
        self.ph = rng.uniform(0, 2 * np.pi, n)
        self.a = rng.uniform(0.5, 1.0, n)
        self.a /= self.a.sum()

    def __call__(self, t):
        t = np.asarray(t, float)
        return np.sum(self.a[:, None] * np.sin(2 * np.pi * self.f[:, None] * t.reshape(1, -1) + self.ph[:, None]),
                      axis=0).reshape(t.shape)


class ScriptedInspection:
    """A smooth scripted pass along `pass_.row` of `plant` (the TRUE plant).

    Parameters
    ----------
    plant : truth plant
    pass_ : the pass parameters
    seed : wobble/jitter seed
    """

    def __init__(self, plant: Plant, pass_: InspectionPass, seed: int) -> None:
        if pass_.row not in plant.row_ids():
            raise ValueError(f"row {pass_.row} is not in the plant (rows {plant.row_ids()})")
        self.plant = plant
        self.p = pass_
        benches = plant.benches(pass_.row)
        axis = plant.row_axis(pass_.row)
        n = plant.row_normal(pass_.row)
        face = np.array([n[0], n[1], 0.0])
        face /= np.linalg.norm(face)
        start, end = benches[0].left_end_m, benches[-1].right_end_m
        if pass_.reverse:
            start, end, axis = end, start, -axis
        self.row_length_m = float(np.linalg.norm((end - start)[:2]))
        self.axis = axis
        self.face = face
        self.origin = start.copy()
        self.row_z = float(np.mean([b.center_m[2] for b in benches]))
        el, yo = math.radians(pass_.elevation_deg), math.radians(pass_.yaw_offset_deg)
        # direction from the look point to the camera: in front of the row, behind along the flight
        self.to_cam = math.cos(el) * (math.cos(yo) * face - math.sin(yo) * axis) + np.array([0.0, 0.0, math.sin(el)])
        rng = np.random.default_rng([seed, 0x7A1])
        self._wob_lat = _SmoothNoise(rng)
        self._wob_h = _SmoothNoise(rng)
        self._jit = [_SmoothNoise(rng, 5, 0.1, 0.8) for _ in range(3)]
        self._yaw_body = _SmoothNoise(rng, 3, 0.02, 0.1)
        # along-track distance on a fine grid
        self._tg = np.linspace(0.0, pass_.duration_s, max(int(pass_.duration_s * 100) + 1, 3))
        v = pass_.max_speed_m_s * self._ramp(self._tg) * self._ramp(pass_.duration_s - self._tg)
        self._vg = v
        self._sg = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(self._tg))])

    def _ramp(self, t):
        ta = self.p.accel_time_s
        if ta <= 0:
            return np.ones_like(t)
        x = np.clip(np.asarray(t, float) / ta, 0.0, 1.0)
        return 0.5 - 0.5 * np.cos(np.pi * x)

    @property
    def duration_s(self) -> float:
        return self.p.duration_s

    @property
    def path_length_m(self) -> float:
        return float(self._sg[-1])

    def _position(self, t) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, float))
        s = np.interp(t, self._tg, self._sg) - self.p.start_before_m
        look = self.origin[None, :] + s[:, None] * self.axis[None, :]
        look[:, 2] = self.row_z
        pos = look + self.p.distance_m * self.to_cam[None, :]
        lat = self.p.wobble_lateral_m * self._wob_lat(t)
        pos += lat[:, None] * self.face[None, :]
        pos[:, 2] += self.p.wobble_height_m * self._wob_h(t)
        return pos

    def state(self, t_s: float) -> TrajectoryState:
        """Truth state at `t_s` [s] (clamped to the pass)."""
        t = float(np.clip(t_s, 0.0, self.p.duration_s))
        dt = 0.02
        p_m, p0, p_p = self._position([t - dt, t, t + dt])
        vel = (p_p - p_m) / (2 * dt)
        acc = (p_p - 2 * p0 + p_m) / (dt * dt)
        # gimbal: look at the row centre line, plus jitter
        s = float(np.interp(t, self._tg, self._sg)) - self.p.start_before_m
        look = self.origin + s * self.axis
        look[2] = self.row_z
        base = look_at(p0, look)
        yaw, pitch, _ = gimbal_angles_from_rotation(base.r_world_from_cam)
        j = self.p.jitter_deg
        yaw = (yaw + j * float(self._jit[0](t))) % 360.0
        pitch = pitch + j * float(self._jit[1](t))
        roll = 0.3 * j * float(self._jit[2](t))
        r = camera_rotation_from_gimbal(yaw, pitch, roll)
        # body: yaw roughly with the gimbal, tilt from the acceleration (multirotor)
        body_yaw = (yaw + 4.0 * float(self._yaw_body(t))) % 360.0
        psi = math.radians(body_yaw)
        fwd = np.array([math.sin(psi), math.cos(psi), 0.0])
        right = np.array([math.cos(psi), -math.sin(psi), 0.0])
        body_pitch = -math.degrees(math.atan2(float(acc @ fwd), G_M_S2))
        body_roll = math.degrees(math.atan2(float(acc @ right), G_M_S2))
        return TrajectoryState(t, p0, vel, Pose(r, p0.copy()), (yaw, pitch, roll), (body_yaw, body_pitch, body_roll))

    def positions_velocities(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised truth positions (N, 3) and velocities (N, 3) at times `t_s`."""
        t = np.asarray(t_s, float)
        dt = 0.02
        p = self._position(t)
        v = (self._position(t + dt) - self._position(t - dt)) / (2 * dt)
        return p, v

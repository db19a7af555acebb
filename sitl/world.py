"""The synthetic world: the TRUE plant, its appearance and lighting, the H-Alt-like MODEL plant
handed to the application, and a GNSS error model.

DESIGN.md: the renderer draws the truth; the app gets the model = truth moved by a rigid
transform (horizontal offset 1-3 m, yaw up to 1 deg about a vertical axis through the plant,
height 0.5-2 m) plus per-bench jitter (~0.1 m). ``ModelOffset`` records the rigid part so truth
poses can be expressed in the model frame (T_model_from_cam).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from inspector.plant import Plant
from inspector.types import Pose

from sitl.textures import GROUND_KINDS


@dataclass(frozen=True, slots=True)
class Lighting:
    """Sun and exposure of a scene.

    sun_dir_enu : unit vector from the scene towards the sun (ENU)
    ambient : sky/ambient fraction of the lighting [-]
    sun_strength : direct-sun lighting factor multiplying max(0, n . s) [-]
    exposure : global exposure multiplier [-]
    glare_strength : peak added brightness of the specular sun reflection [0-255 units]
    glare_sigma_deg : angular width of the glare core [deg]
    """

    sun_dir_enu: tuple[float, float, float] = (0.0, -0.5, 0.866)
    ambient: float = 0.55
    sun_strength: float = 0.55
    exposure: float = 1.0
    glare_strength: float = 170.0
    glare_sigma_deg: float = 2.5

    def __post_init__(self) -> None:
        s = np.asarray(self.sun_dir_enu, float)
        n = float(np.linalg.norm(s))
        if not (n > 0 and np.isfinite(n)):
            raise ValueError(f"sun_dir_enu = {self.sun_dir_enu} must be a non-zero vector")
        object.__setattr__(self, "sun_dir_enu", tuple(float(v) for v in s / n))

    @staticmethod
    def from_sun_angles(azimuth_deg: float, elevation_deg: float, **kw) -> "Lighting":
        """Sun azimuth (from north, clockwise) and elevation above the horizon [deg]."""
        az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
        s = (math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el))
        return Lighting(sun_dir_enu=s, **kw)

    @property
    def sun(self) -> np.ndarray:
        return np.asarray(self.sun_dir_enu, float)

    def gain(self, normal_enu: np.ndarray) -> float:
        """Lambertian lighting gain of a surface with the given normal [-]."""
        return float(self.ambient + self.sun_strength * max(0.0, float(np.dot(normal_enu, self.sun))))


@dataclass(frozen=True, slots=True)
class Appearance:
    """How the plant looks: ground kind and seed, texture seed, sky colour, ground height.

    ground_z_m : height of the (flat) ground plane in ENU [m]; None = derived from the benches
    """

    ground_kind: str = "grass"
    ground_seed: int = 0
    texture_seed: int = 0
    sky_bgr: tuple[int, int, int] = (235, 205, 170)
    ground_z_m: float | None = None
    ground_texel_m: float = 0.02

    def __post_init__(self) -> None:
        if self.ground_kind not in GROUND_KINDS:
            raise ValueError(f"ground_kind = {self.ground_kind!r} must be one of {GROUND_KINDS}")


@dataclass(frozen=True, slots=True)
class ModelOffset:
    """The rigid H-Alt-like error: p_model = R @ p_true + t, plus per-bench jitter.

    r_model_from_true : (3, 3) rotation about the vertical axis
    t_model_from_true_m : (3,) translation [m]
    yaw_deg, horizontal_m, height_m, pivot_m : the parameters that built it
    bench_jitter_m : {"row-bench": (dx, dy, dz)} extra per-bench translation [m]
    """

    r_model_from_true: np.ndarray
    t_model_from_true_m: np.ndarray
    yaw_deg: float
    horizontal_m: tuple[float, float]
    height_m: float
    pivot_m: tuple[float, float, float]
    bench_jitter_m: dict = field(default_factory=dict)

    @staticmethod
    def identity() -> "ModelOffset":
        return ModelOffset(np.eye(3), np.zeros(3), 0.0, (0.0, 0.0), 0.0, (0.0, 0.0, 0.0), {})

    def apply(self, pts_true_m: np.ndarray) -> np.ndarray:
        """Rigid part only: truth points (..., 3) -> model frame (..., 3) [m]."""
        return np.asarray(pts_true_m, float) @ self.r_model_from_true.T + self.t_model_from_true_m

    def pose_to_model(self, pose_true: Pose) -> Pose:
        """T_model_from_cam = T_model_from_true @ T_true_from_cam."""
        return Pose(self.r_model_from_true @ pose_true.r_world_from_cam, self.apply(pose_true.position_m))

    def to_json_dict(self) -> dict:
        return {
            "r_model_from_true": np.round(self.r_model_from_true, 12).tolist(),
            "t_model_from_true_m": np.round(self.t_model_from_true_m, 9).tolist(),
            "yaw_deg": self.yaw_deg, "horizontal_m": list(self.horizontal_m), "height_m": self.height_m,
            "pivot_m": list(self.pivot_m),
            "bench_jitter_m": {k: list(v) for k, v in self.bench_jitter_m.items()},
            "convention": "p_model = r_model_from_true @ p_true + t_model_from_true_m (rigid part); "
                          "each bench additionally shifted by bench_jitter_m in the model",
        }

    @staticmethod
    def from_json_dict(d: dict) -> "ModelOffset":
        return ModelOffset(np.asarray(d["r_model_from_true"], float), np.asarray(d["t_model_from_true_m"], float),
                           float(d["yaw_deg"]), tuple(d["horizontal_m"]), float(d["height_m"]),
                           tuple(d["pivot_m"]), {k: tuple(v) for k, v in d.get("bench_jitter_m", {}).items()})


def random_model_offset(truth: Plant, rng: np.random.Generator, horizontal_range_m=(1.0, 3.0),
                        max_yaw_deg: float = 1.0, height_range_m=(0.5, 2.0),
                        bench_jitter_sigma_m: float = 0.1) -> ModelOffset:
    """Draw an H-Alt-like model error (DESIGN.md ranges), seeded by `rng`.

    The yaw is about a vertical axis through the plant's bounding-box centre.
    """
    lo, hi = truth.bounds_m()
    pivot = 0.5 * (lo + hi)
    mag = rng.uniform(*horizontal_range_m)
    ang = rng.uniform(0, 2 * np.pi)
    dxy = (mag * math.cos(ang), mag * math.sin(ang))
    dz = rng.uniform(*height_range_m) * rng.choice([-1.0, 1.0])
    yaw = rng.uniform(-max_yaw_deg, max_yaw_deg)
    c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    r = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    t = pivot - r @ pivot + np.array([dxy[0], dxy[1], dz])
    jitter = {}
    for b in truth.benches():
        j = rng.normal(0.0, bench_jitter_sigma_m, 3) * np.array([1.0, 1.0, 0.5])
        jitter[f"{b.row}-{b.bench}"] = tuple(float(v) for v in j)
    return ModelOffset(r, t, float(yaw), (float(dxy[0]), float(dxy[1])), float(dz),
                       tuple(float(v) for v in pivot), jitter)


def perturbed_plant(truth: Plant, offset: ModelOffset) -> Plant:
    """The model plant: truth moved rigidly by `offset`, then each bench by its jitter."""
    corners = offset.apply(truth.corners_m)
    for k, j in offset.bench_jitter_m.items():
        r, b = (int(v) for v in k.split("-"))
        idx = truth.bench(r, b).module_indices
        corners[idx] += np.asarray(j, float)
    return truth.with_corners(corners)


class World:
    """The truth plant with appearance and lighting, plus the model plant given to the app.

    Parameters
    ----------
    truth : the TRUE plant (what the renderer draws)
    appearance, lighting : scene look
    offset : model error (rigid + per-bench jitter); identity when the model equals the truth
    """

    def __init__(self, truth: Plant, appearance: Appearance | None = None, lighting: Lighting | None = None,
                 offset: ModelOffset | None = None) -> None:
        self.truth = truth
        self.appearance = appearance or Appearance()
        self.lighting = lighting or Lighting()
        self.offset = offset or ModelOffset.identity()
        self.model = perturbed_plant(truth, self.offset)
        if self.appearance.ground_z_m is not None:
            self.ground_z_m = float(self.appearance.ground_z_m)
        else:
            lows = [b.corners_m[:, 2].min() for b in truth.benches()]
            self.ground_z_m = float(np.median(lows)) - 0.8

    @staticmethod
    def random(truth: Plant, seed: int, appearance: Appearance | None = None,
               lighting: Lighting | None = None, **offset_kw) -> "World":
        """A world with a seeded H-Alt-like model error (and default appearance/lighting)."""
        rng = np.random.default_rng([seed, 0x0FF5E7])
        return World(truth, appearance, lighting, random_model_offset(truth, rng, **offset_kw))

    def pose_in_model(self, pose_true: Pose) -> Pose:
        """A true camera pose expressed in the model frame (T_model_from_cam)."""
        return self.offset.pose_to_model(pose_true)

    def save_offset(self, path: Path) -> None:
        Path(path).write_text(json.dumps(self.offset.to_json_dict(), indent=2))


# --------------------------------------------------------------------------- GNSS


@dataclass(frozen=True, slots=True)
class GnssFixes:
    """GNSS output for a sequence of times: measured ENU positions and validity."""

    t_s: np.ndarray  # (N,)
    enu_m: np.ndarray  # (N, 3) measured position (NaN during dropouts)
    vel_enu_m_s: np.ndarray  # (N, 3) measured velocity
    valid: np.ndarray  # (N,) bool


class GnssErrorModel:
    """GNSS position error = constant bias + random walk + white noise, with dropouts.

    Parameters
    ----------
    seed : random seed (the same seed and times give the same errors)
    bias_sigma_m : (e, n, u) standard deviation of the constant bias [m]
    walk_m_sqrt_s : random-walk intensity of the slowly drifting error [m/sqrt(s)]
    white_sigma_m : (e, n, u) white noise [m]
    vel_sigma_m_s : white noise on velocity [m/s]
    dropout_rate_hz : mean rate of dropouts [1/s] (0 = none)
    dropout_duration_s : length of one dropout [s]
    """

    def __init__(self, seed: int, bias_sigma_m=(0.8, 0.8, 1.5), walk_m_sqrt_s: float = 0.03,
                 white_sigma_m=(0.15, 0.15, 0.3), vel_sigma_m_s: float = 0.05,
                 dropout_rate_hz: float = 0.0, dropout_duration_s: float = 2.0) -> None:
        if walk_m_sqrt_s < 0 or vel_sigma_m_s < 0 or dropout_rate_hz < 0 or dropout_duration_s < 0:
            raise ValueError("GNSS error parameters must be >= 0")
        self.seed = seed
        self.bias_sigma_m = np.asarray(bias_sigma_m, float)
        self.walk_m_sqrt_s = walk_m_sqrt_s
        self.white_sigma_m = np.asarray(white_sigma_m, float)
        self.vel_sigma_m_s = vel_sigma_m_s
        self.dropout_rate_hz = dropout_rate_hz
        self.dropout_duration_s = dropout_duration_s
        rng = np.random.default_rng([seed, 0x6E55])
        self.bias_m = rng.normal(0.0, 1.0, 3) * self.bias_sigma_m

    def measure(self, t_s: np.ndarray, true_enu_m: np.ndarray, true_vel_enu_m_s: np.ndarray) -> GnssFixes:
        """Measurements at increasing times `t_s` (N,) of true positions (N, 3) and velocities (N, 3)."""
        t = np.asarray(t_s, float)
        p = np.asarray(true_enu_m, float).reshape(-1, 3)
        v = np.asarray(true_vel_enu_m_s, float).reshape(-1, 3)
        if not (t.size == p.shape[0] == v.shape[0]):
            raise ValueError("t_s, true_enu_m and true_vel_enu_m_s must have the same length")
        if t.size > 1 and np.any(np.diff(t) < 0):
            raise ValueError("t_s must be non-decreasing")
        # independent streams so a shorter log is a prefix of a longer one (same seed, same times)
        g_walk, g_white, g_vel, g_drop = (np.random.default_rng([self.seed, 0x6E56, k]) for k in range(4))
        dt = np.diff(t, prepend=t[0] if t.size else 0.0)
        walk = np.cumsum(g_walk.normal(0.0, 1.0, (t.size, 3)) * (self.walk_m_sqrt_s * np.sqrt(dt))[:, None], axis=0)
        walk[:, 2] *= 1.5
        white = g_white.normal(0.0, 1.0, (t.size, 3)) * self.white_sigma_m
        meas = p + self.bias_m + walk + white
        vel = v + g_vel.normal(0.0, self.vel_sigma_m_s, (t.size, 3)) * np.array([1.0, 1.0, 1.5])
        valid = np.ones(t.size, bool)
        if self.dropout_rate_hz > 0 and t.size:
            starts = g_drop.random(t.size) < self.dropout_rate_hz * dt
            for t0 in t[starts]:
                valid &= ~((t >= t0) & (t < t0 + self.dropout_duration_s))
        meas[~valid] = np.nan
        vel[~valid] = np.nan
        return GnssFixes(t, meas, vel, valid)

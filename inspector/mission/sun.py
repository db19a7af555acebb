"""The Sun as the planner sees it: position, specular and shadow directions, clear-sky irradiance
in a module plane, and time windows.

Frames: plant-local ENU. Every direction here is a unit vector *from the plant towards* something:
``s`` points to the Sun, ``r = 2 (n.s) n - s`` is the direction a mirror-like module with front
normal ``n`` sends the Sun's light (a camera along ``r`` sees the glare), and the drone's shadow
is cast along ``-s`` (a camera along ``s`` from a module puts its own shadow on it).

Sun position: pysolar (`solar.get_position`, topocentric, refraction-corrected), azimuth from
north clockwise [deg], elevation above the horizon [deg]; mission times must be timezone-aware.

Irradiance: the clear-sky model of Masters ("Renewable and Efficient Electric Power Systems",
ch. 7), of which pysolar implements the beam part (`radiation.get_radiation_direct`):

- beam normal ``I_B = A exp(-k m)``, ``A = 1160 + 75 sin(360/365 (d - 275))`` W/m²,
  ``k = 0.174 + 0.035 sin(360/365 (d - 100))``, air mass ``m = 1/sin(elevation)`` (pysolar);
- diffuse on the horizontal ``I_DH = C I_B`` with the sky diffuse factor
  ``C = 0.095 + 0.04 sin(360/365 (d - 100))``; isotropic sky, so a plane tilted by ``tilt``
  receives ``I_DH (1 + cos tilt) / 2``;
- ground-reflected ``rho I_B (sin(elevation) + C) (1 - cos tilt) / 2`` with albedo ``rho = 0.2``;
- beam on the plane ``I_B max(0, n.s)``.

The sum is the plane-of-array irradiance ``poa_w_m2``. It is a clear-sky upper bound (no clouds,
no inter-row shading), good for "is it worth flying a thermal mission now", not for yield.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Sequence

import numpy as np

from inspector.errors import PlanningError

#: Ground albedo used for the reflected irradiance [-].
GROUND_ALBEDO = 0.2


def _require_aware(when: datetime, what: str = "mission time") -> None:
    if not isinstance(when, datetime):
        raise PlanningError(f"{what} = {when!r} is not a datetime")
    if when.tzinfo is None or when.utcoffset() is None:
        raise PlanningError(f"{what} = {when.isoformat()} has no timezone (write e.g. 2026-06-21T10:00:00+02:00)")


def sun_direction_enu(azimuth_deg, elevation_deg) -> np.ndarray:
    """Unit vector(s) towards the Sun in ENU from azimuth (north, clockwise) and elevation [deg].

    Accepts scalars or arrays; returns (..., 3).
    """
    az = np.radians(np.asarray(azimuth_deg, float))
    el = np.radians(np.asarray(elevation_deg, float))
    ce = np.cos(el)
    return np.stack([np.sin(az) * ce, np.cos(az) * ce, np.sin(el)], axis=-1)


def specular_direction(normal, sun_dir) -> np.ndarray:
    """Mirror direction of the sunlight off a plane with front normal n: r = 2 (n.s) n - s.

    Parameters
    ----------
    normal : (..., 3) unit front normal(s) of the module plane
    sun_dir : (..., 3) unit vector(s) towards the Sun

    Returns
    -------
    (..., 3) unit vector(s) along which the reflected sunlight leaves the module.
    """
    n = np.asarray(normal, float)
    s = np.asarray(sun_dir, float)
    ns = np.sum(n * s, axis=-1, keepdims=True)
    return 2.0 * ns * n - s


def shadow_direction(sun_dir) -> np.ndarray:
    """Direction in which an object's shadow is cast (away from the Sun): -s."""
    return -np.asarray(sun_dir, float)


def angle_between_deg(a, b) -> np.ndarray:
    """Angle between vectors a and b (broadcasting over leading axes) [deg]."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    dot = np.sum(a * b, axis=-1)
    na = np.linalg.norm(a, axis=-1)
    nb = np.linalg.norm(b, axis=-1)
    return np.degrees(np.arccos(np.clip(dot / np.maximum(na * nb, 1e-300), -1.0, 1.0)))


def _day_of_year(when: datetime) -> int:
    return when.timetuple().tm_yday


def sky_diffuse_factor(day_of_year: int) -> float:
    """Masters' clear-sky diffuse factor C (diffuse horizontal / beam normal) [-]."""
    return 0.095 + 0.04 * math.sin(2.0 * math.pi / 365.0 * (day_of_year - 100))


@dataclass(frozen=True, slots=True)
class SunPosition:
    """The Sun seen from a place at one time.

    Attributes
    ----------
    when : the (timezone-aware) time
    azimuth_deg : from north, clockwise [deg]
    elevation_deg : above the horizon, refraction-corrected [deg]
    dni_w_m2 : clear-sky beam normal irradiance (0 at night) [W/m²]
    diffuse_factor : Masters' C, diffuse horizontal = C * dni [-]
    """

    when: datetime
    azimuth_deg: float
    elevation_deg: float
    dni_w_m2: float
    diffuse_factor: float

    @property
    def direction_enu(self) -> np.ndarray:
        """(3,) unit vector towards the Sun."""
        return sun_direction_enu(self.azimuth_deg, self.elevation_deg)

    @property
    def is_up(self) -> bool:
        return self.elevation_deg > 0.0

    def plane_irradiance_w_m2(self, normal) -> np.ndarray:
        """Clear-sky plane-of-array irradiance for front normal(s) n (..., 3) [W/m²] (module docstring)."""
        return plane_irradiance_w_m2(normal, self.direction_enu, self.dni_w_m2, self.diffuse_factor)


def plane_irradiance_w_m2(normal, sun_dir, dni_w_m2: float, diffuse_factor: float,
                          albedo: float = GROUND_ALBEDO) -> np.ndarray:
    """Beam + isotropic diffuse + ground-reflected irradiance on plane(s) with normal n [W/m²].

    Parameters
    ----------
    normal : (..., 3) unit front normals
    sun_dir : (3,) unit vector towards the Sun
    dni_w_m2 : beam normal irradiance [W/m²]
    diffuse_factor : diffuse horizontal / beam normal [-]
    albedo : ground reflectance [-]
    """
    n = np.asarray(normal, float)
    s = np.asarray(sun_dir, float)
    if dni_w_m2 <= 0.0 or s[2] <= 0.0:
        return np.zeros(n.shape[:-1])
    cos_inc = np.clip(np.sum(n * s, axis=-1), 0.0, None)
    cos_tilt = np.clip(n[..., 2], -1.0, 1.0)
    beam = dni_w_m2 * cos_inc
    diffuse = diffuse_factor * dni_w_m2 * (1.0 + cos_tilt) / 2.0
    reflected = albedo * dni_w_m2 * (s[2] + diffuse_factor) * (1.0 - cos_tilt) / 2.0
    return beam + diffuse + reflected


def sun_position(lon_deg: float, lat_deg: float, when: datetime, height_m: float = 0.0) -> SunPosition:
    """Sun position and clear-sky beam irradiance at a place (WGS84) and an aware time.

    Parameters
    ----------
    lon_deg, lat_deg : observer longitude / latitude [deg] (the plant origin)
    when : timezone-aware time
    height_m : observer height above sea level [m] (only a topocentric nicety)
    """
    _require_aware(when)
    from pysolar import radiation, solar

    az, el = solar.get_position(float(lat_deg), float(lon_deg), when, elevation=max(0.0, float(height_m)))
    az, el = float(az) % 360.0, float(el)
    if el > 0.0:
        with warnings.catch_warnings():  # pysolar's numpy day-of-year conversion warns about tz
            warnings.simplefilter("ignore")
            dni = float(radiation.get_radiation_direct(when, el))
    else:
        dni = 0.0
    return SunPosition(when, az, el, dni, sky_diffuse_factor(_day_of_year(when)))


# --------------------------------------------------------------------------- time windows


@dataclass(frozen=True, slots=True)
class TimeWindow:
    """A closed interval of (aware) times."""

    start: datetime
    end: datetime

    def contains(self, when: datetime) -> bool:
        return self.start <= when <= self.end

    def distance_s(self, when: datetime) -> float:
        """0 inside, else seconds to the nearer edge."""
        if self.contains(when):
            return 0.0
        return min(abs((self.start - when).total_seconds()), abs((when - self.end).total_seconds()))

    @property
    def duration_s(self) -> float:
        return (self.end - self.start).total_seconds()

    def __str__(self) -> str:
        fmt = "%H:%M" if self.start.date() == self.end.date() else "%Y-%m-%d %H:%M"
        return f"{self.start.strftime('%Y-%m-%d %H:%M')}-{self.end.strftime(fmt)} ({self.start.strftime('%z')})"


@dataclass(frozen=True, slots=True)
class SunTrack:
    """The Sun sampled over a span of time (one row per sample)."""

    times: tuple[datetime, ...]
    azimuth_deg: np.ndarray  # (T,)
    elevation_deg: np.ndarray  # (T,)
    dni_w_m2: np.ndarray  # (T,)
    diffuse_factor: np.ndarray  # (T,)

    @property
    def directions_enu(self) -> np.ndarray:
        """(T, 3) unit vectors towards the Sun."""
        return sun_direction_enu(self.azimuth_deg, self.elevation_deg)

    def __len__(self) -> int:
        return len(self.times)


def day_start(when: datetime) -> datetime:
    """Local midnight (in when's own timezone) of the day containing `when`."""
    _require_aware(when)
    return when.replace(hour=0, minute=0, second=0, microsecond=0)


def sun_track(lon_deg: float, lat_deg: float, start: datetime, span_s: float, step_s: float,
              height_m: float = 0.0) -> SunTrack:
    """Sample the Sun every `step_s` seconds from `start` for `span_s` seconds (both ends included).

    Parameters
    ----------
    lon_deg, lat_deg : observer position [deg]
    start : aware start time
    span_s, step_s : sampled span and step [s]
    """
    _require_aware(start, "scan start")
    if step_s <= 0 or span_s < 0:
        raise PlanningError(f"sun scan step {step_s} s / span {span_s} s must be > 0 / >= 0")
    n = int(math.floor(span_s / step_s + 1e-9)) + 1
    sp = [sun_position(lon_deg, lat_deg, start + timedelta(seconds=i * step_s), height_m) for i in range(n)]
    return SunTrack(tuple(p.when for p in sp), np.array([p.azimuth_deg for p in sp]),
                    np.array([p.elevation_deg for p in sp]), np.array([p.dni_w_m2 for p in sp]),
                    np.array([p.diffuse_factor for p in sp]))


def time_windows(times: Sequence[datetime], ok: Sequence[bool]) -> list[TimeWindow]:
    """Maximal runs of consecutive samples where `ok` holds, as windows from first to last sample."""
    ok = np.asarray(ok, bool)
    if len(times) != ok.size:
        raise ValueError(f"{len(times)} times but {ok.size} flags")
    out: list[TimeWindow] = []
    i = 0
    while i < ok.size:
        if ok[i]:
            j = i
            while j + 1 < ok.size and ok[j + 1]:
                j += 1
            out.append(TimeWindow(times[i], times[j]))
            i = j + 1
        else:
            i += 1
    return out


def nearest_window(windows: Sequence[TimeWindow], when: datetime) -> TimeWindow | None:
    """The window containing `when`, else the one whose nearer edge is closest (earlier wins ties)."""
    if not windows:
        return None
    return min(windows, key=lambda w: (w.distance_s(when), w.start))


def intersect_windows(a: Sequence[TimeWindow], b: Sequence[TimeWindow]) -> list[TimeWindow]:
    """Pairwise intersection of two sorted window lists."""
    out = []
    for wa in a:
        for wb in b:
            s, e = max(wa.start, wb.start), min(wa.end, wb.end)
            if s <= e:
                out.append(TimeWindow(s, e))
    return sorted(out, key=lambda w: w.start)

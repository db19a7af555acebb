"""Geodesy: WGS84 geodetic <-> plant-local ENU (metres), and the NED/ENU swap at the vehicle edge.

The plant-local frame is the local tangent plane at the plant origin (lon, lat, ellipsoidal h).
We go through ECEF with pyproj so the conversion is exact (no flat-earth approximation): the
round trip is sub-millimetre within kilometres of the origin.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pyproj import Transformer

_GEODETIC_TO_ECEF = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
_ECEF_TO_GEODETIC = Transformer.from_crs("EPSG:4978", "EPSG:4979", always_xy=True)


def _enu_rotation(lon_deg: float, lat_deg: float) -> np.ndarray:
    """Rows are the E, N, U unit vectors expressed in ECEF."""
    lon, lat = np.radians(lon_deg), np.radians(lat_deg)
    sl, cl = np.sin(lon), np.cos(lon)
    sp, cp = np.sin(lat), np.cos(lat)
    return np.array(
        [
            [-sl, cl, 0.0],
            [-sp * cl, -sp * sl, cp],
            [cp * cl, cp * sl, sp],
        ]
    )


@dataclass(frozen=True, slots=True)
class LocalFrame:
    """Plant-local East-North-Up frame anchored at a WGS84 origin.

    Parameters
    ----------
    origin_lon_deg, origin_lat_deg : origin longitude / latitude [deg]
    origin_h_m : origin ellipsoidal height [m]
    """

    origin_lon_deg: float
    origin_lat_deg: float
    origin_h_m: float
    _r_enu_from_ecef: np.ndarray = field(init=False, repr=False, compare=False)
    _origin_ecef_m: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (-180.0 <= self.origin_lon_deg <= 180.0) or not (-90.0 <= self.origin_lat_deg <= 90.0):
            raise ValueError(
                f"origin lon/lat out of range: ({self.origin_lon_deg}, {self.origin_lat_deg})"
            )
        object.__setattr__(self, "_r_enu_from_ecef", _enu_rotation(self.origin_lon_deg, self.origin_lat_deg))
        x, y, z = _GEODETIC_TO_ECEF.transform(self.origin_lon_deg, self.origin_lat_deg, self.origin_h_m)
        object.__setattr__(self, "_origin_ecef_m", np.array([x, y, z]))

    def to_enu(self, lon_deg, lat_deg, h_m) -> np.ndarray:
        """Geodetic -> local ENU. Accepts scalars or arrays; returns (..., 3) [m]."""
        x, y, z = _GEODETIC_TO_ECEF.transform(
            np.asarray(lon_deg, float), np.asarray(lat_deg, float), np.asarray(h_m, float)
        )
        d = np.stack([np.asarray(x), np.asarray(y), np.asarray(z)], axis=-1) - self._origin_ecef_m
        return d @ self._r_enu_from_ecef.T

    def to_geodetic(self, enu_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Local ENU (..., 3) [m] -> (lon_deg, lat_deg, h_m) arrays."""
        enu = np.asarray(enu_m, float)
        ecef = enu @ self._r_enu_from_ecef + self._origin_ecef_m
        lon, lat, h = _ECEF_TO_GEODETIC.transform(ecef[..., 0], ecef[..., 1], ecef[..., 2])
        return np.asarray(lon), np.asarray(lat), np.asarray(h)


def ned_to_enu(v_ned) -> np.ndarray:
    """(..., 3) North-East-Down -> East-North-Up (the same swap works both ways)."""
    v = np.asarray(v_ned, float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def enu_to_ned(v_enu) -> np.ndarray:
    """(..., 3) East-North-Up -> North-East-Down."""
    return ned_to_enu(v_enu)


def yaw_ned_deg_to_enu_rad(yaw_deg: float) -> float:
    """Heading from north, clockwise [deg] -> ENU angle from east, counter-clockwise [rad]."""
    return float(np.radians(90.0 - yaw_deg))


def wrap_angle_rad(a):
    """Wrap to (-pi, pi] (pi stays pi, -pi becomes pi)."""
    return np.pi - (np.pi - np.asarray(a)) % (2 * np.pi)


def wrap_angle_deg(a):
    """Wrap to (-180, 180] (180 stays 180, -180 becomes 180)."""
    return 180.0 - (180.0 - np.asarray(a)) % 360.0

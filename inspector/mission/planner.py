"""Sun-, reflection- and shadow-aware inspection planning: plant + camera + time -> `Plan`.

Geometry of one row (plant-local ENU, metres). The row's *centre line* runs through the
mid-height points of its two bench ends (first bench's left end -> last bench's right end);
``axis`` is its horizontal direction (increasing column) and ``facing`` the horizontal direction
the modules face. The camera flies a straight line parallel to the centre line at

    C(t) = p(t) + standoff_m * d(theta),   d(theta) = sin(theta) * facing + cos(theta) * up,

looking back along ``-d`` at the centre line (the row runs across the image, the drone moves
sideways). ``theta`` is the *view elevation* in the cross-row plane measured from the vertical
towards the side the modules face: theta > 0 puts the camera in front of the row ("front"),
theta < 0 behind it ("back"). ``standoff_m`` is therefore the slant distance from the camera to
the module centre line, and the ground sampling distance at the centre line is
``gsd = standoff_m / fx`` (along the row; across it the module is foreshortened by the view
angle, which is limited separately).

A viewpoint is valid for a bench with front normal ``n`` when (``evaluate_viewpoint``):
- view angle  angle(d, n)                  <= max_view_angle_deg
- glare       angle(d, r), r = 2(n.s)n - s >= glare_margin_deg
- own shadow  angle(d, s)                  >= shadow_margin_deg, and the drone's shadow ray
  ``C - t s`` does not land on the bench (within shadow_clearance_m of its top/bottom edges);
and for the whole row: the Sun is at least min_sun_elevation_deg high, the clear-sky
irradiance in every bench plane is >= min_irradiance_w_m2 (0 = off), the camera is at least
min_height_m above the row's ground reference (the lowest module corner of each bench, a
conservative stand-in because the plant file carries no terrain) and at most max_height_m, the
standoff lies in [standoff_min_m, standoff_max_m], and the camera path stays in the geofence.

The standoff comes from the GSD target (``gsd_target_mm_px * fx``) unless the whole bench height
(its slope length) would not fit in ``bench_fill_max`` of the image height; then the smallest
distance where it fits binds. Among the valid view elevations the planner picks the smallest
view angle, penalising margins that are only barely met (``comfort_margin_deg``). The row pass is
re-checked with the Sun at the scheduled start, middle and end of the pass.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field, fields
from datetime import datetime, timedelta
from typing import Sequence

import numpy as np

from inspector.camera import CameraModel
from inspector.errors import PlanningError
from inspector.mission.sun import (
    SunPosition,
    SunTrack,
    TimeWindow,
    angle_between_deg,
    day_start,
    intersect_windows,
    nearest_window,
    plane_irradiance_w_m2,
    specular_direction,
    sun_position,
    sun_track,
    time_windows,
)
from inspector.plant import Plant

_UP = np.array([0.0, 0.0, 1.0])


# --------------------------------------------------------------------------- parameters


@dataclass(frozen=True, slots=True)
class PlannerParams:
    """Planner settings. The first block mirrors the mission config's [planner] section.

    Attributes
    ----------
    max_view_angle_deg : max angle between the module normal and the direction to the camera [deg]
    glare_margin_deg : min angle between the camera direction and the specular direction [deg]
    shadow_margin_deg : min angle between the camera direction and the Sun (own shadow in view) [deg]
    standoff_min_m, standoff_max_m : allowed slant distance to the module centre line [m]
    gsd_target_mm_px : wanted ground sampling distance at the centre line [mm/px]
    min_height_m : min camera height above the row's ground reference [m]
    max_speed_m_s : vehicle speed limit along the row [m/s]
    max_move_per_frame_m : max travel between processed frames (paper: 0.33 m) [m]
    min_irradiance_w_m2 : min clear-sky irradiance in the module plane; 0 disables (RGB) [W/m²]
    geofence_polygon : polygon vertices (lon_deg, lat_deg); empty = none
    geofence_radius_m : circular geofence around the plant centre (horizontal) [m]; 0 = none
    standoff_m : fixed standoff [m]; 0 = choose it from the GSD target and the bench height
    transit_speed_m_s : speed of transit legs between rows [m/s]
    processing_fps : frames the localizer processes per second [1/s]
    min_sun_elevation_deg : below this the Sun is "too low" (long shadows, dark frames) [deg]
    max_height_m : max camera height above take-off (home) [m]
    bench_fill_max : max fraction of the image height the bench's slope may fill [-]
    shadow_clearance_m : the drone's shadow must land this far off a bench's edges [m]
    return_clearance_m : the return (and a transit flown as a straight line) stays at least this far
        above the plant's highest module corner (`clear_height_m`) [m]
    comfort_margin_deg : margins closer than this to their limit are penalised in the choice [deg]
    theta_step_deg : sampling of candidate view elevations [deg]
    window_step_s : sampling of the day when computing inspection windows [s]
    """

    max_view_angle_deg: float = 30.0
    glare_margin_deg: float = 10.0
    shadow_margin_deg: float = 10.0
    standoff_min_m: float = 10.0
    standoff_max_m: float = 30.0
    gsd_target_mm_px: float = 9.0
    min_height_m: float = 5.0
    max_speed_m_s: float = 5.0
    max_move_per_frame_m: float = 0.33
    min_irradiance_w_m2: float = 0.0
    geofence_polygon: tuple[tuple[float, float], ...] = ()
    geofence_radius_m: float = 0.0
    standoff_m: float = 0.0
    processing_fps: float = 3.0
    min_sun_elevation_deg: float = 10.0
    max_height_m: float = 120.0
    bench_fill_max: float = 0.5
    transit_speed_m_s: float = 5.0
    shadow_clearance_m: float = 1.0
    return_clearance_m: float = 4.0
    comfort_margin_deg: float = 3.0
    theta_step_deg: float = 1.0
    window_step_s: float = 600.0

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> PlanningError:
            return PlanningError(f"planner.{name} = {getattr(self, name)!r} {why}")

        for name in ("max_view_angle_deg", "standoff_min_m", "standoff_max_m", "gsd_target_mm_px",
                     "max_speed_m_s", "max_move_per_frame_m", "processing_fps", "max_height_m",
                     "transit_speed_m_s", "theta_step_deg", "window_step_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise bad(name, "must be a number > 0")
        for name in ("glare_margin_deg", "shadow_margin_deg", "min_height_m", "min_irradiance_w_m2",
                     "shadow_clearance_m", "comfort_margin_deg", "geofence_radius_m", "standoff_m",
                     "return_clearance_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise bad(name, "must be a number >= 0")
        if self.max_view_angle_deg >= 90:
            raise bad("max_view_angle_deg", "must be < 90")
        if self.standoff_min_m > self.standoff_max_m:
            raise bad("standoff_min_m", f"exceeds standoff_max_m = {self.standoff_max_m}")
        if not (0 < self.bench_fill_max <= 1):
            raise bad("bench_fill_max", "must be in (0, 1]")
        if not (-90 <= self.min_sun_elevation_deg < 90):
            raise bad("min_sun_elevation_deg", "must be in [-90, 90)")
        if self.min_height_m >= self.max_height_m:
            raise bad("min_height_m", f"must be < max_height_m = {self.max_height_m}")
        if self.geofence_polygon and (len(self.geofence_polygon) < 3 or any(len(p) != 2 for p in self.geofence_polygon)):
            raise bad("geofence_polygon", "must be >= 3 (lon_deg, lat_deg) vertices")
        if self.standoff_m and not (self.standoff_min_m <= self.standoff_m <= self.standoff_max_m):
            raise bad("standoff_m", f"is outside [standoff_min_m, standoff_max_m] = "
                                    f"[{self.standoff_min_m}, {self.standoff_max_m}]")

    @property
    def row_speed_m_s(self) -> float:
        """Speed along a row: the processing limit (m per frame x fps) or the vehicle limit [m/s]."""
        return min(self.max_speed_m_s, self.max_move_per_frame_m * self.processing_fps)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


# --------------------------------------------------------------------------- one viewpoint


@dataclass(frozen=True, slots=True)
class ViewpointCheck:
    """The sun/view rules applied to one camera position and one module.

    Attributes
    ----------
    view_angle_deg : angle between the module normal and (camera - module) [deg]
    glare_margin_deg : angle between (camera - module) and the specular direction [deg]
    shadow_margin_deg : angle between (camera - module) and the direction to the Sun [deg]
    distance_m : camera to module centre [m]
    shadow_on_module : the drone's shadow ray lands on the module/bench (when its extent is given)
    valid : all rules hold
    reason : "" when valid, else every failed rule, "; "-separated
    """

    view_angle_deg: float
    glare_margin_deg: float
    shadow_margin_deg: float
    distance_m: float
    shadow_on_module: bool
    valid: bool
    reason: str


def _shadow_offset_m(cam_m: np.ndarray, center_m: np.ndarray, normal: np.ndarray, slope_dir: np.ndarray,
                     sun_dir: np.ndarray) -> np.ndarray:
    """Where the drone's shadow ray C - t s meets the plane (n, c): its coordinate along the
    in-plane slope direction, relative to c [m]. +inf where the ray never reaches the front side.

    Broadcasting: cam_m (..., 3), the rest broadcast against it.
    """
    ns = np.sum(normal * sun_dir, axis=-1)
    h = np.sum(normal * (cam_m - center_m), axis=-1)  # camera height above the plane
    with np.errstate(divide="ignore", invalid="ignore"):
        t = h / ns
        hit = cam_m - t[..., None] * sun_dir
        v = np.sum((hit - center_m) * slope_dir, axis=-1)
    return np.where((ns > 1e-9) & (h > 0) & (t > 0), v, np.inf)


def evaluate_viewpoint(camera_m, module_center_m, module_normal, sun_dir_enu, params: PlannerParams, *,
                       slope_dir=None, half_height_m: float | None = None) -> ViewpointCheck:
    """Check one viewpoint against the view-angle, glare and own-shadow rules.

    Parameters
    ----------
    camera_m : (3,) camera position, ENU [m]
    module_center_m : (3,) module (or bench) centre [m]
    module_normal : (3,) unit front normal
    sun_dir_enu : (3,) unit vector towards the Sun
    params : the limits (max_view_angle_deg, glare_margin_deg, shadow_margin_deg, standoff range,
             shadow_clearance_m, min_sun_elevation_deg)
    slope_dir, half_height_m : optional in-plane direction across the row (top -> bottom) and half
             the bench's slope length [m]; when given, the drone's shadow landing on the bench
             (within shadow_clearance_m of its edges) also fails the check

    Returns
    -------
    ViewpointCheck
    """
    c = np.asarray(camera_m, float).reshape(3)
    m = np.asarray(module_center_m, float).reshape(3)
    n = np.asarray(module_normal, float).reshape(3)
    s = np.asarray(sun_dir_enu, float).reshape(3)
    n = n / np.linalg.norm(n)
    s = s / np.linalg.norm(s)
    d = c - m
    dist = float(np.linalg.norm(d))
    if dist <= 0:
        raise PlanningError("evaluate_viewpoint: camera and module centre coincide")
    view = float(angle_between_deg(d, n))
    glare = float(angle_between_deg(d, specular_direction(n, s)))
    shadow = float(angle_between_deg(d, s))
    on_module = False
    if slope_dir is not None and half_height_m is not None:
        u = np.asarray(slope_dir, float).reshape(3)
        v = float(_shadow_offset_m(c, m, n, u / np.linalg.norm(u), s))
        on_module = bool(abs(v) <= half_height_m + params.shadow_clearance_m)
    sun_el = math.degrees(math.asin(max(-1.0, min(1.0, float(s[2])))))
    reasons = []
    if sun_el < params.min_sun_elevation_deg:
        reasons.append(f"the Sun is too low (elevation {sun_el:.1f} deg < {params.min_sun_elevation_deg:.1f} deg)")
    if view > params.max_view_angle_deg:
        reasons.append(f"view angle {view:.1f} deg > max {params.max_view_angle_deg:.1f} deg")
    if glare < params.glare_margin_deg:
        reasons.append(f"inside the glare cone ({glare:.1f} deg from the specular direction < {params.glare_margin_deg:.1f} deg)")
    if shadow < params.shadow_margin_deg:
        reasons.append(f"inside the shadow cone ({shadow:.1f} deg from the Sun < {params.shadow_margin_deg:.1f} deg)")
    if on_module:
        reasons.append("the drone's shadow falls on the row")
    if not (params.standoff_min_m - 1e-9 <= dist <= params.standoff_max_m + 1e-9):
        reasons.append(f"distance {dist:.1f} m outside [{params.standoff_min_m:.1f}, {params.standoff_max_m:.1f}] m")
    return ViewpointCheck(view, glare, shadow, dist, on_module, not reasons, "; ".join(reasons))


# --------------------------------------------------------------------------- plan data


@dataclass(frozen=True, slots=True)
class RowPlan:
    """How one row is flown. Positions are plant-local ENU [m] tuples.

    Attributes
    ----------
    row : row index
    side : "front" (camera horizontally on the side the modules face) or "back"
    direction : +1 = along increasing column (left -> right seen from the front), -1 = reverse
    standoff_m : slant distance camera -> module centre line [m]
    height_m : camera height above the module centre line [m]
    height_agl_m : min camera height above the row's ground reference (lowest module corner) [m]
    view_elevation_deg : theta, the camera direction from the vertical towards the facing side [deg]
    yaw_deg : heading of vehicle and gimbal (optical axis), from north clockwise [deg]
    gimbal_pitch_deg : absolute gimbal pitch, negative = down [deg]
    speed_m_s : speed along the row [m/s]
    start_m, end_m : camera path ends (start = the anchor viewpoint) [m]
    anchor_view_m : viewpoint with the starting bench end at the image centre [m]
    anchor_type : "bench_end"
    anchor_bench : bench index at the starting end; anchor_col : its end column
    anchor_module_ids : ids of the modules in that end column (top line first)
    view_angle_deg : worst view angle over the row's benches [deg]
    glare_margin_deg : smallest angle to the specular direction over benches and pass [deg]
    shadow_margin_deg : smallest angle to the Sun over benches and pass [deg]
    gsd_mm_px : standoff / fx [mm/px]
    module_size_px : expected (width, height) of a module in the image [px]
    standoff_binding : what set the standoff: "gsd", "fov", "standoff_min", "standoff_max" or "fixed"
    length_m : camera path length [m]
    duration_s : time along the row [s]
    t_start_s : scheduled start of the pass after the mission time [s]
    """

    row: int
    side: str
    direction: int
    standoff_m: float
    height_m: float
    height_agl_m: float
    view_elevation_deg: float
    yaw_deg: float
    gimbal_pitch_deg: float
    speed_m_s: float
    start_m: tuple[float, float, float]
    end_m: tuple[float, float, float]
    anchor_view_m: tuple[float, float, float]
    anchor_type: str
    anchor_bench: int
    anchor_col: int
    anchor_module_ids: tuple[str, ...]
    view_angle_deg: float
    glare_margin_deg: float
    shadow_margin_deg: float
    gsd_mm_px: float
    module_size_px: tuple[float, float]
    standoff_binding: str
    length_m: float
    duration_s: float
    t_start_s: float


@dataclass(frozen=True, slots=True)
class RowRefusal:
    """A row that cannot be inspected at the plan time, why, and the nearest time it can."""

    row: int
    reason: str
    window: TimeWindow | None


@dataclass(frozen=True, slots=True)
class TransitLeg:
    """A transit between two points of the mission (straight segments through `points_m`).

    kind : "takeoff" (home -> first anchor, climbing first), "row" (end of a row -> the next
    row's anchor) or "return" (last row -> above home, then down)
    """

    kind: str
    points_m: tuple[tuple[float, float, float], ...]
    distance_m: float
    duration_s: float
    to_row: int | None


@dataclass(frozen=True, slots=True)
class Plan:
    """A flyable plan; the controller consumes it unchanged.

    Attributes
    ----------
    mission : mission name
    when : planned start time (aware)
    origin : plant-local frame origin (lon_deg, lat_deg, h_m)
    sun_azimuth_deg, sun_elevation_deg : the Sun at `when` [deg]
    sun_dir_enu : unit vector towards the Sun at `when`
    home_m : take-off / landing point, ENU [m]
    rows : the rows in flight order
    refusals : rows that cannot be flown at `when`, with reasons
    transit : transit legs in flight order (takeoff, between rows, return)
    inspection_distance_m, transit_distance_m, total_distance_m : [m]
    total_duration_s : inspection + transit time [s]
    row_windows : per row (row, windows of the day when the row has a valid viewpoint)
    valid_window : the window containing `when` in which every requested row is plannable, or None
    suggested_window : the nearest such window (== valid_window when `when` is inside one)
    warnings : non-fatal findings (e.g. a transit leg leaving the geofence)
    params : the parameters used
    """

    mission: str
    when: datetime
    origin: tuple[float, float, float]
    sun_azimuth_deg: float
    sun_elevation_deg: float
    sun_dir_enu: tuple[float, float, float]
    home_m: tuple[float, float, float]
    rows: tuple[RowPlan, ...]
    refusals: tuple[RowRefusal, ...]
    transit: tuple[TransitLeg, ...]
    inspection_distance_m: float
    transit_distance_m: float
    total_distance_m: float
    total_duration_s: float
    row_windows: tuple[tuple[int, tuple[TimeWindow, ...]], ...]
    valid_window: TimeWindow | None
    suggested_window: TimeWindow | None
    warnings: tuple[str, ...]
    params: PlannerParams

    @property
    def ok(self) -> bool:
        """True when every requested row has a valid plan."""
        return not self.refusals

    def row_plan(self, row: int) -> RowPlan:
        for r in self.rows:
            if r.row == row:
                return r
        raise KeyError(f"row {row} is not in the plan")

    def refusal_message(self) -> str:
        """One message naming every refused row, its reason and the nearest valid window."""
        parts = [f"plan for {self.mission or 'mission'} at {self.when.isoformat()} refused for "
                 f"{len(self.refusals)} of {len(self.rows) + len(self.refusals)} rows"]
        for r in self.refusals:
            w = f"; nearest valid window {r.window}" if r.window else "; no valid window on this day"
            parts.append(f"row {r.row}: {r.reason}{w}")
        if self.suggested_window is not None:
            parts.append(f"suggested time window for the whole mission: {self.suggested_window}")
        else:
            parts.append("no time on this day lets every row be inspected")
        return "\n  ".join(parts)


# --------------------------------------------------------------------------- row geometry


@dataclass(frozen=True, slots=True)
class RowGeometry:
    """What the planner needs to know about one row (ENU, metres)."""

    row: int
    axis: np.ndarray  # (3,) horizontal, increasing column
    facing: np.ndarray  # (3,) horizontal, the side the modules face
    left_m: np.ndarray  # (3,) first bench, left end, mid-height
    right_m: np.ndarray  # (3,) last bench, right end, mid-height
    centers_m: np.ndarray  # (B, 3) bench centres
    normals: np.ndarray  # (B, 3)
    slope_dirs: np.ndarray  # (B, 3) in-plane, top edge -> bottom edge
    half_heights_m: np.ndarray  # (B,) half the slope length
    ground_z_m: np.ndarray  # (B,) lowest module corner of each bench
    first_bench: int
    last_bench: int
    first_col_ids: tuple[str, ...]
    last_col_ids: tuple[str, ...]
    last_col: int
    module_width_m: float
    module_height_m: float

    @property
    def tilt_deg(self) -> float:
        n = self.normals.mean(axis=0)
        return float(np.degrees(np.arccos(np.clip(n[2] / np.linalg.norm(n), -1, 1))))


def row_geometry(plant: Plant, row: int) -> RowGeometry:
    """Extract a row's centre line, bench planes and bench ends from the plant model."""
    benches = plant.benches(row)
    if not benches:
        raise PlanningError(f"plant {plant.name}: row {row} has no benches")
    normals = np.array([b.normal for b in benches])
    n_mean = normals.mean(axis=0)
    n_mean /= np.linalg.norm(n_mean)
    axis = plant.row_axis(row)
    horiz = n_mean - n_mean[2] * _UP
    if np.linalg.norm(horiz) > 1e-6:
        facing = horiz / np.linalg.norm(horiz)
    else:  # flat modules: "front" is the side to the right of the axis, as the generator builds it
        facing = np.array([axis[1], -axis[0], 0.0])
    axis = np.cross(facing, _UP)
    axis = -axis if axis @ plant.row_axis(row) < 0 else axis
    axis /= np.linalg.norm(axis)
    centers, slopes, half_h, ground = [], [], [], []
    for b in benches:
        c = b.corners_m
        u = 0.5 * ((c[3] - c[0]) + (c[2] - c[1]))
        half_h.append(0.5 * float(np.linalg.norm(u)))
        slopes.append(u / np.linalg.norm(u))
        centers.append(b.center_m)
        idx = b.module_indices
        ground.append(float(plant.corners_m[idx, :, 2].min()))
    first, last = benches[0], benches[-1]
    fcol = first.grid[:, 0]
    lcol = last.grid[:, -1]
    mods = plant.row_modules(row)
    return RowGeometry(
        row=row, axis=axis, facing=facing, left_m=first.left_end_m.copy(), right_m=last.right_end_m.copy(),
        centers_m=np.array(centers), normals=normals, slope_dirs=np.array(slopes),
        half_heights_m=np.array(half_h), ground_z_m=np.array(ground), first_bench=first.bench,
        last_bench=last.bench, first_col_ids=tuple(plant.ids[i] for i in fcol if i >= 0),
        last_col_ids=tuple(plant.ids[i] for i in lcol if i >= 0), last_col=last.n_cols - 1,
        module_width_m=float(np.median([plant.modules[i].width_m for i in mods])),
        module_height_m=float(np.median([plant.modules[i].height_m for i in mods])),
    )


# --------------------------------------------------------------------------- candidate evaluation


@dataclass(frozen=True, slots=True)
class _Candidates:
    """All candidate view elevations of one row evaluated against S Sun directions."""

    theta_deg: np.ndarray  # (K,)
    d: np.ndarray  # (K, 3)
    standoff_m: np.ndarray  # (K,)
    binding: np.ndarray  # (K,) str
    fov_ok: np.ndarray  # (K,)
    height_ok: np.ndarray  # (K,)
    agl_m: np.ndarray  # (K,)
    fence_ok: np.ndarray  # (K,)
    view_deg: np.ndarray  # (K,) worst over benches
    view_ok: np.ndarray  # (K,)
    glare_deg: np.ndarray  # (S, K) worst over benches
    shadow_deg: np.ndarray  # (S, K)
    shadow_ray_ok: np.ndarray  # (S, K)
    sun_ok: np.ndarray  # (S,)
    irr_ok: np.ndarray  # (S,)
    valid: np.ndarray  # (S, K)


def _fence_polygon(plant: Plant, params: PlannerParams):
    """The horizontal geofence in ENU (shapely), the intersection of polygon and circle; None = none."""
    from shapely.geometry import Point, Polygon

    fence = None
    if params.geofence_polygon:
        ll = np.asarray(params.geofence_polygon, float)
        enu = plant.frame.to_enu(ll[:, 0], ll[:, 1], np.full(len(ll), plant.info.origin_h_m))
        fence = Polygon(enu[:, :2])
        if not fence.is_valid:
            raise PlanningError(f"planner.geofence_polygon = {params.geofence_polygon!r} is not a simple polygon")
    if params.geofence_radius_m > 0:
        lo, hi = plant.bounds_m()
        circle = Point(*(0.5 * (lo + hi))[:2]).buffer(params.geofence_radius_m, 64)
        fence = circle if fence is None else fence.intersection(circle)
    return fence


def _evaluate_row(g: RowGeometry, cam: CameraModel, params: PlannerParams, sun_dirs: np.ndarray,
                  dni: np.ndarray, diffuse: np.ndarray, fence, home_z_m: float) -> _Candidates:
    """Evaluate every candidate view elevation of a row against each of S Sun samples."""
    tilt = g.tilt_deg
    lo = max(-85.0, tilt - params.max_view_angle_deg)
    hi = min(85.0, tilt + params.max_view_angle_deg)
    k = max(2, int(round((hi - lo) / params.theta_step_deg)) + 1)
    theta = np.linspace(lo, hi, k)
    th = np.radians(theta)
    d = np.sin(th)[:, None] * g.facing + np.cos(th)[:, None] * _UP  # (K, 3)

    # Standoff: GSD target, or the distance at which the bench slope fits bench_fill_max of the height.
    d_gsd = params.gsd_target_mm_px * 1e-3 * cam.fx
    u_d = d @ g.slope_dirs.T  # (K, B) slope direction . camera direction
    across = np.sqrt(np.clip(1.0 - u_d**2, 0.0, None))
    half_px = params.bench_fill_max * cam.height / 2.0
    d_fov = (cam.fy * g.half_heights_m * across / half_px + g.half_heights_m * np.abs(u_d)).max(axis=1)  # (K,)
    if params.standoff_m > 0:  # fixed by the mission
        standoff = np.full(k, float(params.standoff_m))
        fov_ok = d_fov <= standoff + 1e-9
        binding = np.full(k, "fixed")
    else:
        need = np.maximum(d_gsd, d_fov)
        standoff = np.clip(need, params.standoff_min_m, params.standoff_max_m)
        fov_ok = d_fov <= params.standoff_max_m + 1e-9
        binding = np.where(need > params.standoff_max_m, "standoff_max",
                           np.where(need < params.standoff_min_m, "standoff_min",
                                    np.where(d_fov > d_gsd, "fov", "gsd")))

    # Heights above the per-bench ground reference.
    cam_z = g.centers_m[:, 2][None, :] + standoff[:, None] * d[:, 2:3]  # (K, B)
    agl = (cam_z - g.ground_z_m[None, :])
    height_ok = (agl.min(axis=1) >= params.min_height_m) & (cam_z.max(axis=1) - home_z_m <= params.max_height_m)

    if fence is not None:
        from shapely.geometry import LineString

        fence_ok = np.array([
            fence.covers(LineString([(g.left_m + s_ * di)[:2], (g.right_m + s_ * di)[:2]]))
            for s_, di in zip(standoff, d)])
    else:
        fence_ok = np.ones(k, bool)

    view = angle_between_deg(d[:, None, :], g.normals[None, :, :])  # (K, B)
    view_worst = view.max(axis=1)
    view_ok = view_worst <= params.max_view_angle_deg + 1e-9

    s = np.asarray(sun_dirs, float).reshape(-1, 3)  # (S, 3)
    r = specular_direction(g.normals[None, :, :], s[:, None, :])  # (S, B, 3)
    glare = angle_between_deg(d[None, :, None, :], r[:, None, :, :]).min(axis=2)  # (S, K)
    shadow = angle_between_deg(d[None, :, :], s[:, None, :])  # (S, K)
    cams = g.centers_m[None, :, :] + standoff[:, None, None] * d[:, None, :]  # (K, B, 3)
    v = _shadow_offset_m(cams[None], g.centers_m[None, None], g.normals[None, None], g.slope_dirs[None, None],
                         s[:, None, None, :])  # (S, K, B)
    shadow_ray_ok = (np.abs(v) > g.half_heights_m[None, None, :] + params.shadow_clearance_m).all(axis=2)

    sun_el = np.degrees(np.arcsin(np.clip(s[:, 2], -1, 1)))
    sun_ok = sun_el >= params.min_sun_elevation_deg
    if params.min_irradiance_w_m2 > 0:
        irr = np.array([plane_irradiance_w_m2(g.normals, s[i], float(dni[i]), float(diffuse[i])).min()
                        for i in range(len(s))])
        irr_ok = irr >= params.min_irradiance_w_m2
    else:
        irr_ok = np.ones(len(s), bool)

    static_ok = fov_ok & height_ok & fence_ok & view_ok  # (K,)
    valid = (static_ok[None, :] & (glare >= params.glare_margin_deg) & (shadow >= params.shadow_margin_deg)
             & shadow_ray_ok & sun_ok[:, None] & irr_ok[:, None])
    return _Candidates(theta, d, standoff, binding, fov_ok, height_ok, agl.min(axis=1), fence_ok, view_worst,
                       view_ok, glare, shadow, shadow_ray_ok, sun_ok, irr_ok, valid)


def _choose(c: _Candidates, params: PlannerParams) -> int | None:
    """Index of the best candidate valid for every Sun sample, or None."""
    ok = c.valid.all(axis=0)
    if not ok.any():
        return None
    excess = np.minimum(c.glare_deg.min(axis=0) - params.glare_margin_deg,
                        c.shadow_deg.min(axis=0) - params.shadow_margin_deg)
    score = c.view_deg + 2.0 * np.clip(params.comfort_margin_deg - excess, 0.0, None)
    score = np.where(ok, score, np.inf)
    return int(np.argmin(score))


def _refusal_reason(c: _Candidates, params: PlannerParams, sun: Sequence[SunPosition], g: RowGeometry,
                    cam_irr: np.ndarray | None) -> str:
    """The reason no candidate works, most fundamental first."""
    for i, sp in enumerate(sun):
        when = sp.when.strftime("%H:%M")
        if sp.elevation_deg <= 0:
            return f"the Sun is below the horizon at {when} (elevation {sp.elevation_deg:.1f} deg)"
        if not c.sun_ok[i]:
            return (f"the Sun is too low at {when} (elevation {sp.elevation_deg:.1f} deg < "
                    f"min_sun_elevation_deg {params.min_sun_elevation_deg:.1f})")
        if not c.irr_ok[i]:
            got = f"{cam_irr[i]:.0f} W/m2" if cam_irr is not None else "too low"
            return (f"clear-sky irradiance in the module plane at {when} is {got} < min_irradiance_w_m2 "
                    f"{params.min_irradiance_w_m2:.0f}")
    k = len(c.theta_deg)
    if not c.fov_ok.any():
        return (f"the bench height does not fit {params.bench_fill_max:.0%} of the image within "
                f"standoff_max_m {params.standoff_max_m:.1f} m")
    glare_bad = (c.glare_deg < params.glare_margin_deg).any(axis=0)
    shadow_bad = (c.shadow_deg < params.shadow_margin_deg).any(axis=0)
    ray_bad = ~c.shadow_ray_ok.all(axis=0)
    parts = [f"{int(n)} in the glare cone (< {params.glare_margin_deg:.1f} deg from the specular direction)"
             for n in [glare_bad.sum()] if n]
    parts += [f"{int(n)} in the shadow cone (< {params.shadow_margin_deg:.1f} deg from the Sun)"
              for n in [shadow_bad.sum()] if n]
    parts += [f"{int(n)} cast the drone's shadow on the row" for n in [ray_bad.sum()] if n]
    parts += [f"{int(n)} below min_height_m {params.min_height_m:.1f} m or above max_height_m "
              f"{params.max_height_m:.1f} m" for n in [(~c.height_ok).sum()] if n]
    parts += [f"{int(n)} cannot fit the bench height at the fixed standoff_m {params.standoff_m:.1f} m"
              for n in [(~c.fov_ok).sum()] if n and params.standoff_m > 0]
    parts += [f"{int(n)} leave the geofence" for n in [(~c.fence_ok).sum()] if n]
    parts += [f"{int(n)} exceed the view angle on a bench" for n in [(~c.view_ok).sum()] if n]
    kind = "glare unavoidable: " if glare_bad.all() else ""
    return (f"{kind}no valid viewpoint: of {k} view elevations within {params.max_view_angle_deg:.1f} deg of "
            f"the module normal, " + ", ".join(parts))


# --------------------------------------------------------------------------- row order


def _order_cost(seq: Sequence[tuple[int, int]], ends: np.ndarray, home: np.ndarray) -> float:
    p = home
    total = 0.0
    for i, dr in seq:
        a, b = (ends[i, 0], ends[i, 1]) if dr > 0 else (ends[i, 1], ends[i, 0])
        total += float(np.linalg.norm(a - p))
        p = b
    return total + float(np.linalg.norm(home - p))


def order_rows(ends_m: np.ndarray, home_m) -> list[tuple[int, int]]:
    """Order rows and pick directions to minimise the closed transit tour from home.

    Parameters
    ----------
    ends_m : (N, 2, 3) per row the camera path's left (index 0) and right (index 1) ends [m]
    home_m : (3,) take-off point [m]

    Returns
    -------
    [(row_index, direction), ...] in flight order, direction +1 = left -> right.
    Exact (dynamic programming over subsets) for N <= 8, else the best of serpentine sweeps and
    nearest-neighbour, improved by 2-opt (segment reversal flips directions) and single flips.
    """
    ends = np.asarray(ends_m, float).reshape(-1, 2, 3)
    home = np.asarray(home_m, float).reshape(3)
    n = len(ends)
    if n == 0:
        return []
    if n <= 8:
        return _start_near(_order_exact(ends, home), ends, home)
    cands = []
    # serpentine sweeps in the order of the rows' perpendicular position (both sweep senses, both starts)
    mid = ends.mean(axis=1)
    axis = ends[:, 1] - ends[:, 0]
    axis = axis.mean(axis=0)
    axis[2] = 0.0
    axis /= max(np.linalg.norm(axis), 1e-12)
    perp = np.array([-axis[1], axis[0], 0.0])
    order = list(np.argsort(mid @ perp))
    for o in (order, order[::-1]):
        for d0 in (1, -1):
            cands.append([(int(i), d0 if k % 2 == 0 else -d0) for k, i in enumerate(o)])
    # nearest neighbour
    left = set(range(n))
    p = home
    nn = []
    while left:
        best = min(((float(np.linalg.norm(ends[i, 0 if dr > 0 else 1] - p)), i, dr) for i in left for dr in (1, -1)))
        nn.append((best[1], best[2]))
        p = ends[best[1], 1 if best[2] > 0 else 0]
        left.remove(best[1])
    cands.append(nn)
    best_seq = min(cands, key=lambda s: _order_cost(s, ends, home))
    return _start_near(_two_opt(best_seq, ends, home), ends, home)


def _start_near(seq: list[tuple[int, int]], ends: np.ndarray, home: np.ndarray) -> list[tuple[int, int]]:
    """A closed tour and its reverse cost the same: fly the one whose first leg is shorter."""
    rev = [(i, -dr) for i, dr in reversed(seq)]

    def first_leg(s):
        i, dr = s[0]
        return float(np.linalg.norm(ends[i, 0 if dr > 0 else 1] - home))

    return rev if first_leg(rev) < first_leg(seq) - 1e-9 else seq


def _order_exact(ends: np.ndarray, home: np.ndarray) -> list[tuple[int, int]]:
    n = len(ends)
    # node (i, e): row i exiting at end e (entered at 1-e); direction +1 exits at the right end (1)
    dist_home = np.linalg.norm(ends - home, axis=2)  # (n, 2)
    dist = np.linalg.norm(ends[:, :, None, None, :] - ends[None, None, :, :, :], axis=4)  # (n,2,n,2)
    full = 1 << n
    inf = float("inf")
    cost = np.full((full, n, 2), inf)
    back = {}
    for i in range(n):
        for e in (0, 1):
            cost[1 << i, i, e] = dist_home[i, 1 - e]
    for mask in range(1, full):
        for i in range(n):
            if not mask >> i & 1:
                continue
            for e in (0, 1):
                c0 = cost[mask, i, e]
                if c0 == inf:
                    continue
                for j in range(n):
                    if mask >> j & 1:
                        continue
                    m2 = mask | 1 << j
                    for f in (0, 1):
                        c = c0 + dist[i, e, j, 1 - f]
                        if c < cost[m2, j, f]:
                            cost[m2, j, f] = c
                            back[(m2, j, f)] = (i, e)
    tot = cost[full - 1] + dist_home
    i, e = np.unravel_index(int(np.argmin(tot)), tot.shape)
    seq = []
    mask = full - 1
    state = (int(i), int(e))
    while state is not None:
        seq.append((state[0], 1 if state[1] == 1 else -1))
        prev = back.get((mask, state[0], state[1]))
        mask &= ~(1 << state[0])
        state = prev
    return seq[::-1]


def _two_opt(seq: list[tuple[int, int]], ends: np.ndarray, home: np.ndarray, max_passes: int = 50) -> list[tuple[int, int]]:
    best = list(seq)
    best_c = _order_cost(best, ends, home)
    for _ in range(max_passes):
        improved = False
        for a in range(len(best)):
            for b in range(a, len(best)):
                cand = best[:a] + [(i, -dr) for i, dr in reversed(best[a:b + 1])] + best[b + 1:]
                c = _order_cost(cand, ends, home)
                if c < best_c - 1e-9:
                    best, best_c, improved = cand, c, True
        if not improved:
            break
    return best


# --------------------------------------------------------------------------- the planner


def _vec(v) -> tuple[float, float, float]:
    a = np.asarray(v, float).reshape(3)
    return (float(a[0]), float(a[1]), float(a[2]))


def clear_height_m(plant: Plant, clearance_m: float) -> float:
    """The height above which a flight is clear of the plant: its highest module corner +
    `clearance_m` (plant frame z) [m]."""
    return float(np.asarray(plant.corners_m)[..., 2].max()) + float(clearance_m)


def straight_transit_clear(a_m, b_m, clear_z_m: float) -> bool:
    """Whether the straight line a -> b may be flown as it is (instead of climbing first): the
    height varies linearly along it, so it stays above `clear_z_m` when both ends do."""
    return min(float(np.asarray(a_m, float)[2]), float(np.asarray(b_m, float)[2])) >= clear_z_m


def return_points_m(end_m, home_m, clear_z_m: float = -math.inf) -> list[np.ndarray]:
    """The return from the mission's last point: level at max(its height, `clear_z_m`) to above home
    (climbing first where the last point is lower), then down to home [m].

    The same rule for every mission: a row ends at its pass height, a re-inspection at its last
    close-up (4-7 m above the modules); either returns at that height when it clears the plant,
    instead of climbing to an RTL height first. The autopilot's RTL stays the failsafe.
    """
    e = np.asarray(end_m, float).reshape(3)
    home = np.asarray(home_m, float).reshape(3)
    z = max(float(e[2]), float(clear_z_m))
    pts = [e] + ([np.array([e[0], e[1], z])] if z > e[2] else [])
    return pts + [np.array([home[0], home[1], z]), home.copy()]


def transit_legs(rows: Sequence[RowPlan], home_m, speed_m_s: float, clear_z_m: float = -math.inf) -> list[TransitLeg]:
    """The legs between the inspected rows: take-off climb to the first anchor view point,
    row end -> next anchor, and the return (`return_points_m`: level flight at the end's height,
    at least `clear_z_m`, to above home, then descent)."""
    home = np.asarray(home_m, float)
    legs: list[TransitLeg] = []

    def leg(kind, pts, to_row):
        pts = [np.asarray(q, float) for q in pts]
        dist = float(sum(np.linalg.norm(b - a) for a, b in zip(pts[:-1], pts[1:])))
        return TransitLeg(kind, tuple(_vec(q) for q in pts), dist, dist / speed_m_s, to_row)

    if not rows:
        return legs
    s0 = np.asarray(rows[0].anchor_view_m)
    legs.append(leg("takeoff", [home, [home[0], home[1], s0[2]], s0], rows[0].row))
    for a, b in zip(rows[:-1], rows[1:]):
        legs.append(leg("row", [a.end_m, b.anchor_view_m], b.row))
    legs.append(leg("return", return_points_m(rows[-1].end_m, home, clear_z_m), None))
    return legs


def default_home_m(plant: Plant, clearance_m: float = 15.0) -> np.ndarray:
    """A take-off point clear of the modules: `clearance_m` in front of the front-most row's
    middle (on the side the modules face), at the height of that row's lowest module corner [m]."""
    g = row_geometry(plant, plant.row_ids()[0])
    mid = 0.5 * (g.left_m + g.right_m)
    home = mid + clearance_m * g.facing
    home[2] = float(g.ground_z_m.min())
    return home


class Planner:
    """Plans inspection missions over one plant with one camera and one parameter set.

    The row geometry is extracted once; `plan(when)` can be called for many times.

    Parameters
    ----------
    plant : the plant model (the one the app is given)
    camera : the inspection camera
    params : planner limits
    rows : rows to inspect (default: all rows of the plant)
    home_m : take-off/landing point, ENU [m]; default: 15 m in front of the front-most row's
        middle, at the height of its lowest module corner (`default_home_m`)
    mission : mission name carried into the plan
    """

    def __init__(self, plant: Plant, camera: CameraModel, params: PlannerParams, *, rows: Sequence[int] | None = None,
                 home_m=None, mission: str = "") -> None:
        if not isinstance(params, PlannerParams):
            raise PlanningError(f"params must be PlannerParams, got {type(params).__name__}")
        known = plant.row_ids()
        self.rows = list(known if rows is None else rows)
        bad = [r for r in self.rows if r not in known]
        if bad:
            raise PlanningError(f"plant {plant.name}: rows {bad} do not exist (rows are {known})")
        if not self.rows:
            raise PlanningError("no rows to plan")
        self.plant = plant
        self.camera = camera
        self.params = params
        self.mission = mission
        self.geometry = {r: row_geometry(plant, r) for r in self.rows}
        self.home_m = default_home_m(plant) if home_m is None else np.asarray(home_m, float).reshape(3)
        self.fence = _fence_polygon(plant, params)

    # ---------------------------------------------------------------- sun helpers
    def sun_at(self, when: datetime) -> SunPosition:
        i = self.plant.info
        return sun_position(i.origin_lon_deg, i.origin_lat_deg, when, i.origin_h_m)

    def day_track(self, when: datetime) -> SunTrack:
        i = self.plant.info
        return sun_track(i.origin_lon_deg, i.origin_lat_deg, day_start(when), 86400.0, self.params.window_step_s,
                         i.origin_h_m)

    def _eval(self, g: RowGeometry, suns: Sequence[SunPosition]) -> _Candidates:
        return _evaluate_row(g, self.camera, self.params, np.array([s.direction_enu for s in suns]),
                             np.array([s.dni_w_m2 for s in suns]), np.array([s.diffuse_factor for s in suns]),
                             self.fence, float(self.home_m[2]))

    def row_windows(self, track: SunTrack) -> dict[int, list[TimeWindow]]:
        """Per row, the windows of the track when at least one viewpoint is valid."""
        out = {}
        for r, g in self.geometry.items():
            c = _evaluate_row(g, self.camera, self.params, track.directions_enu, track.dni_w_m2,
                              track.diffuse_factor, self.fence, float(self.home_m[2]))
            out[r] = time_windows(track.times, c.valid.any(axis=1))
        return out

    # ---------------------------------------------------------------- planning
    def _row_plan(self, g: RowGeometry, c: _Candidates, k: int, direction: int, t_start_s: float) -> RowPlan:
        p = self.params
        cam = self.camera
        d = c.d[k]
        D = float(c.standoff_m[k])
        left, right = g.left_m + D * d, g.right_m + D * d
        start, end = (left, right) if direction > 0 else (right, left)
        o = -d
        if math.hypot(o[0], o[1]) > 1e-6:
            yaw = math.degrees(math.atan2(o[0], o[1])) % 360.0
        else:
            yaw = math.degrees(math.atan2(-g.facing[0], -g.facing[1])) % 360.0
        yaw = 0.0 if yaw > 360.0 - 1e-9 else yaw
        pitch = math.degrees(math.asin(max(-1.0, min(1.0, float(o[2])))))
        length = float(np.linalg.norm(end - start))
        speed = p.row_speed_m_s
        u_d = float(np.median(g.slope_dirs @ d))
        size = (cam.fx * g.module_width_m / D, cam.fy * g.module_height_m * math.sqrt(max(0.0, 1 - u_d**2)) / D)
        theta = float(c.theta_deg[k])
        return RowPlan(
            row=g.row, side="front" if theta >= 0 else "back", direction=direction, standoff_m=D,
            height_m=float(D * d[2]), height_agl_m=float(c.agl_m[k]), view_elevation_deg=theta,
            yaw_deg=float(yaw), gimbal_pitch_deg=float(pitch), speed_m_s=float(speed), start_m=_vec(start),
            end_m=_vec(end), anchor_view_m=_vec(start), anchor_type="bench_end",
            anchor_bench=g.first_bench if direction > 0 else g.last_bench,
            anchor_col=0 if direction > 0 else g.last_col,
            anchor_module_ids=g.first_col_ids if direction > 0 else g.last_col_ids,
            view_angle_deg=float(c.view_deg[k]), glare_margin_deg=float(c.glare_deg[:, k].min()),
            shadow_margin_deg=float(c.shadow_deg[:, k].min()), gsd_mm_px=1e3 * D / cam.fx,
            module_size_px=(float(size[0]), float(size[1])), standoff_binding=str(c.binding[k]),
            length_m=length, duration_s=length / speed, t_start_s=float(t_start_s))

    def plan(self, when: datetime) -> Plan:
        """Plan the mission for a start at `when` (timezone-aware). Refused rows are listed in
        `Plan.refusals` with reasons; `Plan.ok` tells whether everything can be flown."""
        p = self.params
        sun0 = self.sun_at(when)
        track = self.day_track(when)
        windows = self.row_windows(track)

        # pass 1: each row with the Sun at the start time
        chosen: dict[int, tuple[_Candidates, int]] = {}
        refusals: dict[int, str] = {}
        for r, g in self.geometry.items():
            c = self._eval(g, [sun0])
            k = _choose(c, p)
            if k is None:
                refusals[r] = _refusal_reason(c, p, [sun0], g, self._irr(g, [sun0]))
            else:
                chosen[r] = (c, k)

        # order and directions from the pass-1 geometry
        plannable = [r for r in self.rows if r in chosen]
        ends = []
        for r in plannable:
            c, k = chosen[r]
            g = self.geometry[r]
            ends.append([g.left_m + c.standoff_m[k] * c.d[k], g.right_m + c.standoff_m[k] * c.d[k]])
        seq = [(plannable[i], dr) for i, dr in order_rows(np.array(ends).reshape(-1, 2, 3), self.home_m)] if plannable else []

        # pass 2: re-choose each row with the Sun at its scheduled start, middle and end
        rows_out: list[RowPlan] = []
        t = 0.0
        prev = None
        for r, dr in seq:
            g = self.geometry[r]
            c, k = chosen[r]
            first = self._row_plan(g, c, k, dr, 0.0)
            p_from = self.home_m if prev is None else np.asarray(prev.end_m)
            if prev is None:
                t += (abs(first.anchor_view_m[2] - p_from[2]) + math.dist(p_from[:2], first.anchor_view_m[:2])) / p.transit_speed_m_s
            else:
                t += math.dist(p_from, first.anchor_view_m) / p.transit_speed_m_s
            suns = [self.sun_at(when + timedelta(seconds=t + f * first.duration_s)) for f in (0.0, 0.5, 1.0)]
            c2 = self._eval(g, suns)
            k2 = _choose(c2, p)
            if k2 is None:
                refusals[r] = "becomes invalid during the pass: " + _refusal_reason(c2, p, suns, g, self._irr(g, suns))
                continue
            rp = self._row_plan(g, c2, k2, dr, t)
            rows_out.append(rp)
            t += rp.duration_s
            prev = rp

        legs = transit_legs(rows_out, self.home_m, self.params.transit_speed_m_s,
                            clear_height_m(self.plant, self.params.return_clearance_m))
        insp = float(sum(r.length_m for r in rows_out))
        trans = float(sum(leg.distance_m for leg in legs))
        dur = float(sum(r.duration_s for r in rows_out) + sum(leg.duration_s for leg in legs))

        warnings = []
        if self.fence is not None:
            from shapely.geometry import LineString, Point

            if not self.fence.covers(Point(self.home_m[:2])):
                warnings.append("home is outside the geofence")
            for leg in legs:
                if not self.fence.covers(LineString([q[:2] for q in leg.points_m])):
                    warnings.append(f"{leg.kind} transit leg to row {leg.to_row} leaves the geofence")

        all_w = None
        for r in self.rows:
            all_w = list(windows[r]) if all_w is None else intersect_windows(all_w, windows[r])
        all_w = all_w or []
        valid_w = next((w for w in all_w if w.contains(when)), None)
        suggested = nearest_window(all_w, when)
        refs = tuple(RowRefusal(r, refusals[r], nearest_window(windows[r], when)) for r in self.rows if r in refusals)
        return Plan(
            mission=self.mission, when=when,
            origin=(self.plant.info.origin_lon_deg, self.plant.info.origin_lat_deg, self.plant.info.origin_h_m),
            sun_azimuth_deg=sun0.azimuth_deg, sun_elevation_deg=sun0.elevation_deg, sun_dir_enu=_vec(sun0.direction_enu),
            home_m=_vec(self.home_m), rows=tuple(rows_out), refusals=refs, transit=tuple(legs),
            inspection_distance_m=insp, transit_distance_m=trans, total_distance_m=insp + trans,
            total_duration_s=dur, row_windows=tuple((r, tuple(windows[r])) for r in self.rows),
            valid_window=valid_w, suggested_window=suggested, warnings=tuple(warnings), params=p)

    def _irr(self, g: RowGeometry, suns: Sequence[SunPosition]) -> np.ndarray:
        return np.array([float(s.plane_irradiance_w_m2(g.normals).min()) for s in suns])


def plan_mission(plant: Plant, camera: CameraModel, when: datetime, params: PlannerParams, *,
                 rows: Sequence[int] | None = None, home_m=None, mission: str = "") -> Plan:
    """Convenience: `Planner(...).plan(when)`."""
    return Planner(plant, camera, params, rows=rows, home_m=home_m, mission=mission).plan(when)


def planner_params_from_mission(cfg) -> PlannerParams:
    """PlannerParams from a `inspector.config.MissionConfig` ([planner] + camera.processing_fps).

    Every key of the [planner] section whose name is a PlannerParams field is copied; the
    processing rate comes from [camera].
    """
    sec = cfg.planner
    names = set(PlannerParams.field_names())
    kw = {}
    for f in fields(sec):
        if f.name in names:
            v = getattr(sec, f.name)
            kw[f.name] = tuple(tuple(float(x) for x in p) for p in v) if f.name == "geofence_polygon" else v
    kw["processing_fps"] = float(cfg.camera.processing_fps)
    return PlannerParams(**kw)


def planner_from_mission(cfg, plant: Plant | None = None, home_m=None) -> Planner:
    """A Planner for a loaded mission (plant loaded from cfg.mission.plant unless given)."""
    from inspector.plant import load_plant

    plant = load_plant(cfg.mission.plant) if plant is None else plant
    rows = list(cfg.mission.rows) or None
    cam, params = cfg.camera.camera_model(), planner_params_from_mission(cfg)
    if getattr(cfg.mission, "camera", "rgb") != "rgb":  # thermal / both: thermography conditions (docs/thermal.md)
        from inspector.thermal import h20t_thermal_640, thermography_params

        cam = h20t_thermal_640()
        params = thermography_params(params, cfg.thermal, cam)
    return Planner(plant, cam, params, rows=rows, home_m=home_m, mission=cfg.name)

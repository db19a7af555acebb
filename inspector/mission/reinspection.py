"""Targeted re-inspection: fly only the benches holding listed modules, start each segment at the
nearest visually recognisable anchor (a bench gap, or a bench end where that is nearer), and
take a close-up of every listed module.

The paper notes that initialising at bench gaps lets an inspection start anywhere in a row, that
known faulty modules can be monitored on later flights, and that object-level localization lets
the drone fill the image with one module. This module turns a list of module ids into such a
flight:

1. `read_targets` reads the list: module ids one per line, a GeoJSON (a run's coverage.geojson,
   an export bundle, a defect-analysis tool's features with an id property or only a geometry)
   or a CSV (a run's patches.csv, any table with a module_id/id column), optionally filtered
   (``where=("status=missing",)``).
2. `ReinspectionPlanner.plan(targets, when)`:
   - groups the targets by bench; consecutive target benches of a row form one *segment*;
   - takes each row's pass geometry (side, standoff, yaw, gimbal pitch, speed) from the normal
     `Planner` (same sun, glare, shadow and view-angle rules);
   - a segment's ends are the boundaries of its benches: a bench gap, or the row's bench end for
     the first/last bench. The segments are ordered and their directions chosen by the planner's
     tour optimisation (`order_segments`); a segment starts at the end the tour reaches first,
     so it starts at a bench end only when that end is the nearer one (or the only one);
   - per target a close-up viewpoint: the oblique GSD (``1000 * distance / (fx * cos(view))``)
     at `closeup_gsd_margin` x the target, the direction the one with the smallest view angle
     (plus a small pull towards the pass direction) that passes `evaluate_viewpoint` (view angle,
     glare, own shadow in view and on the bench) with the Sun at the scheduled time, the minimum
     clearance, the height limits and the geofence;
   - targets of one segment that are close along the row are visited in one *dive* (leave the
     pass line, visit the close-ups in flight order, return to the pass line).
3. The result, `ReinspectionPlan`, holds a regular `Plan` (one `RowPlan` per segment with
   ``anchor_type`` "bench_gap" or "bench_end", transit legs, distances, durations), the
   segments with their waypoint lists and the close-ups. `write_reinspection` writes it into
   plan.geojson (`read_plan` still reads the `Plan` part), `read_reinspection` reads all of it.

For the controller (see docs/reinspection.md): `segment_association_params` (which anchor the
Associator must initialise at), `segment_legs` (the straight legs and holds of a segment in
order), `closeup_patch_ok` and `CloseupHold` (hold at a close-up until a patch of the requested
quality is saved, bounded in time).
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from dataclasses import dataclass, fields, replace
from datetime import datetime, timedelta
from pathlib import Path
from typing import Sequence

import numpy as np

from inspector.camera import CameraModel
from inspector.errors import ConfigError, PlanningError
from inspector.mission.planner import (
    Plan,
    Planner,
    PlannerParams,
    RowPlan,
    clear_height_m,
    evaluate_viewpoint,
    straight_transit_clear,
    transit_legs,
)
from inspector.mission.plan_io import jsonable, tuple3
from inspector.mission.sun import angle_between_deg
from inspector.plant import Plant

_ID_RE = re.compile(r"^\d+-\d+-\d+-\d+$")
_ID_KEYS = ("module_id", "id", "module")
REINSPECTION_FORMAT = "inspector-reinspection/1"


# --------------------------------------------------------------------------- target lists


@dataclass(frozen=True, slots=True)
class TargetList:
    """Module ids to re-inspect, in the order first listed.

    ids : unique module ids
    source : the file they came from
    origins : per id where it was found ("line 3", "feature 7", "row 12")
    """

    ids: tuple[str, ...]
    source: str
    origins: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.ids)


def _parse_where(where: Sequence[str]) -> list[tuple[str, str]]:
    out = []
    for w in where:
        if "=" not in w:
            raise ConfigError(f"--where {w!r} must be KEY=VALUE (e.g. status=missing)")
        k, v = w.split("=", 1)
        out.append((k.strip(), v.strip()))
    return out


def _matches(props: dict, where: list[tuple[str, str]]) -> bool:
    return all(str(props.get(k, "")) == v for k, v in where)


def _nearest_module(plant: Plant, lon: float, lat: float) -> int | None:
    """Plant module whose horizontal footprint contains (lon, lat), else the nearest centre within
    half a module size; None when no module is that close."""
    p = plant.frame.to_enu(np.array([lon]), np.array([lat]), np.array([plant.info.origin_h_m])).reshape(3)
    d = np.linalg.norm(plant.centers_m[:, :2] - p[:2], axis=1)
    i = int(np.argmin(d))
    m = plant.modules[i]
    return i if d[i] <= 0.5 * max(m.width_m, m.height_m) else None


def _geometry_point(geom: dict) -> tuple[float, float]:
    t, c = geom.get("type"), geom.get("coordinates")
    if t == "Point":
        return float(c[0]), float(c[1])
    if t == "Polygon":
        ring = np.asarray(c[0], float)[:, :2]
        if len(ring) > 1 and np.allclose(ring[0], ring[-1]):
            ring = ring[:-1]
        return float(ring[:, 0].mean()), float(ring[:, 1].mean())
    if t == "MultiPolygon":
        ring = np.asarray(c[0][0], float)[:, :2]
        return float(ring[:, 0].mean()), float(ring[:, 1].mean())
    raise ValueError(f"geometry type {t!r} (need Point or Polygon)")


def _from_geojson(text: str, src: str, plant: Plant, where) -> list[tuple[str, str]]:
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise ConfigError(f"{src}: not valid JSON (line {e.lineno}: {e.msg})") from None
    feats = doc.get("features") if isinstance(doc, dict) else None
    if not isinstance(feats, list):
        raise ConfigError(f"{src}: not a GeoJSON FeatureCollection (no 'features' list)")
    out = []
    for k, f in enumerate(feats):
        props = (f or {}).get("properties") or {}
        if where and not _matches(props, where):
            continue
        mid = next((props[key] for key in _ID_KEYS if props.get(key) not in (None, "")), None)
        if mid is not None:
            out.append((str(mid).strip(), f"feature {k}"))
            continue
        geom = (f or {}).get("geometry")
        if not geom:
            raise ConfigError(f"{src}: feature {k} has neither an id property ({', '.join(_ID_KEYS)}) nor a geometry")
        try:
            lon, lat = _geometry_point(geom)
        except (ValueError, TypeError, IndexError, KeyError) as e:
            raise ConfigError(f"{src}: feature {k}: cannot read its geometry ({e})") from None
        i = _nearest_module(plant, lon, lat)
        if i is None:
            raise ConfigError(f"{src}: feature {k} at lon {lon:.7f}, lat {lat:.7f} is on no module of plant "
                              f"{plant.name}")
        out.append((plant.ids[i], f"feature {k}"))
    return out


def _from_csv(text: str, src: str, where) -> list[tuple[str, str]]:
    reader = csv.DictReader(io.StringIO(text))
    header = reader.fieldnames or []
    key = next((k for k in _ID_KEYS if k in header), None)
    if key is None:
        raise ConfigError(f"{src}: line 1: no module id column (need one of {', '.join(_ID_KEYS)}; header is "
                          f"{','.join(header)!r})")
    out = []
    for row in reader:
        if where and not _matches(row, where):
            continue
        v = (row.get(key) or "").strip()
        if v:
            out.append((v, f"line {reader.line_num}"))
    return out


def _from_text(text: str) -> list[tuple[str, str]]:
    out = []
    for n, line in enumerate(text.splitlines(), start=1):
        s = line.split("#", 1)[0].strip()
        if s:
            out.append((s.split()[0].strip(","), f"line {n}"))
    return out


def read_targets(path: str | Path, plant: Plant, where: Sequence[str] = ()) -> TargetList:
    """Read the modules to re-inspect.

    Parameters
    ----------
    path : a text file (module ids, one per line, '#' comments), a GeoJSON (.geojson/.json: features
        with an id/module_id property, or only a Point/Polygon geometry that is mapped to the module
        under it), a CSV (.csv with a module_id or id column, e.g. a run's patches.csv), or a folder
        (a run folder or an export bundle: its coverage.geojson, else patches.csv)
    plant : the plant model the ids must exist in
    where : KEY=VALUE filters on GeoJSON properties / CSV columns, all must hold
        (e.g. ("status=missing",) re-flies what a previous run could not cover)

    Raises
    ------
    ConfigError naming the file, the line/feature and the offending id or field.
    """
    p = Path(path)
    if p.is_dir():
        for name in ("coverage.geojson", "modules.geojson", "patches.csv"):
            if (p / name).is_file():
                p = p / name
                break
        else:
            raise ConfigError(f"{path}: folder has no coverage.geojson, modules.geojson or patches.csv")
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{p}: file not found") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: not a text file (expected ids, GeoJSON or CSV)") from None
    src = str(p)
    wh = _parse_where(where)
    suffix = p.suffix.lower()
    if suffix in (".geojson", ".json") or text.lstrip().startswith("{"):
        raw = _from_geojson(text, src, plant, wh)
    elif suffix == ".csv":
        raw = _from_csv(text, src, wh)
    else:
        if wh:
            raise ConfigError(f"{src}: --where filters need a GeoJSON or CSV, not a plain id list")
        raw = _from_text(text)
    ids, origins, seen = [], [], set()
    bad = []
    for mid, where_found in raw:
        if not _ID_RE.match(mid):
            bad.append(f"{where_found}: {mid!r} is not a module id (row-bench-line-col, e.g. 1-3-0-7)")
            continue
        try:
            plant.index(mid)
        except (KeyError, ValueError, Exception):  # noqa: BLE001 - plant.index raises its own error type
            bad.append(f"{where_found}: module {mid!r} is not in plant {plant.name}")
            continue
        if mid not in seen:
            seen.add(mid)
            ids.append(mid)
            origins.append(where_found)
    if bad:
        more = f" (and {len(bad) - 10} more)" if len(bad) > 10 else ""
        raise ConfigError(f"{src}: " + "; ".join(bad[:10]) + more)
    if not ids:
        sel = f" matching {', '.join(where)}" if where else ""
        raise ConfigError(f"{src}: no module ids{sel}")
    return TargetList(tuple(ids), src, tuple(origins))


# --------------------------------------------------------------------------- parameters and data


@dataclass(frozen=True, slots=True)
class ReinspectionParams:
    """Close-up and segment settings (the row-pass rules are the mission's PlannerParams).

    closeup_gsd_mm_px : GSD a close-up must reach on its module (oblique, worst direction) [mm/px]
    closeup_gsd_margin : plan the viewpoint at this fraction of the target, leaving room for the
        pose error and drift during the hold [-]
    closeup_min_distance_m : clearance from the module centre (obstacles, downwash) [m]
    closeup_fill_max : the module may fill at most this fraction of the image width/height [-]
    closeup_speed_m_s : speed of the dive legs (pass line <-> close-ups) [m/s]
    min_hold_s : settle time at a close-up before patches count [s]
    max_hold_s : give up a close-up after this long (then continue, the module is reported missing) [s]
    dive_merge_m : targets of a segment closer than this along the row share one dive [m]
    pass_standoff_m : standoff of the segments' pass (anchor confirmation and closed-loop tracking
        between the dives; 15 m: on PPA2 the association's gap initialisation was measured
        correct at 15 and 16 m and off by one column at 12, 14 and 18 m from some gaps, see
        docs/reinspection.md); checked by the
        planner's row rules, a row that breaks them is flown at the mission's standoff; 0 = the
        mission's standoff [m]
    cover : "targets" (a segment ends at its last close-up) or "benches" (it runs on to the far
        bench boundary, refreshing the whole benches at the pass standoff)
    dive_from_anchor : the segment's first dive leaves from the anchor view point straight to its
        first close-up (no pass leg to the first target's column) where that line stays above the
        plant's clear height (`straight_transit_clear`); the dive's odometry starts at rest on the
        anchor, after the row check (docs/reinspection.md, "Flown against flown")
    view_step_deg : sampling of the close-up view direction (angle from the normal) [deg]
    azimuth_step_deg : sampling of the direction around the normal [deg]
    pass_pull : weight of the angle to the row pass direction in the close-up choice [-]
    """

    closeup_gsd_mm_px: float = 5.0
    closeup_gsd_margin: float = 0.9
    closeup_min_distance_m: float = 4.0
    closeup_fill_max: float = 0.8
    closeup_speed_m_s: float = 1.5
    min_hold_s: float = 1.0
    max_hold_s: float = 15.0
    dive_merge_m: float = 30.0
    pass_standoff_m: float = 15.0
    cover: str = "targets"
    dive_from_anchor: bool = True
    view_step_deg: float = 2.5
    azimuth_step_deg: float = 15.0
    pass_pull: float = 0.3

    def __post_init__(self) -> None:
        for name in ("closeup_gsd_mm_px", "closeup_min_distance_m", "closeup_speed_m_s", "max_hold_s",
                     "view_step_deg", "azimuth_step_deg"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise PlanningError(f"reinspection.{name} = {v!r} must be a number > 0")
        if not isinstance(self.dive_from_anchor, bool):
            raise PlanningError(f"reinspection.dive_from_anchor = {self.dive_from_anchor!r} must be true or false")
        for name in ("min_hold_s", "dive_merge_m", "pass_pull"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise PlanningError(f"reinspection.{name} = {v!r} must be a number >= 0")
        if not (isinstance(self.pass_standoff_m, (int, float)) and math.isfinite(self.pass_standoff_m)
                and self.pass_standoff_m >= 0):
            raise PlanningError(f"reinspection.pass_standoff_m = {self.pass_standoff_m!r} must be a number >= 0")
        if self.cover not in ("targets", "benches"):
            raise PlanningError(f"reinspection.cover = {self.cover!r} must be 'targets' or 'benches'")
        if not (0 < self.closeup_gsd_margin <= 1):
            raise PlanningError(f"reinspection.closeup_gsd_margin = {self.closeup_gsd_margin!r} must be in (0, 1]")
        if not (0 < self.closeup_fill_max <= 1):
            raise PlanningError(f"reinspection.closeup_fill_max = {self.closeup_fill_max!r} must be in (0, 1]")
        if self.min_hold_s > self.max_hold_s:
            raise PlanningError(f"reinspection.min_hold_s = {self.min_hold_s} exceeds max_hold_s = {self.max_hold_s}")


@dataclass(frozen=True, slots=True)
class CloseupPlan:
    """One close-up viewpoint (plant-local ENU).

    module_id : the listed module; row, bench : where it is
    segment : index of its segment in flight order; order : flight order among all close-ups
    viewpoint_m : camera position [m]; yaw_deg, gimbal_pitch_deg : heading and absolute gimbal
        pitch of the optical axis (towards the module centre) [deg]
    distance_m : camera to module centre [m]
    view_angle_deg, glare_margin_deg, shadow_margin_deg : as `evaluate_viewpoint` [deg]
    gsd_mm_px : planned oblique GSD [mm/px]; gsd_target_mm_px : what the saved patch must reach
    max_view_angle_deg : the view-angle limit the patch must meet [deg]
    min_hold_s, max_hold_s : hold bounds [s]
    t_start_s : scheduled arrival after the mission time [s]
    """

    module_id: str
    row: int
    bench: int
    segment: int
    order: int
    viewpoint_m: tuple[float, float, float]
    yaw_deg: float
    gimbal_pitch_deg: float
    distance_m: float
    view_angle_deg: float
    glare_margin_deg: float
    shadow_margin_deg: float
    gsd_mm_px: float
    gsd_target_mm_px: float
    max_view_angle_deg: float
    min_hold_s: float
    max_hold_s: float
    t_start_s: float


@dataclass(frozen=True, slots=True)
class Waypoint:
    """One point of a segment's path, flown in order.

    kind : "anchor" (segment start, confirm the anchor here), "pass" (on the row pass line: a dive
        leaves or rejoins it), "closeup" (hold here), "end" (segment end)
    position_m : camera position [m]; yaw_deg, gimbal_pitch_deg : attitude to hold there [deg]
    speed_m_s : speed of the leg that arrives here [m/s]
    module_id : the close-up's module ("" otherwise)
    """

    kind: str
    position_m: tuple[float, float, float]
    yaw_deg: float
    gimbal_pitch_deg: float
    speed_m_s: float
    module_id: str = ""


@dataclass(frozen=True, slots=True)
class SegmentPlan:
    """Consecutive target benches of one row, flown in one closed-loop pass.

    index : flight order; row; benches : bench indices in flight order; direction : +1 increasing column
    anchor_type : "bench_gap" or "bench_end"; anchor_benches : (bench_a, bench_b) of the gap, or
        (bench, bench) for a bench end
    start_m, end_m : pass line ends (the anchor viewpoint and the far boundary) [m]
    targets : listed modules of the segment in flight order
    waypoints : the path anchor -> passes/close-ups -> end
    length_m : path length including the dives [m]; duration_s : with the longest holds [s]
    t_start_s : scheduled start [s]
    """

    index: int
    row: int
    benches: tuple[int, ...]
    direction: int
    anchor_type: str
    anchor_benches: tuple[int, int]
    start_m: tuple[float, float, float]
    end_m: tuple[float, float, float]
    targets: tuple[str, ...]
    waypoints: tuple[Waypoint, ...]
    length_m: float
    duration_s: float
    t_start_s: float


@dataclass(frozen=True, slots=True)
class CloseupRefusal:
    module_id: str
    reason: str


@dataclass(frozen=True, slots=True)
class ReinspectionPlan:
    """The re-inspection flight.

    plan : a regular `Plan` (rows = one RowPlan per segment in flight order, anchor_type
        "bench_gap"/"bench_end"; transit legs; distances include the dives; duration the longest holds)
    segments, closeups : in flight order
    targets : the listed ids
    refusals : listed modules without a valid close-up (they are still flown past in their segment)
    params : the close-up settings
    """

    plan: Plan
    segments: tuple[SegmentPlan, ...]
    closeups: tuple[CloseupPlan, ...]
    targets: tuple[str, ...]
    refusals: tuple[CloseupRefusal, ...]
    params: ReinspectionParams

    @property
    def ok(self) -> bool:
        return self.plan.ok and not self.refusals

    def closeup(self, module_id: str) -> CloseupPlan:
        for c in self.closeups:
            if c.module_id == module_id:
                return c
        raise KeyError(f"module {module_id} has no close-up in the plan")


# --------------------------------------------------------------------------- geometry helpers


def _vec(v) -> tuple[float, float, float]:
    a = np.asarray(v, float).reshape(3)
    return (float(a[0]), float(a[1]), float(a[2]))


def yaw_pitch_deg(look_dir) -> tuple[float, float]:
    """Heading (from north, clockwise) and elevation (negative down) of a viewing direction [deg]."""
    o = np.asarray(look_dir, float)
    o = o / np.linalg.norm(o)
    yaw = math.degrees(math.atan2(o[0], o[1])) % 360.0 if math.hypot(o[0], o[1]) > 1e-9 else 0.0
    return (0.0 if yaw > 360.0 - 1e-9 else yaw), math.degrees(math.asin(max(-1.0, min(1.0, float(o[2])))))


def hover_shadow_on_module(camera_m, corners_m, sun_dir_enu, clearance_m: float) -> bool:
    """True when the shadow of a drone hovering at `camera_m` lands on the module (its rectangle
    grown by `clearance_m` on every side).

    The row-pass rule of the planner treats a bench as endless along the row because the drone
    moves along it; a hovering drone casts one stationary shadow, so for a close-up only the
    module being photographed must stay clear of it.
    """
    q = np.asarray(corners_m, float).reshape(4, 3)
    s = np.asarray(sun_dir_enu, float).reshape(3)
    s = s / np.linalg.norm(s)
    c = q.mean(axis=0)
    ex = q[1] - q[0]
    ey = q[3] - q[0]
    w, h = float(np.linalg.norm(ex)), float(np.linalg.norm(ey))
    ex, ey = ex / w, ey / h
    n = np.cross(ey, ex)
    n /= np.linalg.norm(n)
    cam = np.asarray(camera_m, float).reshape(3)
    ns = float(n @ s)
    height = float(n @ (cam - c))
    if ns <= 1e-9 or height <= 0:  # the Sun is behind the module plane, or the drone is behind it
        return False
    hit = cam - (height / ns) * s
    return bool(abs((hit - c) @ ex) <= w / 2 + clearance_m and abs((hit - c) @ ey) <= h / 2 + clearance_m)


def _dist(pts: Sequence) -> float:
    q = np.asarray(pts, float)
    return float(np.linalg.norm(np.diff(q, axis=0), axis=1).sum()) if len(q) > 1 else 0.0


class _RowLine:
    """A row's pass line: centre-line parameter s in metres from the left end, camera offset."""

    def __init__(self, left_m: np.ndarray, right_m: np.ndarray, rp: RowPlan) -> None:
        self.left = np.asarray(left_m, float)
        full = np.asarray(right_m, float) - self.left
        self.length = float(np.linalg.norm(full))
        self.u = full / self.length
        origin = self.left if rp.direction > 0 else self.left + full
        self.offset = np.asarray(rp.start_m, float) - origin
        self.look = -self.offset / np.linalg.norm(self.offset)

    def s_of(self, p) -> float:
        return float((np.asarray(p, float) - self.left) @ self.u)

    def camera(self, s: float) -> np.ndarray:
        return self.left + s * self.u + self.offset


# --------------------------------------------------------------------------- segment order


def _tour_cost(seq: Sequence[tuple[int, int]], starts: np.ndarray, finishes: np.ndarray, home: np.ndarray) -> float:
    """Transit length of a tour as `transit_legs` flies it: climb above home then straight to the
    first start, straight between segments, level to above home then down [m]."""
    total, p = 0.0, None
    for i, d in seq:
        e = 0 if d > 0 else 1
        a = starts[i, e]
        total += (abs(a[2] - home[2]) + float(np.linalg.norm(a[:2] - home[:2]))) if p is None \
            else float(np.linalg.norm(a - p))
        total += float(np.linalg.norm(finishes[i, e] - a))
        p = finishes[i, e]
    if p is not None:
        total += float(np.linalg.norm(p[:2] - home[:2])) + abs(p[2] - home[2])
    return total


def order_segments(starts_m, finishes_m, home_m) -> list[tuple[int, int]]:
    """Order the segments and pick their directions for the shortest flight from home and back.

    Unlike `order_rows`, a segment flown the other way need not end where it started: with
    ``cover="targets"`` it ends at its last close-up.

    Parameters
    ----------
    starts_m, finishes_m : (N, 2, 3) per segment where it starts and where it ends, index 0 when flown
        in +column direction, 1 when flown in -column direction [m]
    home_m : (3,) take-off and landing point [m]

    Returns
    -------
    [(segment_index, direction), ...] in flight order. Exact (every order and direction) for N <= 5,
    else nearest neighbour improved by moving and flipping single segments.
    """
    st = np.asarray(starts_m, float).reshape(-1, 2, 3)
    fi = np.asarray(finishes_m, float).reshape(-1, 2, 3)
    home = np.asarray(home_m, float).reshape(3)
    n = len(st)
    if n == 0:
        return []
    if n <= 5:
        from itertools import permutations, product

        best, best_c = None, float("inf")
        for perm in permutations(range(n)):
            for dirs in product((1, -1), repeat=n):
                s = list(zip(perm, dirs))
                c = _tour_cost(s, st, fi, home)
                if c < best_c - 1e-9:
                    best, best_c = s, c
        return best
    left, seq, p = set(range(n)), [], home
    while left:
        _, i, d = min((float(np.linalg.norm(st[i, 0 if d > 0 else 1] - p)), i, d) for i in left for d in (1, -1))
        seq.append((i, d))
        p = fi[i, 0 if d > 0 else 1]
        left.remove(i)
    best_c = _tour_cost(seq, st, fi, home)
    improved = True
    while improved:
        improved = False
        for a in range(n):
            for b in range(n):
                for flip in (1, -1):
                    s = list(seq)
                    i, d = s.pop(a)
                    s.insert(b, (i, d * flip))
                    c = _tour_cost(s, st, fi, home)
                    if c < best_c - 1e-9:
                        seq, best_c, improved = s, c, True
    return seq


# --------------------------------------------------------------------------- planner


class ReinspectionPlanner:
    """Plans re-inspection flights of listed modules over one plant.

    Parameters
    ----------
    plant, camera, params : as `Planner` (params are the mission's row-pass rules)
    reinspection : close-up settings
    home_m : take-off/landing point [m] (default as `Planner`)
    mission : mission name carried into the plan
    """

    def __init__(self, plant: Plant, camera: CameraModel, params: PlannerParams,
                 reinspection: ReinspectionParams = ReinspectionParams(), *, home_m=None, mission: str = "") -> None:
        self.plant, self.camera, self.params, self.rp = plant, camera, params, reinspection
        self.home_m = home_m
        self.mission = mission

    # ------------------------------------------------------------ close-up viewpoint
    def closeup_viewpoint(self, module_id: str, sun_dir_enu, pass_look=None, planner: Planner | None = None):
        """Best close-up viewpoint of one module with the Sun at `sun_dir_enu`.

        Returns (camera_m, check, gsd_mm_px) or (None, reason, None).
        `pass_look` : the row pass's viewing direction (camera -> module); directions near it are
        preferred so the dive is a short straight move.
        """
        plant, cam, rp = self.plant, self.camera, self.rp
        i = plant.index(module_id)
        m = plant.modules[i]
        c = plant.centers_m[i]
        n = m.normal / np.linalg.norm(m.normal)
        bench = plant.bench(m.row, m.bench)
        ground_z = float(plant.corners_m[bench.module_indices, :, 2].min())
        home_z = float(planner.home_m[2]) if planner is not None else ground_z
        fence = planner.fence if planner is not None else None
        params = replace(self.params, standoff_min_m=min(rp.closeup_min_distance_m, self.params.standoff_max_m))
        e1 = np.cross(n, [0.0, 0.0, 1.0])
        e1 = e1 / np.linalg.norm(e1) if np.linalg.norm(e1) > 1e-6 else np.array([1.0, 0.0, 0.0])
        e2 = np.cross(n, e1)
        back = None if pass_look is None else -np.asarray(pass_look, float)
        # module extent across the image: it must fit closeup_fill_max of the frame
        fit_m = max(m.width_m * cam.fx / (rp.closeup_fill_max * cam.width),
                    m.height_m * cam.fy / (rp.closeup_fill_max * cam.height))
        best, best_score, reasons = None, float("inf"), {}
        views = np.arange(0.0, params.max_view_angle_deg + 1e-9, rp.view_step_deg)
        for a in views:
            az_list = [0.0] if a == 0 else np.arange(0.0, 360.0, rp.azimuth_step_deg)
            for b in az_list:
                ar, br = math.radians(a), math.radians(b)
                d = math.cos(ar) * n + math.sin(ar) * (math.cos(br) * e1 + math.sin(br) * e2)
                dist = rp.closeup_gsd_margin * rp.closeup_gsd_mm_px * 1e-3 * cam.fx * math.cos(ar)
                if dist < params.standoff_min_m:
                    reasons["closer than closeup_min_distance_m"] = reasons.get("closer than closeup_min_distance_m", 0) + 1
                    continue
                if dist < fit_m:
                    reasons["module does not fit the image"] = reasons.get("module does not fit the image", 0) + 1
                    continue
                pos = c + dist * d
                if pos[2] - ground_z < params.min_height_m or pos[2] - home_z > params.max_height_m:
                    reasons["height limits"] = reasons.get("height limits", 0) + 1
                    continue
                if fence is not None:
                    from shapely.geometry import Point

                    if not fence.covers(Point(pos[:2])):
                        reasons["geofence"] = reasons.get("geofence", 0) + 1
                        continue
                chk = evaluate_viewpoint(pos, c, n, sun_dir_enu, params)
                if chk.valid and hover_shadow_on_module(pos, plant.corners_m[i], sun_dir_enu,
                                                        params.shadow_clearance_m):
                    chk = replace(chk, valid=False, shadow_on_module=True,
                                  reason="the drone's shadow falls on the module")
                if not chk.valid:
                    for r in chk.reason.split("; "):
                        key = r.split(" (")[0].split(" deg")[0]
                        reasons[key] = reasons.get(key, 0) + 1
                    continue
                excess = min(chk.glare_margin_deg - params.glare_margin_deg,
                             chk.shadow_margin_deg - params.shadow_margin_deg)
                score = chk.view_angle_deg + 2.0 * max(0.0, params.comfort_margin_deg - excess)
                if back is not None:
                    score += rp.pass_pull * float(angle_between_deg(d, back))
                if score < best_score:
                    gsd = 1e3 * dist / (cam.fx * max(math.cos(math.radians(chk.view_angle_deg)), 1e-3))
                    best, best_score = (pos, chk, gsd), score
        if best is None:
            why = ", ".join(f"{k} ({v})" for k, v in sorted(reasons.items(), key=lambda kv: -kv[1]))
            return None, f"no valid close-up viewpoint at {rp.closeup_gsd_mm_px:g} mm/px: {why}", None
        return best

    # ------------------------------------------------------------ the plan
    def _pass_planners(self, rows: list[int]) -> tuple[Planner, Planner | None]:
        """The planner for the segments' pass (at `pass_standoff_m`) and the mission's own (the
        fallback for rows the lower pass cannot fly under the rules); None when they coincide."""
        p, x = self.params, self.rp.pass_standoff_m
        base = Planner(self.plant, self.camera, p, rows=rows, home_m=self.home_m, mission=self.mission)
        if x <= 0 or x == p.standoff_m:
            return base, None
        if x > p.standoff_max_m:
            raise PlanningError(f"reinspection.pass_standoff_m = {x} exceeds planner.standoff_max_m = {p.standoff_max_m}")
        low = replace(p, standoff_m=float(x), standoff_min_m=min(p.standoff_min_m, float(x)))
        return Planner(self.plant, self.camera, low, rows=rows, home_m=self.home_m, mission=self.mission), base

    def plan(self, targets: TargetList | Sequence[str], when: datetime) -> ReinspectionPlan:
        """Plan the re-inspection of `targets` starting at `when` (timezone-aware)."""
        plant, rp = self.plant, self.rp
        ids = tuple(targets.ids) if isinstance(targets, TargetList) else tuple(targets)
        if not ids:
            raise PlanningError("no modules to re-inspect")
        for mid in ids:
            plant.index(mid)
        mods = [plant.module(mid) for mid in ids]
        rows = sorted({m.row for m in mods})
        planner, fallback = self._pass_planners(rows)
        base = planner.plan(when)
        warnings = list(base.warnings)
        row_plans_by_row = {x.row: x for x in base.rows}
        refusals_rows = list(base.refusals)
        if fallback is not None and base.refusals:
            fb = fallback.plan(when)
            for x in fb.rows:
                if x.row not in row_plans_by_row:
                    row_plans_by_row[x.row] = x
                    warnings.append(f"row {x.row}: the {rp.pass_standoff_m:g} m re-inspection pass breaks the rules "
                                    f"({base.refusal_message()}); flown at the mission's {x.standoff_m:g} m")
            refusals_rows = [r for r in base.refusals if r.row not in row_plans_by_row]
            base = replace(base, refusals=tuple(refusals_rows))
        p = base.params
        home = np.asarray(planner.home_m, float)

        # segments: maximal runs of consecutive target benches per row (plannable rows only)
        seg_defs = []  # (row, [bench indices ascending])
        for r in rows:
            if r not in row_plans_by_row:
                continue
            order = [b.bench for b in plant.benches(r)]
            want = sorted({m.bench for m in mods if m.row == r}, key=order.index)
            run: list[int] = []
            for b in want:
                if run and order.index(b) == order.index(run[-1]) + 1:
                    run.append(b)
                else:
                    if run:
                        seg_defs.append((r, run))
                    run = [b]
            if run:
                seg_defs.append((r, run))

        lines = {r: _RowLine(planner.geometry[r].left_m, planner.geometry[r].right_m, x)
                 for r, x in row_plans_by_row.items()}
        bounds = []  # per segment: ((point_m, anchor_type, benches) left, (...) right)
        for r, run in seg_defs:
            bs = plant.benches(r)
            first, last = bs[0].bench, bs[-1].bench
            gaps = {(g.bench_a, g.bench_b): g for g in plant.bench_gaps(r)}
            b0, b1 = run[0], run[-1]
            prev_b = bs[[b.bench for b in bs].index(b0) - 1].bench if b0 != first else None
            next_b = bs[[b.bench for b in bs].index(b1) + 1].bench if b1 != last else None
            left = ((plant.bench(r, b0).left_end_m, "bench_end", (b0, b0)) if prev_b is None
                    else (gaps[(prev_b, b0)].center_m, "bench_gap", (prev_b, b0)))
            right = ((plant.bench(r, b1).right_end_m, "bench_end", (b1, b1)) if next_b is None
                     else (gaps[(b1, next_b)].center_m, "bench_gap", (b1, next_b)))
            bounds.append((left, right))
        # per segment and direction (index 0: +1, 1: -1): where it starts and where it ends
        starts = np.zeros((len(seg_defs), 2, 3))
        finishes = np.zeros((len(seg_defs), 2, 3))
        for k, ((r, run), (lb, rb)) in enumerate(zip(seg_defs, bounds)):
            line = lines[r]
            s_l, s_r = line.s_of(lb[0]), line.s_of(rb[0])
            s_t = [line.s_of(plant.centers_m[plant.index(m.id)]) for m in mods if m.row == r and m.bench in run]
            starts[k] = [line.camera(s_l), line.camera(s_r)]
            if rp.cover == "benches":
                finishes[k] = [line.camera(s_r), line.camera(s_l)]
            else:  # the segment ends at its last close-up, near the pass point of the last target
                finishes[k] = [line.camera(max(s_t)), line.camera(min(s_t))]
        seq = order_segments(starts, finishes, home)

        segments: list[SegmentPlan] = []
        closeups: list[CloseupPlan] = []
        refusals: list[CloseupRefusal] = []
        row_plans: list[RowPlan] = []
        t = 0.0
        pos = home.copy()
        first_leg = True
        clear_z = clear_height_m(plant, p.return_clearance_m)
        for si, (k, direction) in enumerate(seq):
            r, run = seg_defs[k]
            line = lines[r]
            base_rp = row_plans_by_row[r]
            (lp, lt, lb), (rpnt, rt, rb) = bounds[k]
            s_l, s_r = line.s_of(lp), line.s_of(rpnt)
            s_a, s_b = (s_l, s_r) if direction > 0 else (s_r, s_l)
            a_type, a_benches = (lt, lb) if direction > 0 else (rt, rb)
            start = line.camera(s_a)
            if first_leg:
                t += (abs(start[2] - pos[2]) + math.dist(pos[:2], start[:2])) / p.transit_speed_m_s
                first_leg = False
            else:
                t += math.dist(pos, start) / p.transit_speed_m_s
            t_seg = t
            yaw, pitch = base_rp.yaw_deg, base_rp.gimbal_pitch_deg
            seg_targets = sorted((m for m in mods if m.row == r and m.bench in run),
                                 key=lambda m: direction * line.s_of(plant.centers_m[plant.index(m.id)]))
            wps = [Waypoint("anchor", _vec(start), yaw, pitch, p.transit_speed_m_s)]
            cur, cur_s = start, s_a
            # dives: consecutive targets close along the row
            dives: list[list] = []
            for m in seg_targets:
                s_m = line.s_of(plant.centers_m[plant.index(m.id)])
                if dives and abs(s_m - dives[-1][-1][1]) <= rp.dive_merge_m:
                    dives[-1].append((m, s_m))
                else:
                    dives.append([(m, s_m)])
            for di, dive in enumerate(dives):
                s_in, s_out = dive[0][1], dive[-1][1]
                p_in = line.camera(s_in)
                t += abs(s_in - cur_s) / base_rp.speed_m_s
                if abs(s_in - cur_s) > 1e-6:
                    wps.append(Waypoint("pass", _vec(p_in), yaw, pitch, base_rp.speed_m_s))
                cur, cur_s = p_in, s_in
                for m, s_m in dive:
                    sun_t = planner.sun_at(when + timedelta(seconds=t))
                    sun_e = planner.sun_at(when + timedelta(seconds=t + rp.max_hold_s + 60.0))
                    vp, chk, gsd = self.closeup_viewpoint(m.id, sun_t.direction_enu, line.look, planner)
                    if vp is not None:  # the chosen viewpoint must also hold at the end of the hold
                        again = evaluate_viewpoint(vp, plant.centers_m[plant.index(m.id)], m.normal,
                                                   sun_e.direction_enu,
                                                   replace(p, standoff_min_m=min(rp.closeup_min_distance_m,
                                                                                 p.standoff_max_m)))
                        if not again.valid:
                            vp, chk = None, f"the close-up becomes invalid during the hold: {again.reason}"
                    if vp is None:
                        refusals.append(CloseupRefusal(m.id, str(chk)))
                        continue
                    if rp.dive_from_anchor and len(wps) == 2 and wps[1].kind == "pass" and \
                            straight_transit_clear(start, vp, clear_z):
                        # the first close-up straight from the anchor: no pass leg to its column
                        t -= abs(s_in - s_a) / base_rp.speed_m_s
                        wps.pop()
                        cur = start
                    leg = float(np.linalg.norm(vp - cur))
                    t += leg / rp.closeup_speed_m_s
                    cyaw, cpitch = yaw_pitch_deg(plant.centers_m[plant.index(m.id)] - vp)
                    closeups.append(CloseupPlan(
                        module_id=m.id, row=r, bench=m.bench, segment=si, order=len(closeups), viewpoint_m=_vec(vp),
                        yaw_deg=cyaw, gimbal_pitch_deg=cpitch, distance_m=chk.distance_m,
                        view_angle_deg=chk.view_angle_deg, glare_margin_deg=chk.glare_margin_deg,
                        shadow_margin_deg=chk.shadow_margin_deg, gsd_mm_px=float(gsd),
                        gsd_target_mm_px=rp.closeup_gsd_mm_px, max_view_angle_deg=p.max_view_angle_deg,
                        min_hold_s=rp.min_hold_s, max_hold_s=rp.max_hold_s, t_start_s=float(t)))
                    wps.append(Waypoint("closeup", _vec(vp), cyaw, cpitch, rp.closeup_speed_m_s, m.id))
                    t += rp.max_hold_s
                    cur = vp
                if rp.cover == "targets" and di == len(dives) - 1:
                    break  # the segment ends at its last close-up: the transit leaves from there
                p_out = line.camera(s_out)
                if not np.allclose(cur, p_out):
                    t += float(np.linalg.norm(p_out - cur)) / rp.closeup_speed_m_s
                    wps.append(Waypoint("pass", _vec(p_out), yaw, pitch, rp.closeup_speed_m_s))
                cur, cur_s = p_out, s_out
            if rp.cover == "benches":
                t += abs(s_b - cur_s) / base_rp.speed_m_s
                end = line.camera(s_b)
                wps.append(Waypoint("end", _vec(end), yaw, pitch, base_rp.speed_m_s))
            else:
                end = np.asarray(cur, float)
                last = wps[-1]
                wps.append(Waypoint("end", _vec(end), last.yaw_deg, last.gimbal_pitch_deg, last.speed_m_s))
            length = _dist([w.position_m for w in wps])
            seg = SegmentPlan(index=si, row=r, benches=tuple(run if direction > 0 else run[::-1]), direction=direction,
                              anchor_type=a_type, anchor_benches=a_benches, start_m=_vec(start), end_m=_vec(end),
                              targets=tuple(m.id for m in seg_targets), waypoints=tuple(wps), length_m=length,
                              duration_s=float(t - t_seg), t_start_s=float(t_seg))
            segments.append(seg)
            row_plans.append(self._segment_row_plan(base_rp, seg, run, direction))
            pos = end

        legs = transit_legs(row_plans, home, p.transit_speed_m_s, clear_z)
        insp = float(sum(s.length_m for s in segments))
        trans = float(sum(leg.distance_m for leg in legs))
        dur = float(sum(s.duration_s for s in segments) + sum(leg.duration_s for leg in legs))
        plan = replace(base, rows=tuple(row_plans), transit=tuple(legs), inspection_distance_m=insp,
                       transit_distance_m=trans, total_distance_m=insp + trans, total_duration_s=dur,
                       warnings=tuple(warnings))
        return ReinspectionPlan(plan, tuple(segments), tuple(closeups), ids, tuple(refusals), rp)

    def _segment_row_plan(self, base: RowPlan, seg: SegmentPlan, run: list[int], direction: int) -> RowPlan:
        plant = self.plant
        b_start = run[0] if direction > 0 else run[-1]
        bench = plant.bench(seg.row, b_start)
        col = 0 if direction > 0 else bench.n_cols - 1
        ids = [plant.ids[i] for i in bench.grid[:, col] if i >= 0]
        if seg.anchor_type == "bench_gap":  # the facing end column across the gap, too
            other = seg.anchor_benches[0] if seg.anchor_benches[1] == b_start else seg.anchor_benches[1]
            ob = plant.bench(seg.row, other)
            ocol = ob.n_cols - 1 if direction > 0 else 0
            ids += [plant.ids[i] for i in ob.grid[:, ocol] if i >= 0]
        return replace(base, start_m=seg.start_m, end_m=seg.end_m, anchor_view_m=seg.start_m,
                       anchor_type=seg.anchor_type, anchor_bench=b_start, anchor_col=col,
                       anchor_module_ids=tuple(ids), direction=direction, length_m=seg.length_m,
                       duration_s=seg.duration_s, t_start_s=seg.t_start_s)


def reinspection_planner_from_mission(cfg, reinspection: ReinspectionParams = ReinspectionParams(),
                                      plant: Plant | None = None, home_m=None) -> ReinspectionPlanner:
    """A ReinspectionPlanner for a loaded mission: the camera, row-pass rules and plant of
    `planner_from_mission` (plant from cfg.mission.plant unless given)."""
    from inspector.mission.planner import planner_from_mission

    base = planner_from_mission(cfg, plant=plant, home_m=home_m)
    return ReinspectionPlanner(base.plant, base.camera, base.params, reinspection, home_m=home_m,
                               mission=base.mission)


# --------------------------------------------------------------------------- plan.geojson


def reinspection_to_geojson(rplan: ReinspectionPlan) -> dict:
    """plan.geojson of the `Plan` part plus one Point per close-up (kind "closeup") and one
    LineString per segment path (kind "segment"), and a top-level "reinspection" object."""
    from inspector.geo import LocalFrame
    from inspector.mission.plan_io import plan_to_geojson

    doc = plan_to_geojson(rplan.plan)
    frame = LocalFrame(*rplan.plan.origin)

    def ll(pts):
        q = np.asarray(pts, float).reshape(-1, 3)
        lon, lat, h = frame.to_geodetic(q)
        return [[round(float(a), 9), round(float(b), 9), round(float(c), 3)] for a, b, c in zip(lon, lat, h)]

    for c in rplan.closeups:
        props = {f.name: jsonable(getattr(c, f.name)) for f in fields(CloseupPlan)}
        props["kind"] = "closeup"
        doc["features"].append({"type": "Feature", "geometry": {"type": "Point", "coordinates": ll(c.viewpoint_m)[0]},
                                "properties": props})
    for s in rplan.segments:
        props = {f.name: jsonable(getattr(s, f.name)) for f in fields(SegmentPlan) if f.name != "waypoints"}
        props["waypoints"] = [{f.name: jsonable(getattr(w, f.name)) for f in fields(Waypoint)} for w in s.waypoints]
        props["kind"] = "segment"
        doc["features"].append({"type": "Feature", "geometry": {"type": "LineString",
                                                                "coordinates": ll([w.position_m for w in s.waypoints])},
                                "properties": props})
    doc["reinspection"] = {"format": REINSPECTION_FORMAT, "targets": list(rplan.targets),
                           "refusals": [{"module_id": r.module_id, "reason": r.reason} for r in rplan.refusals],
                           "params": {f.name: getattr(rplan.params, f.name) for f in fields(ReinspectionParams)}}
    return doc


def write_reinspection(rplan: ReinspectionPlan, path: str | Path) -> Path:
    """Write the re-inspection plan.geojson (readable by `read_plan` and `read_reinspection`)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(reinspection_to_geojson(rplan), indent=1))
    return p


def read_reinspection(path: str | Path) -> ReinspectionPlan:
    """Read a plan.geojson written by `write_reinspection` (exact round trip)."""
    from inspector.mission.plan_io import plan_from_geojson

    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError:
        raise PlanningError(f"{p}: file not found") from None
    except json.JSONDecodeError as e:
        raise PlanningError(f"{p}: not valid JSON (line {e.lineno}: {e.msg})") from None
    plan = plan_from_geojson(doc, str(p))
    meta = doc.get("reinspection")
    if not isinstance(meta, dict) or meta.get("format") != REINSPECTION_FORMAT:
        raise PlanningError(f"{p}: not a re-inspection plan (no reinspection.format = {REINSPECTION_FORMAT!r})")
    try:
        cps, segs = [], []
        for f in doc["features"]:
            pr = f["properties"]
            if pr.get("kind") == "closeup":
                kw = {fl.name: pr[fl.name] for fl in fields(CloseupPlan)}
                kw["viewpoint_m"] = tuple3(kw["viewpoint_m"])
                cps.append(CloseupPlan(**kw))
            elif pr.get("kind") == "segment":
                kw = {fl.name: pr[fl.name] for fl in fields(SegmentPlan) if fl.name != "waypoints"}
                kw["benches"] = tuple(int(b) for b in kw["benches"])
                kw["anchor_benches"] = (int(kw["anchor_benches"][0]), int(kw["anchor_benches"][1]))
                kw["start_m"], kw["end_m"] = tuple3(kw["start_m"]), tuple3(kw["end_m"])
                kw["targets"] = tuple(kw["targets"])
                kw["waypoints"] = tuple(Waypoint(w["kind"], tuple3(w["position_m"]), w["yaw_deg"], w["gimbal_pitch_deg"],
                                                 w["speed_m_s"], w["module_id"]) for w in pr["waypoints"])
                segs.append(SegmentPlan(**kw))
        params = ReinspectionParams(**meta["params"])
        return ReinspectionPlan(plan, tuple(sorted(segs, key=lambda s: s.index)),
                                tuple(sorted(cps, key=lambda c: c.order)), tuple(meta["targets"]),
                                tuple(CloseupRefusal(r["module_id"], r["reason"]) for r in meta["refusals"]), params)
    except (KeyError, TypeError, ValueError) as e:
        raise PlanningError(f"{p}: broken re-inspection plan ({type(e).__name__}: {e})") from None


def write_reinspection_png(rplan: ReinspectionPlan, plant: Plant, path: str | Path, dpi: int = 110) -> Path:
    """Map: modules (listed ones red), segment paths with dives, anchors by type, transit, home."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(11, 6))
    listed = {plant.index(m) for m in rplan.targets}
    colors = ["#d62728" if i in listed else "#b8c4d6" for i in range(len(plant.modules))]
    ax.add_collection(PolyCollection(plant.corners_m[:, :, :2], facecolors=colors, edgecolors="none"))
    for leg in rplan.plan.transit:
        q = np.asarray(leg.points_m)
        ax.plot(q[:, 0], q[:, 1], "--", color="0.45", lw=1)
    for s in rplan.segments:
        q = np.asarray([w.position_m for w in s.waypoints])
        ax.plot(q[:, 0], q[:, 1], "-", color="#d2691e", lw=1.8)
        mk = "o" if s.anchor_type == "bench_gap" else "s"
        ax.plot(*s.start_m[:2], mk, ms=8, mfc="yellow", mec="k", zorder=4)
        ax.text(s.start_m[0], s.start_m[1], f"  {s.index + 1}: {s.anchor_type} {s.anchor_benches}", fontsize=7)
    for c in rplan.closeups:
        ax.plot(*c.viewpoint_m[:2], "^", ms=6, mfc="#9467bd", mec="k", zorder=5)
    ax.plot(*rplan.plan.home_m[:2], "s", ms=9, mfc="lime", mec="k", label="home")
    ax.plot([], [], "o", mfc="yellow", mec="k", label="bench-gap anchor")
    ax.plot([], [], "s", mfc="yellow", mec="k", label="bench-end anchor")
    ax.plot([], [], "^", mfc="#9467bd", mec="k", label="close-up")
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_title(f"{rplan.plan.mission} re-inspection of {len(rplan.targets)} modules: "
                 f"{rplan.plan.total_distance_m:.0f} m, {rplan.plan.total_duration_s / 60:.1f} min (longest holds)",
                 fontsize=9)
    ax.legend(loc="lower right", fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(p, dpi=dpi)
    plt.close(fig)
    return p


# --------------------------------------------------------------------------- for the controller


def segment_association_params(segment: SegmentPlan, **overrides):
    """AssociationParams for the Associator of a segment: flight direction and the anchor type the
    planner chose ("bench_gap" -> init "gap", which needs the predicted pose; "bench_end" -> "end")."""
    from inspector.vision.association import AssociationParams

    init = "gap" if segment.anchor_type == "bench_gap" else "end"
    return AssociationParams(**{"direction": segment.direction, "init": init, **overrides})


@dataclass(frozen=True, slots=True)
class Hold:
    """A close-up hold between the straight legs of a segment."""

    closeup: CloseupPlan


def segment_legs(segment: SegmentPlan, closeups: Sequence[CloseupPlan]) -> list:
    """The segment as the controller flies it: `RowTrack` legs (straight, constant attitude at the
    arrival waypoint's yaw/pitch, speed of the leg) and `Hold`s at the close-ups, in order."""
    from inspector.mission.guidance import RowTrack

    by_id = {c.module_id: c for c in closeups if c.segment == segment.index}
    out: list = []
    w = segment.waypoints
    for a, b in zip(w[:-1], w[1:]):
        if np.linalg.norm(np.subtract(b.position_m, a.position_m)) > 1e-6:
            out.append(RowTrack(np.asarray(a.position_m, float), np.asarray(b.position_m, float), b.yaw_deg,
                                b.gimbal_pitch_deg, b.speed_m_s))
        if b.kind == "closeup":
            out.append(Hold(by_id[b.module_id]))
    return out


def closeup_patch_ok(quality, closeup: CloseupPlan) -> tuple[bool, str]:
    """Does a saved patch (`PatchQuality`) meet the close-up's request? (ok, reason if not)."""
    if not quality.valid:
        return False, quality.reason or "invalid patch"
    if quality.in_image < 1.0:
        return False, "module not fully in the image"
    if quality.gsd_mm_px > closeup.gsd_target_mm_px + 1e-9:
        return False, f"GSD {quality.gsd_mm_px:.2f} > target {closeup.gsd_target_mm_px:.2f} mm/px"
    if quality.view_angle_deg > closeup.max_view_angle_deg + 1e-9:
        return False, f"view angle {quality.view_angle_deg:.1f} > {closeup.max_view_angle_deg:.1f} deg"
    return True, ""


class CloseupHold:
    """Hold at one close-up until a patch of the requested quality is saved, within time bounds.

    `start(t_s)` on arrival; `offer(t_s, quality)` for every patch of the module the store saved;
    `state(t_s)` is "settling" (before min_hold_s: patches do not count), "holding", "done" (a
    patch met the request after settling) or "timeout" (max_hold_s passed: continue, report missing).
    """

    def __init__(self, closeup: CloseupPlan) -> None:
        self.closeup = closeup
        self.t0_s: float | None = None
        self.done_at_s: float | None = None
        self.best_gsd_mm_px = float("inf")
        self.last_reason = "no patch yet"

    def start(self, t_s: float) -> None:
        self.t0_s = float(t_s)

    def offer(self, t_s: float, quality) -> bool:
        """Consider one saved patch; True when it completes the hold."""
        if self.t0_s is None:
            raise PlanningError(f"close-up {self.closeup.module_id}: offer() before start()")
        if self.done_at_s is not None:
            return True
        if t_s - self.t0_s < self.closeup.min_hold_s:
            self.last_reason = "settling"
            return False
        if t_s - self.t0_s > self.closeup.max_hold_s:
            return False
        ok, why = closeup_patch_ok(quality, self.closeup)
        if quality.valid:
            self.best_gsd_mm_px = min(self.best_gsd_mm_px, quality.gsd_mm_px)
        if ok:
            self.done_at_s = float(t_s)
            return True
        self.last_reason = why
        return False

    def state(self, t_s: float) -> str:
        if self.t0_s is None:
            return "pending"
        if self.done_at_s is not None:
            return "done"
        if t_s - self.t0_s > self.closeup.max_hold_s:
            return "timeout"
        return "settling" if t_s - self.t0_s < self.closeup.min_hold_s else "holding"


# --------------------------------------------------------------------------- `inspector plan --modules`


def run_plan_command(args, cfg, when: datetime) -> int:
    """`inspector plan MISSION --modules FILE [--where K=V] [--closeup-gsd MM_PX] [--out DIR]`.

    Prints the segments and close-ups, the re-inspection distance next to the full-row mission's,
    writes DIR/plan.geojson (+ plan.png) and fails (exit 1 via PlanningError) when a row or a
    close-up cannot be planned.
    """
    from rich.console import Console
    from rich.table import Table

    from inspector.mission.planner import planner_from_mission

    rparams = ReinspectionParams() if args.closeup_gsd is None else ReinspectionParams(closeup_gsd_mm_px=args.closeup_gsd)
    planner = reinspection_planner_from_mission(cfg, rparams)
    targets = read_targets(args.modules, planner.plant, tuple(args.where))
    rplan = planner.plan(targets, when)
    full = planner_from_mission(cfg, plant=planner.plant).plan(when)
    console = Console()
    if not console.is_terminal:
        console = Console(width=160)
    t = Table(title=f"{rplan.plan.mission}: re-inspection of {len(targets)} modules from {targets.source} "
                    f"at {when.isoformat()}")
    for col in ("#", "row", "benches", "dir", "anchor", "start E/N/U m", "length m", "close-ups"):
        t.add_column(col, justify="right")
    for s in rplan.segments:
        t.add_row(str(s.index + 1), str(s.row), ",".join(map(str, s.benches)), f"{s.direction:+d}",
                  f"{s.anchor_type} {s.anchor_benches[0]}/{s.anchor_benches[1]}",
                  " ".join(f"{x:.1f}" for x in s.start_m), f"{s.length_m:.1f}", str(len(s.targets)))
    console.print(t)
    c = Table(title="close-ups")
    for col in ("module", "distance m", "GSD mm/px", "target", "view deg", "glare deg", "shadow deg", "yaw deg",
                "pitch deg", "hold s"):
        c.add_column(col, justify="right")
    for cp in rplan.closeups:
        c.add_row(cp.module_id, f"{cp.distance_m:.2f}", f"{cp.gsd_mm_px:.2f}", f"{cp.gsd_target_mm_px:.2f}",
                  f"{cp.view_angle_deg:.1f}", f"{cp.glare_margin_deg:.1f}", f"{cp.shadow_margin_deg:.1f}",
                  f"{cp.yaw_deg:.1f}", f"{cp.gimbal_pitch_deg:.1f}", f"{cp.min_hold_s:g}-{cp.max_hold_s:g}")
    for rf in rplan.refusals:
        c.add_row(rf.module_id, "[red]refused[/red]", *[""] * 8)
    console.print(c)
    pl = rplan.plan
    ratio = pl.total_distance_m / full.total_distance_m if full.total_distance_m > 0 else float("nan")
    console.print(f"re-inspection: closed loop {pl.inspection_distance_m:.0f} m + transit {pl.transit_distance_m:.0f} m"
                  f" = {pl.total_distance_m:.0f} m, {pl.total_duration_s / 60:.1f} min with the longest holds")
    console.print(f"full-row mission: {full.total_distance_m:.0f} m, {full.total_duration_s / 60:.1f} min; "
                  f"re-inspection / full-row distance = {ratio:.2f}")
    for w in pl.warnings:
        console.print(f"[yellow]warning:[/yellow] {w}")
    name = cfg.mission.name or Path(args.mission).stem
    out = Path(args.out) if args.out is not None else Path(cfg.output.runs_dir) / "plans" / f"{name}-reinspection"
    out.mkdir(parents=True, exist_ok=True)
    console.print(f"wrote {write_reinspection(rplan, out / 'plan.geojson')}")
    if not args.no_png:
        console.print(f"wrote {write_reinspection_png(rplan, planner.plant, out / 'plan.png')}")
    if not pl.ok:
        raise PlanningError(pl.refusal_message())
    if rplan.refusals:
        raise PlanningError("close-ups refused for " + "; ".join(f"{r.module_id}: {r.reason}" for r in rplan.refusals))
    return 0

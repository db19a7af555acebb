"""The plant model: modules, benches, rows, bench ends and gaps; GeoJSON load/validate/save;
a parametric layout generator; frustum queries.

Terms (DESIGN.md): a *module* is one panel; a *line* is modules side by side along a bench
(line 0 = top, the raised edge); a *bench* is one rigid tilted table; a *row* is benches end to
end separated by *bench gaps*; columns count from the left end seen from the front.
Module id: "{row}-{bench}-{line}-{col}" (col counts within the bench).

All geometry is plant-local ENU in metres (see `inspector.geo.LocalFrame`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from inspector.errors import PlantFileError
from inspector.geo import LocalFrame

# --------------------------------------------------------------------------- model


def module_id(row: int, bench: int, line: int, col: int) -> str:
    """Deterministic id, stable across runs."""
    return f"{row}-{bench}-{line}-{col}"


def parse_module_id(mid: str) -> tuple[int, int, int, int]:
    parts = mid.split("-")
    if len(parts) != 4:
        raise ValueError(f"module id {mid!r} is not 'row-bench-line-col'")
    r, b, l, c = (int(p) for p in parts)
    return r, b, l, c


@dataclass(frozen=True, slots=True)
class Module:
    """One PV module. corners_m: (4, 3) ENU, TL, TR, BR, BL seen from the front."""

    id: str
    row: int
    bench: int
    line: int
    col: int
    corners_m: np.ndarray
    tilt_deg: float
    azimuth_deg: float
    width_m: float
    height_m: float
    type: str = "default"

    @property
    def center_m(self) -> np.ndarray:
        return self.corners_m.mean(axis=0)

    @property
    def normal(self) -> np.ndarray:
        """Unit normal pointing out of the front (the side the cells face)."""
        return quad_normal(self.corners_m)


def quad_normal(corners_m: np.ndarray) -> np.ndarray:
    """Front normal of a TL, TR, BR, BL quad: (BL - TL) x (TR - TL), normalised."""
    c = np.asarray(corners_m, float)
    n = np.cross(c[3] - c[0], c[1] - c[0])
    return n / np.linalg.norm(n)


@dataclass(frozen=True, slots=True)
class Bench:
    """One rigid table. `grid[line, col]` is the plant module index (or -1 if absent)."""

    row: int
    bench: int
    grid: np.ndarray  # (n_lines, n_cols) int
    corners_m: np.ndarray  # (4, 3) outer TL, TR, BR, BL of the whole bench

    @property
    def n_lines(self) -> int:
        return int(self.grid.shape[0])

    @property
    def n_cols(self) -> int:
        return int(self.grid.shape[1])

    @property
    def module_indices(self) -> np.ndarray:
        g = self.grid.ravel()
        return g[g >= 0]

    @property
    def axis(self) -> np.ndarray:
        """Unit vector along the bench, towards increasing column (left -> right from the front)."""
        v = self.corners_m[1] - self.corners_m[0]
        return v / np.linalg.norm(v)

    @property
    def normal(self) -> np.ndarray:
        return quad_normal(self.corners_m)

    @property
    def center_m(self) -> np.ndarray:
        return self.corners_m.mean(axis=0)

    @property
    def left_end_m(self) -> np.ndarray:
        """Midpoint of the left (col 0) bench end at mid-height."""
        return 0.5 * (self.corners_m[0] + self.corners_m[3])

    @property
    def right_end_m(self) -> np.ndarray:
        return 0.5 * (self.corners_m[1] + self.corners_m[2])


@dataclass(frozen=True, slots=True)
class BenchGap:
    """The gap between bench_a and bench_b (= bench_a + 1) of a row; center at mid-height."""

    row: int
    bench_a: int
    bench_b: int
    center_m: np.ndarray  # (3,)
    width_m: float


@dataclass(frozen=True, slots=True)
class PlantInfo:
    name: str
    origin_lon_deg: float
    origin_lat_deg: float
    origin_h_m: float


class Plant:
    """An immutable collection of modules with fast vectorised geometry and structure indices.

    Attributes
    ----------
    info : name and WGS84 origin of the plant-local ENU frame
    frame : LocalFrame for geodetic conversions
    modules : tuple of Module, in a deterministic order (row, bench, line, col)
    corners_m : (N, 4, 3) all module corners [m]
    centers_m : (N, 3)
    """

    def __init__(self, info: PlantInfo, modules: Sequence[Module]) -> None:
        order = sorted(range(len(modules)), key=lambda i: (modules[i].row, modules[i].bench, modules[i].line, modules[i].col))
        self.info = info
        self.frame = LocalFrame(info.origin_lon_deg, info.origin_lat_deg, info.origin_h_m)
        self.modules: tuple[Module, ...] = tuple(modules[i] for i in order)
        n = len(self.modules)
        self.corners_m = np.array([m.corners_m for m in self.modules], float).reshape(n, 4, 3)
        self.centers_m = self.corners_m.mean(axis=1)
        self.ids: tuple[str, ...] = tuple(m.id for m in self.modules)
        self._index = {mid: i for i, mid in enumerate(self.ids)}
        self.rows_of = np.array([m.row for m in self.modules], int)
        self.benches_of = np.array([m.bench for m in self.modules], int)
        self.lines_of = np.array([m.line for m in self.modules], int)
        self.cols_of = np.array([m.col for m in self.modules], int)
        self._benches: dict[tuple[int, int], Bench] = {}
        keys = sorted({(m.row, m.bench) for m in self.modules})
        for key in keys:
            idx = np.flatnonzero((self.rows_of == key[0]) & (self.benches_of == key[1]))
            n_lines = int(self.lines_of[idx].max()) + 1
            n_cols = int(self.cols_of[idx].max()) + 1
            grid = -np.ones((n_lines, n_cols), int)
            grid[self.lines_of[idx], self.cols_of[idx]] = idx
            self._benches[key] = Bench(key[0], key[1], grid, _bench_outline(self.corners_m, grid))

    # ------------------------------------------------------------------ lookup
    def __len__(self) -> int:
        return len(self.modules)

    @property
    def name(self) -> str:
        return self.info.name

    def index(self, mid: str) -> int:
        return self._index[mid]

    def module(self, mid: str) -> Module:
        return self.modules[self._index[mid]]

    def has(self, mid: str) -> bool:
        return mid in self._index

    def row_ids(self) -> list[int]:
        return sorted({k[0] for k in self._benches})

    def benches(self, row: int | None = None) -> list[Bench]:
        return [b for k, b in sorted(self._benches.items()) if row is None or k[0] == row]

    def bench(self, row: int, bench: int) -> Bench:
        return self._benches[(row, bench)]

    def row_modules(self, row: int) -> np.ndarray:
        return np.flatnonzero(self.rows_of == row)

    def bench_gaps(self, row: int | None = None) -> list[BenchGap]:
        """Gaps between consecutive benches of each row (only where bench b+1 exists)."""
        gaps = []
        for r in self.row_ids() if row is None else [row]:
            bs = self.benches(r)
            for a, b in zip(bs[:-1], bs[1:]):
                pa, pb = a.right_end_m, b.left_end_m
                gaps.append(BenchGap(r, a.bench, b.bench, 0.5 * (pa + pb), float(np.linalg.norm(pb - pa))))
        return gaps

    def bench_end_modules(self, row: int) -> tuple[np.ndarray, np.ndarray]:
        """Module indices of the first column of the row's first bench and the last column of its last bench."""
        bs = self.benches(row)
        first, last = bs[0].grid[:, 0], bs[-1].grid[:, -1]
        return first[first >= 0], last[last >= 0]

    def neighbours(self, mid: str) -> list[str]:
        """Ids of the 4-neighbours on the same bench."""
        m = self.module(mid)
        g = self.bench(m.row, m.bench).grid
        out = []
        for dl, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            l, c = m.line + dl, m.col + dc
            if 0 <= l < g.shape[0] and 0 <= c < g.shape[1] and g[l, c] >= 0:
                out.append(self.ids[g[l, c]])
        return out

    def row_axis(self, row: int) -> np.ndarray:
        """Unit vector along a row from its first to its last bench (horizontal component)."""
        bs = self.benches(row)
        v = bs[-1].corners_m[1] - bs[0].corners_m[0]
        v[2] = 0.0
        return v / np.linalg.norm(v)

    def row_normal(self, row: int) -> np.ndarray:
        """Mean front normal of the row's benches."""
        n = np.mean([b.normal for b in self.benches(row)], axis=0)
        return n / np.linalg.norm(n)

    def bounds_m(self) -> tuple[np.ndarray, np.ndarray]:
        c = self.corners_m.reshape(-1, 3)
        return c.min(axis=0), c.max(axis=0)

    # ------------------------------------------------------------------ geometry queries
    def modules_in_frustum(self, cam, pose, margin_px: float = 0.0, max_depth_m: float | None = None,
                           indices: np.ndarray | None = None) -> np.ndarray:
        """Indices of modules whose 4 corners are in front of the camera and inside the image.

        Occlusion is not considered here (the renderer's truth handles it).
        """
        from inspector.camera import inside_image, project_points

        idx = np.arange(len(self)) if indices is None else np.asarray(indices)
        if idx.size == 0:
            return idx
        px, depth = project_points(cam, pose, self.corners_m[idx].reshape(-1, 3))
        px = px.reshape(-1, 4, 2)
        depth = depth.reshape(-1, 4)
        ok = (depth > 0.1).all(axis=1) & inside_image(cam, px, margin_px).all(axis=1)
        if max_depth_m is not None:
            ok &= (depth < max_depth_m).all(axis=1)
        # A wide lens with distortion can fold far-off-axis points back into the image: require
        # the undistorted ray to be within a sane half-angle too.
        rel = self.corners_m[idx].reshape(-1, 3) - pose.position_m
        pc = rel @ pose.r_world_from_cam
        tan_max = 1.5 * max(cam.width / (2 * cam.fx), cam.height / (2 * cam.fy))
        with np.errstate(divide="ignore", invalid="ignore"):
            within = (np.abs(pc[:, 0] / pc[:, 2]) < tan_max) & (np.abs(pc[:, 1] / pc[:, 2]) < tan_max)
        ok &= within.reshape(-1, 4).all(axis=1)
        return idx[ok]

    # ------------------------------------------------------------------ transforms
    def with_corners(self, corners_m: np.ndarray, name: str | None = None) -> "Plant":
        """A copy with new corner geometry (same ids/structure); tilt/azimuth recomputed."""
        corners_m = np.asarray(corners_m, float)
        mods = []
        for m, c in zip(self.modules, corners_m):
            tilt, az = tilt_azimuth_from_corners(c)
            mods.append(Module(m.id, m.row, m.bench, m.line, m.col, c.copy(), tilt, az, m.width_m, m.height_m, m.type))
        info = self.info if name is None else PlantInfo(name, self.info.origin_lon_deg, self.info.origin_lat_deg, self.info.origin_h_m)
        return Plant(info, mods)


def _bench_outline(corners_m: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Outer TL, TR, BR, BL of a bench from its corner modules."""
    tl = corners_m[grid[0, 0], 0] if grid[0, 0] >= 0 else corners_m[grid[grid >= 0].min(), 0]
    tr = corners_m[grid[0, -1], 1] if grid[0, -1] >= 0 else corners_m[grid[grid >= 0].max(), 1]
    br = corners_m[grid[-1, -1], 2] if grid[-1, -1] >= 0 else corners_m[grid[grid >= 0].max(), 2]
    bl = corners_m[grid[-1, 0], 3] if grid[-1, 0] >= 0 else corners_m[grid[grid >= 0].min(), 3]
    return np.array([tl, tr, br, bl])


def tilt_azimuth_from_corners(corners_m: np.ndarray) -> tuple[float, float]:
    """Tilt from horizontal [deg] and facing azimuth from north, clockwise [deg] of a quad."""
    n = quad_normal(corners_m)
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(n[2])))))
    az = math.degrees(math.atan2(n[0], n[1])) % 360.0 if tilt > 1e-6 else 180.0
    return tilt, az


# --------------------------------------------------------------------------- GeoJSON I/O

_REQUIRED_PROPS = {"id": str, "row": int, "bench": int, "line": int, "col": int,
                   "tilt_deg": float, "azimuth_deg": float, "width_m": float, "height_m": float}


def _num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def load_plant(path: str | Path, rect_tol: float = 0.05) -> Plant:
    """Load and validate a plant GeoJSON (DESIGN.md). Every error names file, feature and field.

    Parameters
    ----------
    path : plant GeoJSON file
    rect_tol : relative tolerance for side lengths vs width_m/height_m and for right angles [-]
    """
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise PlantFileError(f"{p}: file not found") from None
    except OSError as e:
        raise PlantFileError(f"{p}: cannot read ({e.strerror})") from None
    if not text.strip():
        raise PlantFileError(f"{p}: file is empty")
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise PlantFileError(f"{p}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    return plant_from_geojson(doc, str(p), rect_tol)


def plant_from_geojson(doc, source: str = "plant.geojson", rect_tol: float = 0.05) -> Plant:
    """Validate a parsed GeoJSON document and build the Plant."""
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection":
        got = doc.get("type") if isinstance(doc, dict) else type(doc).__name__
        raise PlantFileError(f"{source}: not a GeoJSON FeatureCollection (type = {got!r})")
    meta = doc.get("plant")
    if not isinstance(meta, dict):
        raise PlantFileError(f"{source}: top-level 'plant' object with 'name' and 'origin' is missing")
    name = meta.get("name")
    if not isinstance(name, str) or not name:
        raise PlantFileError(f"{source}: plant.name = {name!r} must be a non-empty string")
    origin = meta.get("origin")
    if not (isinstance(origin, list) and len(origin) == 3 and all(_num(v) for v in origin)):
        raise PlantFileError(f"{source}: plant.origin = {origin!r} must be [lon, lat, h_m]")
    if not (-180 <= origin[0] <= 180 and -90 <= origin[1] <= 90):
        raise PlantFileError(f"{source}: plant.origin = {origin!r}: lon/lat out of range")
    feats = doc.get("features")
    if not isinstance(feats, list):
        raise PlantFileError(f"{source}: 'features' must be a list")
    if not feats:
        raise PlantFileError(f"{source}: the plant has no modules (features is empty)")
    info = PlantInfo(name, float(origin[0]), float(origin[1]), float(origin[2]))
    frame = LocalFrame(info.origin_lon_deg, info.origin_lat_deg, info.origin_h_m)

    # Fast path: one tight loop with inline type checks and one numpy conversion of all rings.
    # Only when something is wrong does the detailed per-feature checker run, to name the
    # feature and the field (so a valid 5000-module plant loads in ~0.1 s).
    props_list = []
    ring_list = []
    seen: dict[str, int] = {}
    _int, _str, _fl = int, str, float
    for i, f in enumerate(feats):
        try:
            pr = f["properties"]
            g = f["geometry"]
            mid, r, b, l, c = pr["id"], pr["row"], pr["bench"], pr["line"], pr["col"]
            t, az, w, h = pr["tilt_deg"], pr["azimuth_deg"], pr["width_m"], pr["height_m"]
            ok = (f["type"] == "Feature" and g["type"] == "Polygon" and type(mid) is _str
                  and type(r) is _int and type(b) is _int and type(l) is _int and type(c) is _int
                  and r >= 0 and b >= 0 and l >= 0 and c >= 0
                  and type(t) in (_int, _fl) and type(az) in (_int, _fl) and type(w) in (_int, _fl) and type(h) in (_int, _fl)
                  and w > 0 and h > 0 and 0 <= t <= 90 and mid == f"{r}-{b}-{l}-{c}" and mid not in seen
                  and type(pr.get("type", "")) is _str)
            ring = g["coordinates"][0]
        except (TypeError, KeyError, IndexError):
            ok = False
        if not ok:
            _check_feature(i, f, source, seen)  # raises with the precise message
        seen[mid] = i
        props_list.append(pr)
        ring_list.append(ring)
    try:
        ring_arr = np.array(ring_list, dtype=float)
        ring_ok = ring_arr.shape == (len(feats), 5, 3) and bool(np.isfinite(ring_arr).all())
    except (TypeError, ValueError):
        ring_ok = False
    if not ring_ok:
        for i, f in enumerate(feats):
            _check_ring(i, f, source)
        raise PlantFileError(f"{source}: geometry coordinates are malformed")  # pragma: no cover
    unclosed = np.flatnonzero((ring_arr[:, 0] != ring_arr[:, 4]).any(axis=1))
    if unclosed.size:
        _check_ring(int(unclosed[0]), feats[int(unclosed[0])], source)
    for key in ("tilt_deg", "azimuth_deg", "width_m", "height_m"):
        vals = np.array([pr[key] for pr in props_list], float)
        bad_v = np.flatnonzero(~np.isfinite(vals))
        if bad_v.size:
            _check_feature(int(bad_v[0]), feats[int(bad_v[0])], source, {})
    rings = ring_arr[:, :4]

    enu = frame.to_enu(rings[..., 0], rings[..., 1], rings[..., 2])  # (N, 4, 3)
    # Rectangularity: opposite sides equal to width/height, right angles.
    top = enu[:, 1] - enu[:, 0]
    left = enu[:, 3] - enu[:, 0]
    bottom = enu[:, 2] - enu[:, 3]
    right = enu[:, 2] - enu[:, 1]
    w_top, w_bot = np.linalg.norm(top, axis=1), np.linalg.norm(bottom, axis=1)
    h_l, h_r = np.linalg.norm(left, axis=1), np.linalg.norm(right, axis=1)
    cos_corner = np.abs(np.einsum("ij,ij->i", top, left)) / np.maximum(w_top * h_l, 1e-12)
    widths = np.array([pr["width_m"] for pr in props_list])
    heights = np.array([pr["height_m"] for pr in props_list])
    bad = ((np.abs(w_top - widths) > rect_tol * widths) | (np.abs(w_bot - widths) > rect_tol * widths)
           | (np.abs(h_l - heights) > rect_tol * heights) | (np.abs(h_r - heights) > rect_tol * heights)
           | (cos_corner > rect_tol))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise PlantFileError(
            f"{source}: feature {i} (id {props_list[i]['id']}): geometry is not a {widths[i]:.3f} x {heights[i]:.3f} m "
            f"rectangle (sides {w_top[i]:.3f}/{w_bot[i]:.3f} x {h_l[i]:.3f}/{h_r[i]:.3f} m, corner cos {cos_corner[i]:.3f})")

    mods = [
        Module(pr["id"], pr["row"], pr["bench"], pr["line"], pr["col"], enu[i], float(pr["tilt_deg"]),
               float(pr["azimuth_deg"]), float(pr["width_m"]), float(pr["height_m"]), pr.get("type", "default"))
        for i, pr in enumerate(props_list)
    ]
    return Plant(info, mods)


def _check_feature(i: int, f, source: str, seen: dict[str, int]) -> None:
    """Detailed validation of one feature's type and properties; raises naming feature and field."""
    where = f"{source}: feature {i}"
    if not isinstance(f, dict) or f.get("type") != "Feature":
        raise PlantFileError(f"{where}: not a GeoJSON Feature")
    pr = f.get("properties")
    if not isinstance(pr, dict):
        raise PlantFileError(f"{where}: properties missing")
    if isinstance(pr.get("id"), str):
        where = f"{where} (id {pr['id']})"
    for key, typ in _REQUIRED_PROPS.items():
        if key not in pr:
            raise PlantFileError(f"{where}: properties.{key} is missing")
        v = pr[key]
        if typ is str and not isinstance(v, str):
            raise PlantFileError(f"{where}: properties.{key} = {v!r} is not a string")
        if typ is int and not (isinstance(v, int) and not isinstance(v, bool) and v >= 0):
            raise PlantFileError(f"{where}: properties.{key} = {v!r} is not a non-negative integer")
        if typ is float and not _num(v):
            raise PlantFileError(f"{where}: properties.{key} = {v!r} is not a number")
    if pr["width_m"] <= 0 or pr["height_m"] <= 0:
        raise PlantFileError(f"{where}: width_m/height_m must be > 0 (got {pr['width_m']}, {pr['height_m']})")
    if not (0 <= pr["tilt_deg"] <= 90):
        raise PlantFileError(f"{where}: properties.tilt_deg = {pr['tilt_deg']} is outside [0, 90]")
    expect = module_id(pr["row"], pr["bench"], pr["line"], pr["col"])
    if pr["id"] != expect:
        raise PlantFileError(f"{where}: properties.id = {pr['id']!r} does not match row/bench/line/col ({expect!r})")
    if pr["id"] in seen:
        raise PlantFileError(f"{where}: duplicate id {pr['id']!r} (also feature {seen[pr['id']]})")
    if "type" in pr and not isinstance(pr["type"], str):
        raise PlantFileError(f"{where}: properties.type = {pr['type']!r} is not a string")
    _check_ring(i, f, source)


def _check_ring(i: int, f, source: str) -> None:
    """Detailed validation of one feature's Polygon ring; raises naming the feature."""
    pr = f.get("properties") if isinstance(f, dict) else None
    where = f"{source}: feature {i}" + (f" (id {pr['id']})" if isinstance(pr, dict) and isinstance(pr.get("id"), str) else "")
    g = f.get("geometry") if isinstance(f, dict) else None
    if not isinstance(g, dict) or g.get("type") != "Polygon":
        raise PlantFileError(f"{where}: geometry must be a Polygon")
    coords = g.get("coordinates")
    if not (isinstance(coords, list) and coords and isinstance(coords[0], list)):
        raise PlantFileError(f"{where}: geometry.coordinates must hold one ring")
    ring = coords[0]
    if len(ring) != 5 or not all(isinstance(q, list) and len(q) == 3 and all(_num(v) for v in q) for q in ring):
        raise PlantFileError(f"{where}: geometry.coordinates[0] must be 5 positions [lon, lat, h_m] (closed ring of 4 corners)")
    if ring[0] != ring[4]:
        raise PlantFileError(f"{where}: geometry.coordinates[0] is not closed (first != last position)")


def plant_to_geojson(plant: Plant) -> dict:
    """The DESIGN.md GeoJSON document (closed rings TL, TR, BR, BL, BL->TL; ellipsoidal heights)."""
    lon, lat, h = plant.frame.to_geodetic(plant.corners_m)
    feats = []
    for i, m in enumerate(plant.modules):
        ring = [[round(float(lon[i, k]), 9), round(float(lat[i, k]), 9), round(float(h[i, k]), 4)] for k in range(4)]
        ring.append(ring[0])
        feats.append({
            "type": "Feature",
            "geometry": {"type": "Polygon", "coordinates": [ring]},
            "properties": {"id": m.id, "row": m.row, "bench": m.bench, "line": m.line, "col": m.col,
                           "tilt_deg": round(m.tilt_deg, 4), "azimuth_deg": round(m.azimuth_deg, 4),
                           "width_m": round(m.width_m, 4), "height_m": round(m.height_m, 4), "type": m.type},
        })
    return {"type": "FeatureCollection",
            "plant": {"name": plant.info.name,
                      "origin": [plant.info.origin_lon_deg, plant.info.origin_lat_deg, plant.info.origin_h_m]},
            "features": feats}


def save_plant(plant: Plant, path: str | Path) -> None:
    Path(path).write_text(json.dumps(plant_to_geojson(plant), separators=(",", ":")))


# --------------------------------------------------------------------------- layout generator


@dataclass(frozen=True, slots=True)
class LayoutSpec:
    """Parametric plant layout.

    benches_cols : per row, the number of module columns of each bench, e.g. ((26, 26, 25),)
    lines_per_bench : modules stacked along the slope (PPA: 2, PPB: 5)
    orientation : "portrait" (long side along the slope) or "landscape"
    module_long_m, module_short_m : module dimensions [m]
    module_gap_m : gap between adjacent modules in a line and between lines [m]
    bench_gap_m : gap between benches of a row [m]
    row_pitch_m : distance between the front edges of consecutive rows [m]
    tilt_deg, azimuth_deg : module tilt and facing azimuth (from north, clockwise; 180 = south)
    clearance_m : height of the lower bench edge above the terrain [m]
    terrain_amplitude_m, terrain_wavelength_m : smooth terrain height variation [m]
    row_offsets_m : per-row shift along the row axis [m] (rows need not start aligned)
    type_pattern : module type per (row, bench), cycled, e.g. ("light", "dark")
    first_row_origin_m : ENU position of row 0's front-left corner (before terrain) [m]
    """

    benches_cols: tuple[tuple[int, ...], ...]
    lines_per_bench: int = 2
    orientation: str = "portrait"
    module_long_m: float = 1.956
    module_short_m: float = 0.992
    module_gap_m: float = 0.02
    bench_gap_m: float = 1.2
    row_pitch_m: float = 8.0
    tilt_deg: float = 25.0
    azimuth_deg: float = 180.0
    clearance_m: float = 0.8
    terrain_amplitude_m: float = 0.0
    terrain_wavelength_m: float = 120.0
    row_offsets_m: tuple[float, ...] = ()
    type_pattern: tuple[str, ...] = ("light",)
    first_row_origin_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.orientation not in ("portrait", "landscape"):
            raise ValueError(f"orientation = {self.orientation!r} must be 'portrait' or 'landscape'")
        if not self.benches_cols or any(not r or min(r) < 1 for r in self.benches_cols):
            raise ValueError("benches_cols must list >= 1 bench of >= 1 column per row")
        if self.lines_per_bench < 1:
            raise ValueError("lines_per_bench must be >= 1")
        if not (0 <= self.tilt_deg < 90):
            raise ValueError(f"tilt_deg = {self.tilt_deg} must be in [0, 90)")

    @property
    def module_width_m(self) -> float:
        """Along the bench (top edge)."""
        return self.module_short_m if self.orientation == "portrait" else self.module_long_m

    @property
    def module_height_m(self) -> float:
        """Along the slope."""
        return self.module_long_m if self.orientation == "portrait" else self.module_short_m


def terrain_height_m(spec: LayoutSpec, e_m, n_m):
    """Smooth synthetic terrain [m] (two crossed sinusoids)."""
    if spec.terrain_amplitude_m == 0.0:
        return np.zeros_like(np.asarray(e_m, float))
    k = 2 * np.pi / spec.terrain_wavelength_m
    return spec.terrain_amplitude_m * (0.6 * np.sin(k * np.asarray(e_m)) + 0.4 * np.cos(0.7 * k * np.asarray(n_m) + 0.3))


def generate_layout(spec: LayoutSpec, name: str, origin_lon_lat_h: tuple[float, float, float]) -> Plant:
    """Build a plant from a parametric layout. Each bench is its own rigid tilted plane,
    placed on the terrain at its centre and following the terrain slope along the row."""
    az = math.radians(spec.azimuth_deg)
    facing = np.array([math.sin(az), math.cos(az), 0.0])  # horizontal direction the modules face
    along = np.array([-facing[1], facing[0], 0.0])  # col axis: left -> right seen from the front
    back = -facing  # rows increase backwards
    t = math.radians(spec.tilt_deg)
    down_slope = math.cos(t) * facing + np.array([0.0, 0.0, -math.sin(t)])  # top edge -> bottom edge
    w, h, g = spec.module_width_m, spec.module_height_m, spec.module_gap_m
    slope_len = spec.lines_per_bench * h + (spec.lines_per_bench - 1) * g
    origin0 = np.asarray(spec.first_row_origin_m, float)
    mods: list[Module] = []
    for r, cols_per_bench in enumerate(spec.benches_cols):
        row_front_left = origin0 + back * (r * spec.row_pitch_m)
        if r < len(spec.row_offsets_m):
            row_front_left = row_front_left + along * spec.row_offsets_m[r]
        s = 0.0
        for b, n_cols in enumerate(cols_per_bench):
            bench_len = n_cols * w + (n_cols - 1) * g
            # front-bottom-left corner of the bench before terrain
            bl0 = row_front_left + along * s
            centre_h = bl0 + along * bench_len / 2
            z_c = float(terrain_height_m(spec, centre_h[0], centre_h[1]))
            z_l = float(terrain_height_m(spec, bl0[0], bl0[1]))
            z_r = float(terrain_height_m(spec, (bl0 + along * bench_len)[0], (bl0 + along * bench_len)[1]))
            grade = (z_r - z_l) / bench_len  # along-row slope of the bench (rigid plane)
            axis = along + np.array([0.0, 0.0, grade])
            axis /= np.linalg.norm(axis)
            # bench top-left: bottom-left raised by the slope, moved back
            bl = bl0 + np.array([0.0, 0.0, spec.clearance_m + z_c - grade * bench_len / 2])
            tl = bl - down_slope * slope_len
            mtype = spec.type_pattern[(r * 7 + b) % len(spec.type_pattern)]
            for line in range(spec.lines_per_bench):
                top = tl + down_slope * (line * (h + g))
                for c in range(n_cols):
                    p_tl = top + axis * (c * (w + g))
                    p_tr = p_tl + axis * w
                    p_br = p_tr + down_slope * h
                    p_bl = p_tl + down_slope * h
                    corners = np.array([p_tl, p_tr, p_br, p_bl])
                    tilt, azd = tilt_azimuth_from_corners(corners)
                    mods.append(Module(module_id(r, b, line, c), r, b, line, c, corners, tilt, azd, w, h, mtype))
            s += bench_len + spec.bench_gap_m
    return Plant(PlantInfo(name, *origin_lon_lat_h), mods)

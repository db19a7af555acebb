"""plan.geojson (write/read, lossless round trip) and the plan map PNG.

plan.geojson is an RFC 7946 FeatureCollection:

- top-level ``"plan"``: mission, time (ISO 8601 with offset), origin [lon, lat, h_m] of the
  plant-local ENU frame, sun_azimuth_deg, sun_elevation_deg, sun_dir_enu, home_m, distances,
  total_duration_s, valid_window / suggested_window ({"start","end"} or null), row_windows,
  refusals ([{"row","reason","window"}]), warnings, params (every PlannerParams field);
- one ``LineString`` per planned row (kind "row", in flight order; the camera path start -> end),
  properties = every RowPlan field (ENU tuples as lists);
- one ``Point`` per row anchor (kind "anchor", row, anchor_type, anchor_module_ids);
- one ``LineString`` per transit leg (kind "transit", leg kind, to_row, distance_m, duration_s,
  points_m).

Geometries are WGS84 [lon, lat, h_m] (ellipsoidal) for GIS tools; the ENU values in the
properties are what `read_plan` uses, so the round trip is exact.
"""

from __future__ import annotations

import json
import math
from dataclasses import fields
from datetime import datetime
from pathlib import Path

import numpy as np

from inspector.errors import PlanningError
from inspector.geo import LocalFrame
from inspector.mission.planner import Plan, PlannerParams, RowPlan, RowRefusal, TransitLeg
from inspector.mission.sun import TimeWindow, specular_direction

FORMAT = "inspector-plan/1"


def _window(w: TimeWindow | None):
    return None if w is None else {"start": w.start.isoformat(), "end": w.end.isoformat()}


def _unwindow(d) -> TimeWindow | None:
    return None if d is None else TimeWindow(datetime.fromisoformat(d["start"]), datetime.fromisoformat(d["end"]))


def _lonlath(frame: LocalFrame, pts) -> list[list[float]]:
    p = np.asarray(pts, float).reshape(-1, 3)
    lon, lat, h = frame.to_geodetic(p)
    return [[round(float(a), 9), round(float(b), 9), round(float(c), 3)] for a, b, c in zip(lon, lat, h)]


def jsonable(v):
    """A plan field as JSON: tuples as arrays, non-finite floats as null."""
    if isinstance(v, tuple):
        return [jsonable(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def plan_to_geojson(plan: Plan) -> dict:
    """The plan as a GeoJSON document (module docstring)."""
    frame = LocalFrame(*plan.origin)
    feats = []
    for i, r in enumerate(plan.rows):
        props = {f.name: jsonable(getattr(r, f.name)) for f in fields(RowPlan)}
        props.update(kind="row", order=i)
        feats.append({"type": "Feature", "geometry": {"type": "LineString",
                                                      "coordinates": _lonlath(frame, [r.start_m, r.end_m])},
                      "properties": props})
        feats.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": _lonlath(frame, r.anchor_view_m)[0]},
                      "properties": {"kind": "anchor", "row": r.row, "anchor_type": r.anchor_type,
                                     "anchor_bench": r.anchor_bench, "anchor_col": r.anchor_col,
                                     "anchor_module_ids": list(r.anchor_module_ids)}})
    for i, leg in enumerate(plan.transit):
        feats.append({"type": "Feature", "geometry": {"type": "LineString", "coordinates": _lonlath(frame, leg.points_m)},
                      "properties": {"kind": "transit", "order": i, "leg": leg.kind, "to_row": leg.to_row,
                                     "distance_m": leg.distance_m, "duration_s": leg.duration_s,
                                     "points_m": jsonable(leg.points_m)}})
    meta = {
        "format": FORMAT, "mission": plan.mission, "time": plan.when.isoformat(), "origin": list(plan.origin),
        "sun_azimuth_deg": plan.sun_azimuth_deg, "sun_elevation_deg": plan.sun_elevation_deg,
        "sun_dir_enu": list(plan.sun_dir_enu), "home_m": list(plan.home_m),
        "inspection_distance_m": plan.inspection_distance_m, "transit_distance_m": plan.transit_distance_m,
        "total_distance_m": plan.total_distance_m, "total_duration_s": plan.total_duration_s,
        "valid_window": _window(plan.valid_window), "suggested_window": _window(plan.suggested_window),
        "row_windows": [{"row": r, "windows": [_window(w) for w in ws]} for r, ws in plan.row_windows],
        "refusals": [{"row": f.row, "reason": f.reason, "window": _window(f.window)} for f in plan.refusals],
        "warnings": list(plan.warnings),
        "params": {f.name: jsonable(getattr(plan.params, f.name)) for f in fields(PlannerParams)},
        "ok": plan.ok,
    }
    return {"type": "FeatureCollection", "plan": meta, "features": feats}


def write_plan(plan: Plan, path: str | Path) -> Path:
    """Write plan.geojson; returns the path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(plan_to_geojson(plan), indent=1))
    return p


def tuple3(v) -> tuple[float, float, float]:
    """Three floats from a JSON array (plan files store points as [x, y, z])."""
    return (float(v[0]), float(v[1]), float(v[2]))


def plan_from_geojson(doc: dict, source: str = "plan.geojson") -> Plan:
    """Rebuild a Plan from `plan_to_geojson` output. Errors name the file and the field."""
    try:
        meta = doc["plan"]
        if meta.get("format") != FORMAT:
            raise PlanningError(f"{source}: plan.format = {meta.get('format')!r}, expected {FORMAT!r}")
        rows_f = sorted((f["properties"] for f in doc["features"] if f["properties"].get("kind") == "row"),
                        key=lambda p: p["order"])
        legs_f = sorted((f["properties"] for f in doc["features"] if f["properties"].get("kind") == "transit"),
                        key=lambda p: p["order"])
        rows = []
        for pr in rows_f:
            kw = {}
            for f in fields(RowPlan):
                v = pr[f.name]
                if f.name in ("start_m", "end_m", "anchor_view_m"):
                    v = tuple3(v)
                elif f.name == "module_size_px":
                    v = (float(v[0]), float(v[1]))
                elif f.name == "anchor_module_ids":
                    v = tuple(str(x) for x in v)
                kw[f.name] = v
            rows.append(RowPlan(**kw))
        legs = [TransitLeg(pr["leg"], tuple(tuple3(q) for q in pr["points_m"]), float(pr["distance_m"]),
                           float(pr["duration_s"]), pr["to_row"]) for pr in legs_f]
        pk = {}
        for f in fields(PlannerParams):
            if f.name in meta["params"]:
                v = meta["params"][f.name]
                pk[f.name] = tuple(tuple(x) for x in v) if f.name == "geofence_polygon" else v
        return Plan(
            mission=meta["mission"], when=datetime.fromisoformat(meta["time"]), origin=tuple3(meta["origin"]),
            sun_azimuth_deg=float(meta["sun_azimuth_deg"]), sun_elevation_deg=float(meta["sun_elevation_deg"]),
            sun_dir_enu=tuple3(meta["sun_dir_enu"]), home_m=tuple3(meta["home_m"]), rows=tuple(rows),
            refusals=tuple(RowRefusal(int(f["row"]), f["reason"], _unwindow(f["window"])) for f in meta["refusals"]),
            transit=tuple(legs), inspection_distance_m=float(meta["inspection_distance_m"]),
            transit_distance_m=float(meta["transit_distance_m"]), total_distance_m=float(meta["total_distance_m"]),
            total_duration_s=float(meta["total_duration_s"]),
            row_windows=tuple((int(rw["row"]), tuple(_unwindow(w) for w in rw["windows"])) for rw in meta["row_windows"]),
            valid_window=_unwindow(meta["valid_window"]), suggested_window=_unwindow(meta["suggested_window"]),
            warnings=tuple(meta["warnings"]), params=PlannerParams(**pk))
    except PlanningError:
        raise
    except (KeyError, TypeError, ValueError) as e:
        raise PlanningError(f"{source}: not a plan written by inspector ({type(e).__name__}: {e})") from None


def read_plan(path: str | Path) -> Plan:
    """Read plan.geojson written by `write_plan`."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError:
        raise PlanningError(f"{p}: file not found") from None
    except json.JSONDecodeError as e:
        raise PlanningError(f"{p}: not valid JSON (line {e.lineno}: {e.msg})") from None
    return plan_from_geojson(doc, str(p))


# --------------------------------------------------------------------------- PNG map


def write_plan_png(plan: Plan, plant, path: str | Path, dpi: int = 110) -> Path:
    """Map of the plan (ENU, metres): modules, camera paths with direction, anchors, transit legs,
    home, the Sun's azimuth and the horizontal glare (specular) direction of each row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(10, 7))
    polys = plant.corners_m[:, :, :2]
    planned = {r.row for r in plan.rows}
    colors = np.where(np.isin(plant.rows_of, list(planned)), "#4a6fa5", "#b8c4d6")
    ax.add_collection(PolyCollection(polys, facecolors=colors, edgecolors="none", linewidths=0))
    for leg in plan.transit:
        q = np.asarray(leg.points_m)
        ax.plot(q[:, 0], q[:, 1], "--", color="0.45", lw=1, zorder=2)
    lo, hi = plant.bounds_m()
    span = float(max(hi[0] - lo[0], hi[1] - lo[1], 20.0))
    for i, r in enumerate(plan.rows):
        a, b = np.asarray(r.start_m), np.asarray(r.end_m)
        ax.plot([a[0], b[0]], [a[1], b[1]], "-", color="#d2691e", lw=2, zorder=3)
        ax.annotate("", xy=b[:2], xytext=(a + 0.8 * (b - a))[:2],
                    arrowprops=dict(arrowstyle="->", color="#d2691e", lw=2), zorder=3)
        ax.plot(*r.anchor_view_m[:2], "o", ms=7, mfc="yellow", mec="k", zorder=4)
        ax.text(a[0], a[1], f"  {i + 1}: row {r.row}", fontsize=7, zorder=5)
        # horizontal glare direction of the row (specular direction from the row middle)
        idx = plant.row_modules(r.row)
        n = plant.modules[idx[len(idx) // 2]].normal
        rdir = specular_direction(n, np.asarray(plan.sun_dir_enu))
        h = np.hypot(rdir[0], rdir[1])
        if h > 1e-6:
            mid = plant.centers_m[idx].mean(axis=0)
            v = rdir[:2] / h * 0.08 * span
            ax.annotate("", xy=mid[:2] + v, xytext=mid[:2],
                        arrowprops=dict(arrowstyle="->", color="red", lw=1.2), zorder=4)
    ax.plot(*plan.home_m[:2], "s", ms=9, mfc="lime", mec="k", zorder=5, label="home")
    # Sun azimuth arrow in the corner: points towards the Sun
    az = math.radians(plan.sun_azimuth_deg)
    c0 = np.array([lo[0] + 0.08 * span, hi[1] + 0.05 * span])
    sv = 0.1 * span * np.array([math.sin(az), math.cos(az)])
    ax.annotate("", xy=c0 + sv, xytext=c0, arrowprops=dict(arrowstyle="->", color="orange", lw=2.5))
    ax.text(*(c0 + sv * 1.15), "Sun", color="darkorange", fontsize=8)
    ax.plot([], [], "-", color="#d2691e", label="camera path")
    ax.plot([], [], "o", mfc="yellow", mec="k", label="bench-end anchor")
    ax.plot([], [], "--", color="0.45", label="transit")
    ax.plot([], [], "-", color="red", label="glare (specular) direction")
    ax.plot([], [], "-", color="orange", label="Sun azimuth")
    ax.set_aspect("equal")
    pad = 0.12 * span
    ax.set_xlim(min(lo[0], plan.home_m[0]) - pad, max(hi[0], plan.home_m[0]) + pad)
    ax.set_ylim(min(lo[1], plan.home_m[1]) - pad, max(hi[1], plan.home_m[1]) + 1.6 * pad)
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    status = "OK" if plan.ok else f"REFUSED rows {[f.row for f in plan.refusals]}"
    ax.set_title(f"{plan.mission} {plan.when.isoformat()}  sun az {plan.sun_azimuth_deg:.0f} deg "
                 f"el {plan.sun_elevation_deg:.0f} deg  {plan.total_distance_m:.0f} m / "
                 f"{plan.total_duration_s / 60:.1f} min  {status}", fontsize=9)
    ax.legend(loc="lower right", fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(p, dpi=dpi)
    plt.close(fig)
    return p

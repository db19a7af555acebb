"""`inspector check MISSION.toml`: validate a mission before anything flies.

Checks, in order: the mission config (strict TOML), the plant GeoJSON (`load_plant`) and the
rows the mission names, the camera model, the detector weights (when `weights/manifest.toml`
exists: every listed file exists and its sha256 matches; otherwise "no weights yet"), the
geofence against the plant extent, and the planned time (the sun above the horizon at the
plant, via pysolar). Prints a rich summary; exit 0 when nothing failed, 1 otherwise.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Literal

from inspector.errors import ConfigError, InspectorError

Status = Literal["ok", "warn", "fail", "skip"]


@dataclass(frozen=True, slots=True)
class CheckResult:
    """One line of the summary."""

    name: str
    status: Status
    detail: str


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mission", type=Path, help="mission TOML file")
    parser.add_argument("--time", help="check this ISO 8601 time (with UTC offset) instead of mission.time")


# --------------------------------------------------------------------------- individual checks


def required_models(method: str, preseg: bool) -> list[str]:
    """Manifest entries the configured detector needs."""
    need = {"unet": ["unet"], "yolo": ["yolo"], "edge": []}[method]
    return need + (["preseg"] if method == "edge" and preseg else [])


def check_weights(weights_dir: Path, method: str, preseg: bool = False) -> list[CheckResult]:
    """Verify the manifest: every listed file exists and matches its sha256 (`inspector.weights`);
    the models the configured detector needs are listed."""
    from inspector.errors import WeightsError
    from inspector.weights import load_manifest

    need = required_models(method, preseg)
    manifest = weights_dir / "manifest.toml"
    if not manifest.is_file():
        status: Status = "warn" if need else "ok"
        return [CheckResult("weights", status, f"no weights yet ({manifest} does not exist)")]
    try:
        man = load_manifest(manifest)
    except WeightsError as e:
        return [CheckResult("weights", "fail", str(e))]
    out = []
    if not man.models:
        out.append(CheckResult("weights", "fail", f"{manifest}: lists no models"))
    for name, entry in sorted(man.models.items()):
        try:
            path = entry.verify()
        except WeightsError as e:
            out.append(CheckResult(f"weights {name}", "fail", str(e)))
            continue
        out.append(CheckResult(f"weights {name}", "ok",
                               f"{path.name}: sha256 {entry.sha256[:12]}... matches, {entry.kind} "
                               f"{entry.input_width}x{entry.input_height}, {path.stat().st_size / 1e6:.2f} MB"))
    for name in need:
        if name not in man.models:
            out.append(CheckResult("weights", "fail", f"{manifest}: detector.method = {method!r} needs model "
                                                      f"{name!r}, not in the manifest (have: "
                                                      f"{', '.join(sorted(man.models)) or 'none'})"))
    return out


def sun_position_deg(lat_deg: float, lon_deg: float, when: datetime) -> tuple[float, float]:
    """Sun (elevation, azimuth from north clockwise) [deg] at a place and an aware time (pysolar)."""
    from pysolar.solar import get_altitude, get_azimuth

    return float(get_altitude(lat_deg, lon_deg, when)), float(get_azimuth(lat_deg, lon_deg, when)) % 360.0


def check_time(lat_deg: float, lon_deg: float, when: datetime, min_elevation_deg: float) -> CheckResult:
    elev, az = sun_position_deg(lat_deg, lon_deg, when)
    detail = f"{when.isoformat()}: sun elevation {elev:.1f} deg, azimuth {az:.1f} deg"
    if elev <= 0.0:
        return CheckResult("time", "fail", f"{detail}: the sun is down")
    if elev < min_elevation_deg:
        return CheckResult("time", "warn", f"{detail}: below planner.min_sun_elevation_deg = {min_elevation_deg:g}")
    return CheckResult("time", "ok", detail)


# --------------------------------------------------------------------------- the command


def collect(mission_path: Path, time_override: str | None = None) -> tuple[list[CheckResult], dict]:
    """Run every check; the config must load (ConfigError otherwise), the rest is reported.

    Returns
    -------
    results : one CheckResult per line of the summary
    facts : numbers for the summary header (mission name, module counts, ...)
    """
    import numpy as np

    from inspector.config import load_mission
    from inspector.plant import load_plant

    cfg = load_mission(mission_path)
    results = [CheckResult("config", "ok", f"{mission_path}: mission {cfg.name!r}, detector {cfg.detector.method}, "
                                           f"filter {cfg.localization.filter}")]
    facts: dict = {"mission": cfg.name}

    plant = None
    try:
        plant = load_plant(cfg.mission.plant)
    except InspectorError as e:
        results.append(CheckResult("plant", "fail", str(e)))
    if plant is not None:
        lo, hi = plant.bounds_m()
        results.append(CheckResult(
            "plant", "ok", f"{cfg.mission.plant.name}: {plant.name!r}, {len(plant)} modules, {len(plant.row_ids())} rows, "
                           f"{len(plant.benches())} benches, {hi[0] - lo[0]:.0f} x {hi[1] - lo[1]:.0f} m, origin "
                           f"{plant.info.origin_lat_deg:.5f} N {plant.info.origin_lon_deg:.5f} E {plant.info.origin_h_m:.0f} m"))
        rows = list(cfg.mission.rows) or plant.row_ids()
        missing = [r for r in rows if r not in plant.row_ids()]
        if missing:
            results.append(CheckResult("rows", "fail", f"{mission_path}: mission.rows = {list(cfg.mission.rows)}: "
                                                       f"row(s) {missing} not in the plant (rows {plant.row_ids()})"))
        else:
            n = sum(len(plant.row_modules(r)) for r in rows)
            gaps = sum(len(plant.bench_gaps(r)) for r in rows)
            results.append(CheckResult("rows", "ok", f"inspecting rows {rows}: {n} modules, {gaps} bench gaps"))
            facts["modules_inspected"] = n
        if cfg.planner.geofence_radius_m > 0:
            c = plant.corners_m.reshape(-1, 3)
            centre = 0.5 * (lo + hi)
            reach = float(np.max(np.linalg.norm((c - centre)[:, :2], axis=1))) + cfg.planner.standoff_max_m
            st: Status = "ok" if reach <= cfg.planner.geofence_radius_m else "fail"
            results.append(CheckResult("geofence", st, f"radius {cfg.planner.geofence_radius_m:g} m around the plant "
                                                       f"centre; plant + max standoff reach {reach:.0f} m"))

    try:
        cam = cfg.camera.camera_model()
        standoff = cfg.planner.standoff_m or cfg.planner.standoff_min_m
        gsd_mm = 1000.0 * standoff / cam.fx
        results.append(CheckResult(
            "camera", "ok", f"{cfg.camera.model}: {cam.width}x{cam.height}, fx {cam.fx:.1f} px, HFOV "
                            f"{math.degrees(cam.hfov_rad):.1f} deg; GSD {gsd_mm:.1f} mm/px at {standoff:g} m; "
                            f"{cfg.camera.processing_fps:g} of {cfg.camera.fps:g} fps, "
                            f"{cfg.planner.max_speed_m_s / cfg.camera.processing_fps:.2f} m per processed frame"))
    except InspectorError as e:
        results.append(CheckResult("camera", "fail", str(e)))
    if cfg.mission.camera != "rgb":
        results.append(CheckResult("thermal", "warn", f"mission.camera = {cfg.mission.camera!r}: the thermal camera "
                                                      "is not checked here yet"))

    from inspector.weights import default_weights_dir

    weights_dir = Path(cfg.detector.weights_dir) if cfg.detector.weights_dir else default_weights_dir()
    results += check_weights(weights_dir, cfg.detector.method, cfg.detector.preseg)

    when = cfg.mission.time
    if time_override is not None:
        try:
            when = datetime.fromisoformat(time_override)
        except ValueError:
            raise ConfigError(f"--time = {time_override!r}: not an ISO 8601 date-time") from None
        if when.tzinfo is None:
            raise ConfigError(f"--time = {time_override!r}: needs a UTC offset (e.g. +02:00)")
    if plant is not None:
        results.append(check_time(plant.info.origin_lat_deg, plant.info.origin_lon_deg, when,
                                  cfg.planner.min_sun_elevation_deg))
    else:
        results.append(CheckResult("time", "skip", f"{when.isoformat()}: no plant location to check the sun against"))
    return results, facts


_STYLE = {"ok": "green", "warn": "yellow", "fail": "bold red", "skip": "dim"}


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    results, facts = collect(args.mission, args.time)
    failed = [r for r in results if r.status == "fail"]
    table = Table(title=f"inspector check: {facts['mission']}", show_lines=False)
    table.add_column("check")
    table.add_column("status")
    table.add_column("detail", overflow="fold")
    for r in results:
        table.add_row(r.name, f"[{_STYLE[r.status]}]{r.status}[/]", r.detail)
    console = Console(width=max(100, Console().width))
    console.print(table)
    for r in failed:
        print(f"error: {r.detail}", file=sys.stderr)
    if failed:
        console.print(f"[bold red]{len(failed)} check(s) failed[/]")
        return 1
    console.print("[green]mission ok[/]")
    return 0

"""`inspector plan MISSION.toml [--time ISO8601] [--out DIR]`: the sun/reflection-aware plan.

Prints a table (row, side, direction, standoff, height, gimbal pitch, speed, view angle, glare and
shadow margins, duration), writes DIR/plan.geojson and DIR/plan.png (default DIR: the current
directory), and exits 0 when every requested row can be flown. When any row is refused the
files are still written (the refusals are in plan.geojson) and the command fails with the reason
per row and the nearest valid time window (exit 1, message on stderr).
"""

from __future__ import annotations

import argparse
from datetime import datetime
from pathlib import Path

from inspector.errors import ConfigError, PlanningError


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mission", type=Path, help="mission TOML file")
    parser.add_argument("--time", help="plan for this ISO 8601 time with UTC offset (default: mission.time), "
                                       "e.g. 2026-06-21T10:00:00+02:00")
    parser.add_argument("--out", type=Path, default=None,
                        help="folder for plan.geojson and plan.png (default: RUNS_DIR/plans/<mission name>)")
    parser.add_argument("--no-png", action="store_true", help="skip the PNG map")
    parser.add_argument("--modules", type=Path, default=None, metavar="FILE",
                        help="re-inspect only these modules (ids one per line, a GeoJSON or CSV such as a run's "
                             "coverage.geojson or patches.csv, or a run folder): segments from the nearest bench "
                             "gap/end and a close-up per module (inspector/mission/reinspection.py)")
    parser.add_argument("--where", action="append", default=[], metavar="KEY=VALUE",
                        help="with --modules: keep GeoJSON features / CSV rows with this property (repeatable), "
                             "e.g. --where status=missing")
    parser.add_argument("--closeup-gsd", type=float, default=None, metavar="MM_PX",
                        help="with --modules: GSD the close-ups must reach [mm/px] (default 5)")


def parse_time(text: str) -> datetime:
    """ISO 8601 with a UTC offset ('Z' accepted) -> aware datetime."""
    try:
        t = datetime.fromisoformat(text.replace("Z", "+00:00") if text.endswith("Z") else text)
    except ValueError:
        raise ConfigError(f"--time = {text!r} is not an ISO 8601 time (e.g. 2026-06-21T10:00:00+02:00)") from None
    if t.tzinfo is None:
        raise ConfigError(f"--time = {text!r} has no UTC offset (e.g. 2026-06-21T10:00:00+02:00)")
    return t


def render_table(plan) -> "object":
    """A rich Table of the plan's rows in flight order."""
    from rich.table import Table

    t = Table(title=f"{plan.mission}: plan for {plan.when.isoformat()}  (Sun az {plan.sun_azimuth_deg:.1f} deg, "
                    f"el {plan.sun_elevation_deg:.1f} deg)")
    for col in ("#", "row", "side", "dir", "standoff m", "height m", "pitch deg", "yaw deg", "speed m/s",
                "view deg", "glare deg", "shadow deg", "GSD mm/px", "duration s"):
        t.add_column(col, justify="right")
    for i, r in enumerate(plan.rows):
        t.add_row(str(i + 1), str(r.row), r.side, f"{r.direction:+d}", f"{r.standoff_m:.1f} ({r.standoff_binding})",
                  f"{r.height_m:.1f}", f"{r.gimbal_pitch_deg:.1f}", f"{r.yaw_deg:.1f}", f"{r.speed_m_s:.2f}",
                  f"{r.view_angle_deg:.1f}", f"{r.glare_margin_deg:.1f}", f"{r.shadow_margin_deg:.1f}",
                  f"{r.gsd_mm_px:.1f}", f"{r.duration_s:.0f}")
    for f in plan.refusals:
        t.add_row("-", str(f.row), "[red]refused[/red]", *[""] * 11)
    return t


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from inspector.config import load_mission
    from inspector.mission.plan_io import write_plan, write_plan_png
    from inspector.mission.planner import planner_from_mission

    cfg = load_mission(args.mission)
    when = parse_time(args.time) if args.time else cfg.mission.time
    if args.modules is not None:
        from inspector.mission.reinspection import run_plan_command

        return run_plan_command(args, cfg, when)
    if args.where or args.closeup_gsd is not None:
        raise ConfigError("--where and --closeup-gsd need --modules FILE")
    planner = planner_from_mission(cfg)
    plan = planner.plan(when)
    console = Console()
    if not console.is_terminal:  # piped / captured: do not squeeze the table into 80 columns
        console = Console(width=160)
    console.print(render_table(plan))
    console.print(f"inspection {plan.inspection_distance_m:.0f} m + transit {plan.transit_distance_m:.0f} m = "
                  f"{plan.total_distance_m:.0f} m, {plan.total_duration_s / 60:.1f} min; valid window: "
                  f"{plan.valid_window if plan.valid_window else 'none'}")
    for w in plan.warnings:
        console.print(f"[yellow]warning:[/yellow] {w}")
    name = cfg.mission.name or Path(args.mission).stem
    out = Path(args.out) if args.out is not None else Path(cfg.output.runs_dir) / "plans" / name
    out.mkdir(parents=True, exist_ok=True)
    gj = write_plan(plan, out / "plan.geojson")
    console.print(f"wrote {gj}")
    if not args.no_png:
        png = write_plan_png(plan, planner.plant, out / "plan.png")
        console.print(f"wrote {png}")
    if not plan.ok:
        raise PlanningError(plan.refusal_message())
    return 0

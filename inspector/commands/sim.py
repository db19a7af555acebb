"""`inspector sim MISSION.toml`: the whole mission, closed loop, on the embedded simulator.

The mission's plant is the TRUTH the simulated camera renders; the application gets the world's
perturbed model (H-Alt-like offset, [sim.model_offset]), written as the run's plant.geojson.
The simulator process starts with home at the plan's take-off point, the sim camera renders
from the true pose, and the same controller as `inspector fly` flies the plan over MAVLink.

Writes the run folder (DESIGN.md "Outputs of a run") with summary.json, report.md/png,
coverage.geojson, patches/ and its own flight folder (flight/: processed frames, telemetry,
truth) that `inspector replay` / `inspector eval` can score. Exit 0 only when the vehicle
landed and the coverage reached the mission's threshold.

``mission.camera = "both"`` / ``"thermal"``: the session also simulates the H20T thermal camera (a thermal world
with one seeded defect of every kind in the inspected rows, truth/defects.csv and
truth/thermal_conditions.json) and the run writes radiometric patches (thermal_patches/,
thermal_patches.csv; docs/thermal.md).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

log = logging.getLogger("inspector.sim")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mission", type=Path, help="mission TOML (missions/ppa1.toml)")
    parser.add_argument("--headless", action="store_true", help="log lines instead of the live dashboard")
    parser.add_argument("--out", type=Path, help="run folder (default: <output.runs_dir>/<utc>-<name>)")
    parser.add_argument("--fault", action="append", default=[], metavar="SPEC",
                        help="KIND[:VALUE]@T, T seconds after the first row inspection starts; kinds: gnss_off, "
                             "gnss_jump, link_loss, camera_stall, gust, battery_low, vision_loss, app_stall "
                             "(see sitl/compose.py)")
    parser.add_argument("--detector", choices=("unet", "yolo", "edge"),
                        help="detector (default: the mission's detector.method)")
    parser.add_argument("--modules", type=Path, default=None, metavar="FILE",
                        help="targeted re-inspection of these modules (ids / GeoJSON / CSV / run folder, as "
                             "`inspector plan --modules`): planned by the same planner and flown, close-ups included")
    parser.add_argument("--where", action="append", default=[], metavar="KEY=VALUE",
                        help="with --modules: keep only features/rows with this property (repeatable)")
    parser.add_argument("--closeup-gsd", type=float, default=None, metavar="MM_PX",
                        help="with --modules: close-up GSD target (default 5 mm/px)")
    parser.add_argument("--pass-standoff", type=float, default=None, metavar="M",
                        help="with --modules: standoff of the segments' pass, 0 = the mission's (default 15 m)")
    parser.add_argument("--full-row-run", type=Path, default=None, metavar="RUN",
                        help="with --modules: a run folder of the full-row mission flown before (its summary.json's "
                             "flown_distance_m): the report compares the flown distances")
    parser.add_argument("--no-frames", action="store_true", help="do not record the processed frames (flight/frames)")


def preflight(args: argparse.Namespace):
    """Config, plant, world, plan, detector, faults: everything checked before anything flies."""
    import numpy as np

    from inspector.config import load_mission
    from inspector.errors import PlanningError
    from inspector.mission.inspection import mission_detector
    from inspector.mission.planner import planner_from_mission
    from inspector.plant import load_plant
    from sitl.compose import make_world, parse_mission_fault

    cfg = load_mission(args.mission)
    faults = [parse_mission_fault(f) for f in args.fault]
    truth = load_plant(cfg.mission.plant)
    world = make_world(truth, cfg)
    model = world.model
    camera = getattr(cfg.mission, "camera", "rgb")
    if camera == "thermal":  # the mission sees through the thermal camera only (docs/thermal.md)
        from inspector.thermal import h20t_thermal_640

        cam = h20t_thermal_640()
    else:
        cam = cfg.camera.camera_model()
    planner = planner_from_mission(cfg, model)
    plan = planner.plan(cfg.mission.time)
    if not plan.ok:
        raise PlanningError(plan.refusal_message())
    if not plan.rows:
        raise PlanningError(f"{args.mission}: the plan has no rows to fly")
    rplan = None
    if getattr(args, "modules", None) is not None:
        rplan = reinspection_plan(args, cfg, model)
        plan = rplan.plan
    detector, method, note = mission_detector(cfg, args.detector, cam, model, plan, camera="thermal" if
                                              camera == "thermal" else "rgb")
    if note:
        log.warning(note)
    home_model = np.asarray(plan.home_m, float)
    home_true = world.offset.r_model_from_true.T @ (home_model - world.offset.t_model_from_true_m)
    return cfg, world, model, cam, plan, method, detector, faults, home_true, note, rplan


def reinspection_plan(args: argparse.Namespace, cfg, model):
    """The re-inspection of `args.modules` over the model plant, planned as `inspector plan --modules`
    plans it; PlanningError when a row or a close-up cannot be planned."""
    from dataclasses import replace

    from inspector.errors import PlanningError
    from inspector.mission.reinspection import ReinspectionParams, read_targets, reinspection_planner_from_mission

    rparams = ReinspectionParams()
    if args.closeup_gsd is not None:
        rparams = replace(rparams, closeup_gsd_mm_px=float(args.closeup_gsd))
    if args.pass_standoff is not None:
        rparams = replace(rparams, pass_standoff_m=float(args.pass_standoff))
    planner = reinspection_planner_from_mission(cfg, rparams, plant=model)
    rplan = planner.plan(read_targets(args.modules, model, tuple(args.where)), cfg.mission.time)
    if not rplan.plan.ok:
        raise PlanningError(rplan.plan.refusal_message())
    if rplan.refusals:
        raise PlanningError("close-ups refused for " + "; ".join(f"{r.module_id}: {r.reason}" for r in rplan.refusals))
    return rplan


def run(args: argparse.Namespace) -> int:
    import asyncio
    import math
    import time

    import numpy as np

    from inspector.mission.controller import MissionRun, execute
    from inspector.runfolder import new_run_dir
    from inspector.thermal import camera_mount, patch_rig
    from sitl.compose import SimSession

    cfg, world, model, cam, plan, method, detector, faults, home_true, note, rplan = preflight(args)
    # read before the flight: a wrong folder is an error now, not after it
    full_row_flown = (full_row_flown_distance_m(args.full_row_run)
                      if rplan is not None and getattr(args, "full_row_run", None) is not None else None)
    run_dir = new_run_dir(cfg.output.runs_dir, cfg.name, args.out)
    (run_dir / "truth").mkdir(exist_ok=True)
    world.save_offset(run_dir / "truth" / "offset.json")
    rtl_alt = float(max(rp.anchor_view_m[2] for rp in plan.rows) - plan.home_m[2]) + 3.0
    sim_faults = []
    camera = getattr(cfg.mission, "camera", "rgb")
    session = SimSession(world, cam, home_true, cfg, run_dir / "sim.log", rtl_alt_m=max(8.0, rtl_alt),
                         thermal_rows=[rp.row for rp in plan.rows] if camera in ("both", "thermal") else None,
                         primary="thermal" if camera == "thermal" else "rgb")
    session.write_thermal_truth(run_dir / "truth")
    log.info("run folder %s; detector %s; %d row(s); faults: %s", run_dir, method, len(plan.rows),
             ", ".join(f.spec for f in faults) or "none")

    async def inject(ctl) -> None:
        if not faults:
            return
        while ctl.sh.phase != "inspect":
            await asyncio.sleep(0.05)
        t0 = time.monotonic()
        for f in sorted(faults, key=lambda f: f.t_after_row_s):
            while time.monotonic() - t0 < f.t_after_row_s:
                await asyncio.sleep(0.02)
            if f.kind == "app_stall":
                ctl.app_stall(f.value)
            elif f.kind == "vision_loss":
                session.camera.blank_until_s = time.monotonic() + f.value
                ctl.event(f"FAULT vision_loss {f.value:g} s (camera sees nothing)")
            else:
                reply = await asyncio.to_thread(session.send_fault, f.sim_line())
                ctl.event(f"FAULT {f.spec} -> simulator: {reply}")

    with session:
        session.start()
        from inspector.plant import save_plant

        save_plant(world.truth, run_dir / "truth" / "plant_truth.geojson")
        mr = MissionRun(cfg, model, plan, cam, detector, method, session.camera, run_dir, headless=args.headless,
                        truth_probe=session.true_camera_model_m, record_frames=not args.no_frames,
                        faults=[f.spec for f in faults], notes=[note] if note else [],
                        thermal_rig=patch_rig(camera, session.rig), thermal_cam=session.thermal_cam,
                        camera_mount=camera_mount(camera, session.rig), reinspection=rplan)
        try:
            result, summary = asyncio.run(execute(mr, session.url, "sim", inject))
        except KeyboardInterrupt:
            log.warning("interrupted; the run folder %s holds what was recorded", run_dir)
            return 130
    from inspector.mission.report import truth_check, write_summary

    s = dict(summary)
    s.update(truth_check(run_dir))
    tot = s["modules_total"]
    if "modules_with_verified_patch" in s and tot:
        s["coverage_verified"] = round(s["modules_with_verified_patch"] / tot, 4)
    from inspector.mission.reinspect_flight import flown_by_phase_m, flown_distance_m

    # every run: the flown path (telemetry) and its split by controller phase, so that two runs compare
    s["flown_distance_m"] = round(flown_distance_m(run_dir), 1)
    s["flown_by_phase_m"] = flown_by_phase_m(run_dir)
    if rplan is not None:
        s["reinspection"] = reinspection_truth(run_dir, s["reinspection"], cfg, model,
                                               full_row_flown_m=full_row_flown)
        ri = s["reinspection"]
        s["success"] = bool(s["success"] and ri["closeups_verified"] == ri["closeups_planned"])
    write_summary(run_dir, s)
    if rplan is not None:
        from inspector.mission.report import replace_reinspection_section

        replace_reinspection_section(run_dir, s["reinspection"])
    log.info("outcome %s | landed %s | coverage %.1f%% (%d/%d) | standoff RMS %s m | view p95 %s deg | "
             "setpoints %s Hz, p99 gap %s s", s["outcome"], s["landed"], 100 * s["coverage"],
             s["modules_with_valid_patch"], s["modules_total"], s["standoff_rms_m"], s["view_angle_err_p95_deg"],
             s["setpoint_rate_hz"], s["setpoint_gap_p99_s"])
    if "thermal_modules_with_patch" in s:
        log.info("thermal: %d/%d modules with a radiometric patch (%.1f%%); hottest %s", s["thermal_modules_with_patch"],
                 s["modules_total"], 100 * s["thermal_coverage"],
                 ", ".join(f"{r['module_id']} {r['delta_max_k']:+.1f} K" for r in s["thermal_top5"][:3]))
    if rplan is not None:
        ri = s["reinspection"]
        log.info("re-inspection: %d/%d close-ups saved, %d verified by the truth; flown %.0f m (plan %.0f m, "
                 "full-row mission plan %.0f m: planned ratio %s, flown / full-row plan %s%s)", ri["closeups_saved"],
                 ri["closeups_planned"], ri["closeups_verified"], ri["flown_distance_m"], ri["plan_distance_m"],
                 ri["full_row_plan_distance_m"], ri["plan_ratio"], ri["flown_ratio_to_full_row_plan"],
                 f", flown / flown full-row mission {ri['flown_ratio_to_full_row_flown']} "
                 f"({ri['full_row_flown_distance_m']:.0f} m)" if full_row_flown is not None
                 else "; --full-row-run RUN compares with a flown full-row mission")
    log.info("flown %.1f m: %s", s["flown_distance_m"], ", ".join(f"{k} {v:.1f}" for k, v in s["flown_by_phase_m"].items()))
    print(f"run folder: {run_dir}")
    return 0 if s["success"] else 1


def full_row_flown_distance_m(run: Path) -> tuple[str, float]:
    """(the folder, its summary.json's ``flown_distance_m``) of a full-row mission's run folder; an
    InspectorError naming the file and the field when it is missing or not a distance."""
    import json
    import math

    from inspector.errors import InspectorError

    path = Path(run) / "summary.json"
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise InspectorError(f"--full-row-run {run}: {path} does not exist (not a run folder)") from None
    except (OSError, ValueError) as e:
        raise InspectorError(f"--full-row-run {run}: {path}: not readable JSON ({e})") from None
    v = doc.get("flown_distance_m") if isinstance(doc, dict) else None
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v <= 0:
        raise InspectorError(f"{path}: flown_distance_m = {v!r} is not a flown distance > 0 m")
    if isinstance(doc.get("reinspection"), dict):
        raise InspectorError(f"{path}: a re-inspection's run, not a full-row mission's")
    return str(run), float(v)


def reinspection_truth(run_dir: Path, ri: dict, cfg, model, full_row_flown_m: tuple[str, float] | None = None) -> dict:
    """The summary's re-inspection fields with the sim truth: per close-up saved / GSD / view angle /
    id verified, the flown distance (telemetry), the full-row mission's planned distance and, when
    `full_row_flown_m` = (run folder, flown distance [m]) is given, the ratio to that flown distance."""
    import csv

    from inspector.mission.planner import planner_from_mission
    from inspector.mission.reinspect_flight import closeup_truth, flown_distance_m

    ok = closeup_truth(run_dir)
    rows = []
    with open(run_dir / "closeups.csv") as fh:
        for r in csv.DictReader(fh):
            rows.append({"module_id": r["module_id"], "state": r["state"], "saved": r["saved"] == "True",
                         "gsd_mm_px": float(r["gsd_mm_px"]), "view_angle_deg": float(r["view_angle_deg"]),
                         "verified": bool(ok.get(r["module_id"], False))})
    full = planner_from_mission(cfg, model).plan(cfg.mission.time)
    out = dict(ri)
    out["closeups"] = rows
    out["closeups_verified"] = sum(r["verified"] for r in rows)
    out["closeups_wrong"] = sum(r["saved"] and not r["verified"] for r in rows)
    out["flown_distance_m"] = round(flown_distance_m(run_dir), 1)
    out["full_row_plan_distance_m"] = round(full.total_distance_m, 1)
    out["plan_ratio"] = round(out["plan_distance_m"] / full.total_distance_m, 3) if full.total_distance_m else None
    out["flown_ratio_to_full_row_plan"] = (round(out["flown_distance_m"] / full.total_distance_m, 3)
                                           if full.total_distance_m else None)
    if full_row_flown_m is not None:
        out["full_row_run"], out["full_row_flown_distance_m"] = full_row_flown_m[0], round(full_row_flown_m[1], 1)
        out["flown_ratio_to_full_row_flown"] = round(out["flown_distance_m"] / full_row_flown_m[1], 3)
    return out

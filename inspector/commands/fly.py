"""`inspector fly MISSION.toml --connect URL --camera <cv2 URL|sim>`: the mission controller of
`inspector sim` against any MAVLink vehicle (PX4 SITL or a real one).

``--camera URL`` opens any cv2.VideoCapture source (RTSP of the gimbal camera, a device index,
a video file). ``--camera sim`` renders the mission's plant as the TRUTH from the pose the
vehicle reports on a second, independent MAVLink link (``--pose-link``, default PX4's GCS
port ``udpin:0.0.0.0:14550``); the app gets the perturbed model as in `inspector sim`. Start
PX4 SITL with its home over the plant (PX4_HOME_LAT/LON/ALT, see docs/mission.md).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

log = logging.getLogger("inspector.fly")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mission", type=Path, help="mission TOML")
    parser.add_argument("--connect", default="udpin://0.0.0.0:14540", help="MAVSDK connection URL")
    parser.add_argument("--camera", required=True, help="cv2 video URL / device index, or 'sim'")
    parser.add_argument("--pose-link", default="udpin:0.0.0.0:14550",
                        help="with --camera sim: pymavlink URL of the second MAVLink link the camera renders from")
    parser.add_argument("--pose-sysid", type=int, default=None,
                        help="with --camera sim: MAVLink system id of the vehicle on the pose link (default: first heard)")
    parser.add_argument("--headless", action="store_true", help="log lines instead of the live dashboard")
    parser.add_argument("--out", type=Path, help="run folder (default: <output.runs_dir>/<utc>-<name>)")
    parser.add_argument("--detector", choices=("unet", "yolo", "edge"), help="detector (default: the mission's)")
    parser.add_argument("--no-frames", action="store_true", help="do not record the processed frames")


def run(args: argparse.Namespace) -> int:
    import asyncio

    from inspector.config import load_mission
    from inspector.errors import PlanningError
    from inspector.frames import OpenCvSource
    from inspector.mission.controller import MissionRun, execute
    from inspector.mission.inspection import mission_detector
    from inspector.mission.planner import planner_from_mission
    from inspector.plant import load_plant
    from inspector.runfolder import new_run_dir

    cfg = load_mission(args.mission)
    plant = load_plant(cfg.mission.plant)
    cam = cfg.camera.camera_model()
    world = None
    if args.camera == "sim":
        from sitl.compose import make_world  # the sim camera is the only sitl piece fly composes

        world = make_world(plant, cfg)
        plant = world.model
    plan = planner_from_mission(cfg, plant).plan(cfg.mission.time)
    if not plan.ok:
        raise PlanningError(plan.refusal_message())
    detector, method, note = mission_detector(cfg, args.detector, cam, plant, plan)
    if note:
        log.warning(note)
    run_dir = new_run_dir(cfg.output.runs_dir, cfg.name, args.out)
    states = None
    if args.camera == "sim":
        from sitl.camera import MavlinkStateSource, SimCamera, SimCameraParams

        states = MavlinkStateSource(args.pose_link, args.pose_sysid)
        states.fixed_pitch_deg = plan.rows[0].gimbal_pitch_deg  # used only if the vehicle has no gimbal
        camera = SimCamera(world, cam, states, SimCameraParams(rate_hz=float(cfg.camera.processing_fps)),
                           seed=cfg.sim.seed)
        (run_dir / "truth").mkdir(exist_ok=True)
        world.save_offset(run_dir / "truth" / "offset.json")
    else:
        camera = OpenCvSource(args.camera)
    camera.start()

    truth_probe = None
    if states is not None:
        import numpy as np

        def truth_probe():
            st = states.latest()
            if st is None:
                return None
            p = np.asarray(world.truth.frame.to_enu(st.lon_deg, st.lat_deg, st.alt_m), float).reshape(3)
            return world.offset.apply(p)

    mr = MissionRun(cfg, plant, plan, cam, detector, method, camera, run_dir, headless=args.headless,
                    truth_probe=truth_probe, record_frames=not args.no_frames, notes=[note] if note else [])
    try:
        result, s = asyncio.run(execute(mr, args.connect, "sim" if args.camera == "sim" else "real"))
    except KeyboardInterrupt:
        log.warning("interrupted; the run folder %s holds what was recorded", run_dir)
        return 130
    finally:
        camera.stop()
        if states is not None:
            states.close()
    if world is not None:
        from inspector.mission.report import truth_check, write_summary

        s = dict(s)
        s.update(truth_check(run_dir))
        write_summary(run_dir, s)
    log.info("outcome %s | landed %s | coverage %.1f%% (%d/%d) | standoff RMS %s m | setpoints %s Hz, p99 gap %s s",
             s["outcome"], s["landed"], 100 * s["coverage"], s["modules_with_valid_patch"], s["modules_total"],
             s["standoff_rms_m"], s["setpoint_rate_hz"], s["setpoint_gap_p99_s"])
    print(f"run folder: {run_dir}")
    return 0 if s["success"] else 1

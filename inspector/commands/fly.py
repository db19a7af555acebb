"""`inspector fly MISSION.toml --connect URL --camera <cv2 URL|sim>`: the mission controller of
`inspector sim` against any MAVLink vehicle (PX4 SITL or a real one).

``--camera URL`` opens any cv2.VideoCapture source (RTSP of the gimbal camera, a device index,
a video file). ``--camera sim`` renders the mission's plant as the TRUTH from the pose the
vehicle reports on a second, independent MAVLink link (``--pose-link``, default PX4's GCS
port ``udpin:0.0.0.0:14550``); the app gets the perturbed model as in `inspector sim`. Start
PX4 SITL with its home over the plant (PX4_HOME_LAT/LON/ALT, see docs/mission.md).

Thermal missions (``mission.camera = "both" | "thermal"``, docs/thermal.md): ``--camera sim``
also renders the H20T thermal camera (the thermal world of `inspector sim`); on a vehicle
``--thermal URL|DIR`` is the radiometric stream (a Y16 UVC/V4L2 device or cv2 URL delivering
16-bit centi-kelvin frames, or a folder of 16-bit TIFF/PNG frames), ``--thermal-camera`` and
``--thermal-rig`` its calibration (the JSON files a run folder holds; default the H20T's).
With "thermal" the thermal stream is the camera and ``--camera`` may be left out.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

log = logging.getLogger("inspector.fly")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mission", type=Path, help="mission TOML")
    parser.add_argument("--connect", default="udpin://0.0.0.0:14540", help="MAVSDK connection URL")
    parser.add_argument("--camera", default=None, help="cv2 video URL / device index, or 'sim'")
    parser.add_argument("--pose-link", default="udpin:0.0.0.0:14550",
                        help="with --camera sim: pymavlink URL of the second MAVLink link the camera renders from")
    parser.add_argument("--pose-sysid", type=int, default=None,
                        help="with --camera sim: MAVLink system id of the vehicle on the pose link (default: first heard)")
    parser.add_argument("--thermal", default=None,
                        help="radiometric thermal stream: cv2 URL / device index (16-bit frames) or a folder of "
                             "16-bit TIFF/PNG frames (mission.camera = 'both' or 'thermal')")
    parser.add_argument("--thermal-size", default=None, help="WxH of a Y16 stream delivered as flat bytes (V4L2)")
    parser.add_argument("--thermal-rate", type=float, default=None,
                        help="frame rate of a --thermal folder [1/s] (default camera.processing_fps)")
    parser.add_argument("--thermal-camera", type=Path, default=None,
                        help="thermal camera model JSON (as thermal_camera.json of a run folder; default H20T 640x512)")
    parser.add_argument("--thermal-rig", type=Path, default=None,
                        help="thermal-to-RGB mounting JSON (as thermal_rig.json of a run folder; default H20T)")
    parser.add_argument("--max-thermal-skew-s", type=float, default=0.1,
                        help="with mission.camera = 'both': pair a thermal frame with an RGB frame only within this [s]")
    parser.add_argument("--headless", action="store_true", help="log lines instead of the live dashboard")
    parser.add_argument("--out", type=Path, help="run folder (default: <output.runs_dir>/<utc>-<name>)")
    parser.add_argument("--detector", choices=("unet", "yolo", "edge"), help="detector (default: the mission's)")
    parser.add_argument("--no-frames", action="store_true", help="do not record the processed frames")


def thermal_options(args: argparse.Namespace, camera_mode: str):
    """Check the camera options against ``mission.camera`` before anything is opened; returns
    (thermal camera model, rig) when the mission uses the thermal camera, else (None, None)."""
    from inspector.errors import ConfigError

    wanted = camera_mode in ("both", "thermal")
    if args.thermal is not None and not wanted:
        raise ConfigError(f"--thermal {args.thermal!r}: mission.camera = {camera_mode!r} uses no thermal camera "
                          f"(set mission.camera = 'both' or 'thermal')")
    if args.camera is None and not (camera_mode == "thermal" and args.thermal is not None):
        raise ConfigError("--camera is required (a cv2 video URL / device index, or 'sim'); only a "
                          "mission.camera = 'thermal' mission with --thermal flies without it")
    if args.camera == "sim" and args.thermal is not None:
        raise ConfigError(f"--thermal {args.thermal!r} with --camera sim: the sim camera renders the thermal camera "
                          f"itself")
    if wanted and args.camera != "sim" and args.thermal is None:
        raise ConfigError(f"mission.camera = {camera_mode!r}: give the radiometric stream with --thermal URL|DIR "
                          f"(or fly with --camera sim)")
    if not args.max_thermal_skew_s > 0:
        raise ConfigError(f"--max-thermal-skew-s {args.max_thermal_skew_s!r} must be > 0")
    if not wanted:
        return None, None
    from inspector.camera import CameraModel
    from inspector.thermal import ThermalRig, h20t_rig, h20t_thermal_640

    tcam = CameraModel.load(args.thermal_camera) if args.thermal_camera is not None else h20t_thermal_640()
    rig = ThermalRig.load(args.thermal_rig) if args.thermal_rig is not None else h20t_rig()
    return tcam, rig


def thermal_size(text: str | None) -> tuple[int, int] | None:
    """``--thermal-size WxH`` -> (H, W)."""
    from inspector.errors import ConfigError

    if text is None:
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--thermal-size {text!r}: expected WxH, e.g. 640x512") from None
    if w <= 0 or h <= 0:
        raise ConfigError(f"--thermal-size {text!r}: width and height must be > 0")
    return h, w


def open_thermal_camera(args: argparse.Namespace, camera_mode: str, rgb_source, palette: str, rate_hz: float):
    """The camera source of a thermal mission on a vehicle: the RGB stream paired with the
    radiometric one ("both"), or the radiometric stream alone as the camera ("thermal")."""
    from inspector.frames import FolderRadiometricSource, OpenCvRadiometricSource, PairedSource, ThermalPrimarySource

    th = Path(args.thermal)
    if th.is_dir():
        thermal = FolderRadiometricSource(th, args.thermal_rate or rate_hz)
    else:
        thermal = OpenCvRadiometricSource(args.thermal, thermal_size(args.thermal_size))
    if camera_mode == "thermal":
        return ThermalPrimarySource(thermal, palette)
    return PairedSource(rgb_source, thermal, args.max_thermal_skew_s)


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
    camera_mode = getattr(cfg.mission, "camera", "rgb")
    thermal_cam, rig = thermal_options(args, camera_mode)
    plant = load_plant(cfg.mission.plant)
    # a thermal-primary mission detects, localizes and patches on the thermal camera alone
    cam = thermal_cam if camera_mode == "thermal" else cfg.camera.camera_model()
    world = None
    if args.camera == "sim":
        from sitl.compose import make_world  # the sim camera is the only sitl piece fly composes

        world = make_world(plant, cfg)
        plant = world.model
    plan = planner_from_mission(cfg, plant).plan(cfg.mission.time)
    if not plan.ok:
        raise PlanningError(plan.refusal_message())
    detector, method, note = mission_detector(cfg, args.detector, cam, plant, plan,
                                              camera="thermal" if camera_mode == "thermal" else "rgb")
    if note:
        log.warning(note)
    run_dir = new_run_dir(cfg.output.runs_dir, cfg.name, args.out)
    states = None
    if args.camera == "sim":
        from sitl.camera import MavlinkStateSource
        from sitl.compose import make_sim_camera, make_thermal_world

        states = MavlinkStateSource(args.pose_link, args.pose_sysid)
        states.fixed_pitch_deg = plan.rows[0].gimbal_pitch_deg  # used only if the vehicle has no gimbal
        tworld = make_thermal_world(world, cfg, [rp.row for rp in plan.rows]) if thermal_cam is not None else None
        camera = make_sim_camera(world, cfg.camera.camera_model(), states, cfg, cfg.camera.processing_fps,
                                 tworld, rig, thermal_cam, "thermal" if camera_mode == "thermal" else "rgb")
        (run_dir / "truth").mkdir(exist_ok=True)
        world.save_offset(run_dir / "truth" / "offset.json")
        if tworld is not None:
            from sitl.render_thermal import write_thermal_truth

            write_thermal_truth(tworld, run_dir / "truth", rig)
    elif thermal_cam is not None:
        rgb = OpenCvSource(args.camera) if camera_mode == "both" else None
        camera = open_thermal_camera(args, camera_mode, rgb, cfg.thermal.palette, cfg.camera.processing_fps)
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

    from inspector.thermal import camera_mount, patch_rig

    mr = MissionRun(cfg, plant, plan, cam, detector, method, camera, run_dir, headless=args.headless,
                    truth_probe=truth_probe, record_frames=not args.no_frames, notes=[note] if note else [],
                    thermal_rig=patch_rig(camera_mode, rig), thermal_cam=thermal_cam,
                    camera_mount=camera_mount(camera_mode, rig))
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

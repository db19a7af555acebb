"""Composition of the simulated mission: the world, the simulator process and the sim camera.

`inspector sim` (inspector/commands/sim.py) is the only place the application composes
`sitl/`. `SimSession` owns

- the `World`: the mission's plant is the TRUTH; the app gets `world.model`, the truth with an
  H-Alt-like rigid offset and per-bench jitter drawn from [sim.model_offset] and the seed;
- the embedded simulator process (``python -m sitl.vehicle``) with home at the plan's home,
  wind, GNSS errors and the scheduled or on-demand faults (UDP control channel);
- the truth-channel receiver and the `SimCamera` rendering the truth from the true pose;
- with ``mission.camera = "both"`` (`thermal_rows` given) the thermal world (`make_thermal_world`:
  default weather, one seeded defect of every kind in the inspected rows) and its renderer, so
  the camera delivers the H20T's radiometric frame with every RGB frame (docs/thermal.md).

Fault specs for `inspector sim --fault` use the simulator grammar (sitl/faults.py) plus two
application-side kinds, and their time is counted from the START OF THE FIRST ROW INSPECTION
(so a fault always hits the closed loop, whatever the take-off and transit took):

    gnss_off[:S]@T gnss_jump:M@T link_loss:S@T camera_stall:S@T gust:V@T battery_low@T
    vision_loss:S@T   the camera sees nothing usable for S seconds (lens covered)
    app_stall:S@T     the application's event loop blocks for S seconds
"""

from __future__ import annotations

import math
import os
import re
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from inspector.errors import SimulatorError
from inspector.plant import Plant

from sitl.camera import SimCamera, SimCameraParams, TruthStateSource
from sitl.world import Appearance, Lighting, World, random_model_offset

REPO_ROOT = Path(__file__).resolve().parents[1]
APP_FAULTS = ("vision_loss", "app_stall")
_RE = re.compile(r"^\s*([a-z_]+)(?::([^@\s]+))?@([0-9.]+)\s*$")


@dataclass(frozen=True, slots=True)
class MissionFault:
    """A fault of `inspector sim --fault`: kind, value and time after the first row started [s]."""

    kind: str
    value: float
    t_after_row_s: float
    spec: str

    @property
    def app_side(self) -> bool:
        return self.kind in APP_FAULTS

    def sim_line(self) -> str:
        """The control-channel line applying it now (simulator faults)."""
        return self.kind if math.isnan(self.value) else f"{self.kind}:{self.value:g}"


def parse_mission_fault(spec: str) -> MissionFault:
    """Parse KIND[:VALUE]@T (T after the start of the first row inspection)."""
    from sitl.faults import FAULT_KINDS, parse_fault

    m = _RE.match(spec)
    if not m:
        raise SimulatorError(f"--fault {spec!r}: expected KIND[:VALUE]@T_S (T_S after the first row starts), "
                             f"e.g. 'gnss_jump:5@10'")
    kind, val, t = m.groups()
    if kind in APP_FAULTS:
        if val is None:
            raise SimulatorError(f"--fault {spec!r}: {kind} needs a duration in seconds, e.g. {kind}:2@10")
        try:
            v = float(val)
        except ValueError:
            raise SimulatorError(f"--fault {spec!r}: {val!r} is not a number of seconds") from None
        if not (0 < v <= 120):
            raise SimulatorError(f"--fault {spec!r}: duration must be in (0, 120] s")
        return MissionFault(kind, v, float(t), spec)
    if kind not in FAULT_KINDS:
        raise SimulatorError(f"--fault {spec!r}: unknown kind {kind!r}; known: "
                             f"{', '.join(list(FAULT_KINDS) + list(APP_FAULTS))}")
    f = parse_fault(spec)  # validates value and time with the simulator's own grammar
    return MissionFault(f.kind, math.nan if val is None else f.value, float(f.t_s), spec)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_world(truth: Plant, cfg) -> World:
    """The synthetic world of a mission: seeded H-Alt-like model error from [sim.model_offset]."""
    mo = cfg.sim.model_offset
    rng = np.random.default_rng([cfg.sim.seed, 0x0FF5E7])
    off = random_model_offset(truth, rng, horizontal_range_m=(mo.offset_m, mo.offset_m), max_yaw_deg=abs(mo.yaw_deg),
                              height_range_m=(abs(mo.height_m), abs(mo.height_m)), bench_jitter_sigma_m=mo.bench_jitter_m)
    return World(truth, Appearance(ground_seed=cfg.sim.seed, texture_seed=cfg.sim.seed), sim_lighting(truth, cfg), off)


def sim_lighting(truth: Plant, cfg) -> Lighting:
    """Sun from the mission time ("sun"), or overcast (no direct sun, no glare)."""
    r = cfg.sim.render
    if r.lighting == "overcast":
        return Lighting(ambient=0.9, sun_strength=0.1, glare_strength=0.0)
    from inspector.mission.sun import sun_position

    i = truth.info
    s = sun_position(i.origin_lon_deg, i.origin_lat_deg, cfg.mission.time, i.origin_h_m)
    if s.elevation_deg <= 2.0:
        return Lighting(ambient=0.7, sun_strength=0.05, glare_strength=0.0)
    return Lighting(sun_dir_enu=tuple(float(v) for v in s.direction_enu))


def make_thermal_world(world: World, cfg, rows, defects_per_kind: int = 1):
    """The thermal world of a simulated thermal mission: `sitl.thermal.ThermalConditions` defaults
    (25 degC, 2 m/s wind, 850 W/m² beam), the mission's sun, and `defects_per_kind` seeded defects of
    every kind on the inspected `rows` (off the bench-end columns), drawn from ``sim.seed``."""
    from sitl.thermal import ThermalConditions, ThermalWorld

    return ThermalWorld.create(world, ThermalConditions(), seed=cfg.sim.seed, defects_per_kind=defects_per_kind,
                               defect_rows=list(rows))


def make_sim_camera(world: World, cam, states, cfg, rate_hz: float, tworld=None, rig=None, thermal_cam=None,
                    primary: str = "rgb") -> SimCamera:
    """The simulated camera of a mission (`inspector sim` and `inspector fly --camera sim`): the
    world's TRUE plant from the poses of `states`, rendered as ``[sim.render]`` says; with a thermal
    world (`tworld`, `rig`, `thermal_cam`) also the radiometric frame of every trigger, or (primary
    "thermal") only the thermal camera, its 8-bit view in ``[thermal] palette`` as the image."""
    r = cfg.sim.render
    thermal = None
    if tworld is not None:
        from sitl.render_thermal import ThermalRenderer

        thermal = ThermalRenderer(tworld, thermal_cam, seed=cfg.sim.seed)
    return SimCamera(world, thermal_cam if primary == "thermal" else cam, states,
                     SimCameraParams(rate_hz=float(rate_hz), exposure_ev=r.exposure_ev, motion_blur=r.motion_blur,
                                     noise=r.noise_sigma > 0),
                     seed=cfg.sim.seed, thermal_renderer=thermal, rig=rig, primary=primary,
                     palette=cfg.thermal.palette)


def sim_thermal_camera(world: World, cfg, rows):
    """(thermal world, rig, thermal camera) of a simulated ``mission.camera = "both"`` or
    ``"thermal"`` mission: `make_thermal_world` on `rows`, the H20T rig and 640x512 camera."""
    from inspector.thermal import h20t_rig, h20t_thermal_640

    return make_thermal_world(world, cfg, rows), h20t_rig(), h20t_thermal_640()


class SimSession:
    """The simulator process + truth receiver + camera of one `inspector sim` run.

    Parameters
    ----------
    world : the synthetic world
    cam : camera model of the rendered frames
    home_enu_m : take-off point in the plant frame (the plan's home) [m]
    cfg : MissionConfig ([sim] and [camera])
    log_path : simulator stdout/stderr go here
    rtl_alt_m : the vehicle's RTL return height above home [m]
    camera_rate_hz : render rate (default: the processing rate, frames beyond it are never used)
    thermal_rows : rows carrying seeded thermal defects; given (``mission.camera = "both"`` or
        ``"thermal"``), the camera also renders the radiometric thermal frame of every RGB frame
        (`tworld`, `rig`, `thermal_cam`); None: RGB only
    primary : "rgb", or "thermal" (``mission.camera = "thermal"``: the camera renders only the
        thermal camera, its 8-bit view is the frame image; `sitl.camera.SimCamera`)
    """

    def __init__(self, world: World, cam, home_enu_m: np.ndarray, cfg, log_path: Path, rtl_alt_m: float,
                 camera_rate_hz: float | None = None, sim_faults: tuple[str, ...] = (),
                 thermal_rows=None, primary: str = "rgb") -> None:
        if primary == "thermal" and thermal_rows is None:
            raise SimulatorError("a thermal-primary session needs its thermal world (thermal_rows)")
        self.primary = primary
        self.world, self.cam, self.cfg = world, cam, cfg
        lon, lat, h = world.truth.frame.to_geodetic(np.asarray(home_enu_m, float))
        self.home = (float(lat), float(lon), float(h))
        self.port = free_udp_port()
        self.control_port = free_udp_port()
        self.url = f"udpin://0.0.0.0:{self.port}"
        self.log_path = Path(log_path)
        self.rtl_alt_m = rtl_alt_m
        self.camera_rate_hz = camera_rate_hz or float(cfg.camera.processing_fps)
        self.sim_faults = sim_faults
        self.proc: subprocess.Popen | None = None
        self.states: TruthStateSource | None = None
        self.camera: SimCamera | None = None
        self._log = None
        self.tworld = self.rig = self.thermal_cam = None
        if thermal_rows is not None:
            self.tworld, self.rig, self.thermal_cam = sim_thermal_camera(world, cfg, thermal_rows)

    def write_thermal_truth(self, folder: Path) -> None:
        """truth/defects.csv and truth/thermal_conditions.json of the thermal world (no-op without one)."""
        if self.tworld is not None:
            from sitl.render_thermal import write_thermal_truth

            write_thermal_truth(self.tworld, folder, self.rig)

    def start(self, timeout_s: float = 30.0) -> None:
        s = self.cfg.sim
        self.states = TruthStateSource(0)
        to = math.radians((s.wind_from_deg + 180.0) % 360.0)  # air moving towards
        wn, we = s.wind_m_s * math.cos(to), s.wind_m_s * math.sin(to)
        cmd = [sys.executable, "-m", "sitl.vehicle", "--home", ",".join(f"{v:.9f}" for v in self.home),
               "--connect", f"127.0.0.1:{self.port}", "--truth-port", str(self.states.port),
               "--control-port", str(self.control_port), "--seed", str(s.seed), "--wind", f"{wn:.3f},{we:.3f}",
               "--turbulence", f"{s.gust_m_s:.3f}", "--gnss-noise", f"{s.gnss_noise_m:.3f}",
               "--gnss-bias", f"{s.gnss_bias_m:.3f}", "--param", f"RTL_RETURN_ALT={self.rtl_alt_m:.1f}",
               "--param", f"RTL_DESCEND_ALT={self.rtl_alt_m:.1f}",
               "--stats-file", str(self.log_path.with_suffix(".json"))]
        for f in self.sim_faults:
            cmd += ["--fault", f]
        self._log = open(self.log_path, "w")
        env = dict(os.environ)
        env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        self.proc = subprocess.Popen(cmd, cwd=REPO_ROOT, stdout=self._log, stderr=subprocess.STDOUT, env=env)
        t0 = time.monotonic()
        while "ready" not in self.log_path.read_text():
            if self.proc.poll() is not None:
                raise SimulatorError(f"simulator exited with {self.proc.returncode}: "
                                     f"{self.log_path.read_text()[-800:]}")
            if time.monotonic() - t0 > timeout_s:
                self.stop()
                raise SimulatorError(f"simulator not ready within {timeout_s:.0f} s (log {self.log_path})")
            time.sleep(0.1)
        self.camera = make_sim_camera(self.world, self.cam, self.states, self.cfg, self.camera_rate_hz,
                                      self.tworld, self.rig, self.thermal_cam, self.primary)
        self.camera.start()

    def send_fault(self, line: str, timeout_s: float = 2.0) -> str:
        """Apply a simulator fault now over the control channel; returns the simulator's reply."""
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(timeout_s)
            s.sendto(line.encode(), ("127.0.0.1", self.control_port))
            try:
                return s.recv(1024).decode()
            except socket.timeout:
                return "no reply"

    def true_camera_model_m(self) -> np.ndarray | None:
        """True camera position in the MODEL frame (metrics and recorder only)."""
        if self.states is None:
            return None
        st = self.states.latest()
        if st is None:
            return None
        p = np.asarray(self.world.truth.frame.to_enu(st.lon_deg, st.lat_deg, st.alt_m), float).reshape(3)
        if self.primary == "thermal":  # the camera the mission flies is the thermal one, beside the gimbal's
            from inspector.camera import camera_rotation_from_gimbal
            from inspector.types import Pose

            r = camera_rotation_from_gimbal(st.gimbal_yaw_deg, st.gimbal_pitch_deg, st.gimbal_roll_deg)
            p = self.rig.thermal_pose(Pose(r, p)).position_m
        return self.world.offset.apply(p)

    def stop(self) -> None:
        if self.camera is not None:
            self.camera.stop()
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        if self.states is not None:
            self.states.close()
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> "SimSession":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

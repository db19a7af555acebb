"""Embedded PX4-compatible vehicle simulator process.

    python -m sitl.vehicle --home 49.1,16.6,250 [--connect 127.0.0.1:14540] [--speed 1]
    python -m sitl.vehicle --mission missions/ppa1.toml --fault gnss_jump:5@40

MAVSDK connects with ``udpin://0.0.0.0:14540`` exactly as to PX4 SITL. True state goes to
the truth side channel (``--truth-port``, see sitl/truth_channel.py); run-time faults
come through MAV_CMD_INJECT_FAILURE (PX4's ``failure`` command, needs SYS_FAILURE_EN=1)
or as text lines of the fault grammar (sitl/faults.py) on ``--control-port`` (UDP).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import socket
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from inspector.errors import InspectorError, SimulatorError
from inspector.geo import LocalFrame
from inspector.types import quat_wxyz_from_matrix
from sitl.autopilot import Autopilot, LANDED_ON_GROUND
from sitl.dynamics import WindModel
from sitl.faults import Fault, FaultSchedule, parse_fault
from sitl.sensors import GnssModel
from sitl.truth_channel import DEFAULT_TRUTH_PORT, TruthPublisher, TruthState


@dataclass(frozen=True, slots=True)
class SimConfig:
    """Everything the simulator process needs (from the command line)."""

    home_lat_deg: float
    home_lon_deg: float
    home_alt_m: float
    connect: str = "127.0.0.1:14540"
    sysid: int = 1
    speed: float = 1.0
    rate_hz: float = 100.0
    truth_ports: tuple[int, ...] = (DEFAULT_TRUTH_PORT,)
    control_port: int = 0
    faults: tuple[Fault, ...] = ()
    seed: int = 0
    wind_ned_m_s: tuple[float, float] = (0.0, 0.0)
    turbulence_m_s: float = 0.0
    gnss_noise_m: float = 0.3
    gnss_bias_m: float = 0.8
    duration_s: float = math.inf
    params: tuple[tuple[str, float], ...] = ()
    stats_file: str | None = None
    gnss_dropout_per_s: float = 0.0


def parse_home(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        lat, lon, alt = (float(x) for x in parts)
    except ValueError:
        raise SimulatorError(f"--home {text!r}: expected LAT,LON,ALT in degrees, degrees, metres") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and math.isfinite(alt)):
        raise SimulatorError(f"--home {text!r}: latitude/longitude out of range")
    return lat, lon, alt


def home_from_mission(path: Path) -> tuple[float, float, float]:
    """Home at the origin of the mission's plant ([mission] plant, relative to the file)."""
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SimulatorError(f"--mission {path}: file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise SimulatorError(f"--mission {path}: not valid TOML: {exc}") from None
    plant_rel = doc.get("mission", {}).get("plant") if isinstance(doc.get("mission"), dict) else None
    if not isinstance(plant_rel, str):
        raise SimulatorError(f"--mission {path}: mission.plant (path of the plant GeoJSON) is missing; "
                             f"give --home LAT,LON,ALT instead")
    from inspector.plant import load_plant
    plant = load_plant((path.parent / plant_rel))
    f = plant.frame
    return f.origin_lat_deg, f.origin_lon_deg, f.origin_h_m


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sitl.vehicle", description=__doc__.split("\n\n")[0])
    p.add_argument("--home", help="home LAT,LON,ALT (deg, deg, m ellipsoidal)")
    p.add_argument("--mission", type=Path, help="mission TOML: home at its plant origin")
    p.add_argument("--connect", default="127.0.0.1:14540", help="HOST:PORT MAVSDK listens on")
    p.add_argument("--sysid", type=int, default=1, help="MAVLink system id (PX4 instance N: N+1)")
    p.add_argument("--speed", type=float, default=1.0, help="simulated seconds per wall second")
    p.add_argument("--rate-hz", type=float, default=100.0, help="physics rate (>= 100)")
    p.add_argument("--truth-port", type=int, action="append", help=f"truth UDP port (default {DEFAULT_TRUTH_PORT}; 0 = none)")
    p.add_argument("--control-port", type=int, default=0, help="UDP port for run-time fault lines (0 = off)")
    p.add_argument("--fault", action="append", default=[], help="KIND[:VALUE]@T_S, see sitl/faults.py")
    p.add_argument("--param", action="append", default=[], help="NAME=VALUE initial PX4 parameter")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--wind", default="0,0", help="mean wind N,E [m/s] (air moving towards)")
    p.add_argument("--turbulence", type=float, default=0.0, help="turbulence sigma [m/s]")
    p.add_argument("--gnss-noise", type=float, default=0.3, help="GNSS white noise [m]")
    p.add_argument("--gnss-bias", type=float, default=0.8, help="GNSS bias random walk sigma [m]")
    p.add_argument("--gnss-dropout-rate", type=float, default=0.0,
                   help="spontaneous GNSS dropouts per second (each 0.5-2 s)")
    p.add_argument("--duration", type=float, default=math.inf, help="stop after this simulated time [s]")
    p.add_argument("--stats-file", help="write run statistics (JSON) here on exit")
    return p


def config_from_args(args: argparse.Namespace) -> SimConfig:
    if args.home:
        home = parse_home(args.home)
    elif args.mission:
        home = home_from_mission(args.mission)
    else:
        raise SimulatorError("give --home LAT,LON,ALT or --mission MISSION.toml")
    if not 0.01 <= args.speed <= 100:
        raise SimulatorError(f"--speed {args.speed}: must be within 0.01..100")
    if not 100 <= args.rate_hz <= 2000:
        raise SimulatorError(f"--rate-hz {args.rate_hz}: must be within 100..2000")
    if ":" not in args.connect:
        raise SimulatorError(f"--connect {args.connect!r}: expected HOST:PORT")
    host, port = args.connect.rsplit(":", 1)
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise SimulatorError(f"--connect {args.connect!r}: bad port")
    if not 1 <= args.sysid <= 255:
        raise SimulatorError(f"--sysid {args.sysid}: must be 1..255")
    for name in ("turbulence", "gnss_noise", "gnss_bias", "gnss_dropout_rate"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v >= 0):
            raise SimulatorError(f"--{name.replace('_', '-')} {v}: must be a finite number >= 0")
    try:
        wn, we = (float(x) for x in args.wind.split(","))
    except ValueError:
        raise SimulatorError(f"--wind {args.wind!r}: expected N,E in m/s") from None
    params = []
    for item in args.param:
        name, _, val = item.partition("=")
        try:
            params.append((name.strip(), float(val)))
        except ValueError:
            raise SimulatorError(f"--param {item!r}: expected NAME=NUMBER") from None
    from sitl.autopilot import PX4_PARAMS
    for name, _ in params:
        if name not in PX4_PARAMS:
            raise SimulatorError(f"--param {name!r}: unknown parameter; known: {', '.join(PX4_PARAMS)}")
    ports = tuple(p for p in (args.truth_port or [DEFAULT_TRUTH_PORT]) if p)
    return SimConfig(home[0], home[1], home[2], args.connect, args.sysid, args.speed, args.rate_hz,
                     ports, args.control_port, tuple(parse_fault(f) for f in args.fault), args.seed,
                     (wn, we), args.turbulence, args.gnss_noise, args.gnss_bias, args.duration,
                     tuple(params), args.stats_file, args.gnss_dropout_rate)


class Simulator:
    """The simulator: autopilot + MAVLink link + truth channel + faults, paced in real time."""

    def __init__(self, cfg: SimConfig) -> None:
        from sitl.mavlink_px4 import Px4Link
        self.cfg = cfg
        wind = WindModel((cfg.wind_ned_m_s[0], cfg.wind_ned_m_s[1], 0.0), cfg.turbulence_m_s, seed=cfg.seed + 7)
        gnss = GnssModel(noise_m=cfg.gnss_noise_m, bias_sigma_m=cfg.gnss_bias_m,
                         dropout_per_s=cfg.gnss_dropout_per_s, seed=cfg.seed + 1)
        self.ap = Autopilot(gnss=gnss, wind=wind, seed=cfg.seed)
        for name, val in cfg.params:
            self.ap.set_param(name, val)
        self.frame = LocalFrame(cfg.home_lon_deg, cfg.home_lat_deg, cfg.home_alt_m)
        self.link = Px4Link(self.ap, self.frame, cfg.connect, cfg.sysid)
        self.truth = TruthPublisher(cfg.truth_ports)
        self.schedule = FaultSchedule(list(cfg.faults))
        self.camera_stall_until_s = -1.0
        self.applied: list[dict] = []
        self._ctl = None
        if cfg.control_port:
            self._ctl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._ctl.bind(("127.0.0.1", cfg.control_port))
            self._ctl.setblocking(False)
        self._seq = 0
        self._stop = False
        self.wall_busy_s = 0.0

    def apply(self, f: Fault) -> None:
        ap, t = self.ap, self.ap.t_s
        if f.kind == "gnss_off":
            ap.gnss.set_off(t, f.value)
        elif f.kind == "gnss_on":
            ap.gnss.set_on()
        elif f.kind == "gnss_jump":
            ap.gnss.add_jump(f.value)
        elif f.kind == "link_loss":
            self.link.link_down_until_s = t + f.value
        elif f.kind == "camera_stall":
            self.camera_stall_until_s = t + f.value
        elif f.kind == "gust":
            ap.vehicle.wind.add_gust(t, 5.0, f.value)
        elif f.kind == "battery_low":
            ap.battery_low(f.value)
        self.applied.append({"t_s": round(t, 3), "fault": f.describe()})
        ap.events.append(f"SIM fault {f.kind}:{f.value:g}")

    def _poll_control(self) -> None:
        if self._ctl is None:
            return
        while True:
            try:
                data, addr = self._ctl.recvfrom(1024)
            except (BlockingIOError, OSError):
                return
            try:
                f = parse_fault(data.decode(errors="replace").strip(), require_time=False)
                if f.t_s is None:
                    self.apply(f)
                else:
                    self.schedule.add(f)
                reply = b"ok " + f.describe().encode()
            except InspectorError as exc:
                reply = b"error " + str(exc).encode()
            try:
                self._ctl.sendto(reply, addr)
            except OSError:
                pass

    def truth_state(self) -> TruthState:
        ap = self.ap
        st = ap.true_state
        n, e, d = st.position_m
        enu = np.array([e, n, -d])
        lon, lat, h = self.frame.to_geodetic(enu)
        roll, pitch, yaw = ap.euler_rad()
        r_ned = ap.vehicle.attitude()
        swap = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
        q = quat_wxyz_from_matrix(swap @ r_ned)
        g = ap.gimbal
        self._seq += 1
        return TruthState(self._seq, ap.t_s, self.cfg.home_lat_deg, self.cfg.home_lon_deg, self.cfg.home_alt_m,
                          float(lat), float(lon), float(h), enu, np.array([st.velocity_m_s[1], st.velocity_m_s[0],
                                                                           -st.velocity_m_s[2]]),
                          np.asarray(q, float), math.degrees(roll), math.degrees(pitch), math.degrees(yaw) % 360.0,
                          0.0, g.pitch_deg, (math.degrees(yaw) + g.yaw_rel_deg) % 360.0, ap.armed,
                          ap.landed_state == LANDED_ON_GROUND, ap.t_s < self.camera_stall_until_s,
                          ap.global_ok)

    def stop(self, *_args) -> None:
        self._stop = True

    def run(self) -> dict:
        cfg = self.cfg
        dt = 1.0 / cfg.rate_hz
        wall0 = time.monotonic()
        t_sim0 = self.ap.t_s
        steps = 0
        while not self._stop and self.ap.t_s < cfg.duration_s:
            w = time.monotonic()
            self.link.poll()
            self._poll_control()
            for f in self.schedule.due(self.ap.t_s):
                self.apply(f)
            self.ap.step(dt)
            self.truth.publish(self.truth_state())
            self.link.send_due()
            steps += 1
            now = time.monotonic()
            self.wall_busy_s += now - w
            target = wall0 + (self.ap.t_s - t_sim0) / cfg.speed
            if target > now:
                time.sleep(target - now)
            elif now - target > 1.0:
                wall0 += now - target - 1.0   # fell far behind: do not try to catch up forever
        wall = time.monotonic() - wall0
        sim = self.ap.t_s - t_sim0
        stats = {"sim_s": round(sim, 3), "wall_s": round(time.monotonic() - wall0, 3), "steps": steps,
                 "rate_hz": cfg.rate_hz, "speed": cfg.speed,
                 "real_time_factor_capacity": round(sim / self.wall_busy_s, 2) if self.wall_busy_s else None,
                 "msgs_sent": {str(k): v for k, v in self.link.n_sent.items()},
                 "msgs_received": self.link.n_received, "faults": self.applied, "wall_total_s": round(wall, 3)}
        return stats

    def close(self) -> None:
        self.link.close()
        self.truth.close()
        if self._ctl:
            self._ctl.close()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cfg = config_from_args(args)
        sim = Simulator(cfg)
    except InspectorError as exc:
        print(f"sitl.vehicle: error: {exc}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, sim.stop)
    signal.signal(signal.SIGINT, sim.stop)
    print(f"sitl.vehicle: ready, home {cfg.home_lat_deg:.7f},{cfg.home_lon_deg:.7f},{cfg.home_alt_m:.2f} "
          f"-> {cfg.connect} sysid {cfg.sysid}, truth {list(cfg.truth_ports)}", flush=True)
    try:
        stats = sim.run()
    finally:
        sim.close()
    if cfg.stats_file:
        Path(cfg.stats_file).write_text(json.dumps(stats, indent=1))
    print("sitl.vehicle: " + json.dumps({k: stats[k] for k in ("sim_s", "wall_s", "real_time_factor_capacity")}),
          flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

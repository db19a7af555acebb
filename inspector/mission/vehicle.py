"""The MAVSDK edge: the only module of the application that imports `mavsdk` (4.x native binding).

    async with connected("udpin://0.0.0.0:14540", timeout_s=30) as v:
        await v.wait_ready(60)
        await v.arm(); await v.takeoff(10.0)
        await v.start_offboard(first_setpoint)        # a setpoint is streamed before start()
        await v.set_position_velocity_ned(sp)          # position + velocity feed-forward
        await v.hold() / v.land() / v.return_to_launch()

Telemetry arrives through one subscription per stream (started once in `connected`), each
feeding the `LatestTelemetry` holder with the value and the monotonic time it arrived, so the
controller can read the newest state without awaiting and can tell how old every stream is
(link loss = everything old). Every call into MAVSDK is bounded by a timeout and failures are
`VehicleError`s naming the operation and MAVSDK's result.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import AsyncIterator

from inspector.errors import VehicleError

try:  # the import is the only place mavsdk enters the application
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.gimbal import GimbalAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.param import ParamAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.gimbal import ControlMode, GimbalMode, SendMode
    from mavsdk.plugins.offboard import PositionNedYaw, VelocityNedYaw
except ImportError as _e:  # pragma: no cover - mavsdk is a hard dependency
    raise VehicleError(f"mavsdk (>= 4.1, < 5) is required for flying: {_e}") from None


_MAVSDK_LOG = logging.getLogger("mavsdk")
log = logging.getLogger("inspector.vehicle")


def _mavsdk_log_to_python(level, message: str, file: str | None, line: int) -> bool:
    """MAVSDK's native log lines into Python logging (logger "mavsdk"), so they go through the one
    RichHandler above the dashboard instead of being printed raw by the C++ core. Its INFO chatter
    (connection and parameter bookkeeping) is logged at DEBUG (`-v` shows it)."""
    py_level = {0: logging.DEBUG, 1: logging.DEBUG, 2: logging.WARNING, 3: logging.ERROR}.get(int(level), logging.INFO)
    _MAVSDK_LOG.log(py_level, "%s", message.rstrip())
    return True  # handled: MAVSDK does not print it itself


def route_mavsdk_logs() -> None:
    """Subscribe `_mavsdk_log_to_python` to MAVSDK's log (idempotent; the binding keeps one callback)."""
    try:
        from mavsdk.logging import log_subscribe
    except ImportError:  # an older binding without the log API prints as before
        return
    log_subscribe(_mavsdk_log_to_python)


class VehicleNotFound(VehicleError):
    """No autopilot answered on the URL within the timeout."""


class VehicleNotReady(VehicleError):
    """Health gates (global position, home, armable) not met within the timeout."""


class VehicleCommandError(VehicleError):
    """An action/offboard/gimbal command failed or timed out."""


@dataclass(slots=True)
class LatestTelemetry:
    """Newest value of every telemetry stream and its monotonic arrival time [s] (NaN = never).

    Single writer per field (one subscription task each); readers take what is there.
    """

    lat_deg: float = math.nan
    lon_deg: float = math.nan
    abs_alt_m: float = math.nan  # AMSL as MAVSDK reports it
    rel_alt_m: float = math.nan
    vn_m_s: float = math.nan
    ve_m_s: float = math.nan
    vd_m_s: float = math.nan
    roll_deg: float = math.nan
    pitch_deg: float = math.nan
    yaw_deg: float = math.nan
    gimbal_roll_deg: float = math.nan
    gimbal_pitch_deg: float = math.nan
    gimbal_yaw_deg: float = math.nan
    flight_mode: str = "-"
    armed: bool = False
    in_air: bool = False
    battery_pct: float = math.nan
    gnss_ok: bool = False
    home_ok: bool = False
    armable: bool = False
    home_lat_deg: float = math.nan
    home_lon_deg: float = math.nan
    home_abs_alt_m: float = math.nan
    t_position_s: float = math.nan
    t_velocity_s: float = math.nan
    t_attitude_s: float = math.nan
    t_gimbal_s: float = math.nan
    t_health_s: float = math.nan
    t_any_s: float = math.nan
    n_position: int = 0
    streams: dict = field(default_factory=dict)

    def age_s(self, now_s: float | None = None) -> float:
        """Age of the newest message of any stream [s] (inf before the first)."""
        now = time.monotonic() if now_s is None else now_s
        return math.inf if math.isnan(self.t_any_s) else now - self.t_any_s

    def stamp(self, name: str) -> float:
        t = time.monotonic()
        self.t_any_s = t
        self.streams[name] = self.streams.get(name, 0) + 1
        return t


@dataclass(frozen=True, slots=True)
class NedSetpoint:
    """Position (local NED from home) + velocity feed-forward + yaw, as sent to offboard."""

    north_m: float
    east_m: float
    down_m: float
    yaw_deg: float
    vn_m_s: float = 0.0
    ve_m_s: float = 0.0
    vd_m_s: float = 0.0


class Vehicle:
    """One connected autopilot: commands with timeouts and the telemetry holder.

    Parameters
    ----------
    system : mavsdk.asyncio System from `first_autopilot`
    command_timeout_s : bound on every command round trip [s]
    """

    def __init__(self, system, command_timeout_s: float = 10.0) -> None:
        self.system = system
        self.tel = TelemetryAsync(system)
        self.action = ActionAsync(system)
        self.offboard = OffboardAsync(system)
        self.gimbal = GimbalAsync(system)
        self.param = ParamAsync(system)
        self.command_timeout_s = command_timeout_s
        self.latest = LatestTelemetry()
        self._tasks: list[asyncio.Task] = []
        self._gimbal_id: int | None = None
        self.offboard_active = False
        self.n_setpoints = 0

    # ------------------------------------------------------------------ telemetry
    def start_telemetry(self) -> None:
        """One subscription per stream, each feeding `latest` (idempotent)."""
        if self._tasks:
            return
        L = self.latest

        async def pump(name, gen, apply):
            try:
                async for v in gen:
                    L.stamp(name)
                    apply(v)
            except asyncio.CancelledError:
                raise
            except Exception as e:  # a broken stream shows as an old age; keep others alive
                L.streams[name + "_error"] = f"{type(e).__name__}: {e}"

        def pos(p):
            L.lat_deg, L.lon_deg = p.latitude_deg, p.longitude_deg
            L.abs_alt_m, L.rel_alt_m = p.absolute_altitude_m, p.relative_altitude_m
            L.t_position_s = L.t_any_s
            L.n_position += 1

        def vel(v):
            L.vn_m_s, L.ve_m_s, L.vd_m_s = v.north_m_s, v.east_m_s, v.down_m_s
            L.t_velocity_s = L.t_any_s

        def att(e):
            L.roll_deg, L.pitch_deg, L.yaw_deg = e.roll_deg, e.pitch_deg, e.yaw_deg
            L.t_attitude_s = L.t_any_s

        def gim(a):
            e = a.euler_angle_north
            L.gimbal_roll_deg, L.gimbal_pitch_deg, L.gimbal_yaw_deg = e.roll_deg, e.pitch_deg, e.yaw_deg
            L.t_gimbal_s = L.t_any_s

        def mode(m):
            L.flight_mode = getattr(m, "name", str(m))

        def armed(a):
            L.armed = bool(a)

        def in_air(a):
            L.in_air = bool(a)

        def bat(b):
            pct = float(b.remaining_percent)
            L.battery_pct = pct * 100.0 if pct <= 1.0 else pct  # MAVSDK 1.x fraction, 2.x+ percent

        def health(h):
            L.gnss_ok = bool(h.is_global_position_ok)
            L.home_ok = bool(h.is_home_position_ok)
            L.armable = bool(h.is_armable)
            L.t_health_s = L.t_any_s

        def home(h):
            L.home_lat_deg, L.home_lon_deg, L.home_abs_alt_m = h.latitude_deg, h.longitude_deg, h.absolute_altitude_m

        t = self.tel
        streams = [("position", t.subscribe_position(), pos), ("velocity", t.subscribe_velocity_ned(), vel),
                   ("attitude", t.subscribe_attitude_euler(), att), ("flight_mode", t.subscribe_flight_mode(), mode),
                   ("armed", t.subscribe_armed(), armed), ("in_air", t.subscribe_in_air(), in_air),
                   ("battery", t.subscribe_battery(), bat), ("health", t.subscribe_health(), health),
                   ("home", t.subscribe_home(), home), ("gimbal", self.gimbal.subscribe_attitude(), gim)]
        for name, gen, apply in streams:
            self._tasks.append(asyncio.create_task(pump(name, gen, apply), name=f"tel-{name}"))

    async def stop_telemetry(self) -> None:
        for tk in self._tasks:
            tk.cancel()
        for tk in self._tasks:
            try:
                await asyncio.wait_for(tk, 2.0)
            except (asyncio.CancelledError, asyncio.TimeoutError, Exception):
                pass
        self._tasks = []

    async def wait_ready(self, timeout_s: float) -> None:
        """Wait for global position, home and armable (health gates)."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            L = self.latest
            if L.gnss_ok and L.home_ok and L.armable and L.n_position > 0 and not math.isnan(L.home_lat_deg):
                return
            await asyncio.sleep(0.1)
        L = self.latest
        raise VehicleNotReady(f"vehicle not ready within {timeout_s:.0f} s: global position ok = {L.gnss_ok}, "
                              f"home ok = {L.home_ok} (home received: {not math.isnan(L.home_lat_deg)}), "
                              f"armable = {L.armable}, position messages = {L.n_position}")

    # ------------------------------------------------------------------ commands
    async def _call(self, what: str, coro, timeout_s: float | None = None):
        try:
            return await asyncio.wait_for(coro, timeout_s or self.command_timeout_s)
        except asyncio.TimeoutError:
            raise VehicleCommandError(f"{what}: no answer within {timeout_s or self.command_timeout_s:.0f} s") from None
        except VehicleError:
            raise
        except Exception as e:  # MAVSDK ActionError / OffboardError / GimbalError carry the result
            raise VehicleCommandError(f"{what} failed: {e}") from None

    async def set_param_int(self, name: str, value: int, timeout_s: float = 5.0) -> None:
        """Set an integer autopilot parameter (VehicleCommandError when refused or unanswered)."""
        await self._call(f"set parameter {name} = {value}", self.param.set_param_int(name, int(value)), timeout_s)

    async def get_param_int(self, name: str, timeout_s: float = 5.0) -> int:
        return int(await self._call(f"get parameter {name}", self.param.get_param_int(name), timeout_s))

    async def arm(self) -> None:
        await self._call("arm", self.action.arm())

    async def disarm(self) -> None:
        await self._call("disarm", self.action.disarm())

    async def set_takeoff_altitude(self, alt_m: float) -> None:
        await self._call("set takeoff altitude", self.action.set_takeoff_altitude(float(alt_m)))

    async def takeoff(self, alt_m: float | None = None, wait: bool = True, timeout_s: float = 60.0,
                      stall_s: float = 4.0, set_tries: int = 3) -> float | None:
        """Take off (to `alt_m` above home when given) and wait until in the air near that height.

        The take-off height is a parameter round trip that can go unanswered on a loaded link; it is
        tried `set_tries` times. A vehicle whose climb stops below the target (in the air, >= 1.5 m,
        vertical speed under 0.15 m/s for `stall_s`: its own default take-off height, 2.5 m on PX4,
        when the height was not taken) is not an error: the offboard transit climbs on from there.
        Returns the height where the climb stopped below the target, None when it reached it [m].
        A CI run of the PX4 SITL thermal flight stood at 3.1 m for 60 s and was aborted."""
        if alt_m is not None:
            for k in range(set_tries):
                try:
                    await self.set_takeoff_altitude(alt_m)
                    break
                except VehicleCommandError as e:
                    log.warning("set take-off altitude %.1f m, try %d of %d: %s", alt_m, k + 1, set_tries, e)
        await self._call("takeoff", self.action.takeoff())
        if not wait:
            return None
        target = alt_m if alt_m is not None else 2.5
        t0 = time.monotonic()
        still_since = None
        while time.monotonic() - t0 < timeout_s:
            L = self.latest
            if L.in_air and L.rel_alt_m >= 0.9 * target - 0.3:
                return None
            now = time.monotonic()
            if L.in_air and L.rel_alt_m >= 1.5 and abs(L.vd_m_s) < 0.15:
                still_since = now if still_since is None else still_since
                if now - still_since >= stall_s:
                    return float(L.rel_alt_m)
            else:
                still_since = None
            await asyncio.sleep(0.1)
        raise VehicleCommandError(f"takeoff: {self.latest.rel_alt_m:.1f} m after {timeout_s:.0f} s (target {target:.1f} m)")

    async def hold(self) -> None:
        await self.stop_offboard()
        await self._call("hold", self.action.hold())

    async def land(self) -> None:
        await self.stop_offboard()
        await self._call("land", self.action.land())

    async def return_to_launch(self) -> None:
        await self.stop_offboard()
        await self._call("return to launch", self.action.return_to_launch())

    async def wait_landed(self, timeout_s: float) -> bool:
        """True once on the ground and disarmed (within timeout_s)."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            L = self.latest
            if not L.in_air and not L.armed:
                return True
            await asyncio.sleep(0.2)
        return False

    # ------------------------------------------------------------------ offboard
    @staticmethod
    def _sp(sp: NedSetpoint):
        return (PositionNedYaw(sp.north_m, sp.east_m, sp.down_m, sp.yaw_deg),
                VelocityNedYaw(sp.vn_m_s, sp.ve_m_s, sp.vd_m_s, sp.yaw_deg))

    async def set_position_velocity_ned(self, sp: NedSetpoint, timeout_s: float = 1.0) -> None:
        """Stream one position + velocity feed-forward setpoint (MAVSDK re-sends the last one)."""
        for v in (sp.north_m, sp.east_m, sp.down_m, sp.yaw_deg, sp.vn_m_s, sp.ve_m_s, sp.vd_m_s):
            if not math.isfinite(v):
                raise VehicleCommandError(f"setpoint {sp} is not finite")
        await self._call("offboard setpoint", self.offboard.set_position_velocity_ned(*self._sp(sp)), timeout_s)
        self.n_setpoints += 1

    async def start_offboard(self, initial: NedSetpoint) -> None:
        """Send `initial` first (PX4 refuses offboard without a setpoint), then switch to offboard."""
        await self.set_position_velocity_ned(initial)
        await self._call("offboard start", self.offboard.start())
        self.offboard_active = True

    async def stop_offboard(self) -> None:
        if self.offboard_active:
            self.offboard_active = False
            try:
                await self._call("offboard stop", self.offboard.stop(), 3.0)
            except VehicleCommandError:
                pass  # the following mode command takes over anyway

    # ------------------------------------------------------------------ gimbal
    async def set_gimbal(self, pitch_deg: float, yaw_deg: float = 0.0, timeout_s: float = 3.0) -> None:
        """Gimbal v2: absolute pitch (negative down), yaw relative to the vehicle heading (follow mode)."""
        if self._gimbal_id is None:
            t0 = time.monotonic()
            while True:  # gimbal discovery (GIMBAL_MANAGER_INFORMATION) can take a few seconds
                gl = await self._call("gimbal list", self.gimbal.gimbal_list(), timeout_s)
                if gl.gimbals:
                    break
                if time.monotonic() - t0 > max(timeout_s, 10.0):
                    raise VehicleCommandError("gimbal: the vehicle reports no gimbal (no gimbal manager found)")
                await asyncio.sleep(0.25)
            self._gimbal_id = int(gl.gimbals[0].gimbal_id)
            await self._call("gimbal take control", self.gimbal.take_control(self._gimbal_id, ControlMode.PRIMARY),
                             timeout_s)
        await self._call("gimbal set angles", self.gimbal.set_angles(self._gimbal_id, 0.0, float(pitch_deg),
                                                                     float(yaw_deg), GimbalMode.YAW_FOLLOW,
                                                                     SendMode.ONCE), timeout_s)


@asynccontextmanager
async def connected(url: str, timeout_s: float = 30.0, command_timeout_s: float = 10.0) -> AsyncIterator[Vehicle]:
    """Connect to the first autopilot on `url` (e.g. ``udpin://0.0.0.0:14540``) and start telemetry."""
    route_mavsdk_logs()
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as mavsdk:
        try:
            await asyncio.wait_for(mavsdk.add_any_connection(url), timeout_s)
        except asyncio.TimeoutError:
            raise VehicleNotFound(f"{url}: connection not set up within {timeout_s:.0f} s") from None
        except Exception as e:
            raise VehicleNotFound(f"{url}: cannot open the connection ({e})") from None
        system = await mavsdk.first_autopilot(timeout_s=timeout_s)
        if system is None:
            raise VehicleNotFound(f"no autopilot on {url} within {timeout_s:.0f} s")
        v = Vehicle(system, command_timeout_s)
        v.start_telemetry()
        try:
            yield v
        finally:
            await v.stop_telemetry()

"""Flight tests over MAVSDK/UDP, parametrised over the backend: the embedded simulator
process and real PX4 SITL (../shared/px4-sitl, skipped with the reason when absent).

No mocks: each test starts a process and flies it. PX4 runs real time; the embedded
simulator runs at 2x (its --speed), so waits are expressed in simulated seconds via
`backend.wall()`. Tolerances follow PX4's own MAVSDK integration tests (0.3 m).
"""

from __future__ import annotations

import asyncio
import math
import os
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.failure import FailureAsync  # noqa: E402
from mavsdk.asyncio.plugins.gimbal import GimbalAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402
from mavsdk.plugins.failure import FailureError, FailureType, FailureUnit  # noqa: E402
from mavsdk.plugins.offboard import OffboardError, OffboardResult, PositionNedYaw, VelocityNedYaw  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode  # noqa: E402

from tests.conftest import Backend  # noqa: E402


class Link:
    """MAVSDK plugins of one connected system."""

    def __init__(self, system, backend: Backend) -> None:
        self.b = backend
        self.tel = TelemetryAsync(system)
        self.act = ActionAsync(system)
        self.off = OffboardAsync(system)
        self.par = ParamAsync(system)
        self.gimbal = GimbalAsync(system)
        self.system = system

    async def wait(self, pred, sim_s: float, what: str, interval_s: float = 0.1):
        """Poll the async predicate until true; fail after sim_s simulated seconds."""
        deadline = time.monotonic() + self.b.wall(sim_s) + 2.0
        while time.monotonic() < deadline:
            v = await pred()
            if v:
                return v
            await asyncio.sleep(interval_s)
        raise AssertionError(f"{self.b.name}: timed out after {sim_s} s (sim) waiting for {what}")

    async def ready(self) -> None:
        async def ok():
            h = await self.tel.health()
            return h.is_global_position_ok and h.is_home_position_ok and h.is_armable
        await self.wait(ok, 30, "health ok + home + armable")

    async def ned(self):
        return (await self.tel.position_velocity_ned())

    async def takeoff(self, alt_m: float) -> None:
        await self.act.set_takeoff_altitude(alt_m)
        await self.act.arm()
        await self.act.takeoff()

        async def up():
            return (await self.tel.position()).relative_altitude_m > alt_m - 0.3
        await self.wait(up, 10 + 2.5 * alt_m, f"takeoff to {alt_m} m")

    async def offboard_hold_here(self) -> tuple[float, float, float]:
        pv = await self.ned()
        p = pv.position
        await self.off.set_position_ned(PositionNedYaw(p.north_m, p.east_m, p.down_m, 0.0))
        await self.off.start()

        async def in_offboard():
            return await self.tel.flight_mode() == FlightMode.OFFBOARD
        await self.wait(in_offboard, 5, "OFFBOARD mode")
        return p.north_m, p.east_m, p.down_m

    async def wait_disarmed(self, sim_s: float, what: str) -> None:
        async def disarmed():
            return not await self.tel.armed()
        await self.wait(disarmed, sim_s, what, interval_s=0.25)


def fly(backend: Backend, body, timeout_s: float = 120.0):
    """Connect MAVSDK to the backend, run `body(link)` with a hard timeout."""
    async def main():
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(cfg) as mavsdk:
            await mavsdk.add_any_connection(backend.url)
            system = await mavsdk.first_autopilot(timeout_s=20)
            assert system is not None, f"{backend.name}: no autopilot on {backend.url}"
            link = Link(system, backend)
            return await asyncio.wait_for(body(link), timeout_s)
    return asyncio.run(main())


@pytest.mark.timeout(90)
def test_connect_reaches_health_and_home(flight_backend):
    async def body(link: Link):
        await link.ready()
        home = await link.tel.home()

        async def position():
            p = await link.tel.position()
            return p if math.isfinite(p.latitude_deg) else None
        pos = await link.wait(position, 10, "a finite global position")
        assert abs(home.latitude_deg - 49.1951) < 1e-4 and abs(home.longitude_deg - 16.6068) < 1e-4
        assert abs(pos.latitude_deg - home.latitude_deg) < 2e-5
        assert await link.tel.flight_mode() == FlightMode.HOLD
        assert not await link.tel.armed()
        # GPS_RAW_INT may follow the health report by a moment (a freshly started PX4 SITL: MAVSDK's
        # gps_info still had its default 0 satellites in one CI run); wait for it, bounded
        async def gps_fix():
            g = await link.tel.gps_info()
            return g if g.num_satellites > 0 else None
        gps = await link.wait(gps_fix, 10, "a GPS_RAW_INT with satellites")
        assert gps.num_satellites >= 6
    fly(flight_backend, body)


@pytest.mark.timeout(60)
def test_offboard_start_without_setpoint_fails(flight_backend):
    async def body(link: Link):
        await link.ready()
        with pytest.raises(OffboardError) as err:
            await link.off.start()
        assert err.value.result == OffboardResult.NO_SETPOINT_SET
    fly(flight_backend, body)


@pytest.mark.slow
@pytest.mark.timeout(220)
def test_arm_takeoff_to_10_m_hold_then_land_ends_disarmed(flight_backend):
    """One flight for two behaviours (each PX4 SITL start and take-off costs ~15 s of the suite):
    take-off to 10 m and HOLD there, then LAND ends on the ground, disarmed."""
    async def body(link: Link):
        await link.ready()
        await link.takeoff(10.0)

        async def holding():
            return await link.tel.flight_mode() == FlightMode.HOLD
        await link.wait(holding, 10, "HOLD after takeoff")
        await asyncio.sleep(link.b.wall(2.0))
        p0 = (await link.ned()).position
        alts = []
        for _ in range(10):
            await asyncio.sleep(link.b.wall(0.3))
            alts.append((await link.tel.position()).relative_altitude_m)
        p1 = (await link.ned()).position
        # PX4 SIH's altitude estimate wanders by up to ~2 m in HOLD (measured on two runs:
        # 10.25..11.4 m and 8.06..9.77 m holding 10 m); the embedded simulator holds 0.5 m
        med_tol, all_tol = (0.5, 0.5) if link.b.name == "embedded" else (1.8, 2.5)
        assert abs(float(np.median(alts)) - 10.0) < med_tol and all(abs(a - 10.0) < all_tol for a in alts), alts
        # PX4 SIH in HOLD wanders up to ~0.8 m in 3 s (measured 0.76 m); PX4 is the reference
        drift_tol = 0.5 if link.b.name == "embedded" else 1.0
        assert math.hypot(p1.north_m - p0.north_m, p1.east_m - p0.east_m) < drift_tol
        assert await link.tel.in_air()
        # then LAND from the hold
        await link.act.land()

        async def landing():
            return await link.tel.flight_mode() == FlightMode.LAND
        await link.wait(landing, 5, "LAND mode")
        await link.wait_disarmed(60, "auto-disarm after landing")
        # on the ground PX4 SIH's relative altitude is off by up to ~1 m (measured 0.77 m)
        assert (await link.tel.position()).relative_altitude_m < 1.5
        assert not await link.tel.in_air()
    fly(flight_backend, body, 210)


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_offboard_velocity_and_position_legs(flight_backend):
    async def body(link: Link):
        await link.ready()
        await link.takeoff(5.0)
        n0, e0, d0 = await link.offboard_hold_here()
        # velocity leg: 2 m/s north for 5 s (PX4 SIH reaches ~1.6-1.7 m/s)
        await link.off.set_velocity_ned(VelocityNedYaw(2.0, 0.0, 0.0, 0.0))
        await asyncio.sleep(link.b.wall(5.0))
        v = (await link.ned()).velocity
        assert 1.4 < v.north_m_s < 2.3 and abs(v.east_m_s) < 0.3, v
        # position leg: 4 m east of where the velocity leg ends
        p = (await link.ned()).position
        target = (p.north_m, p.east_m + 4.0, d0)
        await link.off.set_position_ned(PositionNedYaw(*target, 0.0))

        async def arrived():
            q = (await link.ned()).position
            err = math.dist((q.north_m, q.east_m, q.down_m), target)
            return err < 0.3
        await link.wait(arrived, 25, "position leg within 0.3 m", interval_s=0.2)
        await link.off.stop()
    fly(flight_backend, body, 170)


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_setpoint_loss_triggers_failsafe_after_com_of_loss_t(flight_backend, tmp_path):
    """The app dies mid-offboard (MAVSDK closed, setpoints stop): after COM_OF_LOSS_T PX4
    leaves OFFBOARD, reports the failsafe (system status CRITICAL) and comes down."""
    from pymavlink import mavutil

    b = flight_backend

    async def body(link: Link):
        await link.ready()
        loss_t = await link.par.get_param_float("COM_OF_LOSS_T")
        await link.takeoff(4.0)
        await link.offboard_hold_here()
        await asyncio.sleep(b.wall(1.0))
        return loss_t
    loss_t = fly(b, body, 150)
    t_stop = time.monotonic()
    conn = mavutil.mavlink_connection(f"udpin:0.0.0.0:{b.port}", source_system=245, source_component=190)
    try:
        left_offboard_s = None
        critical = False
        alts = []
        deadline = t_stop + b.wall(loss_t + 12.0) + 2.0
        while time.monotonic() < deadline:
            msg = conn.recv_match(type=["HEARTBEAT", "GLOBAL_POSITION_INT"], blocking=True, timeout=0.5)
            if msg is None or msg.get_srcComponent() != 1:
                continue
            if msg.get_type() == "GLOBAL_POSITION_INT":
                alts.append(msg.relative_alt / 1000.0)
                continue
            main_mode = (msg.custom_mode >> 16) & 0xFF
            if main_mode != 6 and left_offboard_s is None:
                left_offboard_s = time.monotonic() - t_stop
            if msg.system_status == 5:
                critical = True
            if left_offboard_s is not None and critical and alts and min(alts[-5:]) < max(alts) - 1.0:
                break
        assert left_offboard_s is not None, f"{b.name}: still OFFBOARD long after setpoints stopped"
        # the first heartbeat after the switch arrives up to 1 s late (1 Hz heartbeat)
        assert b.wall(loss_t) * 0.5 - 0.3 <= left_offboard_s <= b.wall(loss_t) + 2.0, left_offboard_s
        assert critical, "failsafe not reported (system_status CRITICAL)"
        assert alts and min(alts[-5:]) < max(alts) - 1.0, f"{b.name}: did not descend: {alts[::10]}"
    finally:
        conn.close()


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_rtl_ends_landed_and_disarmed_at_home(flight_backend):
    async def body(link: Link):
        await link.ready()
        await link.par.set_param_float("RTL_RETURN_ALT", 6.0)
        home = await link.tel.home()
        await link.takeoff(5.0)
        n0, e0, d0 = await link.offboard_hold_here()
        await link.off.set_position_ned(PositionNedYaw(n0 + 6.0, e0, d0, 0.0))

        async def away():
            q = (await link.ned()).position
            return abs(q.north_m - n0 - 6.0) < 0.6
        await link.wait(away, 20, "6 m north")
        await link.act.return_to_launch()
        await link.wait_disarmed(90, "disarmed after RTL")
        pos = await link.tel.position()
        d_m = math.hypot((pos.latitude_deg - home.latitude_deg) * 111_320,
                         (pos.longitude_deg - home.longitude_deg) * 111_320 * math.cos(math.radians(49.2)))
        assert d_m < 1.5, f"landed {d_m:.2f} m from home"
        assert not await link.tel.in_air()
    fly(flight_backend, body, 140)


@pytest.mark.timeout(90)
def test_gimbal_follows_pitch_and_yaw(flight_backend):
    from mavsdk.plugins.gimbal import ControlMode, GimbalMode, SendMode

    async def body(link: Link):
        await link.ready()
        async def listed():
            try:
                gl = await asyncio.wait_for(link.gimbal.gimbal_list(), 2)
            except Exception:       # noqa: BLE001 - MAVSDK raises its own error types here
                return None
            return gl if gl.gimbals else None
        try:
            glist = await link.wait(listed, 8, "gimbal list", interval_s=0.5)
        except AssertionError:
            glist = None
        if not glist:
            if link.b.name == "px4":
                pytest.skip("PX4 SITL SIH (shared build) exposes no gimbal: MAVSDK's gimbal list is empty")
            raise AssertionError("embedded simulator exposes no gimbal")
        gid = glist.gimbals[0].gimbal_id
        await link.gimbal.take_control(gid, ControlMode.PRIMARY)
        t0 = time.monotonic()
        await link.gimbal.set_angles(gid, 0.0, -60.0, 30.0, GimbalMode.YAW_FOLLOW, SendMode.ONCE)

        async def reached():
            att = await link.gimbal.get_attitude(gid)
            e = att.euler_angle_forward
            return abs(e.pitch_deg + 60.0) < 1.0 and abs(e.yaw_deg - 30.0) < 1.0
        await link.wait(reached, 5, "gimbal at pitch -60, yaw 30")
        dt = (time.monotonic() - t0) * link.b.speed
        assert dt > 0.5, f"gimbal moved 60 deg in {dt:.2f} s: no rate limit"
    fly(flight_backend, body, 80)


@pytest.mark.timeout(120)
def test_gnss_loss_and_jump_as_px4_shows_them(flight_backend):
    """GNSS off through MAV_CMD_INJECT_FAILURE (SYS_FAILURE_EN=1), as PX4's `failure gps off`:
    the fix goes, is_global_position_ok goes false after EKF2_NOAID_TOUT, and comes back."""
    from mavsdk.plugins.telemetry import FixType

    async def body(link: Link):
        await link.ready()
        await link.par.set_param_int("SYS_FAILURE_EN", 1)
        # MAVSDK's failure plugin reads SYS_FAILURE_EN once when created: create it after the set
        failure = FailureAsync(link.system)
        try:
            await failure.inject(FailureUnit.SENSOR_GPS, FailureType.OFF, 0)
        except FailureError as exc:
            if link.b.name == "px4":
                pytest.skip(f"this PX4 SITL build does not handle GPS failure injection ({exc.result.name}; "
                            "its `failure gps off` shell command also times out waiting for an ack)")
            raise

        async def lost():
            h = await link.tel.health()
            return not h.is_global_position_ok
        await link.wait(lost, 10, "global position invalid after GNSS off")
        assert (await link.tel.gps_info()).fix_type in (FixType.NO_FIX, FixType.NO_GPS)
        assert not (await link.tel.health()).is_armable
        await failure.inject(FailureUnit.SENSOR_GPS, FailureType.OK, 0)
        await link.ready()
        await asyncio.sleep(link.b.wall(8.0))     # the estimate re-converges onto the GNSS
        # jump: FailureType.WRONG steps the GNSS position by 5 m; the estimate follows
        p0 = (await link.ned()).position
        await failure.inject(FailureUnit.SENSOR_GPS, FailureType.WRONG, 0)
        await asyncio.sleep(link.b.wall(6.0))
        p1 = (await link.ned()).position
        jump = math.hypot(p1.north_m - p0.north_m, p1.east_m - p0.east_m)
        assert 4.0 < jump < 6.0, jump
        assert (await link.tel.health()).is_global_position_ok
    fly(flight_backend, body, 110)


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_mission_vehicle_adapter_flies_an_offboard_leg_and_lands(flight_backend):
    """inspector.mission.vehicle (the app's MAVSDK edge) against the same backends."""
    from inspector.mission.vehicle import NedSetpoint, connected

    b = flight_backend

    async def main():
        async with connected(b.url, timeout_s=20) as v:
            await v.wait_ready(30)
            assert v.latest.gnss_ok and v.latest.home_ok and abs(v.latest.home_lat_deg - 49.1951) < 1e-4
            await v.arm()
            await v.takeoff(4.0, timeout_s=b.wall(25) + 5)
            n0 = e0 = 0.0
            await v.start_offboard(NedSetpoint(n0, e0, -4.0, 0.0))
            target = NedSetpoint(n0 + 3.0, e0 - 2.0, -4.0, 30.0)
            await v.set_position_velocity_ned(target)
            deadline = time.monotonic() + b.wall(25) + 3
            local = None
            while time.monotonic() < deadline:
                pv = await v.tel.position_velocity_ned()
                local = (pv.position.north_m, pv.position.east_m, pv.position.down_m)
                if math.dist(local, (target.north_m, target.east_m, target.down_m)) < 0.3:
                    break
                await asyncio.sleep(0.2)
                # streamed as the controller streams its setpoints (not left to MAVSDK's re-send alone)
                await v.set_position_velocity_ned(target)
            assert math.dist(local, (target.north_m, target.east_m, target.down_m)) < 0.3, \
                (local, v.latest.flight_mode, v.latest.armed, v.n_setpoints)
            assert abs(((v.latest.yaw_deg - 30.0) + 180) % 360 - 180) < 3.0
            assert v.latest.flight_mode == "OFFBOARD" and v.latest.armed and v.latest.in_air
            await v.land()
            assert await v.wait_landed(b.wall(40) + 5)
            assert v.latest.streams.get("position", 0) > 50
    asyncio.run(asyncio.wait_for(main(), 140))


@pytest.mark.timeout(60)
def test_link_loss_fault_silences_mavlink_then_it_returns(embedded_sim):
    """Embedded only (PX4 has no such switch): `link_loss:3` on the control channel stops all
    MAVLink for 3 s (simulated); MAVSDK's telemetry stalls and then resumes."""
    b = embedded_sim

    async def body(link: Link):
        await link.ready()
        stamps = []

        async def watch():
            async for _ in link.tel.subscribe_position():
                stamps.append(time.monotonic())
        task = asyncio.create_task(watch())
        await asyncio.sleep(1.0)
        assert b.send_fault("link_loss:3").startswith("ok")
        await asyncio.sleep(b.wall(3.0) + 1.5)
        task.cancel()
        gaps = np.diff(stamps)
        assert abs(gaps.max() - b.wall(3.0)) < 0.4, gaps.max()
        assert stamps[-1] > time.monotonic() - 0.5          # flowing again
    fly(b, body, 50)


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_goto_location_reposition(flight_backend):
    """action.goto_location (DO_REPOSITION): PX4 flies there in HOLD and stays."""
    async def body(link: Link):
        await link.ready()
        home = await link.tel.home()
        await link.takeoff(4.0)
        lat = home.latitude_deg + 6.0 / 111_320.0           # 6 m north
        await link.act.goto_location(lat, home.longitude_deg, home.absolute_altitude_m + 6.0, 90.0)

        async def there():
            p = await link.tel.position()
            dn = (p.latitude_deg - lat) * 111_320.0
            de = (p.longitude_deg - home.longitude_deg) * 111_320.0 * math.cos(math.radians(p.latitude_deg))
            return math.hypot(dn, de) < 0.8 and abs(p.relative_altitude_m - 6.0) < 1.0
        await link.wait(there, 30, "at the goto location", interval_s=0.25)
        assert await link.tel.flight_mode() == FlightMode.HOLD
        yaw = (await link.tel.attitude_euler()).yaw_deg
        assert abs(((yaw - 90.0) + 180) % 360 - 180) < 5.0, yaw
    fly(flight_backend, body, 140)

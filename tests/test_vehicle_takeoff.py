"""`Vehicle.takeoff`'s wait (inspector/mission/vehicle.py) on a scripted climb: the take-off height
is retried when its parameter round trip fails, a climb that stops below the target is reported
(the offboard transit climbs on), a climb that never leaves the ground is still an error.

The flights against the simulator and PX4 exercise the real command; this checks the rule on
climb profiles whose truth is known."""

from __future__ import annotations

import asyncio
import time

import pytest

from inspector.mission.vehicle import LatestTelemetry, Vehicle, VehicleCommandError


class _Action:
    def __init__(self, fail_sets: int):
        self.fail_sets, self.sets, self.took_off = fail_sets, [], False

    async def set_takeoff_altitude(self, alt_m):
        self.sets.append(alt_m)
        if len(self.sets) <= self.fail_sets:
            raise RuntimeError("PARAM_SET: no answer")

    async def takeoff(self):
        self.took_off = True


def _vehicle(action) -> Vehicle:
    v = Vehicle.__new__(Vehicle)  # no MAVSDK system: only what takeoff() reads
    v.action, v.latest, v.command_timeout_s = action, LatestTelemetry(), 2.0
    return v


async def _climb(v: Vehicle, top_m: float, rate_m_s: float = 4.0, dt: float = 0.02):
    """Climb at `rate_m_s` to `top_m` and hover there."""
    L = v.latest
    L.in_air, L.rel_alt_m, L.vd_m_s = True, 0.0, -rate_m_s
    while True:
        await asyncio.sleep(dt)
        L.rel_alt_m = min(top_m, L.rel_alt_m + rate_m_s * dt)
        L.vd_m_s = -rate_m_s if L.rel_alt_m < top_m else 0.0


def _run(v: Vehicle, top_m: float, **kw):
    async def go():
        task = asyncio.ensure_future(_climb(v, top_m))
        try:
            t0 = time.monotonic()
            out = await v.takeoff(15.0, **kw)
            return out, time.monotonic() - t0
        finally:
            task.cancel()
    return asyncio.run(go())


def test_takeoff_reaches_the_target_after_a_failed_height_parameter_try():
    act = _Action(fail_sets=1)
    v = _vehicle(act)
    stopped, _ = _run(v, 15.0, stall_s=0.5)
    assert stopped is None and act.sets == [15.0, 15.0] and act.took_off  # retried, then reached


def test_takeoff_climb_stopping_at_the_autopilot_default_is_reported_not_fatal():
    # every height try unanswered: the vehicle climbs to its own default (PX4: 2.5 m) and hovers
    act = _Action(fail_sets=99)
    v = _vehicle(act)
    stopped, took_s = _run(v, 2.5, stall_s=0.5, timeout_s=10.0)
    assert act.sets == [15.0] * 3
    assert stopped == pytest.approx(2.5, abs=0.01) and took_s < 3.0, (stopped, took_s)


def test_takeoff_that_stays_low_is_an_error():
    # hovering at 1 m (below the 1.5 m a stopped climb must have reached): still the timeout error
    v = _vehicle(_Action(fail_sets=0))
    with pytest.raises(VehicleCommandError, match=r"takeoff: 1.0 m after 2 s \(target 15.0 m\)"):
        _run(v, 1.0, stall_s=0.5, timeout_s=2.0)

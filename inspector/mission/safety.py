"""The application's own safety layer.

MAVSDK keeps re-sending the last offboard setpoint when the application hangs, so PX4's own
offboard-loss failsafe never fires for an application stall: the app must watch itself. The
`SafetyMonitor` turns the ages of the loops' heartbeats and the vehicle state into one decision
per tick; the controller acts on it. Pure logic, no I/O: testable with a fake clock.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from enum import Enum
from typing import Callable


class Action(str, Enum):
    CONTINUE = "continue"
    HOLD = "hold"  # stop along-row progress, keep position (vision loss, camera stall)
    GNSS_ONLY = "gnss_only"  # continue the row on GNSS with the last vision offset
    RTL = "rtl"
    LAND = "land"


_SEVERITY = {Action.CONTINUE: 0, Action.HOLD: 1, Action.GNSS_ONLY: 1, Action.RTL: 3, Action.LAND: 4}


@dataclass(frozen=True, slots=True)
class SafetyParams:
    """Thresholds of the application watchdogs.

    pose_timeout_s : vision pose older than this counts as vision loss [s]
    camera_timeout_s : no frame for this long is a camera stall [s]
    loop_stall_s : a loop (guidance, localizer) not beating for this long is a stall [s]
    telemetry_timeout_s : no telemetry for this long is a link loss [s]
    vision_loss_hold_s : hold this long for vision to come back before the fallback [s]
    vision_loss_action : "hold_then_gnss" (continue on GNSS + last offset) or "rtl"
    battery_rtl_pct, battery_land_pct : remaining battery that triggers RTL / immediate landing [%]
    geofence_radius_m : max horizontal distance from home [m]
    max_alt_m : max height above home [m]
    """

    pose_timeout_s: float = 1.5
    camera_timeout_s: float = 1.5
    loop_stall_s: float = 0.5
    telemetry_timeout_s: float = 2.0
    vision_loss_hold_s: float = 4.0
    vision_loss_action: str = "hold_then_gnss"
    battery_rtl_pct: float = 20.0
    battery_land_pct: float = 8.0
    geofence_radius_m: float = 500.0
    max_alt_m: float = 60.0

    def __post_init__(self) -> None:
        if self.vision_loss_action not in ("hold_then_gnss", "rtl"):
            raise ValueError(f"vision_loss_action = {self.vision_loss_action!r} must be 'hold_then_gnss' or 'rtl'")


@dataclass(frozen=True, slots=True)
class SafetyDecision:
    action: Action
    reason: str


class Watchdog:
    """Ages of named heartbeats (loops, streams). The clock is injectable for tests."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._last: dict[str, float] = {}

    def beat(self, name: str) -> None:
        self._last[name] = self._clock()

    def age_s(self, name: str) -> float:
        t = self._last.get(name)
        return math.inf if t is None else self._clock() - t

    def now(self) -> float:
        return self._clock()


@dataclass(frozen=True, slots=True)
class VehicleSnapshot:
    """What the monitor needs from the vehicle (from telemetry, at one instant)."""

    battery_pct: float
    horizontal_dist_from_home_m: float
    height_above_home_m: float
    gnss_ok: bool
    in_air: bool


class SafetyMonitor:
    """One decision per tick from heartbeat ages and the vehicle snapshot.

    Vision loss is handled in two stages: hold for `vision_loss_hold_s`, then the configured
    fallback. Everything else that threatens the vehicle returns home or lands.
    """

    def __init__(self, params: SafetyParams, watchdog: Watchdog, vision_required: bool = True) -> None:
        self.params = params
        self.watchdog = watchdog
        self.vision_required = vision_required
        self._vision_lost_since: float | None = None

    def set_vision_required(self, required: bool) -> None:
        """Vision is required only during row inspection (not in transit)."""
        self.vision_required = required
        if not required:
            self._vision_lost_since = None

    def evaluate(self, v: VehicleSnapshot | None) -> SafetyDecision:
        p, w = self.params, self.watchdog
        found: list[SafetyDecision] = []
        tel_age = w.age_s("telemetry")
        if v is None or tel_age > p.telemetry_timeout_s:
            found.append(SafetyDecision(Action.HOLD, f"no telemetry for {tel_age:.1f} s (link loss): holding"))
        if v is not None:
            if v.battery_pct <= p.battery_land_pct:
                found.append(SafetyDecision(Action.LAND, f"battery {v.battery_pct:.0f} % <= {p.battery_land_pct:.0f} %: landing"))
            elif v.battery_pct <= p.battery_rtl_pct:
                found.append(SafetyDecision(Action.RTL, f"battery {v.battery_pct:.0f} % <= {p.battery_rtl_pct:.0f} %: returning"))
            if v.horizontal_dist_from_home_m > p.geofence_radius_m or v.height_above_home_m > p.max_alt_m:
                found.append(SafetyDecision(Action.RTL, f"geofence: {v.horizontal_dist_from_home_m:.0f} m from home, "
                                                        f"{v.height_above_home_m:.0f} m high: returning"))
            if not v.gnss_ok and v.in_air:
                # With GNSS gone PX4 falls back itself; the app keeps vision guidance if it has it.
                if w.age_s("pose") > p.pose_timeout_s:
                    found.append(SafetyDecision(Action.LAND, "GNSS lost and no vision pose: landing"))
        for loop in ("guidance", "localizer"):
            age = w.age_s(loop)
            if loop == "localizer" and not self.vision_required:
                continue
            if age > p.loop_stall_s and math.isfinite(age):
                found.append(SafetyDecision(Action.HOLD, f"{loop} loop stalled for {age:.2f} s: holding"))
        if self.vision_required:
            cam_age = w.age_s("camera")
            if cam_age > p.camera_timeout_s:
                found.append(SafetyDecision(Action.HOLD, f"camera stalled for {cam_age:.1f} s: holding"))
            pose_age = w.age_s("pose")
            if pose_age > p.pose_timeout_s:
                now = w.now()
                if self._vision_lost_since is None:
                    self._vision_lost_since = now
                lost_for = now - self._vision_lost_since
                if lost_for < p.vision_loss_hold_s:
                    found.append(SafetyDecision(Action.HOLD, f"vision pose lost for {lost_for:.1f} s: holding to reacquire"))
                elif p.vision_loss_action == "rtl":
                    found.append(SafetyDecision(Action.RTL, f"vision lost for {lost_for:.1f} s: returning"))
                else:
                    found.append(SafetyDecision(Action.GNSS_ONLY, f"vision lost for {lost_for:.1f} s: continuing on GNSS with the last vision offset"))
            else:
                self._vision_lost_since = None
        if not found:
            return SafetyDecision(Action.CONTINUE, "")
        return max(found, key=lambda d: _SEVERITY[d.action])

"""The asyncio mission controller (DESIGN.md "Mission controller").

States, in order::

    preflight (config, plant, weights, plan window: done by the caller; vehicle health here)
    -> takeoff -> per row: GNSS transit to the anchor view point
                   -> anchor confirmation (bench end seen + PnP for N frames, else a bounded
                      search along the row, else abort)
                   -> vision-closed-loop row inspection (carrot along the planned track in the
                      MODEL frame, shifted into the vehicle frame by the vision offset)
    -> return (the plan's rule, `planner.return_points_m`: level at the last point's height, at least
       clear of the plant, to above home, in offboard) and land; the autopilot's RTL when the
       mission was aborted or the planned return fails

Loops, one task each in a TaskGroup: telemetry (latest value -> history + telemetry.csv),
camera (latest frame), localizer (detector + association + EPnP/filter + patches in
`asyncio.to_thread`, newest frame only), guidance (>= 20 Hz position + velocity feed-forward
setpoints), safety (watchdogs -> HOLD / GNSS_ONLY / RTL / LAND), dashboard, and the sequencer.
Every await has a timeout. `try/finally` always leaves the vehicle holding, landing or
returning; Ctrl-C (CancelledError) holds, then returns.

The controller never sees simulator truth: `truth_probe` (sim only) feeds the flight-quality
metrics of the summary and the recorder, nothing else.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from inspector.dashboard import MissionSnapshot, SnapshotBox, run_dashboard
from inspector.errors import InspectorError, VehicleError
from inspector.estimation.localizer import TelemetrySample
from inspector.mission.guidance import (GuidanceParams, OffsetEstimator, RateLimiter, RowFollower, RowTrack,
                                        make_setpoint, paced_speed_m_s)
from inspector.mission.inspection import (AnchorConfirmation, FlightStats, FramePipeline, FrameResult,
                                          RowGeometryMetrics, TelemetryHistory, camera_position_from_telemetry,
                                          offset_plausible)
from inspector.mission.planner import Plan, RowPlan, clear_height_m, return_points_m, straight_transit_clear
from inspector.mission.row_check import AnchorRowCheck
from inspector.mission.safety import Action, SafetyMonitor, SafetyParams, VehicleSnapshot, Watchdog

log = logging.getLogger("inspector.mission")


@dataclass(frozen=True, slots=True)
class ControllerParams:
    """Timing and tolerance of the mission state machine.

    connect_timeout_s, ready_timeout_s : vehicle discovery and health gates [s]
    takeoff_alt_m : take-off height above home before offboard (at least the first anchor's
        height is used when higher) [m]
    transit_tol_m : arrival tolerance at a transit target (in the vehicle frame) [m]
    arrive_speed_m_s, arrive_s : at the anchor view point the vehicle must also have slowed below
        this ground speed (waited for at most arrive_s) before the anchor is confirmed [m/s, s]
    anchor_frames : consecutive frames confirming the bench end [-]
    anchor_timeout_s : time at the anchor view point before the search starts [s]
    anchor_search_m : bounded search: +- this far along the row axis [m]
    anchor_search_s : duration of the search before aborting [s]
    anchor_hold_s, anchor_hold_max_s : a frame counting for the confirmation during the search
        stops the vehicle where that frame was taken; the search goes on after anchor_hold_s without
        another such frame, and holds take at most anchor_hold_max_s in all (the search clock stops
        meanwhile) [s]. Passing the bench end at the search speed kept it in view ~2 s, 6 frames at
        3 fps: a CI run (two flights beside it) confirmed 2 of them and returned home
    row_timeout_factor : a row may take this many times its planned duration (+30 s) [-]; the
        planned duration at the row's start speed, which follows the processing rate
    row_stall_s : a row without 0.5 m of progress along it for this long is aborted [s] (the
        processing rate can fall during the row: on a loaded machine a PPA2 row planned at 3.8 m/s
        started at 1.98 m/s (6 fps) and ran out of its fixed timeout at 96.5 % coverage, still moving)
    land_timeout_s : wait for landed and disarmed [s]
    gnss_loss_land_s : GNSS lost this long in the air -> land [s]
    offset_relock_n : this many consecutive rejected vision offsets re-lock the offset [-]
    max_offset_m : a vision offset (model - GNSS camera position) larger than this is implausible
        (model error + GNSS error budget; a neighbouring row is a row pitch away) and ignored [m]
    gnss_jump_m : GNSS position moved this far against its integrated velocity is reported as a
        jump; the vision-offset gate always allows for the unabsorbed part [m]
    gnss_jump_tau_s : time constant absorbing jumps and dead-reckoning drift [s]
    settle_tol_m, settle_s : after the anchor confirmation the vehicle settles on the view point
        corrected by the vision offset within settle_tol_m (at most settle_s) before the row [m, s]
    settle_speed_m_s : the setpoint's rate limit while a re-inspection segment settles: its anchor
        confirmation holds the GNSS arrival point, so the settle flies the whole offset (PPA2: 5-7 m;
        the confirmation's 0.5 m/s would not cover it within settle_s) [m/s]
    offboard_loss_hold : before take-off set COM_OBL_RC_ACT = 5, so that PX4 holds (instead of
        descending in POSCTL without RC) when the offboard setpoints stop (link loss, app stall)
    offboard_reentries : times the controller re-enters offboard after the autopilot switched to
        HOLD while the mission was running (the link and GNSS being fine again) [-]
    mode_change_s : the autopilot must report a mode other than OFFBOARD this long [s]
    row_check_frames : the row check after each row's anchor confirmation
        (`inspector.mission.row_check.AnchorRowCheck`): check frames per gimbal tilt; 0 turns the
        check off [-]
    row_check_tilts_deg : gimbal pitch offsets from the pass pitch of the check frames (down: the
        ground before the nearer rows, up: the rows beyond and the ground past them), each within
        +-45 [deg]
    row_check_min_gain : another row labelling replaces the association when it scores this much
        better [-] ...
    row_check_max_miss_ratio : ... and leaves at most this fraction of its mismatches [-]
    """

    connect_timeout_s: float = 30.0
    ready_timeout_s: float = 60.0
    takeoff_alt_m: float = 5.0
    transit_tol_m: float = 0.8
    arrive_speed_m_s: float = 0.4
    arrive_s: float = 6.0
    anchor_frames: int = 3
    anchor_timeout_s: float = 12.0
    anchor_search_m: float = 4.0
    anchor_search_s: float = 25.0
    anchor_hold_s: float = 3.0
    anchor_hold_max_s: float = 12.0
    row_timeout_factor: float = 3.0
    row_stall_s: float = 60.0
    land_timeout_s: float = 180.0
    gnss_loss_land_s: float = 5.0
    offset_relock_n: int = 6
    max_offset_m: float = 6.0
    offboard_loss_hold: bool = True
    settle_tol_m: float = 0.25
    settle_s: float = 8.0
    settle_speed_m_s: float = 1.5
    gnss_jump_m: float = 1.5
    gnss_jump_tau_s: float = 60.0
    offboard_reentries: int = 3
    mode_change_s: float = 1.0
    row_check_frames: int = 3
    row_check_tilts_deg: tuple[float, ...] = (-13.0, 13.0)
    row_check_min_gain: float = 0.05
    row_check_max_miss_ratio: float = 0.75


OFFBOARD_PHASES = ("transit", "anchor", "inspect", "row")


@dataclass(frozen=True, slots=True)
class MissionResult:
    """What happened (the summary is built from it)."""

    outcome: str  # "completed" or "aborted: <reason>" / "rtl: <reason>" / "land: <reason>"
    landed: bool
    rows_done: tuple[int, ...]
    events: tuple[str, ...]
    stats: FlightStats
    duration_s: float
    frames_processed: int


@dataclass(slots=True)
class _Shared:
    """State shared by the loops (each field has one writer)."""

    phase: str = "preflight"
    mode: str = "vision"  # vision | hold | gnss_only
    target_model_m: np.ndarray | None = None
    # the vision offset the setpoints are built with while it is held (the anchor confirmation: the
    # target stays a fixed GNSS point while the offset is being built); None: the live offset
    setpoint_offset_m: np.ndarray | None = None
    target_speed_m_s: float = 2.0
    yaw_deg: float = 0.0
    gimbal_pitch_deg: float = -45.0
    follower: RowFollower | None = None
    inspecting: bool = False
    save_patches: bool = False
    last_result: FrameResult | None = None
    results: asyncio.Queue | None = None
    abort: str | None = None  # action name: "rtl" / "land"
    abort_reason: str = ""
    decision_action: Action = Action.CONTINUE
    decision_reason: str = ""
    gnss_lost_since: float | None = None
    setpoint_rate_hz: float = 0.0
    proc_fps: float = 0.0
    frame_intervals_s: tuple[float, ...] = ()  # between the processed frames of the last 5 s [s]
    modules_done: int = 0
    row: int | None = None


class RowProgressWatch:
    """Time limits of a row flown closed loop: `factor` x its duration at the current follower speed
    (+30 s), extended while the vehicle makes progress (at most `factor` x the row at 0.3 m/s, the
    slowest follower speed), and `stall_s` without 0.5 m of progress.

    The row speed follows the processing rate, which can fall during the row (CPU load): a fixed
    limit from the start speed aborted a PPA2 row at 96.5 % coverage while it still moved.

    Parameters
    ----------
    length_m : row track length [m]; speed_m_s : speed at the start [m/s]
    factor : allowed multiple of the duration [-]; stall_s : longest time without progress [s]
    t0_s : start time [s] (monotonic); what : label of the error messages
    """

    def __init__(self, length_m: float, speed_m_s: float, factor: float, stall_s: float, t0_s: float,
                 what: str) -> None:
        self.length_m, self.factor, self.stall_s, self.what = float(length_m), float(factor), float(stall_s), what
        self.t0_s = float(t0_s)
        self.limit_s = self.factor * self.length_m / max(speed_m_s, 0.3) + 30.0
        self.cap_s = self.factor * self.length_m / 0.3 + 30.0  # the whole row at the slowest follower speed
        self.best_m = -math.inf
        self.t_progress_s = self.t0_s

    def update(self, progress_m: float, speed_m_s: float, now_s: float) -> None:
        """Raises InspectorError when a limit is exceeded."""
        if progress_m > self.best_m + 0.5:
            if math.isfinite(self.best_m):
                left = max(self.length_m - progress_m, 0.0)
                self.limit_s = min(max(self.limit_s, now_s - self.t0_s + self.factor * left / max(speed_m_s, 0.3)
                                       + 30.0), self.cap_s)
            self.best_m, self.t_progress_s = progress_m, now_s
        elif now_s - self.t_progress_s > self.stall_s:
            raise InspectorError(f"{self.what}: no progress along the row for {self.stall_s:.0f} s "
                                 f"(at {progress_m:.1f} of {self.length_m:.1f} m)")
        if now_s - self.t0_s > self.limit_s:
            raise InspectorError(f"{self.what}: not reached within {self.limit_s:.0f} s")


class _SearchHold:
    """Where the anchor search stops: the camera position (vehicle frame) of the last frame that
    counted for the confirmation, held until `hold_s` passed without another one; `max_s` bounds
    the time of all holds (`total_s`, the search clock stands still meanwhile)."""

    def __init__(self, hold_s: float, max_s: float) -> None:
        self.hold_s, self.max_s = float(hold_s), float(max_s)
        self.cam_vehicle_m: np.ndarray | None = None
        self._since: float | None = None
        self._last_seen = -math.inf
        self.total_s = 0.0

    def seen(self, now_s: float, cam_vehicle_m) -> None:
        if self.total_s >= self.max_s:
            return
        if self._since is None:
            self._since = now_s
        self._last_seen = now_s
        self.cam_vehicle_m = np.asarray(cam_vehicle_m, float).copy()

    def holding(self, now_s: float) -> bool:
        if self._since is None:
            return False
        if now_s - self._last_seen <= self.hold_s and self.total_s + (now_s - self._since) < self.max_s:
            return True
        self.total_s += now_s - self._since
        self._since = None
        return False


class MissionController:
    """Flies a `Plan` with a connected vehicle and a frame source.

    Parameters
    ----------
    cfg : MissionConfig
    plant : the model plant (what the app was given)
    plan : the plan (consumed unchanged)
    pipeline : FramePipeline (detector, association, localizer, patches, recorders)
    camera : FrameSource (started/stopped by the caller)
    run : RunWriter (events.log, telemetry.csv)
    flight : FlightFolderWriter (telemetry of the run's flight folder) or None
    params : ControllerParams
    headless : log lines instead of the rich dashboard
    truth_probe : sim only: () -> true camera position in the model frame (metrics only)
    on_phase : optional callback(phase) (the sim uses it to time fault injection)
    app_faults : optional async callable(kind, value) the sequencer offers for app-side faults
    """

    def __init__(self, cfg, plant, plan: Plan, pipeline: FramePipeline, camera, run, flight=None,
                 params: ControllerParams = ControllerParams(), headless: bool = True,
                 truth_probe: Callable[[], np.ndarray | None] | None = None,
                 on_phase: Callable[[str], None] | None = None) -> None:
        self.cfg, self.plant, self.plan = cfg, plant, plan
        self.pipeline, self.camera, self.run, self.flight = pipeline, camera, run, flight
        self.p = params
        self.headless = headless
        self.truth_probe = truth_probe
        self.on_phase = on_phase
        g = cfg.guidance
        self.gp = GuidanceParams(setpoint_rate_hz=g.setpoint_rate_hz)
        s = cfg.safety

        def opt(*names, default):
            for n in names:
                if hasattr(s, n):
                    return getattr(s, n)
            return default

        self.sp = SafetyParams(pose_timeout_s=s.pose_timeout_s, camera_timeout_s=opt("camera_timeout_s", default=1.5),
                               loop_stall_s=s.loop_stall_s,
                               telemetry_timeout_s=opt("telemetry_timeout_s", "link_loss_s", default=2.0),
                               vision_loss_hold_s=opt("vision_loss_hold_s", "vision_reacquire_s", default=4.0),
                               vision_loss_action=opt("vision_loss_action", "vision_loss", default="hold_then_gnss"),
                               battery_rtl_pct=s.battery_rtl_pct,
                               battery_land_pct=opt("battery_land_pct", default=8.0),
                               geofence_radius_m=cfg.planner.geofence_radius_m or 1000.0,
                               max_alt_m=cfg.planner.max_height_m)
        self.watchdog = Watchdog()
        self.monitor = SafetyMonitor(self.sp, self.watchdog, vision_required=False)
        self.offset = OffsetEstimator(self.gp.offset_tau_s, self.gp.max_offset_jump_m)
        self.tel_hist = TelemetryHistory()
        self.stats = FlightStats(err_source="truth" if truth_probe is not None else "estimate")
        self.sh = _Shared()
        self.box = SnapshotBox(MissionSnapshot(mission=cfg.name))
        self.events: list[str] = []
        self.t0 = time.monotonic()
        self.home_model_m: np.ndarray | None = None
        self.vehicle = None
        self._stop = asyncio.Event()
        self._limiter = RateLimiter(self.cfg.planner.transit_speed_m_s)
        self._rejects_in_row = 0
        self._last_sp = None
        self._rows_done: list[int] = []
        self._row_metrics: RowGeometryMetrics | None = None
        self._stall_until = 0.0
        self._implausible = 0
        self._fixed_mount = False  # the vehicle has no gimbal: camera angles from the plan and the heading
        self.gnss_jump_m = np.zeros(3)  # GNSS position jump not yet absorbed (ENU) [m]
        self._jump_prev = None
        self._dr = None
        self._d_base = None
        self._jump_flag = False
        pipeline.max_offset_m = params.max_offset_m
        pipeline.tel_history = self.tel_hist
        # a re-inspection plan (inspector.mission.reinspect_flight.ReinspectionFlight) flies the rows as its segments
        self.reinspection = None
        if params.row_check_frames < 0:
            raise InspectorError(f"ControllerParams.row_check_frames = {params.row_check_frames} must be >= 0 "
                                 f"(0: no row check)")
        self._row_check = (AnchorRowCheck(plant, params.row_check_tilts_deg, params.row_check_frames,
                                          params.row_check_min_gain, params.row_check_max_miss_ratio)
                           if params.row_check_frames else None)
        self.row_checks: list[dict] = []  # per row: frames, scores per row shift, shift applied, duration_s
        # height (model frame) above which transits may be flown straight and the return is flown level
        self.clear_z_m = clear_height_m(plant, plan.params.return_clearance_m)

    # ------------------------------------------------------------------ helpers
    def now(self) -> float:
        return time.monotonic() - self.t0

    def event(self, text: str, level: int = logging.INFO) -> None:
        line = f"[{self.now():7.1f} s] {text}"
        self.events.append(line)
        self.run.event(self.now(), text)
        log.log(level, text)

    def paced_speed_m_s(self, planned_m_s: float) -> float:
        """The row speed for the processing rate now (`guidance.paced_speed_m_s`); before two frame
        intervals are known, the mean rate (at least 0.5 fps) sets it."""
        mm = self.cfg.planner.max_move_per_frame_m
        if len(self.sh.frame_intervals_s) < 2:
            return min(planned_m_s, mm * max(self.sh.proc_fps, 0.5))
        return paced_speed_m_s(planned_m_s, mm, self.sh.frame_intervals_s)

    def set_phase(self, phase: str) -> None:
        self.sh.phase = phase
        self.event(f"state -> {phase}")
        if self.on_phase is not None:
            self.on_phase(phase)

    def _telemetry_sample(self) -> TelemetrySample | None:
        L = self.vehicle.latest
        if math.isnan(L.t_position_s):
            return None
        g = (L.gimbal_roll_deg, L.gimbal_pitch_deg, L.gimbal_yaw_deg)
        if self._fixed_mount and not math.isfinite(L.gimbal_pitch_deg):
            # planned angles, not a measurement: the roll stays NaN (taken as 0 for the attitude), so
            # the localizer does not use them as a tilt prior
            g = (math.nan, self.sh.gimbal_pitch_deg, L.yaw_deg)
        return TelemetrySample(L.t_position_s, L.lat_deg, L.lon_deg, L.abs_alt_m, L.vn_m_s, L.ve_m_s, L.vd_m_s,
                               L.roll_deg, L.pitch_deg, L.yaw_deg, *g)

    def cam_vehicle_now(self) -> np.ndarray | None:
        """Camera position in the plant frame as the vehicle's GNSS/INS reports it [m]."""
        L = self.vehicle.latest
        if math.isnan(L.lat_deg):
            return None
        return np.asarray(self.plant.frame.to_enu(L.lon_deg, L.lat_deg, L.abs_alt_m), float).reshape(3)

    def offset_now(self) -> np.ndarray:
        return self.offset.offset_m if self.offset.offset_m is not None else np.zeros(3)

    def app_stall(self, seconds: float) -> None:
        """Fault injection: block the event loop like a hung application would."""
        self.event(f"FAULT app_stall {seconds:g} s (event loop blocked)", logging.WARNING)
        time.sleep(seconds)

    def stop(self) -> None:
        self._stop.set()

    # ------------------------------------------------------------------ loops
    async def _telemetry_loop(self) -> None:
        last = math.nan
        while not self._stop.is_set():
            s = self._telemetry_sample()
            if s is not None and s.t_s != last:
                last = s.t_s
                self.watchdog.beat("telemetry")
                self.tel_hist.add(s)
                rel = s.t_s - self.t0
                self.run.telemetry(rel, s.lat_deg, s.lon_deg, s.alt_m, (s.vn_m_s, s.ve_m_s, s.vd_m_s),
                                   (s.roll_deg, s.pitch_deg, s.yaw_deg),
                                   (s.gimbal_roll_deg, s.gimbal_pitch_deg, s.gimbal_yaw_deg))
                if self.flight is not None:
                    from inspector.record import TelemetrySample as RecSample

                    self.flight.add_telemetry(RecSample(s.t_s, s.lat_deg, s.lon_deg, s.alt_m, s.vn_m_s, s.ve_m_s,
                                                        s.vd_m_s, s.roll_deg, s.pitch_deg, s.yaw_deg % 360.0,
                                                        s.gimbal_roll_deg, s.gimbal_pitch_deg,
                                                        s.gimbal_yaw_deg % 360.0 if math.isfinite(s.gimbal_yaw_deg) else s.gimbal_yaw_deg))
                self._metrics_sample(s)
                self._gnss_jump_check(s)
            await asyncio.sleep(0.02)

    def _gnss_jump_check(self, s: TelemetrySample) -> None:
        """GNSS position against the integrated GNSS velocity: D = position - dead reckoning is
        constant up to a slow drift; a GNSS jump (even one the estimator blends in over seconds)
        moves it. The accumulated jump J = D - (D low-passed over `gnss_jump_tau_s`) lets the
        plausibility gate of the vision offset (model vs GNSS) allow for it."""
        p = camera_position_from_telemetry(self.plant, s)
        v = np.array([s.ve_m_s, s.vn_m_s, -s.vd_m_s], float)
        prev, self._jump_prev = self._jump_prev, (s.t_s, v)
        if p is None or not np.isfinite(v).all():
            return
        if prev is None or self._dr is None:
            self._dr, self._d_base = np.zeros(3), p.copy()
            return
        dt = s.t_s - prev[0]
        if not 0.0 < dt < 1.0:
            return
        self._dr = self._dr + 0.5 * (v + prev[1]) * dt
        d = p - self._dr
        a = min(1.0, dt / self.p.gnss_jump_tau_s)
        self._d_base = self._d_base + a * (d - self._d_base)
        jump = d - self._d_base
        big = float(np.linalg.norm(jump)) > self.p.gnss_jump_m
        if big and not self._jump_flag:
            self.event(f"GNSS position moved {np.round(jump, 2).tolist()} m against its velocity (a jump): the "
                       f"vision-offset gate allows for it", logging.WARNING)
        self._jump_flag = big
        self.gnss_jump_m = jump
        self.pipeline.gnss_jump_m = jump.copy()

    def _metrics_sample(self, s: TelemetrySample) -> None:
        if not self.sh.inspecting or self._row_metrics is None:
            return
        cam_true = self.truth_probe() if self.truth_probe is not None else None
        t = s.t_s - self.t0
        if cam_true is not None:
            p = cam_true
        else:
            r = self.sh.last_result
            if r is None or r.estimate.pose is None:
                return
            p = r.estimate.pose.position_m
        e_s, e_v, _ = self._row_metrics.errors(p)
        self.stats.err_t_s.append(t)
        self.stats.standoff_err_m.append(e_s)
        self.stats.view_err_deg.append(e_v)
        # the same flight without the vision offset (the vehicle tracks its setpoint in its own
        # GNSS frame, so a GNSS-only setpoint moves the true camera by +offset)
        e_g, _, _ = self._row_metrics.errors(p + self.offset_now())
        self.stats.standoff_err_gnss_only_m.append(e_g)
        self.stats.track_true_m.append((t, *[float(v) for v in p]))

    async def _camera_loop(self) -> None:
        last = -1
        while not self._stop.is_set():
            f = self.camera.latest(last)
            if f is not None:
                last = f.index
                self.watchdog.beat("camera")
                self._frame = f
            await asyncio.sleep(0.01)

    async def _localizer_loop(self) -> None:
        period = 1.0 / self.cfg.camera.processing_fps
        done = -1
        t_last = -math.inf
        rate = []
        while not self._stop.is_set():
            self.watchdog.beat("localizer")
            f = getattr(self, "_frame", None)
            now = time.monotonic()
            busy = self.sh.phase.startswith(("anchor", "inspect", "row"))
            if f is None or f.index <= done or now - t_last < period * 0.98 or self.pipeline.localizer is None \
                    or not busy:
                await asyncio.sleep(0.01)
                continue
            done = f.index
            t_last = now
            tel = self.tel_hist.at(f.t_s)
            save = self.sh.save_patches
            job = asyncio.ensure_future(asyncio.to_thread(self.pipeline.process, f, tel, save))
            t_job = time.monotonic()
            while not job.done() and time.monotonic() - t_job < 10.0:
                # the loop is alive while CV runs in its thread; stale vision is the pose watchdog's job
                self.watchdog.beat("localizer")
                await asyncio.wait({job}, timeout=0.1)
            if not job.done():
                self.event("localizer: frame took > 10 s, result dropped", logging.WARNING)
                continue
            r: FrameResult = job.result()
            self.watchdog.beat("localizer")
            if r.note:
                self.event(f"frame {r.frame}: {r.note}", logging.WARNING)
            rate.append(now)
            rate = [x for x in rate if now - x < 5.0]
            self.sh.proc_fps = (len(rate) - 1) / max(rate[-1] - rate[0], 1e-3) if len(rate) > 1 else 0.0
            self.sh.frame_intervals_s = tuple(float(b - a) for a, b in zip(rate, rate[1:]))
            self.stats.detector_ms.append(r.detector_ms)
            self.stats.frame_t_s.append(r.t_s - self.t0)
            est = r.estimate
            plausible = False
            if est.status == "pnp" and est.pose is not None and r.cam_vehicle_m is not None:
                meas = est.pose.position_m - r.cam_vehicle_m
                plausible = offset_plausible(meas, self.gnss_jump_m, self.p.max_offset_m)
                if not plausible:
                    self._implausible += 1
                    if self._implausible in (1, 10, 100):
                        jump = float(np.linalg.norm(self.gnss_jump_m))
                        self.event(f"vision pose implies an offset of {np.linalg.norm(meas):.1f} m from GNSS "
                                   f"({np.linalg.norm(meas + self.gnss_jump_m):.1f} m after its {jump:.1f} m jump; "
                                   f"> {self.p.max_offset_m:g} m): ignored (wrong row or association?)",
                                   logging.WARNING)
            r = dataclasses.replace(r, plausible=plausible)
            if plausible:
                self.watchdog.beat("pose")
                if r.cam_vehicle_m is not None:
                    ok = self.offset.update(r.t_s, est.pose.position_m, r.cam_vehicle_m)
                    if ok:
                        self._rejects_in_row = 0
                    else:
                        self._rejects_in_row += 1
                        if self._rejects_in_row >= self.p.offset_relock_n:
                            new = est.pose.position_m - r.cam_vehicle_m
                            self.event(f"vision offset re-locked after {self._rejects_in_row} consistent rejections: "
                                       f"{np.round(self.offset_now(), 2).tolist()} -> {np.round(new, 2).tolist()} m",
                                       logging.WARNING)
                            self.offset.reset(None)
                            self.offset.update(r.t_s, est.pose.position_m, r.cam_vehicle_m)
                            self._rejects_in_row = 0
                    self.stats.offset_m.append((r.t_s - self.t0, *[float(v) for v in self.offset_now()]))
            if est.pose is not None:
                self.stats.track_est_m.append((r.t_s - self.t0, *[float(v) for v in est.pose.position_m]))
            fol = self.sh.follower
            if fol is not None and r.cam_vehicle_m is not None:
                # pace the row by the processed frames: at most max_move_per_frame_m per frame at the
                # measured rate, and a stop ~3 frame-moves past the last processed frame if frames stop
                mm = self.cfg.planner.max_move_per_frame_m
                fol.speed_m_s = self.paced_speed_m_s(fol.track.speed_m_s)
                fol.s_limit_m = fol.track.progress_m(r.cam_vehicle_m + self.offset_now()) + 3.0 * mm
            self.sh.last_result = r
            if self.sh.results is not None:
                if self.sh.results.full():
                    self.sh.results.get_nowait()
                self.sh.results.put_nowait(r)
            if self.pipeline.patch_store is not None:
                done_ids = self.pipeline.patch_store.modules_with_valid_patch & self.pipeline.inspect_ids
                self.sh.modules_done = len(done_ids)

    def _setpoint(self, now_s: float):
        """The setpoint of this tick (vehicle NED) for the current phase, or None (not in offboard)."""
        sh = self.sh
        off = self.offset_now() if sh.setpoint_offset_m is None else sh.setpoint_offset_m
        cam_v = self.cam_vehicle_now()
        if sh.phase == "inspect" and sh.follower is not None:
            cam_model = cam_v + off if cam_v is not None else None
            sh.follower.hold(sh.mode == "hold")
            p_model, v_model = sh.follower.step(now_s, cam_model)
            p_lim = self._limiter(now_s, p_model)
            if np.linalg.norm(p_lim - p_model) > 1e-3:
                v_model = v_model * 0.0  # re-targeting: no feed-forward until caught up
            return make_setpoint(p_lim, v_model, off, self.home_model_m, sh.yaw_deg, sh.gimbal_pitch_deg)
        if sh.target_model_m is not None:
            p_lim = self._limiter(now_s, sh.target_model_m)
            return make_setpoint(p_lim, np.zeros(3), off, self.home_model_m, sh.yaw_deg, sh.gimbal_pitch_deg)
        return None

    async def _guidance_loop(self) -> None:
        from inspector.mission.vehicle import NedSetpoint

        period = 1.0 / self.gp.setpoint_rate_hz
        next_t = time.monotonic()
        sent = []
        while not self._stop.is_set():
            self.watchdog.beat("guidance")
            now = time.monotonic()
            if self.vehicle.offboard_active:
                sp = self._setpoint(now)
                if sp is not None:
                    ned = NedSetpoint(sp.north_m, sp.east_m, sp.down_m, sp.yaw_deg, sp.vn_m_s, sp.ve_m_s, sp.vd_m_s)
                    try:
                        await self.vehicle.set_position_velocity_ned(ned, timeout_s=0.5)
                        t = time.monotonic()
                        self.stats.setpoint_t_s.append(t)
                        self._last_sp = sp
                        sent.append(t)
                    except VehicleError as e:
                        self.event(f"setpoint not sent: {e}", logging.WARNING)
            sent = [x for x in sent if now - x < 2.0]
            self.sh.setpoint_rate_hz = (len(sent) - 1) / max(sent[-1] - sent[0], 1e-3) if len(sent) > 1 else 0.0
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:
                next_t = time.monotonic()
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))

    async def _safety_loop(self) -> None:
        last_reason = ""
        last_tick = time.monotonic()
        while not self._stop.is_set():
            tick = time.monotonic()
            if tick - last_tick > max(self.sp.loop_stall_s, 0.1 + 0.3):
                # the event loop itself was blocked (every loop at once, so no watchdog saw another
                # loop age): no setpoints went out meanwhile, the vehicle held the last one
                self._stall_until = tick + 1.0
                self.event(f"event loop stalled for {tick - last_tick:.2f} s (setpoints paused; the vehicle held "
                           f"the last one): holding 1 s", logging.WARNING)
            last_tick = tick
            L = self.vehicle.latest
            vs = None
            if self.home_model_m is not None and not math.isnan(L.lat_deg):
                cam_v = self.cam_vehicle_now()
                d = cam_v - self.home_model_m
                vs = VehicleSnapshot(L.battery_pct if math.isfinite(L.battery_pct) else 100.0,
                                     float(np.hypot(d[0], d[1])), float(d[2]), L.gnss_ok, L.in_air)
            dec = self.monitor.evaluate(vs)
            sh = self.sh
            # GNSS loss in the air: hold, land if it does not come back
            if vs is not None and L.in_air and not L.gnss_ok:
                if sh.gnss_lost_since is None:
                    sh.gnss_lost_since = time.monotonic()
                    self.event("GNSS lost: holding", logging.WARNING)
                elif time.monotonic() - sh.gnss_lost_since > self.p.gnss_loss_land_s and sh.abort is None:
                    self._abort("land", f"GNSS lost for more than {self.p.gnss_loss_land_s:g} s")
            elif sh.gnss_lost_since is not None and L.gnss_ok:
                sh.gnss_lost_since = None
                self.event("GNSS back")
            sh.decision_action, sh.decision_reason = dec.action, dec.reason
            key = (dec.action, re.sub(r"[0-9.]+", "#", dec.reason))  # the reasons carry durations
            if key != last_reason and dec.reason:
                self.event(f"safety: {dec.action.value}: {dec.reason}",
                           logging.WARNING if dec.action != Action.CONTINUE else logging.INFO)
            last_reason = key
            if dec.action in (Action.RTL, Action.LAND) and sh.abort is None and sh.phase not in ("preflight", "landing"):
                self._abort(dec.action.value, dec.reason)
            if sh.phase == "inspect":
                if dec.action == Action.HOLD or sh.gnss_lost_since is not None or time.monotonic() < self._stall_until:
                    sh.mode = "hold"
                elif dec.action == Action.GNSS_ONLY:
                    if sh.mode != "gnss_only":
                        self.event("continuing the row on GNSS with the last vision offset", logging.WARNING)
                    sh.mode = "gnss_only"
                else:
                    sh.mode = "vision"
            self._snapshot()
            await asyncio.sleep(0.1)

    async def _offboard_watch(self) -> None:
        """The autopilot may leave offboard on its own (offboard loss after a link loss or an app
        stall, a failsafe, the pilot). HOLD with the link and GNSS fine: re-enter offboard (at most
        `offboard_reentries` times); any other mode: the mission ends, the autopilot's action stands."""
        since = None
        reentries = 0
        while not self._stop.is_set():
            await asyncio.sleep(0.1)
            v, sh = self.vehicle, self.sh
            L = v.latest
            if not v.offboard_active or not sh.phase.startswith(OFFBOARD_PHASES) or sh.abort is not None \
                    or L.flight_mode in ("OFFBOARD", "-"):
                since = None
                continue
            since = since or time.monotonic()
            if time.monotonic() - since < self.p.mode_change_s:
                continue
            link_ok = L.age_s() < 1.0 if hasattr(L, "age_s") else True
            if L.flight_mode == "HOLD" and L.gnss_ok and link_ok and reentries < self.p.offboard_reentries:
                reentries += 1
                self.event(f"autopilot switched to {L.flight_mode} (offboard loss failsafe): re-entering offboard "
                           f"({reentries}/{self.p.offboard_reentries})", logging.WARNING)
                sp = self._setpoint(time.monotonic()) or self._last_sp
                from inspector.mission.vehicle import NedSetpoint

                try:
                    if sp is None:
                        raise VehicleError("no setpoint to resume with")
                    await v.start_offboard(NedSetpoint(sp.north_m, sp.east_m, sp.down_m, sp.yaw_deg))
                    self.event("offboard re-entered")
                except VehicleError as e:
                    self._abort("rtl", f"offboard could not be re-entered after the autopilot's {L.flight_mode}: {e}")
                since = None
            else:
                self._abort("autopilot", f"the autopilot left offboard: mode {L.flight_mode}"
                                         + ("" if L.flight_mode != "HOLD" else
                                            f" (link ok {link_ok}, GNSS ok {L.gnss_ok}, re-entries {reentries})"))

    def _abort(self, action: str, reason: str) -> None:
        self.sh.abort = action
        self.sh.abort_reason = reason
        self.event(f"ABORT -> {action}: {reason}", logging.WARNING)

    def _snapshot(self) -> None:
        L = self.vehicle.latest
        r = self.sh.last_result
        est = r.estimate if r is not None else None
        se = self.stats.standoff_err_m[-1] if self.stats.standoff_err_m else math.nan
        ve = self.stats.view_err_deg[-1] if self.stats.view_err_deg else math.nan
        off = self.offset.offset_m
        total = len(self.pipeline.inspect_ids) if self.pipeline.inspect_ids else 0
        self.box.value = MissionSnapshot(
            mission=self.cfg.name, state=self.sh.phase + ("" if self.sh.mode == "vision" else f" ({self.sh.mode})"),
            flight_mode=L.flight_mode, armed=L.armed, in_air=L.in_air, battery_pct=L.battery_pct,
            gnss="ok" if L.gnss_ok else "LOST", altitude_m=L.rel_alt_m,
            speed_m_s=float(np.linalg.norm([L.vn_m_s, L.ve_m_s, L.vd_m_s])) if math.isfinite(L.vn_m_s) else math.nan,
            vision_offset_m=None if off is None else tuple(float(v) for v in off),
            detector=getattr(self.pipeline.detector, "name", "?"), detector_hz=self.sh.proc_fps,
            detector_ms=r.detector_ms if r is not None else math.nan,
            pose_source=est.status if est is not None else "-", eps_r_px=est.eps_r_px if est is not None else math.nan,
            n_points=est.n_points if est is not None else 0, row=self.sh.row, bench=None,
            modules_done=self.sh.modules_done, modules_total=total, standoff_err_m=se, view_angle_err_deg=ve,
            setpoint_hz=self.sh.setpoint_rate_hz, elapsed_s=self.now(), events=tuple(self.events[-8:]))

    # ------------------------------------------------------------------ sequencer
    async def _wait(self, pred: Callable[[], bool], timeout_s: float, what: str) -> bool:
        """Poll `pred` until true; False on abort; raises InspectorError on timeout."""
        t0 = time.monotonic()
        while True:
            if self.sh.abort is not None:
                return False
            if pred():
                return True
            if time.monotonic() - t0 > timeout_s:
                raise InspectorError(f"{what}: not reached within {timeout_s:.0f} s")
            await asyncio.sleep(0.05)

    def start_association(self, rp: RowPlan, init: str) -> None:
        """The row's (or segment's) association from its anchor; its ids are provisional until the
        row check at the anchor ends, when there is one (no gimbal: no check, the ids are final)."""
        self.pipeline.start_row(rp, init=init)
        self.pipeline.ids_provisional = self._row_check is not None and not self._fixed_mount

    def climb_first(self, cur_model_m, target_model_m) -> bool:
        """Whether a transit climbs at its start point before crossing: when the target is higher and the
        straight line could come nearer the plant than `clear_z_m` (`straight_transit_clear`)."""
        return target_model_m[2] > cur_model_m[2] + 0.5 and \
            not straight_transit_clear(cur_model_m, target_model_m, self.clear_z_m)

    def _vehicle_dist_to(self, p_model: np.ndarray) -> float:
        cam_v = self.cam_vehicle_now()
        if cam_v is None:
            return math.inf
        return float(np.linalg.norm((p_model - self.offset_now()) - cam_v))

    async def _goto(self, p_model, speed_m_s: float, what: str, tol_m: float | None = None) -> bool:
        self.sh.target_model_m = np.asarray(p_model, float)
        self._limiter.max_rate_m_s = speed_m_s
        d = self._vehicle_dist_to(self.sh.target_model_m)
        timeout = 30.0 + 2.5 * d / max(speed_m_s, 0.1)
        return await self._wait(lambda: self._vehicle_dist_to(self.sh.target_model_m) < (tol_m or self.p.transit_tol_m),
                                timeout, what)

    def _speed_m_s(self) -> float:
        """The vehicle's ground speed from its telemetry velocity (inf when unknown) [m/s]."""
        L = self.vehicle.latest
        v = math.hypot(L.vn_m_s, L.ve_m_s)
        return v if math.isfinite(v) else math.inf

    async def _arrive(self, p_model, speed_m_s: float, what: str) -> bool:
        """`_goto` and then wait (at most arrive_s) until the vehicle has stopped there: speed under
        arrive_speed_m_s within transit_tol_m. A PX4 SITL vehicle went through the anchor view point
        at transit speed and overshot it by 3 m, taking the row's top line out of its fixed camera's
        view while the anchor was being confirmed."""
        if not await self._goto(p_model, speed_m_s, what):
            return False
        t0 = time.monotonic()
        while time.monotonic() - t0 < self.p.arrive_s:
            if self.sh.abort is not None:
                return False
            if self._speed_m_s() < self.p.arrive_speed_m_s and \
                    self._vehicle_dist_to(self.sh.target_model_m) < self.p.transit_tol_m:
                return True
            await asyncio.sleep(0.05)
        return True

    def _anchor_accept(self, rp: RowPlan) -> Callable[[FrameResult], bool]:
        """Which frames' poses count for the anchor confirmation of `rp`: the plausible ones, and when
        the row check follows (a gimbal to tilt), also those whose offset is within the GNSS + model
        budget plus one row's reach (`AnchorRowCheck.reach_m`): a GNSS error beyond the budget makes
        the right row look implausible, and the check then decides the row against the plant. Measured:
        the short-plant flight (seed 2, 6.4 m true offset, 6 m budget) returned after the bounded
        search when the association labelled the row right (CI, two flights in parallel)."""
        if self._row_check is None or self._fixed_mount:
            return lambda r: bool(r.plausible)
        bound_m = self.p.max_offset_m + self._row_check.reach_m(rp.row)

        def accept(r: FrameResult) -> bool:
            est = r.estimate
            if r.plausible:
                return True
            if est.status != "pnp" or est.pose is None or r.cam_vehicle_m is None:
                return False
            return offset_plausible(est.pose.position_m - r.cam_vehicle_m, self.gnss_jump_m, bound_m)
        return accept

    async def _confirm_anchor(self, rp: RowPlan, anchor_m, conf, init: str, what: str, what_abort: str,
                              hold_arrival: bool = False) -> bool:
        """Feed processed frames to `conf` (AnchorConfirmation-like) until it confirms; after
        anchor_timeout_s search +- anchor_search_m along the row (the association restarted with
        `init` at each search point), RTL after anchor_search_s more (False: aborted).

        `hold_arrival` (the re-inspection's segments): the setpoints hold the vision offset of the
        arrival meanwhile (`_Shared.setpoint_offset_m`): the vehicle stays on its GNSS arrival point
        (the search moves it along the row from there) while the unconfirmed, maybe one row off,
        offset is built. Steering under that offset, it flew towards the unchecked view point at up to
        2.3 m/s and came back after the row check (PPA2 flight: 3.3 m). At the end the setpoint
        continues from the same GNSS point in the frame of the built offset. The main mission steers
        under the offset being built (False): held, the PPA1 demo (`inspector sim missions/ppa1.toml`,
        U-Net, 2026-12-22) never confirmed its bench end from the GNSS arrival point, ~3 m from the
        view point, and returned; steering, it flew 3.1 m in the anchor phase and completed 154/154."""
        if not hold_arrival:
            return await self._confirm_anchor_held(rp, anchor_m, conf, init, what, what_abort)
        self.sh.setpoint_offset_m = self.offset_now().copy()
        try:
            return await self._confirm_anchor_held(rp, anchor_m, conf, init, what, what_abort)
        finally:
            self.release_setpoint_offset()

    def release_setpoint_offset(self) -> None:
        """The setpoints follow the live vision offset again (`_Shared.setpoint_offset_m`), the rate
        limiter moved so that the setpoint stays where it is in the vehicle (GNSS) frame."""
        held, self.sh.setpoint_offset_m = self.sh.setpoint_offset_m, None
        if held is not None and self._limiter._last is not None:
            self._limiter.reset(self._limiter._last - held + self.offset_now())

    async def _confirm_anchor_held(self, rp: RowPlan, anchor_m, conf, init: str, what: str, what_abort: str) -> bool:
        sh = self.sh
        sh.results = asyncio.Queue(maxsize=1)
        axis = RowTrack(np.asarray(rp.start_m, float), np.asarray(rp.end_m, float), rp.yaw_deg, rp.gimbal_pitch_deg,
                        rp.speed_m_s).axis
        search = [anchor_m, anchor_m - axis * self.p.anchor_search_m, anchor_m + axis * self.p.anchor_search_m,
                  anchor_m]
        t0, k = time.monotonic(), 0
        hold = _SearchHold(self.p.anchor_hold_s, self.p.anchor_hold_max_s)
        self._limiter.max_rate_m_s = 0.5
        while not conf.confirmed:
            if sh.abort is not None:
                return False
            try:
                r = await asyncio.wait_for(sh.results.get(), 1.0)
                conf.update(r)
                if k > 0 and getattr(conf, "last_counted", False) and r.cam_vehicle_m is not None:
                    hold.seen(time.monotonic(), r.cam_vehicle_m)
            except asyncio.TimeoutError:
                pass
            now = time.monotonic()
            if hold.holding(now):
                off = self.offset_now() if sh.setpoint_offset_m is None else sh.setpoint_offset_m
                sh.target_model_m = hold.cam_vehicle_m + off
                continue
            el = now - t0 - hold.total_s
            if el > self.p.anchor_timeout_s:
                if k == 0:
                    self.event(f"{what} not confirmed in {self.p.anchor_timeout_s:g} s: bounded search "
                               f"+-{self.p.anchor_search_m:g} m along the row", logging.WARNING)
                seg = (el - self.p.anchor_timeout_s) / self.p.anchor_search_s * (len(search) - 1)
                k_new = min(int(seg) + 1, len(search) - 1)
                if k_new != k:  # a new search point: let the association initialise afresh there
                    self.start_association(rp, init)  # (still provisional: the row check comes after)
                k = k_new
                sh.target_model_m = search[k]
                if el > self.p.anchor_timeout_s + self.p.anchor_search_s:
                    self._abort("rtl", f"{what_abort} not confirmed after the search ({conf.n_seen} frames processed)")
                    return False
        sh.results = None
        self.pipeline.confirm_anchor()
        return True

    async def _settle_at(self, p_model, speed_m_s: float | None = None) -> bool:
        """Hold `p_model` until the vehicle is within settle_tol_m of it or settle_s passed
        (False: the mission was aborted meanwhile). `speed_m_s`: the setpoint's rate limit meanwhile
        (the re-inspection's `settle_speed_m_s` after a held confirmation); None keeps the current one
        (the main mission: the confirmation's)."""
        t_set = time.monotonic()
        if speed_m_s is not None:
            self._limiter.max_rate_m_s = float(speed_m_s)
        while self._vehicle_dist_to(p_model) > self.p.settle_tol_m and time.monotonic() - t_set < self.p.settle_s:
            if self.sh.abort is not None:
                return False
            self.sh.target_model_m = p_model
            await asyncio.sleep(0.1)
        return True

    async def _follow_track(self, track: RowTrack, speed_m_s: float, what: str) -> bool:
        """Fly `track` closed loop with the RowFollower from the camera's current progress, patches
        on and vision required, until its end (False: timeout or abort). The follower stays set."""
        sh = self.sh
        cam_model = self.cam_vehicle_now() + self.offset_now()
        sh.follower = RowFollower(track, self.gp, s0_m=max(0.0, min(track.progress_m(cam_model), track.length_m)))
        sh.follower.speed_m_s = speed_m_s  # follows the measured processing rate from here on
        self._limiter.max_rate_m_s = track.speed_m_s + 1.0
        self._limiter.reset(self._limiter._last)
        sh.inspecting = True
        sh.save_patches = True
        self.monitor.set_vision_required(True)
        try:
            watch = RowProgressWatch(track.length_m, speed_m_s, self.p.row_timeout_factor, self.p.row_stall_s,
                                     time.monotonic(), what)

            def done() -> bool:
                here = self.cam_vehicle_now() + self.offset_now()
                watch.update(track.progress_m(here), sh.follower.speed_m_s, time.monotonic())
                return sh.follower.done(here)

            return await self._wait(done, math.inf, what)
        finally:
            self.monitor.set_vision_required(False)
            sh.inspecting = False

    async def _sequence(self) -> str:
        v = self.vehicle
        sh = self.sh
        first = self.plan.rows[0]
        alt = max(self.p.takeoff_alt_m, min(first.anchor_view_m[2] - self.home_model_m[2], 30.0))
        self.set_phase("takeoff")
        await v.arm()
        self.event("armed")
        stopped_m = await v.takeoff(alt, timeout_s=60.0)
        if stopped_m is not None:
            self.event(f"take-off climb stopped at {stopped_m:.1f} m (target {alt:.1f} m): the offboard transit "
                       f"climbs on", logging.WARNING)
        self.event(f"airborne at {v.latest.rel_alt_m:.1f} m")
        # offboard from where we are (a setpoint first: stale setpoint = hold here)
        here = self.cam_vehicle_now()
        sh.yaw_deg = float(v.latest.yaw_deg)
        sh.target_model_m = here.copy()
        self._limiter.reset(here)
        sp = self._setpoint(time.monotonic())
        from inspector.mission.vehicle import NedSetpoint

        await v.start_offboard(NedSetpoint(sp.north_m, sp.east_m, sp.down_m, sp.yaw_deg))
        self.stats.offboard_spans.append([time.monotonic(), math.inf])
        self.event("offboard started")
        for rp in self.plan.rows:
            if sh.abort is not None:
                break
            ok = await self._fly_row(rp)
            if ok:
                self._rows_done.append(rp.row)
        return "completed" if sh.abort is None else f"{sh.abort}: {sh.abort_reason}"

    async def _fly_row(self, rp: RowPlan) -> bool:
        if self.reinspection is not None:
            return await self.reinspection.fly_row(self, rp)
        sh, v = self.sh, self.vehicle
        sh.row = rp.row
        self._row_metrics = RowGeometryMetrics(self.plant, rp)
        # 1. GNSS transit to the anchor view point, heading and gimbal as planned
        self.set_phase(f"transit to row {rp.row}")
        anchor = np.asarray(rp.anchor_view_m, float)
        sh.yaw_deg = rp.yaw_deg
        sh.gimbal_pitch_deg = rp.gimbal_pitch_deg
        try:
            await v.set_gimbal(rp.gimbal_pitch_deg, 0.0)
        except VehicleError as e:
            self.event(f"gimbal command failed: {e}", logging.WARNING)
            if "no gimbal" in str(e) and not self._fixed_mount:
                self._fixed_mount = True
                self.event(f"no gimbal: the camera is taken as a fixed mount at the planned pitch "
                           f"{rp.gimbal_pitch_deg:.1f} deg, heading = vehicle yaw", logging.WARNING)
        cur = self.cam_vehicle_now() + self.offset_now()
        if self.climb_first(cur, anchor):  # climb first, then cross
            if not await self._goto(np.array([cur[0], cur[1], anchor[2]]), self.cfg.planner.transit_speed_m_s,
                                    "climb to transit height"):
                return False
        if not await self._arrive(anchor, self.cfg.planner.transit_speed_m_s, f"anchor view point of row {rp.row}"):
            return False
        # 2. anchor confirmation: bench end seen where expected for N frames, else search, else abort
        init = "end" if rp.anchor_type == "bench_end" else "any"
        self.start_association(rp, init)  # association starts here, with the bench end in view
        self.set_phase(f"anchor row {rp.row}")
        self.monitor.set_vision_required(False)
        conf = AnchorConfirmation(self.p.anchor_frames, accept=self._anchor_accept(rp))
        track = RowTrack(np.asarray(rp.start_m, float), np.asarray(rp.end_m, float), rp.yaw_deg, rp.gimbal_pitch_deg,
                         rp.speed_m_s)
        if not await self._confirm_anchor(rp, anchor, conf, init, "bench end", f"row {rp.row}: bench end"):
            return False
        self.event(f"anchor confirmed: bench end of row {rp.row} in {conf.count} frames, vision offset "
                   f"{np.round(self.offset_now(), 2).tolist()} m")
        # the row check: which row the anchor association labelled (GNSS + model error across the rows
        # above half the row pitch anchors on the neighbouring row, and the anchor frame cannot tell)
        if self._row_check is not None:
            self.set_phase(f"anchor row {rp.row} row check")
            # at rest on the anchor view point first (patches off: the ids are not checked yet). Measured on
            # the short plant, seed 2: checked while the vehicle still moved to the offset-corrected view
            # point (3 m back), the up-tilted frame held every row and the labellings tied (0.89 / 0.89)
            if not self._fixed_mount and not await self._settle_at(anchor):
                return False
            rec = {"row": rp.row}
            self.row_checks.append(rec)
            if not await self._row_check.run(self, rp, f"row {rp.row} row check", rec):
                return False
        # 3. settle on the anchor view point corrected by the vision offset (the offset low-pass has
        #    only just started: without this the first metres of the row are flown at the GNSS standoff)
        self.set_phase(f"anchor row {rp.row} settle")
        # the confirmed anchor column is in view while settling: its patches count from here (the
        # first column leaves the image within a few frames of the row start; under CPU load those
        # were the only frames it had)
        sh.save_patches = True
        t_set = time.monotonic()
        if not await self._settle_at(anchor):
            return False
        self.event(f"settled at the anchor view point in {time.monotonic() - t_set:.1f} s, vision offset "
                   f"{np.round(self.offset_now(), 2).tolist()} m")
        # 4. vision-closed-loop row inspection
        self.set_phase("inspect")
        speed = self.paced_speed_m_s(rp.speed_m_s)
        if speed < rp.speed_m_s - 1e-3:
            iv = self.sh.frame_intervals_s
            p80 = f", 80 % of the frame intervals <= {np.percentile(iv, 80.0):.2f} s" if len(iv) >= 2 else ""
            self.event(f"row speed {speed:.2f} m/s (planned {rp.speed_m_s:.2f}): processing at "
                       f"{self.sh.proc_fps:.1f} fps{p80}", logging.WARNING)
        track = RowTrack(track.start_m, track.end_m, rp.yaw_deg, rp.gimbal_pitch_deg, rp.speed_m_s)
        ok = await self._follow_track(track, speed, f"end of row {rp.row}")
        # (patches of the last frames at the row end are still saved)
        # 4. hold at the end, stop patches
        end_hold = np.asarray(sh.follower.track.end_m, float) if sh.follower else None
        sh.target_model_m = end_hold
        self._limiter.reset(self._limiter._last)
        sh.follower = None
        self.set_phase(f"row {rp.row} done")
        await asyncio.sleep(1.0)
        sh.save_patches = False
        return ok

    async def fly(self, vehicle) -> MissionResult:
        """Fly the whole plan with a connected `inspector.mission.vehicle.Vehicle`."""
        self.vehicle = vehicle
        v = vehicle
        outcome = "aborted: not started"
        landed = False
        self.set_phase("preflight")
        try:
            await v.wait_ready(self.p.ready_timeout_s)
            L = v.latest
            self.home_model_m = np.asarray(self.plant.frame.to_enu(L.home_lon_deg, L.home_lat_deg, L.home_abs_alt_m),
                                           float).reshape(3)
            self.event(f"vehicle ready: home {L.home_lat_deg:.7f}, {L.home_lon_deg:.7f}, {L.home_abs_alt_m:.1f} m "
                       f"(plant frame {np.round(self.home_model_m, 2).tolist()})")
            if L.battery_pct < self.sp.battery_rtl_pct + 10:
                raise VehicleError(f"battery {L.battery_pct:.0f} % too low to start (RTL at {self.sp.battery_rtl_pct:.0f} %)")
            if self.p.offboard_loss_hold:
                try:
                    await v.set_param_int("COM_OBL_RC_ACT", 5)
                    self.event("offboard-loss failsafe: hold (COM_OBL_RC_ACT = 5)")
                except VehicleError as e:
                    self.event(f"offboard-loss failsafe left as configured ({e})", logging.WARNING)
            async with asyncio.TaskGroup() as tg:
                tasks = [tg.create_task(self._telemetry_loop(), name="telemetry"),
                         tg.create_task(self._camera_loop(), name="camera"),
                         tg.create_task(self._localizer_loop(), name="localizer"),
                         tg.create_task(self._guidance_loop(), name="guidance"),
                         tg.create_task(self._safety_loop(), name="safety"),
                         tg.create_task(self._offboard_watch(), name="offboard-watch"),
                         tg.create_task(run_dashboard(self.box, self._stop, self.headless), name="ui")]
                try:
                    outcome = await self._sequence()
                finally:
                    self._stop_after = True
                    await self._finish(outcome)
                    self._stop.set()
                del tasks
        except* InspectorError as eg:
            msg = "; ".join(str(e) for e in eg.exceptions)
            outcome = f"aborted: {msg}"
            self.event(f"mission error: {msg}", logging.ERROR)
            await self._safe_end()
        except* (VehicleError, OSError) as eg:
            msg = "; ".join(str(e) for e in eg.exceptions)
            outcome = f"aborted: {msg}"
            self.event(f"vehicle error: {msg}", logging.ERROR)
            await self._safe_end()
        except* Exception as eg:  # a bug in a loop: the vehicle is brought home first, then it is reported
            import traceback

            msg = "; ".join(f"{type(e).__name__}: {e}" for e in eg.exceptions)
            outcome = f"aborted: internal error {msg}"
            for e in eg.exceptions:
                self.run.event(self.now(), "".join(traceback.format_exception(e)))
            self.event(f"internal error: {msg}", logging.ERROR)
            await self._safe_end()
        except* asyncio.CancelledError:
            outcome = "aborted: interrupted (Ctrl-C)"
            self.event("interrupted: hold, then return", logging.WARNING)
            await self._safe_end(interrupted=True)
            raise
        finally:
            landed = (not v.latest.in_air) and (not v.latest.armed)
        for span in self.stats.offboard_spans:
            if not math.isfinite(span[1]):
                span[1] = time.monotonic()
        return MissionResult(outcome if outcome else "aborted", landed, tuple(self._rows_done), tuple(self.events),
                             self.stats, self.now(), self.pipeline.n_frames)

    async def _finish(self, outcome: str) -> None:
        """Return and land (or land where we are), then wait for landed + disarmed."""
        v = self.vehicle
        for span in self.stats.offboard_spans:
            if not math.isfinite(span[1]):
                span[1] = time.monotonic()
        if not v.latest.in_air:
            return
        # a completed mission flies the plan's return and lands; else (or when that fails) the autopilot's RTL
        if self.sh.abort is None and outcome == "completed" and self.sh.gnss_lost_since is None \
                and v.offboard_active and v.latest.flight_mode == "OFFBOARD":
            try:
                if await self._planned_return():
                    self.set_phase("landing")
                    await v.land()
                    self.event("above home: landing")
                    await self._wait_landed()
                    return
                self.event("planned return interrupted: the autopilot takes over", logging.WARNING)
            except (InspectorError, VehicleError) as e:
                self.event(f"planned return failed ({e}): the autopilot takes over", logging.WARNING)
        action = self.sh.abort or "rtl"
        self.set_phase("return" if action in ("rtl", "autopilot") else "landing")
        try:
            if v.latest.flight_mode in ("LAND", "RETURN_TO_LAUNCH"):
                self.event(f"the autopilot is in {v.latest.flight_mode}: its action stands")
                v.offboard_active = False
            elif action == "land" or self.sh.gnss_lost_since is not None:
                await v.land()
                self.event("landing here")
            else:
                await v.return_to_launch()
                self.event("returning to launch")
        except VehicleError as e:
            self.event(f"{action} command failed ({e}); landing", logging.ERROR)
            try:
                await v.land()
            except VehicleError as e2:
                self.event(f"land command failed too: {e2}", logging.ERROR)
        self.set_phase("landing")
        await self._wait_landed()

    async def _wait_landed(self) -> None:
        """Wait (bounded by `land_timeout_s`) for landed + disarmed, and log which it was."""
        landed = await self.vehicle.wait_landed(self.p.land_timeout_s)
        self.event("landed and disarmed" if landed else "not landed within the timeout",
                   logging.INFO if landed else logging.ERROR)

    async def _planned_return(self) -> bool:
        """Fly the plan's return rule in offboard (`return_points_m`): from here, level at the current
        height (at least `clear_z_m`, climbing first where lower) to above the take-off point. Home is
        a GNSS position: the target is home in the vehicle frame (home + vision offset in the model
        frame), the height is in the model frame (clear of the plant). Phase "transit home": the
        safety monitor and the offboard watch act as on any transit. False (the caller hands over to
        the autopilot) on an abort or when the autopilot left offboard; InspectorError on a timeout."""
        self.set_phase("transit home")
        cur = self.cam_vehicle_now()
        if cur is None:
            return False
        off = self.offset_now()
        home_model = self.home_model_m + np.array([off[0], off[1], 0.0])
        pts = return_points_m(cur + off, home_model, self.clear_z_m)
        self.event(f"planned return: level at z = {pts[-2][2]:.1f} m to above home (plant frame, vision offset "
                   f"applied; the modules are cleared above {self.clear_z_m:.1f} m), then land")
        self.sh.follower = None
        speed = self.cfg.planner.transit_speed_m_s
        *climb, above_home = pts[1:-1]
        for p in climb:
            if not await self._goto(p, speed, "return climb"):
                return False
        return await self._arrive(above_home, speed, "above home") and self.vehicle.latest.flight_mode == "OFFBOARD"

    async def _safe_end(self, interrupted: bool = False) -> None:
        """After an error or Ctrl-C: hold, then return (or land without GNSS); never leave it flying offboard."""
        v = self.vehicle
        if v is None or not v.latest.in_air:
            return
        try:
            if interrupted:
                await asyncio.wait_for(v.hold(), 5.0)
                await asyncio.sleep(1.0)
            if v.latest.gnss_ok:
                await asyncio.wait_for(v.return_to_launch(), 10.0)
                self.event("returning to launch")
            else:
                await asyncio.wait_for(v.land(), 10.0)
                self.event("landing here (no GNSS)")
            landed = await v.wait_landed(self.p.land_timeout_s)
            self.event("landed and disarmed" if landed else "not landed within the timeout")
        except (VehicleError, asyncio.TimeoutError) as e:
            self.event(f"safe end failed: {e}", logging.ERROR)


# --------------------------------------------------------------------------- one mission, end to end


@dataclass(slots=True)
class MissionRun:
    """Everything `execute` needs besides the vehicle URL (built by `inspector sim` / `inspector fly`)."""

    cfg: object
    plant: object  # the model plant the app was given
    plan: Plan
    cam: object
    detector: object
    detector_name: str
    camera: object  # FrameSource (already started)
    run_dir: Path
    headless: bool = True
    truth_probe: Callable[[], np.ndarray | None] | None = None
    record_frames: bool = True
    faults: list = field(default_factory=list)
    on_phase: Callable[[str], None] | None = None
    params: ControllerParams = field(default_factory=ControllerParams)
    controller: "MissionController | None" = None
    notes: list = field(default_factory=list)  # preflight notes (detector fallback) for events.log/summary
    thermal_rig: object = None  # inspector.thermal.ThermalRig (mission.camera = "both")
    thermal_cam: object = None  # thermal CameraModel (mission.camera = "both")
    camera_mount: object = None  # (3, 3) gimbal camera -> mission camera (mission.camera = "thermal")
    reinspection: object = None  # inspector.mission.reinspection.ReinspectionPlan: fly it instead of whole rows


def check_thermal_source(mr: MissionRun) -> bool:
    """Whether the run cuts radiometric patches (``mission.camera = "both"`` or ``"thermal"``);
    raises a ConfigError before anything flies when the camera source delivers no thermal frames
    (e.g. a cv2 camera without `inspector fly --thermal`).

    With ``"thermal"`` the frames themselves are the thermal camera's (the source's image is the
    8-bit view of its radiometric frame, `sitl.camera.SimCamera` with ``primary="thermal"``):
    detection, localization and guidance run on them, and `mr.cam` is the thermal camera."""
    from inspector.errors import ConfigError

    camera = getattr(mr.cfg.mission, "camera", "rgb")
    if camera not in ("both", "thermal"):
        return False
    if not getattr(mr.camera, "provides_thermal", False) or mr.thermal_rig is None or mr.thermal_cam is None:
        raise ConfigError(f"mission.camera = {camera!r}: the camera source ({type(mr.camera).__name__}) delivers no "
                          f"thermal frames; give the radiometric stream (inspector fly --thermal URL|DIR, or "
                          f"--camera sim) or fly with mission.camera = 'rgb'")
    if camera == "thermal" and getattr(mr.camera, "primary", "rgb") != "thermal":
        raise ConfigError("mission.camera = 'thermal': the camera source's frames are RGB; localizing on them "
                          "would be another mission than the one asked for (a thermal-primary source is needed)")
    return True


def prepare_run_folder(mr: MissionRun, source: str) -> tuple[object, object, object]:
    """RunWriter, FlightFolderWriter (run_dir/flight) and PatchStore of a run, with the static files."""
    from inspector.config import mission_to_toml
    from inspector.mission.plan_io import write_plan, write_plan_png
    from inspector.plant import save_plant
    from inspector.record import FlightFolderWriter
    from inspector.runfolder import RunWriter
    from inspector.vision.patches import PatchParams, PatchStore

    rd = Path(mr.run_dir)
    run = RunWriter(rd)
    sha = {}
    entry = getattr(getattr(mr.detector, "net", None), "entry", None)
    if entry is not None:
        sha = {mr.detector_name: getattr(entry, "sha256", "")}
    run.write_meta(mission_to_toml(mr.cfg), sha, {"mission": mr.cfg.name, "detector": mr.detector_name,
                                                    "source": source})
    save_plant(mr.plant, rd / "plant.geojson")
    mr.cam.save(rd / "camera.json")
    write_plan(mr.plan, rd / "plan.geojson")
    try:
        write_plan_png(mr.plan, mr.plant, rd / "plan.png")
    except Exception as e:  # the plan map is a convenience
        run.event(0.0, f"plan.png not written: {e}")
    flight = None
    if mr.record_frames:
        flight = FlightFolderWriter(rd / "flight", overwrite=True)
        flight.write_meta(mr.cfg.name, "sim" if source == "sim" else "real", float(mr.cfg.camera.processing_fps),
                          inspected_row=mr.plan.rows[0].row if mr.plan.rows else None,
                          notes=f"recorded by inspector {source} ({mr.detector_name})")
        flight.write_camera(mr.cam)
        flight.write_plant(mr.plant)
    params = PatchParams()
    if getattr(mr.cfg.mission, "camera", "rgb") == "thermal":
        # the patches are cut from the thermal 8-bit view, where saturated pixels are the hottest
        # spots (the defects the flight is for), not a sun glare: no glare criterion
        params = dataclasses.replace(params, max_glare_fraction=1.0)
    store = PatchStore(rd, params)
    return run, flight, store


async def execute(mr: MissionRun, url: str, source: str, fault_task=None) -> tuple[MissionResult, dict]:
    """Connect, fly the plan, write coverage/summary/report. Returns (result, summary)."""
    from inspector.estimation.localizer import LocalizerParams
    from inspector.mission.report import build_summary, write_report, write_summary
    from inspector.mission.vehicle import connected

    thermal = None
    if check_thermal_source(mr):
        from inspector.vision.thermal_patches import ThermalPatcher, ThermalPatchParams, ThermalPatchStore

        t = mr.cfg.thermal
        tstore = ThermalPatchStore(mr.run_dir, ThermalPatchParams(max_view_angle_deg=t.max_view_angle_deg,
                                                                  max_gsd_mm_px=t.max_gsd_mm_px))
        thermal = ThermalPatcher(tstore, mr.thermal_rig, mr.thermal_cam, mr.cam)
        mr.thermal_rig.save(Path(mr.run_dir) / "thermal_rig.json")
        mr.thermal_cam.save(Path(mr.run_dir) / "thermal_camera.json")
    run, flight, store = prepare_run_folder(mr, source)
    pipeline = FramePipeline(mr.plant, mr.cam, mr.detector, LocalizerParams.from_config(mr.cfg.localization), store,
                             run, flight, patch_params=store.params, thermal=thermal, camera_mount=mr.camera_mount)
    ctl = MissionController(mr.cfg, mr.plant, mr.plan, pipeline, mr.camera, run, flight, mr.params, mr.headless,
                            mr.truth_probe, mr.on_phase)
    mr.controller = ctl
    if mr.reinspection is not None:
        from inspector.mission.reinspect_flight import ReinspectionFlight

        ctl.reinspection = ReinspectionFlight(mr.reinspection, mr.plant, mr.run_dir)
    for n in mr.notes:
        ctl.event(f"preflight: {n}", logging.WARNING)
    result = None
    try:
        async with connected(url, mr.params.connect_timeout_s) as vehicle:
            if fault_task is not None:
                ft = asyncio.create_task(fault_task(ctl))
            try:
                result = await ctl.fly(vehicle)
            finally:
                if fault_task is not None:
                    ft.cancel()
                    try:
                        await asyncio.wait_for(ft, 2.0)
                    except (asyncio.CancelledError, asyncio.TimeoutError, Exception):
                        pass
    except VehicleError as e:
        ctl.event(f"vehicle: {e}", logging.ERROR)
        result = MissionResult(f"aborted: {e}", False, (), tuple(ctl.events), ctl.stats, ctl.now(),
                               pipeline.n_frames)
    finally:
        ids = [mr.plant.ids[i] for rp in mr.plan.rows for i in mr.plant.row_modules(rp.row)]
        if ctl.reinspection is not None:  # coverage of a re-inspection: its listed modules
            ids = list(mr.reinspection.targets)
        cov = store.write_coverage(mr.plant, ids)
        store.close()
        if flight is not None:
            flight.ensure_truth_files() if source == "sim" else None
            flight.close()
        done = len(store.modules_with_valid_patch & set(ids))
        if result is None:
            result = MissionResult("aborted: interrupted", False, tuple(ctl._rows_done), tuple(ctl.events), ctl.stats,
                                   ctl.now(), pipeline.n_frames)
        extra = None
        if thermal is not None:
            from inspector.mission.report import thermal_summary

            extra = thermal_summary(thermal.store.close(), ids, thermal)
        if ctl.reinspection is not None:
            extra = {**(extra or {}), **ctl.reinspection.finish()}
        else:
            extra = {**(extra or {}), "row_checks": ctl.row_checks}
        summary = build_summary(result, len(ids), done, mr.cfg.mission.coverage_threshold, mr.faults,
                                mr.detector_name, extra)
        if mr.notes:
            summary["preflight_notes"] = list(mr.notes)
        write_summary(mr.run_dir, summary)
        write_report(mr.run_dir, summary, result, mr.plan, mr.plant, cov)
        run.close()
    return result, summary
